"""Maze physics throughput: the fused solver (envs_mjx.maze_solver, the env default) against MJX's general
pipeline (`backend="mjx"`), env-steps/s of `jit(vmap(env.step))` against the batch size, and the effect
of unrolling the 500-substep loop.

    python bench/maze.py --batch-sizes 16 256 4096 --unroll 1 --out maze_cpu.json
    python bench/maze.py --batch-sizes 1024 16384 131072 1048576 --unroll 1 5 25 --backends fused

Each measurement: one compile + warm-up call, then the best of --repeats calls of one env step from
reset states with uniform random actions (so some steps hit walls). A size is skipped when its warm-up
call alone took longer than --max-seconds.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp

from envs_mjx.maze import make_maze


def device_name() -> str:
    d = jax.devices()[0]
    if d.platform != "cpu":
        return f"{d.platform}:{d.device_kind}"
    return f"cpu:{platform.processor() or platform.machine()}"


def measure(backend: str, batch: int, unroll: int, repeats: int, max_seconds: float) -> dict:
    env = make_maze(backend=backend, unroll=unroll)
    params = env.default_params()
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (batch, 2), jnp.float32, -0.1, 0.1)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    t = time.perf_counter()
    jax.block_until_ready(step(keys, state, actions, params))
    first = time.perf_counter() - t
    row = {"backend": backend, "batch": batch, "unroll": unroll, "first_call_s": round(first, 3)}
    if first > max_seconds:
        return {**row, "skipped": f"first call {first:.1f} s > {max_seconds} s"}
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(step(keys, state, actions, params))
        best = min(best, time.perf_counter() - t)
    return {**row, "seconds": best, "env_steps_per_s": batch / best}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backends", nargs="+", default=["fused", "mjx"], choices=["fused", "mjx"])
    p.add_argument("--batch-sizes", nargs="+", type=int, default=[16, 256, 4096])
    p.add_argument("--unroll", nargs="+", type=int, default=[1])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--max-seconds", type=float, default=60.0)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    rows = []
    print(f"device {device_name()}")
    for backend in args.backends:
        for unroll in args.unroll if backend == "fused" else [1]:
            for batch in args.batch_sizes:
                row = measure(backend, batch, unroll, args.repeats, args.max_seconds)
                rows.append(row)
                rate = f"{row['env_steps_per_s']:.3g} env-steps/s" if "env_steps_per_s" in row else row["skipped"]
                print(f"{backend:5s} unroll {unroll:3d} batch {batch:8d}: {rate} "
                      f"(first call {row['first_call_s']} s)", flush=True)
                if "skipped" in row:
                    break
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": device_name(), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
