"""The baselines' extra networks and action rules: the safety critic Q_risk, RRL-MF's recovery policy,
SQRL's rejection sampling and Recovery RL's switch.

    networks = make_baseline_networks(baselines_config, sac_networks)
    risk_params, recovery_params = networks.init(key)
    risk = networks.risk(risk_params, obs, action)          # (B,) max of the twin sigmoid heads, in [0, 1]
    action = networks.recovery_action(recovery_params, obs)  # (B, A) deterministic (DDPG-style) π_rec
    index = rejection_index(risks, threshold)                # (B,) first sample with risk <= ε, else argmin
    action, used = recovery_switch(risk, task_action, recovery_action, threshold)

Q_risk(s, a) estimates the discounted probability of a future violation (Thananjeyan et al. 2021):
two MLPs (Table 4: 2 × 256) with a sigmoid output; the larger head is used everywhere (the
conservative estimate, as Recovery RL's code).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from tasrl_jax.networks import SquashedGaussianPolicy, TwinQ, squashed_gaussian_mode
from tasrl_jax.sac.networks import SACNetworks


@dataclasses.dataclass(frozen=True)
class BaselineNetworks:
    """Q_risk (twin, sigmoid) and π_rec beside the SAC networks of the task policy; static, hashable."""

    sac: SACNetworks
    risk_module: TwinQ
    recovery_module: SquashedGaussianPolicy

    def init(self, key: jax.Array) -> tuple[Any, Any]:
        risk_key, recovery_key = jax.random.split(key)
        obs = jnp.zeros((1, self.sac.observation_size), jnp.float32)
        action = jnp.zeros((1, self.sac.action_size), jnp.float32)
        return self.risk_module.init(risk_key, obs, action), self.recovery_module.init(recovery_key, obs)

    def risk_heads(self, risk_params, obs: jax.Array, action: jax.Array) -> jax.Array:
        """sigmoid of each head, (..., 2)."""
        return jax.nn.sigmoid(self.risk_module.apply(risk_params, obs, action))

    def risk(self, risk_params, obs: jax.Array, action: jax.Array) -> jax.Array:
        """Q_risk(s, a) = max of the two heads, (...,)."""
        return jnp.max(self.risk_heads(risk_params, obs, action), axis=-1)

    def recovery_action(self, recovery_params, obs: jax.Array) -> jax.Array:
        """π_rec(s): tanh of the policy mean scaled to the action box (deterministic, as DDPG)."""
        mean, _ = self.recovery_module.apply(recovery_params, obs)
        return squashed_gaussian_mode(mean, self.sac.action_low, self.sac.action_high)


def make_baseline_networks(config, sac_networks: SACNetworks, observation_scale=None) -> BaselineNetworks:
    """Q_risk and π_rec of a BaselinesConfig beside the task's SAC networks.

    Both divide observations by the env's `observation_scale` (when given) whatever the task SAC does:
    on raw nav inputs (x ≈ −50) a fresh Q_risk's sigmoid starts saturated (outputs ≈ 1 − 1e-5) and the
    MSE gradient through it vanishes (measured: a two-transition probe had not fitted its targets after
    1000 Adam steps).
    """
    scale = None if observation_scale is None else tuple(float(x) for x in observation_scale)
    return BaselineNetworks(
        sac=sac_networks,
        risk_module=TwinQ(tuple(config.risk_hidden_sizes), config.risk_activation, observation_scale=scale),
        recovery_module=SquashedGaussianPolicy(
            sac_networks.action_size, tuple(config.recovery_hidden_sizes), "relu", observation_scale=scale
        ),
    )


def rejection_index(risks: jax.Array, threshold) -> jax.Array:
    """SQRL's choice among N candidate actions per state: risks (B, N) -> index (B,).

    The first candidate with Q_risk <= ε_risk (candidates come in the order they were drawn from π, so
    this is rejection sampling); if none is safe, the least risky one.
    """
    safe = risks <= threshold
    first_safe = jnp.argmax(safe, axis=-1)  # argmax of booleans = first True
    least_risky = jnp.argmin(risks, axis=-1)
    return jnp.where(jnp.any(safe, axis=-1), first_safe, least_risky)


def rejection_sample(networks: BaselineNetworks, risk_params, obs: jax.Array, candidates: jax.Array, threshold):
    """(action (B, A), its risk (B,), any_safe (B,)) chosen from candidates (B, N, A) by rejection_index.

    Rejection sampling stops at the first safe candidate, and the first one (π's mode in evaluation)
    usually is safe; so Q_risk is evaluated on candidate 0 of every row first, and on the other N − 1
    only for the rows where it was not, gathered B/8 rows at a time. The choice is exactly
    rejection_index over all N risks; the cost is ~1/N of evaluating them all when few rows need more.
    """
    num = candidates.shape[-2]
    lead = obs.shape[:-1]
    obs = obs.reshape((-1, obs.shape[-1]))
    candidates = candidates.reshape((-1,) + candidates.shape[-2:])
    rows = obs.shape[0]
    first_risk = networks.risk(risk_params, obs, candidates[:, 0])  # (B,)
    group = max(1, -(-rows // 8))

    def more(carry):
        return jnp.any(carry[0])

    def resolve(carry):
        need, index, risk = carry
        picked = jnp.nonzero(need, size=group, fill_value=rows)[0]  # (group,); rows = padding, dropped
        safe = jnp.minimum(picked, rows - 1)
        rest = networks.risk(risk_params, jnp.repeat(obs[safe][:, None, :], num - 1, axis=1), candidates[safe, 1:])
        risks = jnp.concatenate([first_risk[safe][:, None], rest], axis=1)  # (group, N)
        choice = rejection_index(risks, threshold)
        chosen_risk = jnp.take_along_axis(risks, choice[:, None], axis=1)[:, 0]
        return (need.at[picked].set(False, mode="drop"), index.at[picked].set(choice, mode="drop"),
                risk.at[picked].set(chosen_risk, mode="drop"))

    need = first_risk > threshold
    index = jnp.zeros((rows,), jnp.int32)
    if num > 1:
        _, index, risk = jax.lax.while_loop(more, resolve, (need, index, first_risk))
    else:
        risk = first_risk
    action = jnp.take_along_axis(candidates, index[:, None, None], axis=1)[:, 0, :]
    any_safe = risk <= threshold
    return action.reshape(lead + action.shape[-1:]), risk.reshape(lead), any_safe.reshape(lead)


def recovery_switch(risk: jax.Array, task_action: jax.Array, recovery_action: jax.Array, threshold):
    """Recovery RL's shield: (action, used) with used = Q_risk(s, a_task) > ε_risk (strictly: a risk of
    exactly ε_risk keeps the task action); risk (B,), actions (B, A)."""
    used = risk > threshold
    return jnp.where(used[..., None], recovery_action, task_action), used
