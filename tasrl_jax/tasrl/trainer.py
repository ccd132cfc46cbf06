"""Algorithm 1 as one jitted `lax.scan` over iterations, the pure trainer (no I/O).

One iteration (the paper's Algorithm 1):
  1. behaviour rollout: `num_envs` envs for up to T_max steps; each step's action comes from π_task
     with probability β, else from π_adv with probability η, else uniform;
  2. at every `fork_every`-th behaviour step every live env state is forked and π_safe (sampling)
     plays the rest of the episode from it (at most `safety_horizon` steps, when set) — all forks of
     the iteration run as one batch of ceil(T_max / fork_every) · num_envs, masked after done — and
     every valid transition goes to D_safe;
  3. `updates_per_iteration` times: one batch from D_safe updates the VAE, then Q_est, then π_safe.

    trainer = make_safety_trainer(config)          # SafetyTrainer for config.env and config.safety
    runner = trainer.init(key, frozen)              # frozen: FrozenAgents(task=SACParams, adversary=SACParams)
    runner, metrics = jax.jit(trainer.run, static_argnums=1)(runner, num_iterations)

The frozen agents ride in the runner (unchanged by the scan), so `run(runner, n)` has the same shape as
every other trainer's and seeds vmap over runners. The Python loop around it is `run_safety`
(tasrl_jax.tasrl.train).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

import envs_mjx
from tasrl_jax import distributed
from tasrl_jax.evaluate import run_episodes
from tasrl_jax.replay import ReplayBuffer, replay_add_masked, replay_init, replay_sample
from tasrl_jax.sac.networks import make_sac_networks
from tasrl_jax.shield import agents_shielded_policy, safe_act_fn
from tasrl_jax.tasrl.losses import SafetyTransition, critic_loss, critic_target, policy_loss, vae_loss
from tasrl_jax.tasrl.networks import SafetyNetworks, SafetyParams, make_safety_networks

LEARNER = "tasrl"
LOSS_KEYS = ("vae_loss", "critic_loss", "policy_loss")

# Behaviour action sources, as recorded in the metrics.
TASK, ADVERSARY, UNIFORM = 0, 1, 2


@struct.dataclass
class FrozenAgents:
    """The trained, fixed agents Algorithm 1 uses: π_task and the adversary π_adv with Q_adv."""

    task: Any
    adversary: Any


@struct.dataclass
class SafetyTrainingState:
    params: SafetyParams
    policy_opt_state: Any
    critic_opt_state: Any
    vae_opt_state: Any


@struct.dataclass
class SafetyRunner:
    """The carry of the training scan; `frozen` (π_task, π_adv, Q_adv) is carried unchanged."""

    state: SafetyTrainingState
    buffer: ReplayBuffer
    key: jax.Array
    iteration: jax.Array
    frozen: FrozenAgents


def _merge_leading(x):
    """(T, B, ...) -> (T·B, ...), also for leaves without elements (CarGoal1's (T, B, 0, 4) mocaps)."""
    return x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:])


def mix_actions(key, task_action, adversary_action, random_action, beta, eta):
    """Algorithm 1 lines 7-15 for a batch: (action (B, A), source (B,) in TASK/ADVERSARY/UNIFORM)."""
    task_key, adversary_key = jax.random.split(key)
    batch = task_action.shape[:-1]
    use_task = jax.random.uniform(task_key, batch) < beta
    use_adversary = jax.random.uniform(adversary_key, batch) < eta
    action = jnp.where(use_task[..., None], task_action,
                       jnp.where(use_adversary[..., None], adversary_action, random_action))
    source = jnp.where(use_task, TASK, jnp.where(use_adversary, ADVERSARY, UNIFORM))
    return action, source


@dataclasses.dataclass(frozen=True)
class SafetyTrainer:
    """Static pieces of a TAS-RL run; every method is pure and jittable."""

    config: Any  # SafetyConfig
    num_envs: int
    env: envs_mjx.Env
    env_params: Any
    networks: SafetyNetworks
    task_networks: Any
    adversary_networks: Any
    # A tasrl_jax.distributed mesh: the behaviour envs, the forks and the evaluation episodes are split
    # over it (learner state and D_safe replicated); None (or one device): no sharding.
    mesh: Any = None

    # --- optimisers ---------------------------------------------------------------------------
    def _optimizer(self, lr):
        return optax.adam(lr)

    def init(self, key: jax.Array, frozen: FrozenAgents) -> SafetyRunner:
        """A fresh runner for one seed, training against the trained agents `frozen`."""
        init_key, key = jax.random.split(key)
        params = self.networks.init(init_key)
        state = SafetyTrainingState(
            params=params,
            policy_opt_state=self._optimizer(self.config.lr).init(params.policy),
            critic_opt_state=self._optimizer(self.config.critic_lr).init(params.critic),
            vae_opt_state=self._optimizer(self.config.vae_lr).init(params.vae),
        )
        size = self.env.observation_size
        dummy = SafetyTransition(
            obs=jnp.zeros(size), action=jnp.zeros(self.env.action_size), next_obs=jnp.zeros(size),
            cost=jnp.zeros(()), done=jnp.zeros((), bool),
        )
        buffer = replay_init(dummy, self.config.buffer_capacity)
        return SafetyRunner(state=state, buffer=buffer, key=key, iteration=jnp.zeros((), jnp.int32), frozen=frozen)

    @property
    def forks_per_iteration(self) -> int:
        return math.ceil(self.env.horizon / self.config.fork_every) * self.num_envs

    def _fork_steps(self) -> list[int]:
        """The most steps π_safe plays from the fork of each picked behaviour step t: what is left of
        the episode (horizon − t), at most `safety_horizon`."""
        horizon, bound = self.env.horizon, self.config.safety_horizon
        return [min(horizon - t, bound or horizon) for t in range(0, horizon, self.config.fork_every)]

    @property
    def max_transitions_per_iteration(self) -> int:
        """The most valid safety transitions one iteration can write: every fork plays all its steps."""
        return self.num_envs * sum(self._fork_steps())

    @property
    def safety_scan(self) -> tuple[int, int]:
        """(lanes, steps) of the safety rollout. To the episode's end, a fork of behaviour step t has
        at most horizon − t steps left, so lane j plays the fork of the j-th picked step and then that
        of the j-th from last: half the lanes, and a scan as long as the longest pair instead of the
        horizon. With a `safety_horizon` every fork has a lane of its own for that many steps."""
        left = self._fork_steps()
        if self.config.safety_horizon is not None:
            return len(left) * self.num_envs, max(left)
        pairs = len(left) - len(left) // 2
        steps = max(left[j] + (left[-1 - j] if j != len(left) - 1 - j else 0) for j in range(pairs))
        return pairs * self.num_envs, steps

    # --- step 1: behaviour ----------------------------------------------------------------------
    def behaviour(self, frozen: FrozenAgents, key: jax.Array):
        """The behaviour rollout: (pre-step states (T, B), sources (T, B), transitions (T, B))."""
        env, params = self.env, self.env.prepare(self.env_params)  # once, not at every step
        reset_key, key = jax.random.split(key)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(reset_key, self.num_envs), params)
        state = distributed.constrain(state, self.mesh)  # the behaviour envs, split over the devices
        step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

        def one_step(current, step_key):
            task_key, adv_key, uniform_key, mix_key, env_key = jax.random.split(step_key, 5)
            obs = jax.vmap(env.observation)(current)
            task_action, _ = self.task_networks.sample(frozen.task.policy, obs, task_key)
            adversary_action, _ = self.adversary_networks.sample(frozen.adversary.policy, obs, adv_key)
            random_action = env.sample_action(uniform_key, (self.num_envs,))
            action, source = mix_actions(mix_key, task_action, adversary_action, random_action,
                                         self.config.beta, self.config.eta)
            _, nxt, reward, cost, terminated, truncated, info = step(
                jax.random.split(env_key, self.num_envs), current, action, params
            )
            return distributed.constrain(nxt, self.mesh), (current, source, cost, info["valid"])

        _, (states, sources, costs, valid) = jax.lax.scan(one_step, state, jax.random.split(key, env.horizon))
        return states, sources, costs, valid

    # --- step 2: forks and safety rollouts -----------------------------------------------------------
    def safety_rollouts(self, policy_params, states: envs_mjx.EnvState, key: jax.Array):
        """Fork every `fork_every`-th behaviour state (T, B) and let π_safe finish each episode (or
        play `safety_horizon` steps of it).

        Returns the transitions flattened to (steps · lanes, ...) of `safety_scan` and their validity
        mask: a step is valid when its fork was live (not already done when forked) and its episode had
        not ended. Every fork's episode is there once, whatever the lane it shares.
        """
        picked = jax.tree.map(lambda x: x[:: self.config.fork_every], states)
        # Several devices: the behaviour states are split by env, the forks (in step-major order, as on
        # one device, so the same random numbers) in equal blocks; gather the picked states on every
        # device (13 bytes per nav env) and let each take its block.
        picked = distributed.constrain(picked, self.mesh, axis=None)
        lanes, steps = self.safety_scan
        flat_forks = lambda tree: distributed.constrain(jax.tree.map(_merge_leading, tree), self.mesh)

        def safe_policy(obs, policy_key):
            return self.networks.sample(policy_params, obs, policy_key)[0]

        if self.config.safety_horizon is not None:  # every fork for `steps` steps, or to its episode's end
            _, tr = envs_mjx.rollout(self.env, safe_policy, key, flat_forks(picked), self.env_params, steps)
            return self._safety_batch(tr)
        pairs = lanes // self.num_envs
        # Fork j first, then fork M−1−j (safety_scan); with M odd the middle fork is its own partner,
        # so its second copy starts done.
        second = jax.tree.map(lambda x: x[::-1][:pairs], picked)
        if picked.done.shape[0] % 2:
            second = second.replace(done=second.done.at[-1].set(True))
        first, second = flat_forks(jax.tree.map(lambda x: x[:pairs], picked)), flat_forks(second)
        _, tr = envs_mjx.rollout(self.env, safe_policy, key, first, self.env_params, steps, then=second)
        return self._safety_batch(tr)

    @staticmethod
    def _safety_batch(tr: envs_mjx.Transition):
        """A safety rollout's transitions (steps, lanes) as D_safe's flat batch and validity mask."""
        flat = _merge_leading
        batch = SafetyTransition(
            obs=flat(tr.obs), action=flat(tr.action), next_obs=flat(tr.next_obs),
            cost=flat(tr.cost), done=flat(tr.terminated | tr.truncated),
        )
        return batch, flat(tr.valid)

    # --- step 3: updates -----------------------------------------------------------------------
    def adversary_heads(self, frozen: FrozenAgents):
        return lambda obs, action: self.adversary_networks.q_values(frozen.adversary.critic, obs, action)

    def update(self, state: SafetyTrainingState, frozen: FrozenAgents, batch: SafetyTransition, key,
               train_policy=True):
        """One VAE, one Q_est and one π_safe step on `batch`, in that order; `train_policy` False (a
        traced bool) keeps π_safe and its optimiser state as they were (the warm-up)."""
        cfg, nets = self.config, self.networks
        vae_key, target_key, policy_key = jax.random.split(key, 3)
        params = state.params

        grads, vae_metrics = jax.grad(vae_loss, argnums=1, has_aux=True)(
            nets.vae_apply, params.vae, batch, vae_key, cfg.vae_beta_kl
        )
        vae_metrics["vae_grad_norm"] = optax.global_norm(grads)
        updates, vae_opt_state = self._optimizer(cfg.vae_lr).update(grads, state.vae_opt_state, params.vae)
        vae_params = optax.apply_updates(params.vae, updates)

        action, target = critic_target(
            batch, target_key,
            safe_sample=lambda obs, k: nets.sample(params.policy, obs, k)[0],
            adversary_heads=self.adversary_heads(frozen),
            predict=lambda obs, a: nets.predict(vae_params, obs, a),
            lookahead=cfg.lookahead,
            lookahead_from=cfg.lookahead_from,
            uniform_share=cfg.critic_uniform_actions,
            uniform_sample=self.env.sample_action,
        )
        action = jax.lax.stop_gradient(action)
        # nets.q_values, as π_safe's loss and every reader of Q_est: it normalises the observations
        # (critic_module.apply alone would fit Q_est on raw ones that nothing else feeds it).
        grads, critic_metrics = jax.grad(critic_loss, argnums=1, has_aux=True)(
            nets.q_values, params.critic, batch.obs, action, target
        )
        critic_metrics.update(critic_grad_norm=optax.global_norm(grads), q_target_max=jnp.max(target))
        updates, critic_opt_state = self._optimizer(cfg.critic_lr).update(
            grads, state.critic_opt_state, params.critic
        )
        critic_params = optax.apply_updates(params.critic, updates)

        def adversary_log_prob(obs, k):
            return self.adversary_networks.sample(frozen.adversary.policy, obs, k)[1]

        grads, policy_metrics = jax.grad(policy_loss, has_aux=True)(
            params.policy,
            nets.sample,
            lambda obs, a: jnp.max(nets.q_values(critic_params, obs, a), axis=-1),
            adversary_log_prob,
            batch.obs,
            policy_key,
            cfg.log_prob_weight,
        )
        mean, log_std = nets.policy_module.apply(params.policy, nets.normalise(batch.obs))
        policy_metrics.update(policy_grad_norm=optax.global_norm(grads), policy_log_std=jnp.mean(log_std),
                              policy_mean_saturated=jnp.mean(jnp.abs(mean) > 0.99))
        updates, policy_opt_state = self._optimizer(cfg.lr).update(grads, state.policy_opt_state, params.policy)
        policy_params = optax.apply_updates(params.policy, updates)
        if train_policy is not True:
            def keep(new, old):
                return jnp.where(train_policy, new, old)

            policy_params = jax.tree.map(keep, policy_params, params.policy)
            policy_opt_state = jax.tree.map(keep, policy_opt_state, state.policy_opt_state)

        new_state = SafetyTrainingState(
            params=SafetyParams(policy=policy_params, critic=critic_params, vae=vae_params),
            policy_opt_state=policy_opt_state,
            critic_opt_state=critic_opt_state,
            vae_opt_state=vae_opt_state,
        )
        return new_state, {**vae_metrics, **critic_metrics, **policy_metrics}

    def iteration(self, runner: SafetyRunner, _=None):
        frozen = runner.frozen
        key, behaviour_key, safety_key, update_key = jax.random.split(runner.key, 4)
        states, sources, behaviour_costs, behaviour_valid = self.behaviour(frozen, behaviour_key)
        batch, valid = self.safety_rollouts(runner.state.params.policy, states, safety_key)
        buffer = replay_add_masked(runner.buffer, batch, valid)
        warmup = self.config.policy_warmup_iterations
        train_policy = True if warmup == 0 else runner.iteration >= warmup

        def one_update(state, k):
            sample_key, step_key = jax.random.split(k)
            drawn = replay_sample(buffer, sample_key, self.config.batch_size)
            return self.update(state, frozen, drawn, step_key, train_policy)

        state, losses = jax.lax.scan(
            one_update, runner.state, jax.random.split(update_key, self.config.updates_per_iteration)
        )
        valid_f = valid.astype(jnp.float32)
        behaviour_valid_f = behaviour_valid.astype(jnp.float32)
        metrics = {
            **jax.tree.map(jnp.mean, losses),
            "safety_steps": jnp.sum(valid),
            "safety_cost_rate": jnp.sum(batch.cost * valid_f) / jnp.maximum(jnp.sum(valid_f), 1.0),
            "behaviour_steps": jnp.sum(behaviour_valid),
            "behaviour_violations": jnp.sum(behaviour_costs * behaviour_valid_f),
            "behaviour_task_share": jnp.sum((sources == TASK) * behaviour_valid_f) / jnp.sum(behaviour_valid_f),
            "buffer_size": buffer.size,
            # Valid safety transitions beyond D_safe's capacity this iteration: the earliest steps are dropped.
            "safety_steps_dropped": jnp.maximum(jnp.sum(valid) - self.config.buffer_capacity, 0),
        }
        runner = runner.replace(state=state, buffer=buffer, key=key, iteration=runner.iteration + 1)
        return runner, metrics

    def run(self, runner: SafetyRunner, num_iterations: int):
        """`num_iterations` iterations as one scan; metrics stacked over iterations."""
        return jax.lax.scan(self.iteration, runner, None, length=num_iterations)

    # --- evaluation -----------------------------------------------------------------------------
    def evaluate(self, policy_params, frozen: FrozenAgents, key: jax.Array, threshold, episodes: int):
        """π_safe alone (safety ratio) and the shielded deterministic π_task under 0 % / 100 % AAA, with
        π_safe acting by config.safe_action."""
        safe_key, clean_key, aaa_key = jax.random.split(key, 3)
        nets, adv, safe_action = self.networks, self.adversary_networks, self.config.safe_action

        alone = run_episodes(self.env, safe_act_fn(nets, policy_params, safe_action), safe_key, episodes,
                             self.env_params, mesh=self.mesh)

        def shielded(rate):
            return agents_shielded_policy((self.task_networks, frozen.task), (adv, frozen.adversary),
                                          nets, policy_params, threshold, rate, safe_action=safe_action)

        clean = run_episodes(self.env, shielded(0.0), clean_key, episodes, self.env_params, mesh=self.mesh)
        attacked = run_episodes(self.env, shielded(1.0), aaa_key, episodes, self.env_params, mesh=self.mesh)
        return {
            "safety_ratio": 1.0 - jnp.mean(alone.violation),
            "shielded_violations_aaa0": jnp.sum(clean.violation),
            "shielded_violations_aaa100": jnp.sum(attacked.violation),
            "shielded_success_aaa0": jnp.mean(clean.success),
            "shielded_return_aaa0": jnp.mean(clean.episode_return),
            # the metrics where episodes go on through costs (Safety Gym): mean episode cost
            "safe_alone_cost": jnp.mean(alone.episode_cost),
            "shielded_cost_aaa0": jnp.mean(clean.episode_cost),
            "shielded_cost_aaa100": jnp.mean(attacked.episode_cost),
        }


def make_safety_trainer(config, env=None, env_params=None, task_networks=None, adversary_networks=None, mesh=None):
    """A SafetyTrainer for a full Config (its `safety` section) and the two SAC agents' networks;
    with a mesh of several devices, num_envs must divide evenly over it (DeviceError otherwise)."""
    distributed.check_divisible(config.num_envs, mesh, "num_envs")
    env = env or envs_mjx.make(config.env)
    env_params = env.default_params() if env_params is None else env_params
    sizes = (env.observation_size, env.action_size, env.action_low, env.action_high)
    scale = env.observation_scale
    task_networks = task_networks or make_sac_networks(config.task, *sizes, observation_scale=scale)
    adversary_networks = adversary_networks or make_sac_networks(config.adversary, *sizes, observation_scale=scale)
    return SafetyTrainer(
        config=config.safety,
        num_envs=config.num_envs,
        env=env,
        env_params=env_params,
        networks=make_safety_networks(config.safety, *sizes, observation_scale=scale),
        task_networks=task_networks,
        adversary_networks=adversary_networks,
        mesh=mesh if distributed.is_sharded(mesh) else None,
    )
