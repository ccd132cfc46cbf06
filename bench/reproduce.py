"""Time the paper's study (reproduce.py) step by step on this machine, cold (fresh run folders).

    python bench/reproduce.py --envs nav1 --seeds 1 --out reproduce_nav1.json      # one env, one seed
    python bench/reproduce.py --envs nav1 nav2 maze --seeds 3 --out reproduce.json  # the whole study

The target for one H100 is the whole study (3 envs x 3 seeds x 8 algorithms, every sweep) in under
20 minutes; on a device machine, write under $OUT and carry the MuJoCo wheels (README, "GPU").
Each row: the step, its kind (train / sweep) and its wall seconds; the total includes the tables.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402

import reproduce  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(reproduce.ENVS), choices=reproduce.ENVS)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--algos", nargs="+", default=list(reproduce.ALGOS), choices=reproduce.ALGOS)
    parser.add_argument("--out", required=True, help="JSON of the timings")
    args = parser.parse_args(argv)
    root = Path(tempfile.mkdtemp())
    steps = reproduce.plan(args.envs, args.seeds, args.algos, root / "runs")
    rows, start = [], time.perf_counter()
    for step in steps:
        began = time.perf_counter()
        if step.run() != 0:
            print(f"{step.name} failed", file=sys.stderr)
            return 1
        rows.append({"step": step.name, "kind": step.kind, "seconds": time.perf_counter() - began})
        print(f"{rows[-1]['seconds']:8.1f} s  {step.name}", flush=True)
        write(args, rows, None)  # after every step, so a run cut short still leaves its timings
    reproduce.render(args.envs, args.seeds, root / "runs", root / "paper")
    total = time.perf_counter() - start
    result = write(args, rows, total)
    print(f"total {total:.1f} s on {result['device']} -> {args.out}")
    return 0


def write(args, rows: list[dict], total: float | None) -> dict:
    """The timings so far as JSON; `total_s` is null until every step and the tables are done."""
    result = {"device": str(jax.devices()[0].device_kind), "envs": args.envs, "seeds": args.seeds,
              "algos": args.algos, "total_s": total, "steps": rows}
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    sys.exit(main())
