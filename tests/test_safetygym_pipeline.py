"""The whole pipeline on car_goal1 at CI budgets (seed 0, configs/car_goal1.yaml): Safety Gym's episodes go
on through costs, so π_safe plays bounded forks, the threshold tool reads cost onsets and the summary
reports episode costs.

The budgets are tiny (4 envs, 20 SAC iterations, one safety iteration, 2-4 episodes per evaluation) and
the episodes are cut to 300 steps: MJX steps the car at ~80 env-steps/s on a 2-core CPU, so every
1 000-step episode program would run for minutes. Under uniform random actions an eighth of 300-step
episodes enter a hazard (tools/car_cost_onsets.py: 4 of 32, the first at step 102), so the collection
plays 48 episodes of the barely trained policies to see cost onsets: none in 16 has odds of 12 % at an
eighth (seen on one processor, whose arithmetic takes other trajectories), none in 48 of 0.2 %. Nothing
here is a learned result: the test shows every stage runs on this env and writes what it should.
"""

import csv
import json

import pytest

import envs_mjx
import train
from envs_mjx.safetygym import make_car_goal1
from tasrl_jax import RunLayout, load_shield

EPISODE, ENVS, FORK_EVERY, HORIZON = 300, 4, 100, 10
BUDGET = [
    "--num-envs", str(ENVS), "--seed", "0", "--compile-ahead", "0",
    "--set", "task.num_iterations=20", "--set", "task.log_every=10", "--set", "task.checkpoint_every=0",
    "--set", "task.eval_every=0", "--set", "task.eval_episodes=4", "--set", "task.hidden_sizes=[32,32]",
    "--set", "adversary.num_iterations=20", "--set", "adversary.log_every=10",
    "--set", "adversary.checkpoint_every=0", "--set", "adversary.eval_every=0", "--set", "adversary.eval_episodes=4",
    "--set", "adversary.hidden_sizes=[32,32]",
    "--set", "safety.num_iterations=1", "--set", "safety.hidden_sizes=[32,32]", "--set", "safety.vae_hidden_sizes=[32]",
    "--set", "safety.updates_per_iteration=4", "--set", "safety.eval_episodes=4",
    "--set", f"safety.fork_every={FORK_EVERY}", "--set", f"safety.safety_horizon={HORIZON}",
    "--set", "threshold.episodes=48", "--set", "threshold.sweep_points=1", "--set", "threshold.sweep_episodes=2",
    "--set", "threshold.summary_episodes=2",
]


@pytest.fixture(scope="module")
def car_run(tmp_path_factory):
    """The run folder; car_goal1 is registered with 300-step episodes while the module runs."""
    envs_mjx.register("car_goal1", lambda: make_car_goal1(horizon=EPISODE), replace=True)
    try:
        out = tmp_path_factory.mktemp("runs") / "car_goal1"
        assert train.main(["--env", "car_goal1", "--out", str(out), *BUDGET]) == 0
        yield out
    finally:
        envs_mjx.register("car_goal1", make_car_goal1, replace=True)


def test_every_stage_of_the_car_goal1_pipeline_writes_its_files(car_run):
    layout = RunLayout(car_run)
    for stage in ("task", "adversary", "threshold", "safety"):
        assert layout.finished(stage), stage
    assert layout.sensitivity_file.exists() and layout.summary_file.exists()
    shield = load_shield(car_run)
    assert shield.threshold == json.loads(layout.threshold_file.read_text())["threshold"]


def test_the_safety_stage_plays_each_bounded_fork_for_its_whole_horizon(car_run):
    """Costs never end a car episode, so every fork of the behaviour episode (steps 0, 100 and 200)
    plays exactly safety_horizon steps: 4 envs x 3 forks x 10 = 120 safety transitions."""
    with open(RunLayout(car_run).safety / "metrics.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [float(row["safety_steps"]) for row in rows] == [ENVS * (EPISODE // FORK_EVERY) * HORIZON]
    assert float(rows[0]["behaviour_steps"]) == ENVS * EPISODE
    for key in ("eval_shielded_cost_aaa0", "eval_shielded_cost_aaa100", "eval_safe_alone_cost"):
        assert float(rows[0][key]) >= 0.0, key


def test_the_car_threshold_and_summary_read_costs_inside_episodes(car_run):
    """The collection's pre-violation values come from cost onsets (the 16 episodes run all their
    steps through them), and the summary reports each row's mean episode cost."""
    layout = RunLayout(car_run)
    found = json.loads(layout.threshold_file.read_text())
    assert found["cost_onsets"] >= found["violating_episodes"] >= 1
    assert found["cost_onsets"] <= found["pre_violation_count"] <= 5 * found["cost_onsets"]
    assert found["paper_threshold"] == 18.9
    summary = json.loads(layout.summary_file.read_text())
    assert len(summary["rows"]) == 4 and all(row["cost"] >= 0.0 for row in summary["rows"])
    sweep = json.loads(layout.sensitivity_file.read_text())
    assert len(sweep["cost"]) == len(sweep["rates"]) == 5
