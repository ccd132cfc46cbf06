#!/usr/bin/env python
"""Evaluate trained runs: the paper's robustness study as vmapped sweeps.

    python eval.py --env nav1 --sweep perturbation          # Tables 6–8: random / AAA × rates
    python eval.py --sweep dynamics                          # Table 5 × perturbations (nav1, nav2)
    python eval.py --env nav1 --sweep threshold              # violations and return against T_shield
    python eval.py --env nav1 --render 4                     # pictures and GIFs of episodes

Every algorithm with a trained run under RUNS/<env>/ is evaluated (TAS-RL = the shield around π_task,
SAC = π_task alone, and each baseline); `--algos` picks some. Outputs: OUT/<env>/<sweep>.{json,csv,md,png}.
Each algorithm's whole sweep is one compiled computation (tasrl_jax/sweeps.py); the same --seed gives
the same tables.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

import envs_mjx
from tasrl_jax import compilation_cache, distributed
from tasrl_jax.agents import AGENT_RUN_DIRS, available_agents, load_agent
from tasrl_jax.checkpoint import CheckpointError
from tasrl_jax.config import SAFE_ACTIONS
from tasrl_jax.perturb import MODES
from tasrl_jax.reports import write_behaviour_pictures, write_results
from tasrl_jax.runlock import RunLockError, run_lock
from tasrl_jax.runs import RunLayout, load_policy
from tasrl_jax.sweeps import DEFAULT_FACTORS, DEFAULT_RATES, PLACES, SWEEPS, record_episodes, run_sweep


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", nargs="+", choices=envs_mjx.env_names(),
                        help="env(s) to evaluate (default: nav1 nav2 for --sweep dynamics; required otherwise)")
    parser.add_argument("--sweep", choices=SWEEPS, help="which study to run")
    parser.add_argument("--runs", default="runs", help="folder holding <env>/<stage-or-algo>/ runs (default runs/)")
    parser.add_argument("--out", default="results", help="results folder (default results/)")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per grid point (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed (recorded in the results)")
    compilation_cache.add_argument(parser)
    parser.add_argument("--algos", nargs="+", default=None, help="algorithms (default: every trained one)")
    parser.add_argument("--all-seeds", action="store_true",
                        help="every training seed of each SAC / baseline run (train.py --seeds N), "
                             "not only the selected one; the tables give one value per seed")
    parser.add_argument("--modes", nargs="+", default=["random", "aaa"], metavar="MODE",
                        help=f"perturbations, of {', '.join(MODES)} (default random aaa)")
    parser.add_argument("--rates", nargs="+", type=float, default=list(DEFAULT_RATES),
                        help="perturbation rates in [0, 1] (default 0 .25 .5 .75 1)")
    parser.add_argument("--factors", nargs="+", type=float, default=None,
                        help=f"dynamics factors (default {' '.join(f'{f:g}' for f in DEFAULT_FACTORS)})")
    parser.add_argument("--thresholds", nargs="+", type=float, default=None,
                        help="T_shield values for --sweep threshold (default: the Q_adv range in threshold.json)")
    parser.add_argument("--perturb-at", default="policy", choices=PLACES + ("both",),
                        help="before the shield (policy, the paper's setting) or after it (actuator)")
    parser.add_argument("--safe-action", default=None, choices=SAFE_ACTIONS,
                        help="TAS-RL's π_safe in the shield: a sample (Algorithm 2) or its mean "
                             "(default: the run's safety.safe_action)")
    parser.add_argument("--render", type=int, default=0, metavar="N",
                        help="also draw N episodes of π_task alone and shielded, unperturbed and perturbed")
    parser.add_argument("--render-mode", default="aaa", choices=MODES, help="perturbation in the pictures")
    parser.add_argument("--render-rate", type=float, default=0.5, help="its rate (default 0.5)")
    distributed.add_device_arguments(parser)  # --devices N splits each grid point's episodes
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.sweep is None and not args.render:
        parser.error("nothing to do: give --sweep perturbation|dynamics|threshold and/or --render N")
    envs = args.env or (["nav1", "nav2"] if args.sweep == "dynamics" else None)
    if envs is None:
        parser.error("give --env (one or more of nav1 nav2 maze)")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")

    try:
        mesh = distributed.setup_devices(args)
        compilation_cache.enable_compilation_cache(args.compilation_cache)
    except (distributed.DeviceError, ValueError) as error:
        parser.error(str(error))
    places = ("policy", "actuator") if args.perturb_at == "both" else (args.perturb_at,)
    try:
        with run_lock(args.out) if distributed.is_primary() else contextlib.nullcontext():  # one writer of --out
            _evaluate(args, envs, places, mesh)
    except (FileNotFoundError, ValueError, CheckpointError, RunLockError) as error:
        print(f"eval.py: error: {error}", file=sys.stderr)
        return 1
    return 0


def _evaluate(args, envs, places, mesh) -> None:
    """Every requested sweep and picture of every env (process 0 writes the files)."""
    for env_name in envs:
        if args.sweep:
            if args.algos is None and args.sweep != "threshold":
                _check_not_narrower(env_name, args.sweep, Path(args.out), Path(args.runs) / env_name)
            result = run_sweep(args.sweep, env_name, args.runs, args.algos, args.modes, args.rates,
                               args.factors, args.thresholds, places, args.episodes, args.seed, mesh=mesh,
                               all_seeds=args.all_seeds, safe_action=args.safe_action)
            if not distributed.is_primary():
                continue  # one process writes the files
            paths = write_results(result, args.out)
            print(f"[{env_name}/{args.sweep}] wrote " + ", ".join(str(p) for p in paths.values()))
            print(paths["md"].read_text())
        if args.render and distributed.is_primary():
            written = write_behaviour_pictures(*_render_cases(env_name, args))
            print(f"[{env_name}/render] wrote " + ", ".join(str(p) for p in written))


def _check_not_narrower(env_name: str, sweep: str, out: Path, env_dir: Path) -> None:
    """Without --algos, refuse to replace saved results with a table that lacks an algorithm they had
    (a stage missing from the run folder would silently drop its row); --algos names a new set."""
    saved = out / env_name / f"{sweep}.json"
    if not saved.exists():
        return
    try:
        before = set(json.loads(saved.read_text()).get("algos", {}))
    except (ValueError, AttributeError):
        return  # not a results file of ours: write_results replaces it
    missing = sorted(before - set(available_agents(env_dir)))
    if missing:
        layout = RunLayout(env_dir)
        lacking = {algo: [d for d in AGENT_RUN_DIRS[algo] if not layout.stage(d).is_dir()] for algo in missing
                   if algo in AGENT_RUN_DIRS}
        detail = "; ".join(f"{algo} needs {', '.join(str(layout.stage(d)) for d in dirs)}"
                           for algo, dirs in lacking.items() if dirs)
        raise ValueError(f"{saved} has {', '.join(missing)}, which {env_dir} can no longer evaluate"
                         + (f" ({detail})" if detail else "") + "; pass --algos to write a table of the algorithms "
                         "given, or --out another folder")


def _render_cases(env_name: str, args):
    """(env, cases, out) for the pictures: π_task alone and shielded, without and with perturbation."""
    if not 0.0 <= args.render_rate <= 1.0:
        raise ValueError(f"--render-rate {args.render_rate} is outside [0, 1]")
    env = envs_mjx.make(env_name)
    env_dir = Path(args.runs) / env_name
    layout = RunLayout(env_dir)
    if not layout.adversary.is_dir():
        raise FileNotFoundError(f"no {layout.adversary}: train the pipeline first")
    adversary = load_policy(layout.adversary)
    cases = []
    for name, label in (("sac", "pi_task alone"), ("tasrl", "shielded pi_task")):
        agent = load_agent(env_dir, name, safe_action=args.safe_action)
        for mode, rate in (("random", 0.0), (args.render_mode, args.render_rate)):
            title = f"{label}, {mode} {rate:.0%}" if rate else f"{label}, unperturbed"
            place = "policy" if args.perturb_at == "both" else args.perturb_at
            cases.append((title, record_episodes(env, agent, adversary, mode, rate, place, args.render, args.seed)))
    return env, cases, args.out


if __name__ == "__main__":
    sys.exit(main())
