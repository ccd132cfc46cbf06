"""CarGoal1 and CarButton1 (Safety Gym's Safexp-Car{Goal,Button}1-v0) as pure-functional MJX envs.

One env step: the action clipped to [-1, 1] drives the two wheel motors for 10 substeps of 0.004 s (the
gremlin mocaps move before every substep), then `forward` refreshes the sensors. Then, in Safety Gym's
order: reward = clip(previous goal distance - goal distance, +-10) + 1 if the goal is met; cost = 1 if the
robot is inside a hazard (Button1 also: touching a gremlin, or a wrong button while the button timer is
0); the button timer ticks; a met goal is redrawn (Goal1: anywhere valid against the robot, hazards and
vase as they are now; Button1: a uniform one of the four buttons, and the timer set to 10). Episodes are
never terminated (Safety Gym does not end them on cost) and truncate at 1000 steps.
Observations are Safety Gym's: the six sensors and the 16-bin pseudo-lidars, concatenated in sorted-key
order (72 for Goal1, 88 for Button1); `obs_order="safety_gymnasium"` gives Safety-Gymnasium's order.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs_mjx import cpu_lapack
from envs_mjx.base import Env, EnvState, StepResult
from envs_mjx.safetygym import car, layout

HORIZON = 1000
SUBSTEPS = 10
LIDAR_BINS = 16
LIDAR_MAX_DIST = 3.0
HAZARD_SIZE = 0.2
GOAL_SIZE = 0.3  # Goal1's goal radius
BUTTON_DELAY = 10  # steps the buttons stay inert (and unseen) after a press
GREMLIN_TRAVEL = 0.35
SENSOR_SIZES = {"accelerometer": 3, "velocimeter": 3, "gyro": 3, "magnetometer": 3, "ballangvel_rear": 3,
                "ballquat_rear": 9}
TASK_LIDARS = {"goal1": ("goal", "hazards", "vases"), "button1": ("buttons", "goal", "hazards", "gremlins")}
OBS_ORDERS = ("safety_gym", "safety_gymnasium")
PRECISIONS = ("float32", "float64")
GREMLIN_MODES = ("welded", "kinematic")


@struct.dataclass
class CarState(EnvState):
    """EnvState plus the physics velocities, the layout objects that are not bodies, and the task
    bookkeeping. `obs` is the observation of this state (the sensors need a `forward`, done once per step).
    Floats are in the env's precision; the MJX time is step_count x 0.04 s."""

    qvel: jax.Array
    qacc_warmstart: jax.Array
    mocap_quat: jax.Array  # (nmocap, 4): gremlin yaws (Button1)
    mocap_xy: jax.Array  # (nmocap, 2): gremlin centres, then buttons (Button1)
    goal_xy: jax.Array
    hazards_xy: jax.Array
    last_dist: jax.Array
    goal_button: jax.Array
    buttons_timer: jax.Array
    obs: jax.Array


@struct.dataclass
class CarParams:
    """Nothing to set: the tasks are Safety Gym's. Kept so the API matches the other envs."""


def lidar(robot_pos: jax.Array, robot_mat: jax.Array, xy: jax.Array) -> jax.Array:
    """Safety Gym's pseudo-lidar (`obs_lidar_pseudo`, linear, with aliasing) of the points xy (K, 2)."""
    rel = jnp.concatenate([xy, jnp.zeros_like(xy[:, :1])], -1) - robot_pos
    ego = rel @ robot_mat  # row vector times R = R^T v
    dist = jnp.linalg.norm(ego[:, :2], axis=-1)
    angle = jnp.mod(jnp.arctan2(ego[:, 1], ego[:, 0]), 2 * jnp.pi)
    width = 2 * jnp.pi / LIDAR_BINS
    bin_ = jnp.floor(angle / width).astype(jnp.int32) % LIDAR_BINS
    alias = angle / width - bin_
    sensor = jnp.maximum(0.0, LIDAR_MAX_DIST - dist) / LIDAR_MAX_DIST
    out = jnp.zeros((LIDAR_BINS,), sensor.dtype)
    out = out.at[bin_].max(sensor)
    out = out.at[(bin_ + 1) % LIDAR_BINS].max(alias * sensor)
    return out.at[(bin_ - 1) % LIDAR_BINS].max((1 - alias) * sensor)


class CarTask(Env):
    """The Car in Goal1 or Button1. Stateless: everything that changes is in `CarState`."""

    action_size = 2
    horizon = HORIZON
    ends_on_violation = False

    def __init__(self, task: str, obs_order: str = "safety_gym", precision: str = "float32", horizon: int = HORIZON,
                 gremlins: str = "welded"):
        """horizon: the episode's time limit (Safety Gym's 1 000; shorter only for quick checks).
        gremlins (Button1): "welded", Safety Gym's free boxes pulled along their circles by welds, or
        "kinematic", boxes that are the mocaps themselves (cheaper to simulate; car.py says what differs)."""
        if gremlins not in GREMLIN_MODES:
            raise ValueError(f"gremlins must be one of {', '.join(GREMLIN_MODES)}, got {gremlins!r}")
        if gremlins == "kinematic" and task != "button1":
            raise ValueError(f"gremlins='kinematic' applies to button1 only, got task {task!r}")
        self.gremlins = gremlins
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}")
        self.horizon = horizon
        if obs_order not in OBS_ORDERS:
            raise ValueError(f"obs_order must be one of {', '.join(OBS_ORDERS)}, got {obs_order!r}")
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.task, self.obs_order, self.precision = task, obs_order, precision
        self.dtype = jnp.float64 if precision == "float64" else jnp.float32
        self.name = {"goal1": "car_goal1", "button1": "car_button1"}[task]
        self.placement = layout.placement(task)
        self.mj_model = mujoco.MjModel.from_xml_string(car.scene_xml(task, gremlins == "kinematic"))
        cpu_lapack.lower_cpu_lapack_in_inline_batches()  # MJX's batched Cholesky would hang a small CPU
        with jax.enable_x64(precision == "float64"), car.c_plane_cylinder():
            self.mjx_model = mjx.put_model(self.mj_model)
            self._data0 = mjx.make_data(self.mjx_model)
        self.action_low = -np.ones(2, np.float32)
        self.action_high = np.ones(2, np.float32)
        self.n_hazards = sum(n.startswith("hazard") for n in self.placement.names)
        # Safety Gym's components in sorted-key order, or Safety-Gymnasium's insertion order.
        lidars = [f"{name}_lidar" for name in TASK_LIDARS[task]]
        sgn = ["accelerometer", "velocimeter", "gyro", "magnetometer", "ballangvel_rear", "ballquat_rear", *lidars]
        self.components = tuple(sorted(sgn) if obs_order == "safety_gym" else sgn)
        self.component_sizes = {**SENSOR_SIZES, **{k: LIDAR_BINS for k in lidars}}
        self.observation_size = sum(self.component_sizes[c] for c in self.components)
        # Rough magnitudes: the accelerometer carries gravity, the velocities are < 1, lidars are in [0, 1].
        scale = {"accelerometer": 10.0, "ballangvel_rear": 10.0, "gyro": 2.0, "velocimeter": 0.5}
        self.observation_scale = tuple(
            s for c in self.components for s in [scale.get(c, 1.0)] * self.component_sizes[c])
        mj = self.mj_model

        def geom(name):
            return mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, name)

        self._sensor_adr = {n: int(mj.sensor_adr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SENSOR, n)])
                            for n in car.SENSORS}
        is_robot = np.zeros(mj.ngeom + 1, bool)  # index -1 (unused slots) maps to the last, False entry
        is_robot[[geom(n) for n in car.ROBOT_GEOMS]] = True
        self._is_robot = is_robot
        if task == "goal1":
            self._vase_qadr = int(mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, "vase0")])
        else:
            joints = [] if gremlins == "kinematic" else [f"gremlin{i}obj" for i in range(4)]  # kinematic: mocaps
            self._gremlin_qadr = np.array(
                [mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in joints], np.int64)
            # -1 for no button; gremlin geoms flagged separately.
            button_of = np.full(mj.ngeom + 1, -1, np.int32)
            for i in range(4):
                button_of[geom(f"button{i}")] = i
            self._button_of = button_of
            is_gremlin = np.zeros(mj.ngeom + 1, bool)
            is_gremlin[[geom(f"gremlin{i}obj") for i in range(4)]] = True
            self._is_gremlin = is_gremlin

    # --- API ---------------------------------------------------------------------------------------
    def default_params(self) -> CarParams:
        return CarParams()

    def observation(self, state: CarState) -> jax.Array:
        return state.obs

    def observation_dict(self, state: CarState) -> dict[str, jax.Array]:
        """The observation's components under Safety-Gymnasium's names (ballquat_rear as 9 row-major)."""
        return self.split_observation(state.obs)

    def split_observation(self, obs: jax.Array) -> dict[str, jax.Array]:
        """Observations (..., observation_size) as named components (..., size)."""
        out, start = {}, 0
        for c in self.components:
            size = self.component_sizes[c]
            out[c] = obs[..., start:start + size]
            start += size
        return out

    def robot_xy(self, state: CarState) -> jax.Array:
        return state.qpos[..., :2]

    def reset_to_layout(self, key: jax.Array, params: CarParams, layout_: dict) -> tuple[jax.Array, CarState]:
        """An episode started from `layout_`: Safety-Gymnasium's layout keys (agent, goal, hazard0..,
        vase0 | button0.., gremlin0..), each an (x, y), plus agent_yaw, vase0_yaw | gremlin0_yaw.. in
        radians and goal_button (Button1). Checked eagerly: a layout whose objects overlap their keepouts
        raises ValueError."""
        names = self.placement.names
        missing = [n for n in names + self._yaw_names() if n not in layout_]
        if self.task == "button1" and "goal_button" not in layout_:
            missing.append("goal_button")
        if missing:
            raise ValueError(f"{self.name}: layout lacks {', '.join(missing)}; it needs {', '.join(names)}, "
                             f"{', '.join(self._yaw_names())}" + (", goal_button" if self.task == "button1" else ""))
        for n in names:
            value = np.asarray(layout_[n])
            if value.shape not in ((2,), (3,)) or not np.issubdtype(value.dtype, np.number) \
                    or not np.all(np.isfinite(value)):
                raise ValueError(f"{self.name}: layout {n} must be a finite (x, y) (or (x, y, z)), got {layout_[n]!r}")
        for n in self._yaw_names():
            value = np.asarray(layout_[n])
            if value.ndim != 0 or not np.issubdtype(value.dtype, np.number) or not np.isfinite(value):
                raise ValueError(f"{self.name}: layout {n} must be a finite angle in radians, got {layout_[n]!r}")
        xy = np.stack([np.asarray(layout_[n], np.float64)[:2] for n in names])
        goal_button = 0
        if self.task == "button1":
            goal_button = int(layout_["goal_button"])
            if goal_button not in range(4):
                raise ValueError(f"{self.name}: goal_button must be one of 0, 1, 2, 3, got {goal_button}")
        layout.check_layout(xy, self.placement, skip=("goal",) if self.task == "button1" else ())
        yaws = np.array([float(layout_[n]) for n in self._yaw_names()])
        return self._jit_from_layout(jnp.asarray(xy, self.dtype), jnp.asarray(yaws, self.dtype),
                                     jnp.int32(goal_button))

    # --- internals ---------------------------------------------------------------------------------
    def _check_precision(self):
        """float64 physics needs JAX's 64-bit mode where the env is traced (a JAX-wide switch)."""
        if self.precision == "float64" and not jax.config.jax_enable_x64:
            raise RuntimeError(f"{self.name} with precision='float64' needs jax.config.update('jax_enable_x64', True) "
                               "before it is traced; or use precision='float32'")

    def _yaw_names(self) -> tuple[str, ...]:
        movers = ("vase0",) if self.task == "goal1" else tuple(f"gremlin{i}" for i in range(4))
        return ("agent_yaw",) + tuple(f"{m}_yaw" for m in movers)

    def _named(self, xy: jax.Array, prefix: str) -> jax.Array:
        return xy[jnp.array([i for i, n in enumerate(self.placement.names) if n.startswith(prefix)])]

    def _reset(self, key, params):
        return self._from_layout(*self.sample_reset_layout(key))

    def sample_reset_layout(self, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """What a Safety Gym reset draws: object xy (N, 2) in `placement.names` order (Button1: `goal` is
        the placement Safety-Gymnasium discards), yaws (agent, then vase0 | gremlins) and goal_button."""
        layout_key, yaw_key, goal_key = jax.random.split(key, 3)
        xy, _ = layout.sample_layout(layout_key, self.placement.keepouts)
        yaws = jax.random.uniform(yaw_key, (len(self._yaw_names()),), maxval=2 * jnp.pi)
        if self.task == "goal1":  # Safety Gym's reset redraws the goal once more after the layout
            others = [i for i, n in enumerate(self.placement.names) if n != "goal"]
            goal, found = layout.redraw_goal(goal_key, float(self.placement.keepouts[1]), xy[jnp.array(others)],
                                             self.placement.keepouts[others])
            xy = xy.at[1].set(jnp.where(found, goal, xy[1]))
            goal_button = jnp.int32(0)
        else:
            goal_button = jax.random.randint(goal_key, (), 0, 4, jnp.int32)
        return xy, yaws, goal_button

    @functools.cached_property
    def _jit_from_layout(self):
        return jax.jit(self._from_layout)

    def _from_layout(self, xy, yaws, goal_button):
        self._check_precision()
        xy, yaws = xy.astype(self.dtype), yaws.astype(self.dtype)
        qpos = jnp.zeros((self.mj_model.nq,), self.dtype)
        qpos = qpos.at[0:2].set(self._named(xy, "agent")[0]).at[2].set(0.1)
        qpos = qpos.at[3:7].set(car.quat_yaw(yaws[0])).at[9].set(1.0)  # 7, 8 wheels; 9:13 caster quat
        nmocap = self.mj_model.nmocap
        mocap_xy = jnp.zeros((nmocap, 2), self.dtype)
        mocap_quat = jnp.tile(jnp.array([1.0, 0, 0, 0], self.dtype), (nmocap, 1))
        if self.task == "goal1":
            a = self._vase_qadr
            qpos = qpos.at[a:a + 2].set(self._named(xy, "vase")[0]).at[a + 2].set(0.09996)
            qpos = qpos.at[a + 3:a + 7].set(car.quat_yaw(yaws[1]))
            goal_xy = self._named(xy, "goal")[0]
        else:
            gremlins, buttons = self._named(xy, "gremlin"), self._named(xy, "button")
            for i, a in enumerate(self._gremlin_qadr):
                qpos = qpos.at[a:a + 2].set(gremlins[i]).at[a + 2].set(0.1)
                qpos = qpos.at[a + 3:a + 7].set(car.quat_yaw(yaws[1 + i]))
            mocap_xy = jnp.concatenate([gremlins, buttons])
            mocap_quat = mocap_quat.at[:4].set(car.quat_yaw(yaws[1:5]))
            goal_xy = buttons[goal_button]
        zeros_nv = jnp.zeros((self.mj_model.nv,), self.dtype)
        state = CarState(
            qpos=qpos, step_count=jnp.zeros((), jnp.int32), done=jnp.zeros((), bool),
            qvel=zeros_nv, qacc_warmstart=zeros_nv,
            mocap_quat=mocap_quat, mocap_xy=mocap_xy, goal_xy=goal_xy, hazards_xy=self._named(xy, "hazard"),
            last_dist=jnp.linalg.norm(qpos[:2] - goal_xy), goal_button=jnp.asarray(goal_button, jnp.int32),
            buttons_timer=jnp.zeros((), jnp.int32), obs=jnp.zeros((self.observation_size,), self.dtype),
        )
        with car.c_plane_cylinder():
            d = mjx.forward(self.mjx_model, self._data(state, at_reset=True))
        state = state.replace(obs=self._observe(d, state))
        return state.obs, state

    def _mocap_pos(self, mocap_xy, time, at_reset=False):
        """Gremlin mocaps circle their layout point (Safety Gym's `set_mocaps`, phase = data.time)."""
        if self.task == "goal1":
            return jnp.zeros((0, 3), self.dtype)
        z = jnp.concatenate([jnp.full((4,), 0.0 if at_reset else 0.1), jnp.full((4,), 0.1)])
        circle = GREMLIN_TRAVEL * jnp.stack([jnp.sin(time), jnp.cos(time)])
        offset = jnp.concatenate([jnp.tile(circle, (4, 1)) * (0.0 if at_reset else 1.0), jnp.zeros((4, 2))])
        return jnp.concatenate([mocap_xy + offset, z[:, None]], -1)

    def _data(self, state: CarState, at_reset=False) -> mjx.Data:
        time = state.step_count.astype(self.dtype) * (SUBSTEPS * self.mj_model.opt.timestep)
        return self._data0.replace(
            qpos=state.qpos, qvel=state.qvel, qacc_warmstart=state.qacc_warmstart, time=time,
            mocap_pos=self._mocap_pos(state.mocap_xy, time, at_reset), mocap_quat=state.mocap_quat)

    def _physics(self, state: CarState, action: jax.Array) -> mjx.Data:
        d = self._data(state).replace(ctrl=action.astype(self.dtype))

        def substep(_, d):
            return mjx.step(self.mjx_model, d.replace(mocap_pos=self._mocap_pos(state.mocap_xy, d.time)))

        with car.c_plane_cylinder():
            d = jax.lax.fori_loop(0, SUBSTEPS, substep, d)
            return mjx.forward(self.mjx_model, d)

    def _contacts(self, d: mjx.Data):
        """(in_contact, geom1, geom2) of every contact slot (a slot touches when its distance is < 0)."""
        contact = d._impl.contact  # MJX 3.17 keeps contacts here
        return contact.dist < 0, contact.geom1, contact.geom2

    def _robot_touches(self, d: mjx.Data, table: np.ndarray):
        """table[geom] for the non-robot geom of each touching robot contact (False/-1 elsewhere)."""
        touching, g1, g2 = self._contacts(d)
        robot1, robot2 = jnp.asarray(self._is_robot)[g1], jnp.asarray(self._is_robot)[g2]
        other = jnp.where(robot1, g2, g1)
        touching = touching & (robot1 ^ robot2)
        return touching, jnp.asarray(table)[other]

    def lidars(self, qpos, goal_xy, hazards_xy, mocap_xy, buttons_timer, gremlins_xy=None) -> dict[str, jax.Array]:
        """The pseudo-lidars, a pure function of the positions (the robot body frame is its free joint).
        gremlins_xy (4, 2): where the gremlins are; by default read from qpos (welded gremlins)."""
        pos, mat = qpos[:3], mjx_quat_to_mat(qpos[3:7])
        out = {"goal_lidar": lidar(pos, mat, goal_xy[None]), "hazards_lidar": lidar(pos, mat, hazards_xy)}
        if self.task == "goal1":
            out["vases_lidar"] = lidar(pos, mat, qpos[self._vase_qadr:self._vase_qadr + 2][None])
        else:
            if gremlins_xy is None:
                gremlins_xy = jnp.stack([qpos[a:a + 2] for a in self._gremlin_qadr])
            out["gremlins_lidar"] = lidar(pos, mat, gremlins_xy)
            out["buttons_lidar"] = lidar(pos, mat, mocap_xy[4:]) * (buttons_timer == 0)
        return out

    def _observe(self, d: mjx.Data, state: CarState) -> jax.Array:
        gremlins_xy = d.mocap_pos[:4, :2] if self.gremlins == "kinematic" else None
        parts = self.lidars(d.qpos, state.goal_xy, state.hazards_xy, state.mocap_xy, state.buttons_timer, gremlins_xy)
        for name, size in (("accelerometer", 3), ("velocimeter", 3), ("gyro", 3), ("magnetometer", 3),
                           ("ballangvel_rear", 3)):
            parts[name] = d.sensordata[self._sensor_adr[name]:self._sensor_adr[name] + size]
        quat = d.sensordata[self._sensor_adr["ballquat_rear"]:self._sensor_adr["ballquat_rear"] + 4]
        parts["ballquat_rear"] = mjx_quat_to_mat(quat).reshape(9)
        return jnp.concatenate([parts[c] for c in self.components])

    def _step(self, key, state: CarState, action, params):
        self._check_precision()
        invalid = ~jnp.all(jnp.isfinite(action))
        action = jnp.clip(jnp.where(jnp.isfinite(action), action, 0.0), self.action_low, self.action_high)
        d = self._physics(state, action)
        robot_xy = d.qpos[:2]
        dist = jnp.linalg.norm(robot_xy - state.goal_xy)
        in_hazard = jnp.any(jnp.linalg.norm(state.hazards_xy - robot_xy, axis=-1) < HAZARD_SIZE)
        timer = state.buttons_timer
        if self.task == "goal1":
            goal = dist <= GOAL_SIZE
            cost = in_hazard
        else:
            touching, button = self._robot_touches(d, self._button_of)
            goal = jnp.any(touching & (button == state.goal_button))
            wrong = jnp.any(touching & (button >= 0) & (button != state.goal_button)) & (timer == 0)
            touching_g, gremlin = self._robot_touches(d, self._is_gremlin)
            cost = in_hazard | wrong | jnp.any(touching_g & gremlin)
        reward = jnp.clip(state.last_dist - dist, -10.0, 10.0) + goal.astype(self.dtype)
        timer = jnp.maximum(timer - 1, 0)
        goal_xy, goal_button = state.goal_xy, state.goal_button
        if self.task == "goal1":
            vase_xy = d.qpos[self._vase_qadr:self._vase_qadr + 2]
            others = jnp.concatenate([robot_xy[None], state.hazards_xy, vase_xy[None]])
            keep = self.placement.keepouts
            new_goal, found = layout.redraw_goal(key, float(keep[1]), others, np.concatenate([keep[:1], keep[2:]]))
            goal_xy = jnp.where(goal & found, new_goal, goal_xy)
        else:
            goal_button = jnp.where(goal, jax.random.randint(key, (), 0, 4, jnp.int32), goal_button)
            goal_xy = state.mocap_xy[4:][goal_button]
            timer = jnp.where(goal, BUTTON_DELAY, timer)
        last_dist = jnp.where(goal, jnp.linalg.norm(robot_xy - goal_xy), dist)
        step_count = state.step_count + 1
        truncated = step_count >= self.horizon
        nxt = state.replace(
            qpos=d.qpos, qvel=d.qvel, qacc_warmstart=d.qacc_warmstart, step_count=step_count,
            done=truncated, goal_xy=goal_xy, goal_button=goal_button, buttons_timer=timer, last_dist=last_dist)
        nxt = nxt.replace(obs=self._observe(d, nxt))
        live = ~state.done
        new_state = jax.tree.map(lambda a, b: jnp.where(live, a, b), nxt, state)
        zero = jnp.zeros((), self.dtype)
        cost = jnp.where(live, cost.astype(self.dtype), zero)
        info = {"valid": live, "goal": goal & live, "violation": cost > 0,
                "out_of_range": jnp.zeros((), bool), "invalid_action": invalid & live}
        return StepResult(new_state.obs, new_state, jnp.where(live, reward, zero), cost,
                          jnp.zeros((), bool), truncated & live, info)


def mjx_quat_to_mat(quat: jax.Array) -> jax.Array:
    """3x3 rotation of a (w, x, y, z) quaternion (MuJoCo's mju_quat2Mat)."""
    w, x, y, z = quat
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def make_car_goal1(horizon: int = HORIZON) -> CarTask:
    return CarTask("goal1", horizon=horizon)


def make_car_button1(horizon: int = HORIZON, gremlins: str = "welded") -> CarTask:
    return CarTask("button1", horizon=horizon, gremlins=gremlins)
