"""The progress line and the metrics files (CSV and JSON lines) of a training run.

    writer = MetricsWriter(run_dir, resume_from=None)   # or the iteration of the checkpoint resumed
    writer.write([{"iteration": 50, "seed": 0, "return": -812.5, ...}, ...])
    print(progress_line("nav1/task", [("it", "50/400"), ("return", -812.5, ".1f")]))

Rows are flat dicts of numbers and strings; the first row written fixes the CSV columns, and later rows
must have the same keys (use NaN for a value not measured this time). When a run resumes from a
checkpoint at iteration k, rows after k (written after that checkpoint by the interrupted run) are
dropped, so the files describe exactly the run that the checkpoints hold.

A row's `seed` is its training seed (`train.py --seed S --seeds N` trains S … S + N − 1) and, where a
seed trains several candidates, `candidate` says which (`lane_columns`). The same rows also go to
TensorBoard event files, in run_dir/tensorboard/seed_<S>/ or seed_<S>_candidate_<C>/ (one folder per
trained policy, so the tags are the CSV's column names): `tensorboard --logdir runs/` shows every stage.
Each numeric column is a scalar tag against the step column; NaN (not measured) is left out.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

from tensorboardX.event_file_writer import EventsWriter
from tensorboardX.proto.event_pb2 import Event
from tensorboardX.summary import scalar

from tasrl_jax.atomic import output_error
from tasrl_jax.distributed import is_primary

CSV_FILE = "metrics.csv"
JSONL_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"


class MetricsWriter:
    """Appends metric rows to run_dir/metrics.csv and run_dir/metrics.jsonl (process 0 only, when
    several processes train together; the others' writers do nothing)."""

    def __init__(self, run_dir: str | Path, resume_from: int | None = None, step_key: str = "iteration",
                 first_seed: int = 0, candidates: int = 1):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.run_dir / CSV_FILE
        self.jsonl_path = self.run_dir / JSONL_FILE
        self.step_key, self.first_seed, self.candidates = step_key, first_seed, candidates
        self.columns: list[str] | None = None
        self.active = is_primary()
        self.tensorboard_dir = self.run_dir / TENSORBOARD_DIR
        self._event_writers: dict[Any, EventsWriter] = {}
        if not self.active:
            return
        # The event files are rebuilt from the rows kept (none, or those up to the resumed checkpoint).
        shutil.rmtree(self.tensorboard_dir, ignore_errors=True)
        if resume_from is None:
            for path in (self.csv_path, self.jsonl_path):
                if path.exists():
                    path.unlink()
        else:
            self._truncate(resume_from)

    def _truncate(self, last_step: int) -> None:
        kept = []
        if self.jsonl_path.exists():
            with open(self.jsonl_path) as handle:
                for line in handle:
                    line = line.strip()
                    if not line:
                        continue
                    try:
                        row = json.loads(line)
                    except json.JSONDecodeError:
                        continue  # a line cut short by a kill
                    if row.get(self.step_key, math.inf) <= last_step:
                        kept.append({k: (math.nan if v is None else v) for k, v in row.items()})  # CSV: nan
        for path in (self.csv_path, self.jsonl_path):
            if path.exists():
                path.unlink()
        if kept:
            self.write(_named_by_training_seed(kept, self.first_seed, self.candidates))

    def write(self, rows: Iterable[Mapping[str, Any]]) -> None:
        rows = [dict(row) for row in rows]
        if not rows or not self.active:
            return
        if self.columns is None:
            self.columns = list(rows[0])
        for row in rows:
            if set(row) != set(self.columns):
                missing = sorted(set(self.columns) - set(row))
                extra = sorted(set(row) - set(self.columns))
                raise ValueError(f"metrics row keys differ from the columns: missing {missing}, extra {extra}")
        new_file = not self.csv_path.exists()
        sizes = {path: path.stat().st_size if path.exists() else None for path in (self.csv_path, self.jsonl_path)}
        path = self.csv_path
        try:
            with open(self.csv_path, "a", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=self.columns)
                if new_file:
                    writer.writeheader()
                writer.writerows(rows)
                handle.flush()
                os.fsync(handle.fileno())
            path = self.jsonl_path
            with open(self.jsonl_path, "a") as handle:
                for row in rows:
                    handle.write(json.dumps(_finite_or_none(row)) + "\n")
                handle.flush()
                os.fsync(handle.fileno())
        except OSError as error:  # a full disk: cut both files back to their rows before this call
            for written, size in sizes.items():
                if size is None:
                    written.unlink(missing_ok=True)
                elif written.exists():
                    os.truncate(written, size)
            raise output_error(path, error) from error
        self._write_events(rows)

    def _write_events(self, rows: list[dict]) -> None:
        """Each numeric column as a TensorBoard scalar (tag = column name) at step row[step_key].

        Written synchronously (no background thread), so the events are on disk when write() returns."""
        for row in rows:
            lane = lane_name(row).replace(" ", "_") if "seed" in row else "all"
            if lane not in self._event_writers:
                folder = self.tensorboard_dir / lane
                folder.mkdir(parents=True, exist_ok=True)
                self._event_writers[lane] = EventsWriter(str(folder / "events"))
            summaries = [scalar(tag, float(value)) for tag, value in row.items()
                         if tag not in (self.step_key, "seed", "candidate") and not isinstance(value, (str, bool))
                         and value is not None and math.isfinite(value)]
            event = Event(wall_time=time.time(), step=int(row[self.step_key]))
            for summary in summaries:
                event.summary.value.extend(summary.value)
            self._event_writers[lane].write_event(event)
        for writer in self._event_writers.values():
            writer.flush()

    def close(self) -> None:
        """Flush and close the event files (the CSV and JSON lines are complete after every write)."""
        for writer in self._event_writers.values():
            writer.close()
        self._event_writers.clear()


def _finite_or_none(row: Mapping[str, Any]) -> dict:
    """JSON has no NaN: write null for a value that was not measured."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}


def read_metrics(run_dir: str | Path) -> list[dict]:
    """The rows of run_dir/metrics.jsonl (null -> NaN); FileNotFoundError / ValueError naming the file."""
    path = Path(run_dir) / JSONL_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no {JSONL_FILE} in {run_dir} (not a training run folder?)")
    rows = []
    with open(path, encoding="utf-8", errors="replace") as handle:
        for number, line in enumerate(handle, 1):
            if line.strip():
                try:
                    row = json.loads(line)
                    rows.append({k: (math.nan if v is None else v) for k, v in row.items()})
                except (json.JSONDecodeError, AttributeError) as error:
                    raise ValueError(f"{path} line {number} is not a JSON object of metrics ({error})") from None
    return rows


def _format(value: Any, fmt: str | None) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return "-" if math.isnan(value) else str(value)
    if fmt:
        return format(value, fmt)
    return str(value)


def lane_columns(lane: int, first_seed: int, candidates: int = 1) -> dict:
    """The metrics columns naming row `lane` of a stage's vmapped stack: the training seed (`--seed` +
    lane // candidates, as `train.py --seed S --seeds N` numbers them) and, where a seed trains several
    candidates (SACConfig.candidates), which one."""
    columns = {"seed": first_seed + lane // candidates}
    if candidates > 1:
        columns["candidate"] = lane % candidates
    return columns


def _named_by_training_seed(rows: list[dict], first_seed: int, candidates: int) -> list[dict]:
    """Rows of a run written before rows named their training seed: their `seed` was the stack row
    (0 … seeds · candidates − 1), which lane_columns turns into seed and candidate. Rows already named
    so (every seed ≥ first_seed, and a candidate where there are several) come back as they are."""
    named = all(row.get("seed", first_seed) >= first_seed for row in rows) and (
        candidates == 1 or all("candidate" in row for row in rows))
    if named:
        return rows
    renamed = []
    for row in rows:  # in the row's own column order, the lane's columns where `seed` was
        new = {}
        for key, value in row.items():
            if key == "seed":
                new.update(lane_columns(int(value), first_seed, candidates))
            elif key != "candidate":
                new[key] = value
        renamed.append(new)
    return renamed


def lane_name(row: Mapping[str, Any]) -> str:
    """"seed S" or "seed S candidate C", for legends and TensorBoard folders."""
    name = f"seed {row.get('seed', 0)}"
    return name + (f" candidate {row['candidate']}" if row.get("candidate") is not None else "")


def seed_mean(rows: Iterable[Mapping[str, Any]], key: str) -> float:
    """The mean of `key` over one iteration's rows (one per seed) that have a finite value, NaN if none
    has (an iteration in which no episode ended has no return): shown as "-" by progress_line."""
    values = [row[key] for row in rows if math.isfinite(row[key])]
    return math.fsum(values) / len(values) if values else math.nan


def progress_line(prefix: str, items: Iterable[tuple]) -> str:
    """'prefix | name value | name value …' from (name, value) or (name, value, format) items."""
    parts = [prefix]
    for item in items:
        name, value = item[0], item[1]
        fmt = item[2] if len(item) > 2 else None
        parts.append(f"{name} {_format(value, fmt)}")
    return " | ".join(parts)


def _short_number(value, _position=None) -> str:
    for size, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(value) >= size:
            return f"{value / size:g}{suffix}"
    return f"{value:g}"


# The default panels: a SAC run (task, adversary, baselines) against env steps, a TAS-RL safety run
# (Fig. 4 of the paper: π_safe's safety and the shielded violations) against iterations.
SAC_COLUMNS = ("return", "success_rate", "violation_rate", "eval_success_rate", "eval_violation_rate")
SAFETY_COLUMNS = ("safety_cost_rate", "critic_loss", "eval_safety_ratio", "eval_shielded_violations_aaa0",
                  "eval_shielded_violations_aaa100")


def plot_metrics(
    run_dirs: Iterable[str | Path],
    out_png: str | Path,
    columns: Iterable[str] | None = None,
    x: str | None = None,
    title: str | None = None,
) -> Path:
    """Training curves of one or more runs (one line per run and seed, one panel per column) as a PNG.

    columns / x default to SAC_COLUMNS against env_steps, or SAFETY_COLUMNS against iteration for
    runs without env steps (TAS-RL safety stages). Columns missing from a run or never measured (all
    NaN) are left out; NaN points are skipped, so evaluation columns show as markers at the evaluated
    iterations.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    runs = [(Path(d), read_metrics(d)) for d in run_dirs]
    sac = any(rows and "env_steps" in rows[0] for _, rows in runs)
    columns = (SAC_COLUMNS if sac else SAFETY_COLUMNS) if columns is None else columns
    x = ("env_steps" if sac else "iteration") if x is None else x
    columns = [c for c in columns
               if any(rows and c in rows[0] and any(math.isfinite(r[c]) for r in rows) for _, rows in runs)]
    if not columns:
        raise ValueError(f"nothing to plot in {', '.join(str(d) for d, _ in runs)}")
    fig, axes = plt.subplots(1, len(columns), figsize=(3.6 * len(columns), 3.0), squeeze=False)
    for axis, column in zip(axes[0], columns):
        for run_dir, rows in runs:
            by_lane: dict[tuple, list] = {}
            for row in rows:  # one line per training seed and candidate
                by_lane.setdefault((row.get("seed", 0), row.get("candidate", -1)), []).append(row)
            for _, lane in sorted(by_lane.items()):
                points = [(row[x], row[column]) for row in lane if math.isfinite(row[column])]
                if not points:
                    continue
                xs, ys = zip(*points)
                style = "o-" if column.startswith("eval_") else "-"
                axis.plot(xs, ys, style, markersize=3,
                          label=f"{run_dir.parent.name}/{run_dir.name} {lane_name(lane[0])}")
        axis.set_title(column.replace("_", " "))
        if column.endswith(("safety_ratio", "success_rate")):  # a share: its whole range, so 1.00 reads as 1
            axis.set_ylim(-0.05, 1.05)
        axis.set_xlabel(x.replace("_", " "))
        axis.xaxis.set_major_formatter(FuncFormatter(_short_number))
        axis.xaxis.set_major_locator(MaxNLocator(5))
        axis.grid(alpha=0.3)
    axes[0][0].legend(fontsize=6)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Plot training curves from run folders' metrics.jsonl")
    parser.add_argument("run_dirs", nargs="+")
    parser.add_argument("--out", required=True)
    parser.add_argument("--title")
    args = parser.parse_args()
    try:
        print(plot_metrics(args.run_dirs, args.out, title=args.title))
    except (OSError, ValueError) as error:
        parser.exit(1, f"{parser.prog}: error: {error}\n")
