"""The on-policy learners' networks: a diagonal Gaussian policy, reward and cost value nets, and the
running observation statistics they see inputs through.

    networks = make_onpolicy_networks(config, observation_size, action_size, action_low, action_high)
    policy_params, value_params = networks.init(key)
    mean, log_std = networks.distribution(policy_params, stats, obs)     # (B, A), (B, A)
    v, v_cost = networks.values(value_params, stats, obs)                  # (B,), (B,)
    act = make_inference_fn(networks)            # act(OnPolicyParams, obs, key or None) -> action

The Gaussian is not squashed (as TRPO, CPO and PPO are usually run): the env clips the sampled action
to its box, and the deterministic action is the mean clipped to the box. Its log-std is one learned
vector, state-independent, so the Fisher of the mean KL has a closed form in (mean, log_std).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tasrl_jax.networks import MLP, gaussian_sample


@struct.dataclass
class RunningStats:
    """Mean and variance of every observation seen so far (Chan et al.'s parallel update)."""

    count: jax.Array
    mean: jax.Array
    m2: jax.Array

    @classmethod
    def create(cls, size: int) -> "RunningStats":
        return cls(jnp.zeros((), jnp.float32), jnp.zeros((size,), jnp.float32), jnp.zeros((size,), jnp.float32))

    def update(self, batch: jax.Array) -> "RunningStats":
        """The statistics with the rows of batch (..., size) added."""
        batch = batch.reshape(-1, batch.shape[-1])
        n = jnp.float32(batch.shape[0])
        batch_mean = jnp.mean(batch, axis=0)
        batch_m2 = jnp.sum((batch - batch_mean) ** 2, axis=0)
        total = self.count + n
        delta = batch_mean - self.mean
        return RunningStats(
            count=total,
            mean=self.mean + delta * n / total,
            m2=self.m2 + batch_m2 + delta**2 * self.count * n / total,
        )

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(self.m2 / jnp.maximum(self.count, 1.0) + 1e-8)


class GaussianMeanPolicy(nn.Module):
    """Mean = MLP(obs) (small output layer, so the initial policy is centred), log-std a parameter."""

    action_size: int
    hidden_sizes: Sequence[int]
    activation: str
    initial_log_std: float

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean = MLP(self.hidden_sizes, self.action_size, self.activation, output_scale=0.01)(obs)
        log_std = self.param("log_std", nn.initializers.constant(self.initial_log_std), (self.action_size,))
        return mean, jnp.broadcast_to(log_std, mean.shape)


class ValuePair(nn.Module):
    """V(s) and V_C(s): two independent MLPs, (..., 2)."""

    hidden_sizes: Sequence[int]
    activation: str

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        reward = MLP(self.hidden_sizes, 1, self.activation)(obs)
        cost = MLP(self.hidden_sizes, 1, self.activation)(obs)
        return jnp.concatenate([reward, cost], axis=-1)


@struct.dataclass
class OnPolicyParams:
    """What inference needs: the policy parameters and the observation statistics it was trained with."""

    policy: Any
    obs_stats: RunningStats


@dataclasses.dataclass(frozen=True)
class OnPolicyNetworks:
    """The modules, the action box and the input whitening; hashable and static."""

    policy_module: GaussianMeanPolicy
    value_module: ValuePair
    observation_size: int
    action_size: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    normalize_observations: bool
    obs_clip: float

    def init(self, key: jax.Array) -> tuple[Any, Any]:
        policy_key, value_key = jax.random.split(key)
        obs = jnp.zeros((1, self.observation_size), jnp.float32)
        return self.policy_module.init(policy_key, obs), self.value_module.init(value_key, obs)

    def whiten(self, stats: RunningStats, obs: jax.Array) -> jax.Array:
        obs = jnp.asarray(obs, jnp.float32)
        if not self.normalize_observations:
            return obs
        return jnp.clip((obs - stats.mean) / stats.std, -self.obs_clip, self.obs_clip)

    def distribution(self, policy_params, stats: RunningStats, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.policy_module.apply(policy_params, self.whiten(stats, obs))

    def values(self, value_params, stats: RunningStats, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = self.value_module.apply(value_params, self.whiten(stats, obs))
        return out[..., 0], out[..., 1]

    def mode(self, params: OnPolicyParams, obs: jax.Array) -> jax.Array:
        mean, _ = self.distribution(params.policy, params.obs_stats, obs)
        return jnp.clip(mean, jnp.asarray(self.action_low), jnp.asarray(self.action_high))


def gaussian_log_prob(action: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """log N(action; mean, exp(log_std)²) summed over the action axis, (...,)."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * np.log(2.0 * np.pi), axis=-1)


def gaussian_kl(mean0, log_std0, mean1, log_std1) -> jax.Array:
    """KL(N(mean0, σ0²) ‖ N(mean1, σ1²)) of diagonal Gaussians, summed over the action axis, (...,)."""
    var0, var1 = jnp.exp(2.0 * log_std0), jnp.exp(2.0 * log_std1)
    return jnp.sum(log_std1 - log_std0 + (var0 + (mean0 - mean1) ** 2) / (2.0 * var1) - 0.5, axis=-1)


def make_onpolicy_networks(
    config, observation_size: int, action_size: int, action_low, action_high
) -> OnPolicyNetworks:
    """Networks for an OnPolicyConfig and an env's sizes and action box."""
    hidden = tuple(int(h) for h in config.hidden_sizes)
    return OnPolicyNetworks(
        policy_module=GaussianMeanPolicy(action_size, hidden, config.activation, float(config.initial_log_std)),
        value_module=ValuePair(hidden, config.activation),
        observation_size=int(observation_size),
        action_size=int(action_size),
        action_low=tuple(float(x) for x in np.asarray(action_low).reshape(-1)),
        action_high=tuple(float(x) for x in np.asarray(action_high).reshape(-1)),
        normalize_observations=bool(config.normalize_observations),
        obs_clip=float(config.obs_clip),
    )


def make_inference_fn(networks: OnPolicyNetworks) -> Callable:
    """act(params: OnPolicyParams, obs (..., O), key or None) -> action (..., A) inside the action box:
    a sample of π clipped to the box (what the env does with it), or with key None the clipped mean."""

    def act(params: OnPolicyParams, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        if key is None:
            return networks.mode(params, obs)
        mean, log_std = networks.distribution(params.policy, params.obs_stats, obs)
        return jnp.clip(gaussian_sample(key, mean, log_std)[0], jnp.asarray(networks.action_low),
                        jnp.asarray(networks.action_high))

    return act
