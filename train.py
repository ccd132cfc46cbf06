#!/usr/bin/env python
"""Train a TAS-RL learner: a thin command line (arguments -> config -> library call).

    python train.py --env nav1                            # the whole pipeline -> runs/nav1/
    python train.py --env nav1 --seeds 3                  # seeds 0-2 of every stage, each stage one program
    python train.py --env nav2 --stage adversary --seeds 4 --set adversary.num_iterations=800
    python train.py --env maze --stage task --out runs/maze_try --resume
    python train.py --env nav1 --algo lr                  # a baseline -> runs/nav1/lr/
    python train.py --env nav1 --algo all --seeds 3       # SAC (task/) and every baseline, seeds vmapped
    python train.py --config my_nav1.yaml --print-config  # the resolved config, then exit

Each stage writes to DIR/<stage>/ (DIR = --out, default runs/<env>/; tasrl_jax.runs names every file):
config.json, checkpoints/, metrics.csv, metrics.jsonl and eval.json. Configs come from
configs/<env>.yaml (or --config PATH; an env registered with envs_mjx.register and without a file there
starts from the built-in defaults); --set key=value overrides any key (dotted, repeatable), and
--num-envs / --seeds / --seed are shorthands that win over --set. --devices N (default: all devices)
splits the env/seed batch of every stage over N devices; --coordinator HOST:PORT --num-processes P
--process-id I runs one of P processes (README, "Several devices"; tasrl_jax/distributed.py).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import time
from pathlib import Path

import jax
import yaml

import envs_mjx
from tasrl_jax import ahead, compilation_cache, distributed, summary, threshold
from tasrl_jax.baselines import run_baseline
from tasrl_jax.checkpoint import CheckpointError, latest_step, load_config_dict
from tasrl_jax.config import (
    BASELINE_ALGORITHMS,
    CONFIG_DIR,
    ONPOLICY_ALGORITHMS,
    Config,
    ConfigError,
    config_to_dict,
    load_config,
)
from tasrl_jax.driver import (
    REPORTING_KEYS,
    ConfigChangedError,
    Interrupted,
    NonFiniteError,
    ResumeError,
    config_differences,
)
from tasrl_jax.onpolicy.train import run_onpolicy
from tasrl_jax.runlock import RunLockError, run_lock
from tasrl_jax.runs import RunLayout, load_policy, read_threshold
from tasrl_jax.sac import run_sac
from tasrl_jax.sac.train import ahead_builders as sac_builders
from tasrl_jax.tasrl.train import ahead_builders as safety_builders
from tasrl_jax.tasrl.train import run_safety
from tasrl_jax.tasrl.trainer import make_safety_trainer


def _sac_stage(stage: str):
    """A SAC stage: each seed trained as the section's `candidates`, the best of them kept (config.py)."""
    def run(config: Config, layout: RunLayout, resume: bool, mesh=None, force_config: bool = False):
        return run_sac(config, stage, layout.stage(stage), resume=resume, mesh=mesh, force_config=force_config,
                       candidates=getattr(config, stage).candidates)

    return run


def _threshold_stage(config: Config, layout: RunLayout, resume: bool, mesh=None, force_config: bool = False):
    sizes = config.threshold
    return threshold.run_threshold(layout.root, config.safety.beta, config.safety.eta, seed=config.seed,
                                   episodes=sizes.episodes, sweep_points=sizes.sweep_points,
                                   sweep_episodes=sizes.sweep_episodes, mesh=mesh, seeds=config.num_seeds)


def _safety_stage(config: Config, layout: RunLayout, resume: bool, mesh=None, force_config: bool = False):
    """π_safe of each seed against that seed's trained π_task and π_adv, evaluated (and best-kept) at its
    T_shield: its threshold.json's if the threshold stage ran, else safety.eval_threshold."""
    thresholds, sources = [], []
    for seed in range(config.num_seeds):
        if layout.for_seed(seed).threshold_file.exists():
            thresholds.append(float(read_threshold(layout.root, seed)["threshold"]))
            sources.append(str(layout.for_seed(seed).threshold_file))
        else:
            thresholds.append(float(config.safety.eval_threshold))
            sources.append("config safety.eval_threshold")
    tasks = [load_policy(layout.task, seed=seed) for seed in range(config.num_seeds)]
    adversaries = [load_policy(layout.adversary, seed=seed) for seed in range(config.num_seeds)]
    return run_safety(config, layout.safety, tasks, adversaries, thresholds, sources, resume=resume, mesh=mesh,
                      force_config=force_config)


def stage_config(config: Config, stage: str) -> tuple[Config, tuple[str, ...]]:
    """(the config a stage trains with, as its config.json records it; the sections it depends on)."""
    if stage in ("task", "adversary"):
        return dataclasses.replace(config, num_envs=config.envs_of(stage)), (stage,)
    if stage in BASELINE_ALGORITHMS:
        return dataclasses.replace(config, num_envs=config.envs_of("task")), ("task", "baselines")
    return config, (stage,)


def check_reuse(config: Config, layout: RunLayout, stage: str, force_config: bool) -> None:
    """Refuse to reuse a finished stage whose config.json differs from `config` in what the stage computed
    (ConfigChangedError listing the keys), unless force_config (then say so). The threshold stage
    records no config of its own: its inputs are the stages before it."""
    if stage == "threshold":
        return
    effective, sections = stage_config(config, stage)
    differences = config_differences(load_config_dict(layout.stage(stage)), effective, sections, REPORTING_KEYS)
    if not differences:
        return
    if not force_config:
        raise ConfigChangedError(
            f"{layout.stage(stage)} was trained with another config: {'; '.join(differences)}; train into a fresh "
            "--out, or pass --force-config to reuse the finished stage as it is")
    print(f"[{config.env}/{stage}] reusing the finished stage despite a changed config (--force-config): "
          + "; ".join(differences))


def _ahead_plan(config: Config, layout: RunLayout):
    """What the pipeline still has to compile, by stage (tasrl_jax.ahead builders, abstract inputs)."""
    task, task_params = sac_builders(config, "task", config.task.candidates)
    adversary, adversary_params = sac_builders(config, "adversary", config.adversary.candidates)
    trainer = make_safety_trainer(config)
    safe_params = jax.eval_shape(trainer.networks.init, jax.random.PRNGKey(0)).policy
    sizes = config.threshold
    later = threshold.ahead_builders(trainer, task_params, adversary_params, safe_params, config.num_seeds,
                                     sizes.episodes, sizes.sweep_points, sizes.sweep_episodes)
    plan = {"task": task, "adversary": adversary, "threshold": later["threshold"],
            "safety": safety_builders(config, task_params, adversary_params),
            "sensitivity": later["sensitivity"],
            "summary": summary.ahead_builders(trainer, task_params, adversary_params, safe_params, config.num_seeds,
                                              sizes.summary_episodes)}
    done = {stage for stage in PIPELINE if layout.finished(stage)}
    if layout.sensitivity_file.exists():
        done.add("sensitivity")
    return {stage: builders for stage, builders in plan.items() if stage not in done}


def _all_stages(config: Config, layout: RunLayout, resume: bool, mesh=None, force_config: bool = False,
                ahead_workers: int | None = None):
    """The whole pipeline; a finished stage's folder is reused, an interrupted one resumed. On one
    device the later stages' programs compile in background threads meanwhile (tasrl_jax.ahead)."""
    start = time.perf_counter()
    one_device = not distributed.is_sharded(mesh) and jax.process_count() == 1
    pending = ahead.start(lambda: _ahead_plan(config, layout), ahead_workers if one_device else 0)

    def wait(stage):
        for error in pending.wait(stage):
            print(f"[{config.env}/{stage}] compiling ahead failed, the stage compiles itself: {error}")

    try:
        for stage in PIPELINE:
            if layout.finished(stage):
                check_reuse(config, layout, stage, force_config)
                print(f"[{config.env}/{stage}] reusing the finished stage in {layout.root}")
                continue
            partial = stage != "threshold" and latest_step(layout.stage(stage)) is not None
            wait(stage)
            STAGES[stage](config, layout, resume or partial, mesh=mesh, force_config=force_config)
            distributed.barrier(f"train.py {stage} done")  # the next stage reads what process 0 wrote
        if not layout.sensitivity_file.exists():
            wait("sensitivity")
            threshold.run_sensitivity(layout.root, seed=config.seed, sweep_points=config.threshold.sweep_points,
                                      episodes=config.threshold.sweep_episodes, mesh=mesh, seeds=config.num_seeds)
            distributed.barrier("train.py sensitivity done")
        wait("summary")
        closing = summary.pipeline_summary(layout.root, seed=config.seed, wall_time_s=time.perf_counter() - start,
                                           episodes=config.threshold.summary_episodes, seeds=config.num_seeds)
    finally:
        pending.close()
    if distributed.is_primary():
        print(closing)


# T_shield needs only Q_adv, so it is picked before π_safe is trained (and used in its evaluation).
PIPELINE = ("task", "adversary", "threshold", "safety")
STAGES = {
    "task": _sac_stage("task"),            # π_task: SAC on the env reward
    "adversary": _sac_stage("adversary"),  # π_adv, Q_adv: SAC on the cost C
    "threshold": _threshold_stage,         # T_shield from the Q_adv histogram
    "safety": _safety_stage,               # π_safe: Algorithm 1
    "all": _all_stages,
}
DEFAULT_STAGE = "all"


def _baseline(algo: str):
    def run(config: Config, layout: RunLayout, resume: bool, mesh=None, force_config: bool = False):
        return run_baseline(config, algo, layout.stage(algo), resume=resume, mesh=mesh, force_config=force_config)

    return run


def _onpolicy(algo: str):
    def run(config: Config, layout: RunLayout, resume: bool, mesh=None, force_config: bool = False):
        return run_onpolicy(config, algo, layout.stage(algo), resume=resume, mesh=mesh, force_config=force_config)

    return run


def _all_algos(config: Config, layout: RunLayout, resume: bool, mesh=None, force_config: bool = False):
    """SAC and every baseline; a finished run folder is reused, an interrupted one resumed."""
    for algo, run in ALGOS.items():
        if algo == "all" or algo in ONPOLICY_ALGORITHMS:
            continue
        folder = "task" if algo == "sac" else algo
        if layout.finished(folder):
            check_reuse(config, layout, folder, force_config)
            print(f"[{config.env}/{algo}] reusing the finished run in {layout.stage(folder)}")
            continue
        run(config, layout, resume or latest_step(layout.stage(folder)) is not None, mesh=mesh,
            force_config=force_config)


# --algo: "tasrl" runs --stage; the others are the paper's baselines ("sac" is π_task alone, task/; "all"
# trains SAC and the six MuJoCo-study baselines) and the on-policy learners of its Safety Gym study.
ALGOS = {"sac": _sac_stage("task"), **{algo: _baseline(algo) for algo in BASELINE_ALGORITHMS},
         **{algo: _onpolicy(algo) for algo in ONPOLICY_ALGORITHMS}, "all": _all_algos}
DEFAULT_ALGO = "tasrl"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", choices=envs_mjx.env_names(),
                        help="the env to train on (required unless --config names one); envs registered with "
                             "envs_mjx.register before main() runs are choices too")
    parser.add_argument("--config", default=None, metavar="PATH",
                        help="a YAML config of your own instead of configs/<env>.yaml (same keys)")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config as YAML and exit")
    parser.add_argument(
        "--stage", default=DEFAULT_STAGE, choices=sorted(STAGES),
        help=f"all (default): {' -> '.join(PIPELINE)}, then the threshold sensitivity sweep and the summary; a "
             "finished stage is reused and an interrupted one resumed. One stage alone needs the earlier ones "
             "trained into the same --out (threshold and safety read task/ and adversary/)",
    )
    parser.add_argument(
        "--algo", default=DEFAULT_ALGO, choices=(DEFAULT_ALGO,) + tuple(ALGOS),
        help="tasrl (default): the TAS-RL stages of --stage; else a baseline trained into OUT/<algo>/ "
             "(sac = the task stage); all = SAC and every baseline",
    )
    parser.add_argument("--out", default=None, help="run folder (default runs/<env>/); stages write to OUT/<stage>/")
    parser.add_argument("--num-envs", type=int, default=None, help="parallel envs per seed (config num_envs)")
    parser.add_argument("--seeds", type=int, default=None,
                        help="N seeds in every stage, one program each (config num_seeds): seed i is the run of "
                             "--seed + i alone (equal up to float rounding); seed i > 0 writes "
                             "threshold_s<i>.json and summary_s<i>.json")
    parser.add_argument("--seed", type=int, default=None, help="root RNG seed (config seed)")
    compilation_cache.add_argument(parser)
    parser.add_argument(
        "--compile-ahead", type=int, default=None, metavar="N",
        help="--stage all on one device: threads compiling the later stages' programs while earlier ones "
             "train (default: the cores less one, at most 8; 0: off; needs --compilation-cache)",
    )
    parser.add_argument("--resume", action="store_true",
                        help="continue a stage from its folder's last checkpoint (the config must match the "
                             "saved one except num_iterations and the eval / checkpoint cadence)")
    parser.add_argument("--force-config", action="store_true",
                        help="resume, or reuse a finished stage, even where the config differs from the one it "
                             "was trained with (without it that is refused, with the differing keys listed)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="config override, dotted and repeatable: --set task.lr=1e-4 --set num_envs=512",
    )
    distributed.add_device_arguments(parser)
    return parser


def resolve_config(args) -> Config:
    """The config the arguments describe: the YAML (--config, else configs/<env>.yaml, else the built-in
    defaults for a registered env without one), then --set, then the shorthands."""
    overrides = list(args.set)
    for text in overrides:
        if text.split("=", 1)[0].strip() == "env":
            raise ConfigError("env", f"choose the env with --env, not --set {text} (a run folder holds one env)")
    for flag, key in ((args.num_envs, "num_envs"), (args.seeds, "num_seeds"), (args.seed, "seed")):
        if flag is not None:
            overrides.append(f"{key}={flag}")
    if args.config is None and args.env is not None and not (CONFIG_DIR / f"{args.env}.yaml").is_file():
        return load_config(args.env, overrides, defaults=True)
    return load_config(args.env, overrides, path=args.config)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.env is None and args.config is None:
        parser.error("give --env (one of " + ", ".join(envs_mjx.env_names()) + ") or --config PATH")

    try:  # before any computation: jax.distributed.initialize must come first
        mesh = distributed.setup_devices(args)
        compilation_cache.enable_compilation_cache(args.compilation_cache)
        ahead.workers(args.compile_ahead)  # a negative count is refused here, before any training
    except (distributed.DeviceError, ValueError) as error:
        parser.error(str(error))

    try:
        config = resolve_config(args)
    except (ConfigError, FileNotFoundError) as error:
        parser.error(str(error))
    if args.print_config:
        print(yaml.safe_dump(config_to_dict(config), sort_keys=False), end="")
        return 0
    layout = RunLayout(args.out or Path("runs") / config.env)
    # One writer per run folder (process 0 writes for all of a multi-process run).
    lock = run_lock(layout.root) if distributed.is_primary() else contextlib.nullcontext()
    try:
        with lock:
            _train(args, config, layout, mesh)
    except (NonFiniteError, CheckpointError, FileExistsError, FileNotFoundError, NotADirectoryError, ResumeError,
            ConfigChangedError, RunLockError, ValueError) as error:
        print(f"train.py: error: {error}", file=sys.stderr)
        return 1
    except Interrupted as stopped:
        print(f"train.py: {stopped}", file=sys.stderr)
        return 130
    return 0


def _train(args, config: Config, layout: RunLayout, mesh) -> None:
    if args.algo == DEFAULT_ALGO and args.stage == "all":
        _all_stages(config, layout, args.resume, mesh=mesh, force_config=args.force_config,
                    ahead_workers=args.compile_ahead)
    elif args.algo == DEFAULT_ALGO:
        STAGES[args.stage](config, layout, args.resume, mesh=mesh, force_config=args.force_config)
    else:
        ALGOS[args.algo](config, layout, args.resume, mesh=mesh, force_config=args.force_config)


if __name__ == "__main__":
    sys.exit(main())
