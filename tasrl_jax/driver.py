"""The one training driver: the Python loop around a jitted trainer, and the pieces every stage shares.

A trainer (tasrl_jax.sac.trainer.SACTrainer and its baselines, tasrl_jax.tasrl.trainer.SafetyTrainer)
is pure: `init(...)`, `run(runner, n)`, `evaluate(...)`. `StageLoop` calls it in chunks and does the I/O
around it: resume, NaN stop, evaluation cadence, best-keeping, atomic checkpoints, metrics, progress.
Beside it: the keys of each seed, where seeds live on several devices (`RunnerLayout`), compiled
programs cached per process (`compiled`) and the resume check against the saved config.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import threading
import time
from functools import partial
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from tasrl_jax import checkpoint as ckpt
from tasrl_jax import distributed
from tasrl_jax.config_io import config_to_dict
from tasrl_jax.progress import MetricsWriter

EVAL_FILE = "eval.json"  # in a stage folder: the closing evaluation, written last (the stage finished)
# Config fields of a learner section that may change when a run is resumed (they do not change what
# is computed so far).
RESUMABLE_CHANGES = ("num_iterations", "checkpoint_every", "eval_every", "eval_episodes")
# Fields that change how a finished stage was reported, not what it computed: a finished stage is reused
# with other values of these without a word.
REPORTING_KEYS = ("log_every", "checkpoint_every", "eval_every", "eval_episodes")


class ResumeError(ValueError):
    """A run cannot be resumed with this config (it differs from the saved one where it matters)."""


class NonFiniteError(FloatingPointError):
    """A loss or parameter became NaN or inf; the message names the iteration and the quantity."""


class Interrupted(Exception):
    """SIGTERM or SIGINT stopped a stage at a chunk boundary, after a checkpoint; the message says how
    to resume."""


@contextlib.contextmanager
def stop_requests():
    """A list that SIGTERM / SIGINT append their signal's name to while the block runs (the main
    thread only; elsewhere the signals keep their handlers): the loop stops at the next chunk boundary
    instead of dying mid-chunk with nothing saved. A second Ctrl-C stops at once."""
    requests: list[str] = []
    if threading.current_thread() is not threading.main_thread():
        yield requests
        return
    handled = (signal.SIGTERM, signal.SIGINT)
    previous = {number: signal.getsignal(number) for number in handled}

    def request(number, _frame):
        if requests and number == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: stop now, the last checkpoint stays
        requests.append(signal.Signals(number).name)

    for number in handled:
        signal.signal(number, request)
    try:
        yield requests
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def stack_seeds(trees):
    """Several seeds' pytrees (their parameters) stacked on a leading seed axis, as every stage runs them."""
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def seed_roots(config: Any) -> tuple[jax.Array, jax.Array]:
    """(train roots (num_seeds, 2), eval roots (num_seeds, 2)). Seed i of a run is the run of seed
    config.seed + i alone, in every stage: its keys are split from PRNGKey(seed + i) as that run splits
    them, so `--seeds N` vmaps N one-seed runs into one program. (The driver reads a Config by its
    fields only, so the schema can name learners whose stages use this driver.)"""
    roots = jnp.stack([jax.random.split(jax.random.PRNGKey(config.seed + i)) for i in range(config.num_seeds)])
    return roots[:, 0], roots[:, 1]


def seed_keys(config: Any, candidates: int = 1) -> tuple[jax.Array, jax.Array]:
    """(train keys (num_seeds * candidates, 2), eval roots (num_seeds, 2)): each seed's train root split
    into its `candidates` (SACConfig.candidates; seed i's are rows i*candidates ... (i+1)*candidates-1)."""
    train, evaluation = seed_roots(config)
    return jax.vmap(lambda key: jax.random.split(key, candidates))(train).reshape(-1, 2), evaluation


def eval_keys(eval_roots: jax.Array, iteration: int, candidates: int = 1) -> jax.Array:
    """The evaluation keys (num_seeds * candidates, 2) at `iteration`, in seed_keys' order."""
    return jnp.concatenate([jax.random.split(jax.random.fold_in(key, iteration), candidates) for key in eval_roots])


@dataclasses.dataclass(frozen=True)
class RunnerLayout:
    """Where seed-vmapped runners (leaves (num_seeds, ...)) live on a mesh of several devices.

    split "seeds": every leaf split along the seed axis, so each device trains whole seeds and nothing
    is communicated; chosen when num_seeds divides evenly over the devices. split "envs": the env
    batch (env states, observations, running returns; axis 1) split and the learner state, replay
    buffer and keys replicated: each device steps its envs, the buffer gathers every transition and
    the gradient steps run replicated (the same math as on one device).
    """

    mesh: Any
    split: str  # "seeds" | "envs"

    @staticmethod
    def choose(config: Any, mesh: Any, num_seeds: int | None = None) -> "RunnerLayout | None":
        """None for one device; "seeds" if the seeds vmapped (num_seeds, default config.num_seeds)
        divide evenly, else "envs" (DeviceError if neither)."""
        n = distributed.mesh_size(mesh)
        num_seeds = config.num_seeds if num_seeds is None else num_seeds
        if n == 1:
            return None
        if num_seeds % n == 0:
            return RunnerLayout(mesh, "seeds")
        if config.num_envs % n:
            raise distributed.DeviceError(
                f"num_envs={config.num_envs} (and num_seeds={num_seeds}) does not divide evenly over "
                f"--devices {n}: make num_envs (or num_seeds) a multiple of {n}, or choose another --devices"
            )
        return RunnerLayout(mesh, "envs")

    def per_seed(self, tree: Any) -> Any:
        """Shardings for a tree whose leaves all lead with the seed axis (keys, metrics, evaluations)."""
        if self.split == "seeds":
            return distributed.leading_shardings(tree, self.mesh, 0)
        return distributed.replicated_shardings(tree, self.mesh)

    def runner(self, abstract: Any) -> Any:
        """Shardings of a (seed-vmapped) Runner."""
        if self.split == "seeds":
            return distributed.leading_shardings(abstract, self.mesh, 0)
        env_axis = lambda tree: distributed.leading_shardings(tree, self.mesh, 1)
        return distributed.replicated_shardings(abstract, self.mesh).replace(
            env_state=env_axis(abstract.env_state), obs=env_axis(abstract.obs),
            episode_return=env_axis(abstract.episode_return), episode_cost=env_axis(abstract.episode_cost),
        )


# (trainer.cache_key, what, chunk length, num_seeds, layout) -> compiled executable / jitted function.
_COMPILED: dict = {}


def release_compiled() -> None:
    """Drop every compiled program this process keeps (ours and JAX's in-memory caches). A process that
    trains many configs one after another (the test suite) otherwise holds every executable it ever
    compiled: each keeps its own memory maps, and past the kernel's limit (vm.max_map_count, 65 530
    by default) XLA crashes. Later calls recompile, or load from the persistent cache."""
    _COMPILED.clear()
    jax.clear_caches()


def compiled(
    trainer: Any, what: str, example: Any, num_iterations: int = 0, layout: RunnerLayout | None = None
) -> tuple[Callable, float]:
    """A compiled, seed-vmapped function of `trainer` and the seconds its compilation took (0 if cached).

    what: "init" (keys -> runners), "chunk" (runners -> runners, metrics; num_iterations iterations;
    donates its input) or "evaluate" (params, keys -> metrics). `example` is an input of the right shape
    (placed as `layout` says when several devices are used; outputs are then placed by `layout` too).
    """
    num_seeds = jax.tree.leaves(example)[0].shape[0]
    key = (trainer.cache_key, what, num_iterations, num_seeds, layout)
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    start = time.perf_counter()

    def placed(fn, *args):
        """out_shardings for fn's outputs: runners by layout.runner, everything else per seed."""
        if layout is None:
            return {}
        out = jax.eval_shape(fn, *args)
        if what == "init":
            return {"out_shardings": layout.runner(out)}
        if what == "chunk":
            return {"out_shardings": (layout.runner(out[0]), layout.per_seed(out[1]))}
        return {"out_shardings": layout.per_seed(out)}

    if what == "init":
        fn = jax.vmap(trainer.init)
        fn = jax.jit(fn, **placed(fn, example)).lower(example).compile()
    elif what == "chunk":
        fn = jax.vmap(partial(trainer.run, num_iterations=num_iterations))
        fn = jax.jit(fn, donate_argnums=0, **placed(fn, example))
        fn = fn.lower(example).compile()
    elif what == "evaluate":
        fn = jax.vmap(trainer.evaluate)
        fn = jax.jit(fn, **placed(fn, *example)).lower(*example).compile()
    else:
        raise ValueError(f"unknown compiled function {what!r}")
    _COMPILED[key] = fn
    return fn, time.perf_counter() - start


def chunk_lengths(num_iterations: int, log_every: int) -> list[int]:
    """The chunk lengths a fresh run of num_iterations in chunks of log_every compiles (one, or two
    with a shorter last chunk)."""
    return sorted({min(log_every, num_iterations), num_iterations % log_every} - {0})


class ConfigChangedError(ValueError):
    """A finished stage would be reused with a config that differs from the one it was trained with."""


def config_differences(saved: dict, config: Any, sections: tuple[str, ...], allowed=()) -> list[str]:
    """'key: old -> new' for every shared key (env, num_envs, seed, num_seeds) and every key of
    `sections` (except `allowed`) where the saved config.json's config and `config` differ. A key that a
    saved section lacks (added to the code after the run was saved) reads as the code's default, which
    the run trained with."""
    old, new = saved.get("config", {}), config_to_dict(config)
    defaults = config_to_dict(type(config)())
    differences = [f"{key}: {old.get(key)!r} -> {new[key]!r}"
                   for key in ("env", "num_envs", "seed", "num_seeds") if old.get(key) != new[key]]
    for name in sections:
        saved_section = old.get(name)
        for key, value in new[name].items():
            before = saved_section.get(key, defaults[name].get(key)) if isinstance(saved_section, dict) else None
            if key not in allowed and before != value:
                differences.append(f"{name}.{key}: {before!r} -> {value!r}")
    return differences


def check_resume_config(saved: dict, config: Any, stage: str, run_dir: Path, learner: str,
                        sections: tuple[str, ...]) -> None:
    """ResumeError unless `saved` (config.json) is a `learner`/`stage` run whose config agrees with
    `config` in the shared keys and every key of `sections` except RESUMABLE_CHANGES."""
    if saved.get("learner") != learner or saved.get("stage") != stage:
        raise ckpt.CheckpointError(
            f"{run_dir} holds a {saved.get('learner')!r}/{saved.get('stage')!r} run, not {learner!r}/{stage!r}"
        )
    differences = config_differences(saved, config, sections, RESUMABLE_CHANGES)
    if differences:
        raise ResumeError(
            f"cannot resume {run_dir}: the config differs from the saved one in {'; '.join(differences)} "
            f"(only {', '.join(sections[0] + '.' + k for k in RESUMABLE_CHANGES)} may change; train into a "
            f"fresh --out, or pass --force-config to resume with the saved config's values replaced)"
        )


def first_non_finite(metrics: dict, start_iteration: int, loss_keys, finite_keys=()) -> str | None:
    """A message for the earliest non-finite loss or parameter in a chunk's metrics (seeds, n)."""
    worst = None
    for name in loss_keys:
        bad = ~np.isfinite(metrics[name])
        if bad.any():
            seed, offset = np.argwhere(bad)[np.argmin(np.argwhere(bad)[:, 1])]
            if worst is None or offset < worst[0]:
                worst = (offset, f"loss {name!r}", seed)
    for name in finite_keys:
        bad = ~metrics[f"finite/{name}"]
        if bad.any():
            seed, offset = np.argwhere(bad)[np.argmin(np.argwhere(bad)[:, 1])]
            if worst is None or offset < worst[0]:
                worst = (offset, f"parameter {name!r}", seed)
    if worst is None:
        return None
    offset, quantity, seed = worst
    return f"{quantity} became NaN/inf at iteration {start_iteration + int(offset) + 1} (seed index {int(seed)})"


def first_seed(values) -> int:
    """The first seed's entry of a per-seed counter (a host copy, whichever device holds it)."""
    return int(distributed.fetch(values)[0])


def fmt_list(values) -> str:
    return "/".join(f"{v:.2f}" for v in values)


class _Clock:
    """Elapsed time of a stage's loop and an estimate of what is left, from the chunks after the first
    (which also compiles)."""

    def __init__(self, iteration: int, target: int):
        self.start, self.target = time.perf_counter(), target
        self.ticks: list[tuple[float, int]] = [(self.start, iteration)]

    def tick(self, iteration: int) -> None:
        self.ticks.append((time.perf_counter(), iteration))

    def __str__(self) -> str:
        (now, done), elapsed = self.ticks[-1], self.ticks[-1][0] - self.start
        first = self.ticks[1] if len(self.ticks) > 2 else self.ticks[0]
        rate = (now - first[0]) / max(done - first[1], 1)
        left = "" if done >= self.target else f", ~{_duration(rate * (self.target - done))} left"
        return f"{_duration(elapsed)} elapsed{left}"


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


@dataclasses.dataclass(frozen=True)
class Cadence:
    """How a stage's iterations are chunked, evaluated and checkpointed (the learner section's keys)."""

    num_iterations: int
    log_every: int
    eval_every: int
    checkpoint_every: int

    def due_eval(self, iteration: int) -> bool:
        return iteration == self.num_iterations or bool(self.eval_every and iteration % self.eval_every == 0)

    def due_checkpoint(self, iteration: int) -> bool:
        return iteration == self.num_iterations or bool(
            self.checkpoint_every and iteration % self.checkpoint_every == 0)


class StageLoop:
    """The chunked Python loop around a pure trainer, written once for every stage.

    It resumes or starts (refusing a folder that holds checkpoints unless resuming, and a resume whose
    config differs where it matters), writes config.json, runs `log_every` iterations per jitted chunk,
    stops at the first NaN / inf loss or parameter (the last good checkpoint kept), evaluates on the
    cadence, keeps the best evaluated parameters when the stage ranks evaluations, writes metrics.csv /
    metrics.jsonl and a progress line per chunk, and checkpoints atomically. A stage fills in the hooks
    below (tasrl_jax.sac.train.SACStage, tasrl_jax.tasrl.train.SafetyStage); `run()` is the loop.

    Metrics of a chunk lead with a seed axis: (seeds, n) per key.
    """

    def __init__(self, label: str, run_dir: Path, record: dict, config: Any, cadence: Cadence,
                 loss_keys: tuple[str, ...], finite_keys: tuple[str, ...] = (), resume_sections: tuple[str, ...] = (),
                 log: Callable[[str], None] = print):
        self.label, self.run_dir, self.record, self.config, self.cadence = label, Path(run_dir), record, config, cadence
        self.loss_keys, self.finite_keys, self.resume_sections = loss_keys, finite_keys, resume_sections
        self.log = log if distributed.is_primary() else (lambda _line: None)  # one line per run, not per process

    # --- hooks ------------------------------------------------------------------------------------
    def fresh(self) -> Any:
        """A new runner."""
        raise NotImplementedError

    def restore(self) -> tuple[Any, Any, dict | None]:
        """(runner, best params, best evaluation) from the folder's latest checkpoint."""
        raise NotImplementedError

    def chunk(self, runner: Any, n: int) -> tuple[Any, dict]:
        """n iterations: (runner, metrics (seeds, n) per key, on the host)."""
        raise NotImplementedError

    def iteration(self, runner: Any) -> int:
        raise NotImplementedError

    def evaluate(self, runner: Any, iteration: int) -> dict:
        raise NotImplementedError

    keeps_best = False  # a stage that keeps its best evaluated model sets this and defines `rank`
    candidates = 1  # policies trained per seed (a SAC stage's SACConfig.candidates)

    def rank(self, evaluation: dict) -> tuple:
        """Lower is better (of one evaluation)."""
        raise NotImplementedError

    def params(self, runner: Any) -> Any:
        """What best-keeping keeps of a runner."""
        raise NotImplementedError

    def keep_best(self, runner: Any, evaluation: Any, iteration: int, best: Any,
                  best_evaluation: Any) -> tuple[Any, Any]:
        """(best, best_evaluation) after an evaluation: by default the whole runner's `params` when
        `rank` says the evaluation is at least as good as the best so far (a stage whose seeds keep
        their own best models overrides this)."""
        if best_evaluation is None or self.rank(evaluation) <= self.rank(best_evaluation):
            # A host copy: the runner's buffers are donated to the next chunk and freed.
            return distributed.fetch(self.params(runner)), dict(evaluation, iteration=iteration)
        return best, best_evaluation

    def rows(self, metrics: dict, iteration: int, runner: Any, seconds: float, n: int,
             evaluation: dict | None) -> list[dict]:
        raise NotImplementedError

    def progress(self, rows: list[dict], iteration: int, evaluation: dict | None) -> str:
        raise NotImplementedError

    def checkpoint(self, runner: Any, iteration: int, evaluation: dict | None, best: Any,
                   best_evaluation: dict | None) -> tuple[dict, dict]:
        """(items, metadata) of the checkpoint at `iteration`."""
        raise NotImplementedError

    def start_line(self) -> str:
        raise NotImplementedError

    def finish(self, runner: Any, iteration: int, evaluation: dict | None, best: Any,
               best_evaluation: dict | None, wall: float) -> Any:
        """Write eval.json (a finished run), log the closing line, return the stage's result."""
        raise NotImplementedError

    # --- the loop ---------------------------------------------------------------------------------
    def run(self, resume: bool = False, stop_after: int | None = None, force_config: bool = False) -> Any:
        """Train to the config's num_iterations (or `stop_after` in total, without the closing
        evaluation: what an interrupted run leaves). force_config: resume even where the config differs
        from the saved one (the new values apply from here on)."""
        start = time.perf_counter()
        run_dir = self.run_dir
        if resume:
            step = ckpt.latest_step(run_dir)
            if step is None:
                raise ckpt.CheckpointError(f"nothing to resume: no complete checkpoint in {run_dir / ckpt.CHECKPOINTS}")
            saved = ckpt.load_config_dict(run_dir)
            if force_config:
                differences = config_differences(saved, self.config, self.resume_sections, RESUMABLE_CHANGES)
                if differences:
                    self.log(f"[{self.label}] resuming with a changed config (--force-config): "
                             f"{'; '.join(differences)}")
            else:
                check_resume_config(saved, self.config, self.record["stage"], run_dir, self.record["learner"],
                                    self.resume_sections)
            runner, best, best_evaluation = self.restore()
            self.log(f"[{self.label}] resumed from {ckpt.checkpoint_dir(run_dir, step)} (iteration {step})")
        else:
            if ckpt.latest_step(run_dir) is not None:
                raise FileExistsError(
                    f"{run_dir} already holds checkpoints; pass --resume to continue it or choose another --out")
            runner, best, best_evaluation = self.fresh(), None, None
        ckpt.save_config(run_dir, self.record)
        iteration = self.iteration(runner)
        writer = MetricsWriter(run_dir, resume_from=iteration if resume else None, first_seed=self.config.seed,
                               candidates=self.candidates)
        total = self.cadence.num_iterations
        target = total if stop_after is None else min(total, stop_after)
        if iteration == 0:
            self.log(self.start_line())
        with stop_requests() as requests:
            iteration, runner, evaluation, best, best_evaluation = self._loop(
                runner, iteration, target, best, best_evaluation, writer, requests)
        return self.finish(runner, iteration, evaluation, best, best_evaluation, time.perf_counter() - start)

    def _loop(self, runner, iteration, target, best, best_evaluation, writer, requests):
        run_dir, evaluation = self.run_dir, None
        clock = _Clock(iteration, target)
        while iteration < target:
            n = min(self.cadence.log_every, target - iteration)
            chunk_start = time.perf_counter()
            runner, metrics = self.chunk(runner, n)
            seconds = time.perf_counter() - chunk_start
            problem = first_non_finite(metrics, iteration, self.loss_keys, self.finite_keys)
            if problem:
                last = ckpt.latest_step(run_dir)
                kept = (f"the last good checkpoint (iteration {last}) is kept" if last is not None
                        else "no checkpoint was saved yet")
                raise NonFiniteError(f"[{self.label}] {problem}; training stopped, {kept} in {run_dir}")
            iteration += n
            evaluation = self.evaluate(runner, iteration) if self.cadence.due_eval(iteration) else None
            if evaluation is not None and self.keeps_best:
                best, best_evaluation = self.keep_best(runner, evaluation, iteration, best, best_evaluation)
            rows = self.rows(metrics, iteration, runner, seconds, n, evaluation)
            writer.write(rows)
            clock.tick(iteration)
            self.log(f"{self.progress(rows, iteration, evaluation)} | {clock}")
            if self.cadence.due_checkpoint(iteration) or requests:
                items, metadata = self.checkpoint(runner, iteration, evaluation, best, best_evaluation)
                ckpt.save_checkpoint(run_dir, iteration, items, config=self.record, metadata=metadata)
            if requests and iteration < target:
                raise Interrupted(f"[{self.label}] {requests[0]} received: stopped after iteration {iteration}, "
                                  f"checkpointed in {run_dir}; continue with the same command and --resume")
        return iteration, runner, evaluation, best, best_evaluation
