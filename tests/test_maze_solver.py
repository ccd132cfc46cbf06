"""The fused maze physics (envs_mjx.maze_solver) against MJX's general pipeline and against exact answers.

The env's default backend is the fused solver; tests/test_maze.py checks it against the CPU MuJoCo
reference of the original model. Here: its pieces on problems with known answers, one substep against
MJX's `mjx.forward` of the same model (no chaos: a single constraint solve), and the backend switch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import maze, maze_solver
from envs_mjx.maze import GEAR, TOOL_RADIUS, WALLS_64, make_maze


def random_problem(rng, rows):
    """A contact-like problem: unit-ish rows, positive weights, mass and unconstrained acceleration."""
    angle = rng.uniform(0, 2 * np.pi, rows)
    jac = np.stack([np.cos(angle), np.sin(angle)], -1) * rng.uniform(0.5, 1.5, (rows, 1))
    aref = rng.normal(0, 1, rows)
    weight = np.where(rng.random(rows) < 0.8, rng.uniform(0.1, 3.0, rows), 0.0)
    return 0.1, rng.normal(0, 1, 2), jac, aref, weight


def cost(a, mass, a0, jac, aref, weight):
    e = jac @ a - aref
    return 0.5 * mass * np.sum((a - a0) ** 2) + 0.5 * np.sum(weight * np.minimum(e, 0.0) ** 2)


def test_line_search_finds_the_exact_minimum_along_the_step():
    rng = np.random.default_rng(0)
    for _ in range(50):
        mass, a0, jac, aref, weight = random_problem(rng, 6)
        a, d = rng.normal(0, 1, 2), rng.normal(0, 1, 2)
        args = [jnp.asarray(x, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32) for x in (a, d, a0)]
        alpha = float(maze_solver.line_search(*args, mass, jnp.asarray(jac, jnp.float32),
                                              jnp.asarray(aref, jnp.float32), jnp.asarray(weight, jnp.float32)))
        grid = np.linspace(0.0, 10.0, 20001)
        costs = np.array([cost(a + g * d, mass, a0, jac, aref, weight) for g in grid])
        best = grid[np.argmin(costs)]
        assert alpha >= 0.0
        # exact within the grid's resolution, and never worse than the best grid point beyond rounding
        assert abs(alpha - best) <= 1e-3 or best == grid[-1]
        assert cost(a + alpha * d, mass, a0, jac, aref, weight) <= costs.min() + 1e-5 * (1 + abs(costs.min()))


def test_solve_satisfies_the_optimality_condition():
    """The cost is strictly convex and C1, so its minimiser is where the gradient vanishes.

    These random problems (rows in any direction) need up to 5 Newton steps; the maze's own problems
    (rows n + s, n - s, n of at most two walls) converge in 2, see test_one_substep_equals_mjx and
    docs/maze.md, hence the env's NEWTON_ITERATIONS = 3."""
    rng = np.random.default_rng(1)
    for rows in (1, 3, 6):
        for _ in range(30):
            mass, a0, jac, aref, weight = random_problem(rng, rows)
            a = np.asarray(maze_solver.solve_acceleration(
                jnp.asarray(a0, jnp.float32), mass, jnp.asarray(jac, jnp.float32),
                jnp.asarray(aref, jnp.float32), jnp.asarray(weight, jnp.float32), iterations=8), np.float64)
            e = jac @ a - aref
            grad = mass * (a - a0) + jac.T @ (weight * np.minimum(e, 0.0))
            scale = mass * np.abs(a0).max() + np.abs(jac.T @ (weight * np.abs(aref))).max()
            assert np.abs(grad).max() <= 1e-5 * scale, (rows, grad, scale)


def test_no_contact_means_free_flight():
    """Away from the walls a substep is MuJoCo's Euler with implicit damping: v' = (m v + h f) / (m + h c)."""
    env = make_maze()
    model = env._fused_model
    q, v, f, c = jnp.array([0.0, 0.0]), jnp.array([0.01, -0.02]), jnp.array([0.004, 0.001]), 0.01
    q1, low, v1 = maze_solver.substep(q, jnp.zeros(2), v, f, c, **model)
    m, h = model["mass"], model["timestep"]
    np.testing.assert_allclose(v1, (m * np.asarray(v) + h * np.asarray(f)) / (m + h * c), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(q1) + np.asarray(low), h * np.asarray(v1), rtol=1e-6, atol=1e-12)


def test_contact_distance_and_normal_are_exact():
    """Distances against a float64 twin near every wall, normals of unit length pointing into the arena."""
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.275, 0.275, (4000, 2))
    w = WALLS_64
    x, y = pts[:, 0:1], pts[:, 1:2]
    dx = np.maximum(np.maximum(w[:, 0] - x, x - w[:, 1]), 0.0)
    dy = np.maximum(np.maximum(w[:, 2] - y, y - w[:, 3]), 0.0)
    expected = np.sqrt(dx * dx + dy * dy) - TOOL_RADIUS
    hi = jnp.asarray(pts, jnp.float32)
    low = jnp.asarray(pts - np.asarray(hi, np.float64), jnp.float32)
    dist, normal = maze_solver.contacts(hi, low, maze.WALLS_SPLIT, maze.RADIUS_SPLIT)
    dist = np.asarray(dist, np.float64)
    near = expected < 0.01  # near a wall: float64-like accuracy; far away float32 rounding of ~0.5
    np.testing.assert_allclose(dist[near], expected[near], atol=1e-8)
    np.testing.assert_allclose(dist, expected, rtol=1e-6, atol=1e-8)
    outside = expected > -TOOL_RADIUS  # a centre inside a box (never reached) has no normal
    np.testing.assert_allclose(np.linalg.norm(np.asarray(normal), axis=-1)[outside], 1.0, atol=1e-6)
    # the closest wall's normal points from the wall to the tool centre
    pts, expected, normal = pts[outside.all(-1)], expected[outside.all(-1)], np.asarray(normal)[outside.all(-1)]
    i = np.argmin(expected, -1)
    n = normal[np.arange(len(pts)), i]
    closest = np.stack([np.clip(pts[:, 0], w[i, 0], w[i, 1]), np.clip(pts[:, 1], w[i, 2], w[i, 3])], -1)
    assert np.all(np.sum(n * (pts - closest), -1) > 0)


def test_one_substep_equals_mjx():
    """qacc of one constraint solve = MJX's `mjx.forward` of the same model, at states pressed into walls
    (faces and corners, penetration up to 1e-4, random velocity and control)."""
    env = make_maze()
    rng = np.random.default_rng(3)
    # Random centres moved along the nearest wall's normal to a penetration in [0, 1e-4]: faces, the
    # inner walls' end edges, and the arena's corners (where two walls touch).
    w = WALLS_64
    lo, hi = np.stack([w[:, 0], w[:, 2]], -1), np.stack([w[:, 1], w[:, 3]], -1)
    pts = rng.uniform(-0.275, 0.275, (512, 2))
    inside = np.any(np.all((pts[:, None, :] >= lo) & (pts[:, None, :] <= hi), -1), -1)
    pts = pts[~inside][:256]
    qs = []
    for p in pts:
        closest = np.clip(p[None, :], lo, hi)
        k = np.argmin(np.linalg.norm(p - closest, axis=-1))
        n = (p - closest[k]) / np.linalg.norm(p - closest[k])
        qs.append(closest[k] + n * (TOOL_RADIUS - rng.uniform(0.0, 1e-4)))
    qs[:8] = [np.array([sx * 0.275, sy * 0.275]) + rng.uniform(0, 5e-5, 2) * [sx, sy]
              for sx in (-1, 1) for sy in (-1, 1)] * 2
    qs = jnp.asarray(np.array(qs), jnp.float32)
    vs = jnp.asarray(rng.normal(0, 0.02, (256, 2)), jnp.float32)
    us = jnp.asarray(rng.uniform(-0.1, 0.1, (256, 2)), jnp.float32)

    def mjx_qacc(q, v, u):
        d = env._mjx_data.replace(qpos=q, qvel=v, ctrl=u)
        return mjx.forward(env.mjx_model, d).qacc

    model = env._fused_model

    def fused_qacc(q, v, u):
        a0 = (GEAR * u - maze.DAMPING * v) / model["mass"]
        jac, aref, weight = maze_solver.constraint_rows(q, jnp.zeros(2), v, model["walls"], model["radius"],
                                                         model["invweight"], model["timestep"])
        return maze_solver.solve_acceleration(a0, model["mass"], jac, aref, weight), jnp.any(weight > 0)

    expected = np.asarray(jax.jit(jax.vmap(mjx_qacc))(qs, vs, us))
    got, touching = map(np.asarray, jax.jit(jax.vmap(fused_qacc))(qs, vs, us))
    assert touching.mean() > 0.9  # the states do press into walls
    scale = np.abs(expected).max(-1)
    err = np.abs(got - expected).max(-1)
    print(f"max |qacc - MJX| / |qacc_MJX|: {np.max(err / scale):.2e}")
    # MJX keeps the walls in float32 (x = -0.3 is off by 1.2e-8; one ulp at 0.3 is 3e-8), and the contact
    # stiffness k ~ 2.8e3 s^-2 turns one ulp of distance into 8e-5 m/s^2: that is the absolute budget.
    stiffness_ulp = 2770.0 * np.spacing(np.float32(0.3))
    np.testing.assert_array_less(err, 1e-4 * scale + stiffness_ulp)


def test_backends():
    with pytest.raises(ValueError, match="unknown maze backend 'warp'.*fused, mjx"):
        make_maze(backend="warp")
    with pytest.raises(ValueError, match="tool_spheres=1"):
        make_maze(tool_spheres=1)
    assert make_maze().backend == "fused" and make_maze(backend="mjx", tool_spheres=1).backend == "mjx"
