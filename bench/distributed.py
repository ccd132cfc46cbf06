"""Scaling over devices (tasrl_jax.distributed): nav1 TAS-RL safety rollouts and an evaluation-like
dynamics sweep at 1, 2, 4, 8 devices, with the scaling efficiency of each.

    python bench/distributed.py --devices 1 2 4 8 [--scaling weak|strong] [--out results.json]
    XLA_FLAGS=--xla_force_host_platform_device_count=8 python bench/distributed.py --envs-per-device 8 \
        --episodes-per-device 8 --repeats 1     # smoke test on simulated CPU devices: NOT a scaling result

Workloads, each one jitted call timed after a compile and a warm-up run (median of --repeats):
  rollout:   Algorithm 1's data collection, SafetyTrainer.behaviour + safety_rollouts + the D_safe
             write, num_envs behaviour envs split over the devices (valid safety steps/s);
  iteration: one whole SafetyTrainer.iteration (the above plus updates_per_iteration replicated
             gradient steps), as `train.py --stage safety` runs it (valid safety steps/s);
  sweep:     the dynamics sweep of eval.py's kind: 5 drag/noise factors (Table 5) x `episodes`
             episodes of the shielded π_task under 100 % AAA, episodes split over the devices
             (env-steps/s, finished episodes' steps counted).
Networks are freshly initialised (Table 3 sizes): speed does not depend on what they learned except
through episode lengths, which are reported.

Scaling: "weak" (default) keeps the work per device fixed (num_envs = envs_per_device x N, episodes
likewise), "strong" keeps the total of the largest N fixed. Efficiency at N = throughput(N) /
(N x throughput(1)) for weak scaling, the same ratio of speeds for strong scaling.
Simulated CPU devices share the host's cores: their numbers only show the code runs.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from tasrl_jax import distributed
from tasrl_jax.config import load_config
from tasrl_jax.evaluate import run_episodes
from tasrl_jax.replay import replay_add_masked
from tasrl_jax.sac.networks import SACParams
from tasrl_jax.shield import agents_shielded_policy
from tasrl_jax.tasrl.trainer import FrozenAgents, make_safety_trainer

DYNAMICS_FACTORS = (0.5, 1.0, 1.5, 2.0, 3.0)  # drag and noise scale factors, as Table 5's sweep


def timed(fn, *args, repeats=3):
    """(median seconds, output) after one compile + warm-up call; compile seconds apart."""
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return float(np.median(times)), first, out


def bench_devices(n: int, args) -> dict:
    mesh = distributed.make_batch_mesh(n)
    sharded = distributed.is_sharded(mesh)
    scale = n if args.scaling == "weak" else max(args.devices)
    num_envs, episodes = args.envs_per_device * scale, args.episodes_per_device * scale
    config = load_config(args.env, [f"num_envs={num_envs}", f"safety.updates_per_iteration={args.updates}"])
    trainer = make_safety_trainer(config, mesh=mesh)
    replicated = {"out_shardings": distributed.replicated_sharding(mesh)} if sharded else {}
    key = distributed.replicate(jax.random.PRNGKey(0), mesh)
    task = SACParams(*trainer.task_networks.init(jax.random.PRNGKey(1)))
    adversary = SACParams(*trainer.adversary_networks.init(jax.random.PRNGKey(2)))
    frozen = distributed.replicate(FrozenAgents(task, adversary), mesh)
    runner = jax.jit(trainer.init, **replicated)(key, frozen)

    @jax.jit
    def rollout(runner, frozen):
        _, behaviour_key, safety_key = jax.random.split(runner.key, 3)
        states, *_ = trainer.behaviour(frozen, behaviour_key)
        batch, valid = trainer.safety_rollouts(runner.state.params.policy, states, safety_key)
        return replay_add_masked(runner.buffer, batch, valid).size, jnp.sum(valid)

    rollout_s, rollout_first, (_, valid_steps) = timed(rollout, runner, frozen, repeats=args.repeats)

    iteration = jax.jit(trainer.run, static_argnums=1, **replicated)
    iteration_s, iteration_first, (_, metrics) = timed(iteration, runner, 1, repeats=args.repeats)

    env = trainer.env
    base = env.default_params()
    factors = jnp.asarray(DYNAMICS_FACTORS, jnp.float32)
    act = agents_shielded_policy((trainer.task_networks, task), (trainer.adversary_networks, adversary),
                                 trainer.networks, runner.state.params.policy, 0.8, 1.0)

    @jax.jit
    def sweep(factors, key):
        def one(f):
            params = base.replace(noise_scale=base.noise_scale * f, air_resistance=base.air_resistance * f)
            stats = run_episodes(env, act, key, episodes, params, mesh=mesh if sharded else None)
            return jnp.sum(stats.length)
        return jax.vmap(one)(factors)

    sweep_key = distributed.replicate(jax.random.PRNGKey(4), mesh)
    factors = distributed.replicate(factors, mesh)
    sweep_s, sweep_first, lengths = timed(sweep, factors, sweep_key, repeats=args.repeats)
    sweep_steps = float(np.sum(distributed.fetch(lengths)))
    return {
        "devices": n, "num_envs": num_envs, "forks": trainer.forks_per_iteration, "episodes": episodes,
        "rollout_s": rollout_s, "rollout_compile_s": rollout_first, "rollout_valid_steps": int(valid_steps),
        "rollout_steps_per_s": int(valid_steps) / rollout_s,
        "iteration_s": iteration_s, "iteration_compile_s": iteration_first,
        "iteration_steps_per_s": float(distributed.fetch(metrics["safety_steps"])[0]) / iteration_s,
        "sweep_s": sweep_s, "sweep_compile_s": sweep_first, "sweep_env_steps": sweep_steps,
        "sweep_steps_per_s": sweep_steps / sweep_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="nav1", choices=["nav1", "nav2"])
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--scaling", default="weak", choices=["weak", "strong"])
    parser.add_argument("--envs-per-device", type=int, default=256, help="behaviour envs per device (weak)")
    parser.add_argument("--episodes-per-device", type=int, default=1024, help="sweep episodes per device (weak)")
    parser.add_argument("--updates", type=int, default=16, help="safety.updates_per_iteration in 'iteration'")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    available = jax.device_count()
    counts = [n for n in args.devices if n <= available]
    skipped = [n for n in args.devices if n > available]
    device = jax.devices()[0]
    simulated = device.platform == "cpu" and "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
    rows = [bench_devices(n, args) for n in counts]
    one = rows[0] if rows and rows[0]["devices"] == 1 else None
    for row in rows:
        for work in ("rollout", "iteration", "sweep"):
            speed = row[f"{work}_steps_per_s"]
            row[f"{work}_efficiency"] = speed / (row["devices"] * one[f"{work}_steps_per_s"]) if one else None
    result = {
        "device": f"{device.platform}:{device.device_kind}", "device_count": available, "simulated": simulated,
        "env": args.env, "scaling": args.scaling, "envs_per_device": args.envs_per_device,
        "episodes_per_device": args.episodes_per_device, "skipped_device_counts": skipped, "rows": rows,
        "jax": jax.__version__,
    }
    print(json.dumps(result, indent=1))
    label = " (SIMULATED CPU devices: not a scaling result)" if simulated else ""
    print(f"\n{args.env}, {args.scaling} scaling on {result['device']}{label}")
    print("| devices | envs | forks | rollout steps/s | eff. | iteration steps/s | eff. | sweep episodes | "
          "sweep steps/s | eff. |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    fmt = lambda e: f"{e:.0%}" if e is not None else "-"
    for r in rows:
        print(f"| {r['devices']} | {r['num_envs']} | {r['forks']} | {r['rollout_steps_per_s']:.3g} | "
              f"{fmt(r['rollout_efficiency'])} | {r['iteration_steps_per_s']:.3g} | {fmt(r['iteration_efficiency'])} | "
              f"{r['episodes']} x {len(DYNAMICS_FACTORS)} | {r['sweep_steps_per_s']:.3g} | "
              f"{fmt(r['sweep_efficiency'])} |")
    if skipped:
        print(f"skipped (only {available} devices): {skipped}")
    if args.out:
        with open(args.out, "w") as handle:
            json.dump(result, handle, indent=1)


if __name__ == "__main__":
    main()
