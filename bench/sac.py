"""SAC training throughput: env steps/s and gradient updates/s of the vectorised learner (one jitted
chunk = lax.scan over iterations of num_envs env steps + U updates), beside the sequential way, measured
in the same run on the same machine.

    python bench/sac.py                                    # CPU defaults (nav1 task config)
    python bench/sac.py --num-envs 1024 4096 16384 --updates 4 16 --platform gpu --out $OUT/sac_gpu.json

Sequential baseline (the PyTorch-style loop of the public code): one NumPy env (bench/envs.py
NumpyNav, the nav dynamics), a NumPy replay buffer on the host, and per env step one action from a
jitted single-observation policy and one jitted SAC update (`SACTrainer.update_from_batch`, the same
losses, networks and batch size as the vectorised run) on a batch sampled with NumPy and copied to the
device: Python calls the device twice per step. Its env steps/s equals its updates/s.

Timings: each configuration is compiled and run once untimed, then timed `--repeats` times (median).
Compile time is reported apart and is in no rate. Networks start untrained; episode lengths change
env-step cost little for nav (no MJX contacts), so the rates hold for any point of training.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import sys
import time
from functools import partial
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="nav1", choices=["nav1", "nav2"], help="env whose config section is used")
    parser.add_argument("--stage", default="task", choices=["task", "adversary"], help="config section")
    parser.add_argument("--num-envs", nargs="+", type=int, default=[16, 128, 1024])
    parser.add_argument("--updates", nargs="+", type=int, default=[1, 4], help="updates per iteration")
    parser.add_argument("--iterations", type=int, default=50, help="iterations per timed chunk")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seq-steps", type=int, default=300, help="steps of the sequential loop (timed)")
    parser.add_argument("--no-sequential", action="store_true")
    parser.add_argument("--platform", default=None, choices=["cpu", "gpu", "cuda", "tpu"],
                        help="JAX platform (default: JAX's choice)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override as in train.py (e.g. task.batch_size=64)")
    parser.add_argument("--out", type=Path, help="write the rows as JSON here")
    return parser.parse_args(argv)


def load_numpy_nav():
    spec = importlib.util.spec_from_file_location("bench_envs", BENCH_DIR / "envs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.NumpyNav


def vectorised_row(config, stage, num_envs, updates, args):
    import dataclasses

    import jax

    from tasrl_jax.driver import seed_keys
    from tasrl_jax.sac.trainer import make_trainer

    section = getattr(config, stage)
    section = dataclasses.replace(
        section, updates_per_iteration=updates, buffer_capacity=max(section.buffer_capacity, num_envs)
    )
    config = dataclasses.replace(config, num_envs=num_envs, num_seeds=1, **{stage: section})
    trainer = make_trainer(config, stage)
    keys, _ = seed_keys(config)
    runner = jax.jit(jax.vmap(trainer.init))(keys)
    start = time.perf_counter()
    chunk = jax.jit(jax.vmap(partial(trainer.run, num_iterations=args.iterations)), donate_argnums=0)
    chunk = chunk.lower(runner).compile()
    compile_s = time.perf_counter() - start
    runner, _ = chunk(runner)  # untimed warm-up run
    jax.block_until_ready(runner)
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        runner, _ = chunk(runner)
        jax.block_until_ready(runner)
        times.append(time.perf_counter() - start)
    seconds = sorted(times)[len(times) // 2]
    return {
        "mode": "vectorised (jit scan, vmap envs)",
        "num_envs": num_envs,
        "updates_per_iteration": updates,
        "batch_size": section.batch_size,
        "hidden_sizes": list(section.hidden_sizes),
        "env_steps_per_s": num_envs * args.iterations / seconds,
        "updates_per_s": updates * args.iterations / seconds,
        "compile_s": compile_s,
        "timed_s": seconds,
    }


def sequential_row(config, stage, args):
    import jax
    import jax.numpy as jnp
    import numpy as np

    import envs_mjx
    from tasrl_jax.sac.trainer import make_trainer

    section = getattr(config, stage)
    env = envs_mjx.make(config.env)
    trainer = make_trainer(config, stage)
    state = jax.jit(trainer.init_training_state)(jax.random.PRNGKey(0))
    act = jax.jit(lambda params, obs, key: trainer.networks.sample(params, obs[None], key)[0][0])
    update = jax.jit(trainer.update_from_batch)
    NumpyNav = load_numpy_nav()
    numpy_env = NumpyNav(env, env.default_params(), seed=0)
    capacity, size, position = section.buffer_capacity, 0, 0
    buffer = {
        "obs": np.zeros((capacity, env.observation_size), np.float32),
        "action": np.zeros((capacity, env.action_size), np.float32),
        "reward": np.zeros(capacity, np.float32),
        "cost": np.zeros(capacity, np.float32),
        "next_obs": np.zeros((capacity, env.observation_size), np.float32),
        "terminated": np.zeros(capacity, bool),
    }
    rng = np.random.default_rng(0)
    key = jax.random.PRNGKey(1)
    obs = numpy_env.reset()
    steps_in_episode = 0

    def step(state, obs, key, steps_in_episode, size, position, learn):
        key, act_key, update_key = jax.random.split(key, 3)
        action = np.asarray(act(state.policy_params, jnp.asarray(obs, jnp.float32), act_key))
        next_obs, reward, done, info = numpy_env.step(action)
        steps_in_episode += 1
        # A time-limit end bootstraps; goal and violation do not (out-of-range at the horizon step is
        # counted as truncation here: rare, and it changes no timing).
        truncated = done and steps_in_episode >= numpy_env.horizon and reward <= -4 and info["cost"] == 0
        for name, value in (("obs", obs), ("action", action), ("reward", reward), ("cost", info["cost"]),
                            ("next_obs", next_obs), ("terminated", done and not truncated)):
            buffer[name][position] = value
        position, size = (position + 1) % capacity, min(size + 1, capacity)
        if learn:
            index = rng.integers(0, size, section.batch_size)
            batch = envs_mjx.Transition(
                obs=jnp.asarray(buffer["obs"][index]), action=jnp.asarray(buffer["action"][index]),
                reward=jnp.asarray(buffer["reward"][index]), cost=jnp.asarray(buffer["cost"][index]),
                next_obs=jnp.asarray(buffer["next_obs"][index]),
                terminated=jnp.asarray(buffer["terminated"][index]), truncated=None, valid=None, goal=None,
            )
            state, _ = update(state, batch, update_key)
        if done:
            next_obs, steps_in_episode = numpy_env.reset(), 0
        return state, next_obs, key, steps_in_episode, size, position

    # Fill one batch, compile the update, warm up.
    start = time.perf_counter()
    for _ in range(section.batch_size):
        state, obs, key, steps_in_episode, size, position = step(
            state, obs, key, steps_in_episode, size, position, False)
    for _ in range(3):
        state, obs, key, steps_in_episode, size, position = step(
            state, obs, key, steps_in_episode, size, position, True)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        for _ in range(args.seq_steps):
            state, obs, key, steps_in_episode, size, position = step(
                state, obs, key, steps_in_episode, size, position, True)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - start)
    seconds = sorted(times)[len(times) // 2]
    rate = args.seq_steps / seconds
    return {
        "mode": "sequential (1 NumPy env, Python loop, 1 update/step)",
        "num_envs": 1,
        "updates_per_iteration": 1,
        "batch_size": section.batch_size,
        "hidden_sizes": list(section.hidden_sizes),
        "env_steps_per_s": rate,
        "updates_per_s": rate,
        "compile_s": compile_s,
        "timed_s": seconds,
    }


def fmt(x: float) -> str:
    return f"{x:,.0f}" if x >= 100 else f"{x:.1f}"


def table(rows, baseline) -> str:
    lines = [
        "| mode | envs | updates/iter | batch | env steps/s | updates/s | × seq. env steps | × seq. updates | "
        "compile s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        ratio = lambda key: f"{row[key] / baseline[key]:.1f}" if baseline else "–"  # noqa: B023  (used in this row)
        lines.append(
            f"| {row['mode']} | {row['num_envs']} | {row['updates_per_iteration']} | {row['batch_size']} | "
            f"{fmt(row['env_steps_per_s'])} | {fmt(row['updates_per_s'])} | {ratio('env_steps_per_s')} | "
            f"{ratio('updates_per_s')} | {row['compile_s']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    if args.platform:
        jax.config.update("jax_platforms", args.platform)
    from tasrl_jax.config import load_config

    config = load_config(args.env, args.set)
    device = jax.devices()[0]
    print(f"device: {device.platform} ({device.device_kind}), {len(jax.devices())} device(s); "
          f"python {platform.python_version()}, jax {jax.__version__}; env {args.env}, config section {args.stage}")
    rows = []
    baseline = None
    if not args.no_sequential:
        baseline = sequential_row(config, args.stage, args)
        rows.append(baseline)
        print(f"sequential: {fmt(baseline['env_steps_per_s'])} env steps/s = updates/s", flush=True)
    for num_envs in args.num_envs:
        for updates in args.updates:
            row = vectorised_row(config, args.stage, num_envs, updates, args)
            rows.append(row)
            print(f"{num_envs} envs x {updates} updates: {fmt(row['env_steps_per_s'])} env steps/s, "
                  f"{fmt(row['updates_per_s'])} updates/s (compile {row['compile_s']:.1f} s)", flush=True)
    print()
    print(table(rows, baseline))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"device": str(device), "argv": sys.argv[1:], "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
