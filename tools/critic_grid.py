#!/usr/bin/env python
"""How well Q_adv tells the actions that violate at once from those that do not, at the states π_task
visits: a grid of actions is played one step from each state, and Q_adv's reading of each action is set
against the step's cost. The shield lets an action through when Q_adv(s, a) <= T_shield, so a violating
action read at or below T_shield is one the shield misses, whatever π_safe does.

    python tools/critic_grid.py runs/paper/maze                        # π_task unperturbed, every seed
    python tools/critic_grid.py runs/paper/maze --mode random --rate 1 --states 2000 --grid 9
    python tools/critic_grid.py runs/paper/maze --histogram        # at the threshold rule's T_shield

One JSON line per training seed: the share of grid actions that violate, the share of those read at or
below T_shield (missed) and of the others read above it (blocked), and the AUC of Q_adv for violating
against non-violating actions (1: every violating action reads higher; 0.5: no better than chance).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import rankdata

import envs_mjx
from tasrl_jax.agents import load_agent, trained_seeds
from tasrl_jax.perturb import MODES
from tasrl_jax.runs import RunLayout, load_policy, read_threshold
from tasrl_jax.sweeps import record_episodes


def action_grid(env, size: int) -> np.ndarray:
    """(size**A, A): every combination of `size` evenly spaced values per action dimension."""
    axes = [np.linspace(lo, hi, size, dtype=np.float32) for lo, hi in zip(env.action_low, env.action_high)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))


def auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """P(a positive scores above a negative), ties counted half (the Mann-Whitney statistic)."""
    if len(positive) == 0 or len(negative) == 0:
        return float("nan")
    ranks = rankdata(np.concatenate([positive, negative]))
    return float((ranks[: len(positive)].sum() - len(positive) * (len(positive) + 1) / 2)
                 / (len(positive) * len(negative)))


def critic_report(env_dir: Path, mode: str, rate: float, episodes: int, key: int, states: int,
                  grid: int, histogram: bool = False) -> list[dict]:
    return [seed_report(env_dir, seed, mode, rate, episodes, key, states, grid, histogram)
            for seed in trained_seeds(env_dir, "sac")]


def seed_report(env_dir: Path, seed: int, mode: str, rate: float, episodes: int, key: int, states: int,
                grid: int, histogram: bool = False) -> dict:
    """histogram: read the actions against the threshold rule's value (threshold.json
    "histogram_threshold") instead of the T_shield in use, which the sensitivity sweep may have moved."""
    task = load_agent(env_dir, "sac", seed)
    env = envs_mjx.make(task.env_name)
    adversary = load_policy(RunLayout(env_dir).adversary, env=task.env_name, seed=seed)
    threshold = float(read_threshold(env_dir, seed)["histogram_threshold" if histogram else "threshold"])
    record = record_episodes(env, task, adversary, mode, rate, "policy", episodes, key, with_states=True)
    live = np.flatnonzero(~np.asarray(record["state"].done).reshape(-1))
    picked = np.random.default_rng(key).choice(live, min(states, len(live)), replace=False)
    state = jax.tree.map(lambda x: jnp.asarray(x.reshape(-1, *x.shape[2:])[picked]), record["state"])
    obs = jnp.asarray(record["obs"].reshape(-1, record["obs"].shape[-1])[picked])
    actions = jnp.asarray(action_grid(env, grid))
    params = env.prepare(env.default_params())

    def per_state(s, o):
        cost = jax.vmap(lambda a: env.step(jax.random.PRNGKey(0), s, a, params).cost)(actions)
        return cost, adversary.critic_fn(adversary.params, jnp.broadcast_to(o, (len(actions), len(o))), actions)

    outcome = jax.jit(lambda state, obs: jax.lax.map(lambda so: per_state(*so), (state, obs), batch_size=64))
    cost, q = (np.asarray(x).reshape(-1) for x in outcome(state, obs))
    violating = cost > 0

    def share(mask):
        return round(float(mask.mean()), 4) if mask.size else None

    def median(values):
        return round(float(np.median(values)), 4) if values.size else None

    return {
        "train_seed": seed, "mode": mode, "rate": rate, "states": int(len(picked)),
        "grid_actions": int(len(actions)), "threshold": round(threshold, 4),
        "threshold_kind": "histogram rule" if histogram else "in use",
        "violating_share": share(violating), "violating_missed": share(q[violating] <= threshold),
        "safe_blocked": share(q[~violating] > threshold), "auc": round(auc(q[violating], q[~violating]), 4),
        "q_adv_median_violating_safe": [median(q[violating]), median(q[~violating])],
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_dir", type=Path, help="a run folder with task/, adversary/ and threshold files")
    parser.add_argument("--mode", default="aaa", choices=MODES, help="π_task's perturbation (default aaa)")
    parser.add_argument("--rate", type=float, default=0.0, help="its rate (default 0: unperturbed)")
    parser.add_argument("--episodes", type=int, default=100, help="π_task episodes the states come from")
    parser.add_argument("--key", type=int, default=0, help="the episodes' PRNG key and the state sample's seed")
    parser.add_argument("--states", type=int, default=1000, help="states sampled from them (default 1000)")
    parser.add_argument("--grid", type=int, default=9, help="values per action dimension (default 9)")
    parser.add_argument("--histogram", action="store_true",
                        help="against the threshold rule's T_shield, not the one in use after the sensitivity sweep")
    args = parser.parse_args(argv)
    for name in ("episodes", "states", "grid"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1, got {getattr(args, name)}")
    if not 0.0 <= args.rate <= 1.0:
        parser.error(f"--rate must lie in [0, 1], got {args.rate}")
    for row in critic_report(args.env_dir, args.mode, args.rate, args.episodes, args.key, args.states, args.grid,
                             args.histogram):
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
