"""Wall time of the whole `train.py --stage all` pipeline, and where its compilation happens.

    python bench/pipeline.py --env nav1 --num-envs 256 --variants cold cold_no_ahead warm --out DIR

Each variant is a fresh process running the README's main job into DIR/<variant>/, with JAX's compile
log tagged by thread:
  cold           an empty compilation cache, compiling ahead on (the default);
  cold_no_ahead  an empty cache, --compile-ahead 0: every program compiled in turn by the stage itself;
  warm           the cache `cold` filled, a fresh run folder (a re-run, or a sweep's next point);
  cold_autotune0 as cold, with XLA_FLAGS=--xla_gpu_autotune_level=0 (GPU only: no GEMM autotuning).
Reported per variant: process wall, the pipeline's own wall (summary.json), XLA compile seconds in the
main thread and in the compile-ahead threads, and the summary's violations and success, so a faster
variant can be checked to give the same result. `--set KEY=VALUE` passes config overrides through.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = ("cold", "cold_no_ahead", "warm", "cold_autotune0")

# Runs train.main with every compile log line kept as (thread, message); prints them as JSON last.
CHILD = """
import json, logging, sys
records = []
class Keep(logging.Handler):
    def emit(self, record):
        records.append((record.threadName, record.getMessage()))
logging.getLogger("jax._src.dispatch").addHandler(Keep())
import jax
jax.config.update("jax_log_compiles", True)
import train
code = train.main(sys.argv[1:])
print("COMPILE_RECORDS" + json.dumps(records))
sys.exit(code)
"""
COMPILED = re.compile(r"Finished XLA compilation of .* in ([\d.]+) sec")


def compile_seconds(records) -> dict:
    """XLA compile seconds and program counts, main thread against the compile-ahead threads."""
    totals = {"main_s": 0.0, "main_programs": 0, "ahead_s": 0.0, "ahead_programs": 0}
    for thread, message in records:
        found = COMPILED.search(message)
        if found:
            where = "ahead" if thread.startswith("tasrl-ahead") else "main"
            totals[f"{where}_s"] += float(found.group(1))
            totals[f"{where}_programs"] += 1
    return {k: round(v, 1) if isinstance(v, float) else v for k, v in totals.items()}


def run_variant(variant: str, args, out: Path) -> dict:
    cache = out / ("cache_cold" if variant in ("cold", "warm") else f"cache_{variant}")
    if variant != "warm" and cache.exists():
        raise SystemExit(f"{cache} exists: a cold variant needs an empty cache; choose a fresh --out")
    if variant == "warm" and not cache.exists():
        raise SystemExit("variant warm needs the cache of variant cold: list cold before warm")
    command = [sys.executable, "-c", CHILD, "--env", args.env, "--num-envs", str(args.num_envs),
               "--seed", str(args.seed), "--out", str(out / variant / args.env), "--compilation-cache", str(cache)]
    command += [item for pair in args.set for item in ("--set", pair)]
    if variant == "cold_no_ahead":
        command += ["--compile-ahead", "0"]
    env = dict(os.environ)
    if variant == "cold_autotune0":
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_gpu_autotune_level=0").strip()
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    (out / f"{variant}.log").write_text(done.stdout + done.stderr)
    if done.returncode != 0:
        raise SystemExit(f"variant {variant} failed (exit {done.returncode}); see {out / f'{variant}.log'}")
    records = json.loads(done.stdout.rsplit("COMPILE_RECORDS", 1)[1])
    summary = json.loads((out / variant / args.env / "summary.json").read_text())
    rows = {(r["shield"], r["aaa_rate"]): r for r in summary["rows"]}
    return {"variant": variant, "process_wall_s": round(wall, 1), "pipeline_wall_s": round(summary["wall_time_s"], 1),
            **compile_seconds(records), "threshold": summary["threshold"],
            "shielded_violations_aaa0": rows[(True, 0.0)]["violations"],
            "shielded_violations_aaa100": rows[(True, 1.0)]["violations"],
            "shielded_success_aaa0": rows[(True, 0.0)]["success"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="nav1")
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--variants", nargs="+", default=["cold", "cold_no_ahead", "warm"], choices=VARIANTS)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    parser.add_argument("--out", required=True, help="a fresh folder: run folders, caches, logs, results.json")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import jax

    device = f"{jax.devices()[0].platform}: {jax.devices()[0].device_kind}"
    results = []
    print(f"| variant | process wall s | pipeline wall s | compile s main / ahead (programs) | T_shield | "
          f"shielded violations AAA 0 / 100 % | success |  ({device})")
    print("|---|---:|---:|---|---:|---|---:|")
    for variant in args.variants:
        r = run_variant(variant, args, out)
        results.append(r)
        print(f"| {variant} | {r['process_wall_s']} | {r['pipeline_wall_s']} | {r['main_s']} / {r['ahead_s']} "
              f"({r['main_programs']} / {r['ahead_programs']}) | {r['threshold']:.4f} | "
              f"{r['shielded_violations_aaa0']} / {r['shielded_violations_aaa100']} | "
              f"{r['shielded_success_aaa0']:.2f} |", flush=True)
    (out / "results.json").write_text(json.dumps({"device": device, "env": args.env, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
