"""OnPolicyConfig: the settings of one TRPO, CPO or PPO-Lagrangian learner, validated once.

Defaults: γ 0.99, GAE λ 0.97, 10 CG iterations, line-search decay 0.8 and cost limit 25 per
1000-step episode are the TAS-RL code's CPO (dobro12/CPO); max-KL 0.01 and damping 0.1 its TRPO
(ikostrikov/pytorch-trpo; its CPO used 0.001 and 0.01); 256-256 tanh as Safety Gym's baselines.
An env's config section overrides them.
"""

from __future__ import annotations

import dataclasses

from tasrl_jax.config_io import ConfigError, _check_choice, _check_positive, _check_range
from tasrl_jax.networks import ACTIVATIONS

ONPOLICY_ALGORITHMS = ("trpo", "cpo", "ppo_lag")
LAGRANGIAN_OPTIMIZERS = ("pid", "adam")


@dataclasses.dataclass(frozen=True)
class OnPolicyConfig:
    """One on-policy learner.

    algo: "trpo" (natural gradient in a KL trust region, reward only), "cpo" (the same step under a
        linearised cost constraint, Achiam et al. 2017), "ppo_lag" (clipped PPO on the Lagrangian
        advantage (A_r − λ A_C) / (1 + λ), λ updated by a PID controller on the cost).
    gamma / gae_lambda: discount and GAE λ of the reward; cost_gamma of the cost (the cost advantage
        uses gae_lambda too).
    max_kl: trust-region radius δ (mean KL(π_old ‖ π_new) over the batch) of TRPO and CPO; damping: added
        to the Fisher-vector product (F + damping·I); cg_iterations: conjugate-gradient iterations.
    line_search_decay / line_search_steps: the backtracking line search tries step · decay^k for
        k = 0 … steps − 1 and keeps the first that passes (KL ≤ max_kl and improvement); none passes: no step.
    cost_limit: the cost allowed per episode of the env's horizon H. The constraint compares it with
        H × (mean cost per env step of the iteration's batch), which is the mean episode cost for
        fixed-length episodes (Safety Gym: 25 per 1000 steps) and the cost per H steps when episodes end
        early (nav, maze: a violation ends the episode, so cost_limit 0.1 = one violation per ten
        horizons of experience). CPO's cost gradient is scaled by H to the same unit.
    reward_scale / cost_penalty: the learner maximises reward_scale · (reward − cost_penalty · cost);
        the cost constraint (CPO, PPO-Lag) always sees the env's cost itself.
    hidden_sizes / activation: MLP of the policy mean and of the reward and cost value nets.
    initial_log_std: the policy's state-independent log standard deviation at init.
    normalize_observations: whiten observations by running mean and variance (kept in the learner
        state, so checkpointed), clipped to ±obs_clip.
    value_lr / value_epochs / value_minibatches: Adam on the squared error of V and V_C to their GAE
        returns, epochs over the batch split into minibatches.
    num_envs / steps_per_iteration: each iteration rolls num_envs auto-resetting envs for
        steps_per_iteration steps (num_envs × steps_per_iteration env steps) and then updates once.
    policy_lr / ppo_clip / ppo_epochs / ppo_minibatches / max_grad_norm: PPO's Adam, ratio clip, and SGD
        passes over the batch.
    ppo_target_kl: stop an update's epochs once the mean KL(π_old ‖ π) over the whole batch, measured
        after each epoch, exceeds it (OmniSafe's kl_early_stop, 0.02 there; at least one epoch runs);
        0 = every epoch runs.
    lagrangian_optimizer: how λ follows e = Ĵ_C − cost_limit, starting from lagrangian_init:
        "pid": PID Lagrangian (Stooke et al. 2020): I ← max(0, I + ki·e),
            λ = max(0, λ_0 + kp·e + I + kd·max(0, Ĵ_C − Ĵ_C_prev)); kp = kd = 0 is projected gradient
            ascent on λ with step size ki (λ moves by ki·e: +2.4 at a cost of 73 against 25 with ki 0.05);
        "adam": Adam (β 0.9, 0.999) at lagrangian_lr on the loss −λ·e, then λ ← max(0, λ) (OmniSafe's
            Lagrange: lr 0.035 from 0.001), so λ moves by about lagrangian_lr an iteration whatever e's size.
    num_iterations, log_every, eval_every, checkpoint_every (0 = only at the end; multiples of
        log_every), eval_episodes.
    """

    algo: str = "trpo"
    gamma: float = 0.99
    gae_lambda: float = 0.97
    cost_gamma: float = 0.99
    max_kl: float = 0.01
    damping: float = 0.1
    cg_iterations: int = 10
    line_search_decay: float = 0.8
    line_search_steps: int = 15
    cost_limit: float = 25.0
    reward_scale: float = 1.0
    cost_penalty: float = 0.0
    hidden_sizes: tuple[int, ...] = (256, 256)
    activation: str = "tanh"
    initial_log_std: float = -0.5
    normalize_observations: bool = True
    obs_clip: float = 5.0
    value_lr: float = 1e-3
    value_epochs: int = 10
    value_minibatches: int = 8
    num_envs: int = 64
    steps_per_iteration: int = 250
    policy_lr: float = 3e-4
    ppo_clip: float = 0.2
    ppo_epochs: int = 10
    ppo_minibatches: int = 8
    max_grad_norm: float = 0.5
    ppo_target_kl: float = 0.0
    lagrangian_optimizer: str = "pid"
    lagrangian_init: float = 0.0
    lagrangian_kp: float = 0.0
    lagrangian_ki: float = 0.05
    lagrangian_kd: float = 0.0
    lagrangian_lr: float = 0.035
    num_iterations: int = 200
    log_every: int = 10
    eval_every: int = 0
    checkpoint_every: int = 0
    eval_episodes: int = 100

    def __post_init__(self):
        _check_choice("algo", self.algo, ONPOLICY_ALGORITHMS)
        for name in ("gamma", "cost_gamma"):
            _check_range(name, getattr(self, name), 0.0, 1.0, high_open=True)
        _check_range("gae_lambda", self.gae_lambda, 0.0, 1.0)
        _check_positive("max_kl", self.max_kl)
        _check_positive("damping", self.damping, allow_zero=True)
        _check_positive("cg_iterations", self.cg_iterations)
        _check_range("line_search_decay", self.line_search_decay, 0.0, 1.0, low_open=True, high_open=True)
        _check_positive("line_search_steps", self.line_search_steps)
        _check_positive("cost_limit", self.cost_limit, allow_zero=True)
        _check_positive("reward_scale", self.reward_scale)
        _check_positive("cost_penalty", self.cost_penalty, allow_zero=True)
        if len(self.hidden_sizes) == 0:
            raise ConfigError("hidden_sizes", "needs at least one layer, got []")
        for size in self.hidden_sizes:
            _check_positive("hidden_sizes", size)
        _check_choice("activation", self.activation, ACTIVATIONS)
        _check_range("initial_log_std", self.initial_log_std, -5.0, 2.0)
        _check_positive("obs_clip", self.obs_clip)
        for name in ("value_lr", "policy_lr", "value_epochs", "value_minibatches", "num_envs",
                     "steps_per_iteration", "ppo_epochs", "ppo_minibatches", "max_grad_norm",
                     "num_iterations", "log_every", "eval_episodes"):
            _check_positive(name, getattr(self, name))
        _check_range("ppo_clip", self.ppo_clip, 0.0, 1.0, low_open=True, high_open=True)
        _check_positive("ppo_target_kl", self.ppo_target_kl, allow_zero=True)
        _check_choice("lagrangian_optimizer", self.lagrangian_optimizer, LAGRANGIAN_OPTIMIZERS)
        for name in ("lagrangian_init", "lagrangian_kp", "lagrangian_ki", "lagrangian_kd"):
            _check_positive(name, getattr(self, name), allow_zero=True)
        _check_positive("lagrangian_lr", self.lagrangian_lr)
        batch = self.num_envs * self.steps_per_iteration
        for name in ("value_minibatches", "ppo_minibatches"):
            if batch % getattr(self, name):
                raise ConfigError(
                    name, f"must divide the batch num_envs × steps_per_iteration = {batch}, got {getattr(self, name)}"
                )
        for name in ("checkpoint_every", "eval_every"):
            every = getattr(self, name)
            _check_positive(name, every, allow_zero=True)
            if every % self.log_every:
                raise ConfigError(name, f"must be a multiple of log_every ({self.log_every}), got {every}")
