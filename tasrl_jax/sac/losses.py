"""SAC losses (Haarnoja et al. 2018, with learned temperature) on a batch of transitions.

Batch arrays: obs (B, O), action (B, A), reward (B,) (already the learner's reward: task reward or the
cost C), next_obs (B, O), terminated (B,) bool. `terminated` ends the return (a violation or the goal:
no bootstrap); a time-limit truncation is not a termination and bootstraps from Q(s', a').

    critic_loss(critic_params, target_critic_params, policy_params, alpha, batch, key, networks, discount)
        0.5 · mean_i,b (Q_i(s, a) − y)²,  y = r + γ (1 − terminated) (min_i Q̄_i(s', a') − α log π(a' | s')),
        a' ~ π(s'), no gradient through y; with entropy_backup=False the −α log π term is left out;
        with target_bounds (low, high) y is clipped into them (the range the true values lie in).
    actor_loss(policy_params, critic_params, alpha, obs, key, networks, penalty_fn=None)
        mean_b (α log π(a | s) − min_i Q_i(s, a) [+ penalty(s, a)]),  a ~ π(s) re-parameterised.
    alpha_loss(log_alpha, log_prob, target_entropy)
        mean_b α · (−log π(a | s) − H̄) with α = exp(log_alpha), log π held fixed: α grows when the
        policy's entropy is below the target H̄ and shrinks when above.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from tasrl_jax.sac.networks import SACNetworks


class SACBatch(NamedTuple):
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array


def critic_loss(
    critic_params: Any,
    target_critic_params: Any,
    policy_params: Any,
    alpha: jax.Array,
    batch: SACBatch,
    key: jax.Array,
    networks: SACNetworks,
    discount: float,
    entropy_backup: bool = True,
    target_bounds: tuple[float, float] | None = None,
) -> tuple[jax.Array, dict]:
    next_action, next_log_prob = networks.sample(policy_params, batch.next_obs, key)
    next_q = jnp.min(networks.q_values(target_critic_params, batch.next_obs, next_action), axis=-1)
    next_value = next_q - alpha * next_log_prob if entropy_backup else next_q
    continuation = 1.0 - batch.terminated.astype(jnp.float32)
    target = batch.reward + discount * continuation * next_value
    if target_bounds is not None:
        target = jnp.clip(target, target_bounds[0], target_bounds[1])
    target = jax.lax.stop_gradient(target)
    q = networks.q_values(critic_params, batch.obs, batch.action)  # (B, 2)
    loss = 0.5 * jnp.mean(jnp.square(q - target[:, None]))
    return loss, {"q_mean": jnp.mean(q), "target_mean": jnp.mean(target)}


def actor_loss(
    policy_params: Any,
    critic_params: Any,
    alpha: jax.Array,
    obs: jax.Array,
    key: jax.Array,
    networks: SACNetworks,
    penalty_fn=None,
) -> tuple[jax.Array, jax.Array]:
    """Returns (loss, log_prob (B,)) — the log-probabilities feed the temperature update.

    penalty_fn(obs, action) -> (B,), if given, is added to each sample's loss (a constrained method's
    term on the same re-parameterised action, e.g. LR's ν · (Q_risk(s, a) − ε_risk)).
    """
    action, log_prob = networks.sample(policy_params, obs, key)
    q = jnp.min(networks.q_values(critic_params, obs, action), axis=-1)
    if penalty_fn is None:
        return jnp.mean(alpha * log_prob - q), log_prob
    return jnp.mean(alpha * log_prob - q + penalty_fn(obs, action)), log_prob


def alpha_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy: float) -> jax.Array:
    alpha = jnp.exp(log_alpha)
    return jnp.mean(alpha * jax.lax.stop_gradient(-log_prob - target_entropy))


def polyak_update(target: Any, online: Any, tau: float) -> Any:
    """target ← (1 − τ) target + τ online, leaf by leaf."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)
