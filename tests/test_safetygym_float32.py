"""The registered (float32) car envs against Safety-Gymnasium statistically: float32 MJX drifts from the
float64 reference trajectory within a second (docs/safetygym.md), so these compare motion statistics over
the 48 recorded held-random action streams and layouts. Slow on a CPU (48 x 250 MJX steps per task)."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx

DATA = pathlib.Path(__file__).parent / "data"
TASKS = {"car_goal1": "goal1", "car_button1": "button1"}
DT = 0.04


def yaw_of(qpos):
    return 2 * np.arctan2(qpos[..., 6], qpos[..., 3])


def motion_stats(xy, yaw, cost):
    """Mean speed (m/s), mean |yaw rate| (rad/s), cost rate, over streams (S, T)."""
    speed = np.linalg.norm(np.diff(xy, axis=1), axis=-1) / DT
    dyaw = np.angle(np.exp(1j * np.diff(yaw, axis=1))) / DT
    return {"speed": speed.mean(), "yaw_rate": np.abs(dyaw).mean(), "cost_rate": cost.mean()}


def replay_streams(name):
    env = envs_mjx.make(name)
    params = env.default_params()
    ref = np.load(DATA / f"safetygym_{TASKS[name]}_streams.npz")
    keys = [k[len("layout/"):] for k in ref.files if k.startswith("layout/")]
    starts = [env.reset_to_layout(jax.random.PRNGKey(0), params, {k: ref[f"layout/{k}"][s] for k in keys})[1]
              for s in range(len(ref["xy"]))]
    state0 = jax.tree.map(lambda *x: jnp.stack(x), *starts)

    def one(state, acts):
        def body(s, a):
            _, s, _, cost, *_ = env.step(jax.random.PRNGKey(1), s, a, params)
            return s, (s.qpos, cost)

        return jax.lax.scan(body, state, acts)[1]

    qpos, cost = jax.jit(jax.vmap(one))(state0, jnp.asarray(ref["actions"], jnp.float32))
    qpos = np.asarray(qpos)
    mine = motion_stats(qpos[..., :2], yaw_of(qpos), np.asarray(cost))
    theirs = motion_stats(ref["xy"], ref["yaw"], ref["cost"])
    return mine, theirs


@pytest.mark.slow
@pytest.mark.parametrize("name", list(TASKS))
def test_float32_motion_statistics_match_safety_gymnasium(name):
    """Mean speed and yaw rate within 3 % of the reference over 48 streams x 250 steps."""
    mine, theirs = replay_streams(name)
    print(name, {k: (round(float(mine[k]), 4), round(float(theirs[k]), 4)) for k in mine})
    for key in ("speed", "yaw_rate"):
        assert abs(mine[key] / theirs[key] - 1) < 0.03, (key, mine[key], theirs[key])
