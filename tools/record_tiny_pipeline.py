#!/usr/bin/env python
"""Record the numbers of the CI-sized nav1 pipeline (tests/conftest.py TINY, seed 0) into
tests/data/tiny_nav1_pipeline.json, which tests/test_pipeline_numbers.py holds the code to.

    python tools/record_tiny_pipeline.py                 # trains into a temporary folder
    python tools/record_tiny_pipeline.py --run runs/tiny # or reads a finished run of the same TINY budget

The record is what a refactoring must not change: every stage's metrics.csv (timings left out),
threshold.json and summary.json. A change that alters the numbers on purpose re-records them and says
why in its commit.

XLA's CPU code differs between processors (vector widths, instruction sets), and an RL run turns a
last-bit difference into another run, so the file holds one record per processor model
(/proc/cpuinfo's "model name"). Recording adds this processor's; where its numbers changed, the other
processors' records are stale and dropped: the test skips, naming the model, on a processor without a
record.
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "tests" / "data" / "tiny_nav1_pipeline.json"
# Wall-clock columns differ run to run; everything else is computed.
TIMING = ("steps_per_second", "safety_steps_per_second", "forks_per_second", "wall_time_s")
STAGES = ("task", "adversary", "safety")


def processor() -> str:
    """The processor model the records are keyed by."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def records() -> dict:
    """Processor model -> the numbers recorded on it."""
    return json.loads(OUT.read_text()) if OUT.exists() else {}


def numbers(run: Path) -> dict:
    """The computed numbers of a finished pipeline folder."""
    record = {}
    for stage in STAGES:
        with open(run / stage / "metrics.csv", newline="") as handle:
            rows = list(csv.DictReader(handle))
        record[stage] = [{k: v for k, v in row.items() if k not in TIMING} for row in rows]
    threshold = json.loads((run / "threshold.json").read_text())
    record["threshold"] = {k: threshold[k] for k in ("threshold", "pre_violation_count", "safe_count",
                                                      "violating_episodes", "q_adv_range")}
    summary = json.loads((run / "summary.json").read_text())
    record["summary"] = {"rows": summary["rows"], "safety_ratio": summary["safety_ratio"]}
    return record


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", default=None, help="a finished run folder of the TINY budget (default: train one)")
    args = parser.parse_args(argv)
    if args.run is None:
        sys.path.insert(0, str(ROOT))
        sys.path.insert(0, str(ROOT / "tests"))
        import train
        from conftest import TINY

        run = Path(tempfile.mkdtemp()) / "nav1"
        if train.main(["--env", "nav1", "--out", str(run), *TINY]) != 0:
            return 1
    else:
        run = Path(args.run)
    here, now, kept = processor(), numbers(run), records()
    if kept.get(here, now) != now:
        dropped = sorted(set(kept) - {here})
        kept = {}
        print(f"the numbers changed on {here!r}: dropping the records of {dropped or 'no other processor'}")
    kept[here] = now
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(kept, indent=1) + "\n")
    print(f"wrote {OUT} ({here!r}; records for {sorted(kept)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
