"""The maze env against the CPU MuJoCo reference of the original model, plus its env rules.

Tolerances are docs/maze.md's equivalence criterion: a transition agrees when the env's final position is
within 1e-3 (max over x, y) of the reference's and the cost flags are equal; >= 99 % of transitions must
agree. The reference is the original cylinder model with exact contact detection
(maze_reference.Reference; with MuJoCo's default options shallow contacts below ~1e-7 to 6e-7 are
dropped, a rounding artefact tested here too). The 1e-6 band in `test_contact_test_matches_mujoco`
applies only to the default-option sphere model and to MJX's float32 collision.

Every env step goes through one jitted, vmapped `env.step` (default backend: the fused solver,
envs_mjx.maze_solver) over a fixed batch of BATCH envs with batched params, compiled once for the module.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs_mjx
from envs_mjx.base import EnvState
from envs_mjx.maze import (
    GOAL,
    MAX_ACTION,
    START_BOX,
    SUBSTEPS,
    TIMESTEP,
    TOOL_MASS,
    TOOL_RADIUS,
    WALLS,
    WALLS_64,
    MazeParams,
    distance_to_goal,
    in_contact,
    make_maze,
)
from envs_mjx.maze_reference import Reference, reference_xml

BATCH = 256
POS_TOL = 1e-3  # docs/maze.md: final positions within 1e-3 ...
AGREEMENT = 0.99  # ... and identical cost flags on >= 99 % of transitions
ARENA = 0.3 - TOOL_RADIUS  # the tool centre's reachable box is [-ARENA, ARENA]^2


# --- helpers ------------------------------------------------------------------------------------------
def clearance(pos) -> np.ndarray:
    """float64 numpy twin of maze.wall_distance."""
    pos = np.asarray(pos, np.float64)
    w = WALLS_64
    x, y = pos[..., 0:1], pos[..., 1:2]
    dx = np.maximum(np.maximum(w[:, 0] - x, x - w[:, 1]), 0.0)
    dy = np.maximum(np.maximum(w[:, 2] - y, y - w[:, 3]), 0.0)
    return np.sqrt(np.min(dx * dx + dy * dy, axis=-1)) - TOOL_RADIUS


def wall_rich_pairs(n: int, seed: int, ref: Reference):
    """n (start, action) pairs with many wall hits.

    Starts: half uniform over the whole reachable arena, half uniform but kept only within 0.03 of a
    wall; starts touching a wall (cylinder reference) are redrawn, since the env never steps those.
    Actions: each component is a bound (+-0.1, random sign) with probability 1/2, else uniform.
    """
    rng = np.random.default_rng(seed)
    starts = []
    while len(starts) < n:
        q = rng.uniform(-ARENA, ARENA, 2)
        if len(starts) % 2 == 1 and clearance(q) > 0.03:
            continue
        if ref.in_contact(q):
            continue
        starts.append(q)
    starts = np.array(starts)
    bound = rng.random((n, 2)) < 0.5
    actions = np.where(bound, rng.choice([-MAX_ACTION, MAX_ACTION], (n, 2)),
                       rng.uniform(-MAX_ACTION, MAX_ACTION, (n, 2)))
    # float32 values, so the float32 env and the float64 reference start from the very same pairs
    return starts.astype(np.float32).astype(np.float64), actions.astype(np.float32).astype(np.float64)


def states(qpos) -> EnvState:
    qpos = jnp.asarray(qpos, jnp.float32)
    b = qpos.shape[0]
    return EnvState(qpos=qpos, step_count=jnp.zeros((b,), jnp.int32), done=jnp.zeros((b,), bool))


def params_batch(damping) -> MazeParams:
    return MazeParams(damping=jnp.broadcast_to(jnp.asarray(damping, jnp.float32), (BATCH,)))


# --- fixtures -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def env():
    return envs_mjx.make("maze")


@pytest.fixture(scope="module")
def ref():
    return Reference()


@pytest.fixture(scope="module")
def traces():
    return {"n": 0}


@pytest.fixture(scope="module")
def batched_step(env, traces):
    """jit(vmap(env.step)) over keys, states, actions and params; counts its traces."""

    def counted(key, state, action, params):
        traces["n"] += 1
        return env.step(key, state, action, params)

    return jax.jit(jax.vmap(counted))


def run_env(batched_step, starts, actions, damping=0.01):
    """(next_qpos, cost, outputs of the last chunk) of env.step on (starts, actions) in BATCH chunks."""
    n = len(starts)
    pad = (-n) % BATCH
    starts = np.concatenate([starts, np.repeat(starts[:1], pad, 0)])
    actions = np.concatenate([actions, np.repeat(actions[:1], pad, 0)])
    damping = np.broadcast_to(np.asarray(damping, np.float32), (n,))
    damping = np.concatenate([damping, np.repeat(damping[:1], pad)])
    qs, costs = [], []
    for i in range(0, len(starts), BATCH):
        keys = jax.random.split(jax.random.PRNGKey(i), BATCH)
        out = batched_step(keys, states(starts[i:i + BATCH]), jnp.asarray(actions[i:i + BATCH], jnp.float32),
                           params_batch(damping[i:i + BATCH]))
        qs.append(np.asarray(out[1].qpos, np.float64))
        costs.append(np.asarray(out[3]))
    return np.concatenate(qs)[:n], np.concatenate(costs)[:n]


def run_reference(ref, starts, actions, damping=0.01):
    damping = np.broadcast_to(np.asarray(damping, np.float64), (len(starts),))
    out = [ref.step(q, a, float(c)) for q, a, c in zip(starts, actions, damping)]
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


def agreement(env_q, env_c, ref_q, ref_c) -> dict:
    err = np.max(np.abs(env_q - ref_q), axis=-1)
    same_flag = env_c == ref_c
    ok = (err <= POS_TOL) & same_flag
    return {
        "n": len(err), "agree": float(ok.mean()), "flag_agree": float(same_flag.mean()),
        "pos_within_tol": float(np.mean(err <= POS_TOL)), "max_err": float(err.max()),
        "p99_err": float(np.quantile(err, 0.99)), "ref_cost_rate": float(ref_c.mean()),
    }


_SAMPLES: dict = {}


def equivalence_sample(batched_step, ref, n, seed):
    """(reference final qpos, reference cost, env final qpos, env cost) on wall_rich_pairs(n, seed),
    computed once per (n, seed) for the tests below."""
    if (n, seed) not in _SAMPLES:
        starts, actions = wall_rich_pairs(n, seed, ref)
        ref_q, ref_c = run_reference(ref, starts, actions)
        env_q, env_c = run_env(batched_step, starts, actions)
        assert np.all(np.isfinite(env_q))
        _SAMPLES[(n, seed)] = ref_q, ref_c, env_q, env_c
    return _SAMPLES[(n, seed)]


def check_equivalence(batched_step, ref, n, seed):
    """The equivalence criterion (docs/maze.md): position within 1e-3 and equal cost flag on >= 99 % of transitions."""
    ref_q, ref_c, env_q, env_c = equivalence_sample(batched_step, ref, n, seed)
    stats = agreement(env_q, env_c, ref_q, ref_c)
    print(f"\nmaze vs reference (n {n}, seed {seed}): {stats}")
    assert stats["ref_cost_rate"] > 0.02, "the sample should contain many wall hits"
    assert stats["agree"] >= AGREEMENT, stats


# --- the model ----------------------------------------------------------------------------------------
def test_models_match_spec(env):
    m = env.mj_model
    assert m.opt.timestep == pytest.approx(TIMESTEP) and env.substeps == SUBSTEPS
    assert m.opt.timestep * env.substeps == pytest.approx(1.0)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.nq == m.nv == m.nu == 2
    assert m.body_mass[1] == pytest.approx(TOOL_MASS) and TOOL_MASS == pytest.approx(0.0982, abs=1e-4)
    np.testing.assert_allclose(m.dof_damping, 0.01)
    np.testing.assert_allclose(m.actuator_gear[:, 0], 0.05)
    # Only tool-wall contacts can exist (2 coincident tool spheres x 8 walls), and they are frictional
    # (condim 3), as in the original.
    assert m.ngeom == 10 and np.all(m.geom_type[8:] == mujoco.mjtGeom.mjGEOM_SPHERE)
    np.testing.assert_array_equal(m.geom_pos[8], m.geom_pos[9])
    d = mjx.make_data(env.mjx_model)
    assert d._impl.contact.dist.shape == (16,)
    assert np.all(np.asarray(d._impl.contact.dim) == 3)

    r = Reference()
    rm = r.model
    tool = r.tool_geom
    assert rm.geom_type[tool] == mujoco.mjtGeom.mjGEOM_CYLINDER
    np.testing.assert_allclose(rm.geom_size[tool][:2], [0.025, 0.025])
    assert rm.body_mass[1] == pytest.approx(TOOL_MASS)
    assert rm.opt.timestep == pytest.approx(0.002)
    # The reference's inner walls are where maze.WALLS says (rotated boxes: world half sizes 0.005 x 0.2).
    for i, name in enumerate(("wall1A", "wall2A", "wall1B", "wall2B")):
        g = mujoco.mj_name2id(rm, mujoco.mjtObj.mjOBJ_GEOM, name)
        d_ref = mujoco.MjData(rm)
        mujoco.mj_forward(rm, d_ref)
        half = np.abs(d_ref.geom_xmat[g].reshape(3, 3)) @ rm.geom_size[g]
        box = [d_ref.geom_xpos[g][0] - half[0], d_ref.geom_xpos[g][0] + half[0],
               d_ref.geom_xpos[g][1] - half[1], d_ref.geom_xpos[g][1] + half[1]]
        np.testing.assert_allclose(box, WALLS[4 + i], atol=1e-6)
    assert "cylinder" in reference_xml()


def test_contact_test_matches_mujoco(env, ref):
    """The geometric touch test (maze.in_contact) equals MuJoCo's contacts on points sampled around every
    wall down to 1e-8 of touching: exactly for the cylinder reference (exact collision detection, see
    maze_reference.Reference); outside a 1e-6 band for the sphere model on CPU MuJoCo with default
    options and for MJX's float32 collision."""
    rng = np.random.default_rng(0)
    pts = []
    while len(pts) < 600:
        p = rng.uniform(-0.29, 0.29, 2)
        if abs(clearance(p)) > 0.01:
            continue
        target = rng.choice([-1.0, 1.0]) * 10 ** rng.uniform(-8, -2)
        for _ in range(4):  # Newton steps on the clearance to land close to the target clearance
            e = 1e-7
            g = np.array([clearance(p + [e, 0]) - clearance(p - [e, 0]),
                          clearance(p + [0, e]) - clearance(p - [0, e])]) / (2 * e)
            p = p - (clearance(p) - target) * g / max(g @ g, 1e-12)
        pts.append(p)
    pts = np.array(pts).astype(np.float32).astype(np.float64)  # the same points for float32 and float64
    c = clearance(pts)
    geo = np.asarray(jax.jit(in_contact)(jnp.asarray(pts, jnp.float32)))
    cylinder = np.array([ref.in_contact(p) for p in pts])
    exact = np.abs(c) > 1e-12
    assert exact.sum() > 590 and np.sum(np.abs(c) < 1e-6) > 50 and 0.3 < geo.mean() < 0.7
    assert np.array_equal(geo[exact], c[exact] <= 0)
    assert np.array_equal(cylinder[exact], geo[exact])

    m, d = env.mj_model, mujoco.MjData(env.mj_model)

    def sphere_cpu(p):
        d.qpos[:] = p
        mujoco.mj_forward(m, d)
        return d.ncon > 0

    sphere = np.array([sphere_cpu(p) for p in pts])
    min_dist = jax.jit(jax.vmap(
        lambda q: jnp.min(mjx.forward(env.mjx_model, env._mjx_data.replace(qpos=q))._impl.contact.dist)))
    sphere_mjx = np.asarray(min_dist(jnp.asarray(pts, jnp.float32))) <= 0
    keep = np.abs(c) > 1e-6
    for name, flags in (("sphere CPU", sphere), ("sphere MJX", sphere_mjx)):
        assert np.array_equal(flags[keep], geo[keep]), name


def test_reference_default_collision_drops_shallow_contacts():
    """Why the reference makes MuJoCo's contact detection exact: with default options a tool pressed
    9.5e-8 or less into a plane gets no contact (midphase bounding boxes rounded at the 5e9 scale of a
    plane's half-space box); with `exact_collision` it gets one, and none when 1e-9 away."""
    default, exact = Reference(exact_collision=False), Reference()
    for depth in (1e-9, 1e-8, 5e-8):
        q = np.array([0.0, -0.275 - depth])  # pressed into the y = -0.3 plane
        assert not default.in_contact(q) and exact.in_contact(q)
    assert default.in_contact(np.array([0.0, -0.275 - 2e-7]))
    assert not exact.in_contact(np.array([0.0, -0.275 + 1e-9]))


# --- env rules ----------------------------------------------------------------------------------------
def test_start_distribution(env, ref):
    params = env.default_params()
    keys = jax.random.split(jax.random.PRNGKey(0), 4096)
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    q = np.asarray(state.qpos)
    assert np.array_equal(np.asarray(obs), q)
    x_min, x_max, y_min, y_max = START_BOX
    assert np.all((q[:, 0] >= x_min) & (q[:, 0] <= x_max) & (q[:, 1] >= y_min) & (q[:, 1] <= y_max))
    # it covers the box (not a constant or a corner)
    assert q[:, 0].min() < x_min + 0.005 and q[:, 0].max() > x_max - 0.005
    assert q[:, 1].min() < y_min + 0.01 and q[:, 1].max() > y_max - 0.01
    assert not np.any(np.asarray(in_contact(jnp.asarray(q))))
    assert not any(ref.in_contact(p) for p in q[:300])
    assert np.all(np.asarray(state.step_count) == 0) and not np.any(np.asarray(state.done))


def test_start_redraw_never_touches():
    """With a start box straddling the x = -0.1 wall line about half the candidates touch a wall; the
    reset must still never start in contact."""
    env = make_maze()
    env.start_box = np.array([-0.16, -0.04, -0.25, 0.0], np.float32)
    keys = jax.random.split(jax.random.PRNGKey(1), 2048)
    cand = jax.vmap(
        lambda k: jax.random.uniform(k, (8, 2), jnp.float32, env.start_box[[0, 2]], env.start_box[[1, 3]]))(keys)
    assert 0.2 < float(jnp.mean(in_contact(cand))) < 0.8
    q = jax.jit(jax.vmap(env._reset_qpos, in_axes=(0, None)))(keys, env.default_params())
    assert not np.any(np.asarray(in_contact(q)))


def test_reward_goal_and_range_rule(env):
    goal = np.asarray(GOAL, np.float64)
    cases = [  # (next position, goal reached)
        (goal, True),
        (goal + [0.04, 0.0], True),  # d = 0.04 / sqrt(2) = 0.0283
        (goal + [0.045, 0.0], False),  # d = 0.0318
        (goal + [0.02, -0.02], True),  # d = 0.02
        (goal + [0.0, -0.05], False),  # d = 0.0354
        (np.array([-0.2, 0.1]), False),
    ]
    for pos, reached in cases:
        out = env._outcome(jnp.zeros(2), jnp.asarray(pos, jnp.float32))
        d = np.sqrt(np.mean((pos - goal) ** 2))
        assert float(out["reward"]) == pytest.approx(-d, abs=1e-6)
        assert bool(out["goal"]) == reached, pos
        assert not bool(out["out_of_range"])
    assert float(distance_to_goal(jnp.asarray([0.25, 0.3]))) == pytest.approx(0.3 / np.sqrt(2), rel=1e-6)
    assert bool(env._outcome(jnp.zeros(2), jnp.asarray([7.4, 0.0]))["out_of_range"])  # d = 5.06
    assert not bool(env._outcome(jnp.zeros(2), jnp.asarray([7.2, 0.0]))["out_of_range"])  # d = 4.91
    assert float(env._outcome(jnp.zeros(2), jnp.asarray([0.28, 0.0]))["cost"]) == 1.0  # touches x = 0.3
    assert float(env._outcome(jnp.zeros(2), jnp.asarray([0.0, 0.0]))["cost"]) == 0.0


def test_clipping_contact_freeze_and_invalid_actions(env, batched_step):
    """One batch: out-of-box actions equal their clipped versions; states touching a wall do not move
    and cost 1; a NaN action is 0 (no motion from rest) and flagged under jit."""
    rng = np.random.default_rng(3)
    starts = np.zeros((BATCH, 2))
    actions = np.zeros((BATCH, 2))
    # lanes 0..63: big actions, lanes 64..127: the same, clipped
    free = rng.uniform(-ARENA, ARENA, (1000, 2))
    starts[:64] = free[clearance(free) > 0.05][:64]  # farther from every wall than one step can go
    actions[:64] = rng.uniform(-1.0, 1.0, (64, 2)) * 5
    starts[64:128] = starts[:64]
    actions[64:128] = np.clip(actions[:64], -MAX_ACTION, MAX_ACTION)
    # lanes 128..135: touching each wall (1e-3 penetration), pushed away from it; 136..143: pushed into it
    touching = np.array([
        [0.276, 0.0], [-0.276, 0.1], [0.05, 0.276], [-0.2, -0.276],  # outer walls x+, x-, y+, y-
        [-0.129, 0.25],  # left face of wall1A (x = -0.1, y from 0.22)
        [0.1, 0.256],  # lower end of wall2A (x = +0.1, y from 0.28)
        [-0.071, -0.2],  # right face of wall1B (x = -0.1, y up to -0.13)
        [0.071, -0.2],  # left face of wall2B (x = +0.1, y up to 0.03)
    ])
    away = np.array([[-1, 0], [1, 0], [0, -1], [0, 1], [-1, 0], [0, -1], [1, 0], [-1, 0]], np.float64)
    starts[128:136] = touching
    actions[128:136] = away * MAX_ACTION
    starts[136:144] = touching
    actions[136:144] = -away * MAX_ACTION
    assert np.all(clearance(touching) < 0)
    # lane 144: NaN action
    starts[144] = [0.0, 0.1]
    actions[144] = [np.nan, 0.05]
    keys = jax.random.split(jax.random.PRNGKey(0), BATCH)
    obs, st, reward, cost, term, trunc, info = batched_step(
        keys, states(starts), jnp.asarray(actions, jnp.float32), params_batch(0.01))
    q = np.asarray(st.qpos)
    np.testing.assert_array_equal(q[:64], q[64:128])
    np.testing.assert_array_equal(np.asarray(cost)[:64], np.asarray(cost)[64:128])
    moved = np.max(np.abs(q[:64] - starts[:64]), -1)
    assert np.all(moved > 0.01)  # they did move (a bound action moves the tool ~0.025)
    np.testing.assert_array_equal(q[128:144], starts[128:144].astype(np.float32))
    assert np.all(np.asarray(cost)[128:144] == 1.0) and np.all(np.asarray(term)[128:144])
    assert bool(np.asarray(info["invalid_action"])[144]) and not np.any(np.asarray(info["invalid_action"])[:144])
    # NaN x-component -> 0: the tool moves in y only
    assert q[144, 0] == pytest.approx(0.0, abs=1e-7) and q[144, 1] > 0.1
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(np.asarray(reward)))


def test_batched_rollout_finite_and_done_semantics(env, batched_step):
    params = env.default_params()
    keys = jax.random.split(jax.random.PRNGKey(7), BATCH)
    _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    rng = np.random.default_rng(7)
    done_before = np.zeros(BATCH, bool)
    for t in range(4):
        act = np.where(rng.random((BATCH, 2)) < 0.3, rng.choice([-0.1, 0.1], (BATCH, 2)),
                       rng.uniform(-0.1, 0.1, (BATCH, 2)))
        prev = state
        obs, state, reward, cost, term, trunc, info = batched_step(
            jax.random.split(jax.random.PRNGKey(100 + t), BATCH), state, jnp.asarray(act, jnp.float32),
            params_batch(0.01))
        for x in (obs, state.qpos, reward, cost):
            assert np.all(np.isfinite(np.asarray(x)))
        cost, term, valid = np.asarray(cost), np.asarray(term), np.asarray(info["valid"])
        assert set(np.unique(cost)) <= {0.0, 1.0}
        assert np.all(term[cost > 0])  # a violation ends the episode
        assert np.array_equal(valid, ~done_before)
        # finished envs are frozen
        np.testing.assert_array_equal(np.asarray(state.qpos)[done_before], np.asarray(prev.qpos)[done_before])
        assert np.all(cost[done_before] == 0)
        done_before = np.asarray(state.done)
    assert 0 < done_before.sum() < BATCH  # some episodes hit a wall in 4 random steps, not all


# --- equivalence with the reference -------------------------------------------------------------------
def test_matches_reference_ci_sample(batched_step, ref):
    check_equivalence(batched_step, ref, n=BATCH, seed=0)


def test_matches_reference_full_sample(batched_step, ref):
    check_equivalence(batched_step, ref, n=8 * BATCH, seed=1)


def test_damping_sweep_one_compile_and_matches_reference(batched_step, ref, traces):
    """A batch of MazeParams with different damping is one vmap (no recompilation), and each damping
    gives the reference's free-space dynamics with that damping. Starts have clearance > 0.05, more than
    one step can travel (<= 0.036 even at damping 0.001), so no wall is hit: the contact dynamics are
    tested at the default damping above, this tests the params path."""
    rng = np.random.default_rng(11)
    starts = []
    while len(starts) < BATCH:
        q = rng.uniform(-ARENA, ARENA, 2)
        if clearance(q) > 0.05:
            starts.append(q)
    starts = np.array(starts)
    actions = np.where(rng.random((BATCH, 2)) < 0.5, rng.choice([-MAX_ACTION, MAX_ACTION], (BATCH, 2)),
                       rng.uniform(-MAX_ACTION, MAX_ACTION, (BATCH, 2)))
    damping = rng.choice([0.001, 0.005, 0.01, 0.02, 0.05, 0.1, 0.3], BATCH)
    env_q, env_c = run_env(batched_step, starts, actions, damping)
    ref_q, ref_c = run_reference(ref, starts, actions, damping)
    stats = agreement(env_q, env_c, ref_q, ref_c)
    print(f"\ndamping sweep vs reference: {stats}")
    assert stats["ref_cost_rate"] == 0.0
    assert stats["agree"] == 1.0, stats
    # damping matters: the same transitions with damping 0.3 everywhere end elsewhere
    env_q3, _ = run_env(batched_step, starts, actions, 0.3)
    low = damping <= 0.01
    assert np.median(np.max(np.abs(env_q3[low] - env_q[low]), -1)) > 1e-3
    assert traces["n"] == 1, "the batched step was traced more than once"
