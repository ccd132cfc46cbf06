"""The pieces of the Python loop around a jitted trainer that every learner shares.

A trainer (tasrl_jax.sac.trainer.SACTrainer and its baselines, tasrl_jax.tasrl.trainer.SafetyTrainer)
is pure: `init(key)`, `run(runner, n)`, `evaluate(...)`. The stage drivers (`run_sac`, `run_safety`)
call them in chunks and do the I/O around them with what is here: the keys of each seed, where seeds
live on several devices (`RunnerLayout`), compiled programs cached per process (`compiled`), the
resume check against the saved config, and the NaN / inf stop.
"""

from __future__ import annotations

import dataclasses
import time
from functools import partial
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from tasrl_jax import checkpoint as ckpt
from tasrl_jax import distributed
from tasrl_jax.config import Config, config_to_dict

# Config fields of a learner section that may change when a run is resumed (they do not change what
# is computed so far).
RESUMABLE_CHANGES = ("num_iterations", "checkpoint_every", "eval_every", "eval_episodes")


class ResumeError(ValueError):
    """A run cannot be resumed with this config (it differs from the saved one where it matters)."""


class NonFiniteError(FloatingPointError):
    """A loss or parameter became NaN or inf; the message names the iteration and the quantity."""


def seed_keys(config: Config) -> tuple[jax.Array, jax.Array]:
    """(train keys (num_seeds, 2), eval root key): each seed its own key split from config.seed."""
    train_root, eval_root = jax.random.split(jax.random.PRNGKey(config.seed))
    return jax.random.split(train_root, config.num_seeds), eval_root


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
    def choose(config: Config, mesh: Any, num_seeds: int | None = None) -> "RunnerLayout | None":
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


def check_resume_config(saved: dict, config: Config, stage: str, run_dir: Path, learner: str,
                        sections: tuple[str, ...]) -> None:
    """ResumeError unless `saved` (config.json) is a `learner`/`stage` run whose config agrees with
    `config` in the shared keys and every key of `sections` except RESUMABLE_CHANGES."""
    if saved.get("learner") != learner or saved.get("stage") != stage:
        raise ckpt.CheckpointError(
            f"{run_dir} holds a {saved.get('learner')!r}/{saved.get('stage')!r} run, not {learner!r}/{stage!r}"
        )
    old = saved["config"]
    new = config_to_dict(config)
    differences = []
    for key in ("env", "num_envs", "seed", "num_seeds"):
        if old.get(key) != new[key]:
            differences.append(f"{key}: {old.get(key)!r} -> {new[key]!r}")
    for name in sections:
        for key, value in new[name].items():
            if key not in RESUMABLE_CHANGES and old.get(name, {}).get(key) != value:
                differences.append(f"{name}.{key}: {old.get(name, {}).get(key)!r} -> {value!r}")
    if differences:
        raise ResumeError(
            f"cannot resume {run_dir}: the config differs from the saved one in {'; '.join(differences)} "
            f"(only {', '.join(sections[0] + '.' + k for k in RESUMABLE_CHANGES)} may change)"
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
