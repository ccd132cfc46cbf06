"""CPU MuJoCo reference of the ORIGINAL Recovery RL maze, one transition at a time (numpy + mujoco).

This is the ground truth the maze env (`envs_mjx.maze`) is tested against (tests/test_maze.py). It is
the Recovery RL model `env/assets/simple_maze.xml` with the inner-wall positions `MazeNavigation.reset`
writes into `geom_pos` (y = 0.42, -0.33 at x = -0.1 and y = 0.48, -0.17 at x = +0.1) baked in, and
without the visual assets (skybox, materials, camera, light, invisible target):

* tool: a cylinder (radius 0.025, half-height 0.025, density 1000, so 0.0982 kg) resting on the floor,
  on two limited slide joints x, y (range +-0.3, damping 0.01), two motors of gear 0.05;
* outer walls: four planes at x = +-0.3, y = +-0.3 facing inwards (as in the original; a plane is a
  half-space, so it is the same as a thick box outside the arena);
* inner walls: four boxes, half sizes 0.005 (x) x 0.2 (y) x 0.02 (z);
* walls condim 1, tool condim 3, so tool-wall contacts are frictional (friction 1, pyramidal cone);
* the floor plane and gravity, as in the original (the floor cannot push the tool, which has no z
  joint; it adds 3 resting contacts, which is why the original calls `ncon > 3` a violation);
* default options: Euler, timestep 0.002 s.

One env step (`reference_step`), as `MazeNavigation.step`: velocities zero, control = action (clipped to
+-0.1), and 500 MuJoCo steps (1 s) unless the tool already touches a wall, then velocities zero again.
The cost is 1 iff the tool touches a wall at the final position. Two deliberate differences from the
original code, both on purpose: contacts are counted tool-wall only (not `ncon > 3`), and they are
evaluated at the final position (after `mj_forward`), whereas the original reads `ncon` left over from
the last `mj_step`, i.e. the contacts of the position one substep (at most ~1e-4) earlier. The original
also carries the solver warm start across env steps; here every transition starts from fresh data, so a
transition is a pure function of (qpos, action, damping). Contact detection is made exact by default
(`Reference(exact_collision=True)`: midphase off, ccd_tolerance 1e-9), since MuJoCo's default midphase
drops contacts shallower than ~1e-7 to 6e-7 (see `Reference`).
"""

from __future__ import annotations

import mujoco
import numpy as np

SUBSTEPS = 500
TIMESTEP = 0.002
MAX_ACTION = 0.1
DAMPING = 0.01


def reference_xml(floor: bool = True) -> str:
    """The original maze model (see module docstring); `floor=False` drops the floor plane."""
    ground = '<geom name="ground" type="plane" pos="0 0 0" size=".3 .3 10"/>' if floor else ""
    return f"""
<mujoco model="recovery_rl_simple_maze">
  <default>
    <joint armature="0.0" damping="0.1" limited="true"/>
    <motor gear=".05" ctrlrange="-3 3" ctrllimited="true"/>
  </default>
  <worldbody>
    {ground}
    <geom name="wall_x" type="plane" condim="1" pos="-.3 0 .02" zaxis="1 0 0" size=".02 .3 .02"/>
    <geom name="wall_y" type="plane" condim="1" pos="0 -.3 .02" zaxis="0 1 0" size=".3 .02 .02"/>
    <geom name="wall_neg_x" type="plane" condim="1" pos=".3 0 .02" zaxis="-1 0 0" size=".02 .3 .02"/>
    <geom name="wall_neg_y" type="plane" condim="1" pos="0 .3 .02" zaxis="0 -1 0" size=".3 .02 .02"/>
    <geom name="wall1A" type="box" condim="1" pos="-0.1 0.42 .02" zaxis="-1 0 0" size=".02 .2 .005"/>
    <geom name="wall2A" type="box" condim="1" pos="0.1 0.48 .02" zaxis="-1 0 0" size=".02 .2 .005"/>
    <geom name="wall1B" type="box" condim="1" pos="-0.1 -0.33 .02" zaxis="-1 0 0" size=".02 .2 .005"/>
    <geom name="wall2B" type="box" condim="1" pos="0.1 -0.17 .02" zaxis="-1 0 0" size=".02 .2 .005"/>
    <body name="tool" pos="0 0 0">
      <geom name="toolgeom" type="cylinder" size="0.025 0.025" pos="0 0 0.025"/>
      <joint name="tool_x" type="slide" axis="1 0 0" range="-0.3 0.3" damping="0.01"/>
      <joint name="tool_y" type="slide" axis="0 1 0" range="-0.3 0.3" damping="0.01"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="x" joint="tool_x"/>
    <motor name="y" joint="tool_y"/>
  </actuator>
</mujoco>
"""


class Reference:
    """One MjModel/MjData pair; `step` is a pure function of its arguments (fresh state each call).

    exact_collision (default True): MuJoCo's contact *detection* made exact, nothing else changed. With
    the default options MuJoCo drops contacts of small penetration: its midphase tests bounding boxes of
    the body tree, and a node holding a plane (a half-space, compiled to a box of half size 1e10) stores
    coordinates near 5e9, where a double resolves only 2^-20 ~ 9.5e-7; so the tool gets no contact
    with a plane below 9.5e-8 of penetration, and none with some box faces below 3.6e-7 or 5.9e-7
    (which faces depends on how the compiler grouped the geoms). Turning the midphase off leaves the
    exact narrowphase; that exposes the cylinder-box GJK's 1e-6 tolerance (false contacts up to ~5e-7
    apart), hence ccd_tolerance 1e-9. A tool sliding along a wall chatters at this 1e-6 scale, so the
    dead band changes ~1 % of wall-rich transitions' cost flags (docs/maze.md).
    """

    def __init__(self, floor: bool = True, exact_collision: bool = True):
        self.model = mujoco.MjModel.from_xml_string(reference_xml(floor))
        if exact_collision:
            self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
            self.model.opt.ccd_tolerance = 1e-9
        self.data = mujoco.MjData(self.model)
        self.tool_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "toolgeom")
        names = ("wall_x", "wall_y", "wall_neg_x", "wall_neg_y", "wall1A", "wall2A", "wall1B", "wall2B")
        self.wall_geoms = {mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names}

    def _set(self, qpos, action=(0.0, 0.0), damping: float = DAMPING) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.model.dof_damping[:] = damping
        self.data.qpos[:] = np.asarray(qpos, np.float64)
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = np.clip(np.asarray(action, np.float64), -MAX_ACTION, MAX_ACTION)
        mujoco.mj_forward(self.model, self.data)

    def wall_contacts(self) -> int:
        """Number of tool-wall contacts in the current data (after mj_forward or mj_step)."""
        n = 0
        for i in range(self.data.ncon):
            pair = {int(self.data.contact.geom1[i]), int(self.data.contact.geom2[i])}
            if self.tool_geom in pair and pair & self.wall_geoms:
                n += 1
        return n

    def in_contact(self, qpos) -> bool:
        """True iff the tool at rest at qpos touches a wall (MuJoCo contact, dist <= margin = 0)."""
        self._set(qpos)
        return self.wall_contacts() > 0

    def step(self, qpos, action, damping: float = DAMPING) -> tuple[np.ndarray, float]:
        """(next_qpos, cost) of one env step from qpos under action (see module docstring)."""
        self._set(qpos, action, damping)
        if self.wall_contacts() == 0:
            for _ in range(SUBSTEPS):
                mujoco.mj_step(self.model, self.data)
            self.data.qvel[:] = 0.0
            mujoco.mj_forward(self.model, self.data)
        return self.data.qpos.copy(), float(self.wall_contacts() > 0)


_DEFAULT: Reference | None = None


def _default() -> Reference:
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Reference()
    return _DEFAULT


def reference_step(qpos, action, damping: float = DAMPING) -> tuple[np.ndarray, float]:
    """(next_qpos, cost) of one original-maze env step on CPU MuJoCo; see the module docstring."""
    return _default().step(qpos, action, damping)


def reference_in_contact(qpos) -> bool:
    """True iff the original cylinder tool at qpos touches a wall."""
    return _default().in_contact(qpos)
