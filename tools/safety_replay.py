#!/usr/bin/env python
"""Replay a run's safety stage one iteration at a time and show where π_safe heads from the start states.

The stage's own program, keys, agents and T_shield (its first iterations equal the stage's to the digit;
`--set safety.KEY=VALUE` replays a variant on the same task, adversary and threshold). After each
iteration, per seed: the evaluation the stage would log (π_safe alone's safety ratio, the shielded
violations at AAA 0 / 100 %), π_safe's mean action averaged over 64 start states, and the direction of the
least risky unit action there by Q_est (what π_safe follows) and by Q_adv (what Q_est's target holds for
the action taken): if the two disagree, π_safe is following a slope its target does not have. For envs
with 2-D actions (nav1, nav2, the maze, the cars).

    python tools/safety_replay.py runs/paper/nav2 --iterations 20             # one JSON line per iteration
    python tools/safety_replay.py runs/paper/nav2 --iterations 40 --set safety.critic_uniform_actions=0.5 > r.jsonl
    python tools/safety_replay.py --plot r.jsonl --out curves.png --title "nav2"   # Fig. 4-style curves of it
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tasrl_jax.config import config_from_json_dict
from tasrl_jax.config_io import ConfigError, apply_overrides
from tasrl_jax.driver import seed_roots, stack_seeds
from tasrl_jax.runs import RunLayout, load_policy, load_run_config
from tasrl_jax.tasrl.train import _programs
from tasrl_jax.tasrl.trainer import FrozenAgents, make_safety_trainer

DIRECTIONS = 16  # unit actions on a ring, every 22.5 degrees


def with_safety_overrides(saved: dict, overrides: list[str]):
    """The run's saved config with `safety.KEY=VALUE` changes, parsed and validated as `train.py --set`."""
    for item in overrides:
        if not item.startswith("safety."):
            raise SystemExit(f"--set takes safety.KEY=VALUE (the replay trains only π_safe), got {item!r}")
    try:
        return config_from_json_dict(apply_overrides(saved["config"], overrides))
    except ConfigError as error:
        raise SystemExit(f"--set: {error}") from None


def replay(run_dir: Path, iterations: int, overrides: list[str], log=print) -> list[dict]:
    layout = RunLayout(run_dir)
    saved, _ = load_run_config(layout.safety)
    config = with_safety_overrides(saved, overrides)
    seeds = config.num_seeds
    thresholds = [s["eval_threshold"] for s in json.loads((layout.safety / "eval.json").read_text())["seeds"]]
    tasks = [load_policy(layout.task, env=config.env, seed=i) for i in range(seeds)]
    adversaries = [load_policy(layout.adversary, env=config.env, seed=i) for i in range(seeds)]
    frozen = jax.device_put(FrozenAgents(task=stack_seeds([p.params for p in tasks]),
                                         adversary=stack_seeds([p.params for p in adversaries])))
    trainer = make_safety_trainer(config)
    init, run, evaluate = _programs(trainer, seeds)
    train_keys, eval_roots = seed_roots(config)
    runner = init(train_keys, frozen)
    start_keys = jax.random.split(jax.random.PRNGKey(7), 64)
    starts = jax.vmap(lambda k: trainer.env.reset(k, trainer.env_params)[0])(start_keys)
    angles = np.linspace(0.0, 360.0, DIRECTIONS, endpoint=False)
    ring = jnp.asarray(np.stack([np.cos(np.radians(angles)), np.sin(np.radians(angles))], -1), jnp.float32)

    def ring_risk(q_values, params, heads):  # (DIRECTIONS,): the mean over start states of the heads' max / min
        values = jax.vmap(lambda a: q_values(params, starts, jnp.broadcast_to(a, (len(starts), 2))))(ring)
        return np.asarray(heads(values, axis=-1) if values.ndim == 3 else values).mean(-1)

    rows = []
    for iteration in range(1, iterations + 1):
        runner, _ = run(runner, 1)
        keys = jnp.stack([jax.random.fold_in(root, iteration) for root in eval_roots])
        evaluation = evaluate(runner.state.params.policy, runner.frozen, keys, jnp.asarray(thresholds, jnp.float32),
                              config.safety.eval_episodes)
        row = {"iteration": iteration, "seeds": []}
        for s in range(seeds):
            params = jax.tree.map(lambda x: x[s], runner.state.params)  # noqa: B023 (used at once)
            adversary = jax.tree.map(lambda x: x[s], runner.frozen.adversary)  # noqa: B023
            q_est = ring_risk(trainer.networks.q_values, params.critic, jnp.max)  # π_safe's loss reads the max
            q_adv = ring_risk(trainer.adversary_networks.q_values, adversary.critic, jnp.min)  # Q_adv: the min
            row["seeds"].append({
                "seed": config.seed + s,
                "safety_ratio": round(float(evaluation["safety_ratio"][s]), 3),
                "shielded_violations_aaa0_aaa100": [int(evaluation["shielded_violations_aaa0"][s]),
                                                    int(evaluation["shielded_violations_aaa100"][s])],
                "start_mean_action": [round(float(v), 2) for v in
                                      np.asarray(trainer.networks.mode(params.policy, starts)).mean(0)],
                "least_risky_direction_q_est_deg": float(angles[np.argmin(q_est)]),
                "least_risky_direction_q_adv_deg": float(angles[np.argmin(q_adv)]),
                "q_est_ring_range": [round(float(q_est.min()), 3), round(float(q_est.max()), 3)],
                "q_adv_ring_range": [round(float(q_adv.min()), 3), round(float(q_adv.max()), 3)],
            })
        log(json.dumps(row))
        rows.append(row)
    return rows


def plot(rows: list[dict], out: Path, title: str | None = None) -> Path:
    """π_safe alone's safety ratio and the shielded violations at AAA 0 / 100 % against the iteration,
    one line per seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("π_safe alone: safety ratio", lambda s: s["safety_ratio"]),
              ("shielded violations, AAA 0 %", lambda s: s["shielded_violations_aaa0_aaa100"][0]),
              ("shielded violations, AAA 100 %", lambda s: s["shielded_violations_aaa0_aaa100"][1]))
    fig, axes = plt.subplots(1, len(panels), figsize=(11, 3.0))
    for axis, (name, value) in zip(axes, panels):
        for k, first in enumerate(rows[0]["seeds"]):
            axis.plot([r["iteration"] for r in rows], [value(r["seeds"][k]) for r in rows], "o-", markersize=3,
                      label=f"seed {first['seed']}")
        axis.set_title(name, fontsize=9)
        axis.set_ylim(*((-0.05, 1.05) if "ratio" in name else (-3, 103)))
        axis.set_xlabel("iteration")
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, nargs="?",
                        help="a pipeline folder with task/, adversary/, safety/ (e.g. runs/paper/nav2)")
    parser.add_argument("--plot", type=Path, metavar="JSONL", help="draw a replay's output instead of replaying")
    parser.add_argument("--out", type=Path, default=Path("safety_replay.png"), help="the --plot picture")
    parser.add_argument("--title", help="the --plot picture's title")
    parser.add_argument("--iterations", type=int, default=20, help="iterations to replay (default 20)")
    parser.add_argument("--set", action="append", default=[], metavar="safety.KEY=VALUE",
                        help="a change to the saved safety config, for a variant")
    args = parser.parse_args(argv)
    if args.plot is not None:
        rows = [json.loads(line) for line in args.plot.read_text().splitlines() if line.strip()]
        if not rows:
            parser.error(f"{args.plot} holds no replayed iteration")
        print(plot(rows, args.out, args.title))
        return 0
    if args.run_dir is None:
        parser.error("give a run folder to replay, or --plot JSONL")
    if args.iterations < 1:
        parser.error(f"--iterations must be at least 1, got {args.iterations}")
    replay(args.run_dir, args.iterations, args.set)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
