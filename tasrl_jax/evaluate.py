"""Vmapped evaluation episodes (the sweeps behind eval.py build on this).

    stats = run_episodes(env, policy_fn, key, num_episodes=100)   # envs_mjx.EpisodeStats, each (100,)

`policy_fn(obs (B, O), key) -> action (B, A)` sees the whole batch; for a deterministic policy it
ignores the key. Every episode runs to its end or env.horizon steps (finished envs are masked).

With `mesh` (tasrl_jax.distributed) the episodes are split over its devices; a count that does not
divide evenly is padded to the next multiple of the device count and the padding dropped from the
stats (the first num_episodes episodes are the same as without padding). params leaves that carry a
per-episode leading axis (a dynamics sweep) are padded with their last row; a policy_fn closing over
per-episode arrays must size them `distributed.padded_size(num_episodes, mesh)`.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

import envs_mjx
from tasrl_jax import distributed


def run_episodes(
    env: envs_mjx.Env,
    policy_fn: Callable[[jax.Array, jax.Array], jax.Array],
    key: jax.Array,
    num_episodes: int,
    params: Any = None,
    steps: int | None = None,
    mesh: Any = None,
) -> envs_mjx.EpisodeStats:
    """`num_episodes` episodes in parallel from the env's start distribution; pure and jittable."""
    params = env.default_params() if params is None else params
    total = distributed.padded_size(num_episodes, mesh)
    if total != num_episodes:
        pad = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], total - num_episodes, axis=0)])
        params = jax.tree.map(lambda x: pad(x) if jnp.ndim(x) >= 1 and jnp.shape(x)[0] == num_episodes else x,
                              params)
    reset_key, rollout_key = jax.random.split(key)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(reset_key, total), params)
    state = distributed.constrain(state, mesh)
    _, transitions = envs_mjx.rollout(env, policy_fn, rollout_key, state, params, steps or env.horizon)
    stats = envs_mjx.episode_stats(transitions)
    return jax.tree.map(lambda x: x[:num_episodes], stats) if total != num_episodes else stats
