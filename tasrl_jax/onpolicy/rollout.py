"""What the on-policy learners' rollout produces (OnPolicyTrainer.collect steps N auto-resetting envs
T times) and the advantage estimates computed from it:

    advantages, returns = gae(reward, value, next_value, terminated, done, gamma, lam)

Time limits are not terminations: at a truncated step the advantage bootstraps from V of the obs the
episode ended on (AutoReset's info["final_obs"]), and only there is the GAE chain cut without
zeroing the bootstrap; a terminated step (goal, violation, leaving the arena) bootstraps from 0.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Batch(NamedTuple):
    """One iteration's experience, each (T, N, ...): T steps of N envs.

    final_obs is the true next observation (the one an episode ended on where it ended, otherwise the
    next step's obs); done = terminated | truncated.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    cost: jax.Array
    final_obs: jax.Array
    terminated: jax.Array
    done: jax.Array


def gae(reward, value, next_value, terminated, done, gamma: float, lam: float) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimates and value targets (advantage + value), each shaped like reward.

    All inputs are (T, ...), time first. δ_t = r_t + γ (1 − terminated_t) V(s'_t) − V(s_t) and
    A_t = δ_t + γ λ (1 − done_t) A_{t+1}, with A_T = 0 past the last step (its s'_T is bootstrapped
    through δ_{T−1} alone).
    """
    not_terminated = 1.0 - terminated.astype(reward.dtype)
    not_done = 1.0 - done.astype(reward.dtype)
    delta = reward + gamma * not_terminated * next_value - value

    def backward(carry, xs):
        delta_t, not_done_t = xs
        advantage = delta_t + gamma * lam * not_done_t * carry
        return advantage, advantage

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(delta[0]), (delta, not_done), reverse=True)
    return advantages, advantages + value


def episode_metrics(episode_return, episode_cost, reward, cost, done, goal) -> tuple[dict, jax.Array, jax.Array]:
    """Add one step's reward and cost to the running per-env episode sums; the sums over the episodes
    that ended at this step (episodes, return_sum, cost_sum, successes, violations) and the reset sums."""
    episode_return = episode_return + reward
    episode_cost = episode_cost + cost
    finished = done.astype(jnp.float32)
    stats = {
        "episodes": jnp.sum(finished),
        "return_sum": jnp.sum(finished * episode_return),
        "cost_sum": jnp.sum(finished * episode_cost),
        "successes": jnp.sum(finished * (goal & (episode_cost == 0))),
        "violations": jnp.sum(finished * (episode_cost > 0)),
    }
    return stats, jnp.where(done, 0.0, episode_return), jnp.where(done, 0.0, episode_cost)
