#!/usr/bin/env python
"""Train a TAS-RL learner: a thin command line (arguments -> config -> library call).

    python train.py --env nav1 --stage task
    python train.py --env nav2 --stage adversary --seeds 4 --set adversary.num_iterations=800
    python train.py --env maze --stage task --out runs/maze_try --resume
    python train.py --env nav1 --algo lr                  # a baseline -> runs/nav1/lr/
    python train.py --env nav1 --algo all --seeds 3       # SAC (task/) and every baseline, seeds vmapped

Each stage writes to DIR/<stage>/ (DIR = --out, default runs/<env>/): config.json, checkpoints/,
metrics.csv, metrics.jsonl and eval.json. Configs come from configs/<env>.yaml; --set key=value
overrides any key (dotted, repeatable), and --num-envs / --seeds / --seed are shorthands that win over
--set. Add a stage by adding an entry to STAGES: a function (config, out_dir, resume, mesh=None) -> result.
--devices N (default: all devices) splits the env/seed batch of every stage over N devices;
--coordinator HOST:PORT --num-processes P --process-id I runs one of P processes (README, "Several
devices"; tasrl_jax/distributed.py).
`--algo` (default tasrl: the stages above) trains a baseline of tasrl_jax.baselines instead, into
DIR/<algo>/ ("sac" is the task stage, DIR/task/); `--algo all` trains each one not finished yet.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tasrl_jax import compilation_cache


def _sac_config(config, stage: str):
    """The config a SAC stage trains with: its `candidates` seeds when that is more than num_seeds
    (train several, keep the best; config.py)."""
    import dataclasses

    candidates = getattr(config, stage).candidates
    return dataclasses.replace(config, num_seeds=candidates) if candidates > config.num_seeds else config


def _sac_stage(stage: str):
    def run(config, out_dir: Path, resume: bool, mesh=None):
        from tasrl_jax.sac import run_sac

        return run_sac(_sac_config(config, stage), stage, out_dir / stage, resume=resume, mesh=mesh)

    return run


def _safety_stage(config, out_dir: Path, resume: bool, mesh=None):
    from tasrl_jax.tasrl.train import run_safety

    return run_safety(config, out_dir / "safety", out_dir / "task", out_dir / "adversary", resume=resume, mesh=mesh)


def _threshold_stage(config, out_dir: Path, resume: bool, mesh=None):
    from tasrl_jax.threshold import run_threshold

    return run_threshold(out_dir, seed=config.seed, mesh=mesh)


def _finished(out_dir: Path, stage: str) -> bool:
    """A stage folder whose run completed (it writes eval.json / threshold.json last)."""
    return (out_dir / ("threshold.json" if stage == "threshold" else f"{stage}/eval.json")).exists()


def _ahead_plan(config, out_dir: Path):
    """What the pipeline still has to compile, by stage (tasrl_jax.ahead builders, abstract inputs)."""
    import jax

    from tasrl_jax import summary, threshold
    from tasrl_jax.sac.train import ahead_builders as sac_builders
    from tasrl_jax.tasrl.train import ahead_builders as safety_builders
    from tasrl_jax.tasrl.train import make_safety_trainer

    task, task_params = sac_builders(_sac_config(config, "task"), "task")
    adversary, adversary_params = sac_builders(_sac_config(config, "adversary"), "adversary")
    trainer = make_safety_trainer(config)
    safe_params = jax.eval_shape(trainer.init, jax.random.PRNGKey(0)).state.params.policy
    later = threshold.ahead_builders(trainer, task_params, adversary_params, safe_params)
    plan = {"task": task, "adversary": adversary, "threshold": later["threshold"],
            "safety": safety_builders(config, task_params, adversary_params),
            "sensitivity": later["sensitivity"],
            "summary": summary.ahead_builders(trainer, task_params, adversary_params, safe_params)}
    done = {stage for stage in PIPELINE if _finished(out_dir, stage)}
    if (out_dir / "threshold_sensitivity.json").exists():
        done.add("sensitivity")
    return {stage: builders for stage, builders in plan.items() if stage not in done}


def _all_stages(config, out_dir: Path, resume: bool, mesh=None, ahead_workers: int | None = None):
    """The whole pipeline; a finished stage's folder is reused, an interrupted one resumed. On one
    device the later stages' programs compile in background threads meanwhile (tasrl_jax.ahead)."""
    import time

    import jax

    from tasrl_jax import ahead, distributed

    start = time.perf_counter()
    one_device = not distributed.is_sharded(mesh) and jax.process_count() == 1
    pending = ahead.start(lambda: _ahead_plan(config, out_dir), ahead_workers if one_device else 0)

    def wait(stage):
        for error in pending.wait(stage):
            print(f"[{config.env}/{stage}] compiling ahead failed, the stage compiles itself: {error}")

    try:
        for stage in PIPELINE:
            if _finished(out_dir, stage):
                print(f"[{config.env}/{stage}] reusing the finished stage in {out_dir}")
                continue
            from tasrl_jax.checkpoint import latest_step

            partial = stage != "threshold" and latest_step(out_dir / stage) is not None
            wait(stage)
            STAGES[stage](config, out_dir, resume or partial, mesh=mesh)
            distributed.barrier(f"train.py {stage} done")  # the next stage reads what process 0 wrote
        from tasrl_jax.threshold import run_sensitivity
        from tasrl_jax.summary import pipeline_summary

        if not (out_dir / "threshold_sensitivity.json").exists():
            wait("sensitivity")
            run_sensitivity(out_dir, seed=config.seed, mesh=mesh)
            distributed.barrier("train.py sensitivity done")
        wait("summary")
        summary = pipeline_summary(out_dir, seed=config.seed, wall_time_s=time.perf_counter() - start)
    finally:
        pending.close()
    if distributed.is_primary():
        print(summary)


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


def _baseline(algo: str):
    def run(config, out_dir: Path, resume: bool, mesh=None):
        from tasrl_jax.baselines import run_baseline

        return run_baseline(config, algo, out_dir / algo, resume=resume, mesh=mesh)

    return run


def _all_algos(config, out_dir: Path, resume: bool, mesh=None):
    """SAC and every baseline; a finished run folder is reused, an interrupted one resumed."""
    from tasrl_jax.checkpoint import latest_step

    for algo in ALGOS:
        if algo == "all":
            continue
        folder = "task" if algo == "sac" else algo
        if _finished(out_dir, folder):
            print(f"[{config.env}/{algo}] reusing the finished run in {out_dir / folder}")
            continue
        ALGOS[algo](config, out_dir, resume or latest_step(out_dir / folder) is not None, mesh=mesh)


def _algo_names() -> tuple[str, ...]:
    from tasrl_jax.config import BASELINE_ALGORITHMS

    return ("sac",) + BASELINE_ALGORITHMS


# --algo: "tasrl" runs --stage; the others are the paper's baselines (SPEC §4); "sac" is π_task alone.
ALGOS = {"sac": _sac_stage("task"), **{algo: _baseline(algo) for algo in _algo_names()[1:]}, "all": _all_algos}
DEFAULT_ALGO = "tasrl"


def build_parser() -> argparse.ArgumentParser:
    import envs_mjx

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True, choices=envs_mjx.ENV_NAMES)
    parser.add_argument("--stage", default=DEFAULT_STAGE, choices=sorted(STAGES))
    parser.add_argument(
        "--algo", default=DEFAULT_ALGO, choices=(DEFAULT_ALGO,) + tuple(ALGOS),
        help="tasrl (default): the TAS-RL stages of --stage; else a baseline trained into OUT/<algo>/ "
             "(sac = the task stage); all = SAC and every baseline",
    )
    parser.add_argument("--out", default=None, help="run folder (default runs/<env>/); stages write to OUT/<stage>/")
    parser.add_argument("--num-envs", type=int, default=None, help="parallel envs per seed (config num_envs)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds trained at once as a vmap (config num_seeds)")
    parser.add_argument("--seed", type=int, default=None, help="root RNG seed (config seed)")
    compilation_cache.add_argument(parser)
    parser.add_argument(
        "--compile-ahead", type=int, default=None, metavar="N",
        help="--stage all on one device: threads compiling the later stages' programs while earlier ones "
             "train (default: the cores less one, at most 8; 0: off; needs --compilation-cache)",
    )
    parser.add_argument("--resume", action="store_true", help="continue from the stage folder's last checkpoint")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="config override, dotted and repeatable: --set task.lr=1e-4 --set num_envs=512",
    )
    from tasrl_jax.distributed import add_device_arguments

    add_device_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)

    from tasrl_jax.checkpoint import CheckpointError
    from tasrl_jax.config import ConfigError, load_config
    from tasrl_jax.sac import NonFiniteError, ResumeError
    from tasrl_jax.tasrl.train import NonFiniteError as SafetyNonFiniteError
    from tasrl_jax import ahead
    from tasrl_jax.distributed import DeviceError, setup_devices

    try:  # before any computation: jax.distributed.initialize must come first
        mesh = setup_devices(args)
        compilation_cache.enable_compilation_cache(args.compilation_cache)
        ahead.workers(args.compile_ahead)  # a negative count is refused here, before any training
    except (DeviceError, ValueError) as error:
        parser.error(str(error))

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
        if args.algo == DEFAULT_ALGO and args.stage == "all":
            _all_stages(config, out_dir, args.resume, mesh=mesh, ahead_workers=args.compile_ahead)
        elif args.algo == DEFAULT_ALGO:
            STAGES[args.stage](config, out_dir, args.resume, mesh=mesh)
        else:
            ALGOS[args.algo](config, out_dir, args.resume, mesh=mesh)
    except (NonFiniteError, SafetyNonFiniteError, CheckpointError, FileExistsError, FileNotFoundError,
            ResumeError, ValueError) as error:
        print(f"train.py: error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
