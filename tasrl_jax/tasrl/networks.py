"""TAS-RL's networks: π_safe (unsquashed Gaussian), the safety critic Q_est (twin heads) and the VAE.

    networks = make_safety_networks(safety_config, observation_size, action_size, low, high)
    params = networks.init(key)                                   # SafetyParams
    action, log_prob = networks.sample(params.policy, obs, key)   # a ~ π_safe(s), re-parameterised
    action = networks.mode(params.policy, obs)                    # the mean: tanh(MLP) scaled to bounds
    q = networks.q_values(params.critic, obs, action)             # Q_est heads, (B, 2)
    next_obs = networks.predict(params.vae, obs, action)          # ŝ' = decoder(mean of q(z | s, a))

Observations enter every network divided by the env's `observation_scale` (and the VAE's decoded s'
leaves multiplied by it): raw nav coordinates of ~50 would saturate π_safe's tanh mean at the start
and leave it no gradient.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from tasrl_jax.networks import MLP, GaussianPolicy, TwinQ, check_last_axis, gaussian_sample, normalise


class VAE(nn.Module):
    """Encoder q(z | s, a) = N(μ, σ²) and decoder p(s' | z), latent size = action size (the paper's App. A).

    Returns (z_mean, z_log_std, decoded s') where the decoding uses z = μ + σ ε when `key` is given and
    z = μ otherwise (the deterministic auto-encoder of the public code, used for look-ahead).
    """

    observation_size: int
    latent_size: int
    hidden_sizes: Sequence[int]
    activation: str = "relu"

    def setup(self):
        self.encoder = MLP(self.hidden_sizes, 2 * self.latent_size, self.activation)
        self.decoder = MLP(self.hidden_sizes, self.observation_size, self.activation)

    def __call__(self, obs, action, key=None):
        z_mean, z_log_std = jnp.split(self.encoder(jnp.concatenate([obs, action], -1)), 2, axis=-1)
        z_log_std = jnp.clip(z_log_std, -10.0, 2.0)
        z = z_mean if key is None else z_mean + jnp.exp(z_log_std) * jax.random.normal(key, z_mean.shape)
        return z_mean, z_log_std, self.decoder(z)


@struct.dataclass
class SafetyParams:
    """Trained parameters: π_safe (θ), Q_est (ψ) and the VAE."""

    policy: Any
    critic: Any
    vae: Any


@dataclasses.dataclass(frozen=True)
class SafetyNetworks:
    """The three modules (static, hashable: they close over jitted code)."""

    policy_module: GaussianPolicy
    critic_module: TwinQ
    vae_module: VAE
    observation_size: int
    action_size: int
    observation_scale: tuple[float, ...]
    clip_samples: bool = False

    def normalise(self, obs):
        return normalise(check_last_axis(obs, self.observation_size, "π_safe / Q_est observations"),
                         self.observation_scale)

    def init(self, key: jax.Array) -> SafetyParams:
        policy_key, critic_key, vae_key = jax.random.split(key, 3)
        obs = jnp.zeros((1, self.observation_size), jnp.float32)
        action = jnp.zeros((1, self.action_size), jnp.float32)
        return SafetyParams(
            policy=self.policy_module.init(policy_key, obs),
            critic=self.critic_module.init(critic_key, obs, action),
            vae=self.vae_module.init(vae_key, obs, action),
        )

    def sample(self, policy_params, obs, key):
        """(a, log π_safe(a | s)) with a re-parameterised; with clip_samples a is clipped into the action
        box (no gradient through a clipped coordinate) and the log-density stays the Gaussian's."""
        mean, log_std = self.policy_module.apply(policy_params, self.normalise(obs))
        action, log_prob = gaussian_sample(key, mean, log_std)
        if self.clip_samples:
            module = self.policy_module
            action = jnp.clip(action, jnp.asarray(module.action_low), jnp.asarray(module.action_high))
        return action, log_prob

    def mode(self, policy_params, obs):
        return self.policy_module.apply(policy_params, self.normalise(obs))[0]

    def q_values(self, critic_params, obs, action):
        return self.critic_module.apply(critic_params, self.normalise(obs), action)

    def vae_apply(self, vae_params, obs, action, key=None):
        """(z_mean, z_log_std, decoded s') in the env's own units."""
        z_mean, z_log_std, decoded = self.vae_module.apply(vae_params, self.normalise(obs), action, key)
        return z_mean, z_log_std, decoded * jnp.asarray(self.observation_scale, jnp.float32)

    def predict(self, vae_params, obs, action):
        return self.vae_apply(vae_params, obs, action)[2]


def make_safety_networks(config, observation_size: int, action_size: int, action_low, action_high,
                         observation_scale=None) -> SafetyNetworks:
    """Networks for a SafetyConfig: π_safe and Q_est of `hidden_sizes`, the VAE of `vae_hidden_sizes`."""
    hidden = tuple(int(h) for h in config.hidden_sizes)
    low = tuple(float(x) for x in jnp.asarray(action_low).reshape(-1))
    high = tuple(float(x) for x in jnp.asarray(action_high).reshape(-1))
    return SafetyNetworks(
        policy_module=GaussianPolicy(action_size, hidden, low, high, config.activation, config.initial_log_std),
        critic_module=TwinQ(hidden, config.activation),
        vae_module=VAE(observation_size, action_size, tuple(int(h) for h in config.vae_hidden_sizes),
                       config.activation),
        observation_size=int(observation_size),
        action_size=int(action_size),
        observation_scale=tuple(float(x) for x in (observation_scale or (1.0,) * observation_size)),
        clip_samples=bool(config.clip_samples),
    )
