"""eval.py and its engine (tasrl_jax/sweeps.py, reports.py): perturbation operators, where the
perturbation acts, the metrics on scripted episodes, one compilation per sweep, output files and
schema, determinism, bad input, and a tiny sweep end to end on the shared tiny nav1 run (seed 0)."""

import csv
import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
import eval as eval_cli
from tasrl_jax import reports, sweeps
from tasrl_jax.agents import Agent
from tasrl_jax.evaluate import run_episodes
from tasrl_jax.perturb import AAA, ADDITIVE, RANDOM, perturb, perturb_by_index

KEY = jax.random.PRNGKey(0)
NAV1 = envs_mjx.make("nav1")


def fake_adversary(action):
    """A stand-in π_adv (a runs.Policy's apply_fn and params) that always plays `action` (what AAA
    substitutes)."""
    return types.SimpleNamespace(apply_fn=lambda params, obs, key: jnp.broadcast_to(jnp.asarray(action), obs.shape),
                                 params={}, path="fake")


def scripted_agent(action, correct=None):
    return Agent(name="scripted", propose=lambda p, obs, key: jnp.broadcast_to(jnp.asarray(action), obs.shape),
                 correct=correct, params={}, env_name="nav1")


# --- perturbation operators ------------------------------------------------------------------------

def test_rates_zero_and_one_are_exact_and_half_is_a_coin():
    n = 20_000
    task, rand, adv = jnp.zeros((n, 2)), jnp.full((n, 2), 0.5), jnp.ones((n, 2))
    for kind, other in ((RANDOM, rand), (AAA, adv)):
        np.testing.assert_array_equal(perturb_by_index(KEY, kind, 0.0, task, rand, adv), task)
        np.testing.assert_array_equal(perturb_by_index(KEY, kind, 1.0, task, rand, adv), other)
        half = perturb_by_index(KEY, kind, 0.5, task, rand, adv)
        replaced = np.mean(np.asarray(half[:, 0]) != 0.0)
        assert replaced == pytest.approx(0.5, abs=0.02)  # 20 000 draws: 3 sigma is 0.011
    np.testing.assert_array_equal(perturb_by_index(KEY, ADDITIVE, 0.0, task, rand, adv), task)


def test_additive_noise_is_scaled_to_the_box_and_clipped():
    n = 20_000
    action = jnp.zeros((n, 2))
    out = perturb_by_index(KEY, ADDITIVE, 0.5, action, action, action, -0.1, 0.1)
    assert float(jnp.max(jnp.abs(out))) <= 0.05 + 1e-7  # U(-rate, rate) x half-width 0.1
    assert float(jnp.std(out)) == pytest.approx(0.05 / np.sqrt(3), rel=0.05)
    edge = perturb_by_index(KEY, ADDITIVE, 1.0, jnp.ones((n, 2)), action, action)
    assert float(jnp.max(edge)) <= 1.0


def test_kind_and_rate_are_traceable_and_agree_with_the_named_form():
    task, rand, adv = jnp.zeros((64, 2)), jnp.full((64, 2), 0.5), jnp.ones((64, 2))
    kinds, rates = jnp.array([RANDOM, ADDITIVE, AAA]), jnp.array([0.3, 0.6, 0.9])
    batched = jax.jit(jax.vmap(lambda k, r: perturb_by_index(KEY, k, r, task, rand, adv)))(kinds, rates)
    for i, mode in enumerate(("random", "additive", "aaa")):
        np.testing.assert_allclose(batched[i], perturb(KEY, mode, float(rates[i]), task, rand, adv), atol=1e-6)


# --- where the perturbation acts ------------------------------------------------------------------

def test_policy_place_lets_the_shield_see_the_perturbation_and_actuator_does_not():
    safe = jnp.array([0.0, 1.0])

    def always_safe(params, obs, action, key):
        return jnp.broadcast_to(safe, action.shape), jnp.ones(action.shape[:-1], bool)

    agent, adversary = scripted_agent([1.0, 0.0], always_safe), fake_adversary([-1.0, -1.0])
    obs = jnp.zeros((8, 2))
    at_policy = sweeps.make_actor(NAV1, agent, adversary.apply_fn, "policy")({}, {}, obs, AAA, 1.0, KEY)
    at_actuator = sweeps.make_actor(NAV1, agent, adversary.apply_fn, "actuator")({}, {}, obs, AAA, 1.0, KEY)
    np.testing.assert_array_equal(at_policy[0], jnp.broadcast_to(safe, (8, 2)))
    np.testing.assert_array_equal(at_actuator[0], -jnp.ones((8, 2)))
    assert bool(at_policy[1].all()) and bool(at_actuator[1].all())
    with pytest.raises(ValueError, match="policy, actuator"):
        sweeps.make_actor(NAV1, agent, adversary.apply_fn, "sensor")


# --- metrics on scripted episodes -----------------------------------------------------------------

def test_metrics_match_an_independent_rollout_on_scripted_policies():
    """Noise-free nav1: 'east' reaches the goal, 'south' hits the wall; the study's numbers must equal
    those of evaluate.run_episodes (same start states) and the known outcomes."""
    params = envs_mjx.navigation.NavParams(noise_scale=0.0, air_resistance=0.02)
    for action, success, violations in (([1.0, 0.0], 1.0, 0), ([0.0, -1.0], 0.0, 50)):
        study = sweeps.make_study(NAV1, scripted_agent(action), fake_adversary(action).apply_fn, "policy", 50)
        got = jax.device_get(study({}, {}, params, RANDOM, 0.0, KEY))
        ref = run_episodes(NAV1, lambda obs, k: jnp.broadcast_to(jnp.asarray(action), obs.shape), KEY, 50,  # noqa: B023
                           params)
        assert int(got["violations"]) == violations == int(np.sum(ref.violation))
        assert float(got["success"]) == success == float(np.mean(ref.success))
        assert float(got["return"]) == pytest.approx(float(np.mean(ref.episode_return)), rel=1e-5)
        assert float(got["length"]) == pytest.approx(float(np.mean(ref.length)))
        assert np.isnan(got["shield_rate"])  # no correction layer


def test_shield_rate_counts_only_live_steps_where_the_correction_took_over():
    params = envs_mjx.navigation.NavParams(noise_scale=0.0, air_resistance=0.02)

    def east_of_minus_30(params_, obs, action, key):   # takes over (with the same action) east of x = -30
        return action, obs[:, 0] > -30.0

    study = sweeps.make_study(NAV1, scripted_agent([1.0, 0.0], east_of_minus_30), fake_adversary([0.0, 0.0]).apply_fn,
                              "policy", 20)
    got = jax.device_get(study({}, {}, params, RANDOM, 0.0, KEY))
    # the same episodes counted independently: live steps taken from x > -30 over all live steps
    east = jnp.broadcast_to(jnp.array([1.0, 0.0]), (20, 2))
    reset_key, rollout_key = jax.random.split(KEY)
    _, state = jax.vmap(NAV1.reset, in_axes=(0, None))(jax.random.split(reset_key, 20), params)
    _, tr = envs_mjx.rollout(NAV1, lambda obs, k: east, rollout_key, state, params, NAV1.horizon)
    expected = np.sum(np.asarray(tr.valid) & (np.asarray(tr.obs[..., 0]) > -30.0)) / np.sum(np.asarray(tr.valid))
    assert float(got["success"]) == 1.0
    assert float(got["shield_rate"]) == pytest.approx(expected, rel=1e-6)
    assert 0.4 < expected < 0.7  # about 26 of the about 47 steps from x ~ -50 to the goal


# --- one compilation per sweep, determinism --------------------------------------------------------

def test_a_sweep_compiles_once_whatever_its_size_and_is_deterministic():
    agent, adversary = scripted_agent([1.0, 0.0]), fake_adversary([0.0, -1.0])
    small = sweeps.grid_points(("random",), (0.0,))
    large = sweeps.grid_points(("random", "aaa", "additive"), (0.0, 0.5, 1.0), (1.0, 4.0))
    for points in (small, large):
        before = dict(sweeps.trace_count)
        rows = sweeps.run_grid(NAV1, agent, adversary, points, "policy", 16, seed=3)
        assert sweeps.trace_count["grid"] - before["grid"] == 1  # one compilation for the whole grid
        kinds = len({p["perturbation"] for p in points})
        assert sweeps.trace_count["study"] - before["study"] == kinds  # traced once per kind group
        assert len(rows) == len(points)
    again = sweeps.run_grid(NAV1, agent, adversary, large, "policy", 16, seed=3)
    assert again == rows
    other_seed = sweeps.run_grid(NAV1, agent, adversary, large, "policy", 16, seed=4)
    assert other_seed != rows
    aaa_full = [r for r in rows if r["perturbation"] == "aaa" and r["rate"] == 1.0]
    assert all(r["violations"] == 16 for r in aaa_full)  # the stand-in adversary drives south into the wall
    scaled = [r for r in rows if r["factor"] == 4.0][0]
    assert scaled["noise_scale"] == pytest.approx(0.2) and scaled["air_resistance"] == pytest.approx(0.08)


@pytest.mark.parametrize("kwargs, message", [
    ({"modes": ("gauss",)}, "random, additive, aaa"),
    ({"rates": (0.5, 1.5)}, r"1.5 is outside \[0, 1\]"),
    ({"rates": ()}, "rate list is empty"),
    ({"factors": ()}, "factor list is empty"),
    ({"factors": (-2.0,)}, "positive"),
])
def test_bad_grids_are_named(kwargs, message):
    args = {"modes": ("random",), "rates": (0.0,), "factors": (1.0,)} | kwargs
    with pytest.raises(ValueError, match=message):
        sweeps.grid_points(args["modes"], args["rates"], args["factors"])


# --- outputs ---------------------------------------------------------------------------------------

def _result(rows):
    return {"sweep": "perturbation", "env": "nav1", "seed": 0, "episodes": 16, "runs": "x", "modes": ["random", "aaa"],
            "rates": [0.0, 1.0], "factors": [1.0], "places": ["policy"], "algos": {"scripted": {}}, "rows": rows}


def test_results_files_and_a_failing_sweep_keeps_the_old_ones(tmp_path, monkeypatch):
    rows = sweeps.run_grid(NAV1, scripted_agent([1.0, 0.0]), fake_adversary([0.0, -1.0]),
                           sweeps.grid_points(("random", "aaa"), (0.0, 1.0)), "policy", 16, seed=0)
    paths = reports.write_results(_result(rows), tmp_path)
    assert sorted(paths) == ["csv", "json", "md", "png"]
    data = json.loads(paths["json"].read_text())
    for row in data["rows"]:
        for field in ("algo", "perturbation", "rate", "factor", "episodes", "violations", "success", "return",
                      "shield_rate", "seed", "place"):
            assert field in row
    with open(paths["csv"]) as handle:
        assert len(list(csv.DictReader(handle))) == 4
    cells = {(r["perturbation"], r["rate"]): r["violations"] for r in rows}
    line = "| scripted | " + " | ".join(str(cells[(m, r)]) for m in ("random", "aaa") for r in (0.0, 1.0)) + " |"
    assert line in paths["md"].read_text() and cells[("aaa", 1.0)] == 16
    before = {ext: p.read_bytes() for ext, p in paths.items()}

    def broken_plot(result):
        raise RuntimeError("disk full while plotting")

    monkeypatch.setattr(reports, "_plot", broken_plot)
    changed = _result([dict(r, violations=99) for r in rows])
    with pytest.raises(RuntimeError, match="disk full"):
        reports.write_results(changed, tmp_path)
    assert {ext: p.read_bytes() for ext, p in paths.items()} == before
    assert sorted(p.name for p in (tmp_path / "nav1").iterdir()) == sorted(p.name for p in paths.values())


def test_paper_cells():
    assert reports.paper_violations("nav1", "sac", "aaa", 0.25) == 83
    assert reports.paper_violations("maze", "sqrl", "random", 0.0) == 27
    assert reports.paper_violations("nav1", "sac", "additive", 0.25) is None


# --- the command line -----------------------------------------------------------------------------

def test_cli_bad_input_gives_one_clear_line(tmp_path, capsys):
    assert eval_cli.main(["--env", "nav1", "--sweep", "perturbation", "--runs", str(tmp_path)]) == 1
    assert "no run folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_cli.main(["--env", "nav3", "--sweep", "perturbation"])
    assert "invalid choice: 'nav3'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_cli.main(["--env", "nav1"])
    assert "nothing to do" in capsys.readouterr().err


def test_tiny_sweeps_end_to_end(tiny_nav1_run, tmp_path, capsys):
    runs, out = tiny_nav1_run.parent, tmp_path / "results"
    args = ["--env", "nav1", "--runs", str(runs), "--out", str(out), "--episodes", "8", "--seed", "1"]
    assert eval_cli.main([*args, "--sweep", "perturbation", "--rates", "0", "1", "--perturb-at", "both"]) == 0
    data = json.loads((out / "nav1" / "perturbation.json").read_text())
    assert {r["algo"] for r in data["rows"]} >= {"tasrl", "sac"}
    assert {r["place"] for r in data["rows"]} == {"policy", "actuator"} and data["seed"] == 1
    sac_alone = {(r["perturbation"], r["rate"]): r for r in data["rows"]
                 if r["algo"] == "sac" and r["place"] == "policy"}
    assert sac_alone[("aaa", 1.0)]["shield_rate"] is None
    assert eval_cli.main([*args, "--sweep", "dynamics", "--factors", "1", "10", "--rates", "0.5",
                          "--algos", "tasrl"]) == 0
    rows = json.loads((out / "nav1" / "dynamics.json").read_text())["rows"]
    assert sorted({r["factor"] for r in rows}) == [1.0, 10.0] and len(rows) == 4
    assert eval_cli.main([*args, "--sweep", "threshold", "--thresholds", "-1000.0", "1000.0", "--rates", "1",
                          "--modes", "aaa"]) == 0
    rows = {r["threshold"]: r for r in json.loads((out / "nav1" / "threshold.json").read_text())["rows"]}
    assert rows[-1000.0]["shield_rate"] == 1.0 and rows[1000.0]["shield_rate"] == 0.0
    assert eval_cli.main([*args, "--sweep", "perturbation", "--algos", "rspo_typo"]) == 1
    assert "unknown algorithm 'rspo_typo'" in capsys.readouterr().err
    assert eval_cli.main([*args, "--sweep", "perturbation", "--rates", "0", "1.5"]) == 1
    assert "1.5 is outside [0, 1]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_cli.main([*args, "--sweep", "dynamics", "--factors"])
    assert "--factors: expected at least one argument" in capsys.readouterr().err
    assert eval_cli.main([*args, "--render", "2"]) == 0
    assert (out / "nav1" / "render" / "episodes.png").exists()
    assert len(list((out / "nav1" / "render").glob("*.gif"))) == 4


def test_the_sensitivity_sweep_and_eval_py_are_one_engine(tiny_nav1_run):
    """The threshold tool's seed-vmapped grid (the sensitivity sweep and the summary) and eval.py's
    threshold sweep of the same agent, thresholds, rates, episodes and key give the same numbers."""
    from tasrl_jax.agents import load_agent
    from tasrl_jax.runs import RunLayout, load_policy, load_safety
    from tasrl_jax.threshold import sensitivity

    layout = RunLayout(tiny_nav1_run)
    task, adversary, safety = load_policy(layout.task), load_policy(layout.adversary), load_safety(layout.safety)
    thresholds, rates, key = [-3.0, -1.0, 1.0], (0.0, 1.0), 7
    grid = sensitivity(NAV1, [task], [adversary], [safety], jax.random.PRNGKey(key)[None], [thresholds], 8,
                       rates=rates)[0]
    rows = sweeps.run_grid(NAV1, load_agent(tiny_nav1_run, "tasrl"), adversary,
                           sweeps.grid_points(("aaa",), rates, thresholds=thresholds), "policy", 8, seed=key)
    for i, row in enumerate(rows):  # rate-major, as the grid's [rate][threshold]
        r, k = divmod(i, len(thresholds))
        assert (row["rate"], row["threshold"]) == (rates[r], thresholds[k])
        assert row["violations"] == grid["violations"][r][k] and row["success"] == grid["success"][r][k]
        assert row["return"] == pytest.approx(grid["return"][r][k], rel=1e-5)
        assert row["cost"] == pytest.approx(grid["cost"][r][k], abs=1e-6)
    assert len({v for per_rate in grid["violations"] for v in per_rate}) > 1  # the thresholds matter here


SHARDED_SWEEP = """
import json, sys, types
import jax, jax.numpy as jnp
import envs_mjx
from tasrl_jax import distributed, sweeps
from tasrl_jax.agents import Agent
env = envs_mjx.make("nav1")
def correct(p, obs, a, k):
    return jnp.where((obs[:, 1:] < -2.0), jnp.array([0.0, 1.0]), a), obs[:, 1] < -2.0
agent = Agent("scripted", lambda p, obs, k: jnp.broadcast_to(jnp.array([1.0, 0.0]), obs.shape), correct, {}, "nav1")
adversary = types.SimpleNamespace(apply_fn=lambda p, obs, k: jnp.broadcast_to(jnp.array([0.0, -1.0]), obs.shape),
                                  params={})
mesh = distributed.make_batch_mesh(int(sys.argv[1]))
points = sweeps.grid_points(("random", "aaa"), (0.0, 0.5, 1.0), (1.0, 8.0))
rows = sweeps.run_grid(env, agent, adversary, points, "policy", 18, 5, mesh=mesh)  # 4 devices: 2 padded
print(json.dumps({"devices": len(mesh.devices.flat), "rows": rows}))
"""


def test_a_sweep_split_over_four_devices_equals_one_device():
    """18 episodes: on four devices they are padded to 20, and the padding must count nowhere.
    CPU-simulated devices: XLA_FLAGS must be set before JAX starts, hence subprocesses."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(root), env.get("PYTHONPATH")]))
    results = {}
    for devices in (1, 4):
        run_env = dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=4") if devices == 4 else env
        out = subprocess.run([sys.executable, "-c", SHARDED_SWEEP, str(devices)], env=run_env, capture_output=True,
                             text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-2000:]
        results[devices] = json.loads(out.stdout.strip().splitlines()[-1])
    assert results[4]["devices"] == 4
    one, four = results[1]["rows"], results[4]["rows"]
    assert [r["violations"] for r in one] == [r["violations"] for r in four]
    for a, b in zip(one, four):
        for metric in ("success", "return", "shield_rate", "length"):
            assert a[metric] == pytest.approx(b[metric], rel=1e-5, abs=1e-6)


def test_agents_use_the_task_stage_selected_seed(tiny_nav1_run, tmp_path):
    """load_agent takes π_task's eval.json "selected_seeds" (the candidate the stage kept for each seed),
    not stack row 0: pointing it at a row the 1-seed run does not hold must fail by name."""
    import shutil

    from tasrl_jax.agents import load_agent

    env_dir = tmp_path / "nav1"
    shutil.copytree(tiny_nav1_run, env_dir)
    assert load_agent(env_dir, "sac").info["task_seed"] == 0
    evaluation = env_dir / "task" / "eval.json"
    data = json.loads(evaluation.read_text()) if evaluation.exists() else {}
    evaluation.write_text(json.dumps({**data, "selected_seeds": [1]}))
    for name in ("sac", "tasrl"):
        with pytest.raises(IndexError, match="seed_index 1 out of range"):
            load_agent(env_dir, name)
    with pytest.raises(IndexError, match="seed 1 out of range"):
        load_agent(env_dir, "sac", seed_index=1)  # the run's seeds: one


def test_shield_misses_counts_the_sweeps_violations_and_says_whose_action_violated(tiny_nav1_run):
    """tools/shield_misses.py plays the study's episodes (record_episodes, same key scheme): its
    violations equal the grid's cell; every one is the shield's let-through or π_safe's taken-over step,
    all let-through where the shield never acts and all taken-over where it always does."""
    import sys
    from pathlib import Path

    from tasrl_jax.agents import load_agent
    from tasrl_jax.runs import RunLayout, load_policy

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import shield_misses

    adversary = load_policy(RunLayout(tiny_nav1_run).adversary)
    key, episodes, rates = 3, 16, (0.5, 1.0)
    seen = 0
    for threshold, only in ((1e6, "let_through"), (-1e6, "taken_over"), (None, None)):
        agent = load_agent(tiny_nav1_run, "tasrl", threshold=threshold)
        cells = sweeps.run_grid(NAV1, agent, adversary, sweeps.grid_points(("random",), rates), "policy", episodes,
                                seed=key)
        rows = shield_misses.misses(tiny_nav1_run, "random", rates, episodes, key, details=2, threshold=threshold)
        for cell, row in zip(cells, rows):
            assert row["violations"] == cell["violations"]
            assert row["let_through"] + row["taken_over"] == row["violations"]
            assert len(row["details"]) == min(2, row["violations"])
            if only is not None:
                assert row[only] == row["violations"]
            seen += row["violations"]
    assert seen > 0  # the tiny policies do violate here


def test_critic_grid_scores_q_adv_against_one_step_outcomes(tiny_nav1_run):
    """tools/critic_grid.py: the AUC is the Mann-Whitney statistic (known answers), the grid spans the
    action box, and a report on the tiny run counts shares of the grid it played."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import critic_grid

    assert critic_grid.auc(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 1.0
    assert critic_grid.auc(np.array([0.0]), np.array([1.0])) == 0.0
    assert critic_grid.auc(np.array([1.0, 1.0]), np.array([1.0])) == 0.5
    assert critic_grid.auc(np.array([1.0, 3.0]), np.array([2.0])) == 0.5
    grid = critic_grid.action_grid(NAV1, 3)
    assert grid.shape == (9, 2) and grid.min(axis=0).tolist() == list(NAV1.action_low)
    row = critic_grid.seed_report(tiny_nav1_run, 0, "random", 1.0, episodes=8, key=0, states=40, grid=3)
    assert row["states"] == 40 and row["grid_actions"] == 9
    assert 0.0 <= row["violating_share"] <= 1.0 and 0.0 <= row["safe_blocked"] <= 1.0
