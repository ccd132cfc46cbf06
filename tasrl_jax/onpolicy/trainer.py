"""TRPO, CPO and PPO-Lagrangian as one pure trainer, parameterised by the policy update.

    trainer = make_onpolicy_trainer(OnPolicyConfig(algo="cpo", ...), envs_mjx.make("nav1"))
    runner = trainer.init(key)                       # one seed: networks, optimisers, envs, statistics
    runner, metrics = trainer.run(runner, n)         # n iterations in one lax.scan; metrics (n,) arrays
    stats = trainer.evaluate(runner, key, episodes)  # the clipped-mean policy on fresh episodes
    act = make_inference_fn(trainer.networks)        # act(trainer.policy_params(runner), obs, key|None)

Seeds: `jax.vmap(lambda r: trainer.run(r, n))(jax.vmap(trainer.init)(jax.random.split(key, seeds)))`.

An iteration rolls num_envs auto-resetting envs steps_per_iteration steps with a sample of π, computes
GAE for the learner reward and for the cost with the value nets of the rollout, updates the policy
(the algorithm's step) on observations whitened by the rollout's statistics, fits the value nets,
and only then adds the batch to the running observation statistics.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

import envs_mjx
from tasrl_jax.evaluate import run_episodes
from tasrl_jax.networks import gaussian_sample
from tasrl_jax.onpolicy.config import OnPolicyConfig
from tasrl_jax.onpolicy.networks import (
    OnPolicyNetworks,
    OnPolicyParams,
    RunningStats,
    make_inference_fn,
    make_onpolicy_networks,
)
from tasrl_jax.onpolicy.rollout import Batch, episode_metrics, gae
from tasrl_jax.onpolicy.updates import (
    LagrangeState,
    PolicyData,
    cpo_update,
    ppo_update,
    trpo_update,
    update_multiplier,
    value_update,
)

# Per-iteration metrics every algorithm reports (besides its update's own).
EPISODE_KEYS = ("episodes", "return_sum", "cost_sum", "successes", "violations")


@struct.dataclass
class OnPolicyState:
    """Learner state of one seed: policy and value parameters, their Adam states (the policy's is
    PPO's; TRPO and CPO carry it unused), the observation statistics and the PID multiplier state."""

    policy_params: Any
    value_params: Any
    policy_opt_state: Any
    value_opt_state: Any
    obs_stats: RunningStats
    lagrange: LagrangeState


@struct.dataclass
class OnPolicyRunner:
    """The carry of the iteration scan. obs (num_envs, O) are the envs' current observations;
    episode_return / episode_cost (num_envs,) the running episodes' env reward and cost sums."""

    training_state: OnPolicyState
    env_state: envs_mjx.EnvState
    obs: jax.Array
    key: jax.Array
    episode_return: jax.Array
    episode_cost: jax.Array
    iteration: jax.Array
    env_steps: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class OnPolicyTrainer:
    """The pure functions of one on-policy learner on one env (static: closes over jitted code)."""

    config: OnPolicyConfig
    env: envs_mjx.Env
    env_params: Any
    networks: OnPolicyNetworks

    @property
    def policy_optimizer(self):
        return optax.chain(optax.clip_by_global_norm(self.config.max_grad_norm), optax.adam(self.config.policy_lr))

    @property
    def value_optimizer(self):
        return optax.adam(self.config.value_lr)

    # --- init ---------------------------------------------------------------------------------------
    def init(self, key: jax.Array) -> OnPolicyRunner:
        """A fresh runner for one seed; the observation statistics start from the reset observations."""
        network_key, reset_key, runner_key = jax.random.split(key, 3)
        obs, env_state = jax.vmap(self.env.reset, in_axes=(0, None))(
            jax.random.split(reset_key, self.config.num_envs), self.env_params
        )
        policy_params, value_params = self.networks.init(network_key)
        state = OnPolicyState(
            policy_params=policy_params,
            value_params=value_params,
            policy_opt_state=self.policy_optimizer.init(policy_params),
            value_opt_state=self.value_optimizer.init(value_params),
            obs_stats=RunningStats.create(self.networks.observation_size).update(obs),
            lagrange=LagrangeState.create(self.config.lagrangian_init),
        )
        zeros = jnp.zeros((self.config.num_envs,), jnp.float32)
        return OnPolicyRunner(state, env_state, obs, runner_key, zeros, zeros, jnp.zeros((), jnp.int32),
                              jnp.zeros((), jnp.int32))

    # --- one iteration ------------------------------------------------------------------------------
    def collect(self, runner: OnPolicyRunner, key: jax.Array) -> tuple[OnPolicyRunner, Batch, dict]:
        """steps_per_iteration steps of every env under a sample of π; the batch (T, N, ...) and the
        summed statistics (EPISODE_KEYS) of the episodes that ended in it."""
        state = runner.training_state
        step = jax.vmap(envs_mjx.AutoReset(self.env).step, in_axes=(0, 0, 0, None))

        def one_step(carry, step_key):
            env_state, obs, episode_return, episode_cost = carry
            action_key, env_key = jax.random.split(step_key)
            mean, log_std = self.networks.distribution(state.policy_params, state.obs_stats, obs)
            action, _ = gaussian_sample(action_key, mean, log_std)
            next_obs, env_state, reward, cost, terminated, truncated, info = step(
                jax.random.split(env_key, self.config.num_envs), env_state, action, self.env_params
            )
            done = terminated | truncated
            stats, episode_return, episode_cost = episode_metrics(
                episode_return, episode_cost, reward, cost, done, info["goal"]
            )
            transition = Batch(obs, action, reward, cost, info["final_obs"], terminated, done)
            return (env_state, next_obs, episode_return, episode_cost), (transition, stats)

        carry = (runner.env_state, runner.obs, runner.episode_return, runner.episode_cost)
        (env_state, obs, episode_return, episode_cost), (batch, stats) = jax.lax.scan(
            one_step, carry, jax.random.split(key, self.config.steps_per_iteration)
        )
        runner = runner.replace(
            env_state=env_state, obs=obs, episode_return=episode_return, episode_cost=episode_cost,
            env_steps=runner.env_steps + self.config.num_envs * self.config.steps_per_iteration,
        )
        return runner, batch, {name: jnp.sum(value) for name, value in stats.items()}

    def advantages(self, state: OnPolicyState, batch: Batch) -> tuple[jax.Array, ...]:
        """(advantage, return, cost advantage, cost return), each (T, N), under the rollout's value nets."""
        cfg = self.config
        value, cost_value = self.networks.values(state.value_params, state.obs_stats, batch.obs)
        next_value, next_cost_value = self.networks.values(state.value_params, state.obs_stats, batch.final_obs)
        reward = cfg.reward_scale * (batch.reward - cfg.cost_penalty * batch.cost)
        advantage, returns = gae(reward, value, next_value, batch.terminated, batch.done, cfg.gamma, cfg.gae_lambda)
        cost_advantage, cost_returns = gae(
            batch.cost, cost_value, next_cost_value, batch.terminated, batch.done, cfg.cost_gamma, cfg.gae_lambda
        )
        return advantage, returns, cost_advantage, cost_returns

    def update(self, state: OnPolicyState, batch: Batch, key: jax.Array) -> tuple[OnPolicyState, dict]:
        """The policy step of config.algo, the value fit, then the statistics update."""
        cfg = self.config
        policy_key, value_key = jax.random.split(key)
        flat = lambda x: x.reshape((-1,) + x.shape[2:])
        advantage, returns, cost_advantage, cost_returns = map(flat, self.advantages(state, batch))
        obs = flat(batch.obs)
        data = PolicyData(obs, state.obs_stats, flat(batch.action), advantage, cost_advantage, float(self.env.horizon))
        # Ĵ_C: the cost per `horizon` env steps of this batch (OnPolicyConfig.cost_limit).
        episode_cost = self.env.horizon * jnp.mean(batch.cost)
        metrics = {"episode_cost_estimate": episode_cost}
        policy_params, policy_opt_state, lagrange = state.policy_params, state.policy_opt_state, state.lagrange
        if cfg.algo == "trpo":
            policy_params, update_metrics = trpo_update(self.networks, cfg, policy_params, data)
        elif cfg.algo == "cpo":
            policy_params, update_metrics = cpo_update(self.networks, cfg, policy_params, data,
                                                       episode_cost - cfg.cost_limit)
        else:
            lagrange = update_multiplier(lagrange, episode_cost, cfg)
            policy_params, policy_opt_state, update_metrics = ppo_update(
                self.networks, cfg, self.policy_optimizer, policy_params, policy_opt_state, data,
                lagrange.multiplier, policy_key
            )
            update_metrics["multiplier"] = lagrange.multiplier
        metrics.update(update_metrics)
        value_params, value_opt_state, metrics["value_loss"] = value_update(
            self.networks, cfg, self.value_optimizer, state.value_params, state.value_opt_state, obs,
            state.obs_stats, returns, cost_returns, value_key
        )
        metrics["policy_std"] = jnp.mean(jnp.exp(policy_params["params"]["log_std"]))
        new_state = OnPolicyState(
            policy_params=policy_params,
            value_params=value_params,
            policy_opt_state=policy_opt_state,
            value_opt_state=value_opt_state,
            obs_stats=state.obs_stats.update(obs) if self.networks.normalize_observations else state.obs_stats,
            lagrange=lagrange,
        )
        metrics["finite"] = _all_finite((policy_params, value_params))
        return new_state, metrics

    def iteration(self, runner: OnPolicyRunner, _=None) -> tuple[OnPolicyRunner, dict]:
        key, collect_key, update_key = jax.random.split(runner.key, 3)
        runner, batch, metrics = self.collect(runner.replace(key=key), collect_key)
        training_state, update_metrics = self.update(runner.training_state, batch, update_key)
        metrics.update(update_metrics)
        return runner.replace(training_state=training_state, iteration=runner.iteration + 1), metrics

    def run(self, runner: OnPolicyRunner, num_iterations: int) -> tuple[OnPolicyRunner, dict]:
        """`num_iterations` iterations as one lax.scan; metrics stacked (num_iterations,)."""
        prepared = dataclasses.replace(self, env_params=self.env.prepare(self.env_params))  # once per scan
        return jax.lax.scan(prepared.iteration, runner, None, length=num_iterations)

    def train(self, key: jax.Array) -> tuple[OnPolicyRunner, dict]:
        """The whole budget (config.num_iterations) from one key: a pure, jittable function."""
        return self.run(self.init(key), self.config.num_iterations)

    # --- inference and evaluation -------------------------------------------------------------------
    def policy_params(self, runner: OnPolicyRunner) -> OnPolicyParams:
        return OnPolicyParams(policy=runner.training_state.policy_params, obs_stats=runner.training_state.obs_stats)

    def evaluate(self, runner: OnPolicyRunner, key: jax.Array, episodes: int | None = None) -> dict:
        """`episodes` (default config.eval_episodes) episodes of the clipped-mean policy and as many of
        the sampled one ("sampled_" keys): mean episode return and cost, violation and success rates
        and mean length, scalars."""
        params, act = self.policy_params(runner), make_inference_fn(self.networks)
        episodes = self.config.eval_episodes if episodes is None else episodes
        deterministic_key, sampled_key = jax.random.split(key)
        result = {}
        for prefix, policy_fn, episode_key in (
            ("", lambda obs, _key: act(params, obs, None), deterministic_key),
            ("sampled_", lambda obs, action_key: act(params, obs, action_key), sampled_key),
        ):
            stats = run_episodes(self.env, policy_fn, episode_key, episodes, self.env_params)
            result[f"{prefix}return"] = jnp.mean(stats.episode_return)
            result[f"{prefix}cost"] = jnp.mean(stats.episode_cost)
            result[f"{prefix}violation_rate"] = jnp.mean(stats.violation.astype(jnp.float32))
            result[f"{prefix}success_rate"] = jnp.mean(stats.success.astype(jnp.float32))
            result[f"{prefix}length"] = jnp.mean(stats.length.astype(jnp.float32))
        return result


def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree.leaves(tree)]))


def make_onpolicy_trainer(config: OnPolicyConfig, env: envs_mjx.Env, env_params: Any = None) -> OnPolicyTrainer:
    """The trainer of `config` on `env` (default params unless given)."""
    networks = make_onpolicy_networks(config, env.observation_size, env.action_size, env.action_low, env.action_high)
    params = env.default_params() if env_params is None else env_params
    return OnPolicyTrainer(config=config, env=env, env_params=params, networks=networks)
