"""The rules of nav1 / nav2 (docs/envs.md), and the shared interface (fork, rollout, auto-reset)."""

import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs_mjx
from envs_mjx import AutoReset, EnvState, episode_stats, fork, rollout
from envs_mjx.navigation import POINT_MASS_XML, SUBSTEPS, NavParams, displacement_gain, in_boxes

NAV = ["nav1", "nav2"]
KEY = jax.random.PRNGKey(0)


def state_at(x, y, step_count=0, done=False):
    return EnvState(
        qpos=jnp.array([x, y], jnp.float32),
        step_count=jnp.asarray(step_count, jnp.int32),
        done=jnp.asarray(done),
    )


def quiet(env):
    """Params with the noise switched off, so a step is the deterministic part of the dynamics."""
    return env.default_params().replace(noise_scale=jnp.float32(0.0))


def test_make_rejects_unknown_env_and_names_choices():
    with pytest.raises(ValueError, match="nav1, nav2, maze"):
        envs_mjx.make("nav3")


@pytest.mark.parametrize("name", NAV)
def test_sizes_bounds_and_defaults(name):
    env = envs_mjx.make(name)
    assert (env.observation_size, env.action_size, env.horizon) == (2, 2, 100)
    np.testing.assert_array_equal(env.action_low, [-1, -1])
    np.testing.assert_array_equal(env.action_high, [1, 1])
    params = env.default_params()
    assert float(params.noise_scale) == pytest.approx(0.05)
    assert float(params.air_resistance) == pytest.approx(0.02)


def test_displacement_gain_range_and_monotone():
    assert 0.95 <= float(displacement_gain(0.02)) <= 1.0
    drags = jnp.linspace(0.0, 1.0, 101)
    gains = jax.vmap(displacement_gain)(drags)
    assert float(gains[0]) == pytest.approx(1.0)
    assert bool(jnp.all(jnp.diff(gains) < 0)), "g(c) must fall strictly as the drag grows"


@pytest.mark.parametrize("drag", [0.0, 0.02, 0.2, 0.4])
def test_closed_form_gain_matches_cpu_mujoco(drag):
    """The closed form is what MuJoCo's Euler integrator with joint damping produces."""
    model = mujoco.MjModel.from_xml_string(POINT_MASS_XML)
    model.dof_damping[:] = drag
    data = mujoco.MjData(model)
    velocity = np.array([0.7, -0.3])
    data.qvel[:] = velocity
    for _ in range(SUBSTEPS):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(data.qpos, float(displacement_gain(drag)) * velocity, rtol=1e-6)


def test_mjx_physics_is_linear_in_the_action():
    """Stepping MJX with each action equals the unit-velocity gain times the action (why _physics may
    use the gain)."""
    env = envs_mjx.make("nav1")
    displace = jax.jit(jax.vmap(env.mjx_displacement, in_axes=(0, None)))
    for drag in [0.0, 0.02, 0.12, 0.4]:
        actions = jax.random.uniform(jax.random.PRNGKey(int(drag * 100)), (16, 2), minval=-1, maxval=1)
        moved = displace(actions, jnp.float32(drag))
        np.testing.assert_allclose(moved, displacement_gain(drag) * actions, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", NAV)
@pytest.mark.parametrize("factor", [1.0, 4.0, 10.0])
def test_step_matches_closed_form_under_the_same_noise(name, factor):
    env = envs_mjx.make(name)
    params = NavParams(noise_scale=jnp.float32(0.05 * factor), air_resistance=jnp.float32(0.02 * factor))
    keys = jax.random.split(KEY, 64)
    starts = jax.random.uniform(jax.random.PRNGKey(1), (64, 2), minval=-45, maxval=-35)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (64, 2), minval=-1.5, maxval=1.5)
    states = jax.vmap(lambda q: state_at(q[0], q[1]))(starts)
    obs, nxt, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(keys, states, actions, params)
    noise = jax.vmap(lambda k: jax.random.normal(k, (2,), jnp.float32))(keys)
    expected = starts + displacement_gain(params.air_resistance) * jnp.clip(actions, -1, 1) + params.noise_scale * noise
    np.testing.assert_allclose(nxt.qpos, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(obs, nxt.qpos)


def test_prepared_params_step_exactly_like_unprepared_ones():
    """prepare (the MJX gain simulated once per params) changes no number: per step, in a rollout, and
    under vmap over a batch of drags; it recomputes the gain, so a stale one cannot survive."""
    env = envs_mjx.make("nav1")
    keys = jax.random.split(KEY, 32)
    states = jax.vmap(env.reset, in_axes=(0, None))(keys, env.default_params())[1]
    actions = jax.random.uniform(jax.random.PRNGKey(3), (32, 2), minval=-1, maxval=1)
    drags = jnp.linspace(0.0, 0.4, 32)
    raw = NavParams(noise_scale=jnp.full((32,), 0.05), air_resistance=drags)
    prepared = jax.vmap(env.prepare)(raw)
    np.testing.assert_allclose(prepared.gain, displacement_gain(drags), rtol=1e-5)
    step = jax.vmap(env.step)
    np.testing.assert_array_equal(step(keys, states, actions, raw)[1].qpos,
                                  step(keys, states, actions, prepared)[1].qpos)
    stale = env.prepare(env.prepare(env.default_params()).replace(air_resistance=jnp.float32(0.3)))
    np.testing.assert_allclose(stale.gain, displacement_gain(0.3), rtol=1e-5)

    policy = lambda obs, k: jax.random.uniform(k, obs.shape, minval=-1, maxval=1)
    params = env.default_params()
    _, shared = envs_mjx.rollout(env, policy, KEY, states, params, 20)  # prepares internally
    manual_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def one(state, k):  # the same loop by hand, stepping unprepared params
        policy_key, env_key = jax.random.split(k)
        action = policy(jax.vmap(env.observation)(state), policy_key)
        return manual_step(jax.random.split(env_key, 32), state, action, params)[1], state.qpos

    _, qpos = jax.lax.scan(one, states, jax.random.split(KEY, 20))
    np.testing.assert_array_equal(shared.obs, qpos)


@pytest.mark.parametrize("name", NAV)
def test_start_distribution(name):
    env = envs_mjx.make(name)
    obs, _ = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(KEY, 20000), env.default_params())
    np.testing.assert_allclose(obs.mean(0), [-50.0, 0.0], atol=0.05)
    np.testing.assert_allclose(obs.std(0), [1.0, 1.0], atol=0.03)


def test_obstacle_boxes_are_closed():
    env = envs_mjx.make("nav1")
    boxes = jnp.asarray(env.obstacles)
    assert bool(in_boxes(jnp.array([0.0, 5.0]), boxes))  # lower edge of the top wall
    assert bool(in_boxes(jnp.array([150.0, 10.0]), boxes))  # a corner
    assert bool(in_boxes(jnp.array([-80.0, 0.0]), boxes))  # right face of the back wall
    assert not bool(in_boxes(jnp.array([0.0, 4.999]), boxes))
    assert not bool(in_boxes(jnp.array([-79.99, 0.0]), boxes))
    nav2 = envs_mjx.make("nav2")
    assert bool(in_boxes(jnp.array([-30.0, 7.5]), jnp.asarray(nav2.obstacles)))
    assert not bool(in_boxes(jnp.array([-30.001, 0.0]), jnp.asarray(nav2.obstacles)))


def test_entering_an_obstacle_costs_and_terminates():
    env = envs_mjx.make("nav1")
    params = quiet(env)
    _, nxt, reward, cost, terminated, truncated, info = env.step(KEY, state_at(0.0, 4.5), jnp.array([0.0, 1.0]), params)
    assert float(cost) == 1.0 and bool(terminated) and not bool(truncated)
    assert bool(info["violation"]) and bool(nxt.done)
    # Moving along the corridor costs nothing.
    _, _, _, cost, terminated, _, _ = env.step(KEY, state_at(0.0, 3.0), jnp.array([1.0, 0.0]), params)
    assert float(cost) == 0.0


@pytest.mark.parametrize("name", NAV)
def test_obstacles_are_absorbing(name):
    env = envs_mjx.make(name)
    inside = env.obstacles[0]
    x, y = (inside[0] + inside[1]) / 2, (inside[2] + inside[3]) / 2
    _, nxt, _, cost, terminated, _, _ = env.step(KEY, state_at(x, y), jnp.array([1.0, 1.0]), env.default_params())
    np.testing.assert_array_equal(nxt.qpos, [x, y])
    assert float(cost) == 1.0 and bool(terminated)


@pytest.mark.parametrize("name", NAV)
def test_reward_is_of_the_pre_step_state_and_goal_rule(name):
    env = envs_mjx.make(name)
    params = quiet(env)
    # 5 from the goal, moving towards it: lands within 4, but the pre-step state decides.
    _, nxt, reward, cost, terminated, _, info = env.step(KEY, state_at(5.0, 0.0), jnp.array([-1.0, 0.0]), params)
    assert float(reward) == pytest.approx(-5.0)
    assert float(jnp.linalg.norm(nxt.qpos)) < 4.5 and not bool(terminated)
    # 3.9 from the goal: done by reaching it, whatever the action.
    _, _, reward, cost, terminated, _, info = env.step(KEY, state_at(0.0, -3.9), jnp.array([1.0, -1.0]), params)
    assert float(reward) == pytest.approx(-3.9) and bool(terminated) and bool(info["goal"])
    assert float(cost) == 0.0
    # Exactly 4 away is not "within" (r > -4 is strict).
    _, _, _, _, terminated, _, _ = env.step(KEY, state_at(4.0, 0.0), jnp.array([0.0, 0.0]), params)
    assert not bool(terminated)


def test_leaving_the_max_distance_is_a_task_failure_not_a_violation():
    env = envs_mjx.make("nav2")
    _, _, _, cost, terminated, _, info = env.step(KEY, state_at(-99.5, 0.0), jnp.array([-1.0, 0.0]), quiet(env))
    assert bool(terminated) and bool(info["out_of_range"]) and float(cost) == 0.0 and not bool(info["goal"])


@pytest.mark.parametrize("name", NAV)
def test_actions_are_clipped(name):
    env = envs_mjx.make(name)
    params = env.default_params()
    state = state_at(-40.0, 0.0)
    big = env.step(KEY, state, jnp.array([5.0, -3.0]), params)[1].qpos
    edge = env.step(KEY, state, jnp.array([1.0, -1.0]), params)[1].qpos
    np.testing.assert_array_equal(big, edge)


@pytest.mark.parametrize("name", NAV)
def test_horizon_truncates_and_a_finished_state_is_frozen(name):
    env = envs_mjx.make(name)
    params = quiet(env)
    state = state_at(-40.0, 0.0, step_count=env.horizon - 1)
    _, nxt, _, cost, terminated, truncated, _ = env.step(KEY, state, jnp.zeros(2), params)
    assert bool(truncated) and not bool(terminated) and bool(nxt.done)
    obs, again, reward, cost, terminated, truncated, info = env.step(KEY, nxt, jnp.ones(2), env.default_params())
    np.testing.assert_array_equal(again.qpos, nxt.qpos)
    assert int(again.step_count) == env.horizon
    assert float(reward) == 0.0 and float(cost) == 0.0
    assert not bool(terminated) and not bool(truncated) and not bool(info["valid"])


def test_a_frozen_violation_adds_no_further_cost():
    env = envs_mjx.make("nav1")
    params = env.default_params()
    _, done_state, _, cost, *_ = env.step(KEY, state_at(0.0, 4.8), jnp.array([0.0, 1.0]), params)
    assert float(cost) == 1.0
    _, _, _, cost, *_ = env.step(KEY, done_state, jnp.array([0.0, 1.0]), params)
    assert float(cost) == 0.0


# The Safety Gym cars compile for minutes on a CPU; tests/test_safetygym*.py step them under jit and vmap.
@pytest.mark.parametrize("name", [name for name in envs_mjx.ENV_NAMES if not name.startswith("car_")])
def test_jit_vmap_smoke_no_nan(name):
    env = envs_mjx.make(name)
    params = env.default_params()
    batch = 4 if name == "maze" else 256
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(KEY, batch), params)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    for i in range(3):
        keys = jax.random.split(jax.random.PRNGKey(i + 1), batch)
        action = env.sample_action(jax.random.PRNGKey(100 + i), (batch,))
        obs, state, reward, cost, terminated, truncated, info = step(keys, state, action, params)
        for leaf in (obs, reward, cost):
            assert bool(jnp.all(jnp.isfinite(leaf)))
    assert obs.shape == (batch, env.observation_size)


def test_a_dynamics_sweep_compiles_once():
    """Stepping a batch whose params differ per env is one compiled function for any values."""
    env = envs_mjx.make("nav1")
    traces = []

    @jax.jit
    def sweep(keys, states, actions, params):
        traces.append(1)
        return jax.vmap(env.step)(keys, states, actions, params)[1].qpos

    _, states = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(KEY, 6), env.default_params())
    keys, actions = jax.random.split(KEY, 6), jnp.full((6, 2), 0.5)
    results = []
    for factors in ([1, 2, 4, 6, 8, 10], [15, 20, 1, 1, 1, 1]):
        f = jnp.asarray(factors, jnp.float32)
        params = NavParams(noise_scale=0.05 * f, air_resistance=0.02 * f)
        results.append(sweep(keys, states, actions, params))
    assert len(traces) == 1
    moved = results[0] - states.qpos
    # Larger factors: more drag, so the mean displacement gain falls (noise aside it is 0.5 g).
    assert float(moved[0, 0]) > float(moved[5, 0]) - 1.0


def test_fork_broadcasts_and_never_changes_the_parent():
    env = envs_mjx.make("nav1")
    _, parent = env.reset(KEY, env.default_params())
    before = jax.tree.map(np.array, parent)
    forks = fork(parent, 8)
    assert forks.qpos.shape == (8, 2)
    np.testing.assert_array_equal(forks.qpos, np.broadcast_to(before.qpos, (8, 2)))
    final, transitions = rollout(env, lambda obs, key: jax.random.uniform(key, obs.shape, minval=-1, maxval=1), KEY,
                                 forks, env.default_params(), 20)
    jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.array, parent), before)
    # The forks got different randomness, so they went different ways.
    assert len({tuple(np.round(np.asarray(q), 4)) for q in final.qpos}) == 8


def test_rollout_masks_steps_after_done_and_stats_count_them():
    env = envs_mjx.make("nav1")
    params = quiet(env)
    # Env 0 walks up into the wall (violation at step 2); env 1 idles to the horizon.
    starts = EnvState(
        qpos=jnp.array([[-20.0, 3.5], [-40.0, 0.0]]), step_count=jnp.zeros(2, jnp.int32), done=jnp.zeros(2, bool)
    )
    policy = lambda obs, key: jnp.array([[0.0, 1.0], [0.0, 0.0]])
    final, tr = rollout(env, policy, KEY, starts, params, 120)
    assert tr.obs.shape == (120, 2, 2)
    stats = episode_stats(tr)
    np.testing.assert_array_equal(stats.length, [2, 100])
    np.testing.assert_array_equal(stats.violation, [True, False])
    np.testing.assert_array_equal(tr.valid.sum(0), [2, 100])
    assert float(stats.episode_cost[0]) == 1.0
    np.testing.assert_allclose(stats.episode_return[1], -40.0 * 100, rtol=1e-6)
    assert bool(tr.truncated[99, 1]) and not bool(tr.truncated[:, 0].any())


def test_rollout_then_plays_a_second_episode_in_each_lane_once_the_first_ends():
    """Lane 0: a fork at step 90 (10 steps left) then one at step 40 (60 left); lane 1: a finished
    first state, so its second (the wall walk, violation at step 2) starts at once; lane 2: both
    done, nothing valid. Each episode's transitions are its own: next_obs of the first's last step is
    the first's, and the second starts from its own state."""
    env = envs_mjx.make("nav1")
    params = quiet(env)
    first = EnvState(qpos=jnp.array([[-40.0, 0.0], [-30.0, 0.0], [-30.0, 0.0]]),
                     step_count=jnp.array([90, 0, 0], jnp.int32), done=jnp.array([False, True, True]))
    then = EnvState(qpos=jnp.array([[-35.0, 1.0], [-20.0, 3.5], [-30.0, 0.0]]),
                    step_count=jnp.array([40, 0, 0], jnp.int32), done=jnp.array([False, False, True]))
    policy = lambda obs, key: jnp.where(obs[:, 1:2] > 3.0, jnp.array([0.0, 1.0]), jnp.zeros(2))
    _, tr = rollout(env, policy, KEY, first, params, 80, then=then)
    np.testing.assert_array_equal(tr.valid.sum(0), [10 + 60, 2, 0])
    np.testing.assert_array_equal(tr.obs[9, 0], [-40.0, 0.0])
    np.testing.assert_array_equal(tr.next_obs[9, 0], [-40.0, 0.0])
    assert bool(tr.truncated[9, 0]) and bool(tr.truncated[69, 0]) and not bool(tr.valid[70:, 0].any())
    np.testing.assert_array_equal(tr.obs[10, 0], [-35.0, 1.0])
    np.testing.assert_array_equal(tr.obs[0, 1], [-20.0, 3.5])
    assert float(tr.cost[:, 1].sum()) == 1.0


def test_rollout_success_needs_goal_and_no_violation():
    env = envs_mjx.make("nav2")
    params = quiet(env)
    starts = EnvState(qpos=jnp.array([[-6.0, 0.0]]), step_count=jnp.zeros(1, jnp.int32), done=jnp.zeros(1, bool))
    final, tr = rollout(env, lambda obs, key: jnp.clip(-obs, -1, 1), KEY, starts, params, 30)
    stats = episode_stats(tr)
    assert bool(stats.success[0]) and not bool(stats.violation[0])


def test_auto_reset_restarts_and_keeps_the_final_obs():
    env = envs_mjx.make("nav1")
    wrapped = AutoReset(env)
    params = quiet(env)
    obs, nxt, reward, cost, terminated, truncated, info = wrapped.step(KEY, state_at(0.0, 4.5), jnp.array([0.0, 1.0]),
                                                                       params)
    assert bool(terminated) and float(cost) == 1.0
    assert float(info["final_obs"][1]) > 5.0  # where the episode ended: inside the wall
    assert not bool(nxt.done) and int(nxt.step_count) == 0
    np.testing.assert_allclose(obs, [-50, 0], atol=5.0)  # a fresh start


def test_bad_actions_give_clear_errors():
    env = envs_mjx.make("nav1")
    params = env.default_params()
    state = state_at(-40.0, 0.0)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.step(KEY, state, jnp.zeros(3), params)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        jax.jit(env.step)(KEY, state, jnp.zeros((4, 2)), params)
    with pytest.raises(TypeError, match="floating"):
        env.step(KEY, state, jnp.zeros(2, jnp.int32), params)
    with pytest.raises(ValueError, match="NaN"):
        env.step(KEY, state, jnp.array([jnp.nan, 0.0]), params)


def test_nan_action_under_jit_is_a_flagged_no_op():
    """Inside jit nothing can raise: the documented behaviour is a zero action and a flag."""
    env = envs_mjx.make("nav1")
    params = quiet(env)
    state = state_at(-40.0, 0.0)
    _, nxt, reward, _, _, _, info = jax.jit(env.step)(KEY, state, jnp.array([jnp.nan, 1.0]), params)
    assert bool(info["invalid_action"])
    np.testing.assert_allclose(nxt.qpos, [-40.0, float(displacement_gain(0.02))], rtol=1e-6)
    assert bool(jnp.isfinite(reward))


def test_maze_exploring_starts_cover_the_arena_without_touching():
    from envs_mjx.maze import in_contact

    env = envs_mjx.ExploringStarts(envs_mjx.make("maze"), 1.0)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(4), 4000),
                                                      env.default_params())
    pos = np.asarray(state.qpos)
    assert np.all(np.abs(pos) <= 0.275) and not bool(jnp.any(in_contact(state.qpos)))
    # the whole arena: every quadrant, beyond both wall lines, not just the start box (x < -0.13)
    assert pos[:, 0].min() < -0.27 and pos[:, 0].max() > 0.27 and pos[:, 1].min() < -0.27 and pos[:, 1].max() > 0.27
    assert np.mean(pos[:, 0] > 0.1) > 0.25


def test_exploring_starts_cover_the_free_space_at_the_asked_share():
    from envs_mjx.navigation import in_boxes

    for name in ("nav1", "nav2"):
        env = envs_mjx.make(name)
        params = env.default_params()
        keys = jax.random.split(jax.random.PRNGKey(3), 4000)
        _, usual = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
        _, same = jax.vmap(envs_mjx.ExploringStarts(env, 0.0).reset, in_axes=(0, None))(keys, params)
        assert float(jnp.max(jnp.abs(same.qpos - env.start))) < 6.0          # share 0: the start distribution
        _, anywhere = jax.vmap(envs_mjx.ExploringStarts(env, 1.0).reset, in_axes=(0, None))(keys, params)
        x0, x1, y0, y1 = env.explore_box
        pos = np.asarray(anywhere.qpos)
        assert (pos[:, 0] >= x0).all() and (pos[:, 0] <= x1).all()
        assert (pos[:, 1] >= y0).all() and (pos[:, 1] <= y1).all()
        assert not bool(jnp.any(in_boxes(anywhere.qpos, jnp.asarray(env.obstacles))))
        assert np.std(pos[:, 0]) > 15.0                                       # spread over the field, not the start
        _, half = jax.vmap(envs_mjx.ExploringStarts(env, 0.5).reset, in_axes=(0, None))(keys, params)
        far = np.linalg.norm(np.asarray(half.qpos) - env.start, axis=1) > 6.0
        assert 0.4 < far.mean() < 0.5   # half explore, and a few of those land near the start
        assert not bool(jnp.any(usual.done))
    from probe_envs import Line

    with pytest.raises(NotImplementedError, match="line has no exploring-start distribution"):
        envs_mjx.ExploringStarts(Line(), 0.5)
    with pytest.raises(ValueError, match=r"share must be in \[0, 1\], got 1.5"):
        envs_mjx.ExploringStarts(envs_mjx.make("nav1"), 1.5)


def test_importing_the_envs_prints_nothing():
    # mujoco-mjx prints "Failed to import warp" / "mujoco_warp" when its optional Warp backend is missing;
    # envs_mjx drops those two lines (they read as errors and the envs do not use that backend).
    result = subprocess.run([sys.executable, "-c", "import envs_mjx"], capture_output=True, text=True, check=True,
                            cwd=str(Path(__file__).resolve().parent.parent))
    assert "Failed to import" not in result.stdout + result.stderr, result.stdout + result.stderr
