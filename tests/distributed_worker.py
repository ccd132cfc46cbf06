"""Run by tests/test_distributed.py in subprocesses: with 4 devices, forced by
XLA_FLAGS=--xla_force_host_platform_device_count=4 (the flag must be set before JAX starts, so it
cannot run inside the pytest process), and with the plain single CPU device, side by side.

    python tests/distributed_worker.py OUT_DIR N

Trains a tiny SAC task stage on the probe env Line (2 seeds, so with 4 devices the env batch is what
is split; run_sac with its evaluation and checkpoint; Line compiles in a third of nav1's time) into
OUT_DIR/dN/task, runs one TAS-RL safety iteration on nav1 (freshly initialised π_task / π_adv) on N
devices and saves its runner as OUT_DIR/dN/safety_runner.npz; with several devices it also records the
error messages for an uneven batch and for --devices 5. Writes OUT_DIR/dN/result.json.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from probe_envs import Line  # this script's folder, tests/
from tasrl_jax import distributed
from tasrl_jax.config import load_config
from tasrl_jax.driver import RunnerLayout
from tasrl_jax.sac import run_sac
from tasrl_jax.sac.networks import SACParams
from tasrl_jax.tasrl.trainer import FrozenAgents, make_safety_trainer

# Tiny and seeded: 8 envs x 2 seeds (2 does not divide over 4 devices, so the envs are split),
# 16-wide networks; 6 evaluation episodes (padded to 8 on 4 devices).
TINY = [
    "seed=0", "num_envs=8", "num_seeds=2", "task.candidates=1",
    "task.hidden_sizes=[16, 16]", "task.batch_size=32", "task.num_iterations=6", "task.log_every=6",
    "task.checkpoint_every=0", "task.eval_every=0", "task.eval_episodes=6", "task.buffer_capacity=512",
    "task.updates_per_iteration=2", "task.warmup_iterations=4",
    "adversary.hidden_sizes=[16, 16]",
    "safety.hidden_sizes=[16, 16]", "safety.vae_hidden_sizes=[16]", "safety.num_iterations=1",
    "safety.updates_per_iteration=2", "safety.batch_size=32", "safety.buffer_capacity=20000", "safety.fork_every=10",
]


def quiet(_line):
    pass


def error_of(fn) -> str:
    try:
        fn()
    except distributed.DeviceError as error:
        return str(error)
    return ""


def main(out: Path, n: int) -> None:
    config = load_config("nav1", TINY)
    root = out / f"d{n}"
    start = time.perf_counter()
    mesh = distributed.make_batch_mesh(n)
    sac = run_sac(config, "task", root / "task", log=quiet, mesh=mesh, env=line_env())
    runner = safety_iteration(config, mesh)
    leaves = jax.tree.leaves(runner)
    np.savez(root / "safety_runner.npz", *leaves)
    result = {"devices": jax.device_count(), "mesh": n, "seconds": time.perf_counter() - start,
              "sac_eval": sac.evaluation, "safety_buffer_size": int(runner.buffer.size),
              "layout": RunnerLayout.choose(config, mesh).split if n > 1 else None}
    if n > 1:
        result["layout_seeds_divisible"] = RunnerLayout.choose(
            load_config("nav1", TINY + [f"num_seeds={n}"]), mesh).split
        uneven = load_config("nav1", TINY + ["num_envs=6"])
        result["uneven_sac_error"] = error_of(lambda: RunnerLayout.choose(uneven, mesh))
        result["uneven_safety_error"] = error_of(lambda: make_safety_trainer(uneven, mesh=mesh))
        result["shard_error"] = error_of(lambda: distributed.shard_leading(np.zeros((6, 2)), mesh))
        result["devices_error"] = error_of(lambda: distributed.make_batch_mesh(jax.device_count() + 1))
    (root / "result.json").write_text(json.dumps(result, indent=1))


def line_env():
    return Line(horizon=10)


def safety_iteration(config, mesh):
    """One Algorithm 1 iteration on nav1 (behaviour rollout, forks, D_safe, updates) against freshly
    initialised π_task and π_adv, placed as run_safety places it; returns the runner as host arrays."""
    trainer = make_safety_trainer(config, mesh=mesh)
    task = SACParams(*trainer.task_networks.init(jax.random.PRNGKey(1)))
    adversary = SACParams(*trainer.adversary_networks.init(jax.random.PRNGKey(2)))
    frozen = distributed.replicate(FrozenAgents(task=task, adversary=adversary), mesh)
    placed = {"out_shardings": distributed.replicated_sharding(mesh)} if trainer.mesh is not None else {}
    runner = jax.jit(trainer.init, **placed)(distributed.replicate(jax.random.PRNGKey(3), mesh), frozen)
    runner, _ = jax.jit(trainer.run, static_argnums=1, **placed)(runner, 1)
    return distributed.fetch(runner)


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]))
