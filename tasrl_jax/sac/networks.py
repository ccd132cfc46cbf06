"""SAC's networks: a tanh-squashed Gaussian policy π and twin critics Q_1, Q_2 (plus targets).

    networks = make_sac_networks(sac_config, observation_size, action_size, action_low, action_high)
    policy_params, critic_params = networks.init(key)
    action, log_prob = networks.sample(policy_params, obs, key)      # (B, A), (B,)
    action = networks.mode(policy_params, obs)                       # tanh(mean) scaled to the bounds
    q = networks.q_values(critic_params, obs, action)                # (B, 2)
    act = make_inference_fn(networks)                                # act(params, obs, key|None)
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tasrl_jax.networks import (
    SquashedGaussianPolicy,
    TwinQ,
    check_last_axis,
    squashed_gaussian_mode,
    squashed_gaussian_sample,
)


@struct.dataclass
class SACParams:
    """What inference needs: the policy's and the twin critics' parameters."""

    policy: Any
    critic: Any


@dataclasses.dataclass(frozen=True)
class SACNetworks:
    """The two modules and the action box; hashable and static (closes over jitted code)."""

    policy_module: SquashedGaussianPolicy
    critic_module: TwinQ
    observation_size: int
    action_size: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]

    def init(self, key: jax.Array) -> tuple[Any, Any]:
        policy_key, critic_key = jax.random.split(key)
        obs = jnp.zeros((1, self.observation_size), jnp.float32)
        action = jnp.zeros((1, self.action_size), jnp.float32)
        return self.policy_module.init(policy_key, obs), self.critic_module.init(critic_key, obs, action)

    def _obs(self, obs):
        return check_last_axis(obs, self.observation_size, "SAC observations")

    def sample(self, policy_params, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, log_std = self.policy_module.apply(policy_params, self._obs(obs))
        return squashed_gaussian_sample(key, mean, log_std, self.action_low, self.action_high)

    def sample_many(self, policy_params, obs: jax.Array, key: jax.Array, num: int) -> tuple[jax.Array, jax.Array]:
        """`num` samples per state, (B, num, A) and (B, num), from one pass of the policy network: the
        same draws as `sample` on the observations repeated `num` times, at 1/num of its cost."""
        mean, log_std = self.policy_module.apply(policy_params, self._obs(obs))
        shape = mean.shape[:-1] + (num,) + mean.shape[-1:]
        mean = jnp.broadcast_to(mean[..., None, :], shape)
        log_std = jnp.broadcast_to(log_std[..., None, :], shape)
        return squashed_gaussian_sample(key, mean, log_std, self.action_low, self.action_high)

    def mode(self, policy_params, obs: jax.Array) -> jax.Array:
        mean, _ = self.policy_module.apply(policy_params, self._obs(obs))
        return squashed_gaussian_mode(mean, self.action_low, self.action_high)

    def q_values(self, critic_params, obs: jax.Array, action: jax.Array) -> jax.Array:
        action = check_last_axis(action, self.action_size, "SAC critic actions")
        return self.critic_module.apply(critic_params, self._obs(obs), action)


def make_sac_networks(
    config, observation_size: int, action_size: int, action_low, action_high, observation_scale=None
) -> SACNetworks:
    """Networks for a SACConfig (hidden_sizes, activation, normalize_observations, critic_layer_norm)
    and an env's sizes, action bounds and observation_scale (observations are divided by it when
    normalize_observations)."""
    hidden = tuple(int(h) for h in config.hidden_sizes)
    scale = None
    if config.normalize_observations:
        if observation_scale is None:
            # Building the networks without the scale would silently misread trained parameters.
            raise ValueError(
                "this SAC config has normalize_observations=True: pass observation_scale=env.observation_scale"
            )
        scale = tuple(float(x) for x in observation_scale)
        if len(scale) != observation_size:
            raise ValueError(f"observation_scale {scale} does not match observation_size {observation_size}")
    return SACNetworks(
        policy_module=SquashedGaussianPolicy(action_size, hidden, config.activation, observation_scale=scale),
        critic_module=TwinQ(
            hidden, config.activation, observation_scale=scale, layer_norm=bool(config.critic_layer_norm)
        ),
        observation_size=int(observation_size),
        action_size=int(action_size),
        action_low=tuple(float(x) for x in np.asarray(action_low).reshape(-1)),
        action_high=tuple(float(x) for x in np.asarray(action_high).reshape(-1)),
    )


def make_inference_fn(networks: SACNetworks) -> Callable:
    """act(params: SACParams, obs (..., O), key or None) -> action (..., A); None = deterministic."""

    def act(params: SACParams, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        obs = jnp.asarray(obs, jnp.float32)
        if key is None:
            return networks.mode(params.policy, obs)
        return networks.sample(params.policy, obs, key)[0]

    return act


def make_critic_fn(networks: SACNetworks) -> Callable:
    """critic(params: SACParams, obs, action) -> min_i Q_i(obs, action), shape (...,)."""

    def critic(params: SACParams, obs: jax.Array, action: jax.Array) -> jax.Array:
        q = networks.q_values(params.critic, jnp.asarray(obs, jnp.float32), jnp.asarray(action, jnp.float32))
        return jnp.min(q, axis=-1)

    return critic
