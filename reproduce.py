#!/usr/bin/env python
"""The paper's MuJoCo study in one command: train what is missing, run every sweep, write the tables.

    python reproduce.py                                  # nav1 nav2 maze x seeds 0-2 x TAS-RL + 7 baselines
    python reproduce.py --envs nav1 --seeds 1 --dry-run  # the plan and what is already done
    python reproduce.py --only tables                    # re-render results/paper/ from saved sweeps

Layout: RUNS/<env>/ is one run folder of every seed (`train.py --env E --seeds N`: each stage trains
the N seeds in one program, seed i with the keys of the run of seed i alone): the TAS-RL pipeline (task/,
adversary/, safety/, each seed's threshold and summary files) and every baseline (<algo>/) beside it;
seed i's agents are evaluated under seed i's π_adv. Sweeps (`eval.py --all-seeds`) go to
RUNS/results/<env>/, the tables to OUT/<env>/ (default results/paper/): perturbation (Tables 6-8, with
the paper's rows), dynamics (Table 5, nav1 and nav2), the threshold histograms and sensitivity sweeps
and the training curves (Fig. 4) of every seed, and OUT/README.md indexing them. A finished step is
reused, an interrupted training stage resumed (train.py's rules), so the command can be run again
after a stop.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

import eval as eval_cli
import train as train_cli
from tasrl_jax.config import BASELINE_ALGORITHMS
from tasrl_jax.driver import release_compiled
from tasrl_jax.progress import plot_metrics
from tasrl_jax.reports import write_results
from tasrl_jax.runs import RunLayout

ENVS = ("nav1", "nav2", "maze")
ALGOS = ("tasrl", "sac") + BASELINE_ALGORITHMS
DYNAMICS_ENVS = ("nav1", "nav2")  # Table 5
SWEEPS = ("perturbation", "dynamics")


@dataclasses.dataclass(frozen=True)
class Step:
    """One unit of the plan: `run()` does it, `done()` says whether its output already exists."""

    name: str
    run: Callable[[], int]
    done: Callable[[], bool]
    kind: str  # "train" | "sweep"


def run_folder(runs: Path, env: str) -> Path:
    return runs / env


def sweep_file(runs: Path, env: str, sweep: str) -> Path:
    return runs / "results" / env / f"{sweep}.json"


def plan(envs, seeds: int, algos, runs: Path, extra: list[str] = ()) -> list[Step]:
    """Every step of the study, in the order it runs: per env, the pipeline and each baseline (every
    seed in one program), then the sweeps (every seed). `extra` arguments go to every train.py call
    (e.g. --set budgets)."""
    steps = []
    baselines = [a for a in algos if a not in ("tasrl", "sac")]
    for env in envs:
        folder = run_folder(runs, env)
        layout = RunLayout(folder)
        common = ["--env", env, "--seeds", str(seeds), "--out", str(folder), *extra]
        steps.append(Step(f"{env}: TAS-RL pipeline", lambda common=common: train_cli.main(common),
                          lambda layout=layout: layout.summary_file.exists(), "train"))
        for algo in baselines:
            steps.append(Step(f"{env}: {algo}",
                              lambda common=common, algo=algo: train_cli.main([*common, "--algo", algo]),
                              lambda layout=layout, algo=algo: layout.finished(algo), "train"))
        for sweep in SWEEPS:
            if sweep == "dynamics" and env not in DYNAMICS_ENVS:
                continue
            target = sweep_file(runs, env, sweep)
            arguments = ["--env", env, "--sweep", sweep, "--runs", str(runs), "--out", str(target.parent.parent),
                         "--algos", *algos, "--all-seeds"]
            steps.append(Step(f"{env}: {sweep} sweep", lambda a=arguments: eval_cli.main(a),
                              lambda target=target: _has_algos(target, algos), "sweep"))
    return steps


def _has_algos(saved: Path, algos) -> bool:
    """A saved sweep that covers every algorithm asked for (a narrower one is run again)."""
    if not saved.exists():
        return False
    try:
        return set(algos) <= set(json.loads(saved.read_text()).get("algos", {}))
    except (ValueError, AttributeError):
        return False


def render(envs, seeds: int, runs: Path, out: Path, log=print) -> list[Path]:
    """results/paper/ from the saved sweeps and run folders (no training): the tables and figures, the
    threshold pictures of every seed, the training curves, and an index."""
    written = []
    for env in envs:
        for sweep in SWEEPS:
            found = sweep_file(runs, env, sweep)
            if found.exists():
                written += write_results(json.loads(found.read_text()), out).values()
        figures = out / env / "figures"
        figures.mkdir(parents=True, exist_ok=True)
        for seed in range(seeds):
            layout = RunLayout(run_folder(runs, env), seed)
            for source, name in ((layout.threshold_hist, "threshold_histogram"),
                                 (layout.sensitivity_plot, "threshold_sensitivity")):
                if source.exists():
                    target = figures / f"{env}_{name}_seed{seed}.png"
                    shutil.copyfile(source, target)
                    written.append(target)
        layout = RunLayout(run_folder(runs, env))
        for name, stages in (("sac_training_curves", ("task", "adversary")), ("safety_training_curves", ("safety",))):
            folders = [layout.stage(s) for s in stages if (layout.stage(s) / "metrics.jsonl").exists()]
            if folders:  # one line per stage and seed
                target = figures / f"{env}_{name}.png"
                plot_metrics(folders, target, title=f"{env}: {', '.join(stages)}, seeds 0-{seeds - 1}")
                written.append(target)
    out.mkdir(parents=True, exist_ok=True)
    (out / "README.md").write_text(index_page(out, seeds))
    log(f"[reproduce] wrote {len(written)} files under {out}")
    return written + [out / "README.md"]


def index_page(out: Path, seeds: int) -> str:
    """OUT/README.md: every env's tables and figures found under OUT, those of envs rendered by an
    earlier call included (`--envs maze` alone keeps nav1's and nav2's lines)."""
    index = ["# The paper's MuJoCo study", "",
             f"Seeds 0-{seeds - 1}; each table cell gives one value per training seed (s0 / s1 / ...).", ""]
    for env in ENVS:
        index += [f"- {env} {sweep}: [{sweep}.md]({env}/{sweep}.md)" for sweep in SWEEPS
                  if (out / env / f"{sweep}.md").exists()]
        if (out / env / "figures").is_dir():
            index.append(f"- {env} figures: `{env}/figures/`")
    return "\n".join(index) + "\n"


def first_table(markdown: str) -> list[str]:
    """The rows of the first Markdown table in `markdown`."""
    rows = []
    for line in markdown.split("\n"):
        if line.startswith("|"):
            rows.append(line)
        elif rows:
            break
    return rows


def update_docs(doc: Path, out: Path) -> list[str]:
    """Replace each marked section of `doc` with the table it names: the lines between
    `<!-- results/paper/<env>/<sweep>.md -->` and `<!-- end -->` become that file's first table (the
    violations, what Tables 6-8 count; the success, return and shield tables stay in the file, whose
    headings would break the page's). Returns the sections replaced."""
    if not doc.exists():
        return []
    lines, replaced, result = doc.read_text().split("\n"), [], []
    i = 0
    while i < len(lines):
        line = lines[i]
        result.append(line)
        marker = line.strip()
        if marker.startswith("<!-- results/paper/") and marker.endswith(".md -->"):
            source = out / marker[len("<!-- results/paper/"):-len(" -->")]
            end = next((j for j in range(i + 1, len(lines)) if lines[j].strip() == "<!-- end -->"), None)
            if source.exists() and end is not None:
                result += first_table(source.read_text()) + [lines[end]]
                replaced.append(str(source))
                i = end
        i += 1
    if replaced:
        doc.write_text("\n".join(result))
    return replaced


def execute(steps: list[Step], log=print) -> int:
    """Run the steps not done yet, with a progress line across the whole plan."""
    pending = [step for step in steps if not step.done()]
    start, spent = time.perf_counter(), {"train": [], "sweep": []}
    log(f"[reproduce] {len(steps)} steps, {len(steps) - len(pending)} already done")
    for k, step in enumerate(pending, 1):
        left = [s.kind for s in pending[k - 1:]]
        typical = {kind: (sum(times) / len(times)) for kind, times in spent.items() if times}
        estimate = (f", about {sum(typical[kind] for kind in left) / 60:.0f} min left"
                    if all(kind in typical for kind in left) else "")
        log(f"[reproduce] step {k}/{len(pending)}: {step.name} (elapsed {(time.perf_counter() - start) / 60:.1f} min"
            f"{estimate})")
        step_start = time.perf_counter()
        if step.run() != 0:
            log(f"[reproduce] error: {step.name} failed; fix it and run the same command again "
                "(finished steps are kept)")
            return 1
        spent[step.kind].append(time.perf_counter() - step_start)
        release_compiled()  # each step compiles its own programs; kept, their memory maps would add up
    log(f"[reproduce] all {len(steps)} steps done in {(time.perf_counter() - start) / 60:.1f} min")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=ENVS, help="default: all three")
    parser.add_argument("--seeds", type=int, default=3, help="training seeds 0..N-1 (default 3)")
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS,
                        help="default: TAS-RL, SAC and the six baselines")
    parser.add_argument("--runs", default="runs/paper", help="run folders (default runs/paper/)")
    parser.add_argument("--out", default="results/paper", help="tables and figures (default results/paper/)")
    parser.add_argument("--dry-run", action="store_true", help="print the plan and what is done, run nothing")
    parser.add_argument("--only", choices=("tables",), help="tables: re-render OUT from saved sweeps, train nothing")
    parser.add_argument("--docs", default="docs/results.md",
                        help="a page whose marked sections (<!-- results/paper/<env>/<sweep>.md --> ... <!-- end -->) "
                             "get the new tables (default docs/results.md; none: leave pages alone)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override for every training step (as train.py --set)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be at least 1, got {args.seeds}")
    if "tasrl" not in args.algos:
        parser.error("--algos must include tasrl: the pipeline trains π_adv, which every perturbation sweep uses")
    runs, out = Path(args.runs), Path(args.out)
    extra = [item for text in args.set for item in ("--set", text)]
    steps = plan(args.envs, args.seeds, args.algos, runs, extra)
    if args.dry_run:
        for k, step in enumerate(steps, 1):
            print(f"{k:3d}. [{'done' if step.done() else 'todo'}] {step.name}")
        print(f"{sum(step.done() for step in steps)} of {len(steps)} steps done; tables -> {out}")
        return 0
    if args.only != "tables" and execute(steps) != 0:
        return 1
    render(args.envs, args.seeds, runs, out)
    if args.docs != "none":
        for section in update_docs(Path(args.docs), out):
            print(f"[reproduce] {args.docs}: the section of {section} now shows these results")
    return 0


if __name__ == "__main__":
    sys.exit(main())
