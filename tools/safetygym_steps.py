"""Safety-Gymnasium's own CPU loop (one env, C MuJoCo, Python `for`): the sequential baseline of
`bench/envs.py --envs car_goal1 car_button1`, which calls this script in the Python 3.10 reference venv
(see tools/record_safetygym.py for the venv) and reads the JSON line it prints.

    .sgref/bin/python tools/safetygym_steps.py --task goal1 --steps 2000 --repeats 3

Random actions, reset when an episode ends (1 000 steps). A short probe sets how many steps fit in
--max-seconds (all repeats together). Also prints the mean number of active contacts after a step.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import mujoco
import numpy as np
import safety_gymnasium

TASKS = {"goal1": "SafetyCarGoal1-v0", "button1": "SafetyCarButton1-v0"}
PROBE_STEPS = 20


def loop(env, rng: np.random.Generator, n: int) -> float:
    """Seconds for n env-steps with uniform random actions, resetting on episode end."""
    env.reset(seed=int(rng.integers(1 << 30)))
    start = time.perf_counter()
    for _ in range(n):
        _, _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2))
        if terminated or truncated:
            env.reset(seed=int(rng.integers(1 << 30)))
    return time.perf_counter() - start


def contacts_per_step(env, rng: np.random.Generator, n: int = 200) -> float:
    """Mean number of active MuJoCo contacts after an env step (random actions, one episode)."""
    env.reset(seed=int(rng.integers(1 << 30)))
    counts = []
    for _ in range(n):
        env.step(rng.uniform(-1, 1, 2))
        counts.append(env.unwrapped.task.data.ncon)
    return float(np.mean(counts))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=sorted(TASKS), required=True)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-seconds", type=float, default=60.0)
    args = parser.parse_args(argv)
    env = safety_gymnasium.make(TASKS[args.task])
    rng = np.random.default_rng(0)
    per_step = loop(env, rng, PROBE_STEPS) / PROBE_STEPS
    n, note = args.steps, ""
    if per_step * n * args.repeats > args.max_seconds:
        n = max(PROBE_STEPS, int(args.max_seconds / args.repeats / per_step))
        note = f"shrunk to {n} steps (budget {args.max_seconds:g} s)"
    times = [loop(env, rng, n) for _ in range(args.repeats)]
    print(json.dumps({"task": args.task, "steps": n, "times_s": times, "note": note,
                      "contacts_per_step": contacts_per_step(env, rng),
                      "label": f"Safety-Gymnasium {safety_gymnasium.__version__} on C MuJoCo {mujoco.__version__} "
                               f"(Python {platform.python_version()}), Python loop"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
