"""The CI-sized nav1 pipeline (conftest TINY, seed 0) computes the numbers recorded in
tests/data/tiny_nav1_pipeline.json (made by tools/record_tiny_pipeline.py): a refactoring of the stages,
the driver or the run folder must leave every recorded metric, T_shield and the summary as they were
(columns added since may be new; the recorded ones may not change)."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
from record_tiny_pipeline import OUT, numbers  # noqa: E402


def test_the_tiny_pipeline_computes_the_recorded_numbers(tiny_nav1_run):
    recorded = json.loads(OUT.read_text())
    now = numbers(tiny_nav1_run)
    for stage in ("task", "adversary", "safety"):
        assert len(now[stage]) == len(recorded[stage]), stage
        for new, old in zip(now[stage], recorded[stage]):
            changed = {k: (old[k], new.get(k)) for k in old if new.get(k) != old[k]}
            assert not changed, (stage, changed)
    assert now["threshold"] == recorded["threshold"]
    assert now["summary"]["safety_ratio"] == recorded["summary"]["safety_ratio"]
    assert len(now["summary"]["rows"]) == len(recorded["summary"]["rows"])
    for new, old in zip(now["summary"]["rows"], recorded["summary"]["rows"]):
        assert {k: new.get(k) for k in old} == old
