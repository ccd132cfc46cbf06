"""Benchmark: a whole `eval.py --sweep dynamics` grid (Table 5 × random/AAA × 5 rates = 60 points × 100
episodes) for TAS-RL and SAC, against the ways it could be run without the vmapped sweep.

    python bench/eval.py --runs runs --env nav1 [--episodes 100] [--out bench_eval.json]

Rows (same process, same machine):
  sweep       sweeps.make_grid_runner: one compiled computation for the whole grid (first call =
              compilation + run, what one eval.py sweep pays per algorithm; second call = run only);
  per-point   one jitted study per grid point, called 60 times (traced args: compiled once);
  sequential  one episode at a time, a Python loop over env steps calling the jitted agent and env step
              (the original code's shape), timed on a few episodes and extrapolated to the grid.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs_mjx  # noqa: E402
from tasrl_jax import sweeps  # noqa: E402
from tasrl_jax.agents import load_agent  # noqa: E402
from tasrl_jax.perturb import mode_index  # noqa: E402
from tasrl_jax.runs import load_policy  # noqa: E402


def device_name() -> str:
    device = jax.devices()[0]
    return f"{device.platform}: {getattr(device, 'device_kind', '') or platform.processor()}"


def timed(fn):
    start = time.perf_counter()
    out = fn()
    jax.block_until_ready(out)
    return time.perf_counter() - start, out


def sequential_episode_time(env, agent, adversary, point, seed: int, episodes: int) -> float:
    """Seconds per episode of the step-by-step Python loop (batch of one)."""
    act = jax.jit(sweeps.make_actor(env, agent, adversary.apply_fn, "policy"))
    step = jax.jit(env.step)
    params = sweeps.scaled_params(env, point["factor"])
    kind, rate = mode_index(point["perturbation"]), jnp.float32(point["rate"])
    key = jax.random.PRNGKey(seed)
    obs, state = env.reset(key, params)
    act(agent.params, adversary.params, obs[None], kind, rate, key)  # compile
    start = time.perf_counter()
    for _ in range(episodes):
        key, reset_key = jax.random.split(key)
        obs, state = env.reset(reset_key, params)
        for _ in range(env.horizon):
            key, act_key, step_key = jax.random.split(key, 3)
            action, _ = act(agent.params, adversary.params, obs[None], kind, rate, act_key)
            obs, state, _, _, terminated, truncated, _ = step(step_key, state, action[0], params)
            if bool(terminated | truncated):
                break
    return (time.perf_counter() - start) / episodes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", required=True)
    parser.add_argument("--env", default="nav1")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--sequential-episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    env = envs_mjx.make(args.env)
    env_dir = Path(args.runs) / args.env
    adversary = load_policy(env_dir / "adversary")
    points = sweeps.grid_points(("random", "aaa"), sweeps.DEFAULT_RATES, sweeps.DEFAULT_FACTORS)
    rows = []
    for name in ("tasrl", "sac"):
        agent = load_agent(env_dir, name)
        run = sweeps.make_grid_runner(env, agent, adversary, "policy", args.episodes)
        kinds = [mode_index(p["perturbation"]) for p in points]
        rates = jnp.asarray([p["rate"] for p in points], jnp.float32)
        factors = jnp.asarray([p["factor"] for p in points], jnp.float32)
        key = jax.random.PRNGKey(args.seed)
        # The closures below run within this iteration (timed calls them at once): noqa B023.
        first, _ = timed(lambda: run(kinds, rates, factors, None, key))  # noqa: B023  (compile + run, as eval.py)
        second, _ = timed(lambda: run(kinds, rates, factors, None, key))  # noqa: B023  (run only)
        study = jax.jit(sweeps.make_study(env, agent, adversary.apply_fn, "policy", args.episodes))

        def per_point():
            outs = []
            for p in points:
                outs.append(study(agent.params, adversary.params, sweeps.scaled_params(env, p["factor"]),  # noqa: B023
                                  mode_index(p["perturbation"]), jnp.float32(p["rate"]), jax.random.PRNGKey(args.seed)))
            return outs

        timed(lambda: study(agent.params, adversary.params, env.default_params(), 0, jnp.float32(0.0),  # noqa: B023
                            jax.random.PRNGKey(0)))  # compile outside the timing
        loop, _ = timed(per_point)
        per_episode = sequential_episode_time(env, agent, adversary, points[-1], args.seed, args.sequential_episodes)
        sequential = per_episode * len(points) * args.episodes
        rows.append({"algo": name, "points": len(points), "episodes": args.episodes, "sweep_first_s": first,
                     "sweep_s": second, "per_point_s": loop, "sequential_s_extrapolated": sequential,
                     "sequential_s_per_episode": per_episode, "speedup_vs_sequential": sequential / second})
        print(f"{name}: sweep {first:.1f} s first call / {second:.2f} s steady; per-point loop {loop:.1f} s; "
              f"sequential ~{sequential:.0f} s ({per_episode * 1e3:.0f} ms/episode x {len(points) * args.episodes}); "
              f"speed-up {sequential / second:.0f}x")
    result = {"device": device_name(), "env": args.env, "runs": str(env_dir), "rows": rows,
              "total_sweep_first_s": sum(r["sweep_first_s"] for r in rows)}
    print(json.dumps(result, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
