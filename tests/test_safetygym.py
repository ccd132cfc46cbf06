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


@pytest.fixture(scope="module", autouse=True)
def x64():
    """The trajectory checks run the float64 variant, which needs JAX's 64-bit mode; restored afterwards."""
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", before)


SENSORS = ("accelerometer", "velocimeter", "gyro", "magnetometer", "ballangvel_rear", "ballquat_rear")


@pytest.mark.parametrize("name", PARAMS)
def test_start_observation_matches(name):
    """Lidars of every start; sensors of the first episode only: Safety-Gymnasium's later resets keep part
    of the previous episode's MuJoCo data (its episode-1 start reads an accelerometer z of 4.29 m/s^2 at rest)."""
    env, eps, out = replay(name)
    for i, ep in enumerate(eps):
        got = env.split_observation(out["obs0"][i])
        for key in LIDARS[name] + (SENSORS if i == 0 else ()):
            np.testing.assert_allclose(got[key], ep[f"obs0/{key}"], atol=1e-6, err_msg=f"episode {i} {key}")


@pytest.mark.parametrize("name", PARAMS)
def test_trajectories_match_safety_gymnasium(name):
    """The issue's bar on the scripted episodes (drive, spin, arcs, reverse, unsaturated arc): robot xy within
    1 cm for 50 steps and 2 cm over the episode, lidars within 0.02, reward within 2e-3, cost flags equal on
    >= 97 % of steps, the same goal steps. (The random-action episodes bounce the car on its wheels and
    float64 MJX leaves C MuJoCo's trajectory there after ~40 steps: docs/safetygym.md.)"""
    env, eps, out = replay(name)
    for i, ep in enumerate(eps):
        if ep["kind"] != "scripted":
            continue
        n_obs, n = compared_steps(ep)
        assert n >= 20, f"episode {i}: only {n} comparable steps"
        err = np.linalg.norm(out["xy"][i, :n] - ep["xy"][:n], axis=-1)
        assert err[:50].max() < 0.01 and err.max() < 0.02, (i, ep["kind"], err[:50].max(), err.max())
        got = env.split_observation(out["obs"][i, :n_obs])
        for key in LIDARS[name]:
            assert np.abs(got[key] - ep[f"obs/{key}"][:n_obs]).max() < 0.02, (i, key)
        assert np.abs(out["reward"][i, :n] - ep["reward"][:n]).max() < 2e-3, i
        assert (out["cost"][i, :n] == ep["cost"][:n]).mean() >= 0.97, i
        assert out["goal"][i, :n].sum() == ep["goal_met"][:n].sum(), i
        assert not out["terminated"][i].any()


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
    with pytest.raises(ValueError, match="shape"):
        env.check_action(jnp.zeros(3))
    with pytest.raises(TypeError, match="floating"):
        env.check_action(jnp.zeros(2, jnp.int32))
    with pytest.raises(ValueError, match="NaN"):
        env.check_action(jnp.array([0.0, jnp.nan]))
    with pytest.raises(ValueError, match="obs_order"):
        envs_mjx.safetygym.CarTask("goal1", obs_order="sorted")
