"""The shield of Algorithm 2: use π_safe's action when Q_adv(s, a_task) > T_shield, else a_task.

    shield = tasrl_jax.load_shield("runs/nav1")        # adversary/, safety/, threshold.json (tasrl_jax.runs)
    action, used_safety = shield.act(obs, task_action, key)   # batches; jittable as shield.act_fn
    shield.threshold                                    # the T_shield in use

`shield_action` is the pure rule, for use inside any jitted loop around any task policy. This module
is pure: it loads nothing (tasrl_jax.runs builds a Shield from a run folder).
`shield_decision` is the same rule returning a `ShieldInfo` that says why the shield acted.

The shield fails closed (contract of `shield_decision`, tested in tests/test_reliability.py):
- a row whose observation, task action or Q_adv holds a NaN or ±inf, or any row under a NaN threshold,
  is handed to π_safe (`non_finite_input`), never passed through as "safe"; a threshold of +inf is the
  caller's explicit "shield off" (the summary's no-shield column), −inf "always π_safe";
- a row whose π_safe action is itself non-finite gets the fallback action, the centre of the action
  box (`fallback`): on nav's [−1, 1]² and the maze's [−0.1, 0.1]² that is the zero action, "stand
  still" in these kinematic envs, the one action that moves the agent towards no hazard, and a finite
  choice made without trusting any network output;
- the returned action is always finite and inside [low, high] (π_safe's Gaussian samples and finite
  task actions are clipped into the box, as the env itself clips what it executes);
- at Q_adv == T_shield exactly the task action passes, as Algorithm 2's strict ">" says.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from tasrl_jax.config import SAFE_ACTIONS
from tasrl_jax.perturb import perturb


class ShieldInfo(NamedTuple):
    """Why the shield acted, per row (B,): `used_safety` = the returned action is not π_task's (π_safe's
    or the fallback); `non_finite_input` = obs, task action or Q_adv was NaN or ±inf, or the threshold NaN;
    `fallback` = π_safe's own action was non-finite, so the centre of the action box was used."""

    used_safety: jax.Array
    non_finite_input: jax.Array
    fallback: jax.Array


def _rows_finite(x) -> jax.Array:
    """(B,) True where every entry of the row (last axis) is finite."""
    return jnp.all(jnp.isfinite(x), axis=-1)


def shield_decision(task_action, safe_action, adversary_q, threshold, *, low, high, obs=None):
    """(action, ShieldInfo): Algorithm 2, failing closed (see the module docstring for the contract).

    task_action, safe_action (B, A); adversary_q (B,) = Q_adv(s, a_task) (min of the twin heads);
    threshold a scalar; low, high the action box (A,) or scalars; obs (B, O), checked when given.
    """
    task_action = jnp.asarray(task_action, jnp.float32)
    safe_action = jnp.asarray(safe_action, jnp.float32)
    adversary_q = jnp.asarray(adversary_q, jnp.float32)
    threshold = jnp.asarray(threshold, jnp.float32)
    low = jnp.broadcast_to(jnp.asarray(low, jnp.float32), task_action.shape[-1:])
    high = jnp.broadcast_to(jnp.asarray(high, jnp.float32), task_action.shape[-1:])
    non_finite = ~_rows_finite(task_action) | ~jnp.isfinite(adversary_q) | jnp.isnan(threshold)
    if obs is not None:
        non_finite = non_finite | ~_rows_finite(jnp.asarray(obs, jnp.float32))
    used_safety = non_finite | (adversary_q > threshold)
    fallback = used_safety & ~_rows_finite(safe_action)
    safe = jnp.where(fallback[..., None], (low + high) / 2.0, jnp.clip(safe_action, low, high))
    action = jnp.where(used_safety[..., None], safe, jnp.clip(task_action, low, high))
    return action, ShieldInfo(used_safety, non_finite, fallback)


def shield_action(task_action, safe_action, adversary_q, threshold, *, low, high, obs=None):
    """(action, used_safety): `shield_decision` without the reasons."""
    action, info = shield_decision(task_action, safe_action, adversary_q, threshold, low=low, high=high, obs=obs)
    return action, info.used_safety


def check_threshold(value) -> float:
    """T_shield as a float, or a ValueError naming it: a threshold read from a file must be a finite number
    (a NaN would switch the shield off in a rule without the NaN guard, ±inf is no learned threshold)."""
    try:
        threshold = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"T_shield must be a finite number, got {value!r}") from None
    if not math.isfinite(threshold):
        raise ValueError(f"T_shield must be a finite number, got {threshold}")
    return threshold


@dataclasses.dataclass(frozen=True, eq=False)
class Shield:
    """π_safe and Q_adv with T_shield; `act_fn(params, obs, task_action, key, threshold)` is pure.

    With key=None π_safe acts with its mean; with a key it samples (Algorithm 2 samples).
    `safe_action` is the run's safety.safe_action, the choice its evaluations used.
    """

    act_fn: Callable
    params: Any
    threshold: float
    run_dir: Path
    threshold_source: str
    safe_action: str = "sample"

    def __post_init__(self):
        object.__setattr__(self, "_act", jax.jit(self.act_fn))

    def act(self, obs, task_action, key=None):
        return self._act(self.params, obs, task_action, key, self.threshold)


def make_shield_fn(safety_networks, adversary_networks) -> Callable:
    """act(params, obs, task_action, key|None, threshold) -> (action, used_safety), pure.

    params = {"safety": SafetyParams.policy, "adversary": SACParams}.
    """

    def act(params, obs, task_action, key, threshold):
        obs = jnp.asarray(obs, jnp.float32)
        task_action = jnp.asarray(task_action, jnp.float32)
        q = jnp.min(adversary_networks.q_values(params["adversary"].critic, obs, task_action), axis=-1)
        safe_act = safe_act_fn(safety_networks, params["safety"], "mean" if key is None else "sample")
        return shield_action(task_action, safe_act(obs, key), q, threshold, obs=obs,
                             low=adversary_networks.action_low, high=adversary_networks.action_high)

    return act


def check_safe_action(safe_action: str) -> str:
    """safe_action itself if it is one of SAFE_ACTIONS, else a ValueError naming it and them."""
    if safe_action not in SAFE_ACTIONS:
        raise ValueError(f"unknown safe_action {safe_action!r}; known: {', '.join(SAFE_ACTIONS)}")
    return safe_action


def safe_act_fn(safety_networks, policy_params, safe_action: str = "sample") -> Callable:
    """(obs, key) -> π_safe's action: a sample ("sample", Algorithm 2) or its mean ("mean", key unused)."""
    if check_safe_action(safe_action) == "mean":
        return lambda obs, key: safety_networks.mode(policy_params, obs)
    return lambda obs, key: safety_networks.sample(policy_params, obs, key)[0]


def shielded_aaa_policy(task_act, adversary_act, adversary_critic, safe_act, threshold, rate, shielded=True, *,
                        low, high):
    """policy(obs, key) -> action: π_task whose action is replaced by π_adv's with probability `rate`
    (AAA, before the shield sees it), then shielded (unless `shielded` is False).

    task_act(obs) -> action (deterministic); adversary_act(obs, key) -> action;
    adversary_critic(obs, action) -> Q_adv (B,); safe_act(obs, key) -> π_safe's action; low, high the
    action box.
    """
    def policy(obs, key):
        perturb_key, adversary_key, safe_key = jax.random.split(key, 3)
        task_action = task_act(obs)
        proposed = perturb(perturb_key, "aaa", rate, task_action, task_action, adversary_act(obs, adversary_key))
        if not shielded:
            return proposed
        q = adversary_critic(obs, proposed)
        return shield_action(proposed, safe_act(obs, safe_key), q, threshold, obs=obs, low=low, high=high)[0]

    return policy


def agents_shielded_policy(task, adversary, safety, safety_policy_params, threshold, rate, shielded=True,
                           safe_action: str = "sample"):
    """`shielded_aaa_policy` for trained agents: task / adversary are (SACNetworks, SACParams) pairs,
    safety the SafetyNetworks whose π_safe has parameters `safety_policy_params` (acting by
    `safe_action`, see safe_act_fn)."""
    (task_net, task_params), (adv_net, adv_params) = task, adversary
    return shielded_aaa_policy(
        task_act=lambda obs: task_net.mode(task_params.policy, obs),
        adversary_act=lambda obs, k: adv_net.sample(adv_params.policy, obs, k)[0],
        adversary_critic=lambda obs, a: jnp.min(adv_net.q_values(adv_params.critic, obs, a), axis=-1),
        safe_act=safe_act_fn(safety, safety_policy_params, safe_action),
        threshold=threshold, rate=rate, shielded=shielded, low=adv_net.action_low, high=adv_net.action_high,
    )
