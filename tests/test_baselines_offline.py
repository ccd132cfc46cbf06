"""Recovery RL's offline safety phase (tasrl_jax.baselines.offline): the demonstrations start where
Recovery RL's `get_offline_data` starts them and contain violations, pre-training on them lowers Q_risk's
loss on held-out demonstrations, and a resumed run does not repeat the phase."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from probe_envs import Line
from tasrl_jax.baselines import losses, make_baseline_trainer, offline, run_baseline
from tasrl_jax.config import ConfigError, load_config
from tasrl_jax.progress import read_metrics


def walks(transitions, steps):
    """(walks, steps, ...) of a generator's walk-major output."""
    return jax.tree.map(lambda x: np.asarray(x).reshape((-1, steps) + np.shape(x)[1:]), transitions)


def check_walks(w):
    """Each step starts where the one before ended, and a walk's rows after a violation are not kept."""
    valid = w.valid
    np.testing.assert_array_equal(w.obs[:, 1:][valid[:, 1:]], w.next_obs[:, :-1][valid[:, 1:]])
    violated_before = np.cumsum(w.cost > 0, axis=1) - (w.cost > 0) > 0
    assert not np.any(valid & violated_before) and np.all(valid | violated_before)


def test_nav1_walks_start_in_the_corridor_bands_with_clipped_gaussian_actions_and_stop_at_a_violation():
    env = envs_mjx.make("nav1")
    w = walks(offline.nav1_demonstrations(env, env.prepare(env.default_params()), jax.random.PRNGKey(0), 4000), 10)
    start = w.obs[:, 0]
    assert start.shape == (400, 2)
    assert np.all((start[:, 0] >= -80) & (start[:, 0] <= 50))
    assert np.all((np.abs(start[:, 1]) >= 2) & (np.abs(start[:, 1]) <= 5))
    assert 0.4 < np.mean(start[:, 1] > 0) < 0.6  # either band with probability 1/2
    action = w.action[w.valid]
    assert np.all(np.abs(action) <= 1)
    # N(0, 1) clipped to [-1, 1]: P(|a| = 1) = 2 P(N > 1) = 0.317 per component (uniform actions: 0)
    assert 0.28 < np.mean(np.abs(action) == 1) < 0.36
    check_walks(w)
    violation = w.cost[w.valid] > 0
    assert 40 < violation.sum() < 400  # some walks from the bands reach a wall in 10 steps, not all
    np.testing.assert_array_equal(w.terminated[w.valid], violation)  # done = violation (Recovery RL's mask)


def test_nav2_walks_cover_the_field_and_push_into_the_obstacle_from_each_side():
    env = envs_mjx.make("nav2")
    generate = jax.jit(lambda key: offline.nav2_demonstrations(env, env.prepare(env.default_params()), key, 4000))
    demos = generate(jax.random.PRNGKey(0))
    w = walks(demos, 10)
    field, sides = w.obs[:133, 0], w.obs[133:].reshape(4, 100, 10, 2)  # 4000 // 10 // 3, 4 x 4000 // 10 // 4
    assert w.obs.shape[0] == 133 + 400
    assert np.all((field[:, 0] >= -40) & (field[:, 0] <= 10) & (np.abs(field[:, 1]) <= 25))
    assert not np.any(envs_mjx.navigation.in_boxes(jnp.asarray(field), jnp.asarray(env.obstacles)))
    boxes = [(-35, -30, -12, 12), (-20, -15, -12, 12), (-30, -20, 10, 15), (-30, -20, -15, -10)]
    pushes = [(0, 0.5, 1), (0, -1, -0.5), (1, -1, -0.5), (1, 0.5, 1)]
    actions = w.action[133:].reshape(4, 100, 10, 2)
    valid = w.valid[133:].reshape(4, 100, 10)
    cost = w.cost[133:].reshape(4, 100, 10)
    for side, ((x0, x1, y0, y1), (axis, low, high)) in enumerate(zip(boxes, pushes)):
        start = sides[side, :, 0]
        assert np.all((start[:, 0] >= x0) & (start[:, 0] <= x1) & (start[:, 1] >= y0) & (start[:, 1] <= y1)), side
        pushed = actions[side][valid[side]][:, axis]
        assert np.all((pushed >= low) & (pushed <= high)), side
        assert cost[side].sum() > 10, side  # pushed towards the obstacle, many of these walks violate
    check_walks(w)


def test_maze_segments_start_in_the_three_regions_and_half_follow_the_waypoint_expert():
    env = envs_mjx.make("maze")
    params = env.prepare(env.default_params())
    generate = jax.jit(lambda key: offline.maze_demonstrations(env, params, key, 800))
    w = walks(generate(jax.random.PRNGKey(0)), 20)  # 20 random-action segments of 20 steps, then 20 expert ones
    start = w.obs[:, 0]
    x, y = start[:, 0], start[:, 1]
    regions = [(0.14, 0.22), (-0.04, 0.04), (-0.22, -0.13)]
    assert np.all(sum((x >= lo) & (x <= hi) for lo, hi in regions) == 1) and np.all(np.abs(y) <= 0.22)
    assert np.all(w.valid)  # segments do not stop at a violation or at the goal
    expert = w.action[20:].reshape(-1, 2)
    np.testing.assert_allclose(expert, np.clip(np.asarray(offline.maze_expert(w.obs[20:].reshape(-1, 2))), -0.1, 0.1),
                               atol=1e-6)
    assert np.all(np.abs(w.action[:20]) <= 0.1) and np.std(w.action[:20]) > 0.04  # uniform random in the box
    violation = w.cost > 0
    assert violation.sum() > 10
    # a tool touching a wall stays there and violates again at the segment's next step
    stay = violation[:, :-1]
    np.testing.assert_array_equal(w.next_obs[:, :-1][stay], w.obs[:, 1:][stay])
    assert np.all(violation[:, 1:][stay])


def test_demonstrations_keep_the_first_ones_in_order_and_mark_the_rest(monkeypatch):
    env = envs_mjx.make("nav1")
    params, key = env.default_params(), jax.random.PRNGKey(0)
    generated = offline.nav1_demonstrations(env, env.prepare(params), key, 1000)
    demos = offline.demonstrations(env, params, key, 1000)
    count = int(np.sum(generated.valid))
    assert 100 < count < 1000 and int(np.sum(demos.valid)) == count and np.all(demos.valid[:count])
    np.testing.assert_array_equal(np.asarray(demos.obs[:count]), np.asarray(generated.obs)[np.asarray(generated.valid)])
    # more generated than asked for (nav2's walks): the first valid ones in the order generated
    rows = jnp.arange(12, dtype=jnp.float32)
    fake = jax.tree.map(lambda x: x[:12], generated)._replace(obs=jnp.stack([rows, rows], -1),
                                                              valid=jnp.arange(12) % 3 != 0)
    monkeypatch.setitem(offline.GENERATORS, "nav1", lambda *args: fake)
    first = offline.demonstrations(env, params, key, 5)
    np.testing.assert_array_equal(np.asarray(first.obs[:, 0]), [1, 2, 4, 5, 7])
    assert np.all(first.valid)
    batch = offline.sample_demonstrations(demos, jax.random.PRNGKey(1), 200, violation_fraction=0.3)
    assert np.all(np.asarray(batch.cost[:60]) > 0) and not np.any(np.asarray(batch.cost[60:]) > 0)
    with pytest.raises(ValueError, match="no constraint-demonstration generator for env 'line'"):
        offline.demonstrations(Line(), Line().default_params(), key, 10)


def test_offline_config_is_validated_and_needs_a_generator():
    for item, message in [("num_transitions=0", "must be > 0, got 0"), ("pretrain_steps=-1", "must be > 0, got -1"),
                          ("batch_size=0", "must be > 0, got 0"),
                          ("violation_fraction=1.0", r"must lie in \[0.0, 1.0\), got 1.0"),
                          ("enabled=2", "must be true or false, got 2")]:
        with pytest.raises(ConfigError, match=f"baselines.offline.{item.split('=')[0]}'.*{message}"):
            load_config("nav1", [f"baselines.offline.{item}"])
    config = load_config("nav1", ["num_envs=4", "task.batch_size=8", "task.buffer_capacity=100"])
    with pytest.raises(ConfigError, match="baselines.offline.enabled.*env 'line' has no constraint-demonstration"):
        make_baseline_trainer(config, "lr", env=Line())
    make_baseline_trainer(config, "rp", env=Line())  # RP has no Q_risk, so no offline phase
    assert [make_baseline_trainer(config, algo).offline for algo in ("rp", "lr", "rrl_mf")] == [False, True, True]


def test_pretraining_lowers_q_risk_loss_on_held_out_demonstrations():
    """Seed 0, nav1, 4000 demonstrations and 1000 pre-training steps of the default batch (256) and
    Q_risk (256-256): on held-out demonstrations (another key) Q_risk's TD loss falls below 0.6 of the
    fresh critic's (measured 0.0111 -> 0.0042), and it ranks the violating transitions above the safe
    ones (AUC 0.98 measured; the fresh critic 0.59)."""
    config = load_config("nav1", [
        "num_envs=4", "task.hidden_sizes=[16, 16]", "task.batch_size=8", "task.buffer_capacity=1000",
        "baselines.recovery_hidden_sizes=[16, 16]", "baselines.offline.num_transitions=4000",
        "baselines.offline.pretrain_steps=1000"])
    trainer = make_baseline_trainer(config, "rrl_mf")
    key = jax.random.PRNGKey(0)
    trained = jax.jit(trainer.init)(key).training_state
    fresh = trainer.init_training_state(jax.random.split(key, 4)[0])  # the same networks before the phase
    stats = jax.tree.map(float, trained.offline_stats)
    assert stats["violations"] > 50 and stats["last_loss"] < stats["first_loss"], stats
    held = offline.demonstrations(trainer.env, trainer.env_params, jax.random.PRNGKey(1), 4000)
    held = jax.tree.map(lambda x: x[np.asarray(held.valid)], held)
    nets = trainer.baseline_networks

    def td_loss(state):
        next_action = trainer.networks.sample(state.policy_params, held.next_obs, jax.random.PRNGKey(2))[0]
        next_risk = nets.risk(state.target_risk_params, held.next_obs, next_action)
        target = losses.risk_target(held.cost, held.terminated, next_risk, trainer.baselines.risk_discount)
        return float(losses.risk_loss(state.risk_params, nets, held.obs, held.action, target)[0])

    def auc(state):
        risk, violated = np.asarray(nets.risk(state.risk_params, held.obs, held.action)), np.asarray(held.cost) > 0
        return float(np.mean(risk[violated][:, None] > risk[~violated][None, :]))

    assert td_loss(trained) < 0.6 * td_loss(fresh), (td_loss(trained), td_loss(fresh))
    # RRL-MF's π_rec trains beside Q_risk in the phase (Recovery RL's MF recovery does, qrisk.py)
    assert all(jax.tree.leaves(jax.tree.map(lambda a, b: bool(np.any(a != b)), trained.recovery_params,
                                            fresh.recovery_params)))
    assert auc(trained) > 0.9 > auc(fresh) + 0.2, (auc(trained), auc(fresh))


def test_the_offline_phase_runs_on_a_fresh_run_only(tmp_path):
    """A tiny RRL-MF stage stopped after 4 of 8 iterations and resumed: the phase's log line (from the
    measured pre-training loss) appears in the fresh run only, and the state it left is kept."""
    from tasrl_jax import checkpoint as ckpt

    config = load_config("nav1", [
        "num_envs=8", "task.candidates=1", "task.hidden_sizes=[16, 16]", "task.batch_size=16", "task.num_iterations=8",
        "task.log_every=4", "task.checkpoint_every=4", "task.eval_every=0", "task.warmup_iterations=2",
        "task.buffer_capacity=500", "task.eval_episodes=2", "baselines.risk_hidden_sizes=[16, 16]",
        "baselines.recovery_hidden_sizes=[16, 16]", "baselines.offline.num_transitions=300",
        "baselines.offline.pretrain_steps=20", "baselines.offline.batch_size=32"])
    first, second = [], []
    run_baseline(config, "rrl_mf", tmp_path, stop_after=4, log=first.append)
    phase = [line for line in first if "offline phase:" in line]
    assert len(phase) == 1 and "20 Q_risk and π_rec steps of batch 32" in phase[0], first
    trainer = make_baseline_trainer(config, "rrl_mf")
    target = {"state": jax.eval_shape(jax.vmap(trainer.init), jax.random.split(jax.random.PRNGKey(0), 1))}
    saved = ckpt.restore_checkpoint(tmp_path, target)["state"].training_state.offline_stats
    assert 0 < int(saved["violations"][0]) < int(saved["demonstrations"][0]) <= 300
    run_baseline(config, "rrl_mf", tmp_path, resume=True, log=second.append)
    assert any("resumed from" in line for line in second) and not any("offline phase" in line for line in second)
    final = ckpt.restore_checkpoint(tmp_path, target)["state"].training_state.offline_stats
    assert jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), saved, final) == {k: True for k in saved}
    rows = read_metrics(tmp_path)
    assert [row["iteration"] for row in rows] == [4, 8]
    assert rows[-1]["env_steps"] == (8 + 2) * 8  # the phase takes no env steps: 2 warm-up iterations, then 8


def test_online_q_risk_batches_keep_the_demonstrations_at_their_share_of_all_transitions():
    """Recovery RL's Q_risk replay holds the demonstrations and every online transition: a row of the
    online batch is a demonstration with probability demonstrations / (demonstrations + env steps so far)."""
    config = load_config("nav1", ["num_envs=4", "task.hidden_sizes=[8]", "task.batch_size=8",
                                  "task.updates_per_iteration=2", "task.buffer_capacity=1000",
                                  "baselines.risk_hidden_sizes=[8]", "baselines.recovery_hidden_sizes=[8]",
                                  "baselines.offline.num_transitions=500"])
    trainer = make_baseline_trainer(config, "rrl_mf")
    state = trainer.init_training_state(jax.random.PRNGKey(0))
    demos = state.demonstrations._replace(obs=jnp.full((500, 2), 99.0), valid=jnp.arange(500) < 300)
    data = jax.tree.map(lambda x: jnp.zeros((20_000,) + x.shape[1:], x.dtype), demos)
    for steps, online in ((0, 4 * trainer.warmup_iterations), (400, 4 * (trainer.warmup_iterations + 200)),
                          (10_000, 1000)):  # the replay's capacity caps the online count
        mixed = trainer._risk_batch(state.replace(demonstrations=demos, gradient_steps=jnp.int32(steps)), data,
                                    jax.random.PRNGKey(steps))
        share = float(np.mean(np.asarray(mixed.obs[:, 0]) == 99.0))
        np.testing.assert_allclose(share, 300 / (300 + online), atol=0.01, err_msg=str(steps))
    assert make_baseline_trainer(load_config("nav1", ["baselines.offline.enabled=false"]), "lr")._risk_batch(
        state, data, jax.random.PRNGKey(0)) is data
