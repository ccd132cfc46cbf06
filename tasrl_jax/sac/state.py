"""SAC's carried state: the learner state of one seed and the runner the iteration scan carries."""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

import envs_mjx
from tasrl_jax.replay import ReplayBuffer


@struct.dataclass
class TrainingState:
    """Learner state of one seed: parameters (θ policy, φ twin critics, φ̄ targets, log α), the Adam
    states, and the number of gradient steps taken."""

    policy_params: Any
    critic_params: Any
    target_critic_params: Any
    log_alpha: jax.Array
    policy_opt_state: Any
    critic_opt_state: Any
    alpha_opt_state: Any
    gradient_steps: jax.Array


@struct.dataclass
class Runner:
    """The carry of the iteration scan: everything one seed's training needs to continue.

    obs (num_envs, O) is the current observation of each env; episode_return / episode_cost (num_envs,)
    accumulate the running episode's env reward and cost for the metrics; env_steps counts env steps
    of this seed (warm-up included).
    """

    training_state: TrainingState
    env_state: envs_mjx.EnvState
    obs: jax.Array
    buffer: ReplayBuffer
    key: jax.Array
    episode_return: jax.Array
    episode_cost: jax.Array
    iteration: jax.Array
    env_steps: jax.Array


@struct.dataclass
class TerminalReplayRunner(Runner):
    """A Runner that also keeps the transitions ending an episode by termination (violations, goal
    arrivals) in a buffer of their own (config.terminal_fraction > 0, see SACTrainer.sample_batch).
    A subclass, so runs without it keep the Runner layout their checkpoints were written with."""

    terminal_buffer: ReplayBuffer


# Per-iteration metrics: "mean" ones are averaged over a chunk, "sum" ones summed.
LOSS_KEYS = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean")
FINITE_KEYS = ("policy_params", "critic_params", "target_critic_params", "log_alpha")
