"""One policy update of each algorithm on a flattened batch, plus the value fit and the multiplier.

    policy_params, metrics = trpo_update(networks, config, policy_params, data)
    policy_params, metrics = cpo_update(networks, config, policy_params, data, cost_excess)
    policy_params, opt_state, metrics = ppo_update(networks, config, optimizer, policy_params, opt_state,
                                                   data, multiplier, key)
    lagrange = update_multiplier(lagrange, episode_cost, config)

`data` is a PolicyData of B rows: observations already seen through the rollout's statistics, the
actions taken, and the reward and cost advantages. TRPO and CPO work on the flat parameter vector
(jax.flatten_util) so the trust-region algebra is plain vector algebra.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from tasrl_jax.onpolicy.networks import OnPolicyNetworks, RunningStats, gaussian_kl, gaussian_log_prob
from tasrl_jax.onpolicy.trust_region import (
    backtracking_line_search,
    conjugate_gradient,
    cpo_step,
    fisher_vector_product,
    trpo_step,
)


class PolicyData(NamedTuple):
    """B rows: obs (B, O) raw, stats they are whitened with, action (B, A), advantage and cost_advantage
    (B,), and horizon: the env's H, the factor from a per-step surrogate to a per-episode cost."""

    obs: jax.Array
    stats: RunningStats
    action: jax.Array
    advantage: jax.Array
    cost_advantage: jax.Array
    horizon: float


@struct.dataclass
class LagrangeState:
    """PPO-Lagrangian's multiplier λ and its controller's memory: the PID's integral term and last
    episode-cost estimate, Adam's two moment estimates and step count (each optimizer leaves the
    other's at zero)."""

    multiplier: jax.Array
    integral: jax.Array
    previous_cost: jax.Array
    moment: jax.Array
    second_moment: jax.Array
    steps: jax.Array

    @classmethod
    def create(cls, initial: float) -> "LagrangeState":
        zero = jnp.zeros((), jnp.float32)
        return cls(jnp.asarray(initial, jnp.float32), zero, zero, zero, zero, zero)


def standardise(x: jax.Array) -> jax.Array:
    return (x - jnp.mean(x)) / (jnp.std(x) + 1e-8)


def _surrogates(networks: OnPolicyNetworks, data: PolicyData, policy_params):
    """dist_fn, surrogate(params) (mean ratio·A), cost_surrogate(params) (H·mean (ratio − 1)·A_C),
    kl(params) (mean KL(π_old ‖ π)), each of flat parameters, and the flat old parameters."""
    theta_old, unravel = ravel_pytree(policy_params)
    dist_fn = lambda theta: networks.distribution(unravel(theta), data.stats, data.obs)
    old_mean, old_log_std = jax.lax.stop_gradient(dist_fn(theta_old))
    old_log_prob = gaussian_log_prob(data.action, old_mean, old_log_std)

    def ratio(theta):
        mean, log_std = dist_fn(theta)
        return jnp.exp(gaussian_log_prob(data.action, mean, log_std) - old_log_prob)

    surrogate = lambda theta: jnp.mean(ratio(theta) * data.advantage)
    cost_surrogate = lambda theta: data.horizon * jnp.mean((ratio(theta) - 1.0) * data.cost_advantage)
    kl = lambda theta: jnp.mean(gaussian_kl(old_mean, old_log_std, *dist_fn(theta)))
    return dist_fn, surrogate, cost_surrogate, kl, theta_old, unravel


def trpo_update(networks: OnPolicyNetworks, config, policy_params, data: PolicyData) -> tuple[Any, dict]:
    """One TRPO step: natural gradient by CG on Fisher-vector products, scaled to the KL radius, then a
    backtracking line search that keeps the first step with KL ≤ max_kl and a better surrogate."""
    data = data._replace(advantage=standardise(data.advantage))
    dist_fn, surrogate, _, kl, theta, unravel = _surrogates(networks, data, policy_params)
    g = jax.grad(surrogate)(theta)
    fvp = fisher_vector_product(dist_fn, theta, config.damping)
    step = trpo_step(g, conjugate_gradient(fvp, g, config.cg_iterations), config.max_kl)
    old_surrogate = surrogate(theta)
    accept = lambda candidate: (kl(candidate) <= config.max_kl) & (surrogate(candidate) > old_surrogate)
    new_theta, k = backtracking_line_search(accept, theta, step, config.line_search_decay,
                                            config.line_search_steps)
    return unravel(new_theta), {
        "kl": kl(new_theta),
        "surrogate_gain": surrogate(new_theta) - old_surrogate,
        "line_search_steps": k.astype(jnp.float32),
    }


def cpo_update(networks: OnPolicyNetworks, config, policy_params, data: PolicyData, cost_excess) -> tuple[Any, dict]:
    """One CPO step: the dual solve of cpo_step with c = cost_excess (Ĵ_C − cost_limit, per episode),
    then a line search that keeps the first step with KL ≤ max_kl, a cost-surrogate increase of at
    most max(−c, 0), and, when the current policy is feasible (c < 0), a better reward surrogate (an
    infeasible one may trade reward for getting back into the constraint, as safety-starter-agents)."""
    data = data._replace(advantage=standardise(data.advantage),
                         cost_advantage=data.cost_advantage - jnp.mean(data.cost_advantage))
    dist_fn, surrogate, cost_surrogate, kl, theta, unravel = _surrogates(networks, data, policy_params)
    g = jax.grad(surrogate)(theta)
    b = jax.grad(cost_surrogate)(theta)
    fvp = fisher_vector_product(dist_fn, theta, config.damping)
    f_inv_g = conjugate_gradient(fvp, g, config.cg_iterations)
    f_inv_b = conjugate_gradient(fvp, b, config.cg_iterations)
    step, case = cpo_step(g, b, cost_excess, f_inv_g, f_inv_b, config.max_kl)
    old_surrogate = surrogate(theta)
    cost_allowance = jnp.maximum(-cost_excess, 0.0)

    def accept(candidate):
        better = (surrogate(candidate) > old_surrogate) | (cost_excess >= 0)
        return (kl(candidate) <= config.max_kl) & better & (cost_surrogate(candidate) <= cost_allowance)

    new_theta, k = backtracking_line_search(accept, theta, step, config.line_search_decay,
                                            config.line_search_steps)
    return unravel(new_theta), {
        "kl": kl(new_theta),
        "surrogate_gain": surrogate(new_theta) - old_surrogate,
        "cost_surrogate_change": cost_surrogate(new_theta),
        "line_search_steps": k.astype(jnp.float32),
        "cpo_case": case.astype(jnp.float32),
    }


def update_multiplier(lagrange: LagrangeState, episode_cost, config) -> LagrangeState:
    """One step of λ on the error e = episode_cost − cost_limit by config.lagrangian_optimizer
    (OnPolicyConfig docstring): the PID step (kp = kd = 0: projected gradient ascent λ ← max(0, λ + ki·e)),
    or Adam on the loss −λ·e with λ kept ≥ 0."""
    error = episode_cost - config.cost_limit
    if config.lagrangian_optimizer == "adam":
        beta1, beta2, eps = 0.9, 0.999, 1e-8  # torch.optim.Adam's defaults, as OmniSafe's λ optimizer
        steps = lagrange.steps + 1.0
        moment = beta1 * lagrange.moment - (1.0 - beta1) * error  # the loss's gradient is −e
        second_moment = beta2 * lagrange.second_moment + (1.0 - beta2) * error ** 2
        step = (moment / (1.0 - beta1 ** steps)) / (jnp.sqrt(second_moment / (1.0 - beta2 ** steps)) + eps)
        return lagrange.replace(multiplier=jnp.maximum(0.0, lagrange.multiplier - config.lagrangian_lr * step),
                                moment=moment, second_moment=second_moment, steps=steps)
    integral = jnp.maximum(0.0, lagrange.integral + config.lagrangian_ki * error)
    derivative = jnp.maximum(0.0, episode_cost - lagrange.previous_cost)
    multiplier = jnp.maximum(
        0.0, config.lagrangian_init + config.lagrangian_kp * error + integral + config.lagrangian_kd * derivative
    )
    return lagrange.replace(multiplier=multiplier, integral=integral,
                            previous_cost=jnp.asarray(episode_cost, jnp.float32))


def ppo_update(networks: OnPolicyNetworks, config, optimizer, policy_params, opt_state, data: PolicyData,
               multiplier, key) -> tuple[Any, Any, dict]:
    """ppo_epochs passes of clipped-ratio SGD over ppo_minibatches minibatches on the Lagrangian
    advantage (Â_r − λ Â_C) / (1 + λ) (Â_r standardised, Â_C centred). Metrics: the mean minibatch
    loss, "kl" (KL(π_old ‖ π) over the whole batch after the update) and the epochs that ran."""
    advantage = standardise(data.advantage)
    cost_advantage = data.cost_advantage - jnp.mean(data.cost_advantage)
    advantage = (advantage - multiplier * cost_advantage) / (1.0 + multiplier)
    old_mean, old_log_std = networks.distribution(policy_params, data.stats, data.obs)
    old_log_prob = gaussian_log_prob(data.action, old_mean, old_log_std)
    rows = (data.obs, data.action, advantage, old_log_prob, old_mean, old_log_std)

    def loss_fn(params, minibatch):
        obs, action, adv, log_prob_old, mean_old, log_std_old = minibatch
        mean, log_std = networks.distribution(params, data.stats, obs)
        ratio = jnp.exp(gaussian_log_prob(action, mean, log_std) - log_prob_old)
        clipped = jnp.clip(ratio, 1.0 - config.ppo_clip, 1.0 + config.ppo_clip)
        loss = -jnp.mean(jnp.minimum(ratio * adv, clipped * adv))
        return loss, jnp.mean(gaussian_kl(mean_old, log_std_old, mean, log_std))

    def minibatch_step(carry, minibatch):
        params, state = carry
        (loss, kl), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, minibatch)
        updates, state = optimizer.update(grads, state, params)
        return (optax.apply_updates(params, updates), state), (loss, kl)

    def batch_kl(params):  # the "kl" metric either way: KL(π_old ‖ π) over the whole batch
        return jnp.mean(gaussian_kl(old_mean, old_log_std, *networks.distribution(params, data.stats, data.obs)))

    if not config.ppo_target_kl:
        (policy_params, opt_state), (losses, _) = _epochs(
            minibatch_step, (policy_params, opt_state), rows, config.ppo_epochs, config.ppo_minibatches, key
        )
        return policy_params, opt_state, {"policy_loss": jnp.mean(losses), "kl": batch_kl(policy_params),
                                          "ppo_epochs": jnp.float32(config.ppo_epochs)}

    def epoch(carry, epoch_key):  # an epoch after the KL passed the target changes nothing
        params, state, stopped, kl, done, loss_sum = carry

        def run(args):
            (params, state), (losses, _) = _epoch(minibatch_step, args, rows, config.ppo_minibatches, epoch_key)
            return params, state, jnp.mean(losses)

        params, state, loss = jax.lax.cond(stopped, lambda args: (*args, jnp.float32(0.0)), run, (params, state))
        kl = jnp.where(stopped, kl, batch_kl(params))
        return (params, state, stopped | (kl > config.ppo_target_kl), kl, done + ~stopped, loss_sum + loss), None

    zero = jnp.float32(0.0)
    (policy_params, opt_state, _, kl, epochs, loss_sum), _ = jax.lax.scan(
        epoch, (policy_params, opt_state, jnp.bool_(False), zero, zero, zero), jax.random.split(key, config.ppo_epochs)
    )
    return policy_params, opt_state, {"policy_loss": loss_sum / epochs, "kl": kl, "ppo_epochs": epochs}


def value_update(networks: OnPolicyNetworks, config, optimizer, value_params, opt_state, obs, stats,
                 returns, cost_returns, key) -> tuple[Any, Any, jax.Array]:
    """value_epochs passes of Adam over value_minibatches minibatches on the squared errors of V and
    V_C to their GAE returns; the mean loss."""

    def loss_fn(params, minibatch):
        x, target, cost_target = minibatch
        value, cost_value = networks.values(params, stats, x)
        return jnp.mean((value - target) ** 2) + jnp.mean((cost_value - cost_target) ** 2)

    def minibatch_step(carry, minibatch):
        params, state = carry
        loss, grads = jax.value_and_grad(loss_fn)(params, minibatch)
        updates, state = optimizer.update(grads, state, params)
        return (optax.apply_updates(params, updates), state), loss

    (value_params, opt_state), losses = _epochs(
        minibatch_step, (value_params, opt_state), (obs, returns, cost_returns), config.value_epochs,
        config.value_minibatches, key
    )
    return value_params, opt_state, jnp.mean(losses)


def _epoch(step_fn, carry, rows, minibatches: int, key):
    """One shuffled pass of step_fn(carry, minibatch) over rows (a tuple of (B, ...) arrays) split into
    `minibatches`; the carry and the stacked outputs (minibatches, ...)."""
    order = jax.random.permutation(key, rows[0].shape[0])
    shuffled = jax.tree.map(lambda x: x[order].reshape((minibatches, -1) + x.shape[1:]), rows)
    return jax.lax.scan(step_fn, carry, shuffled)


def _epochs(step_fn, carry, rows, epochs: int, minibatches: int, key):
    """`epochs` passes of `_epoch`, each with its own key; the carry and the stacked outputs (epochs,
    minibatches, ...)."""
    return jax.lax.scan(lambda c, k: _epoch(step_fn, c, rows, minibatches, k), carry, jax.random.split(key, epochs))
