#!/usr/bin/env python
"""Whether a TAS-RL run's Q_est ranks actions as Q_adv does (docs/safety_stability.md): π_safe follows
Q_est's action slope, and with the look-ahead from the stored s' Q_est(s, a) − Q_adv(s, a) should not
depend on a, so Q_est ought to order any two actions at a state as Q_adv orders them.

Reads the last π_safe of RUN/safety ("params", not the kept one), draws `--states` states uniformly from
the nav env's exploring-start box and two uniform actions at each, and prints one JSON line: the share
of pairs that Q_est (max over heads) and Q_adv (max over heads) order alike (0.5 = chance), and, where
π_safe's mean action points, with both critics, at states across the corridor at x = `--x`.

    python train.py --env nav1 --num-envs 256 --seed 1 --out RUN --stage safety --set safety.num_iterations=10 \
        --set safety.critic_uniform_actions=0      # RUN holding task/, adversary/ and the threshold files
    python tools/qest_action_order.py RUN
"""

from __future__ import annotations

import argparse
import json

import jax.numpy as jnp
import numpy as np

import envs_mjx
from tasrl_jax.runs import RunLayout, load_policy, load_safety


def report(run: str, states: int, x: float, seed: int, run_seed: int = 0) -> dict:
    layout = RunLayout(run)
    try:  # the adversary: the candidate its stage selected for that seed
        adversary = load_policy(layout.adversary, seed=run_seed)
        safety = load_safety(layout.safety, seed_index=run_seed, which="params", allow_unfinished=True)
    except IndexError as error:  # run_seed beyond the folder's seeds: the loaders name both
        raise SystemExit(f"--run-seed {run_seed}: {error}") from error
    env = envs_mjx.make(safety.config.env)
    if not hasattr(env, "explore_box"):
        raise SystemExit(f"{safety.config.env} has no exploring-start box to draw states from (nav1, nav2 have)")
    nets = safety.networks

    def q_adv(obs, action):
        return np.asarray(adversary.networks.q_values(adversary.params.critic, obs, action)).max(-1)

    def q_est(obs, action):
        return np.asarray(nets.q_values(safety.params.critic, jnp.asarray(obs), jnp.asarray(action))).max(-1)

    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = env.explore_box
    obs = np.stack([rng.uniform(x0, x1, states), rng.uniform(y0, y1, states)], -1).astype(np.float32)
    first, second = (rng.uniform(-1.0, 1.0, (states, env.action_size)).astype(np.float32) for _ in range(2))
    alike = np.sign(q_est(obs, first) - q_est(obs, second)) == np.sign(q_adv(obs, first) - q_adv(obs, second))

    ys = np.linspace(y0 + 0.1, y1 - 0.1, 9, dtype=np.float32)
    line = np.stack([np.full_like(ys, x), ys], -1)
    mean = np.asarray(nets.mode(safety.params.policy, jnp.asarray(line)))  # tanh(MLP), scaled to the box
    moves = {"down": (0.0, -1.0), "still": (0.0, 0.0), "up": (0.0, 1.0)}
    at = {name: np.tile(np.asarray(a, np.float32), (len(ys), 1)) for name, a in moves.items()}
    return {
        "run": run, "run_seed": run_seed, "iteration": safety.iteration, "pairs": states,
        "q_est_orders_like_q_adv": round(float(alike.mean()), 3),
        "corridor": {"x": x, "y": np.round(ys, 2).tolist(), "pi_safe_mean_action": np.round(mean, 2).tolist(),
                     **{f"q_est_{name}": np.round(q_est(line, a), 3).tolist() for name, a in at.items()},
                     **{f"q_adv_{name}": np.round(q_adv(line, a), 3).tolist() for name, a in at.items()}},
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="a TAS-RL run folder with adversary/ and safety/")
    parser.add_argument("--states", type=int, default=400, help="states drawn, one action pair each (default 400)")
    parser.add_argument("--x", type=float, default=-50.0, help="x of the corridor line (default -50, the start)")
    parser.add_argument("--seed", type=int, default=0, help="numpy seed of the draws (default 0)")
    parser.add_argument("--run-seed", type=int, default=0,
                        help="which seed i of a --seeds N run folder to read, 0 ... N-1 (default 0)")
    args = parser.parse_args(argv)
    if args.states <= 0:
        parser.error(f"--states must be positive, got {args.states}")
    print(json.dumps(report(args.run, args.states, args.x, args.seed, args.run_seed)))


if __name__ == "__main__":
    main()
