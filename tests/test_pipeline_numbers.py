"""The CI-sized nav1 pipeline (conftest TINY, seed 0) computes the numbers recorded in
tests/data/tiny_nav1_pipeline.json (made by tools/record_tiny_pipeline.py): a refactoring of the stages,
the driver or the run folder must leave every recorded metric, T_shield and the summary as they were
(columns added since may be new; the recorded ones may not change). XLA's CPU arithmetic differs between
processor models, so each model has its own record; on a model without one the test is skipped, naming it."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
from record_tiny_pipeline import numbers, processor, records  # noqa: E402


def test_the_tiny_pipeline_computes_the_recorded_numbers(tiny_nav1_run):
    here, kept = processor(), records()
    recorded = kept.get(here)
    if recorded is None:
        pytest.skip(f"no record for this processor ({here!r}; recorded: {sorted(kept)}): "
                    "run tools/record_tiny_pipeline.py at the commit before a change to add one")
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
