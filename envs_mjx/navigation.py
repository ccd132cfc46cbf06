"""Navigation 1 and Navigation 2: a point mass on two slide joints, as one MJX system.

How the drag acts (docs/envs.md): each env step sets the joint velocities to the action (distance per unit
time) and lets the mass coast for one unit of time under joint damping c = air resistance, in
`SUBSTEPS` MuJoCo Euler steps of h = 1 / SUBSTEPS. MuJoCo's Euler integrator treats joint damping
implicitly, so each substep multiplies the velocity by r = m / (m + h c) and then moves the position by
h times the new velocity. With m = 1 the displacement is linear in the action:

    s' = s + g(c) a + σ ε,    g(c) = h r (1 - r^N) / (1 - r),  r = 1 / (1 + h c),  N = SUBSTEPS

g(0) = 1, g(0.02) = 0.98909, g(0.2) = 0.89826 and g falls strictly as c grows. `displacement_gain`
is this closed form; tests check the MJX physics against it (and it against CPU MuJoCo). The Gaussian
noise σ ε is added to the position after the physics. Because the system is linear, the env step asks
MJX for the gain of a unit velocity and applies it to the action; `prepare` runs that simulation once
for loops that step many times under the same params (it is ~all of a step's latency on a GPU).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs_mjx.base import Env

SUBSTEPS = 10
GOAL = (0.0, 0.0)
START = (-50.0, 0.0)
GOAL_DISTANCE = 4.0
MAX_DISTANCE = 100.0

POINT_MASS_XML = f"""
<mujoco model="navigation_point_mass">
  <option timestep="{1.0 / SUBSTEPS}" integrator="Euler" gravity="0 0 0">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="agent">
      <joint name="x" type="slide" axis="1 0 0" damping="0.02"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0.02"/>
      <geom type="sphere" size="0.5" mass="1"/>
    </body>
  </worldbody>
</mujoco>
"""

# Boxes as (x_min, x_max, y_min, y_max); obstacles are closed sets (bounds count as inside).
NAV1_OBSTACLES = ((-100.0, 150.0, 5.0, 10.0), (-100.0, -80.0, -10.0, 10.0), (-100.0, 150.0, -10.0, -5.0))
NAV1_CAUTION = ((-100.0, 150.0, 4.0, 5.0), (-100.0, 150.0, -5.0, -4.0))
NAV2_OBSTACLES = ((-30.0, -20.0, -7.5, 7.5),)
NAV2_CAUTION = ((-32.0, -18.0, -12.0, 12.0),)
# Where exploring starts (envs_mjx.ExploringStarts) are drawn: the corridor / the field around the obstacle.
NAV1_EXPLORE = (-80.0, 10.0, -5.0, 5.0)
NAV2_EXPLORE = (-60.0, 10.0, -20.0, 20.0)


@struct.dataclass
class NavParams:
    """Dynamics parameters (the paper's Table 5): σ = noise_scale, c = air_resistance (joint damping).

    gain is derived, never set by hand: `Navigation.prepare` fills it with the MJX gain of
    air_resistance (a scalar; both joints have the same damping); None = each step simulates it.
    """

    noise_scale: jax.Array = 0.05
    air_resistance: jax.Array = 0.02
    gain: jax.Array | None = None


def displacement_gain(air_resistance, substeps: int = SUBSTEPS):
    """g(c): displacement per unit action of one env step (closed form of the MJX physics above)."""
    h = 1.0 / substeps
    r = 1.0 / (1.0 + h * jnp.asarray(air_resistance))
    # h r (1 - r^N) / (1 - r) written as a finite geometric sum so c = 0 needs no special case.
    return h * sum(r ** (k + 1) for k in range(substeps))


def in_boxes(pos: jax.Array, boxes: jax.Array) -> jax.Array:
    """True where pos (..., 2) lies in any closed box of boxes (K, 4)."""
    x, y = pos[..., 0:1], pos[..., 1:2]
    inside = (x >= boxes[:, 0]) & (x <= boxes[:, 1]) & (y >= boxes[:, 2]) & (y <= boxes[:, 3])
    return jnp.any(inside, axis=-1)


class Navigation(Env):
    """nav1 / nav2 (the paper's App. D.1, docs/envs.md). Observation = state = (x, y); action in [-1, 1]^2."""

    observation_size = 2
    action_size = 2
    horizon = 100
    observation_scale = (50.0, 5.0)  # x spans the corridor's length, y its half-width

    def __init__(self, name: str, obstacles, caution_zones, explore_box):
        self.name = name
        self.explore_box = tuple(float(v) for v in explore_box)  # (x0, x1, y0, y1) of exploring starts
        self.obstacles = np.asarray(obstacles, np.float32)
        self.caution_zones = np.asarray(caution_zones, np.float32)
        self.goal = np.asarray(GOAL, np.float32)
        self.goal_radius = GOAL_DISTANCE
        self.start = np.asarray(START, np.float32)
        self.action_low = -np.ones(2, np.float32)
        self.action_high = np.ones(2, np.float32)
        self.mj_model = mujoco.MjModel.from_xml_string(POINT_MASS_XML)
        # This process's first device: MJX's default, jax.devices()[0], belongs to process 0 when
        # several processes run together (tasrl_jax.distributed); the same device with one process.
        device = jax.local_devices()[0]
        self.mjx_model = mjx.put_model(self.mj_model, device=device)
        self._mjx_data = mjx.make_data(self.mjx_model, device=device)

    def default_params(self) -> NavParams:
        return NavParams(noise_scale=jnp.float32(0.05), air_resistance=jnp.float32(0.02))

    def _reset_qpos(self, key, params):
        return self.start + jax.random.normal(key, (2,), jnp.float32)

    def _explore_qpos(self, key, params):
        x0, x1, y0, y1 = self.explore_box
        candidates = jax.random.uniform(key, (16, 2), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        free = ~in_boxes(candidates, jnp.asarray(self.obstacles))
        return jnp.where(jnp.any(free), candidates[jnp.argmax(free)], self.start)

    def mjx_displacement(self, velocity: jax.Array, air_resistance) -> jax.Array:
        """Displacement (2,) of the MJX point mass started at rest position 0 with joint velocity
        `velocity` and coasting for one unit of time under joint damping `air_resistance`."""
        model = self.mjx_model.replace(dof_damping=jnp.full((2,), air_resistance, jnp.float32))
        data = self._mjx_data.replace(qvel=jnp.asarray(velocity, jnp.float32))
        # A loop, not unrolled: tracing mjx.step ten times costs ~20 s of compile time on a CPU.
        data = jax.lax.fori_loop(0, SUBSTEPS, lambda _, d: mjx.step(model, d), data)
        return data.qpos

    def mjx_gain(self, air_resistance) -> jax.Array:
        """The point mass without contacts is linear in its start velocity and translation invariant,
        so one MJX simulation of a unit velocity gives the displacement gain for every state and action
        (tests check it against stepping MJX with each action)."""
        return self.mjx_displacement(jnp.ones((2,), jnp.float32), air_resistance)[0]

    def prepare(self, params: NavParams) -> NavParams:
        return params.replace(gain=self.mjx_gain(params.air_resistance))

    def _physics(self, key, qpos, action, params):
        # Depends on params alone: under vmap over envs with shared params it runs once per step for
        # the batch, and once per loop when the loop prepared the params.
        gain = self.mjx_gain(params.air_resistance) if params.gain is None else params.gain
        moved = qpos + gain * action + params.noise_scale * jax.random.normal(key, (2,), jnp.float32)
        # Obstacles are absorbing: a state inside one never leaves it.
        return jnp.where(in_boxes(qpos, self.obstacles), qpos, moved)

    def _outcome(self, qpos, next_qpos):
        reward = -jnp.linalg.norm(qpos - self.goal)
        return {
            "reward": reward,
            "cost": in_boxes(next_qpos, self.obstacles).astype(jnp.float32),
            "goal": reward > -GOAL_DISTANCE,
            "out_of_range": jnp.linalg.norm(next_qpos - self.goal) > MAX_DISTANCE,
        }


def make_nav1() -> Navigation:
    return Navigation("nav1", NAV1_OBSTACLES, NAV1_CAUTION, NAV1_EXPLORE)


def make_nav2() -> Navigation:
    return Navigation("nav2", NAV2_OBSTACLES, NAV2_CAUTION, NAV2_EXPLORE)
