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
import time
from functools import partial
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

import envs_mjx
from tasrl_jax import ahead
from tasrl_jax import checkpoint as ckpt
from tasrl_jax import distributed
from tasrl_jax.config import Config, SACConfig
from tasrl_jax.driver import (NonFiniteError, RunnerLayout, check_resume_config, chunk_lengths, compiled,
                              first_non_finite, first_seed, fmt_list, seed_keys)
from tasrl_jax.progress import MetricsWriter, progress_line
from tasrl_jax.sac.trainer import LOSS_KEYS, SAC_STAGES, Runner, SACTrainer, make_trainer


@dataclasses.dataclass
class SACResult:
    run_dir: Path
    iteration: int
    env_steps: int
    evaluation: dict  # per-seed lists: success_rate, violation_rate, return, length
    wall_time_s: float
    compile_time_s: float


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
    """
    if trainer is None:
        if stage not in SAC_STAGES:
            raise ValueError(f"unknown SAC stage {stage!r}; choose one of {', '.join(SAC_STAGES)}")
        trainer = make_trainer(config, stage, env=env)
    # The stage's own env count (SACConfig.num_envs) is the run's from here on: progress lines, the
    # device split and config.json all describe what the trainer steps.
    config = dataclasses.replace(config, num_envs=trainer.num_envs)
    if not distributed.is_primary():
        log = lambda _line: None  # one progress line per run, not per process
    run_dir = Path(run_dir)
    sac_config: SACConfig = trainer.config
    run_info = trainer.run_info(config, stage)
    label = f"{config.env}/{stage}"
    start = time.perf_counter()

    train_keys, eval_root = seed_keys(config)
    compile_times: list[float] = []

    # Several devices: split the seeds actually vmapped (train_keys), else the envs.
    layout = RunnerLayout.choose(config, mesh, num_seeds=len(train_keys))
    if layout is not None and layout.split == "envs":
        trainer = dataclasses.replace(trainer, mesh=layout.mesh)
    if layout is not None:
        train_keys = distributed.place(train_keys, layout.per_seed(train_keys))

    def get(what, example, n=0):
        fn, seconds = compiled(trainer, what, example, n, layout)
        compile_times.append(seconds)
        return fn

    if resume:
        step = ckpt.latest_step(run_dir)
        if step is None:
            raise ckpt.CheckpointError(f"nothing to resume: no complete checkpoint in {run_dir / ckpt.CHECKPOINTS}")
        check_resume_config(ckpt.load_config_dict(run_dir), config, stage, run_dir, run_info["learner"],
                            trainer.resume_sections(stage) or (stage,))
        abstract = jax.eval_shape(jax.vmap(trainer.init), train_keys)
        runner = ckpt.restore_checkpoint(run_dir, {"state": abstract})["state"]
        runner = jax.device_put(runner) if layout is None else distributed.place(runner, layout.runner(abstract))
        log(f"[{label}] resumed from {ckpt.checkpoint_dir(run_dir, step)} (iteration {step})")
    else:
        if ckpt.latest_step(run_dir) is not None:
            raise FileExistsError(
                f"{run_dir} already holds checkpoints; pass --resume to continue it or choose another --out"
            )
        runner = get("init", train_keys)(train_keys)
    ckpt.save_config(run_dir, run_info)
    iteration = first_seed(runner.iteration)
    writer = MetricsWriter(run_dir, resume_from=iteration if resume else None)
    params_fn = jax.vmap(trainer.params)

    def evaluate(runner: Runner, at_iteration: int) -> dict:
        keys = jax.random.split(jax.random.fold_in(eval_root, at_iteration), config.num_seeds)
        if layout is not None:
            keys = distributed.place(keys, layout.per_seed(keys))
        params = params_fn(runner)
        result = distributed.fetch(get("evaluate", (params, keys))(params, keys))
        return {name: np.asarray(value).tolist() for name, value in result.items()}

    def save(runner: Runner, at_iteration: int, evaluation: dict | None) -> None:
        ckpt.save_checkpoint(
            run_dir,
            at_iteration,
            {"state": runner, "params": params_fn(runner)},
            config=run_info,
            metadata={
                "iteration": at_iteration,
                "env_steps": first_seed(runner.env_steps),
                "evaluation": evaluation,
            },
        )

    total = sac_config.num_iterations
    last_target = total if stop_after is None else min(total, stop_after)
    evaluation: dict | None = None
    if iteration == 0:
        log(
            f"[{label}] {config.num_seeds} seed(s) x {config.num_envs} envs, {total} iterations x "
            f"{sac_config.updates_per_iteration} updates of batch {sac_config.batch_size}; "
            f"warm-up {trainer.warmup_iterations} iterations of random actions -> {run_dir}"
        )
    while iteration < last_target:
        n = min(sac_config.log_every, last_target - iteration)
        fn = get("chunk", runner, n)
        chunk_start = time.perf_counter()
        runner, metrics = fn(runner)
        metrics = distributed.fetch(metrics)
        seconds = time.perf_counter() - chunk_start
        problem = first_non_finite(metrics, iteration, trainer.loss_keys, trainer.finite_keys)
        if problem:
            last = ckpt.latest_step(run_dir)
            kept = f"the last good checkpoint (iteration {last}) is kept" if last is not None else "no checkpoint was saved yet"
            raise NonFiniteError(f"[{label}] {problem}; training stopped, {kept} in {run_dir}")
        iteration += n
        env_steps = first_seed(runner.env_steps)
        steps_per_second = config.num_seeds * config.num_envs * n / seconds
        due_eval = iteration == total or (sac_config.eval_every and iteration % sac_config.eval_every == 0)
        evaluation = evaluate(runner, iteration) if due_eval else None
        rows = _metric_rows(
            metrics, iteration, env_steps, steps_per_second, evaluation, config.num_seeds, trainer.loss_keys
        )
        writer.write(rows)
        log(_progress(label, rows, iteration, total, evaluation))
        due_checkpoint = iteration == total or (
            sac_config.checkpoint_every and iteration % sac_config.checkpoint_every == 0
        )
        if due_checkpoint:
            save(runner, iteration, evaluation)

    wall = time.perf_counter() - start
    if iteration == total and evaluation is None:
        evaluation = evaluate(runner, iteration)  # resumed at the very end: report anyway
    if iteration == total:
        ckpt.write_json_atomic(
            run_dir / "eval.json",
            {
                "iteration": iteration,
                "env_steps": first_seed(runner.env_steps),
                "episodes_per_seed": sac_config.eval_episodes,
                "policy": "deterministic (keys without prefix) and sampled (sampled_*)",
                "selected_seed": select_seed(evaluation, sac_config.objective),
                **evaluation,
            },
        )
        log(
            f"[{label}] done: iteration {iteration}, {first_seed(runner.env_steps):,} env steps per seed; "
            f"{sac_config.eval_episodes} episodes per seed, deterministic: success "
            f"{fmt_list(evaluation['success_rate'])}, violation {fmt_list(evaluation['violation_rate'])}; "
            f"sampled: success {fmt_list(evaluation['sampled_success_rate'])}, violation "
            f"{fmt_list(evaluation['sampled_violation_rate'])}; wall {wall:.1f} s"
        )
    return SACResult(
        run_dir=run_dir,
        iteration=iteration,
        env_steps=first_seed(runner.env_steps),
        evaluation=evaluation or {},
        wall_time_s=wall,
        compile_time_s=sum(compile_times),
    )


def select_seed(evaluation: dict, objective: str) -> int:
    """The best seed of a multi-seed run by its own objective: deterministic success rate (task) or
    violation rate (adversary), ties broken by the sampled policy's, then the lowest index."""
    key = "success_rate" if objective == "reward" else "violation_rate"
    scores = list(zip(evaluation[key], evaluation["sampled_" + key]))
    return max(range(len(scores)), key=lambda i: (scores[i], -i))


def _metric_rows(
    metrics, iteration, env_steps, steps_per_second, evaluation, num_seeds, loss_keys=LOSS_KEYS
) -> list[dict]:
    rows = []
    for seed in range(num_seeds):
        episodes = float(np.sum(metrics["episodes"][seed]))
        ratio = (lambda key: float(np.sum(metrics[key][seed])) / episodes) if episodes else (lambda key: math.nan)
        row = {
            "iteration": iteration,
            "seed": seed,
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
    mean = lambda key: float(np.nanmean([row[key] for row in rows])) if any(
        math.isfinite(row[key]) for row in rows
    ) else math.nan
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


def ahead_builders(config: Config, stage: str) -> tuple[list[Callable[[], Any]], Any]:
    """The programs a fresh single-device run_sac(config, stage) compiles, as tasrl_jax.ahead builders,
    and one seed's abstract SACParams (what later stages get from load_policy)."""
    trainer = make_trainer(config, stage)
    keys = ahead.abstract(seed_keys(config)[0])
    runner = jax.eval_shape(jax.vmap(trainer.init), keys)
    params = jax.eval_shape(jax.vmap(trainer.params), runner)
    lengths = chunk_lengths(trainer.config.num_iterations, trainer.config.log_every)
    builders = [partial(compiled, trainer, "init", keys)]
    builders += [partial(compiled, trainer, "chunk", runner, n) for n in lengths]
    builders.append(partial(compiled, trainer, "evaluate", (params, keys)))
    return builders, ahead.unbatched(params)
