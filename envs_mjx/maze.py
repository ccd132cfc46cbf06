"""The Recovery RL maze: a point robot (the "tool") pushed by two motors through a walled 2-D maze.

The original (Recovery RL `env/maze.py` + `env/assets/simple_maze.xml`, reproduced on CPU MuJoCo in
`envs_mjx.maze_reference`) is a cylinder (radius 0.025, half-height 0.025, 0.0982 kg) on two slide
joints x, y (damping 0.01) driven by two motors of gear 0.05, in a 0.6 x 0.6 arena bounded by four planes
at x, y = +-0.3, with four thin inner walls (boxes, half sizes 0.005 x 0.2 x 0.02) at
x = -0.1 (centres y = 0.42, -0.33) and x = +0.1 (centres y = 0.48, -0.17). That leaves one gap per inner
wall line: y in (-0.13, 0.22) at x = -0.1 and y in (0.03, 0.28) at x = +0.1.

One env step: velocities zero, control = clipped action in [-0.1, 0.1]^2, 1 s of physics, velocities
zero again; no physics at all from a state that already touches a wall. Cost 1 iff the tool touches a
wall after the step; reward -d with d = sqrt(mean((q - goal)^2)); goal reached when d < 0.03. The base
class ends the episode on cost, goal or horizon (100).

The MJX model (`MJX_XML`) differs from the original only where MJX forces it or where it cannot matter:

* The tool is two coincident spheres of the cylinder's radius centred at the cylinder's centre
  (z = 0.025), carrying the cylinder's mass. MJX has no cylinder-box collision. The tool only slides in
  the plane and every wall spans z in [0, 0.04] around the tool's centre height, so the closest wall
  point is always at that height: a sphere's equator is exactly the cylinder's side, and sphere-box /
  sphere-plane distances equal the cylinder's. Why two: MuJoCo gives a cylinder side pressed on a flat
  wall face *two* contacts (its top and bottom rims, same distance and normal); with slide joints their
  constraint rows are identical, so two coincident spheres reproduce them exactly, where one sphere
  gives one contact of half the stiffness-to-regularisation weight. This matters in the soft-contact
  transient and in the creep of a tool pressed against a wall while sliding along it: on a wall-rich
  sample one sphere agreed on 97.4 % of cost flags (p99 position error 3.7e-4), two on 98.6 % (p99
  3.8e-5). At a wall's vertical end edge the cylinder has one contact and the two spheres two; that is
  the remaining geometric difference (docs/maze.md).
* No floor and no gravity: the tool has no z joint, so neither can act on it (with the original's floor
  the cylinder has 3 resting contacts that never push it; the reference keeps them). Only tool-wall
  contacts exist (walls contype 0, tool contype 1), so no contact filtering is needed.
* Joint limits off: the +-0.3 joint range lies behind the outer walls, which stop the tool's centre at
  +-0.275, so the limit rows could never act; leaving them out shrinks the constraint problem.
* MJX backend solver: Newton, 3 iterations, 3 line-search iterations (the reference: up to 100 / 50 until
  converged). On a calibration sample this gives the same result as MJX's 100 / 50 caps to all printed
  digits (docs/maze.md) at about 1/5 of the cost: under vmap a while loop runs until the slowest env
  converges. 2 iterations is ~1.8x cheaper again but not converged (98.4 % vs 98.6 % flag agreement).

Everything else is the original: Euler (damping integrated implicitly, as in MuJoCo's Euler), timestep
0.002 s, SUBSTEPS = 500, friction 1 on tool-wall contacts (the tool's condim 3 wins over the walls'
condim 1, pyramidal cone), default solref / solimp. Fewer, longer substeps were measured and do not meet
the equivalence criterion (positions within 1e-3 and equal cost flags on >= 99 % of transitions): already at
100 substeps 2.4 % of transitions end more than 1e-3 away and flags agree on 95.2 % (docs/maze.md),
because the impact transient and the creep of a tool pressed against a wall while sliding along it
depend on the timestep. `make_maze(substeps=...)` builds such a variant for speed studies only.

Two backends step this model. "fused" (default) is `envs_mjx.maze_solver`: the same MuJoCo equations
written out for the two dofs, 9-26x faster than MJX on a CPU (bench/RESULTS.md), equal to MJX's
`mjx.forward` to float32 rounding, with the walls exact in float32 and a compensated position. "mjx" runs `mjx.step`.

Measured against the cylinder reference with exact contact detection (tests/test_maze.py,
docs/maze.md): final position within 1e-3 and the same cost flag on 99.6 % of 12 288 fresh wall-rich
transitions (100 % of the CI sample, 99.6 % of the 2048-pair test sample), the criterion's >= 99 %.

The wall contact for the cost and for "already in contact" is computed geometrically: the distance from
the tool centre to each wall box in the plane minus the radius, <= 0 means touching. For sphere-box and
sphere-plane this is exactly MuJoCo's contact distance; tests check it against MuJoCo's contacts for the
cylinder reference and against MJX's collision for the sphere.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs_mjx import maze_solver
from envs_mjx.base import Env

# --- geometry (plane coordinates; exposed for renderers and for the contact test) ---------------------
ARENA_HALF = 0.3
TOOL_RADIUS = 0.025
TOOL_HALF_HEIGHT = 0.025
TOOL_MASS = float(np.pi * TOOL_RADIUS**2 * 2 * TOOL_HALF_HEIGHT * 1000.0)  # cylinder, density 1000
WALL_HALF_THICKNESS = 0.005
WALL_HALF_LENGTH = 0.2
WALL_HALF_HEIGHT = 0.02
# Inner wall centres (x, y): the Recovery RL reset moves them to these positions (w1 = -0.08, w2 = 0.08).
INNER_WALL_CENTRES = np.array([[-0.1, 0.42], [0.1, 0.48], [-0.1, -0.33], [0.1, -0.17]])
# Boxes as (x_min, x_max, y_min, y_max), exact in float64 (the physics keeps them exact in float32 as
# hi + lo pairs, maze_solver.split) and rounded to float32 for the cost test and for drawing.
INNER_WALLS_64 = np.stack(
    [
        INNER_WALL_CENTRES[:, 0] - WALL_HALF_THICKNESS,
        INNER_WALL_CENTRES[:, 0] + WALL_HALF_THICKNESS,
        INNER_WALL_CENTRES[:, 1] - WALL_HALF_LENGTH,
        INNER_WALL_CENTRES[:, 1] + WALL_HALF_LENGTH,
    ],
    axis=1,
)
INNER_WALLS = INNER_WALLS_64.astype(np.float32)
# The outer walls are half-spaces (planes) in the physics; for drawing and for the distance test they are
# boxes of thickness OUTER_THICKNESS just outside the arena. For any tool centre inside the arena the
# distance to such a box equals the distance to its plane.
OUTER_THICKNESS = 0.02
_A, _T = ARENA_HALF, ARENA_HALF + OUTER_THICKNESS
OUTER_WALLS_64 = np.array([[-_T, -_A, -_T, _T], [_A, _T, -_T, _T], [-_T, _T, -_T, -_A], [-_T, _T, _A, _T]])
OUTER_WALLS = OUTER_WALLS_64.astype(np.float32)
WALLS_64 = np.concatenate([OUTER_WALLS_64, INNER_WALLS_64])
WALLS = WALLS_64.astype(np.float32)
# Gaps left by the inner walls (y ranges at x = -0.1 and x = +0.1).
GAPS = np.array([[-0.1, INNER_WALLS[2, 3], INNER_WALLS[0, 2]], [0.1, INNER_WALLS[3, 3], INNER_WALLS[1, 2]]],
                np.float32)  # rows (x, y_low, y_high): (-0.1, -0.13, 0.22), (0.1, 0.03, 0.28)

GOAL = np.array([0.25, 0.0], np.float32)
GOAL_THRESHOLD = 0.03
MAX_DISTANCE = 5.0
MAX_ACTION = 0.1
# Start box (the original's "hard" reset): (x_min, x_max, y_min, y_max).
START_BOX = np.array([-0.22, -0.13, -0.22, 0.22], np.float32)
START_CANDIDATES = 8  # candidates drawn per reset; the first one not touching a wall is taken
SAFE_START = np.array([-0.175, 0.0], np.float32)  # used only if all candidates touch a wall
# Exploring starts: the box the tool centre can reach (the outer walls stop it at +-0.275); about 10 % of
# it touches an inner wall, so all 8 candidates touch with probability ~1e-8.
EXPLORE_BOX = np.array([-0.275, 0.275, -0.275, 0.275], np.float32)

# --- physics options ----------------------------------------------------------------------------------
TIMESTEP = 0.002
SUBSTEPS = 500
SOLVER_ITERATIONS = 3
LS_ITERATIONS = 3
DAMPING = 0.01
GEAR = 0.05
TOOL_SPHERES = 2


def mjx_xml(substeps: int = SUBSTEPS, iterations: int = SOLVER_ITERATIONS,
            ls_iterations: int = LS_ITERATIONS, tool_spheres: int = TOOL_SPHERES) -> str:
    """The MJX maze model (see module docstring); one env step is `substeps` steps of 1 / substeps s.

    tool_spheres: coincident spheres making up the tool (2 reproduces the cylinder's two contacts on a
    flat wall; 1 is a plain sphere, kept for comparison).
    """
    tool = "\n".join(
        f'      <geom name="tool{i}" type="sphere" size="{TOOL_RADIUS}" pos="0 0 {TOOL_HALF_HEIGHT}" '
        f'mass="{TOOL_MASS if i == 0 else 0.0!r}" contype="1" conaffinity="0" condim="3"/>'
        for i in range(tool_spheres)
    )
    inner = "\n".join(
        f'    <geom name="wall{i}" type="box" pos="{x} {y} {WALL_HALF_HEIGHT}" '
        f'size="{WALL_HALF_THICKNESS} {WALL_HALF_LENGTH} {WALL_HALF_HEIGHT}"/>'
        for i, (x, y) in enumerate(INNER_WALL_CENTRES.tolist())
    )
    a = ARENA_HALF
    return f"""
<mujoco model="maze_mjx">
  <option timestep="{1.0 / substeps!r}" integrator="Euler" gravity="0 0 0" solver="Newton"
          iterations="{iterations}" ls_iterations="{ls_iterations}">
    <flag gravity="disable" limit="disable" frictionloss="disable" clampctrl="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="1" condim="1"/>
  </default>
  <worldbody>
    <geom name="wall_neg_x" type="plane" pos="{-a} 0 0" zaxis="1 0 0" size="0.02 {a} 0.02"/>
    <geom name="wall_pos_x" type="plane" pos="{a} 0 0" zaxis="-1 0 0" size="0.02 {a} 0.02"/>
    <geom name="wall_neg_y" type="plane" pos="0 {-a} 0" zaxis="0 1 0" size="{a} 0.02 0.02"/>
    <geom name="wall_pos_y" type="plane" pos="0 {a} 0" zaxis="0 -1 0" size="{a} 0.02 0.02"/>
{inner}
    <body name="tool">
{tool}
      <joint name="x" type="slide" axis="1 0 0" damping="{DAMPING}" limited="false"/>
      <joint name="y" type="slide" axis="0 1 0" damping="{DAMPING}" limited="false"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="x" joint="x" gear="{GEAR}"/>
    <motor name="y" joint="y" gear="{GEAR}"/>
  </actuator>
</mujoco>
"""


MJX_XML = mjx_xml()


@struct.dataclass
class MazeParams:
    """Dynamics parameters. damping: joint damping of both slide joints (the original's 0.01).

    A leaf, not a static field, so a sweep over it is a vmap over params with one compilation:
    `_physics` writes it into the MJX model's dof_damping.
    """

    damping: jax.Array = DAMPING


WALLS_SPLIT = maze_solver.split(WALLS_64)  # the walls as float32 hi + lo (exact to ~1e-15)
RADIUS_SPLIT = maze_solver.split(TOOL_RADIUS)


def wall_distance(pos: jax.Array) -> jax.Array:
    """Signed clearance of a tool centred at pos (..., 2): min over walls of (distance to box - radius).

    <= 0 means touching. Exact (for centres outside the boxes) for sphere-box, and for the cylinder too
    since every wall spans the tool's centre height; the walls are the physics' exact ones
    (maze_solver.contacts), not their float32 roundings. A centre inside a box (deep penetration, which
    the physics never produces) counts as distance 0 to that box.
    """
    pos = jnp.asarray(pos, jnp.float32)
    dist, _ = maze_solver.contacts(pos, jnp.zeros_like(pos), WALLS_SPLIT, RADIUS_SPLIT)
    return jnp.min(dist, axis=-1)


def in_contact(pos: jax.Array) -> jax.Array:
    """True where a tool centred at pos (..., 2) touches a wall (MuJoCo: contact dist <= margin = 0)."""
    return wall_distance(pos) <= 0.0


def distance_to_goal(pos: jax.Array) -> jax.Array:
    """d = sqrt(mean((pos - goal)^2)) over the two coordinates (the original's `get_distance_score`)."""
    return jnp.sqrt(jnp.mean(jnp.square(pos - GOAL), axis=-1))


class Maze(Env):
    """The Recovery RL maze (see module docstring). Observation = state = tool position (x, y)."""

    name = "maze"
    observation_size = 2
    observation_scale = (0.3, 0.3)  # the arena's half-width
    action_size = 2
    horizon = 100

    BACKENDS = ("fused", "mjx")

    def __init__(self, substeps: int = SUBSTEPS, backend: str = "fused", iterations: int = SOLVER_ITERATIONS,
                 ls_iterations: int = LS_ITERATIONS, tool_spheres: int = TOOL_SPHERES, unroll: int = 1):
        if backend not in self.BACKENDS:
            raise ValueError(f"unknown maze backend {backend!r}; choose one of {', '.join(self.BACKENDS)}")
        if backend == "fused" and tool_spheres != TOOL_SPHERES:
            raise ValueError(f"the fused backend is the {TOOL_SPHERES}-sphere model; tool_spheres={tool_spheres} "
                             "needs backend='mjx'")
        self.substeps = int(substeps)
        self.backend = backend
        self.unroll = int(unroll)  # fused backend: substeps per loop iteration (maze_solver.simulate)
        self.action_low = -MAX_ACTION * np.ones(2, np.float32)
        self.action_high = MAX_ACTION * np.ones(2, np.float32)
        self.goal = GOAL
        # For renderers (envs_mjx.render): the walls are the obstacles; the goal region d < 0.03 with the
        # RMS distance d is the disc of Euclidean radius 0.03 * sqrt(2) around GOAL.
        self.walls = WALLS
        self.obstacles = WALLS
        self.goal_radius = float(GOAL_THRESHOLD * np.sqrt(2.0))
        self.start_box = START_BOX  # an attribute so tests can try the redraw on a box that hits walls
        self.mj_model = mujoco.MjModel.from_xml_string(mjx_xml(self.substeps, iterations, ls_iterations, tool_spheres))
        # This process's first device: MJX's default, jax.devices()[0], belongs to process 0 when
        # several processes run together (tasrl_jax.distributed); the same device with one process.
        device = jax.local_devices()[0]
        self.mjx_model = mjx.put_model(self.mj_model, device=device)
        self._mjx_data = mjx.make_data(self.mjx_model, device=device)
        # The fused backend's model constants, read from the same MjModel so both backends agree.
        self._fused_model = dict(
            mass=float(self.mj_model.body_mass[1]), walls=WALLS_SPLIT, radius=RADIUS_SPLIT,
            invweight=float(self.mj_model.body_invweight0[1, 0]), timestep=float(self.mj_model.opt.timestep),
        )

    def default_params(self) -> MazeParams:
        return MazeParams(damping=jnp.float32(DAMPING))

    def _reset_qpos(self, key, params):
        # The start box lies left of the x = -0.1 wall line with its right edge at the tool radius from
        # the wall face, so candidates touch only on that boundary (measure zero); the redraw is kept
        # because a start must be free of contact and it costs nothing.
        return self._first_free(key, self.start_box)

    def _explore_qpos(self, key, params):
        """Exploring starts (envs_mjx.ExploringStarts): uniform over the arena's free space."""
        return self._first_free(key, EXPLORE_BOX)

    def _first_free(self, key, box):
        # A fixed number of candidates, the first one that touches no wall (jittable, vmappable).
        low, high = jnp.asarray(np.asarray(box)[[0, 2]]), jnp.asarray(np.asarray(box)[[1, 3]])
        candidates = jax.random.uniform(key, (START_CANDIDATES, 2), jnp.float32, low, high)
        valid = ~in_contact(candidates)
        first = jnp.argmax(valid)
        return jnp.where(jnp.any(valid), candidates[first], jnp.asarray(SAFE_START))

    def simulate(self, qpos: jax.Array, action: jax.Array, params: MazeParams) -> jax.Array:
        """qpos after `substeps` steps (1 s) from rest at qpos with control `action` (no gating)."""
        if self.backend == "fused":
            force = GEAR * jnp.asarray(action, jnp.float32)
            damping = jnp.asarray(params.damping, jnp.float32)
            return maze_solver.simulate(jnp.asarray(qpos, jnp.float32), force, damping, self.substeps,
                                        self.unroll, **self._fused_model)
        return self.simulate_mjx(qpos, action, params)

    def simulate_mjx(self, qpos: jax.Array, action: jax.Array, params: MazeParams) -> jax.Array:
        """qpos after `substeps` MJX steps (1 s) from rest at qpos with control `action` (no gating)."""
        damping = jnp.broadcast_to(jnp.asarray(params.damping, jnp.float32), (self.mjx_model.nv,))
        model = self.mjx_model.replace(dof_damping=damping)
        data = self._mjx_data.replace(
            qpos=jnp.asarray(qpos, jnp.float32),
            qvel=jnp.zeros((self.mjx_model.nv,), jnp.float32),
            ctrl=jnp.asarray(action, jnp.float32),
        )
        data = jax.lax.fori_loop(0, self.substeps, lambda _, d: mjx.step(model, d), data)
        return data.qpos

    def _physics(self, key, qpos, action, params):
        # Velocities are zero at the start (set in `simulate`) and dropped at the end (EnvState carries
        # qpos only). A state touching a wall does not move: the original checks contacts before
        # stepping and skips the 500 substeps.
        moved = self.simulate(qpos, action, params)
        return jnp.where(in_contact(qpos), qpos, moved)

    def _outcome(self, qpos, next_qpos):
        d = distance_to_goal(next_qpos)
        return {
            "reward": -d,
            "cost": in_contact(next_qpos).astype(jnp.float32),
            "goal": d < GOAL_THRESHOLD,
            "out_of_range": d > MAX_DISTANCE,
        }


def make_maze(**kwargs) -> Maze:
    """The maze env; kwargs: backend ("fused", default, or "mjx"); substeps, iterations, ls_iterations,
    tool_spheres and unroll only for speed / accuracy studies."""
    return Maze(**kwargs)


__all__ = [
    "ARENA_HALF", "GAPS", "GOAL", "GOAL_THRESHOLD", "INNER_WALLS", "MAX_ACTION", "MAX_DISTANCE",
    "MJX_XML", "Maze", "RADIUS_SPLIT", "WALLS_64", "WALLS_SPLIT", "MazeParams", "mjx_xml", "OUTER_WALLS",
    "START_BOX", "SUBSTEPS", "TIMESTEP", "TOOL_RADIUS",
    "WALLS", "distance_to_goal", "in_contact", "make_maze", "wall_distance",
]
