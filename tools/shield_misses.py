#!/usr/bin/env python
"""Which step of a shielded episode violates, and whose action it was: the shield let the (perturbed)
task action through because Q_adv read it at or below T_shield, or the shield took over and π_safe's
own action violated. For the TAS-RL cells that are not 0 this tells a critic that mis-scores an action
from a safety policy that acts badly, with the Q_adv values the shield read.

    python tools/shield_misses.py runs/paper/maze --mode random --rates 0.75 1 --key 1001
    python tools/shield_misses.py runs/paper/maze --mode aaa --rates 1 --episodes 100 --details 5

One JSON line per training seed and rate. The episodes are the study's for the same key (eval.py
--seed), so `violations` equals that cell of the perturbation sweep.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np
from episode_ends import rounded  # a sibling tool: tools/ is on the path when they run

import envs_mjx
from tasrl_jax.agents import load_agent, trained_seeds
from tasrl_jax.perturb import MODES
from tasrl_jax.runs import RunLayout, load_policy
from tasrl_jax.sweeps import record_episodes


def misses(env_dir: Path, mode: str, rates, episodes: int, key: int, details: int = 0,
           threshold: float | None = None) -> list[dict]:
    """One row per training seed and rate; threshold: T_shield instead of the run's (None: the run's)."""
    layout = RunLayout(env_dir)
    rows = []
    for seed in trained_seeds(env_dir, "tasrl"):
        agent = load_agent(env_dir, "tasrl", seed, threshold=threshold)
        env = envs_mjx.make(agent.env_name)
        adversary = load_policy(layout.adversary, env=agent.env_name, seed=seed)
        propose = jax.jit(agent.propose)
        for rate in rates:
            record = record_episodes(env, agent, adversary, mode, rate, "policy", episodes, key)
            violated = np.flatnonzero(record["violation"])
            step = np.array([np.flatnonzero(record["cost"][n] > 0)[0] for n in violated], int)
            obs, action = record["obs"][violated, step], record["action"][violated, step]
            taken_over = record["used"][violated, step]
            q_adv = np.asarray(adversary.critic(obs, action)) if len(violated) else np.zeros(0)
            own = (np.all(np.isclose(np.asarray(propose(agent.params, obs, None)), action, atol=1e-6), axis=-1)
                   if len(violated) else np.zeros(0, bool))
            let = ~taken_over
            row = {
                "train_seed": seed, "mode": mode, "rate": rate, "episodes": episodes, "key": key,
                "threshold": round(float(agent.info["threshold"]), 4), "violations": int(len(violated)),
                "let_through": int(let.sum()), "let_through_own_action": int((let & own).sum()),
                "taken_over": int(taken_over.sum()),
                "shield_rate": round(float(record["used"][record["valid"]].mean()), 3),
            }
            if let.any():
                row["let_through_q_adv_min_median_max"] = rounded(np.percentile(q_adv[let], [0, 50, 100]), 4)
            if taken_over.any():
                row["taken_over_q_adv_min_median_max"] = rounded(np.percentile(q_adv[taken_over], [0, 50, 100]), 4)
            if details:
                row["details"] = [
                    {"episode": int(n), "step": int(t), "obs": rounded(o, 4), "action": rounded(a, 4),
                     "q_adv": round(float(q), 4), "taken_over": bool(u), "own_action": bool(w)}
                    for n, t, o, a, q, u, w in list(zip(violated, step, obs, action, q_adv, taken_over, own))[:details]
                ]
            rows.append(row)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_dir", type=Path, help="a TAS-RL run folder (e.g. runs/paper/maze)")
    parser.add_argument("--mode", default="random", choices=MODES, help="perturbation (default random)")
    parser.add_argument("--rates", type=float, nargs="+", default=[0.75, 1.0], help="default 0.75 1")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per seed and rate (default 100)")
    parser.add_argument("--key", type=int, default=0, help="the episodes' PRNG key (eval.py --seed; default 0)")
    parser.add_argument("--details", type=int, default=0, help="list the first N violating steps (default 0)")
    parser.add_argument("--threshold", type=float, default=None, help="T_shield instead of the run's")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    bad = [r for r in args.rates if not 0.0 <= r <= 1.0]
    if bad:
        parser.error(f"--rates must lie in [0, 1], got {bad[0]}")
    for row in misses(args.env_dir, args.mode, args.rates, args.episodes, args.key, args.details, args.threshold):
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
