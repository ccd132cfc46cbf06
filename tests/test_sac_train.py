"""The SAC training driver: a CI-sized nav1 run that must beat a random policy, resume equality, NaN
detection, load_policy, and the train.py command line."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
import tasrl_jax
from probe_envs import Line
from tasrl_jax import checkpoint as ckpt
from tasrl_jax.config import load_config
from tasrl_jax.evaluate import run_episodes
from tasrl_jax.progress import read_metrics
from tasrl_jax.sac import NonFiniteError, ResumeError, run_sac

# CI-sized nav1 task run, seed 0: configs/nav1.yaml with 64 envs, one candidate, 64-wide networks, batches of 128
# and 1500 iterations (97k env steps, 6000 updates; ~30 s on 2 cores). The resume test reuses its
# compiled chunks and its halfway checkpoint.
SEED = 0
ITERATIONS = 1500
NAV1_CI = [
    f"seed={SEED}", "num_envs=64", "task.candidates=1", "task.hidden_sizes=[64, 64]", "task.batch_size=128",
    f"task.num_iterations={ITERATIONS}", "task.log_every=250", f"task.checkpoint_every={ITERATIONS // 2}",
    f"task.eval_every={ITERATIONS}", "task.buffer_capacity=100000",
]


def quiet(_line):
    pass


@pytest.fixture(scope="module")
def nav1_run(tmp_path_factory):
    config = load_config("nav1", NAV1_CI)
    run_dir = tmp_path_factory.mktemp("nav1") / "task"
    result = run_sac(config, "task", run_dir, log=quiet)
    # Keep the halfway checkpoint for the resume test (the driver keeps the newest two).
    return config, run_dir, result


def test_nav1_task_policy_beats_a_random_policy(nav1_run):
    config, run_dir, result = nav1_run
    env = envs_mjx.make("nav1")
    random_stats = jax.jit(
        lambda key: run_episodes(env, lambda obs, k: env.sample_action(k, obs.shape[:1]), key, 100)
    )(jax.random.PRNGKey(123))
    random_success = float(jnp.mean(random_stats.success))
    trained_success = result.evaluation["success_rate"][0]
    # A uniform random policy never gets from x = -50 to the goal disc (radius 4 around 0) in 100 steps.
    assert random_success == 0.0
    assert trained_success >= 0.5, f"trained success {trained_success} (seed {SEED})"
    assert json.loads((run_dir / "eval.json").read_text())["success_rate"] == [trained_success]


def test_metrics_files_have_a_row_per_chunk(nav1_run):
    config, run_dir, result = nav1_run
    rows = read_metrics(run_dir)
    assert [row["iteration"] for row in rows] == list(range(250, ITERATIONS + 1, 250))
    assert rows[-1]["env_steps"] == (ITERATIONS + config.task.warmup_iterations) * config.num_envs
    header = (run_dir / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"iteration", "env_steps", "return", "success_rate", "violation_rate", "critic_loss",
            "steps_per_second"} <= set(header)


def test_resumed_run_matches_the_uninterrupted_one_bitwise(nav1_run, tmp_path):
    config, run_dir, _ = nav1_run
    # An interrupted copy: only the halfway checkpoint survived, the files hold rows past it.
    copy = tmp_path / "task"
    shutil.copytree(run_dir, copy)
    shutil.rmtree(ckpt.checkpoint_dir(copy, ITERATIONS))
    (copy / "eval.json").unlink()
    assert ckpt.latest_step(copy) == ITERATIONS // 2
    run_sac(config, "task", copy, resume=True, log=quiet)

    target = {"state": jax.eval_shape(lambda: _abstract_runner(copy))}
    resumed = ckpt.restore_checkpoint(copy, target)["state"]
    uninterrupted = ckpt.restore_checkpoint(run_dir, target)["state"]
    for a, b in zip(jax.tree.leaves(resumed), jax.tree.leaves(uninterrupted)):
        np.testing.assert_array_equal(a, b)
    strip = lambda rows: [{k: v for k, v in row.items() if k != "steps_per_second"} for row in rows]
    assert strip(read_metrics(copy)) == strip(read_metrics(run_dir))


def _abstract_runner(run_dir):
    """The runner's structure from the checkpoint itself (restored without a target)."""
    from tasrl_jax.driver import seed_keys
    from tasrl_jax.runs import load_run_config
    from tasrl_jax.sac.trainer import make_trainer

    _, config = load_run_config(run_dir)
    trainer = make_trainer(config, "task")
    return jax.vmap(trainer.init)(seed_keys(config)[0])


def test_resume_refuses_a_changed_config_and_a_fresh_run_refuses_a_used_folder(nav1_run, tmp_path):
    config, run_dir, _ = nav1_run
    with pytest.raises(ResumeError, match=r"task.lr: 0.0001 -> 0.001"):
        run_sac(load_config("nav1", NAV1_CI + ["task.lr=1e-3"]), "task", run_dir, resume=True, log=quiet)
    with pytest.raises(FileExistsError, match="--resume"):
        run_sac(config, "task", run_dir, log=quiet)
    with pytest.raises(ckpt.CheckpointError, match="nothing to resume"):
        run_sac(config, "task", tmp_path / "empty", resume=True, log=quiet)


def test_load_policy_rebuilds_the_trained_policy_and_critic(nav1_run):
    config, run_dir, result = nav1_run
    policy = tasrl_jax.load_policy(run_dir)
    assert policy.env_name == "nav1" and policy.stage == "task" and policy.iteration == ITERATIONS
    assert policy.section_config == config.task and policy.config == config
    obs = jnp.array([[-50.0, 0.0], [-20.0, 1.0], [-5.0, -1.0]])
    deterministic = policy(obs)
    np.testing.assert_array_equal(deterministic, policy(obs, None))
    sampled = policy(obs, jax.random.PRNGKey(0))
    assert sampled.shape == (3, 2) and bool(jnp.all(jnp.abs(sampled) <= 1.0))
    # The same numbers through the pure functions, inside someone else's jit.
    inner = jax.jit(lambda p, o: (policy.apply_fn(p, o, None), policy.critic_fn(p, o, policy.apply_fn(p, o, None))))
    action, value = inner(policy.params, obs)
    np.testing.assert_allclose(action, deterministic, rtol=1e-6)
    np.testing.assert_allclose(value, policy.critic(obs, deterministic), rtol=1e-6)
    assert value.shape == (3,)
    # Deterministic evaluation through the loaded policy reproduces the run's evaluation.
    env = envs_mjx.make("nav1")
    stats = run_episodes(env, lambda o, k: policy(o), jax.random.PRNGKey(5), 100)
    assert float(jnp.mean(stats.success)) >= 0.5


def test_load_policy_errors_name_the_path(nav1_run, tmp_path):
    _, run_dir, _ = nav1_run
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "missing")):
        tasrl_jax.load_policy(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ckpt.CheckpointError, match=str(empty / "config.json")):
        tasrl_jax.load_policy(empty)
    corrupt = tmp_path / "corrupt"
    shutil.copytree(run_dir, corrupt)
    (corrupt / "config.json").write_text("{ truncated")
    with pytest.raises(ckpt.CheckpointError, match=f"corrupt JSON in {corrupt / 'config.json'}"):
        tasrl_jax.load_policy(corrupt)
    no_checkpoint = tmp_path / "no_checkpoint"
    no_checkpoint.mkdir()
    shutil.copy(run_dir / "config.json", no_checkpoint / "config.json")
    with pytest.raises(ckpt.CheckpointError, match=f"no complete checkpoint in {no_checkpoint}"):
        tasrl_jax.load_policy(no_checkpoint)
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    params_dir = ckpt.checkpoint_dir(broken, ITERATIONS) / "params"
    shutil.rmtree(params_dir / "d") if (params_dir / "d").exists() else None
    for path in params_dir.rglob("*"):
        if path.is_file():
            path.write_bytes(b"junk")
    with pytest.raises(ckpt.CheckpointError, match=str(params_dir)):
        tasrl_jax.load_policy(broken)
    with pytest.raises(IndexError, match="1 seed"):
        tasrl_jax.load_policy(run_dir, seed_index=1)


# --- NaN detection ---------------------------------------------------------------------------------
def test_a_nan_loss_stops_training_naming_iteration_and_quantity_and_keeps_the_last_checkpoint(tmp_path):
    # Rewards turn NaN from episode step 6 on; with 1 warm-up step, training iteration 5 writes the
    # first NaN transition, so iteration 5 is the first whose updates can sample one (1/6 of the buffer
    # of 64 envs x 6 steps, batch 64: missed with probability (5/6)^(4*64) ≈ 1e-20).
    env = Line(horizon=20, nan_from_step=6)
    config = load_config(
        "nav1",
        [
            "num_envs=64", "task.hidden_sizes=[16]", "task.batch_size=64", "task.warmup_iterations=1",
            "task.num_iterations=8", "task.log_every=2", "task.checkpoint_every=2", "task.eval_every=0",
            "task.buffer_capacity=1024", "task.eval_episodes=4",
        ],
    )
    with pytest.raises(NonFiniteError) as info:
        run_sac(config, "task", tmp_path, log=quiet, env=env)
    message = str(info.value)
    assert "loss 'critic_loss' became NaN/inf at iteration 5" in message
    assert "last good checkpoint (iteration 4) is kept" in message and str(tmp_path) in message
    assert ckpt.list_steps(tmp_path) == [2, 4]
    meta = ckpt.read_meta(tmp_path)
    assert meta["iteration"] == 4
    # The kept checkpoint is finite and loads as a policy.
    policy = tasrl_jax.load_policy(tmp_path)
    assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(policy.params))
    assert [row["iteration"] for row in read_metrics(tmp_path)] == [2, 4]


# --- the command line -------------------------------------------------------------------------------
def test_train_cli_maps_flags_to_the_config_and_stage_folder(monkeypatch, tmp_path):
    import train

    calls = []
    monkeypatch.setitem(train.STAGES, "task",
                        lambda config, layout, resume, mesh=None, force_config=False: calls.append(
                            (config, layout.root, resume)))
    monkeypatch.chdir(tmp_path)
    code = train.main(
        ["--env", "nav2", "--stage", "task", "--num-envs", "64", "--seeds", "3", "--seed", "9",
         "--set", "task.lr=3e-4", "--set", "num_envs=32", "--resume"]
    )
    assert code == 0
    config, out, resume = calls[0]
    assert (config.env, config.num_envs, config.num_seeds, config.seed, config.task.lr) == ("nav2", 64, 3, 9, 3e-4)
    assert str(out) == "runs/nav2" and resume is True
    train.main(["--env", "nav1", "--stage", "task", "--out", str(tmp_path / "x")])
    assert calls[1][1] == tmp_path / "x"
    assert {"task", "adversary"} <= set(train.STAGES)


def test_train_cli_rejects_bad_overrides_naming_the_key(capsys):
    import train

    with pytest.raises(SystemExit) as info:
        train.main(["--env", "nav1", "--stage", "task", "--set", "task.lr=-1"])
    assert info.value.code == 2
    assert "'task.lr': must be > 0" in capsys.readouterr().err


def test_select_seed_takes_the_best_by_the_stage_objective():
    from tasrl_jax.sac.train import select_seed

    evaluation = {"violation_rate": [0.0, 1.0, 1.0, 0.2], "sampled_violation_rate": [0.1, 0.7, 0.9, 0.3],
                  "success_rate": [0.5, 0.0, 0.9, 0.9], "sampled_success_rate": [0.4, 0.0, 0.6, 0.8]}
    assert select_seed(evaluation, "cost") == 2      # tie at 1.00, the sampled policy decides
    assert select_seed(evaluation, "reward") == 3
    assert select_seed({"violation_rate": [1.0, 1.0], "sampled_violation_rate": [1.0, 1.0]}, "cost") == 0


def test_a_stage_with_candidates_trains_that_many_seeds_and_loads_the_selected_one(tmp_path):
    import json

    import train
    from tasrl_jax import load_policy

    out = tmp_path / "nav1"
    tiny = ["--set", "adversary.num_iterations=4", "--set", "adversary.log_every=2", "--set", "adversary.eval_every=0",
            "--set", "adversary.checkpoint_every=0", "--set", "adversary.eval_episodes=4",
            "--set", "adversary.hidden_sizes=[16,16]", "--set", "adversary.candidates=2",
            "--set", "adversary.batch_size=16"]
    assert train.main(["--env", "nav1", "--stage", "adversary", "--num-envs", "4", "--out", str(out), *tiny]) == 0
    evaluation = json.loads((out / "adversary" / "eval.json").read_text())
    assert len(evaluation["violation_rate"]) == 2
    assert evaluation["selected_seeds"] == [evaluation["selected_seed"]]
    (out / "adversary" / "eval.json").write_text(json.dumps(dict(evaluation, selected_seeds=[1])))
    assert load_policy(out / "adversary").seed_index == 1
    assert load_policy(out / "adversary", seed_index=0).seed_index == 0


def test_plot_metrics_draws_sac_runs_against_env_steps_and_safety_runs_against_iterations(nav1_run, tmp_path):
    """A TAS-RL safety folder has no env_steps; its default panels are π_safe's safety and the shielded
    violations per iteration (Fig. 4), not the SAC columns it lacks."""
    from tasrl_jax.progress import MetricsWriter, plot_metrics

    safety = tmp_path / "safety"
    MetricsWriter(safety).write([
        {"iteration": i, "safety_cost_rate": 0.1 / i, "critic_loss": 1.0 / i, "eval_safety_ratio": 0.5,
         "eval_shielded_violations_aaa0": 3.0, "eval_shielded_violations_aaa100": float("nan")}
        for i in (1, 2, 3)
    ])
    for run in (nav1_run[1], safety):
        png = plot_metrics([run], tmp_path / f"{run.name}.png")
        assert png.stat().st_size > 1000
    with pytest.raises(ValueError, match="nothing to plot"):
        plot_metrics([safety], tmp_path / "x.png", columns=("return",))
