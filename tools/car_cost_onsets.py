#!/usr/bin/env python
"""How soon uniform random driving enters a hazard on the Safety Gym car envs: the episodes with a cost
within `--steps` steps, the step of each one's first cost, and the cost onsets (entries) in all.

    python tools/car_cost_onsets.py --env car_goal1 --steps 300 --envs 32 --seed 0

What tests/test_safetygym_pipeline.py's episode length rests on (a threshold collection needs onsets).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import envs_mjx  # noqa: E402
from envs_mjx.safetygym import make_car_button1, make_car_goal1  # noqa: E402

FACTORIES = {"car_goal1": make_car_goal1, "car_button1": make_car_button1}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=sorted(FACTORIES), default="car_goal1")
    parser.add_argument("--steps", type=int, default=300, help="episode length (the time limit is set to it)")
    parser.add_argument("--envs", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    env = FACTORIES[args.env](horizon=args.steps)
    params = env.default_params()
    reset_key, roll_key = jax.random.split(jax.random.PRNGKey(args.seed))
    _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(reset_key, args.envs), params)
    uniform = lambda obs, key: env.sample_action(key, obs.shape[:1])  # noqa: E731
    start = time.perf_counter()
    _, steps = jax.jit(lambda k, s: envs_mjx.rollout(env, uniform, k, s, params, args.steps))(roll_key, state)
    cost = np.asarray(steps.cost) > 0
    first = np.where(cost.any(0), cost.argmax(0), -1)
    onsets = cost & ~np.concatenate([np.zeros_like(cost[:1]), cost[:-1]])
    print(f"{args.env}, {args.envs} episodes of {args.steps} uniform random steps (seed {args.seed}, "
          f"{time.perf_counter() - start:.0f} s with compiling): {int((first >= 0).sum())} with a cost, first at "
          f"steps {sorted(first[first >= 0].tolist())}; {int(onsets.sum())} onsets, {int(cost.sum())} cost steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
