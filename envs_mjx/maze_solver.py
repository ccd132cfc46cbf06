"""MuJoCo's step for the maze model, written out for its 2 dofs: the same equations as MJX, fused.

Why: MJX runs the general pipeline (collision of every geom pair, a dense constraint problem, a
Newton solve with while loops) 500 times per env step; for this model almost all of that is zeros.
Written out, one substep is a few hundred flops and the maze runs 9-26x faster than MJX on the CPU
(22x at 256 envs, bench/RESULTS.md), with the same result as the MJX model (`envs_mjx.maze.mjx_xml`) to
float32 rounding (tests/test_maze_solver.py).

The model (see envs_mjx.maze): a tool of mass m on slide joints x, y (mass matrix m·I, joint damping c,
motor gear g), two coincident spheres of radius r, eight walls (four outer planes, four inner boxes),
tool-wall contacts with friction mu = 1 on a pyramidal cone, default solref / solimp, Euler with the
damping integrated implicitly. One substep of length h, as MuJoCo's `mj_step` does it:

1. Collision at the current position q: for each wall, the signed distance from the tool's surface
   (dist = |q - p| - r, p the closest wall point in the plane) and the normal n = (q - p) / |q - p|.
   Every wall spans the tool's centre height, so the closest point is always at that height.
2. Constraint rows of a contact (dist < 0), pyramidal with condim 3: MuJoCo's frame for a horizontal
   normal has one tangent in the plane, s = (-n_y, n_x), and one along z, which the slide joints cannot
   feel. So the four edges n +- mu t1, n +- mu t2 have the planar Jacobians n + s, n - s, n, n; the
   second sphere repeats all four. With identical rows merged: J = (n + s, n - s, n) with weights
   (2, 2, 4).
3. Impedance, stiffness, damping, regulariser (MJX `constraint._kbi`, `make_constraint`):
   imp = solimp's sigmoid of |dist| / width; k = 1 / (dmax² tc² dr²), b = 2 / (dmax tc);
   R = invweight (1 - imp) / imp with the pyramidal invweight 2 mu² (1 + mu²) w0 / impratio, D = 1 / R;
   aref = -b (J v) - k imp dist.
4. The constraint solve: qacc = argmin_a  m/2 |a - a0|² + sum_i  weight_i D_i / 2 · min(0, J_i a - aref_i)²,
   with a0 = (g u - c v) / m. The cost is strictly convex, so the minimiser is unique and any exact
   solver gives MuJoCo's converged answer. Here: Newton with an exact line search (the derivative
   along the step is piecewise linear and monotone; its root is found between the rows' breakpoints).
5. Euler, damping implicit: qacc_e = (m + h c)^-1 (m a0 + qfrc_constraint) = qacc · m / (m + h c)
   (at the minimiser qfrc_constraint = m (qacc - a0)); v += h qacc_e; q += h v.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# MuJoCo's defaults for the contact solver parameters (mjModel.geom_solref / geom_solimp, opt.impratio).
SOLREF = (0.02, 1.0)  # time constant, damping ratio
SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)  # dmin, dmax, width, mid, power
IMPRATIO = 1.0
FRICTION = 1.0
MINVAL = 1e-15  # mujoco.mjMINVAL
# Planar Jacobians of a contact's merged pyramid rows as (coefficient of n, coefficient of s) and the
# number of identical MuJoCo rows each stands for (2 spheres x the edges n +- mu s, n +- mu z).
ROW_N = np.array([1.0, 1.0, 1.0], np.float32)
ROW_S = np.array([FRICTION, -FRICTION, 0.0], np.float32)
ROW_WEIGHT = np.array([2.0, 2.0, 4.0], np.float32)
NEWTON_ITERATIONS = 3  # 2 already converge on a 2048-pair wall-rich sample (to 7e-9); 1 does not
MAX_CONTACTS = 2  # walls that can touch the tool at once (see constraint_rows)


def split(x) -> tuple[np.ndarray, np.ndarray]:
    """x (float64) as float32 hi + lo with hi + lo = x to ~1e-15: walls and radius kept exact in float32.

    Why: the contact stiffness is k ~ 2.8e3 s^-2, so rounding a wall at x = -0.3 to float32 (off by
    1.2e-8) changes the reference acceleration of a touching tool by 3e-5 m/s^2, and the chatter of a
    tool sliding along a wall turns that into a different final cost flag.
    """
    x = np.asarray(x, np.float64)
    hi = x.astype(np.float32)
    return hi, (x - hi.astype(np.float64)).astype(np.float32)


def contacts(q: jax.Array, q_low: jax.Array, walls, radius):
    """Per wall: signed distance of the tool's surface (<= 0 touching) and unit normal wall -> tool.

    q + q_low: (compensated) tool centres (..., 2); walls = (hi, lo) of (W, 4) boxes (x_min, x_max,
    y_min, y_max); radius = (hi, lo). Returns (..., W) distances and (..., W, 2) normals. The outer
    half-spaces are boxes just outside the arena, which gives the same distance and normal for any centre
    inside it. Differences are taken hi with hi first (exact when close) and the low parts added after,
    so a distance of 1e-6 keeps float64-like accuracy.
    """
    w_hi, w_lo = walls

    def gap(c, c_low, low_hi, low_lo, high_hi, high_lo):  # signed gap of coordinate c outside [low, high]
        below = (c - low_hi) + (c_low - low_lo)
        above = (c - high_hi) + (c_low - high_lo)
        return jnp.where(below < 0.0, below, jnp.where(above > 0.0, above, 0.0))

    dx = gap(q[..., 0:1], q_low[..., 0:1], w_hi[:, 0], w_lo[:, 0], w_hi[:, 1], w_lo[:, 1])
    dy = gap(q[..., 1:2], q_low[..., 1:2], w_hi[:, 2], w_lo[:, 2], w_hi[:, 3], w_lo[:, 3])
    norm = jnp.sqrt(dx * dx + dy * dy)
    normal = jnp.stack([dx, dy], -1) / jnp.maximum(norm, 1e-30)[..., None]
    return (norm - radius[0]) - radius[1], normal


def impedance(dist: jax.Array) -> jax.Array:
    """solimp's impedance at penetration |dist| (MJX constraint._kbi with the default solimp)."""
    dmin, dmax, width, mid, power = SOLIMP
    x = jnp.abs(dist) / width
    y = jnp.where(x < mid, x**power / mid ** (power - 1), 1.0 - (1.0 - x) ** power / (1.0 - mid) ** (power - 1))
    return jnp.where(x > 1.0, dmax, jnp.clip(dmin + y * (dmax - dmin), dmin, dmax))


def constraint_rows(q, q_low, v, walls, radius, invweight, timestep):
    """Rows of the contact problem at (q, v): J (K*3, 2), aref (K*3,), D·weight (K*3,), zero if inactive.

    Only the MAX_CONTACTS nearest walls get rows: in this maze every corridor is wider than the tool, so
    at most two walls (a corner) can touch it at once, and the solve is then 6 rows instead of 24.
    """
    dist, n = contacts(q, q_low, walls, radius)
    _, nearest = jax.lax.top_k(-dist, MAX_CONTACTS)
    dist, n = dist[nearest], n[nearest]
    s = jnp.stack([-n[:, 1], n[:, 0]], -1)
    jac = ROW_N[None, :, None] * n[:, None, :] + ROW_S[None, :, None] * s[:, None, :]  # (W, 3, 2)
    timeconst = max(SOLREF[0], 2.0 * timestep)
    dmax = SOLIMP[1]
    k = 1.0 / (dmax * dmax * timeconst * timeconst * SOLREF[1] * SOLREF[1])
    b = 2.0 / (dmax * timeconst)
    imp = impedance(dist)
    row_invweight = invweight * (1.0 + FRICTION**2) * 2.0 * FRICTION**2 / IMPRATIO
    r = jnp.maximum(row_invweight * (1.0 - imp) / imp, MINVAL)
    active = dist < 0.0
    aref = -b * (jac @ v) - (k * imp * dist)[:, None]
    weight = jnp.where(active, 1.0 / r, 0.0)[:, None] * ROW_WEIGHT[None, :]
    return jac.reshape(-1, 2), aref.reshape(-1), weight.reshape(-1)


def solve_acceleration(a0, mass, jac, aref, weight, iterations: int = NEWTON_ITERATIONS):
    """argmin_a m/2 |a - a0|² + sum_i w_i / 2 min(0, J_i a - aref_i)²: Newton with exact line search."""

    def newton(_, a):
        e = jac @ a - aref
        on = (e < 0.0) & (weight > 0.0)
        we = jnp.where(on, weight, 0.0)
        grad = mass * (a - a0) + jac.T @ (we * e)
        hess = mass * jnp.eye(2, dtype=a.dtype) + (jac * we[:, None]).T @ jac
        det = hess[0, 0] * hess[1, 1] - hess[0, 1] * hess[1, 0]
        step = -jnp.array([hess[1, 1] * grad[0] - hess[0, 1] * grad[1],
                           hess[0, 0] * grad[1] - hess[1, 0] * grad[0]]) / det
        return a + line_search(a, step, a0, mass, jac, aref, weight) * step

    return jax.lax.fori_loop(0, iterations, newton, a0)


def line_search(a, d, a0, mass, jac, aref, weight):
    """Exact minimiser alpha >= 0 of the cost along a + alpha d (its derivative is piecewise linear)."""
    e = jac @ a - aref
    g = jac @ d
    dmd = mass * (d @ d)
    dm0 = mass * (d @ (a - a0))
    # Breakpoints where row i switches; rows with g = 0 or no weight never switch.
    moving = (g != 0.0) & (weight > 0.0)
    brk = jnp.where(moving, -e / jnp.where(moving, g, 1.0), -jnp.inf)

    def slope(alpha):  # d/dalpha of the cost at alpha (alpha: (K,))
        ea = e[None, :] + alpha[:, None] * g[None, :]
        return alpha * dmd + dm0 + jnp.sum(jnp.where(ea < 0.0, weight * ea * g, 0.0), -1)

    # Left end of the segment holding the root: the largest breakpoint (or 0) where the slope is < 0.
    cand = jnp.concatenate([jnp.zeros(1, a.dtype), jnp.maximum(brk, 0.0)])
    left = jnp.max(jnp.where(slope(cand) < 0.0, cand, 0.0))
    right_candidates = jnp.where(brk > left, brk, jnp.inf)
    right = jnp.min(right_candidates)
    probe = jnp.where(jnp.isfinite(right), 0.5 * (left + right), left + 1.0)
    on = (e + probe * g < 0.0) & (weight > 0.0)
    we = jnp.where(on, weight, 0.0)
    slope_a = dmd + jnp.sum(we * g * g)
    slope_b = dm0 + jnp.sum(we * e * g)
    return jnp.where(slope_a > 0.0, jnp.maximum(-slope_b / slope_a, 0.0), 0.0)


def substep(q, q_low, v, force, damping, *, mass, walls, radius, invweight, timestep):
    """One MuJoCo Euler step of the maze model (module docstring): (q, q_low, v) -> (q', q_low', v').

    The position is carried as a compensated sum q + q_low (Kahan): a substep moves the tool by
    ~1e-7, below float32's resolution of a position (~3e-8 at 0.3) by only a few bits, and a tool
    pressed against a wall while it slides chatters in and out of contact at the 1e-6 level, so plain
    float32 accumulation changes which side of the wall the tool ends on (docs/maze.md).
    """
    a0 = (force - damping * v) / mass
    jac, aref, weight = constraint_rows(q, q_low, v, walls, radius, invweight, timestep)
    qacc = solve_acceleration(a0, mass, jac, aref, weight)
    v = v + timestep * qacc * (mass / (mass + timestep * damping))
    increment = timestep * v + q_low
    q_new = q + increment
    return q_new, increment - (q_new - q), v


def simulate(q, force, damping, substeps: int, unroll: int = 1, **model):
    """q after `substeps` substeps from rest under a constant generalised force (one env step).

    unroll: substeps per loop iteration; on a GPU a larger one may fuse more of the 500 substeps into
    one kernel (bench/maze.py measures it), with the same arithmetic.
    """

    def body(_, state):
        return substep(*state, force, damping, **model)

    q, q_low, _ = jax.lax.fori_loop(0, substeps, body, (q, jnp.zeros_like(q), jnp.zeros_like(q)), unroll=unroll)
    return q + q_low
