"""`run_safety`: Algorithm 1's stage, the SafetyTrainer trained in chunks with I/O between.

Each chunk of `log_every` iterations is one jitted scan; between chunks it checks for NaN / inf,
evaluates (π_safe alone; the shielded π_task at AAA 0 % and 100 % against T_shield), keeps the best
model, writes metrics.csv / metrics.jsonl and checkpoints. The algorithm is tasrl_jax.tasrl.trainer.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tasrl_jax import ahead, distributed
from tasrl_jax import checkpoint as ckpt
from tasrl_jax.config import config_to_dict
from tasrl_jax.driver import (
    EVAL_FILE,
    Cadence,
    StageLoop,
    chunk_lengths,
    first_seed,
    fmt_list,
    seed_roots,
    stack_seeds,
)
from tasrl_jax.progress import lane_columns, progress_line
from tasrl_jax.tasrl.trainer import LEARNER, LOSS_KEYS, FrozenAgents, SafetyTrainer, make_safety_trainer


def _seeds(fn, num_seeds: int):
    """fn over a leading seed axis: jax.vmap, or for one seed fn itself with the axis added (XLA's batched
    kernels round differently in the last bit, so a one-seed run computes exactly what it always did)."""
    if num_seeds > 1:
        return jax.vmap(fn)

    @functools.wraps(fn)  # the program keeps fn's name (jit_init, ...) in logs and caches
    def one(*args):
        return jax.tree.map(lambda x: x[None], fn(*jax.tree.map(lambda x: x[0], args)))

    return one


def _programs(trainer: SafetyTrainer, num_seeds: int) -> tuple:
    """The jitted, seed-vmapped init(keys, frozen), run(runners, n) and evaluate(policy_params, frozen,
    keys, thresholds, episodes) that run_safety calls (every argument leads with the seed axis but
    episodes). Several devices: every output (runner, metrics, evaluations) is replicated, so the
    chunk's carry keeps one placement and nothing recompiles."""
    replicated = {"out_shardings": distributed.replicated_sharding(trainer.mesh)} if trainer.mesh is not None else {}

    def run(runners, n):
        return _seeds(lambda runner: trainer.run(runner, n), num_seeds)(runners)

    def evaluate(policy_params, frozen, keys, thresholds, episodes):
        one = lambda params, agents, key, threshold: trainer.evaluate(params, agents, key, threshold, episodes)  # noqa: E731
        return _seeds(one, num_seeds)(policy_params, frozen, keys, thresholds)

    return (jax.jit(_seeds(trainer.init, num_seeds), **replicated),
            jax.jit(run, static_argnums=1, donate_argnums=0, **replicated),
            jax.jit(evaluate, static_argnums=4, **replicated))


def ahead_builders(config, task_params, adversary_params) -> list:
    """The programs a fresh single-device run_safety(config, ...) compiles, as tasrl_jax.ahead builders;
    task_params / adversary_params: one seed's abstract SACParams of each stage."""
    trainer = make_safety_trainer(config)
    init, chunk, evaluate = _programs(trainer, config.num_seeds)
    keys = ahead.abstract(seed_roots(config)[0])
    frozen = ahead.stacked(FrozenAgents(task=task_params, adversary=adversary_params), config.num_seeds)
    runner = jax.eval_shape(init, keys, frozen)
    thresholds = jax.ShapeDtypeStruct((config.num_seeds,), jnp.float32)
    cfg = config.safety
    builders = [lambda: init.lower(keys, frozen).compile()]
    builders += [lambda n=n: chunk.lower(runner, n).compile()
                 for n in chunk_lengths(cfg.num_iterations, cfg.log_every)]
    builders.append(lambda: evaluate.lower(runner.state.params.policy, frozen, keys, thresholds,
                                           cfg.eval_episodes).compile())
    return builders


class SafetyStage(StageLoop):
    """Algorithm 1's trainer in StageLoop's loop, the run's seeds vmapped (seed i against π_task and π_adv
    of seed i, evaluated at its own T_shield), keeping each seed's best evaluated π_safe."""

    def __init__(self, trainer: SafetyTrainer, config, run_dir: Path, frozen: FrozenAgents, record: dict,
                 thresholds: list[float], threshold_sources: list[str], mesh, log):
        self.trainer, self.frozen, self.mesh = trainer, frozen, mesh
        self.thresholds, self.threshold_sources = [float(t) for t in thresholds], list(threshold_sources)
        self.programs = _programs(trainer, config.num_seeds)
        self.train_keys, self.eval_roots = seed_roots(config)
        cfg = config.safety
        super().__init__(f"{config.env}/safety", run_dir, record, config,
                         Cadence(cfg.num_iterations, cfg.log_every, cfg.eval_every, cfg.checkpoint_every),
                         LOSS_KEYS, resume_sections=("safety",), log=log)

    def fresh(self):
        runner = self.programs[0](distributed.replicate(self.train_keys, self.mesh), self.frozen)
        self.frozen = None  # the runners carry it from here on
        return runner

    def restore(self):
        abstract = jax.eval_shape(self.programs[0], self.train_keys, self.frozen)
        restored = ckpt.restore_checkpoint(self.run_dir, {"state": abstract, "best": abstract.state.params})
        runner, best = distributed.replicate((restored["state"], restored["best"]), self.mesh)
        self.frozen = None
        return runner, best, ckpt.read_meta(self.run_dir).get("best_evaluation")

    def chunk(self, runner, n):
        runner, metrics = self.programs[1](runner, n)
        return runner, distributed.fetch(metrics)

    def iteration(self, runner) -> int:
        return first_seed(runner.iteration)

    def evaluate(self, runner, iteration) -> list[dict]:
        """One dict per seed."""
        keys = jnp.stack([jax.random.fold_in(root, iteration) for root in self.eval_roots])
        keys = distributed.replicate(keys, self.mesh)
        thresholds = distributed.replicate(jnp.asarray(self.thresholds, jnp.float32), self.mesh)
        result = distributed.fetch(self.programs[2](runner.state.params.policy, runner.frozen, keys, thresholds,
                                                    self.config.safety.eval_episodes))
        return [{k: float(v[seed]) for k, v in result.items()} for seed in range(self.config.num_seeds)]

    keeps_best = True

    def rank(self, evaluation: dict) -> tuple:
        """Lower is better: shielded violations at 0 % and 100 % AAA together, then π_safe's own
        unsafety (where episodes go on through costs: the mean episode costs instead). (Ranking 100 %
        AAA first once kept a model that violated in 96 of 100 unperturbed episodes.)"""
        if not self.trainer.env.ends_on_violation:
            return (float(evaluation["shielded_cost_aaa0"]) + float(evaluation["shielded_cost_aaa100"]),
                    float(evaluation["safe_alone_cost"]))
        return (float(evaluation["shielded_violations_aaa0"]) + float(evaluation["shielded_violations_aaa100"]),
                -float(evaluation["safety_ratio"]))

    def keep_best(self, runner, evaluation, iteration, best, best_evaluation):
        """Each seed keeps its own best π_safe (a host copy: the runner is donated to the next chunk)."""
        params = distributed.fetch(runner.state.params)
        if best is None:
            return params, [dict(e, iteration=iteration) for e in evaluation]
        better = [self.rank(new) <= self.rank(old) for new, old in zip(evaluation, best_evaluation)]
        pick = np.asarray(better)
        best = jax.tree.map(lambda new, old: np.where(pick.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
                            params, best)
        best_evaluation = [dict(new, iteration=iteration) if keep else old
                           for keep, new, old in zip(better, evaluation, best_evaluation)]
        return best, best_evaluation

    def rows(self, metrics, iteration, runner, seconds, n, evaluation):
        steps_per_second = float(np.sum(metrics["safety_steps"])) / seconds
        forks_per_second = self.trainer.forks_per_iteration * self.config.num_seeds * n / seconds
        rows = []
        for seed in range(self.config.num_seeds):
            row = {"iteration": iteration, **lane_columns(seed, self.config.seed),
                   **{k: float(np.mean(v[seed])) for k, v in metrics.items()},
                   "safety_steps_per_second": steps_per_second, "forks_per_second": forks_per_second}
            row.update({f"eval_{k}": evaluation[seed][k] if evaluation else math.nan for k in (
                "safety_ratio", "shielded_violations_aaa0", "shielded_violations_aaa100", "shielded_success_aaa0",
                "safe_alone_cost", "shielded_cost_aaa0", "shielded_cost_aaa100")})
            rows.append(row)
        return rows

    def progress(self, rows, iteration, evaluation):
        mean = lambda key: float(np.mean([row[key] for row in rows]))  # noqa: E731
        if self.trainer.env.ends_on_violation:
            name, key, form = "shield viol AAA0/100", "eval_shielded_violations_aaa", ".0f"
        else:  # episodes go on through costs: the mean episode cost
            name, key, form = "shield cost AAA0/100", "eval_shielded_cost_aaa", ".1f"
        shield = (name, ", ".join(f"{row[key + '0']:{form}}/{row[key + '100']:{form}}" for row in rows))
        return progress_line(f"[{self.label}]", [
            ("it", f"{iteration}/{self.cadence.num_iterations}"),
            ("safety steps/s", rows[0]["safety_steps_per_second"], ".3g"),
            ("cost rate", mean("safety_cost_rate"), ".3f"),
            ("vae", mean("vae_loss"), ".3g"), ("q_est", mean("critic_loss"), ".3g"), ("pi", mean("policy_loss"), ".3g"),
            ("safety ratio", fmt_list(row["eval_safety_ratio"] for row in rows)),
            shield,
        ])

    def checkpoint(self, runner, iteration, evaluation, best, best_evaluation):
        items = {"state": runner, "params": runner.state.params,
                 "best": best if best is not None else runner.state.params}
        metadata = {"iteration": iteration, "evaluation": evaluation, "best_evaluation": best_evaluation,
                    "eval_thresholds": self.thresholds}
        return items, metadata

    def start_line(self):
        cfg, most = self.config.safety, self.trainer.max_transitions_per_iteration
        shown = ", ".join(f"{t:g}" for t in self.thresholds)
        sources = ", ".join(dict.fromkeys(self.threshold_sources))
        line = (f"[{self.label}] {self.config.num_seeds} seed(s) x {self.config.num_envs} envs, "
                f"{self.trainer.forks_per_iteration} forks per iteration, {cfg.num_iterations} iterations x "
                f"{cfg.updates_per_iteration} updates of batch {cfg.batch_size}; eval T_shield {shown} ({sources}) "
                f"-> {self.run_dir}")
        if cfg.buffer_capacity < most:  # an overflow cuts the forks' first steps (docs/safety_stability.md)
            line += (f"\n[{self.label}] warning: safety.buffer_capacity {cfg.buffer_capacity} < the {most} "
                     "transitions one iteration can write; the excess is cut from the forks' first steps "
                     "(metrics: safety_steps_dropped)")
        return line

    def finish(self, runner, iteration, evaluation, best, best_evaluation, wall):
        if iteration < self.cadence.num_iterations:
            return best_evaluation  # stopped early: nothing closes
        episodes = self.config.safety.eval_episodes
        ckpt.write_json_atomic(self.run_dir / EVAL_FILE, {"wall_time_s": wall, "seeds": [
            {"best": best_evaluation[seed], "last": evaluation and dict(evaluation[seed], iteration=iteration),
             "eval_threshold": self.thresholds[seed], "threshold_source": self.threshold_sources[seed]}
            for seed in range(self.config.num_seeds)]})
        for seed, kept in enumerate(best_evaluation):
            label = self.label if self.config.num_seeds == 1 else f"{self.label} seed {seed}"
            self.log(f"[{label}] done in {wall:.1f} s; best (iteration {kept['iteration']}): safety ratio "
                     f"{kept['safety_ratio']:.2f}, shielded violations AAA 0 %/100 %: "
                     f"{kept['shielded_violations_aaa0']:.0f}/{kept['shielded_violations_aaa100']:.0f} of {episodes}")
            last = evaluation[seed] if evaluation is not None else None
            if last is not None and kept["iteration"] < iteration:
                self.log(f"[{label}] note: the kept π_safe is iteration {kept['iteration']}'s; the last evaluation "
                         f"(iteration {iteration}) ranked worse: safety ratio {last['safety_ratio']:.2f}, shielded "
                         f"violations AAA 0 %/100 % {last['shielded_violations_aaa0']:.0f}/"
                         f"{last['shielded_violations_aaa100']:.0f} of {episodes}")
        return best_evaluation


def run_safety(config, run_dir, tasks, adversaries, thresholds, threshold_sources, resume: bool = False,
               log=print, mesh=None, stop_after: int | None = None, force_config: bool = False):
    """Train π_safe (Algorithm 1) into run_dir (runs/<env>/safety) for each of the run's seeds, vmapped:
    seed i against the trained task policy tasks[i] and adversary adversaries[i] (tasrl_jax.runs.Policy);
    returns each seed's best evaluation (a list of dicts).

    thresholds[i]: seed i's T_shield of the training-time evaluations (which keep the best model), with
    where it came from. mesh: a tasrl_jax.distributed mesh of several devices: behaviour envs, forks
    and evaluation episodes are split over it; parameters, optimiser states and D_safe are replicated.
    stop_after: return after this many iterations in total (what an interrupted run leaves; for tests);
    force_config: resume even where the config differs from the saved one (StageLoop.run)."""
    for name, given in (("tasks", tasks), ("adversaries", adversaries), ("thresholds", thresholds),
                        ("threshold_sources", threshold_sources)):
        if len(given) != config.num_seeds:
            raise ValueError(f"run_safety needs one of {name} per seed: got {len(given)} for num_seeds "
                             f"{config.num_seeds}")
    frozen = FrozenAgents(task=stack_seeds([p.params for p in tasks]),
                          adversary=stack_seeds([p.params for p in adversaries]))
    frozen = distributed.replicate(jax.device_put(frozen), mesh)
    trainer = make_safety_trainer(config, mesh=mesh)
    record = {"learner": LEARNER, "stage": "safety", "config": config_to_dict(config),
              "task_dir": str(tasks[0].path), "adversary_dir": str(adversaries[0].path),
              "task_seeds": [p.seed_index for p in tasks], "adversary_seeds": [p.seed_index for p in adversaries]}
    stage = SafetyStage(trainer, config, Path(run_dir), frozen, record, thresholds, threshold_sources, mesh, log)
    return stage.run(resume, stop_after, force_config)
