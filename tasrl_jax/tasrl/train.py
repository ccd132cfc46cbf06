"""`run_safety`: Algorithm 1's stage, the SafetyTrainer trained in chunks with I/O between.

Each chunk of `log_every` iterations is one jitted scan; between chunks it checks for NaN / inf,
evaluates (π_safe alone; the shielded π_task at AAA 0 % and 100 % against T_shield), keeps the best
model, writes metrics.csv / metrics.jsonl and checkpoints. The algorithm is tasrl_jax.tasrl.trainer.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tasrl_jax import ahead
from tasrl_jax import checkpoint as ckpt
from tasrl_jax import distributed
from tasrl_jax.config import config_to_dict
from tasrl_jax.driver import NonFiniteError, check_resume_config, chunk_lengths, first_non_finite
from tasrl_jax.progress import MetricsWriter, progress_line
from tasrl_jax.tasrl.trainer import LEARNER, LOSS_KEYS, FrozenAgents, SafetyTrainer, make_safety_trainer


def _rank(evaluation: dict) -> tuple:
    """Lower is better: shielded violations at 0 % and 100 % AAA together, then π_safe's own unsafety.

    (Ranking 100 % AAA first once kept a model that violated in 96 of 100 unperturbed episodes.)
    """
    return (
        float(evaluation["shielded_violations_aaa0"]) + float(evaluation["shielded_violations_aaa100"]),
        -float(evaluation["safety_ratio"]),
    )


def _programs(trainer: SafetyTrainer) -> tuple:
    """The jitted init(key, frozen), run(runner, n) and evaluate(policy_params, frozen, key, threshold,
    episodes) that run_safety calls. Several devices: every output (runner, metrics, evaluations) is
    replicated, so the chunk's carry keeps one placement and nothing recompiles."""
    replicated = {"out_shardings": distributed.replicated_sharding(trainer.mesh)} if trainer.mesh is not None else {}
    return (jax.jit(trainer.init, **replicated),
            jax.jit(trainer.run, static_argnums=1, donate_argnums=0, **replicated),
            jax.jit(trainer.evaluate, static_argnums=4, **replicated))


def ahead_builders(config, task_params, adversary_params) -> list:
    """The programs a fresh single-device run_safety(config, ...) compiles, as tasrl_jax.ahead builders;
    task_params / adversary_params: one seed's abstract SACParams of each stage."""
    trainer = make_safety_trainer(config)
    init, chunk, evaluate = _programs(trainer)
    key = ahead.abstract(jax.random.PRNGKey(0))
    frozen = FrozenAgents(task=task_params, adversary=adversary_params)
    runner = jax.eval_shape(trainer.init, key, frozen)
    threshold = jax.ShapeDtypeStruct((), jnp.float32, weak_type=True)  # a Python float at run time
    cfg = config.safety
    builders = [lambda: init.lower(key, frozen).compile()]
    builders += [lambda n=n: chunk.lower(runner, n).compile()
                 for n in chunk_lengths(cfg.num_iterations, cfg.log_every)]
    builders.append(lambda: evaluate.lower(runner.state.params.policy, frozen, key, threshold,
                                           cfg.eval_episodes).compile())
    return builders


def run_safety(config, run_dir, task, adversary, threshold: float, threshold_source: str, resume: bool = False,
               log=print, mesh=None):
    """Train π_safe (Algorithm 1) into run_dir (runs/<env>/safety) against the trained task policy
    `task` and the adversary `adversary` (tasrl_jax.runs.Policy); returns the best evaluation (dict).

    threshold: the T_shield of the training-time evaluations (which keep the best model), with where it
    came from. mesh: a tasrl_jax.distributed mesh of several devices: behaviour envs, forks and
    evaluation episodes are split over it; parameters, optimiser states and D_safe are replicated."""
    run_dir = Path(run_dir)
    cfg = config.safety
    frozen = distributed.replicate(jax.device_put(FrozenAgents(task=task.params, adversary=adversary.params)), mesh)
    trainer = make_safety_trainer(config, mesh=mesh)
    init, chunk, evaluate = _programs(trainer)
    if not distributed.is_primary():
        log = lambda _line: None
    saved_config = {"learner": LEARNER, "stage": "safety", "config": config_to_dict(config),
                    "task_dir": str(task.path), "adversary_dir": str(adversary.path)}
    label = f"{config.env}/safety"
    train_key, eval_root = jax.random.split(jax.random.PRNGKey(config.seed))
    start = time.perf_counter()

    abstract = jax.eval_shape(trainer.init, train_key, frozen)
    if resume:
        step = ckpt.latest_step(run_dir)
        if step is None:
            raise ckpt.CheckpointError(f"nothing to resume: no complete checkpoint in {run_dir / ckpt.CHECKPOINTS}")
        check_resume_config(ckpt.load_config_dict(run_dir), config, "safety", run_dir, LEARNER, ("safety",))
        restored = ckpt.restore_checkpoint(run_dir, {"state": abstract, "best": abstract.state.params})
        runner, best_params = distributed.replicate((restored["state"], restored["best"]), mesh)
        meta = ckpt.read_meta(run_dir)
        best_eval = meta.get("best_evaluation")
        log(f"[{label}] resumed from iteration {step}")
    else:
        if ckpt.latest_step(run_dir) is not None:
            raise FileExistsError(f"{run_dir} already holds checkpoints; pass --resume or choose another --out")
        runner, best_params, best_eval = init(distributed.replicate(train_key, mesh), frozen), None, None
    ckpt.save_config(run_dir, saved_config)
    iteration = int(distributed.fetch(runner.iteration))
    writer = MetricsWriter(run_dir, resume_from=iteration if resume else None)
    if iteration == 0:
        log(f"[{label}] {config.num_envs} envs, {trainer.forks_per_iteration} forks per iteration, "
            f"{cfg.num_iterations} iterations x {cfg.updates_per_iteration} updates of batch {cfg.batch_size}; "
            f"eval T_shield {threshold:g} ({threshold_source}) -> {run_dir}")

    while iteration < cfg.num_iterations:
        n = min(cfg.log_every, cfg.num_iterations - iteration)
        chunk_start = time.perf_counter()
        runner, metrics = chunk(runner, n)
        metrics = distributed.fetch(metrics)
        seconds = time.perf_counter() - chunk_start
        problem = first_non_finite(jax.tree.map(lambda x: np.asarray(x)[None], metrics), iteration, LOSS_KEYS)
        if problem:
            last = ckpt.latest_step(run_dir)
            kept = f"the last good checkpoint (iteration {last}) is kept" if last is not None else "no checkpoint was saved yet"
            raise NonFiniteError(f"[{label}] {problem.replace(' (seed index 0)', '')}; training stopped, {kept} in {run_dir}")
        iteration += n
        due_eval = iteration == cfg.num_iterations or (cfg.eval_every and iteration % cfg.eval_every == 0)
        evaluation = None
        if due_eval:
            params = runner.state.params
            eval_key = distributed.replicate(jax.random.fold_in(eval_root, iteration), mesh)
            result = evaluate(params.policy, frozen, eval_key, threshold, cfg.eval_episodes)
            evaluation = {k: float(v) for k, v in distributed.fetch(result).items()}
            if best_eval is None or _rank(evaluation) <= _rank(best_eval):
                # A host copy: the runner's buffers are donated to the next chunk and freed.
                best_params, best_eval = distributed.fetch(params), dict(evaluation, iteration=iteration)
        row = {"iteration": iteration, **{k: float(np.mean(v)) for k, v in metrics.items()},
               "safety_steps_per_second": float(np.sum(metrics["safety_steps"])) / seconds,
               "forks_per_second": trainer.forks_per_iteration * n / seconds}
        row.update({f"eval_{k}": (evaluation or {}).get(k, math.nan) for k in (
            "safety_ratio", "shielded_violations_aaa0", "shielded_violations_aaa100", "shielded_success_aaa0")})
        writer.write([row])
        log(progress_line(f"[{label}]", [
            ("it", f"{iteration}/{cfg.num_iterations}"),
            ("safety steps/s", row["safety_steps_per_second"], ".3g"),
            ("cost rate", row["safety_cost_rate"], ".3f"),
            ("vae", row["vae_loss"], ".3g"), ("q_est", row["critic_loss"], ".3g"), ("pi", row["policy_loss"], ".3g"),
            ("safety ratio", row["eval_safety_ratio"], ".2f"),
            ("shield viol AAA0/100", f"{row['eval_shielded_violations_aaa0']:.0f}/{row['eval_shielded_violations_aaa100']:.0f}"),
        ]))
        due_checkpoint = iteration == cfg.num_iterations or (cfg.checkpoint_every and iteration % cfg.checkpoint_every == 0)
        if due_checkpoint:
            ckpt.save_checkpoint(
                run_dir, iteration,
                {"state": runner, "params": runner.state.params, "best": best_params or runner.state.params},
                config=saved_config,
                metadata={"iteration": iteration, "evaluation": evaluation, "best_evaluation": best_eval,
                          "eval_threshold": threshold},
            )
    wall = time.perf_counter() - start
    ckpt.write_json_atomic(run_dir / "eval.json", {"best": best_eval, "eval_threshold": threshold,
                                                   "threshold_source": threshold_source, "wall_time_s": wall})
    log(f"[{label}] done in {wall:.1f} s; best (iteration {best_eval['iteration']}): safety ratio "
        f"{best_eval['safety_ratio']:.2f}, shielded violations AAA 0 %/100 %: "
        f"{best_eval['shielded_violations_aaa0']:.0f}/{best_eval['shielded_violations_aaa100']:.0f} "
        f"of {cfg.eval_episodes}")
    return best_eval
