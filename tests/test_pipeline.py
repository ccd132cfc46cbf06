"""A tiny end-to-end nav1 run of `train.py --stage all` (seed 0, CI-sized budgets): every stage's files
appear, the shield loads and acts on batches, and under 100 % AAA perturbation the shielded π_task
violates less often than π_task alone."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import train
from conftest import TINY
from tasrl_jax import load_shield

@pytest.fixture(scope="module")
def run_dir(tiny_nav1_run):
    return tiny_nav1_run


def test_every_stage_leaves_its_files(run_dir):
    for path in ("task/eval.json", "adversary/eval.json", "safety/eval.json", "threshold.json",
                 "threshold_hist.png", "threshold_values.npz", "threshold_sensitivity.png", "summary.json"):
        assert (run_dir / path).exists(), path
    threshold = json.loads((run_dir / "threshold.json").read_text())
    assert threshold["paper_threshold"] == 0.8 and np.isfinite(threshold["threshold"])


def test_the_shield_beats_no_shield_under_full_aaa(run_dir):
    rows = {(r["shield"], r["aaa_rate"]): r for r in json.loads((run_dir / "summary.json").read_text())["rows"]}
    assert rows[(True, 1.0)]["violations"] < rows[(False, 1.0)]["violations"]


def test_load_shield_acts_on_batches_and_takes_a_threshold_override(run_dir):
    shield = load_shield(run_dir)
    obs = jnp.array([[-50.0, 0.0], [-20.0, 4.5], [-40.0, -4.5]])
    task_action = jnp.zeros((3, 2))
    action, used = shield.act(obs, task_action)
    assert action.shape == (3, 2) and used.shape == (3,)
    never = load_shield(run_dir, threshold=1e9)
    action, used = never.act(obs, task_action)
    assert not bool(used.any()) and bool(jnp.all(action == task_action))
    always = load_shield(run_dir, threshold=-1e9)
    assert bool(always.act(obs, task_action)[1].all())


def test_a_finished_pipeline_is_reused(run_dir, capsys):
    assert train.main(["--env", "nav1", "--out", str(run_dir), *TINY]) == 0
    out = capsys.readouterr().out
    for stage in ("task", "adversary", "threshold", "safety"):
        assert f"[nav1/{stage}] reusing the finished stage" in out
