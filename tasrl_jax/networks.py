"""Flax (linen) building blocks shared by every learner: MLP, policies, twin critics.

Shapes: observations (..., obs_size), actions (..., action_size); every module acts on the last axis,
so any leading batch shape works.

Policies come as a module that outputs distribution parameters plus pure functions on those
parameters (sample with log-probability, deterministic action), Brax style, so losses, rollouts and
inference share one definition:

    policy = SquashedGaussianPolicy(action_size=2, hidden_sizes=(256, 256))
    mean, log_std = policy.apply(params, obs)
    action, log_prob = squashed_gaussian_sample(key, mean, log_std, low, high)
    action = squashed_gaussian_mode(mean, low, high)          # tanh(mean) scaled to the bounds
"""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

ACTIVATIONS: dict[str, Callable] = {
    "relu": nn.relu,
    "tanh": nn.tanh,
    "elu": nn.elu,
    "gelu": nn.gelu,
    "swish": nn.swish,
}

# The SAC log-std range (as in the SAC reference code); squashed into it smoothly with tanh so the
# gradient never dies at a hard clip.
LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


def normalise(obs: jax.Array, observation_scale: Sequence[float] | None) -> jax.Array:
    """obs / observation_scale per dimension (the env's `observation_scale`: its typical extent), so raw
    coordinates such as nav's x ≈ −50 enter the first layer at O(1); None leaves obs as they are."""
    if observation_scale is None:
        return obs
    return obs / jnp.asarray(observation_scale, obs.dtype)


def check_last_axis(x, size: int, what: str):
    """x itself if its last axis has `size` entries; else a ValueError naming the shape and the expected
    one (a Python check on the static shape, so it costs nothing inside jit)."""
    shape = tuple(jnp.shape(x))
    if not shape or shape[-1] != size:
        raise ValueError(f"{what} must have shape (..., {size}), got {shape}")
    return x


def activation_fn(name: str) -> Callable:
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; choose one of {', '.join(ACTIVATIONS)}")
    return ACTIVATIONS[name]


class MLP(nn.Module):
    """Dense layers of `hidden_sizes` with `activation` between them, then a linear `output_size`.

    The output layer starts with small weights (scale `output_scale` of the default init) so initial
    policies are near their centre and initial critics near zero. `layer_norm` normalises each hidden
    layer before its activation, which bounds how far a critic extrapolates to inputs it never saw.
    """

    hidden_sizes: Sequence[int]
    output_size: int
    activation: str = "relu"
    output_scale: float = 1.0
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = activation_fn(self.activation)
        for size in self.hidden_sizes:
            x = nn.Dense(size)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = act(x)
        init = nn.initializers.variance_scaling(self.output_scale**2 / 3.0, "fan_in", "uniform")
        return nn.Dense(self.output_size, kernel_init=init)(x)


class SquashedGaussianPolicy(nn.Module):
    """π(a | s) = low + (high − low)(tanh(u) + 1) / 2 with u ~ N(mean(s), std(s)²)  (SAC's policy).

    Returns the pre-squash (mean, log_std), each (..., action_size); log_std lies in
    [LOG_STD_MIN, LOG_STD_MAX].
    """

    action_size: int
    hidden_sizes: Sequence[int]
    activation: str = "relu"
    observation_scale: Sequence[float] | None = None  # obs are divided by it first (see normalise)

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        obs = normalise(obs, self.observation_scale)
        out = MLP(self.hidden_sizes, 2 * self.action_size, self.activation, output_scale=0.1)(obs)
        mean, raw_log_std = jnp.split(out, 2, axis=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(raw_log_std) + 1.0)
        return mean, log_std


def _scale(low, high):
    low = jnp.asarray(low, jnp.float32)
    high = jnp.asarray(high, jnp.float32)
    return (high + low) / 2.0, (high - low) / 2.0


def squashed_gaussian_mode(mean: jax.Array, low, high) -> jax.Array:
    """The deterministic action tanh(mean) scaled to [low, high]."""
    centre, half = _scale(low, high)
    return centre + half * jnp.tanh(mean)


def squashed_gaussian_sample(
    key: jax.Array, mean: jax.Array, log_std: jax.Array, low, high
) -> tuple[jax.Array, jax.Array]:
    """A re-parameterised sample a and its log-density log π(a | s), shapes (..., A) and (...,).

    log π(a) = log N(u; mean, std) − Σ log(1 − tanh(u)²) − Σ log((high − low) / 2), with
    log(1 − tanh(u)²) = 2 (log 2 − u − softplus(−2u)) for numerical stability.
    """
    centre, half = _scale(low, high)
    std = jnp.exp(log_std)
    noise = jax.random.normal(key, mean.shape, mean.dtype)
    pre_squash = mean + std * noise
    gaussian_log_prob = -0.5 * noise**2 - log_std - 0.5 * np.log(2.0 * np.pi)
    log_det = 2.0 * (np.log(2.0) - pre_squash - jax.nn.softplus(-2.0 * pre_squash)) + jnp.log(half)
    log_prob = jnp.sum(gaussian_log_prob - log_det, axis=-1)
    action = centre + half * jnp.tanh(pre_squash)
    return action, log_prob


def squashed_gaussian_log_prob(action: jax.Array, mean: jax.Array, log_std: jax.Array, low, high) -> jax.Array:
    """log π(action | s) of a given action inside (low, high); (...,). Used by tests and baselines."""
    centre, half = _scale(low, high)
    squashed = jnp.clip((action - centre) / half, -1.0 + 1e-6, 1.0 - 1e-6)
    pre_squash = jnp.arctanh(squashed)
    noise = (pre_squash - mean) / jnp.exp(log_std)
    gaussian_log_prob = -0.5 * noise**2 - log_std - 0.5 * np.log(2.0 * np.pi)
    log_det = 2.0 * (np.log(2.0) - pre_squash - jax.nn.softplus(-2.0 * pre_squash)) + jnp.log(half)
    return jnp.sum(gaussian_log_prob - log_det, axis=-1)


class GaussianPolicy(nn.Module):
    """An unsquashed Gaussian: mean = scaled tanh of an MLP, std state-independent and learned.

    (The TAS-RL safety policy π_safe of Algorithm 1: initial log-std log(0.1).) Returns (mean, log_std),
    mean (..., A) inside [low, high], log_std (A,) broadcast to the mean's shape.
    """

    action_size: int
    hidden_sizes: Sequence[int]
    action_low: Sequence[float]
    action_high: Sequence[float]
    activation: str = "relu"
    initial_log_std: float = float(np.log(0.1))

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        raw = MLP(self.hidden_sizes, self.action_size, self.activation)(obs)
        mean = squashed_gaussian_mode(raw, self.action_low, self.action_high)
        log_std = self.param(
            "log_std", nn.initializers.constant(self.initial_log_std), (self.action_size,)
        )
        return mean, jnp.broadcast_to(log_std, mean.shape)


def gaussian_sample(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A re-parameterised sample of N(mean, exp(log_std)²) and its log-density (...,)."""
    noise = jax.random.normal(key, mean.shape, mean.dtype)
    action = mean + jnp.exp(log_std) * noise
    log_prob = jnp.sum(-0.5 * noise**2 - log_std - 0.5 * np.log(2.0 * np.pi), axis=-1)
    return action, log_prob


class TwinQ(nn.Module):
    """`num_critics` independent critics Q_i(s, a), one MLP each, evaluated together (nn.vmap).

    Returns (..., num_critics). The SAC target and Q_adv use the minimum over the last axis.
    """

    hidden_sizes: Sequence[int]
    activation: str = "relu"
    num_critics: int = 2
    observation_scale: Sequence[float] | None = None  # obs (not actions) are divided by it first
    layer_norm: bool = False  # LayerNorm in every hidden layer (see MLP)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([normalise(obs, self.observation_scale), action], axis=-1)
        critics = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=-1,
            axis_size=self.num_critics,
        )(self.hidden_sizes, 1, self.activation, layer_norm=self.layer_norm)
        return critics(x)[..., 0, :]
