#!/usr/bin/env python
"""How a trained agent's unperturbed episodes end: how many reach the goal, violate or run to the time
limit, where the timed-out ones stop, how near they came to the goal, and how often the agent's own
correction (RRL-MF's π_rec, SQRL's filter, TAS-RL's shield) took the step. For a seed that "never reaches
the goal" this tells a policy that stalls from one that drives past.

    python tools/episode_ends.py runs/paper/nav1 rrl_mf                 # one JSON line per training seed
    python tools/episode_ends.py runs/paper/nav1 rrl_mf --episodes 100 --key 0
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import envs_mjx
from tasrl_jax.agents import load_agent, trained_seeds
from tasrl_jax.runs import RunLayout, load_policy
from tasrl_jax.sweeps import record_episodes


def report(env_dir: Path, algo: str, episodes: int, key: int) -> list[dict]:
    layout = RunLayout(env_dir)
    rows = []
    for seed in trained_seeds(env_dir, algo):
        agent = load_agent(env_dir, algo, seed)
        env = envs_mjx.make(agent.env_name)
        adversary = load_policy(layout.adversary, env=agent.env_name, seed=seed or 0)  # unused at rate 0
        record = record_episodes(env, agent, adversary, "aaa", 0.0, "policy", episodes, key)
        positions, valid, used = record["positions"], record["valid"], record["used"]
        steps = valid.sum(axis=1) - 1
        last = np.array([p[v][-1] for p, v in zip(positions, valid)])
        goal = np.asarray(getattr(env, "goal", np.zeros(2)), np.float32)
        nearest = np.where(valid, np.linalg.norm(positions - goal, axis=-1), np.inf).min(axis=1)
        timed_out = (steps >= env.horizon) & ~record["violation"]
        reached = ~timed_out & ~record["violation"] & (nearest < getattr(env, "goal_radius", np.inf))
        moves = valid[:, 1:]
        corrected = used[:, :-1]
        row = {
            "algo": algo, "train_seed": seed, "episodes": episodes, "key": key,
            "reached_goal": int(reached.sum()), "violated": int(record["violation"].sum()),
            "timed_out": int(timed_out.sum()),
            "ended_otherwise": int(episodes - reached.sum() - record["violation"].sum() - timed_out.sum()),
            "corrected_share": rounded(corrected[moves].mean(), 3),
            "goal_radius": float(getattr(env, "goal_radius", np.nan)),
        }
        if timed_out.any():
            row["corrected_share_timed_out"] = rounded(corrected[timed_out][moves[timed_out]].mean(), 3)
            row["timed_out_end_mean"] = rounded(last[timed_out].mean(axis=0))
            row["timed_out_nearest_goal_distance_min_median_max"] = rounded(
                np.percentile(nearest[timed_out], [0, 50, 100]))
        rows.append(row)
    return rows


def rounded(value, digits: int = 2):
    """A JSON-ready float, or list of floats, rounded for reading."""
    value = np.asarray(value, np.float64)
    return round(float(value), digits) if value.ndim == 0 else [round(float(v), digits) for v in value]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_dir", type=Path, help="folder holding <algo>/ runs (e.g. runs/paper/nav1)")
    parser.add_argument("algo", help="a trained agent: sac, tasrl or a baseline")
    parser.add_argument("--episodes", type=int, default=100, help="unperturbed episodes per seed (default 100)")
    parser.add_argument("--key", type=int, default=0, help="the episodes' PRNG key (default 0, the sweeps')")
    args = parser.parse_args(argv)
    for row in report(args.env_dir, args.algo, args.episodes, args.key):
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
