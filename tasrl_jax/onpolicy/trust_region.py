"""The trust-region machinery of TRPO and CPO, on flat parameter vectors, all pure and jittable.

    fvp = fisher_vector_product(dist_fn, theta, damping)       # v -> (F + damping I) v, no dense F
    x = conjugate_gradient(fvp, g, iterations)                 # ≈ (F + damping I)^{-1} g
    step, case = cpo_step(g, b, c, F^{-1} g, F^{-1} b, max_kl) # the dual solve of Achiam et al. (2017)
    theta, k = backtracking_line_search(accept_fn, theta, step, decay, steps)

`dist_fn(theta) -> (mean, log_std)`, each (B, A), is the policy's Gaussian on the batch. The Fisher of
the mean KL(π_old ‖ π_θ) at θ_old is Jᵀ M J / B with J the Jacobian of dist_fn and M the Gaussian's
Fisher in (mean, log_std): 1/σ² per mean and 2 per log-std; J v is one jvp and Jᵀ u one vjp.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

EPS = 1e-8


def fisher_vector_product(dist_fn: Callable, theta: jax.Array, damping: float) -> Callable:
    """v -> (F(θ) + damping·I) v for the Fisher F of the batch-mean KL of dist_fn's Gaussians at θ."""
    (mean, log_std), vjp_fn = jax.vjp(dist_fn, theta)
    batch = mean.shape[0]
    inv_var = jnp.exp(-2.0 * jax.lax.stop_gradient(log_std))

    def fvp(v: jax.Array) -> jax.Array:
        _, (d_mean, d_log_std) = jax.jvp(dist_fn, (theta,), (v,))
        (product,) = vjp_fn((inv_var * d_mean / batch, 2.0 * d_log_std / batch))
        return product + damping * v

    return fvp


def conjugate_gradient(matvec: Callable, b: jax.Array, iterations: int, tolerance: float = 1e-10) -> jax.Array:
    """x ≈ A⁻¹ b for a symmetric positive-definite A given as matvec, in `iterations` CG steps (the
    iterate stops moving once the squared residual is below `tolerance`)."""

    def body(_, carry):
        x, r, p, rr = carry
        active = rr > tolerance
        ap = matvec(p)
        alpha = jnp.where(active, rr / (jnp.dot(p, ap) + EPS), 0.0)
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = jnp.dot(r, r)
        p = jnp.where(active, r + rr_new / (rr + EPS) * p, p)
        return x, r, p, jnp.where(active, rr_new, rr)

    x0 = jnp.zeros_like(b)
    x, _, _, _ = jax.lax.fori_loop(0, iterations, body, (x0, b, b, jnp.dot(b, b)))
    return x


def trpo_step(g: jax.Array, f_inv_g: jax.Array, max_kl: float) -> jax.Array:
    """The natural-gradient step scaled to the trust region's edge: √(2δ / gᵀF⁻¹g) F⁻¹g."""
    return jnp.sqrt(2.0 * max_kl / (jnp.dot(g, f_inv_g) + EPS)) * f_inv_g


# CPO's cases (safety-starter-agents' numbering): what the linearised problem looks like.
CPO_INFEASIBLE = 0  # no point of the trust region satisfies the constraint: recovery step only
CPO_INFEASIBLE_NOW = 1  # c > 0 but part of the trust region is feasible
CPO_PARTLY_FEASIBLE = 2  # c < 0 and the constraint cuts the trust region
CPO_ALL_FEASIBLE = 3  # c < 0 and the whole trust region is feasible: a TRPO step
CPO_NO_COST_GRADIENT = 4  # b ≈ 0 and c < 0: a TRPO step


def cpo_step(g, b, c, f_inv_g, f_inv_b, max_kl) -> tuple[jax.Array, jax.Array]:
    """The step x of  max gᵀx  s.t.  c + bᵀx ≤ 0,  ½ xᵀFx ≤ δ  (Achiam et al. 2017, Appendix 10.2),
    and which case (CPO_* above) applied.

    g: gradient of the reward surrogate, b: of the cost surrogate (same unit as c), c = Ĵ_C − limit.
    With q = gᵀF⁻¹g, r = gᵀF⁻¹b, s = bᵀF⁻¹b the dual is solved in closed form over λ ≥ 0, ν ≥ 0:
    x = (F⁻¹g − ν F⁻¹b) / λ. When no feasible point exists the step is the recovery step
    x = −√(2δ / s) F⁻¹b, which decreases the cost the most within the trust region.
    """
    q, r, s = jnp.dot(g, f_inv_g), jnp.dot(g, f_inv_b), jnp.dot(b, f_inv_b)
    two_delta = 2.0 * max_kl
    a_term = q - r**2 / (s + EPS)
    b_term = two_delta - c**2 / (s + EPS)
    no_cost_gradient = (jnp.dot(b, b) <= EPS) & (c < 0)
    case = jnp.select(
        [no_cost_gradient, (c < 0) & (b_term < 0), (c < 0) & (b_term >= 0), (c >= 0) & (b_term >= 0)],
        [CPO_NO_COST_GRADIENT, CPO_ALL_FEASIBLE, CPO_PARTLY_FEASIBLE, CPO_INFEASIBLE_NOW],
        CPO_INFEASIBLE,
    )

    # Cases 1 and 2: for fixed λ the best ν is max(0, λc + r) / s, so the dual has two branches split
    # at λ = −r / c (where ν reaches 0): ν > 0 gives −½(A/λ + Bλ) + rc/s, ν = 0 gives −½(q/λ + 2δλ).
    # Each is maximised over its own interval of λ; the better branch wins.
    split = jnp.maximum(-r / jnp.where(jnp.abs(c) > EPS, c, EPS), 0.0)
    below, above = (0.0, split), (split, jnp.inf)
    interval_a = jax.tree.map(lambda lo, hi: jnp.where(c < 0, lo, hi), below, above)  # where ν > 0
    interval_b = jax.tree.map(lambda lo, hi: jnp.where(c < 0, hi, lo), below, above)  # where ν = 0
    project = lambda x, interval: jnp.clip(x, interval[0], interval[1])
    lam_a = project(jnp.sqrt(jnp.maximum(a_term, 0.0) / jnp.maximum(b_term, EPS)), interval_a)
    lam_b = project(jnp.sqrt(q / two_delta), interval_b)
    dual_a = -0.5 * (a_term / (lam_a + EPS) + b_term * lam_a) + r * c / (s + EPS)
    dual_b = -0.5 * (q / (lam_b + EPS) + two_delta * lam_b)
    lam_mixed = jnp.where(dual_a >= dual_b, lam_a, lam_b)
    nu_mixed = jnp.maximum(0.0, lam_mixed * c + r) / (s + EPS)

    trpo_like = case >= CPO_ALL_FEASIBLE
    lam = jnp.where(trpo_like, jnp.sqrt(q / two_delta), lam_mixed)
    nu = jnp.where(trpo_like, 0.0, nu_mixed)
    step = (f_inv_g - nu * f_inv_b) / (lam + EPS)
    recovery = -jnp.sqrt(two_delta / (s + EPS)) * f_inv_b
    return jnp.where(case == CPO_INFEASIBLE, recovery, step), case


def backtracking_line_search(
    accept_fn: Callable, theta: jax.Array, step: jax.Array, decay: float, steps: int
) -> tuple[jax.Array, jax.Array]:
    """θ + decay^k · step for the first k < steps that accept_fn(θ_k) -> () bool accepts, and k; θ
    itself and k = steps when none does. The candidates are evaluated together (one vmap)."""
    fractions = decay ** jnp.arange(steps, dtype=theta.dtype)
    candidates = theta[None, :] + fractions[:, None] * step[None, :]
    accepted = jax.vmap(accept_fn)(candidates)
    first = jnp.where(jnp.any(accepted), jnp.argmax(accepted), steps)
    new_theta = jnp.where(first < steps, candidates[jnp.minimum(first, steps - 1)], theta)
    return new_theta, first
