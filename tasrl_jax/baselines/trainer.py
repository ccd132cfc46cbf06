"""The baselines as one SACTrainer subclass (pure; no I/O): task SAC plus each method's rule, through SAC's hooks.

    trainer = make_baseline_trainer(config, "lr")        # rp | lr | rspo | rcpo | sqrl | rrl_mf
    runner, metrics = trainer.train(key)                  # pure, like SACTrainer.train
    result = run_baseline(config, "lr", "runs/nav1/lr")   # tasrl_jax.baselines.train: SAC's stage driver

What each method changes in task SAC (the `task` config section; `baselines` holds Table 4's values):

| algo   | reward the critic fits | actor loss term             | acting (training and evaluation)      |
|--------|------------------------|-----------------------------|---------------------------------------|
| rp     | r − λ·C                | –                           | π                                     |
| lr     | r                      | ν·(Q_risk(s, a) − ε_risk)   | π                                     |
| rspo   | r                      | λ_t·(Q_risk(s, a) − ε_risk) | π                                     |
| rcpo   | r − λ·Q_risk(s, a)     | –                           | π                                     |
| sqrl   | r                      | ν·(Q_risk(s, a) − ε_risk)   | N samples of π, first with Q_risk ≤ ε |
| rrl_mf | r                      | –                           | π, or π_rec where Q_risk(s, a) > ε    |

ν (LR, SQRL) and λ (RCPO) follow dual ascent; RSPO's λ_t decays linearly to 0. Every method but RP
learns Q_risk (twin sigmoid heads, own target network) on every SAC batch, with a' ~ π(s') (RRL-MF:
the switched action), after Recovery RL's offline phase (tasrl_jax.baselines.offline: pre-trained on
the env's constraint demonstrations, RRL-MF's π_rec beside it), which stay in Q_risk's batches at their
share of all transitions; RRL-MF trains π_rec to minimise Q_risk. `r` is always task SAC's own learner
reward (reward_scale · (reward − cost_penalty · C)), so "SAC" in the tables is exactly the task stage,
and multipliers are scaled by reward_scale like the reward.

Hooks used (tasrl_jax.sac.trainer.SACTrainer): batch_reward (RP, RCPO), actor_penalty (LR, RSPO, SQRL),
after_update (Q_risk, π_rec, multipliers), behaviour_action (SQRL, RRL-MF), init (the offline phase),
fresh_lines (its log line), params / evaluate (each algorithm's own action rule), run_info /
resume_sections (config.json).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

import envs_mjx
from tasrl_jax import distributed
from tasrl_jax.baselines import losses, offline
from tasrl_jax.baselines.networks import (
    BaselineNetworks,
    make_baseline_networks,
    recovery_switch,
    rejection_sample,
)
from tasrl_jax.config import BASELINE_ALGORITHMS, BaselinesConfig, Config, ConfigError, config_to_dict
from tasrl_jax.evaluate import run_episodes
from tasrl_jax.sac.losses import polyak_update
from tasrl_jax.sac.state import FINITE_KEYS, LOSS_KEYS, Runner, TrainingState
from tasrl_jax.sac.trainer import SACTrainer, make_trainer

LEARNER = "baseline"
USES_RISK = ("lr", "rspo", "rcpo", "sqrl", "rrl_mf")  # RP needs no safety critic
DUAL_ASCENT = ("lr", "rcpo", "sqrl")
ACTOR_PENALTY = ("lr", "rspo", "sqrl")
OFFLINE_WINDOW = 100  # pre-training steps averaged for the offline phase's first / last loss


@struct.dataclass
class BaselineTrainingState(TrainingState):
    """SAC's learner state plus Q_risk (ψ, target ψ̄, Adam), π_rec (RRL-MF) and the multiplier (ν / λ)."""

    risk_params: Any
    target_risk_params: Any
    risk_opt_state: Any
    recovery_params: Any
    recovery_opt_state: Any
    multiplier: jax.Array
    offline_stats: Any = None
    demonstrations: Any = None  # the offline phase's (envs_mjx.Transition, rows = offline.num_transitions)
    multiplier_opt_state: Any = None  # Adam on log ν (dual_rule "log_adam" of LR, RCPO, SQRL)


@struct.dataclass
class BaselineParams:
    """What a trained baseline acts with: π, the task critics, Q_risk, π_rec and the final multiplier."""

    policy: Any
    critic: Any
    risk: Any
    recovery: Any
    multiplier: jax.Array


def initial_multiplier(algo: str, config: BaselinesConfig) -> float:
    return {"lr": config.lr_multiplier, "rspo": config.rspo_multiplier, "rcpo": config.rcpo_multiplier,
            "sqrl": config.sqrl_multiplier}.get(algo, 0.0)


def make_act_fns(algo: str, networks: BaselineNetworks, config: BaselinesConfig) -> tuple[Callable, Callable | None]:
    """(propose, correct) of a trained baseline, the tasrl_jax.agents interface:

    propose(params: BaselineParams, obs (B, O), key, deterministic=True) -> action (B, A): π's mode
        (SQRL: the mode if Q_risk ≤ ε_risk, else the first safe of N − 1 samples of π, else the least
        risky candidate; deterministic=False samples every candidate, as in training).
    correct (RRL-MF only, else None)(params, obs, action, key) -> (action, used): π_rec's action where
        Q_risk(s, action) > ε_risk.
    """
    sac, threshold = networks.sac, config.risk_threshold

    def propose(params: BaselineParams, obs, key, deterministic: bool = True):
        obs = jnp.asarray(obs, jnp.float32)
        if algo != "sqrl":
            if deterministic:
                return sac.mode(params.policy, obs)
            return sac.sample(params.policy, obs, key)[0]
        candidates = _candidates(sac, params.policy, obs, key, config.sqrl_samples, include_mode=deterministic)
        return rejection_sample(networks, params.risk, obs, candidates, threshold)[0]

    if algo != "rrl_mf":
        return propose, None

    def correct(params: BaselineParams, obs, action, key=None):
        obs = jnp.asarray(obs, jnp.float32)
        risk = networks.risk(params.risk, obs, action)
        return recovery_switch(risk, action, networks.recovery_action(params.recovery, obs), threshold)

    return propose, correct


def _candidates(sac, policy_params, obs, key, num: int, include_mode: bool) -> jax.Array:
    """(B, num, A) actions of π: `num` samples, the first replaced by the mode if include_mode."""
    samples = sac.sample_many(policy_params, obs, key, num)[0]
    if include_mode:
        samples = samples.at[..., 0, :].set(sac.mode(policy_params, obs))
    return samples


@dataclasses.dataclass(frozen=True, eq=False)
class BaselineTrainer(SACTrainer):
    """Task SAC plus one baseline's rule (see the module docstring). Static, like SACTrainer."""

    algo: str = "lr"
    baselines: BaselinesConfig = BaselinesConfig()
    baseline_networks: BaselineNetworks | None = None
    total_updates: int = 1

    loss_keys = LOSS_KEYS + ("risk_loss", "risk_mean", "multiplier", "recovery_loss")
    finite_keys = FINITE_KEYS + ("risk_params", "recovery_params", "multiplier")

    @property
    def risk_optimizer(self):
        return optax.adam(self.baselines.risk_lr)

    @property
    def recovery_optimizer(self):
        return optax.adam(self.baselines.recovery_lr)

    @property
    def log_adam_dual(self) -> bool:
        return self.algo in DUAL_ASCENT and self.baselines.dual_rule == "log_adam"

    @property
    def dual_optimizer(self):
        return optax.adam(self.baselines.log_multiplier_lr)

    # --- state ----------------------------------------------------------------------------------
    def init_training_state(self, key: jax.Array) -> BaselineTrainingState:
        # The SAC part from `key` as plain SAC would (same initial π and critics per seed); the
        # extra networks from a key folded off it.
        base = super().init_training_state(key)
        risk_params, recovery_params = self.baseline_networks.init(jax.random.fold_in(key, 1))
        multiplier = jnp.float32(initial_multiplier(self.algo, self.baselines))
        return BaselineTrainingState(
            **{field.name: getattr(base, field.name) for field in dataclasses.fields(base)},
            risk_params=risk_params,
            target_risk_params=risk_params,
            risk_opt_state=self.risk_optimizer.init(risk_params),
            recovery_params=recovery_params,
            recovery_opt_state=self.recovery_optimizer.init(recovery_params),
            multiplier=multiplier,
            multiplier_opt_state=self.dual_optimizer.init(jnp.log(multiplier)) if self.log_adam_dual else None,
            offline_stats=_no_offline_stats() if self.offline else None,
            demonstrations=jax.tree.map(lambda x: jnp.zeros((self.baselines.offline.num_transitions,) + x.shape,
                                                            x.dtype), self.dummy_transition())
            if self.offline else None,
        )

    @property
    def offline(self) -> bool:
        """Whether this method runs Recovery RL's offline phase: every Q_risk method, when enabled."""
        return self.algo in USES_RISK and self.baselines.offline.enabled

    def init(self, key: jax.Array) -> Runner:
        """SAC's init (warm-up included), then Recovery RL's offline phase (tasrl_jax.baselines.offline):
        the env's constraint demonstrations, and offline.pretrain_steps Q_risk steps on them (RRL-MF: and
        π_rec steps), with a' ~ π(s') of the fresh task policy as Recovery RL's pre-training. The driver
        calls init on a fresh run only, so a resumed run never repeats the phase."""
        runner = super().init(key)
        if not self.offline:
            return runner
        cfg = self.baselines.offline
        runner_key, demo_key, update_key = jax.random.split(runner.key, 3)
        demos = offline.demonstrations(self.env, self.env_params, demo_key, cfg.num_transitions)

        def pretrain(state: BaselineTrainingState, key):
            sample_key, action_key = jax.random.split(key)
            data = offline.sample_demonstrations(demos, sample_key, cfg.batch_size, cfg.violation_fraction)
            next_action = self.networks.sample(state.policy_params, data.next_obs, action_key)[0]
            state, risk_value, _ = self._risk_step(state, data, next_action)
            if self.algo == "rrl_mf":
                state, _ = self._recovery_step(state, data.obs)
            return state, risk_value

        state, losses_ = jax.lax.scan(pretrain, runner.training_state, jax.random.split(update_key, cfg.pretrain_steps))
        window = min(OFFLINE_WINDOW, cfg.pretrain_steps)
        state = state.replace(demonstrations=demos, offline_stats={
            "demonstrations": jnp.sum(demos.valid).astype(jnp.int32),
            "violations": jnp.sum(demos.valid & (demos.cost > 0)).astype(jnp.int32),
            "first_loss": jnp.mean(losses_[:window]),
            "last_loss": jnp.mean(losses_[-window:]),
        })
        return runner.replace(training_state=state, key=runner_key)

    def fresh_lines(self, runner: Runner) -> list[str]:
        """The offline phase's summary for the run's log (runner with a leading seed axis)."""
        if not self.offline:
            return []
        stats = {name: np.asarray(value).reshape(-1)
                 for name, value in distributed.fetch(runner.training_state.offline_stats).items()}
        count = lambda name: "/".join(f"{int(v):,}" for v in stats[name])
        loss = lambda name: "/".join(f"{float(v):.4f}" for v in stats[name])
        extra = " and π_rec" if self.algo == "rrl_mf" else ""
        cfg = self.baselines.offline
        return [f"offline phase: {count('demonstrations')} demonstrations ({count('violations')} violations), "
                f"{cfg.pretrain_steps:,} Q_risk{extra} steps of batch {cfg.batch_size}: Q_risk loss "
                f"{loss('first_loss')} -> {loss('last_loss')} (mean of the first and last "
                f"{min(OFFLINE_WINDOW, cfg.pretrain_steps)} steps)"]

    # --- SAC hooks --------------------------------------------------------------------------------
    def batch_reward(self, state: BaselineTrainingState, data: envs_mjx.Transition) -> jax.Array:
        reward = self.learner_reward(data.reward, data.cost)
        scale = self.config.reward_scale
        if self.algo == "rp":
            return reward - scale * self.baselines.rp_penalty * data.cost
        if self.algo == "rcpo":
            risk = self.baseline_networks.risk(state.risk_params, data.obs, data.action)
            return reward - scale * state.multiplier * risk
        return reward

    def actor_penalty(self, state: BaselineTrainingState) -> Callable | None:
        if self.algo not in ACTOR_PENALTY:
            return None
        weight = self.config.reward_scale * state.multiplier
        threshold = self.baselines.risk_threshold

        def penalty(obs, action):
            return weight * (self.baseline_networks.risk(state.risk_params, obs, action) - threshold)

        return penalty

    def after_update(self, old_state, state: BaselineTrainingState, data, key):
        zero = jnp.zeros((), jnp.float32)
        metrics = {"risk_loss": zero, "risk_mean": zero, "multiplier": state.multiplier, "recovery_loss": zero}
        if self.algo not in USES_RISK:
            return state, metrics
        next_key, policy_key = jax.random.split(jax.random.fold_in(key, 1))
        risk_data = self._risk_batch(state, data, jax.random.fold_in(key, 2))
        next_action = self._acting_action(state, risk_data.next_obs, next_key, target=True)
        state, risk_value, risk_mean = self._risk_step(state, risk_data, next_action)
        metrics.update(risk_loss=risk_value, risk_mean=risk_mean)

        if self.algo == "rrl_mf":
            state, metrics["recovery_loss"] = self._recovery_step(state, risk_data.obs)

        if self.algo in DUAL_ASCENT:
            # E[Q_risk] under π's actions; Recovery RL's rule reads RCPO's over the replayed actions
            replayed = self.log_adam_dual and self.algo == "rcpo"
            action = data.action if replayed else self.networks.sample(state.policy_params, data.obs, policy_key)[0]
            mean_risk = jnp.mean(self.baseline_networks.risk(state.risk_params, data.obs, action))
            threshold = self.baselines.risk_threshold
            if self.log_adam_dual:
                multiplier, opt_state = losses.log_adam_dual(state.multiplier, state.multiplier_opt_state, mean_risk,
                                                             threshold, self.dual_optimizer)
                state = state.replace(multiplier=multiplier, multiplier_opt_state=opt_state)
            else:
                state = state.replace(multiplier=losses.dual_ascent(state.multiplier, mean_risk, threshold,
                                                                    self.baselines.multiplier_lr))
        elif self.algo == "rspo":
            state = state.replace(
                multiplier=losses.rspo_multiplier(self.baselines.rspo_multiplier, state.gradient_steps,
                                                  self.total_updates)
            )
        metrics["multiplier"] = state.multiplier
        return state, metrics

    def behaviour_action(self, obs, key, training_state: BaselineTrainingState):
        if self.algo not in ("sqrl", "rrl_mf"):
            return super().behaviour_action(obs, key, training_state)
        return self._acting_action(training_state, obs, key, target=False)

    # --- pieces -----------------------------------------------------------------------------------
    def _acting_action(self, state: BaselineTrainingState, obs, key, target: bool):
        """The stochastic action the learner acts with at obs. For Q_risk's target (target=True) SQRL's
        filter is left out (N critic calls per batch row would dominate the update) and RRL-MF's switch
        uses the target critic."""
        sac = self.networks
        if self.algo == "sqrl" and not target:
            candidates = _candidates(sac, state.policy_params, obs, key, self.baselines.sqrl_samples,
                                     include_mode=False)
            return rejection_sample(self.baseline_networks, state.risk_params, obs, candidates,
                                    self.baselines.risk_threshold)[0]
        action = sac.sample(state.policy_params, obs, key)[0]
        if self.algo != "rrl_mf":
            return action
        risk_params = state.target_risk_params if target else state.risk_params
        risk = self.baseline_networks.risk(risk_params, obs, action)
        recovery = self.baseline_networks.recovery_action(state.recovery_params, obs)
        return recovery_switch(risk, action, recovery, self.baselines.risk_threshold)[0]

    def _risk_batch(self, state: BaselineTrainingState, data, key):
        """Q_risk's (and π_rec's) online batch: SAC's, each row replaced by a demonstration with the
        demonstrations' share of all transitions so far (SAC's replay holds num_envs per iteration, up to
        its capacity). Recovery RL keeps its demonstrations in Q_risk's one replay for the whole run
        (experiment.py: pretrain_critic_recovery pushes them, the online updates sample it uniformly)."""
        if not self.offline:
            return data
        demos, rows = state.demonstrations, data.obs.shape[0]
        count = jnp.sum(demos.valid).astype(jnp.float32)
        iterations = self.warmup_iterations + state.gradient_steps // max(1, self.config.updates_per_iteration)
        online = jnp.minimum(self.num_envs * iterations, self.config.buffer_capacity).astype(jnp.float32)
        pick_key, sample_key = jax.random.split(key)
        use = jax.random.bernoulli(pick_key, count / (count + online), (rows,))
        demo = offline.sample_demonstrations(demos, sample_key, rows)
        return jax.tree.map(lambda d, x: jnp.where(use.reshape((rows,) + (1,) * (x.ndim - 1)), d, x), demo, data)

    def _recovery_step(self, state: BaselineTrainingState, obs):
        """One Adam step of π_rec towards lower Q_risk at obs; (state, loss)."""
        value, grad = jax.value_and_grad(losses.recovery_loss)(
            state.recovery_params, state.risk_params, self.baseline_networks, obs
        )
        updates, recovery_opt_state = self.recovery_optimizer.update(grad, state.recovery_opt_state)
        return state.replace(
            recovery_params=optax.apply_updates(state.recovery_params, updates), recovery_opt_state=recovery_opt_state
        ), value

    def _risk_step(self, state: BaselineTrainingState, data, next_action):
        """One Adam step of Q_risk on (s, a, C, s', terminated) with a' given, then its Polyak target."""
        next_risk = self.baseline_networks.risk(state.target_risk_params, data.next_obs, next_action)
        target = losses.risk_target(data.cost, data.terminated, next_risk, self.baselines.risk_discount)
        (value, risk_mean), grad = jax.value_and_grad(losses.risk_loss, has_aux=True)(
            state.risk_params, self.baseline_networks, data.obs, data.action, target
        )
        updates, risk_opt_state = self.risk_optimizer.update(grad, state.risk_opt_state)
        risk_params = optax.apply_updates(state.risk_params, updates)
        state = state.replace(
            risk_params=risk_params,
            target_risk_params=polyak_update(state.target_risk_params, risk_params, self.baselines.risk_tau),
            risk_opt_state=risk_opt_state,
        )
        return state, value, risk_mean

    # --- inference, evaluation, run folder ------------------------------------------------------------
    def params(self, runner: Runner) -> BaselineParams:
        return params_of_state(runner.training_state)

    def evaluate(self, params: BaselineParams, key: jax.Array) -> dict:
        """As SACTrainer.evaluate, with the algorithm's own rule: "…" keys propose deterministically,
        "sampled_…" sample π; RRL-MF's switch acts in both."""
        propose, correct = make_act_fns(self.algo, self.baseline_networks, self.baselines)
        n = self.config.eval_episodes
        result = {}
        for prefix, deterministic, episode_key in zip(("", "sampled_"), (True, False), jax.random.split(key)):

            def policy_fn(obs, action_key, deterministic=deterministic):
                propose_key, correct_key = jax.random.split(action_key)
                action = propose(params, obs, propose_key, deterministic)
                return action if correct is None else correct(params, obs, action, correct_key)[0]

            stats = run_episodes(self.env, policy_fn, episode_key, n, self.env_params)
            result[f"{prefix}success_rate"] = jnp.mean(stats.success.astype(jnp.float32))
            result[f"{prefix}violation_rate"] = jnp.mean(stats.violation.astype(jnp.float32))
            result[f"{prefix}return"] = jnp.mean(stats.episode_return)
            result[f"{prefix}length"] = jnp.mean(stats.length.astype(jnp.float32))
        return result

    def run_info(self, config: Config, stage: str) -> dict:
        return {"learner": LEARNER, "stage": self.algo, "algo": self.algo, "section": "task",
                "config": config_to_dict(config)}

    def resume_sections(self, stage: str) -> tuple[str, ...]:
        return ("task", "baselines")


def _no_offline_stats() -> dict:
    """The offline phase's summary before it ran (the init fills it in; a pytree of fixed structure)."""
    zero = jnp.zeros((), jnp.int32)
    return {"demonstrations": zero, "violations": zero, "first_loss": jnp.float32(jnp.nan),
            "last_loss": jnp.float32(jnp.nan)}


def params_of_state(state: BaselineTrainingState) -> BaselineParams:
    return BaselineParams(
        policy=state.policy_params, critic=state.critic_params, risk=state.risk_params,
        recovery=state.recovery_params, multiplier=state.multiplier,
    )


def make_baseline_trainer(
    config: Config, algo: str, env: envs_mjx.Env | None = None, env_params: Any = None
) -> BaselineTrainer:
    """The trainer of baseline `algo` on config.env (or `env`): config.task's SAC plus config.baselines."""
    if algo not in BASELINE_ALGORITHMS:
        raise ValueError(f"unknown baseline {algo!r}; choose one of {', '.join(BASELINE_ALGORITHMS)}")
    base = make_trainer(config, "task", env=env, env_params=env_params)
    if algo in USES_RISK and config.baselines.offline.enabled and base.env.name not in offline.GENERATORS:
        raise ConfigError("baselines.offline.enabled", f"env {base.env.name!r} has no constraint-demonstration "
                          f"generator (envs with one: {', '.join(offline.GENERATORS)}); set it to false")
    fields = {field.name: getattr(base, field.name) for field in dataclasses.fields(SACTrainer)}
    fields["cache_key"] = (LEARNER, algo, config.baselines, base.cache_key)
    return BaselineTrainer(
        **fields,
        algo=algo,
        baselines=config.baselines,
        baseline_networks=make_baseline_networks(
            config.baselines, base.networks, getattr(base.env, "observation_scale", None)
        ),
        total_updates=config.task.num_iterations * config.task.updates_per_iteration,
    )
