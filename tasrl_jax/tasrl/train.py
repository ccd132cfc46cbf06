"""`run_safety`: Algorithm 1's stage, the SafetyTrainer trained in chunks with I/O between.

Each chunk of `log_every` iterations is one jitted scan; between chunks it checks for NaN / inf,
evaluates (π_safe alone; the shielded π_task at AAA 0 % and 100 % against T_shield), keeps the best
model, writes metrics.csv / metrics.jsonl and checkpoints. The algorithm is tasrl_jax.tasrl.trainer.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tasrl_jax import ahead, distributed
from tasrl_jax import checkpoint as ckpt
from tasrl_jax.config import config_to_dict
from tasrl_jax.driver import EVAL_FILE, Cadence, StageLoop, chunk_lengths
from tasrl_jax.progress import progress_line
from tasrl_jax.tasrl.trainer import LEARNER, LOSS_KEYS, FrozenAgents, SafetyTrainer, make_safety_trainer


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


class SafetyStage(StageLoop):
    """Algorithm 1's trainer (one seed) in StageLoop's loop, keeping the best evaluated π_safe."""

    def __init__(self, trainer: SafetyTrainer, config, run_dir: Path, frozen: FrozenAgents, record: dict,
                 threshold: float, threshold_source: str, mesh, log):
        self.trainer, self.frozen, self.mesh = trainer, frozen, mesh
        self.threshold, self.threshold_source = threshold, threshold_source
        self.programs = _programs(trainer)
        self.train_key, self.eval_root = jax.random.split(jax.random.PRNGKey(config.seed))
        cfg = config.safety
        super().__init__(f"{config.env}/safety", run_dir, record, config,
                         Cadence(cfg.num_iterations, cfg.log_every, cfg.eval_every, cfg.checkpoint_every),
                         LOSS_KEYS, resume_sections=("safety",), log=log)

    def fresh(self):
        return self.programs[0](distributed.replicate(self.train_key, self.mesh), self.frozen)

    def restore(self):
        abstract = jax.eval_shape(self.trainer.init, self.train_key, self.frozen)
        restored = ckpt.restore_checkpoint(self.run_dir, {"state": abstract, "best": abstract.state.params})
        runner, best = distributed.replicate((restored["state"], restored["best"]), self.mesh)
        return runner, best, ckpt.read_meta(self.run_dir).get("best_evaluation")

    def chunk(self, runner, n):
        runner, metrics = self.programs[1](runner, n)
        return runner, jax.tree.map(lambda x: np.asarray(x)[None], distributed.fetch(metrics))  # one seed

    def iteration(self, runner) -> int:
        return int(distributed.fetch(runner.iteration))

    def evaluate(self, runner, iteration):
        eval_key = distributed.replicate(jax.random.fold_in(self.eval_root, iteration), self.mesh)
        result = self.programs[2](runner.state.params.policy, runner.frozen, eval_key, self.threshold,
                                  self.config.safety.eval_episodes)
        return {k: float(v) for k, v in distributed.fetch(result).items()}

    def rank(self, evaluation: dict) -> tuple:
        """Lower is better: shielded violations at 0 % and 100 % AAA together, then π_safe's own
        unsafety. (Ranking 100 % AAA first once kept a model that violated in 96 of 100 unperturbed
        episodes.)"""
        return (float(evaluation["shielded_violations_aaa0"]) + float(evaluation["shielded_violations_aaa100"]),
                -float(evaluation["safety_ratio"]))

    def params(self, runner):
        return runner.state.params

    def rows(self, metrics, iteration, runner, seconds, n, evaluation):
        row = {"iteration": iteration, **{k: float(np.mean(v)) for k, v in metrics.items()},
               "safety_steps_per_second": float(np.sum(metrics["safety_steps"])) / seconds,
               "forks_per_second": self.trainer.forks_per_iteration * n / seconds}
        row.update({f"eval_{k}": (evaluation or {}).get(k, math.nan) for k in (
            "safety_ratio", "shielded_violations_aaa0", "shielded_violations_aaa100", "shielded_success_aaa0")})
        return [row]

    def progress(self, rows, iteration, evaluation):
        row = rows[0]
        return progress_line(f"[{self.label}]", [
            ("it", f"{iteration}/{self.cadence.num_iterations}"),
            ("safety steps/s", row["safety_steps_per_second"], ".3g"),
            ("cost rate", row["safety_cost_rate"], ".3f"),
            ("vae", row["vae_loss"], ".3g"), ("q_est", row["critic_loss"], ".3g"), ("pi", row["policy_loss"], ".3g"),
            ("safety ratio", row["eval_safety_ratio"], ".2f"),
            ("shield viol AAA0/100",
             f"{row['eval_shielded_violations_aaa0']:.0f}/{row['eval_shielded_violations_aaa100']:.0f}"),
        ])

    def checkpoint(self, runner, iteration, evaluation, best, best_evaluation):
        items = {"state": runner, "params": runner.state.params,
                 "best": best if best is not None else runner.state.params}
        metadata = {"iteration": iteration, "evaluation": evaluation, "best_evaluation": best_evaluation,
                    "eval_threshold": self.threshold}
        return items, metadata

    def start_line(self):
        cfg, most = self.config.safety, self.trainer.max_transitions_per_iteration
        line = (f"[{self.label}] {self.config.num_envs} envs, {self.trainer.forks_per_iteration} forks per iteration, "
                f"{cfg.num_iterations} iterations x {cfg.updates_per_iteration} updates of batch {cfg.batch_size}; "
                f"eval T_shield {self.threshold:g} ({self.threshold_source}) -> {self.run_dir}")
        if cfg.buffer_capacity < most:  # an overflow cuts the forks' first steps (docs/safety_stability.md)
            line += (f"\n[{self.label}] warning: safety.buffer_capacity {cfg.buffer_capacity} < the {most} "
                     "transitions one iteration can write; the excess is cut from the forks' first steps "
                     "(metrics: safety_steps_dropped)")
        return line

    def finish(self, runner, iteration, evaluation, best, best_evaluation, wall):
        if iteration < self.cadence.num_iterations:
            return best_evaluation  # stopped early: nothing closes
        episodes = self.config.safety.eval_episodes
        ckpt.write_json_atomic(self.run_dir / EVAL_FILE, {
            "best": best_evaluation, "last": evaluation and dict(evaluation, iteration=iteration),
            "eval_threshold": self.threshold, "threshold_source": self.threshold_source, "wall_time_s": wall})
        self.log(f"[{self.label}] done in {wall:.1f} s; best (iteration {best_evaluation['iteration']}): safety ratio "
                 f"{best_evaluation['safety_ratio']:.2f}, shielded violations AAA 0 %/100 %: "
                 f"{best_evaluation['shielded_violations_aaa0']:.0f}/"
                 f"{best_evaluation['shielded_violations_aaa100']:.0f} of {episodes}")
        if evaluation is not None and best_evaluation["iteration"] < iteration:
            self.log(f"[{self.label}] note: the kept π_safe is iteration {best_evaluation['iteration']}'s; the last "
                     f"evaluation (iteration {iteration}) ranked worse: safety ratio {evaluation['safety_ratio']:.2f}, "
                     f"shielded violations AAA 0 %/100 % {evaluation['shielded_violations_aaa0']:.0f}/"
                     f"{evaluation['shielded_violations_aaa100']:.0f} of {episodes}")
        return best_evaluation


def run_safety(config, run_dir, task, adversary, threshold: float, threshold_source: str, resume: bool = False,
               log=print, mesh=None, stop_after: int | None = None, force_config: bool = False):
    """Train π_safe (Algorithm 1) into run_dir (runs/<env>/safety) against the trained task policy
    `task` and the adversary `adversary` (tasrl_jax.runs.Policy); returns the best evaluation (dict).

    threshold: the T_shield of the training-time evaluations (which keep the best model), with where it
    came from. mesh: a tasrl_jax.distributed mesh of several devices: behaviour envs, forks and
    evaluation episodes are split over it; parameters, optimiser states and D_safe are replicated.
    stop_after: return after this many iterations in total (what an interrupted run leaves; for tests);
    force_config: resume even where the config differs from the saved one (StageLoop.run)."""
    frozen = distributed.replicate(jax.device_put(FrozenAgents(task=task.params, adversary=adversary.params)), mesh)
    trainer = make_safety_trainer(config, mesh=mesh)
    record = {"learner": LEARNER, "stage": "safety", "config": config_to_dict(config),
              "task_dir": str(task.path), "adversary_dir": str(adversary.path)}
    stage = SafetyStage(trainer, config, Path(run_dir), frozen, record, threshold, threshold_source, mesh, log)
    return stage.run(resume, stop_after, force_config)
