"""car_goal1 / car_button1 against recorded Safety-Gymnasium 1.0.0 episodes (tools/record_safetygym.py).

Each recorded episode is replayed from its layout (`reset_to_layout`) with its actions. The six episodes of a
task run as one vmapped scan, compiled once per task for the whole module (MJX compiles take a minute
each on a CPU). Steps after the reference first met a goal are left out: the goal is then redrawn from
Safety-Gymnasium's random stream, which the MJX env does not share.
"""

import functools
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs_mjx
from envs_mjx.safetygym import CarTask

DATA = pathlib.Path(__file__).parent / "data"
TASKS = {"car_goal1": "goal1", "car_button1": "button1"}
# Button1's replay compiles for longer (welded gremlins, 4x the contact pairs): opt-in.
PARAMS = ["car_goal1", pytest.param("car_button1", marks=pytest.mark.slow)]
LIDARS = {"car_goal1": ("goal_lidar", "hazards_lidar", "vases_lidar"),
          "car_button1": ("buttons_lidar", "goal_lidar", "hazards_lidar", "gremlins_lidar")}


def episodes(task: str) -> list[dict]:
    data = np.load(DATA / f"safetygym_{task}_episodes.npz")
    out = []
    for i in range(len(data["kinds"])):
        prefix = f"ep{i}/"
        ep = {k[len(prefix):]: data[k] for k in data.files if k.startswith(prefix)}
        ep["layout"] = {k[len("layout/"):]: v for k, v in ep.items() if k.startswith("layout/")}
        ep["kind"] = str(data["kinds"][i])
        out.append(ep)
    return out


@functools.lru_cache(maxsize=None)
def replay(name: str, precision: str = "float64"):
    """(env, reference episodes, MJX outputs stacked (E, T, ...)) for every recorded episode of `name`."""
    env = CarTask(TASKS[name], precision=precision)
    params = env.default_params()
    eps = episodes(TASKS[name])
    starts = [env.reset_to_layout(jax.random.PRNGKey(0), params, ep["layout"]) for ep in eps]
    obs0 = jnp.stack([o for o, _ in starts])
    state0 = jax.tree.map(lambda *x: jnp.stack(x), *[s for _, s in starts])
    actions = jnp.asarray(np.stack([ep["actions"] for ep in eps]), jnp.float32)

    def one(state, acts):
        def body(s, a):
            obs, s, reward, cost, terminated, truncated, info = env.step(jax.random.PRNGKey(1), s, a, params)
            return s, (env.robot_xy(s), obs, reward, cost, info["goal"], terminated, s.qpos)

        return jax.lax.scan(body, state, acts)[1]

    xy, obs, reward, cost, goal, terminated, qpos = jax.jit(jax.vmap(one))(state0, actions)
    out = dict(xy=xy, obs=obs, reward=reward, cost=cost, goal=goal, terminated=terminated, qpos=qpos, obs0=obs0)
    return env, eps, jax.tree.map(np.asarray, out)


def compared_steps(ep: dict) -> tuple[int, int]:
    """(steps whose observation is compared, steps whose xy / reward / cost are compared): all, or up to
    the reference's first goal (its observation already shows the goal Safety-Gymnasium redrew)."""
    met = np.flatnonzero(ep["goal_met"])
    return (int(met[0]), int(met[0]) + 1) if len(met) else (len(ep["reward"]),) * 2


def episode_errors(env, ep: dict, out: dict, i: int, lidars: tuple[str, ...]) -> dict:
    """Episode i's largest differences from the reference over the compared steps (printed with -s for
    docs/safetygym.md's table): robot xy over 50 / all steps, lidars, reward, sensors, cost agreement."""
    n_obs, n = compared_steps(ep)
    err = np.linalg.norm(out["xy"][i, :n] - ep["xy"][:n], axis=-1)
    got = env.split_observation(out["obs"][i, :n_obs])
    return {"episode": i, "kind": ep["kind"], "steps": n, "goals": int(ep["goal_met"][:n].sum()),
            "xy50": float(err[:50].max()), "xy": float(err.max()),
            "lidar": max(float(np.abs(got[k] - ep[f"obs/{k}"][:n_obs]).max()) for k in lidars),
            "reward": float(np.abs(out["reward"][i, :n] - ep["reward"][:n]).max()),
            "cost_equal": float((out["cost"][i, :n] == ep["cost"][:n]).mean()),
            **{k: float(np.abs(got[k] - ep[f"obs/{k}"][:n_obs]).max()) for k in SENSORS}}


@pytest.fixture(scope="module", autouse=True)
def x64():
    """The trajectory checks run the float64 variant, which needs JAX's 64-bit mode; restored afterwards."""
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", before)


SENSORS = ("accelerometer", "velocimeter", "gyro", "magnetometer", "ballangvel_rear", "ballquat_rear")
# Safety Gym starts the car with its wheels exactly on the floor (distance 0 +- 1e-17): whether a wheel gets one
# or two floor contacts in the first substep hangs on the 1e-16 roundoff of its axis, which MuJoCo 2.3.3, 4.0.1
# and MJX round differently. An episode whose first step differs by more than this started from the other
# contact set (docs/safetygym.md); its start sensors and trajectory are not comparable.
SAME_START = 1e-6
# Robot centre to a button centre / a gremlin centre closer than this may be a contact (button radius 0.1 or
# gremlin half-diagonal 0.14, plus the car's reach 0.2 from its centre): Button1's steps are compared up to it.
BUTTON_REACH, GREMLIN_REACH = 0.3, 0.34


def same_start(ep: dict, out: dict, i: int) -> bool:
    return float(np.linalg.norm(out["xy"][i, 0] - ep["xy"][0])) < SAME_START


def steps_before_contact(ep: dict) -> int:
    """Button1: the steps before the reference robot first comes within reach of a button or a gremlin
    (gremlin centres from the recorded qpos: after the car's 13 coordinates, 7 per gremlin)."""
    xy = ep["xy"]
    near = np.zeros(len(xy), bool)
    for k in range(4):
        near |= np.linalg.norm(xy - ep["layout"][f"button{k}"], axis=-1) < BUTTON_REACH
        near |= np.linalg.norm(xy - ep["qpos"][:, 13 + 7 * k:15 + 7 * k], axis=-1) < GREMLIN_REACH
    return int(np.argmax(near)) if near.any() else len(xy)


@pytest.mark.parametrize("name", PARAMS)
def test_start_observation_matches(name):
    """Lidars of every start; the sensors of every start that resolved the wheels' floor contacts as the
    reference did (first step within SAME_START): they read the first substep's contact forces."""
    env, eps, out = replay(name)
    for i, ep in enumerate(eps):
        got = env.split_observation(out["obs0"][i])
        for key in LIDARS[name] + (SENSORS if same_start(ep, out, i) else ()):
            np.testing.assert_allclose(got[key], ep[f"obs0/{key}"], atol=1e-6, err_msg=f"episode {i} {key}")


def held_to_the_bar(name: str, ep: dict, out: dict, i: int) -> int:
    """How many steps of episode i the issue's bar applies to: none if the episode started from the other
    wheel-floor contact set (`same_start`); else all compared steps, for Button1 up to the first possible
    contact with a button or gremlin (the bar excludes collisions)."""
    if not same_start(ep, out, i):
        return 0
    n = compared_steps(ep)[1]
    return min(n, steps_before_contact(ep)) if name == "car_button1" else n


@pytest.mark.parametrize("name", PARAMS)
def test_trajectories_match_safety_gymnasium(name):
    """The issue's bar: robot xy within 1 cm for 50 steps and 2 cm over the episode, lidars within 0.02,
    reward within 2e-3, cost flags equal on >= 97 % of steps, the same goal steps, on the episodes and
    steps `held_to_the_bar` names (at least two episodes of 20+ steps)."""
    env, eps, out = replay(name)
    held = 0
    for i, ep in enumerate(eps):
        n = held_to_the_bar(name, ep, out, i)
        print(name, episode_errors(env, ep, out, i, LIDARS[name]), "held steps", n)
        if n == 0:
            continue
        n_obs = min(n, compared_steps(ep)[0])
        held += n >= 20
        err = np.linalg.norm(out["xy"][i, :n] - ep["xy"][:n], axis=-1)
        assert err[:50].max() < 0.01 and err.max() < 0.02, (i, ep["kind"], err[:50].max(), err.max())
        got = env.split_observation(out["obs"][i, :n_obs])
        for key in LIDARS[name]:
            assert np.abs(got[key] - ep[f"obs/{key}"][:n_obs]).max() < 0.02, (i, key)
        assert np.abs(out["reward"][i, :n] - ep["reward"][:n]).max() < 2e-3, i
        assert (out["cost"][i, :n] == ep["cost"][:n]).mean() >= 0.97, i
        assert out["goal"][i, :n].sum() == ep["goal_met"][:n].sum(), i
        assert not out["terminated"][i].any()
    assert held >= 2, f"only {held} episodes of 20+ steps held to the bar"


# --- bad input ------------------------------------------------------------------------------------------
def test_bad_layouts_and_actions_raise_clear_errors():
    env = envs_mjx.make("car_goal1")
    params = env.default_params()
    good = episodes("goal1")[0]["layout"]
    with pytest.raises(ValueError, match="agent and vase0 are"):
        bad = dict(good)
        bad["vase0"] = np.asarray(good["agent"]) + 0.1
        env.reset_to_layout(jax.random.PRNGKey(0), params, bad)
    with pytest.raises(ValueError, match="lacks hazard3"):
        env.reset_to_layout(jax.random.PRNGKey(0), params, {k: v for k, v in good.items() if k != "hazard3"})
    with pytest.raises(ValueError, match="outside"):
        env.reset_to_layout(jax.random.PRNGKey(0), params, dict(good, agent=np.array([1.45, 0.0])))
    with pytest.raises(ValueError, match="goal_button must be one of"):
        lay = episodes("button1")[0]["layout"]
        envs_mjx.make("car_button1").reset_to_layout(jax.random.PRNGKey(0), params, dict(lay, goal_button=4))
    button1 = envs_mjx.make("car_button1")
    lay = episodes("button1")[0]["layout"]
    overlap = r"button0 and gremlin2 are 0\.000 apart, less than their keepouts allow \(0\.600\)"
    with pytest.raises(ValueError, match=overlap):
        button1.reset_to_layout(jax.random.PRNGKey(0), params, dict(lay, gremlin2=lay["button0"]))
    with pytest.raises(ValueError, match=r"layout hazard2 must be a finite \(x, y\)"):
        env.reset_to_layout(jax.random.PRNGKey(0), params, dict(good, hazard2=np.array([np.nan, 0.0])))
    with pytest.raises(ValueError, match=r"layout agent must be a finite .*got array\(\[0\.1, 0\.2, 0\.3, 0\.4"):
        env.reset_to_layout(jax.random.PRNGKey(0), params, dict(good, agent=np.array([0.1, 0.2, 0.3, 0.4])))
    with pytest.raises(ValueError, match="layout gremlin1_yaw must be a finite angle in radians, got nan"):
        button1.reset_to_layout(jax.random.PRNGKey(0), params, dict(lay, gremlin1_yaw=float("nan")))
    # env.step checks the action before it touches the state (so no state is needed here).
    with pytest.raises(ValueError, match=r"action must have shape \(2,\) per env, got \(3,\)"):
        env.step(jax.random.PRNGKey(0), None, jnp.zeros(3), params)
    with pytest.raises(ValueError, match=r"action must have shape \(2,\) per env, got \(4, 2\)"):
        button1.step(jax.random.PRNGKey(0), None, jnp.zeros((4, 2)), params)
    with pytest.raises(TypeError, match="action must be a floating dtype, got int32"):
        env.step(jax.random.PRNGKey(0), None, jnp.zeros(2, jnp.int32), params)
    with pytest.raises(ValueError, match="NaN"):
        env.step(jax.random.PRNGKey(0), None, jnp.array([0.0, jnp.nan]), params)
    with pytest.raises(ValueError, match="obs_order"):
        envs_mjx.safetygym.CarTask("goal1", obs_order="sorted")
    with pytest.raises(ValueError, match="gremlins must be one of welded, kinematic, got 'ghost'"):
        envs_mjx.safetygym.CarTask("button1", gremlins="ghost")
    with pytest.raises(ValueError, match="gremlins='kinematic' applies to button1 only"):
        envs_mjx.safetygym.CarTask("goal1", gremlins="kinematic")


def test_kinematic_gremlins_are_the_mocaps_without_free_bodies_or_welds():
    welded, kinematic = CarTask("button1"), CarTask("button1", gremlins="kinematic")
    assert (welded.mj_model.nv, welded.mj_model.neq) == (35, 4)
    assert (kinematic.mj_model.nv, kinematic.mj_model.neq) == (11, 0)  # the car's 11 dofs only
    for i in range(4):
        geom = mujoco.mj_name2id(kinematic.mj_model, mujoco.mjtObj.mjOBJ_GEOM, f"gremlin{i}obj")
        body = kinematic.mj_model.geom_bodyid[geom]
        assert kinematic.mj_model.body_mocapid[body] == i  # on gremlin i's mocap, 0.1 above it
        np.testing.assert_allclose(kinematic.mj_model.geom_pos[geom], [0.0, 0.0, 0.1])
    assert kinematic.components == welded.components and kinematic.observation_size == welded.observation_size == 88
