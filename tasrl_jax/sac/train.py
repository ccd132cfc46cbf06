"""`run_sac`: a SAC stage (or a baseline, through its trainer) trained in chunks with I/O between.

    result = run_sac(config, "task", run_dir, resume=False)

prints a progress line per chunk of `log_every` iterations, writes metrics.csv / metrics.jsonl,
evaluates, checkpoints atomically (orbax) with config.json beside, and stops with NonFiniteError (the
last good checkpoint untouched) when a loss or parameter becomes NaN or inf. The algorithm is
tasrl_jax.sac.trainer; the shared loop pieces are tasrl_jax.driver.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

import envs_mjx
from tasrl_jax import ahead, distributed
from tasrl_jax import checkpoint as ckpt
from tasrl_jax.config import Config
from tasrl_jax.driver import (
    EVAL_FILE,
    Cadence,
    RunnerLayout,
    StageLoop,
    chunk_lengths,
    compiled,
    eval_keys,
    first_seed,
    fmt_list,
    seed_keys,
)
from tasrl_jax.progress import lane_columns, progress_line, seed_mean
from tasrl_jax.sac.state import LOSS_KEYS
from tasrl_jax.sac.trainer import SAC_STAGES, SACTrainer, make_trainer


@dataclasses.dataclass
class SACResult:
    run_dir: Path
    iteration: int
    env_steps: int
    evaluation: dict  # per-seed lists: success_rate, violation_rate, return, length
    wall_time_s: float
    compile_time_s: float


class SACStage(StageLoop):
    """A SAC trainer's seeds (vmapped; split over the devices of `layout`) in StageLoop's loop: the
    run's num_seeds seeds, each trained as `candidates` (seed i's are stack rows i*candidates … ), so
    num_seeds * candidates policies in one program."""

    def __init__(self, trainer: SACTrainer, config: Config, stage: str, run_dir: Path, layout, log,
                 candidates: int = 1):
        self.trainer, self.layout, self.compile_times = trainer, layout, []
        self.section, self.candidates = trainer.config, candidates
        self.trained = config.num_seeds * candidates
        self.train_keys, self.eval_roots = seed_keys(config, candidates)
        if layout is not None:
            self.train_keys = distributed.place(self.train_keys, layout.per_seed(self.train_keys))
        self.params_fn = jax.vmap(trainer.params)
        cfg = self.section
        super().__init__(f"{config.env}/{stage}", run_dir, trainer.run_info(config, stage), config,
                         Cadence(cfg.num_iterations, cfg.log_every, cfg.eval_every, cfg.checkpoint_every),
                         trainer.loss_keys, trainer.finite_keys, trainer.resume_sections(stage) or (stage,), log)

    def get(self, what, example, n=0):
        fn, seconds = compiled(self.trainer, what, example, n, self.layout)
        self.compile_times.append(seconds)
        return fn

    def fresh(self):
        runner = self.get("init", self.train_keys)(self.train_keys)
        for line in self.trainer.fresh_lines(runner):
            self.log(f"[{self.label}] {line}")
        return runner

    def restore(self):
        abstract = jax.eval_shape(jax.vmap(self.trainer.init), self.train_keys)
        runner = ckpt.restore_checkpoint(self.run_dir, {"state": abstract})["state"]
        layout = self.layout
        return (jax.device_put(runner) if layout is None else distributed.place(runner, layout.runner(abstract)),
                None, None)

    def chunk(self, runner, n):
        runner, metrics = self.get("chunk", runner, n)(runner)
        return runner, distributed.fetch(metrics)

    def iteration(self, runner) -> int:
        return first_seed(runner.iteration)

    def evaluate(self, runner, iteration):
        keys = eval_keys(self.eval_roots, iteration, self.candidates)
        if self.layout is not None:
            keys = distributed.place(keys, self.layout.per_seed(keys))
        params = self.params_fn(runner)
        result = distributed.fetch(self.get("evaluate", (params, keys))(params, keys))
        return {name: np.asarray(value).tolist() for name, value in result.items()}

    def rows(self, metrics, iteration, runner, seconds, n, evaluation):
        steps_per_second = self.trained * self.config.num_envs * n / seconds
        return _metric_rows(metrics, iteration, first_seed(runner.env_steps), steps_per_second, evaluation,
                            self.trained, self.loss_keys, self.config.seed, self.candidates)

    def progress(self, rows, iteration, evaluation):
        return _progress(self.label, rows, iteration, self.cadence.num_iterations, evaluation)

    def checkpoint(self, runner, iteration, evaluation, best, best_evaluation):
        metadata = {"iteration": iteration, "env_steps": first_seed(runner.env_steps), "evaluation": evaluation}
        return {"state": runner, "params": self.params_fn(runner)}, metadata

    def start_line(self):
        config, cfg = self.config, self.section
        seeds = f"{config.num_seeds} seed(s)" + (f" x {self.candidates} candidates" if self.candidates > 1 else "")
        return (f"[{self.label}] {seeds} x {config.num_envs} envs, {cfg.num_iterations} iterations "
                f"x {cfg.updates_per_iteration} updates of batch {cfg.batch_size}; warm-up "
                f"{self.trainer.warmup_iterations} iterations of random actions -> {self.run_dir}")

    def finish(self, runner, iteration, evaluation, best, best_evaluation, wall):
        cfg, total = self.section, self.cadence.num_iterations
        env_steps = first_seed(runner.env_steps)
        if iteration == total and evaluation is None:
            evaluation = self.evaluate(runner, iteration)  # resumed at the very end: report anyway
        if iteration == total:
            selected = [i * self.candidates + select_seed({k: v[i * self.candidates:(i + 1) * self.candidates]
                                                           for k, v in evaluation.items()}, cfg.objective)
                        for i in range(self.config.num_seeds)]
            ckpt.write_json_atomic(self.run_dir / EVAL_FILE, {
                "iteration": iteration,
                "env_steps": env_steps,
                "episodes_per_seed": cfg.eval_episodes,
                "policy": "deterministic (keys without prefix) and sampled (sampled_*)",
                "selected_seed": selected[0],  # of seed 0; each seed's candidate in selected_seeds
                "selected_seeds": selected,
                **evaluation,
            })
            self.log(
                f"[{self.label}] done: iteration {iteration}, {env_steps:,} env steps per seed; "
                f"{cfg.eval_episodes} episodes per seed, deterministic: success "
                f"{fmt_list(evaluation['success_rate'])}, violation {fmt_list(evaluation['violation_rate'])}; "
                f"sampled: success {fmt_list(evaluation['sampled_success_rate'])}, violation "
                f"{fmt_list(evaluation['sampled_violation_rate'])}; wall {wall:.1f} s"
            )
        return SACResult(run_dir=self.run_dir, iteration=iteration, env_steps=env_steps,
                         evaluation=evaluation or {}, wall_time_s=wall, compile_time_s=sum(self.compile_times))


def run_sac(
    config: Config,
    stage: str,
    run_dir: str | Path,
    resume: bool = False,
    stop_after: int | None = None,
    log: Callable[[str], None] = print,
    env: envs_mjx.Env | None = None,
    trainer: SACTrainer | None = None,
    mesh: Any = None,
    force_config: bool = False,
    candidates: int = 1,
) -> SACResult:
    """Train SAC stage `stage` ("task" / "adversary") of `config` into run_dir (usually runs/<env>/<stage>).

    resume: continue from the latest checkpoint in run_dir (optimiser, buffer, envs and RNG included);
    otherwise run_dir must not hold a checkpoint yet. stop_after: return after this many iterations
    in total without a final checkpoint or evaluation (what an interrupted run leaves; for tests).
    `env` replaces envs_mjx.make(config.env) (tests use small envs). `trainer`: a prebuilt trainer for
    `stage` (a SACTrainer subclass, e.g. a baseline of tasrl_jax.baselines; its run_info() says what
    config.json records and which sections a resume must match); default make_trainer(config, section).
    mesh: a tasrl_jax.distributed mesh of several devices; the seeds or, if they do not divide evenly,
    the envs are split over it (RunnerLayout). Checkpoints are host copies, loadable on any device count.
    force_config: resume even where the config differs from the saved one (StageLoop.run).
    candidates: policies trained per seed, the best of each seed's kept (SACConfig.candidates; eval.json
    "selected_seeds").
    """
    if trainer is None:
        if stage not in SAC_STAGES:
            raise ValueError(f"unknown SAC stage {stage!r}; choose one of {', '.join(SAC_STAGES)}")
        trainer = make_trainer(config, stage, env=env)
    # The stage's own env count (SACConfig.num_envs) is the run's from here on: progress lines, the
    # device split and config.json all describe what the trainer steps.
    config = dataclasses.replace(config, num_envs=trainer.num_envs)
    # Several devices: split the seeds vmapped, else the envs.
    layout = RunnerLayout.choose(config, mesh, num_seeds=config.num_seeds * candidates)
    if layout is not None and layout.split == "envs":
        trainer = dataclasses.replace(trainer, mesh=layout.mesh)
    return SACStage(trainer, config, stage, Path(run_dir), layout, log, candidates).run(resume, stop_after,
                                                                                       force_config)


def select_seed(evaluation: dict, objective: str) -> int:
    """The best of a seed's candidates by its own objective: deterministic success rate (task) or
    violation rate (adversary), ties broken by the sampled policy's, then the lowest index."""
    key = "success_rate" if objective == "reward" else "violation_rate"
    scores = list(zip(evaluation[key], evaluation["sampled_" + key]))
    return max(range(len(scores)), key=lambda i: (scores[i], -i))


def _metric_rows(
    metrics, iteration, env_steps, steps_per_second, evaluation, num_seeds, loss_keys=LOSS_KEYS,
    first_seed: int = 0, candidates: int = 1,
) -> list[dict]:
    """One row per trained policy (stack row `seed`), named by its training seed and candidate."""
    rows = []
    for seed in range(num_seeds):
        episodes = float(np.sum(metrics["episodes"][seed]))
        # ratio is used within this seed's iteration only.
        ratio = lambda key: float(np.sum(metrics[key][seed])) / episodes if episodes else math.nan  # noqa: B023
        row = {
            "iteration": iteration,
            **lane_columns(seed, first_seed, candidates),
            "env_steps": env_steps,
            "episodes": int(episodes),
            "return": ratio("return_sum"),
            "success_rate": ratio("successes"),
            "violation_rate": ratio("violations"),
        }
        for name in loss_keys:
            row[name] = float(np.mean(metrics[name][seed]))
        row["steps_per_second"] = steps_per_second
        for name in ("success_rate", "violation_rate", "return", "sampled_success_rate", "sampled_violation_rate"):
            row[f"eval_{name}"] = float(evaluation[name][seed]) if evaluation else math.nan
        rows.append(row)
    return rows


def _progress(label, rows, iteration, total, evaluation) -> str:
    mean = partial(seed_mean, rows)
    items = [
        ("it", f"{iteration}/{total}"),
        ("steps", rows[0]["env_steps"], ",d"),
        ("return", mean("return"), ".1f"),
        ("success", mean("success_rate"), ".2f"),
        ("cost", mean("violation_rate"), ".2f"),
        ("q_loss", mean("critic_loss"), ".3g"),
        ("pi_loss", mean("actor_loss"), ".3g"),
        ("alpha", mean("alpha"), ".3g"),
        ("steps/s", rows[0]["steps_per_second"], ",.0f"),
    ]
    if evaluation:
        items.append(("eval success", mean("eval_success_rate"), ".2f"))
        items.append(("eval cost", mean("eval_violation_rate"), ".2f"))
    return progress_line(f"[{label}]", items)


def ahead_builders(config: Config, stage: str, candidates: int = 1) -> tuple[list[Callable[[], Any]], Any]:
    """The programs a fresh single-device run_sac(config, stage, candidates=...) compiles, as
    tasrl_jax.ahead builders, and one seed's abstract SACParams (what later stages get from load_policy)."""
    trainer = make_trainer(config, stage)
    keys = ahead.abstract(seed_keys(config, candidates)[0])
    runner = jax.eval_shape(jax.vmap(trainer.init), keys)
    params = jax.eval_shape(jax.vmap(trainer.params), runner)
    lengths = chunk_lengths(trainer.config.num_iterations, trainer.config.log_every)
    builders = [partial(compiled, trainer, "init", keys)]
    builders += [partial(compiled, trainer, "chunk", runner, n) for n in lengths]
    builders.append(partial(compiled, trainer, "evaluate", (params, keys)))
    return builders, ahead.unbatched(params)
