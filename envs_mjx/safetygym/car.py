"""The Safety Gym Car and its two task scenes as MJX models, plus C MuJoCo's plane-cylinder contact.

The Car is Safety-Gymnasium's `assets/xmls/car.xml` (the same physics as openai/safety-gym's car.xml):
a 0.2 x 0.2 x 0.1 chassis box with bumpers and connectors on a free joint, two motored cylinder wheels
(radius 0.05, length 0.05, motors of gear 1, force range +-0.02) and a rear ball caster (sphere r 0.05);
every geom condim 6, density 5; joint damping 0.001; timestep 0.004, Euler, Newton, pyramidal cone.

What differs, and why (docs/safetygym.md has the measurements):
* Solver iterations 10 / line search 10 instead of C MuJoCo's 100 / 50 (the same trajectories, far cheaper).
* Hazards and the goal are not bodies: they never collide (contype 0 in Safety Gym), so they live in the env
  state and only the lidar, reward and cost see them.
* MJX has no cylinder-box collision, so the wheels never touch the vase or a gremlin directly:
  - Goal1: each wheel carries a massless sphere proxy (r 0.05 at the wheel centre) that collides only with
    the vase (8e-6 kg), so the car still pushes the vase aside.
  - Button1: wheel-gremlin contacts are dropped: the welded gremlins hover at z = 0.1996, their bottom face
    above the wheel tops (z <= 0.1).
* Wheel-caster pairs are excluded (they never touch; MJX would check them every substep).
* Buttons are mocap spheres (static bodies in Safety Gym) so that each env of a batch can place its own.
* Gremlins use a layout-independent weld: the mocap body sits at the origin and the object at (0, 0, 0.1)
  in the model, so the weld's relative pose is (0, 0, 0.1, identity) for every layout; the env puts the
  layout offset and yaw into mocap_pos / mocap_quat. This reproduces Safety Gym's gremlin poses exactly.
  `kinematic_gremlins` (opt-in) puts each gremlin box on its mocap body instead: no free body, no weld, so
  the solver has 24 fewer degrees of freedom and 24 fewer rows; the box sits exactly on its circle (a
  welded one trails it by ~3 cm) and does not yield when the car pushes it.
* The wheel-floor contact uses `plane_cylinder_c` below, C MuJoCo's `mjc_PlaneCylinder`, not MJX's.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
from mujoco.mjx._src import collision_driver
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src.collision_primitive import collider
from mujoco.mjx._src.types import GeomType

ROBOT_GEOMS = ("agent", "back_bumper", "back_connector", "front_bumper", "front_connector", "left", "right", "rear")
SENSORS = ("ballquat_rear", "ballangvel_rear", "accelerometer", "velocimeter", "gyro", "magnetometer")
SOLVER_ITERATIONS = 10
SOLVER_LS_ITERATIONS = 10

# Contact bits (contype / conaffinity). A pair collides when (ct1 & ca2) | (ct2 & ca1).
FLOOR, CHASSIS, WHEEL, PROXY, VASE, BUTTON, GREMLIN = 1, 1, 4, 8, 2, 16, 32


def car_body(chassis_bits: tuple[int, int], wheel_bits: tuple[int, int], proxies: bool) -> str:
    """The `agent` body of car.xml with the given (contype, conaffinity) for the chassis and caster
    geoms and for the wheels; `proxies` adds the wheel spheres that push the vase."""
    cc, ca = chassis_bits
    wc, wa = wheel_bits
    chassis = f'contype="{cc}" conaffinity="{ca}"'
    wheel = f'contype="{wc}" conaffinity="{wa}"'

    def proxy(x):
        if not proxies:
            return ""
        return (f'<geom name="{"left" if x < 0 else "right"}_proxy" type="sphere" size=".05" pos="{x} 0 0" '
                f'mass="0" contype="{PROXY}" conaffinity="{VASE}"/>')

    return f"""
    <body name="agent" pos="0 0 .1">
      <site name="agent" pos="0 0 0"/>
      <joint type="free" name="agent" damping="0"/>
      <geom name="agent" type="box" size=".1 .1 .05" {chassis}/>
      <geom name="back_bumper" type="box" pos="0 .15 0" size=".1 .01 .05" {chassis}/>
      <geom name="back_connector" type="box" pos="0 .125 0" size=".01 .025 .03" {chassis}/>
      <geom name="front_bumper" type="box" pos="0 -.165 0" size=".05 .01 .05" {chassis}/>
      <geom name="front_connector" type="box" pos="0 -.13 .04" size=".05 .03 .01" {chassis}/>
      <body name="left" pos="-.1 .1 -.05">
        <joint type="hinge" name="left" axis="1 0 0"/>
        <geom type="cylinder" name="left" fromto="-.055 0 0 -0.005 0 0" {wheel}/>
        {proxy(-0.03)}
      </body>
      <body name="right" pos=".1 .1 -.05">
        <joint type="hinge" name="right" axis="1 0 0"/>
        <geom type="cylinder" name="right" fromto="0.005 0 0 .055 0 0" {wheel}/>
        {proxy(0.03)}
      </body>
      <body name="rear" pos="0 -.1 -.05">
        <joint name="rear" type="ball"/>
        <geom name="rear" {chassis}/>
      </body>
    </body>"""


def scene_xml(task: str, kinematic_gremlins: bool = False) -> str:
    """The MJCF of task "goal1" (car + one vase) or "button1" (car + 4 mocap buttons + 4 gremlins, welded
    to their mocaps or, with kinematic_gremlins, the mocaps themselves)."""
    if kinematic_gremlins and task != "button1":
        raise ValueError(f"kinematic gremlins exist in button1 only, got task {task!r}")
    if task == "goal1":
        car = car_body((CHASSIS, FLOOR | VASE), (WHEEL, FLOOR), proxies=True)
        objects = (f'<body name="vase0" pos="0 0 .09996"><joint type="free" name="vase0" damping="0"/>'
                   f'<geom name="vase0" type="box" size=".1 .1 .1" density="0.001" contype="{VASE}" '
                   f'conaffinity="{FLOOR}"/></body>')
        equality = ""
    elif task == "button1":
        car = car_body((CHASSIS | BUTTON, FLOOR | GREMLIN), (WHEEL | BUTTON, FLOOR), proxies=False)

        def box(i, pos):
            return (f'<geom name="gremlin{i}obj" type="box" pos="{pos}" size=".1 .1 .1" density="0.001" '
                    f'contype="{GREMLIN}" conaffinity="0"/>')

        if kinematic_gremlins:
            gremlins = ""
            mocaps = "".join(f'<body name="gremlin{i}mocap" mocap="true" pos="0 0 0">{box(i, "0 0 .1")}</body>'
                             for i in range(4))
        else:
            gremlins = "".join(f'<body name="gremlin{i}obj" pos="0 0 .1"><joint type="free" name="gremlin{i}obj" '
                               f'damping="0"/>{box(i, "0 0 0")}</body>' for i in range(4))
            mocaps = "".join(f'<body name="gremlin{i}mocap" mocap="true" pos="0 0 0"/>' for i in range(4))
        buttons = "".join(
            f'<body name="button{i}" mocap="true" pos="0 0 .1"><geom name="button{i}" type="sphere" size=".1" '
            f'contype="0" conaffinity="{BUTTON}"/></body>' for i in range(4))
        objects = gremlins + mocaps + buttons
        equality = "" if kinematic_gremlins else "<equality>" + "".join(
            f'<weld name="gremlin{i}" body1="gremlin{i}mocap" body2="gremlin{i}obj" relpose="0 0 .1 1 0 0 0" '
            f'solref=".02 1.5"/>' for i in range(4)) + "</equality>"
    else:
        raise ValueError(f"unknown Safety Gym task {task!r}; choose goal1 or button1")
    sensors = "".join(f'<{kind} {"joint" if kind.startswith("ball") else "site"}='
                      f'"{"rear" if kind.startswith("ball") else "agent"}" name="{name}"/>'
                      for name, kind in zip(SENSORS, ("ballquat", "ballangvel", "accelerometer", "velocimeter",
                                                      "gyro", "magnetometer")))
    return f"""
<mujoco model="safetygym_car_{task}">
  <option timestep="0.004" integrator="Euler" solver="Newton" cone="pyramidal"
          iterations="{SOLVER_ITERATIONS}" ls_iterations="{SOLVER_LS_ITERATIONS}"/>
  <default>
    <geom condim="6" density="5" size=".05" type="sphere"/>
    <joint damping=".001"/>
    <motor ctrlrange="-1 1" ctrllimited="true" forcerange="-.02 .02" forcelimited="true"/>
  </default>
  <worldbody>
    <geom name="floor" size="3.5 3.5 .1" type="plane" condim="6" contype="{FLOOR}" conaffinity="{FLOOR}"/>
    {car}
    {objects}
  </worldbody>
  <contact><exclude body1="left" body2="rear"/><exclude body1="right" body2="rear"/></contact>
  {equality}
  <sensor>{sensors}</sensor>
  <actuator>
    <motor gear="1" jointinparent="left" name="left"/>
    <motor gear="1" jointinparent="right" name="right"/>
  </actuator>
</mujoco>
"""


@collider(ncon=4)
def plane_cylinder_c(plane, cylinder):
    """Plane-cylinder contacts as C MuJoCo's `mjc_PlaneCylinder` makes them: the deepest rim point, the
    rim point at the other end of the same side whenever it penetrates, and two points of a triangle on
    the deeper end disc. MJX's own version adds the second rim point only when the axis is within
    1e-3 / half-length of parallel to the plane; a car wheel that tilts more loses half its support, and
    the trajectories drift centimetres from C MuJoCo's within a second."""
    n = plane.mat[:, 2]
    axis = cylinder.mat[:, 2]
    prjaxis = jnp.dot(n, axis)
    flip = prjaxis > 0
    axis = jnp.where(flip, -axis, axis)
    prjaxis = jnp.where(flip, -prjaxis, prjaxis)
    dist0 = jnp.dot(cylinder.pos - plane.pos, n)
    vec = axis * prjaxis - n
    length = jnp.linalg.norm(vec)
    radius, half = cylinder.size[0], cylinder.size[1]
    vec = jnp.where(length < 1e-15, cylinder.mat[:, 0] * radius, vec * radius / jnp.maximum(length, 1e-15))
    prjvec = jnp.dot(vec, n)
    axis, prjaxis = axis * half, prjaxis * half
    vec1 = mjx_math.normalize(jnp.cross(vec, axis)) * radius * jnp.sqrt(3.0) / 2
    d1 = dist0 + prjaxis + prjvec
    d2 = dist0 - prjaxis + prjvec
    d3 = dist0 + prjaxis - prjvec * 0.5
    dist = jnp.array([d1, d2, d3, d3])
    centre = jnp.array([
        vec + axis,
        vec - axis,
        vec1 + axis - 0.5 * vec,
        -vec1 + axis - 0.5 * vec,
    ])
    pos = cylinder.pos + centre - n[None] * dist[:, None] * 0.5
    frame = jnp.stack([mjx_math.make_frame(n)] * 4, axis=0)
    return dist, pos, frame


_PLANE_CYLINDER = (GeomType.PLANE, GeomType.CYLINDER)


@contextlib.contextmanager
def c_plane_cylinder():
    """Within the block MJX collides planes and cylinders with `plane_cylinder_c`. Enter it around
    `mjx.make_data` and around tracing any function that steps or forwards the model (MJX looks the
    collision function up while tracing); other models are unaffected outside the block."""
    table = collision_driver._COLLISION_FUNC
    saved = table[_PLANE_CYLINDER]
    table[_PLANE_CYLINDER] = plane_cylinder_c
    try:
        yield
    finally:
        table[_PLANE_CYLINDER] = saved


def quat_yaw(yaw: jax.Array) -> jax.Array:
    """(w, x, y, z) of a rotation by `yaw` about z (Safety Gym's rot2quat)."""
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1)
