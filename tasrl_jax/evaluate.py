"""Vmapped evaluation episodes (the sweeps behind eval.py build on this).

    stats = run_episodes(env, policy_fn, key, num_episodes=100)   # envs_mjx.EpisodeStats, each (100,)

`policy_fn(obs (B, O), key) -> action (B, A)` sees the whole batch; for a deterministic policy it
ignores the key. Every episode runs to its end or env.horizon steps (finished envs are masked).
"""

from __future__ import annotations

from typing import Any, Callable

import jax

import envs_mjx


def run_episodes(
    env: envs_mjx.Env,
    policy_fn: Callable[[jax.Array, jax.Array], jax.Array],
    key: jax.Array,
    num_episodes: int,
    params: Any = None,
    steps: int | None = None,
) -> envs_mjx.EpisodeStats:
    """`num_episodes` episodes in parallel from the env's start distribution; pure and jittable."""
    params = env.default_params() if params is None else params
    reset_key, rollout_key = jax.random.split(key)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(reset_key, num_episodes), params)
    _, transitions = envs_mjx.rollout(env, policy_fn, rollout_key, state, params, steps or env.horizon)
    return envs_mjx.episode_stats(transitions)
