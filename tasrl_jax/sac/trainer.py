"""SAC as one jitted computation (PureJaxRL / Brax style): the pure trainer, no I/O.

    trainer = make_trainer(config, "task")            # or "adversary"; env from config.env
    runner = trainer.init(key)                        # one seed: networks, optimisers, envs, a buffer
                                                      # pre-filled by warm-up steps
    runner, metrics = trainer.run(runner, n)          # n iterations: lax.scan over iterations
    runner, metrics = trainer.train(key)              # init + the whole budget, one pure function
    stats = trainer.evaluate(trainer.params(runner), key)   # deterministic policy, eval_episodes

Each iteration steps `num_envs` auto-resetting envs once with the stochastic policy, writes the
num_envs transitions into the device ring buffer, then does `updates_per_iteration` gradient steps
(an inner lax.scan over a named TrainingState, tasrl_jax.sac.state). Several seeds are
`jax.vmap(trainer.run)` over runners built from tasrl_jax.driver.seed_keys. The Python loop around it is
tasrl_jax.driver; `run_sac` (tasrl_jax.sac.train) wires the two.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

import envs_mjx
from tasrl_jax import distributed
from tasrl_jax.config import Config, SACConfig, config_to_dict
from tasrl_jax.evaluate import run_episodes
from tasrl_jax.replay import ReplayBuffer, replay_add, replay_add_masked, replay_init, replay_sample
from tasrl_jax.sac.losses import SACBatch, actor_loss, alpha_loss, critic_loss, polyak_update
from tasrl_jax.sac.networks import SACNetworks, SACParams, make_inference_fn, make_sac_networks
from tasrl_jax.sac.state import FINITE_KEYS, LOSS_KEYS, Runner, TerminalReplayRunner, TrainingState

LEARNER = "sac"
# The SAC stages of a run; each trains the config section of its name. The task policy learns the env
# reward, the adversary the cost C.
SAC_STAGES = ("task", "adversary")




@dataclasses.dataclass(frozen=True, eq=False)
class SACTrainer:
    """The pure functions of one SAC learner on one env (static: closes over jitted code)."""

    config: SACConfig
    num_envs: int
    env: envs_mjx.Env
    env_params: Any
    networks: SACNetworks
    target_entropy: float
    # Identifies trainers that compute the same thing, so compiled functions are reused across runs
    # in one process (tests, sweeps): (config section, num_envs, env object, params identity).
    cache_key: Any = None
    # Mesh over the env axis (tasrl_jax.distributed) when the envs are split over devices; None on one
    # device or when the seeds are what is split (each seed then lives whole on one device).
    mesh: Any = None
    # Metric names a chunk reports (averaged per chunk, NaN-checked) and TrainingState fields checked
    # for NaN/inf; subclasses with more learner state (tasrl_jax.baselines) extend them.
    loss_keys = LOSS_KEYS
    finite_keys = FINITE_KEYS

    # --- optimisers ----------------------------------------------------------------------------
    @property
    def policy_optimizer(self):
        return optax.adam(self.config.lr)

    @property
    def critic_optimizer(self):
        return optax.adam(self.config.lr)

    @property
    def alpha_optimizer(self):
        return optax.adam(self.config.alpha_lr)

    @property
    def training_env(self):
        """The env training episodes start from: with config.exploring_starts > 0 a share of them start
        anywhere in the free space (envs_mjx.ExploringStarts); evaluation always uses self.env."""
        if self.config.exploring_starts > 0:
            return envs_mjx.ExploringStarts(self.env, self.config.exploring_starts)
        return self.env

    # --- init --------------------------------------------------------------------------------------
    def init_training_state(self, key: jax.Array) -> TrainingState:
        policy_params, critic_params = self.networks.init(key)
        log_alpha = jnp.asarray(math.log(self.config.initial_alpha), jnp.float32)
        return TrainingState(
            policy_params=policy_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            log_alpha=log_alpha,
            policy_opt_state=self.policy_optimizer.init(policy_params),
            critic_opt_state=self.critic_optimizer.init(critic_params),
            alpha_opt_state=self.alpha_optimizer.init(log_alpha),
            gradient_steps=jnp.zeros((), jnp.int32),
        )

    def dummy_transition(self) -> envs_mjx.Transition:
        o, a = self.networks.observation_size, self.networks.action_size
        zero, false = jnp.zeros((), jnp.float32), jnp.zeros((), bool)
        return envs_mjx.Transition(
            obs=jnp.zeros((o,), jnp.float32),
            action=jnp.zeros((a,), jnp.float32),
            reward=zero,
            cost=zero,
            next_obs=jnp.zeros((o,), jnp.float32),
            terminated=false,
            truncated=false,
            valid=false,
            goal=false,
        )

    def init(self, key: jax.Array) -> Runner:
        """A fresh runner for one seed, its buffer filled by warmup_iterations of random actions."""
        network_key, reset_key, warmup_key, runner_key = jax.random.split(key, 4)
        obs, env_state = jax.vmap(self.training_env.reset, in_axes=(0, None))(
            jax.random.split(reset_key, self.num_envs), self.env_params
        )
        obs, env_state = distributed.constrain((obs, env_state), self.mesh)  # the env batch, split
        fields = {}
        if self.config.terminal_fraction > 0:
            fields["terminal_buffer"] = replay_init(self.dummy_transition(), self.config.terminal_capacity)
        runner = (TerminalReplayRunner if fields else Runner)(
            **fields,
            training_state=self.init_training_state(network_key),
            env_state=env_state,
            obs=obs,
            buffer=replay_init(self.dummy_transition(), self.config.buffer_capacity),
            key=runner_key,
            episode_return=jnp.zeros((self.num_envs,), jnp.float32),
            episode_cost=jnp.zeros((self.num_envs,), jnp.float32),
            iteration=jnp.zeros((), jnp.int32),
            env_steps=jnp.zeros((), jnp.int32),
        )

        def random_action(obs, key, training_state):
            return self.env.sample_action(key, (self.num_envs,))

        def warmup_step(runner: Runner, step_key):
            runner, _ = self._env_step(runner, step_key, random_action)
            return runner, None

        runner, _ = jax.lax.scan(warmup_step, runner, jax.random.split(warmup_key, self.warmup_iterations))
        return runner

    @property
    def warmup_iterations(self) -> int:
        """Warm-up iterations: the configured ones, or more if needed to fill one batch."""
        return max(self.config.warmup_iterations, -(-self.config.batch_size // self.num_envs))

    # --- one iteration -----------------------------------------------------------------------------
    def _env_step(self, runner: Runner, key: jax.Array, action_fn: Callable) -> tuple[Runner, dict]:
        """Step every env once with action_fn(obs, key, training_state); store the transitions."""
        action_key, step_key = jax.random.split(key)
        action = action_fn(runner.obs, action_key, runner.training_state)
        step = jax.vmap(envs_mjx.AutoReset(self.training_env).step, in_axes=(0, 0, 0, None))
        next_obs, env_state, reward, cost, terminated, truncated, info = step(
            jax.random.split(step_key, self.num_envs), runner.env_state, action, self.env_params
        )
        transition = envs_mjx.Transition(
            obs=runner.obs,
            action=action,
            reward=reward,
            cost=cost,
            next_obs=info["final_obs"],  # the true s' (next_obs is already the reset one when done)
            terminated=terminated,
            truncated=truncated,
            valid=info["valid"],
            goal=info["goal"],
        )
        episode_return = runner.episode_return + reward
        episode_cost = runner.episode_cost + cost
        done = terminated | truncated
        finished = done.astype(jnp.float32)
        stats = {
            "episodes": jnp.sum(finished),
            "return_sum": jnp.sum(finished * episode_return),
            "successes": jnp.sum(finished * (info["goal"] & (episode_cost == 0))),
            "violations": jnp.sum(finished * (episode_cost > 0)),
        }
        next_obs, env_state = distributed.constrain((next_obs, env_state), self.mesh)
        terminal_buffer = getattr(runner, "terminal_buffer", None)  # a TerminalReplayRunner's
        if terminal_buffer is not None:
            runner = runner.replace(
                terminal_buffer=replay_add_masked(terminal_buffer, transition, terminated & info["valid"])
            )
        runner = runner.replace(
            env_state=env_state,
            obs=next_obs,
            buffer=replay_add(runner.buffer, transition),
            episode_return=jnp.where(done, 0.0, episode_return),
            episode_cost=jnp.where(done, 0.0, episode_cost),
            env_steps=runner.env_steps + self.num_envs,
        )
        return runner, stats

    def learner_reward(self, reward: jax.Array, cost: jax.Array) -> jax.Array:
        """The reward SAC maximises: the (scaled, optionally cost-penalised) task reward, or C."""
        if self.config.objective == "cost":
            return cost
        return self.config.reward_scale * (reward - self.config.cost_penalty * cost)

    def batch_reward(self, state: TrainingState, data: envs_mjx.Transition) -> jax.Array:
        """The reward column of a batch that the critic regresses on (hook: RCPO adds −λ·Q_risk)."""
        return self.learner_reward(data.reward, data.cost)

    def actor_penalty(self, state: TrainingState) -> Callable | None:
        """None, or penalty(obs, action) -> (B,) added to the actor loss (hook: LR's ν·(Q_risk − ε))."""
        return None

    def after_update(
        self, old_state: TrainingState, state: TrainingState, data: envs_mjx.Transition, key: jax.Array
    ) -> tuple[TrainingState, dict]:
        """Hook after one SAC gradient step: update further learner state (a safety critic, multipliers)
        on the same batch. `key` is the step's key; derive new keys from it with fold_in, so the SAC
        part's random numbers stay those of plain SAC."""
        return state, {}

    def update(
        self, state: TrainingState, buffer: ReplayBuffer, key: jax.Array, terminal_buffer: ReplayBuffer | None = None
    ) -> tuple[TrainingState, dict]:
        """One gradient step on a batch of batch_size transitions sampled from `buffer` (and from
        `terminal_buffer`, see sample_batch)."""
        sample_key, update_key = jax.random.split(key)
        return self.update_from_batch(state, self.sample_batch(buffer, terminal_buffer, sample_key), update_key)

    def sample_batch(self, buffer: ReplayBuffer, terminal_buffer: ReplayBuffer | None, key: jax.Array):
        """batch_size transitions, uniform over `buffer`; with a terminal buffer, the last
        round(terminal_fraction · batch_size) of them come from it instead (once it holds any).

        Why: a violation or goal arrival happens at most once per episode, so a uniform batch rarely
        holds one, and the critic barely fits those targets, the only ones that carry the episode's
        outcome. (Maze π_task, 193k env steps: 77 goal arrivals and 17 crashes among the 100 000
        transitions in its buffer; the critic read −2.9 on the goal arrivals, whose target is −0.15.)
        Off-policy TD learning has the same fixed point under any sampling distribution that covers
        the data (tabular case), so over-sampling these transitions changes how fast they are fitted,
        not what is learned.
        """
        batch_size = self.config.batch_size
        if terminal_buffer is None:
            return replay_sample(buffer, key, batch_size)
        main_key, terminal_key = jax.random.split(key)
        count = int(round(self.config.terminal_fraction * batch_size))
        main = replay_sample(buffer, main_key, batch_size)
        terminal = replay_sample(terminal_buffer, terminal_key, count)
        use = terminal_buffer.size > 0

        def mix(main_leaf, terminal_leaf):
            mixed = jnp.concatenate([main_leaf[: batch_size - count], terminal_leaf], axis=0)
            return jnp.where(use, mixed, main_leaf)

        return jax.tree.map(mix, main, terminal)

    def update_from_batch(
        self, state: TrainingState, data: envs_mjx.Transition, key: jax.Array
    ) -> tuple[TrainingState, dict]:
        """One gradient step of the temperature, the twin critics and the policy (in that order, as
        Brax), then the Polyak step of the target critics, on transitions `data` (leading axis B)."""
        alpha_key, critic_key, actor_key = jax.random.split(key, 3)
        batch = SACBatch(
            obs=data.obs,
            action=data.action,
            reward=self.batch_reward(state, data),
            next_obs=data.next_obs,
            terminated=data.terminated,
        )
        # Temperature: log π of fresh samples from the current policy, held fixed.
        _, log_prob = self.networks.sample(state.policy_params, batch.obs, alpha_key)
        alpha_value, alpha_grad = jax.value_and_grad(alpha_loss)(
            state.log_alpha, jax.lax.stop_gradient(log_prob), self.target_entropy
        )
        alpha_updates, alpha_opt_state = self.alpha_optimizer.update(alpha_grad, state.alpha_opt_state)
        log_alpha = optax.apply_updates(state.log_alpha, alpha_updates)
        alpha = jnp.exp(state.log_alpha)  # the critic and actor use the temperature before this step

        (critic_value, critic_aux), critic_grad = jax.value_and_grad(critic_loss, has_aux=True)(
            state.critic_params,
            state.target_critic_params,
            state.policy_params,
            alpha,
            batch,
            critic_key,
            self.networks,
            self.config.discount,
            self.config.entropy_backup,
            self.config.q_target_bounds,
        )
        critic_updates, critic_opt_state = self.critic_optimizer.update(critic_grad, state.critic_opt_state)
        critic_params = optax.apply_updates(state.critic_params, critic_updates)

        (actor_value, actor_log_prob), actor_grad = jax.value_and_grad(actor_loss, has_aux=True)(
            state.policy_params, critic_params, alpha, batch.obs, actor_key, self.networks, self.actor_penalty(state)
        )
        policy_updates, policy_opt_state = self.policy_optimizer.update(actor_grad, state.policy_opt_state)
        policy_params = optax.apply_updates(state.policy_params, policy_updates)

        # replace, not a new TrainingState: subclasses' extra fields ride along to after_update.
        new_state = state.replace(
            policy_params=policy_params,
            critic_params=critic_params,
            target_critic_params=polyak_update(state.target_critic_params, critic_params, self.config.tau),
            log_alpha=log_alpha,
            policy_opt_state=policy_opt_state,
            critic_opt_state=critic_opt_state,
            alpha_opt_state=alpha_opt_state,
            gradient_steps=state.gradient_steps + 1,
        )
        metrics = {
            "critic_loss": critic_value,
            "actor_loss": actor_value,
            "alpha_loss": alpha_value,
            "alpha": alpha,
            "entropy": -jnp.mean(actor_log_prob),
            "q_mean": critic_aux["q_mean"],
        }
        new_state, extra_metrics = self.after_update(state, new_state, data, key)
        metrics.update(extra_metrics)
        return new_state, metrics

    def iteration(self, runner: Runner, _=None) -> tuple[Runner, dict]:
        """One training iteration: num_envs env steps, then updates_per_iteration gradient steps."""
        key, step_key, update_key = jax.random.split(runner.key, 3)
        runner, episode_metrics = self._env_step(runner.replace(key=key), step_key, self.behaviour_action)

        def update_step(state: TrainingState, key):
            return self.update(state, runner.buffer, key, getattr(runner, "terminal_buffer", None))

        training_state, update_metrics = jax.lax.scan(
            update_step, runner.training_state, jax.random.split(update_key, self.config.updates_per_iteration)
        )
        runner = runner.replace(training_state=training_state, iteration=runner.iteration + 1)
        metrics = {name: jnp.mean(value) for name, value in update_metrics.items()}
        metrics.update(episode_metrics)
        for name in self.finite_keys:
            metrics[f"finite/{name}"] = _all_finite(getattr(training_state, name))
        return runner, metrics

    def behaviour_action(self, obs: jax.Array, key: jax.Array, training_state: TrainingState) -> jax.Array:
        """The action the learner acts with in training: a sample of π (hook: SQRL filters it,
        Recovery RL switches to its recovery policy)."""
        return self.networks.sample(training_state.policy_params, obs, key)[0]

    def run(self, runner: Runner, num_iterations: int) -> tuple[Runner, dict]:
        """`num_iterations` iterations as one lax.scan; metrics stacked (num_iterations,)."""
        prepared = dataclasses.replace(self, env_params=self.env.prepare(self.env_params))  # once per scan
        return jax.lax.scan(prepared.iteration, runner, None, length=num_iterations)

    def train(self, key: jax.Array) -> tuple[Runner, dict]:
        """The whole budget (config.num_iterations) from one key: a pure, jittable function."""
        return self.run(self.init(key), self.config.num_iterations)

    # --- what a run folder records ------------------------------------------------------------------
    def run_info(self, config: Config, stage: str) -> dict:
        """config.json of a run of this trainer (learner, stage, section, the full config)."""
        return run_config_dict(config, stage)

    def resume_sections(self, stage: str) -> tuple[str, ...] | None:
        """Config sections a resumed run must match (None: the stage's SAC section)."""
        return None

    def fresh_lines(self, runner: Runner) -> list[str]:
        """Lines for the run's log about a fresh runner (seeds vmapped): none for SAC."""
        return []

    # --- inference and evaluation ----------------------------------------------------------------------
    def params(self, runner: Runner) -> SACParams:
        return SACParams(policy=runner.training_state.policy_params, critic=runner.training_state.critic_params)

    def evaluate(self, params: SACParams, key: jax.Array) -> dict:
        """eval_episodes episodes of the deterministic policy (tanh(mean)) — success rate, violation
        rate, mean return and length — and as many of the sampled policy (keys "sampled_…"), scalars.

        Both matter: π_task is used deterministically, while π_adv acts (in TAS-RL's behaviour rollouts
        and the AAA perturbation) by sampling, and a high-entropy policy can differ a lot from its mean.
        """
        act = make_inference_fn(self.networks)
        deterministic_key, sampled_key = jax.random.split(key)
        n = self.config.eval_episodes
        result = {}
        for prefix, policy_fn, episode_key in (
            ("", lambda obs, _key: act(params, obs, None), deterministic_key),
            ("sampled_", lambda obs, action_key: act(params, obs, action_key), sampled_key),
        ):
            stats = run_episodes(self.env, policy_fn, episode_key, n, self.env_params, mesh=self.mesh)
            result[f"{prefix}success_rate"] = jnp.mean(stats.success.astype(jnp.float32))
            result[f"{prefix}violation_rate"] = jnp.mean(stats.violation.astype(jnp.float32))
            result[f"{prefix}return"] = jnp.mean(stats.episode_return)
            result[f"{prefix}length"] = jnp.mean(stats.length.astype(jnp.float32))
        return result


def _all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves))


def default_target_entropy(env: envs_mjx.Env) -> float:
    """−|A| for actions normalised to [−1, 1]^A, written for the env's scaled action box:
    −|A| + Σ log((high − low) / 2).

    log π of the scaled action is log π of the normalised one minus Σ log((high − low) / 2), so this
    is the usual SAC target whatever the bounds; a bare −|A| would exceed the entropy of the uniform
    distribution on a small box (the maze's [−0.1, 0.1]², entropy log 0.04 = −3.2) and α would grow
    without bound. For nav1/nav2 (bounds ±1) it is exactly −|A| = −2.
    """
    half = (np.asarray(env.action_high, np.float64) - np.asarray(env.action_low, np.float64)) / 2.0
    return float(-env.action_size + np.sum(np.log(half)))


def make_trainer(config: Config, section: str, env: envs_mjx.Env | None = None, env_params: Any = None) -> SACTrainer:
    """The SAC trainer of config section `section` ("task" or "adversary") on config.env (or `env`)."""
    sac_config = getattr(config, section)
    if not isinstance(sac_config, SACConfig):
        raise ValueError(f"config section {section!r} is not a SAC section")
    env = envs_mjx.make(config.env) if env is None else env
    networks = make_sac_networks(
        sac_config, env.observation_size, env.action_size, env.action_low, env.action_high,
        observation_scale=getattr(env, "observation_scale", None),
    )
    target_entropy = default_target_entropy(env) if sac_config.target_entropy is None else sac_config.target_entropy
    num_envs = config.envs_of(section)
    return SACTrainer(
        config=sac_config,
        num_envs=num_envs,
        env=env,
        env_params=env.default_params() if env_params is None else env_params,
        networks=networks,
        target_entropy=target_entropy,
        cache_key=(sac_config, num_envs, env, "default" if env_params is None else id(env_params)),
    )


def run_config_dict(config: Config, stage: str) -> dict:
    """What config.json holds: enough to rebuild the learner and its policy."""
    return {"learner": LEARNER, "stage": stage, "section": stage, "config": config_to_dict(config)}
