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
    # The sweep moves T_shield off the histogram rule's value only to one with no more violations at
    # AAA 0 % + 100 % (in the sweep), and says why; the sweep plays Tables 6-8's five rates.
    sweep = json.loads((run_dir / "threshold_sensitivity.json").read_text())
    assert sweep["rates"] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert set(threshold["shielded_violations_at_threshold"]) == {"aaa0", "aaa25", "aaa50", "aaa75", "aaa100"}
    if threshold["moved"] is None:
        assert threshold["threshold"] == threshold["histogram_threshold"]
    else:
        assert threshold["threshold"] != threshold["histogram_threshold"]
        assert threshold["moved"].startswith(f"moved from the histogram rule's {threshold['histogram_threshold']:.4f}")
        ends = lambda t: sum(sweep["violations"][i][sweep["thresholds"].index(t)] for i in (0, 4))
        assert ends(threshold["threshold"]) <= ends(threshold["histogram_threshold"])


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


def test_the_tasrl_agent_shields_with_a_sample_or_with_pi_safes_mean(run_dir):
    """safe_action="mean": the shield's π_safe action is its mean, the same for every key; "sample"
    (Algorithm 2) draws a new one per key. An unknown choice names the allowed ones."""
    import jax

    from tasrl_jax.agents import load_agent

    obs = jnp.array([[-50.0, 0.0], [-20.0, 4.5]])
    task_action = jnp.zeros((2, 2))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    actions = {}
    for choice in ("sample", "mean"):
        agent = load_agent(run_dir, "tasrl", threshold=-1e9, safe_action=choice)  # always π_safe
        assert agent.info["safe_action"] == choice
        actions[choice] = [np.asarray(agent.correct(agent.params, obs, task_action, k)[0]) for k in keys]
    assert not np.allclose(*actions["sample"])
    np.testing.assert_array_equal(*actions["mean"])
    mode = load_shield(run_dir, threshold=-1e9).act(obs, task_action)[0]  # key None: the mean
    np.testing.assert_allclose(actions["mean"][0], np.asarray(mode), rtol=1e-6)
    with pytest.raises(ValueError, match="unknown safe_action 'median'; known: sample, mean"):
        load_agent(run_dir, "tasrl", safe_action="median")


def test_evaluations_use_the_runs_safe_action_unless_told_otherwise(run_dir, tmp_path):
    """Without safe_action, the agent and the summary follow the run's safety.safe_action (recorded in
    safety/config.json): the default run samples; the same run marked "mean" acts with the mean."""
    import shutil

    from tasrl_jax.agents import load_agent
    from tasrl_jax.summary import shield_study

    assert load_agent(run_dir, "tasrl").info["safe_action"] == "sample"
    assert json.loads((run_dir / "summary.json").read_text())["safe_action"] == "sample"
    mean_run = tmp_path / "nav1"
    shutil.copytree(run_dir, mean_run)
    config_path = mean_run / "safety" / "config.json"
    saved = json.loads(config_path.read_text())
    saved["config"]["safety"]["safe_action"] = "mean"
    config_path.write_text(json.dumps(saved))
    agent = load_agent(mean_run, "tasrl", threshold=-1e9)  # always π_safe
    assert agent.info["safe_action"] == "mean" and load_shield(mean_run).safe_action == "mean"
    obs, task_action = jnp.array([[-50.0, 0.0], [-20.0, 4.5]]), jnp.zeros((2, 2))
    import jax
    first, second = (np.asarray(agent.correct(agent.params, obs, task_action, jax.random.PRNGKey(k))[0])
                     for k in (0, 1))
    np.testing.assert_array_equal(first, second)
    assert shield_study(mean_run, episodes=4)[0]["safe_action"] == "mean"


def test_the_compilation_cache_option_writes_compiled_programs_and_rejects_a_bad_folder(tmp_path):
    """--compilation-cache DIR makes JAX write each compiled program there (checked in a fresh process,
    since JAX reads the setting at its first compilation); 'off' turns it off; a folder that cannot be
    created is an error naming it."""
    import subprocess
    import sys

    from tasrl_jax.compilation_cache import enable_compilation_cache

    assert enable_compilation_cache("off") is None
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="a_file/cache"):
        enable_compilation_cache(blocker / "cache")

    cache = tmp_path / "xla"
    script = (
        "import jax, jax.numpy as jnp\n"
        "from tasrl_jax.compilation_cache import enable_compilation_cache\n"
        f"enable_compilation_cache({str(cache)!r})\n"
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)\n"
        "print(jax.jit(lambda x: jnp.sin(x) * 3.0)(jnp.arange(4.0)).sum())\n"
    )
    subprocess.run([sys.executable, "-c", script], check=True, capture_output=True)
    assert any(cache.iterdir())
