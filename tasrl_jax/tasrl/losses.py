"""The three TAS-RL losses of Algorithm 1's update step (the paper's App. A), in the order they are applied.

Each takes plain functions for the frozen adversary (Q_adv heads, π_adv sampling) so the losses can be
checked on probe problems with hand-made critics. A batch is a `SafetyTransition` of shape (N, ...).

(i)   VAE:   MSE(decoder(z), s') + β_KL · KL(q(z | s, a) ‖ N(0, I))
(ii)  Q_est: y_i = C + Q_adv,i(s, a) + Σ_{k=1..m} Q_adv,i(ŝ_k, a_k),  a ~ π_safe(s), ŝ_0 = s'
             (or ŝ_0 = VAE(s, a) with lookahead_from="model"), a_k ~ π_safe(ŝ_{k−1}),
             ŝ_k = VAE(ŝ_{k−1}, a_k); loss = Σ_i MSE(Q_est,i(s, a), y_i)
(iii) π_safe: mean( max_i Q_est,i(s, a) − w · log π_safe(a | s) − log π_adv(a_adv | s) ),
             a ~ π_safe(s) re-parameterised, a_adv ~ π_adv(s), w = 1 (the public code)
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from tasrl_jax.config import LOOKAHEAD_FROM


class SafetyTransition(NamedTuple):
    """One transition of a safety rollout (what D_safe stores): s, a, s', C, done."""

    obs: jax.Array
    action: jax.Array
    next_obs: jax.Array
    cost: jax.Array
    done: jax.Array


def vae_loss(vae_apply: Callable, vae_params, batch: SafetyTransition, key: jax.Array, beta_kl: float):
    """(loss, metrics). With β_KL = 0 the latent is not sampled: a deterministic auto-encoder."""
    z_mean, z_log_std, decoded = vae_apply(vae_params, batch.obs, batch.action, key if beta_kl > 0 else None)
    reconstruction = jnp.mean(jnp.sum((decoded - batch.next_obs) ** 2, axis=-1))
    kl = jnp.mean(jnp.sum(0.5 * (z_mean**2 + jnp.exp(2 * z_log_std) - 1.0) - z_log_std, axis=-1))
    loss = reconstruction + beta_kl * kl
    return loss, {"vae_loss": loss, "vae_mse": reconstruction, "vae_kl": kl}


def critic_target(
    batch: SafetyTransition,
    key: jax.Array,
    safe_sample: Callable,
    adversary_heads: Callable,
    predict: Callable,
    lookahead: int,
    lookahead_from: str = "next_obs",
    uniform_share: float = 0.0,
    uniform_sample: Callable | None = None,
) -> tuple[jax.Array, jax.Array]:
    """The Q_est regression input action a ~ π_safe(s) and the targets y, (N, A) and (N, heads).

    safe_sample(obs, key) -> action; adversary_heads(obs, action) -> (N, heads) (each Q_adv head);
    predict(obs, action) -> next obs (the VAE). No gradient flows through y.

    lookahead_from "next_obs" (Algorithm 1, the public code): ŝ_0 is the stored s', which the stored
    action reached, so y depends on the fresh a only through Q_adv(s, a). "model": ŝ_0 = VAE(s, a),
    so the look-ahead follows a and y also carries where π_safe goes after it.

    uniform_share: the share of rows whose a is uniform_sample(key, (N,)) instead of π_safe's sample.
    π_safe's samples spread only its std (~0.1) around its mean, over which y moves with a by less than
    a hundredth on nav1, so Q_est's action slope, which π_safe follows, is barely pinned by data
    (docs/safety_stability.md); uniform rows show Q_est the whole action box.
    """
    if lookahead_from not in LOOKAHEAD_FROM:
        raise ValueError(f"lookahead_from must be one of {LOOKAHEAD_FROM}, got {lookahead_from!r}")
    keys = jax.random.split(key, lookahead + 1)
    action = safe_sample(batch.obs, keys[0])
    if uniform_share > 0.0:  # keys folded in, so uniform_share 0 draws exactly what it always drew
        share_key, draw_key = jax.random.split(jax.random.fold_in(key, 1))
        uniform = jax.random.uniform(share_key, action.shape[:-1]) < uniform_share
        action = jnp.where(uniform[:, None], uniform_sample(draw_key, action.shape[:-1]), action)
    target = batch.cost[:, None] + adversary_heads(batch.obs, action)
    state = batch.next_obs if lookahead_from == "next_obs" else predict(batch.obs, action)
    for k in range(1, lookahead + 1):
        next_action = safe_sample(state, keys[k])
        state = predict(state, next_action)
        target = target + adversary_heads(state, next_action)
    return action, jax.lax.stop_gradient(target)


def critic_loss(critic_apply: Callable, critic_params, obs, action, target):
    """Each Q_est head regresses on the matching Q_adv head's target: Σ_i mean((Q_est,i − y_i)²)."""
    q = critic_apply(critic_params, obs, action)
    loss = jnp.sum(jnp.mean((q - target) ** 2, axis=0))
    return loss, {"critic_loss": loss, "q_est": jnp.mean(q), "q_target": jnp.mean(target)}


def policy_loss(
    policy_params,
    safe_sample_with: Callable,
    estimated_risk: Callable,
    adversary_log_prob: Callable,
    obs: jax.Array,
    key: jax.Array,
    log_prob_weight: float = 1.0,
):
    """π_safe's loss (the public code's objective) and its named parts.

    safe_sample_with(policy_params, obs, key) -> (a, log π_safe(a | s)); estimated_risk(obs, a) ->
    max_i Q_est,i(s, a) with the critic held fixed; adversary_log_prob(obs, key) -> log π_adv(a_adv | s)
    for a fresh a_adv ~ π_adv(s) (a constant for θ: it shifts the loss, not its gradient).

    log_prob_weight scales the −log π_safe(a | s) term (1 = the public code). Its expectation is minus
    the entropy, so the term pulls π_safe narrower: with a state-independent log-std its gradient on
    each log-std is the constant log_prob_weight, whatever the risk.
    """
    policy_key, adversary_key = jax.random.split(key)
    action, log_prob = safe_sample_with(policy_params, obs, policy_key)
    risk = estimated_risk(obs, action)
    adversary_term = jax.lax.stop_gradient(adversary_log_prob(obs, adversary_key))
    loss = jnp.mean(risk - log_prob_weight * log_prob - adversary_term)
    return loss, {
        "policy_loss": loss,
        "policy_risk": jnp.mean(risk),
        "policy_log_prob": jnp.mean(log_prob),
        "adversary_log_prob": jnp.mean(adversary_term),
    }
