#!/usr/bin/env python
"""Train a TAS-RL learner: a thin command line (arguments -> config -> library call).

    python train.py --env nav1 --stage task
    python train.py --env nav2 --stage adversary --seeds 4 --set adversary.num_iterations=800
    python train.py --env maze --stage task --out runs/maze_try --resume

Each stage writes to DIR/<stage>/ (DIR = --out, default runs/<env>/): config.json, checkpoints/,
metrics.csv, metrics.jsonl and eval.json. Configs come from configs/<env>.yaml; --set key=value
overrides any key (dotted, repeatable), and --num-envs / --seeds / --seed are shorthands that win over
--set. Add a stage by adding an entry to STAGES: a function (config, out_dir, resume) -> result.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _sac_stage(stage: str):
    def run(config, out_dir: Path, resume: bool):
        from tasrl_jax.sac import run_sac

        return run_sac(config, stage, out_dir / stage, resume=resume)

    return run


def _safety_stage(config, out_dir: Path, resume: bool):
    from tasrl_jax.tasrl.train import run_safety

    return run_safety(config, out_dir / "safety", out_dir / "task", out_dir / "adversary", resume=resume)


def _threshold_stage(config, out_dir: Path, resume: bool):
    from tasrl_jax.threshold import run_threshold

    return run_threshold(out_dir, seed=config.seed)


def _finished(out_dir: Path, stage: str) -> bool:
    """A stage folder whose run completed (it writes eval.json / threshold.json last)."""
    return (out_dir / ("threshold.json" if stage == "threshold" else f"{stage}/eval.json")).exists()


def _all_stages(config, out_dir: Path, resume: bool):
    """The whole pipeline; a finished stage's folder is reused, an interrupted one resumed."""
    import time

    start = time.perf_counter()
    for stage in PIPELINE:
        if _finished(out_dir, stage):
            print(f"[{config.env}/{stage}] reusing the finished stage in {out_dir}")
            continue
        from tasrl_jax.checkpoint import latest_step

        partial = stage != "threshold" and latest_step(out_dir / stage) is not None
        STAGES[stage](config, out_dir, resume or partial)
    from tasrl_jax.threshold import run_sensitivity
    from tasrl_jax.summary import pipeline_summary

    if not (out_dir / "threshold_sensitivity.json").exists():
        run_sensitivity(out_dir, seed=config.seed)
    print(pipeline_summary(out_dir, seed=config.seed, wall_time_s=time.perf_counter() - start))


# T_shield needs only Q_adv, so it is picked before π_safe is trained (and used in its evaluation).
PIPELINE = ("task", "adversary", "threshold", "safety")
STAGES = {
    "task": _sac_stage("task"),            # π_task: SAC on the env reward
    "adversary": _sac_stage("adversary"),  # π_adv, Q_adv: SAC on the cost C
    "safety": _safety_stage,               # π_safe: Algorithm 1
    "threshold": _threshold_stage,         # T_shield from the Q_adv histogram
    "all": _all_stages,
}
DEFAULT_STAGE = "all"


def build_parser() -> argparse.ArgumentParser:
    import envs_mjx

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True, choices=envs_mjx.ENV_NAMES)
    parser.add_argument("--stage", default=DEFAULT_STAGE, choices=sorted(STAGES))
    parser.add_argument("--out", default=None, help="run folder (default runs/<env>/); stages write to OUT/<stage>/")
    parser.add_argument("--num-envs", type=int, default=None, help="parallel envs per seed (config num_envs)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds trained at once as a vmap (config num_seeds)")
    parser.add_argument("--seed", type=int, default=None, help="root RNG seed (config seed)")
    parser.add_argument("--resume", action="store_true", help="continue from the stage folder's last checkpoint")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="config override, dotted and repeatable: --set task.lr=1e-4 --set num_envs=512",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)

    from tasrl_jax.checkpoint import CheckpointError
    from tasrl_jax.config import ConfigError, load_config
    from tasrl_jax.sac import NonFiniteError, ResumeError
    from tasrl_jax.tasrl.train import NonFiniteError as SafetyNonFiniteError

    overrides = list(args.set)
    for flag, key in ((args.num_envs, "num_envs"), (args.seeds, "num_seeds"), (args.seed, "seed")):
        if flag is not None:
            overrides.append(f"{key}={flag}")
    try:
        config = load_config(args.env, overrides)
    except ConfigError as error:
        parser.error(str(error))
    out_dir = Path(args.out) if args.out else Path("runs") / args.env
    try:
        STAGES[args.stage](config, out_dir, args.resume)
    except (NonFiniteError, SafetyNonFiniteError, CheckpointError, FileExistsError, FileNotFoundError,
            ResumeError, ValueError) as error:
        print(f"train.py: error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
