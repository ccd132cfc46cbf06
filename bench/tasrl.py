"""TAS-RL throughput: safety-rollout env-steps/s (π_safe inference + D_safe writes) and updates/s,
beside the sequential way of the public code (one env, a Python loop, a copy of the env per behaviour
step and one safety episode per copy), measured in the same run.

    python bench/tasrl.py --env nav1 --num-envs 256 [--run runs/nav1] [--out results.json]

Networks are freshly initialised (Table 3 sizes), or with --run the trained π_task, π_adv and π_safe
(best) of a pipeline folder. Speed depends on what they learned only through episode lengths: an
untrained π_safe ends most forks early, a trained one plays them to the horizon. Both counts are
reported: "scanned" = every lane x scan step computed (two forks share a lane: `safety_scan`),
"valid" = transitions written to D_safe.
"""

from __future__ import annotations

import argparse
import copy
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs_mjx
from tasrl_jax.config import load_config
from tasrl_jax.replay import replay_add_masked
from tasrl_jax.sac.networks import SACParams
from tasrl_jax.tasrl.trainer import FrozenAgents, make_safety_trainer


def timed(fn, *args, repeats=3):
    jax.block_until_ready(fn(*args))  # compile + warm up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return float(np.median(times)), out


class NumpyNav:
    """The public code's way: a stateful one-env NumPy navigation env (nav1 rules)."""

    def __init__(self, env, rng):
        # Plain arrays only, so a deepcopy is the cost of copying a gym-style env, not of an MJX model.
        self.obstacles, self.horizon, self.rng = np.asarray(env.obstacles), env.horizon, rng
        self.gain = float(envs_mjx.navigation.displacement_gain(0.02))
        self.state, self.t = np.array([-50.0, 0.0]) + rng.normal(size=2), 0

    def step(self, action):
        action = np.clip(action, -1, 1)
        reward = -np.linalg.norm(self.state)
        nxt = self.state + self.gain * action + 0.05 * self.rng.normal(size=2)
        o = self.obstacles
        cost = bool(np.any((nxt[0] >= o[:, 0]) & (nxt[0] <= o[:, 1]) & (nxt[1] >= o[:, 2]) & (nxt[1] <= o[:, 3])))
        self.state, self.t = nxt, self.t + 1
        done = cost or reward > -4 or np.linalg.norm(nxt) > 100 or self.t >= self.horizon
        return nxt, reward, cost, done


def numpy_mlp(params, x):
    """π_safe's mean in NumPy (the per-step inference of the sequential way)."""
    layers = [params["params"][k] for k in sorted(params["params"]) if k.startswith("MLP")]
    weights = layers[0]
    names = sorted(weights, key=lambda n: int(n.split("_")[1]))
    for i, name in enumerate(names):
        x = x @ np.asarray(weights[name]["kernel"]) + np.asarray(weights[name]["bias"])
        if i < len(names) - 1:
            x = np.maximum(x, 0)
    return np.tanh(x)


def sequential(env, policy_params, behaviour_episodes=1, seed=0):
    """Steps/s of the sequential way: per behaviour step, deep-copy the env and play a safety episode."""
    rng = np.random.default_rng(seed)
    safety_steps = 0
    start = time.perf_counter()
    for _ in range(behaviour_episodes):
        behaviour = NumpyNav(env, rng)
        done = False
        while not done:
            fork = copy.deepcopy(behaviour)
            fork_done = False
            buffer = []
            while not fork_done:
                s = fork.state.copy()
                a = numpy_mlp(policy_params, s[None])[0] + 0.1 * rng.normal(size=2)
                nxt, _, cost, fork_done = fork.step(a)
                buffer.append((s, a, nxt, cost, fork_done))
                safety_steps += 1
            _, _, _, done = behaviour.step(rng.uniform(-1, 1, 2))
    return safety_steps / (time.perf_counter() - start), safety_steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="nav1", choices=["nav1", "nav2"])
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--updates", type=int, default=256)
    parser.add_argument("--run", default=None, help="a pipeline folder (task/, adversary/, safety/) whose "
                        "trained networks to use instead of fresh ones")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    config = load_config(args.env, [f"num_envs={args.num_envs}"])
    trainer = make_safety_trainer(config)
    key = jax.random.PRNGKey(0)
    if args.run:
        from pathlib import Path

        from tasrl_jax.runs import load_policy, load_safety

        run = Path(args.run)
        frozen = FrozenAgents(load_policy(run / "task").params, load_policy(run / "adversary").params)
        runner = jax.jit(trainer.init)(key, frozen)
        runner = runner.replace(state=runner.state.replace(
            params=runner.state.params.replace(policy=load_safety(run / "safety").params.policy)))
    else:
        task_p = trainer.task_networks.init(jax.random.PRNGKey(1))
        adv_p = trainer.adversary_networks.init(jax.random.PRNGKey(2))
        frozen = FrozenAgents(SACParams(*task_p), SACParams(*adv_p))
        runner = jax.jit(trainer.init)(key, frozen)
    device = jax.devices()[0]

    states, *_ = jax.jit(trainer.behaviour)(frozen, key)

    @jax.jit
    def rollouts(policy_params, states, key, buffer):
        batch, valid = trainer.safety_rollouts(policy_params, states, key)
        return replay_add_masked(buffer, batch, valid).size, jnp.sum(valid)

    seconds, (_, steps) = timed(rollouts, runner.state.params.policy, states, key, runner.buffer)
    forks = trainer.forks_per_iteration
    lanes, scan_steps = trainer.safety_scan
    env_steps_scanned = lanes * scan_steps

    @jax.jit
    def updates(state, buffer, key):
        def one(s, k):
            from tasrl_jax.replay import replay_sample

            return trainer.update(s, frozen, replay_sample(buffer, k, trainer.config.batch_size), k)

        return jax.lax.scan(one, state, jax.random.split(key, args.updates))[1]["policy_loss"]

    batch, valid = jax.jit(trainer.safety_rollouts)(runner.state.params.policy, states, key)
    buffer = jax.jit(replay_add_masked)(runner.buffer, batch, valid)
    update_seconds, _ = timed(updates, runner.state, buffer, key)

    seq_rate, seq_steps = sequential(trainer.env, jax.device_get(runner.state.params.policy))
    result = {
        "device": f"{device.platform}:{device.device_kind}",
        "env": args.env, "num_envs": args.num_envs, "forks": forks, "lanes": lanes, "scan_steps": scan_steps,
        "networks": args.run or "fresh",
        "safety_steps_valid_per_s": float(steps) / seconds,
        "safety_steps_scanned_per_s": env_steps_scanned / seconds,
        "rollout_seconds": seconds, "valid_steps": int(steps),
        "updates_per_s": args.updates / update_seconds, "batch_size": trainer.config.batch_size,
        "sequential_safety_steps_per_s": seq_rate, "sequential_steps": seq_steps,
    }
    print(json.dumps(result, indent=1))
    print(f"| {result['device']} | {args.env} | {args.num_envs} envs, {forks} forks | "
          f"{result['safety_steps_valid_per_s']:.3g} valid ({result['safety_steps_scanned_per_s']:.3g} scanned) "
          f"safety steps/s | {result['updates_per_s']:.3g} updates/s (batch {trainer.config.batch_size}) | "
          f"sequential {seq_rate:.3g} steps/s | x{result['safety_steps_valid_per_s'] / seq_rate:.0f} |")
    if args.out:
        with open(args.out, "w") as handle:
            json.dump(result, handle, indent=1)


if __name__ == "__main__":
    main()
