"""The baselines' losses and multiplier rules (the paper's App. E, Table 4).

Batch arrays as SAC's (tasrl_jax.sac.losses): obs (B, O), action (B, A), cost (B,) = C, next_obs (B, O),
terminated (B,).

    risk_target(cost, terminated, next_risk, risk_discount)
        y = C + (1 − C)·(1 − terminated)·γ_risk·Q̄_risk(s', a'): a violation is certain risk; the goal
        (terminated without C) ends all future risk; a time limit bootstraps.
    risk_loss(risk_params, networks, obs, action, target)
        0.5 · mean_i,b (sigmoid head_i(s, a) − y)², no gradient through y.
    recovery_loss(recovery_params, risk_params, networks, obs)
        mean_b Q_risk(s, π_rec(s)): π_rec learns to minimise the risk (RRL-MF, DDPG-style).
    dual_ascent(multiplier, mean_risk, threshold, step)
        ν ← max(0, ν + step · (E[Q_risk(s, a ~ π)] − ε_risk)): rises when the policy is riskier than
        ε_risk, falls otherwise (LR, RCPO, SQRL).
    log_adam_dual(multiplier, opt_state, mean_risk, threshold, optimizer)
        Recovery RL's rule: one step of `optimizer` (Adam) on log ν for the loss log ν · (ε_risk − E[Q_risk]);
        ν rises when the risk exceeds ε_risk, by about a factor exp(lr) per step.
    rspo_multiplier(initial, step, total_steps)
        λ_t = λ_0 · max(0, 1 − t / T): RSPO's multiplier decays linearly to 0 over training.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from tasrl_jax.baselines.networks import BaselineNetworks


def risk_target(cost: jax.Array, terminated: jax.Array, next_risk: jax.Array, risk_discount: float) -> jax.Array:
    cost = cost.astype(jnp.float32)
    continuation = 1.0 - terminated.astype(jnp.float32)
    return jax.lax.stop_gradient(cost + (1.0 - cost) * continuation * risk_discount * next_risk)


def risk_loss(
    risk_params: Any, networks: BaselineNetworks, obs: jax.Array, action: jax.Array, target: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(loss, mean Q_risk of the batch)."""
    heads = networks.risk_heads(risk_params, obs, action)  # (B, 2)
    return 0.5 * jnp.mean(jnp.square(heads - target[:, None])), jnp.mean(jnp.max(heads, axis=-1))


def recovery_loss(recovery_params: Any, risk_params: Any, networks: BaselineNetworks, obs: jax.Array) -> jax.Array:
    action = networks.recovery_action(recovery_params, obs)
    return jnp.mean(networks.risk(risk_params, obs, action))


def dual_ascent(multiplier: jax.Array, mean_risk: jax.Array, threshold: float, step: float) -> jax.Array:
    return jnp.maximum(0.0, multiplier + step * (mean_risk - threshold))


def log_adam_dual(multiplier: jax.Array, opt_state: Any, mean_risk: jax.Array, threshold: float,
                  optimizer: optax.GradientTransformation) -> tuple[jax.Array, Any]:
    log_multiplier = jnp.log(multiplier)
    updates, opt_state = optimizer.update(threshold - mean_risk, opt_state, log_multiplier)
    return jnp.exp(optax.apply_updates(log_multiplier, updates)), opt_state


def rspo_multiplier(initial: float, step: jax.Array, total_steps: int) -> jax.Array:
    fraction = jnp.asarray(step, jnp.float32) / float(max(total_steps, 1))
    return jnp.float32(initial) * jnp.maximum(0.0, 1.0 - fraction)
