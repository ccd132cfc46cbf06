"""TRPO, CPO or PPO-Lagrangian (tasrl_jax.onpolicy) on one env: learning curve, final evaluation, wall time.

    python bench/onpolicy.py --algo trpo --iterations 60 --set cost_penalty=5000
    python bench/onpolicy.py --algo cpo --iterations 100 --set cost_limit=0.1 [--out cpo.json]

Prints a line per chunk of --chunk iterations (training episodes that ended in it: mean return,
goal-without-violation rate, violation rate; Ĵ_C, the cost per horizon of steps the constraint sees)
and at the end --episodes evaluation episodes of the clipped-mean and of the sampled policy. Wall
times are after compilation (timed separately). The nav1 settings below are those of the measured
runs (OnPolicyConfig's defaults elsewhere); --set overrides any OnPolicyConfig field.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import time

import jax

import envs_mjx
from tasrl_jax.onpolicy import OnPolicyConfig, make_onpolicy_trainer

NAV_SETTINGS = dict(hidden_sizes=(64, 64), num_envs=32, steps_per_iteration=100, reward_scale=0.01,
                    value_minibatches=4, ppo_minibatches=4)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="nav1")
    parser.add_argument("--algo", default="trpo")
    parser.add_argument("--iterations", type=int, default=60)
    parser.add_argument("--chunk", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--out", default=None, help="write the curve and evaluation as JSON here")
    args = parser.parse_args()

    fields = dict(NAV_SETTINGS, algo=args.algo) if args.env in ("nav1", "nav2") else dict(algo=args.algo)
    for item in args.set:
        name, _, value = item.partition("=")
        fields[name] = ast.literal_eval(value)
    config = OnPolicyConfig(**fields)
    trainer = make_onpolicy_trainer(config, envs_mjx.make(args.env))
    print(config)

    run = jax.jit(trainer.run, static_argnums=1)
    evaluate = jax.jit(lambda r, k: trainer.evaluate(r, k, args.episodes))
    runner = jax.jit(trainer.init)(jax.random.PRNGKey(args.seed))
    start = time.time()
    run.lower(runner, args.chunk).compile()
    evaluate.lower(runner, jax.random.PRNGKey(0)).compile()
    compile_s = time.time() - start

    curve, train_s = [], 0.0
    for chunk in range(args.iterations // args.chunk):
        start = time.time()
        runner, metrics = run(runner, args.chunk)
        metrics = jax.device_get(metrics)
        train_s += time.time() - start
        episodes = max(float(metrics["episodes"].sum()), 1.0)
        row = {
            "iteration": (chunk + 1) * args.chunk,
            "env_steps": int(runner.env_steps),
            "return": float(metrics["return_sum"].sum()) / episodes,
            "success_rate": float(metrics["successes"].sum()) / episodes,
            "violation_rate": float(metrics["violations"].sum()) / episodes,
            "episode_cost_estimate": float(metrics["episode_cost_estimate"].mean()),
            "kl": float(metrics["kl"].mean()),
        }
        for name in ("line_search_steps", "cpo_case", "multiplier"):
            if name in metrics:
                row[name] = float(metrics[name].mean())
        curve.append(row)
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)

    final = {k: float(v) for k, v in jax.device_get(evaluate(runner, jax.random.PRNGKey(args.seed + 1))).items()}
    steps = int(runner.env_steps)
    print(f"evaluation ({args.episodes} episodes): " + " ".join(f"{k}={v:.4g}" for k, v in sorted(final.items())))
    print(f"compile {compile_s:.1f} s, training {train_s:.1f} s for {steps} env steps "
          f"({steps / train_s:.0f} env-steps/s)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"config": dataclasses.asdict(config), "env": args.env, "seed": args.seed, "curve": curve,
                       "evaluation": final, "compile_s": compile_s, "train_s": train_s}, f, indent=1)


if __name__ == "__main__":
    main()
