"""Compiling ahead (tasrl_jax.ahead): builders run in the background and report their errors, and in a
tiny pipeline the stages' big programs all come out of what was compiled ahead."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from conftest import TINY
from tasrl_jax import ahead

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def cache_dir(tmp_path):
    """A persistent cache folder set for the test (compiling ahead needs one), then the old one back."""
    old = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "xla"))
    yield tmp_path / "xla"
    jax.config.update("jax_compilation_cache_dir", old)


def test_workers_refuses_a_negative_count_and_zero_means_off():
    with pytest.raises(ValueError, match="0 \\(off\\) or more, not -1"):
        ahead.workers(-1)
    assert ahead.workers(0) == 0 and 1 <= ahead.workers() <= 8
    planned = []
    pending = ahead.start(lambda: planned.append(1) or {}, 0)
    assert pending.wait("task") == [] and planned == []


def test_builders_run_by_stage_and_a_failing_one_is_reported(cache_dir):
    ran = []

    def fail():
        raise RuntimeError("no such shape")

    pending = ahead.start(lambda: {"task": [lambda: ran.append("a"), fail], "safety": [lambda: ran.append("b")]}, 2)
    assert pending.wait("task") == ["RuntimeError: no such shape"]
    assert pending.wait("safety") == [] and sorted(ran) == ["a", "b"]
    assert pending.wait("unknown stage") == []
    pending.close()


def test_a_failing_plan_is_reported_at_every_wait(cache_dir):
    pending = ahead.start(lambda: 1 / 0, 1)
    assert pending.wait("task") == ["planning: ZeroDivisionError: division by zero"]
    pending.close()


SCRIPT = """
import logging, sys
records = []
class Keep(logging.Handler):
    def emit(self, record):
        records.append((record.threadName, record.getMessage()))
compiler = logging.getLogger("jax._src.compiler")
compiler.setLevel(logging.DEBUG)
compiler.addHandler(Keep())
import jax
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # every program in the cache
import json, train
assert train.main(sys.argv[1:]) == 0
print("RECORDS" + json.dumps(records))
"""


def test_the_pipeline_finds_its_big_programs_compiled_ahead(tmp_path):
    """Seed 0, a fresh cache: the main thread compiles none of the stages' big programs (safety
    init / run / evaluate, the threshold collection, the sweep and summary grids, π_safe alone) itself;
    it loads each from the persistent cache, where the background thread put it."""
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, "--env", "nav1", "--out", str(tmp_path / "nav1"), *TINY,
         "--compilation-cache", str(tmp_path / "xla"), "--compile-ahead", "1"],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    records = json.loads(out.stdout.split("RECORDS", 1)[1])
    big = ("'jit_init'", "'jit_run'", "'jit_evaluate'", "'jit_shielded_grid'")
    main = [message for thread, message in records if thread == "MainThread" and any(n in message for n in big)]
    misses = [m for m in main if m.startswith("PERSISTENT COMPILATION CACHE MISS")]
    hits = [m for m in main if m.startswith("Persistent compilation cache hit")]
    assert misses == []
    for name in big:
        assert any(name in m for m in hits), name
    ahead_misses = [m for thread, m in records if thread.startswith("tasrl-ahead") and "CACHE MISS" in m]
    assert any("'jit_shielded_grid'" in m for m in ahead_misses)
