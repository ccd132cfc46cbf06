"""`run_onpolicy`: TRPO, CPO or PPO-Lagrangian trained in the one driver loop (tasrl_jax.driver.StageLoop).

    python train.py --env nav1 --algo trpo              # -> runs/nav1/trpo/ (cpo, ppo_lag likewise)
    result = run_onpolicy(config, "trpo", "runs/nav1/trpo")

The config section of the algorithm's name (`trpo`, `cpo`, `ppo_lag`: OnPolicyConfig) sets the learner;
seeds are vmapped (config.num_seeds, each its own key), and the runner checkpointed whole, so the
running observation statistics resume with it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

import envs_mjx
from tasrl_jax import checkpoint as ckpt
from tasrl_jax.config_io import config_to_dict
from tasrl_jax.driver import EVAL_FILE, Cadence, StageLoop, eval_keys, first_seed, fmt_list, seed_keys
from tasrl_jax.onpolicy.config import ONPOLICY_ALGORITHMS
from tasrl_jax.onpolicy.trainer import EPISODE_KEYS, OnPolicyTrainer, make_onpolicy_trainer
from tasrl_jax.progress import lane_columns, progress_line, seed_mean

LEARNER = "onpolicy"
LOSS_KEYS = ("value_loss", "kl", "episode_cost_estimate")


@dataclasses.dataclass
class OnPolicyResult:
    run_dir: Path
    iteration: int
    env_steps: int
    evaluation: dict  # per-seed lists
    wall_time_s: float


class OnPolicyStage(StageLoop):
    """An on-policy trainer's seeds, vmapped, in the driver's loop."""

    def __init__(self, trainer: OnPolicyTrainer, config: Any, algo: str, run_dir: Path, log):
        self.trainer, self.section, self.algo = trainer, trainer.config, algo
        self.train_keys, self.eval_roots = seed_keys(config)
        self._init = jax.jit(jax.vmap(trainer.init))
        self._evaluate = jax.jit(jax.vmap(trainer.evaluate))
        self._chunks: dict[int, Callable] = {}
        cfg = self.section
        record = {"learner": LEARNER, "stage": algo, "algo": algo, "section": algo, "config": config_to_dict(config)}
        super().__init__(f"{config.env}/{algo}", run_dir, record, config,
                         Cadence(cfg.num_iterations, cfg.log_every, cfg.eval_every, cfg.checkpoint_every),
                         LOSS_KEYS, ("params",), (algo,), log)

    def fresh(self):
        return self._init(self.train_keys)

    def restore(self):
        abstract = jax.eval_shape(jax.vmap(self.trainer.init), self.train_keys)
        return jax.device_put(ckpt.restore_checkpoint(self.run_dir, {"state": abstract})["state"]), None, None

    def chunk(self, runner, n):
        if n not in self._chunks:
            self._chunks[n] = jax.jit(jax.vmap(lambda r: self.trainer.run(r, n)), donate_argnums=0)
        runner, metrics = self._chunks[n](runner)
        metrics = jax.device_get(metrics)
        metrics["finite/params"] = metrics.pop("finite")
        return runner, metrics

    def iteration(self, runner) -> int:
        return first_seed(runner.iteration)

    def evaluate(self, runner, iteration):
        keys = eval_keys(self.eval_roots, iteration)
        result = jax.device_get(self._evaluate(runner, keys))
        return {name: np.asarray(value).tolist() for name, value in result.items()}

    def rows(self, metrics, iteration, runner, seconds, n, evaluation):
        env_steps = first_seed(runner.env_steps)
        per_iteration = self.section.num_envs * self.section.steps_per_iteration
        rows = []
        for seed in range(self.config.num_seeds):
            episodes = float(np.sum(metrics["episodes"][seed]))
            # ratio is used within this seed's iteration only.
            ratio = lambda key: float(np.sum(metrics[key][seed])) / episodes if episodes else math.nan  # noqa: B023
            row = {"iteration": iteration, **lane_columns(seed, self.config.seed), "env_steps": env_steps,
                   "episodes": int(episodes),
                   "return": ratio("return_sum"), "cost": ratio("cost_sum"), "success_rate": ratio("successes"),
                   "violation_rate": ratio("violations")}
            for name, values in metrics.items():
                if name not in EPISODE_KEYS and not name.startswith("finite/"):
                    row[name] = float(np.mean(values[seed]))
            row["steps_per_second"] = self.config.num_seeds * per_iteration * n / seconds
            for name in ("success_rate", "violation_rate", "return", "cost"):
                row[f"eval_{name}"] = float(evaluation[name][seed]) if evaluation else math.nan
            rows.append(row)
        return rows

    def progress(self, rows, iteration, evaluation):
        mean = functools.partial(seed_mean, rows)
        items = [("it", f"{iteration}/{self.cadence.num_iterations}"), ("steps", rows[0]["env_steps"], ",d"),
                 ("return", mean("return"), ".1f"), ("cost", mean("cost"), ".2f"),
                 ("success", mean("success_rate"), ".2f"), ("kl", mean("kl"), ".2g"),
                 ("steps/s", rows[0]["steps_per_second"], ",.0f")]
        if evaluation:
            items += [("eval success", mean("eval_success_rate"), ".2f"), ("eval cost", mean("eval_cost"), ".2f")]
        return progress_line(f"[{self.label}]", items)

    def checkpoint(self, runner, iteration, evaluation, best, best_evaluation):
        metadata = {"iteration": iteration, "env_steps": first_seed(runner.env_steps), "evaluation": evaluation}
        return {"state": runner, "params": jax.vmap(self.trainer.policy_params)(runner)}, metadata

    def start_line(self):
        cfg = self.section
        return (f"[{self.label}] {self.config.num_seeds} seed(s) x {cfg.num_envs} envs x {cfg.steps_per_iteration} "
                f"steps per iteration, {cfg.num_iterations} iterations -> {self.run_dir}")

    def finish(self, runner, iteration, evaluation, best, best_evaluation, wall):
        env_steps = first_seed(runner.env_steps)
        if iteration == self.cadence.num_iterations:
            evaluation = evaluation or self.evaluate(runner, iteration)
            ckpt.write_json_atomic(self.run_dir / EVAL_FILE, {
                "iteration": iteration, "env_steps": env_steps, "episodes_per_seed": self.section.eval_episodes,
                "policy": "deterministic (clipped mean; keys without prefix) and sampled (sampled_*)", **evaluation})
            self.log(f"[{self.label}] done: iteration {iteration}, {env_steps:,} env steps per seed; deterministic: "
                     f"success {fmt_list(evaluation['success_rate'])}, episode cost {fmt_list(evaluation['cost'])}; "
                     f"wall {wall:.1f} s")
        return OnPolicyResult(self.run_dir, iteration, env_steps, evaluation or {}, wall)


def run_onpolicy(config: Any, algo: str, run_dir, resume: bool = False, stop_after: int | None = None,
                 log: Callable[[str], None] = print, env: envs_mjx.Env | None = None, mesh=None,
                 force_config: bool = False) -> OnPolicyResult:
    """Train config.<algo> (TRPO, CPO or PPO-Lag) on config.env into run_dir (runs/<env>/<algo>); resume,
    stop_after and force_config as for run_sac. One device: `mesh` must be None or a single device."""
    if algo not in ONPOLICY_ALGORITHMS:
        raise ValueError(f"unknown on-policy algorithm {algo!r}; choose one of {', '.join(ONPOLICY_ALGORITHMS)}")
    if mesh is not None and mesh.devices.size > 1:
        raise ValueError(f"--algo {algo} runs on one device; got --devices {mesh.devices.size}")
    trainer = make_onpolicy_trainer(getattr(config, algo), env or envs_mjx.make(config.env))
    return OnPolicyStage(trainer, config, algo, Path(run_dir), log).run(resume, stop_after, force_config)
