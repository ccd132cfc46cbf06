"""The progress line and the metrics files (CSV and JSON lines) of a training run.

    writer = MetricsWriter(run_dir, resume_from=None)   # or the iteration of the checkpoint resumed
    writer.write([{"iteration": 50, "seed": 0, "return": -812.5, ...}, ...])
    print(progress_line("nav1/task", [("it", "50/400"), ("return", -812.5, ".1f")]))

Rows are flat dicts of numbers and strings; the first row written fixes the CSV columns, and later rows
must have the same keys (use NaN for a value not measured this time). When a run resumes from a
checkpoint at iteration k, rows after k (written after that checkpoint by the interrupted run) are
dropped, so the files describe exactly the run that the checkpoints hold.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

CSV_FILE = "metrics.csv"
JSONL_FILE = "metrics.jsonl"


class MetricsWriter:
    """Appends metric rows to run_dir/metrics.csv and run_dir/metrics.jsonl."""

    def __init__(self, run_dir: str | Path, resume_from: int | None = None, step_key: str = "iteration"):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.run_dir / CSV_FILE
        self.jsonl_path = self.run_dir / JSONL_FILE
        self.step_key = step_key
        self.columns: list[str] | None = None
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
                        kept.append(row)
        for path in (self.csv_path, self.jsonl_path):
            if path.exists():
                path.unlink()
        if kept:
            self.write(kept)

    def write(self, rows: Iterable[Mapping[str, Any]]) -> None:
        rows = [dict(row) for row in rows]
        if not rows:
            return
        if self.columns is None:
            self.columns = list(rows[0])
        for row in rows:
            if set(row) != set(self.columns):
                missing = sorted(set(self.columns) - set(row))
                extra = sorted(set(row) - set(self.columns))
                raise ValueError(f"metrics row keys differ from the columns: missing {missing}, extra {extra}")
        new_file = not self.csv_path.exists()
        with open(self.csv_path, "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=self.columns)
            if new_file:
                writer.writeheader()
            writer.writerows(rows)
            handle.flush()
            os.fsync(handle.fileno())
        with open(self.jsonl_path, "a") as handle:
            for row in rows:
                handle.write(json.dumps(_finite_or_none(row)) + "\n")
            handle.flush()
            os.fsync(handle.fileno())


def _finite_or_none(row: Mapping[str, Any]) -> dict:
    """JSON has no NaN: write null for a value that was not measured."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}


def read_metrics(run_dir: str | Path) -> list[dict]:
    """The rows of run_dir/metrics.jsonl (null -> NaN)."""
    path = Path(run_dir) / JSONL_FILE
    rows = []
    with open(path) as handle:
        for line in handle:
            if line.strip():
                row = json.loads(line)
                rows.append({k: (math.nan if v is None else v) for k, v in row.items()})
    return rows


def _format(value: Any, fmt: str | None) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return "-" if math.isnan(value) else str(value)
    if fmt:
        return format(value, fmt)
    return str(value)


def progress_line(prefix: str, items: Iterable[tuple]) -> str:
    """'prefix | name value | name value …' from (name, value) or (name, value, format) items."""
    parts = [prefix]
    for item in items:
        name, value = item[0], item[1]
        fmt = item[2] if len(item) > 2 else None
        parts.append(f"{name} {_format(value, fmt)}")
    return " | ".join(parts)
