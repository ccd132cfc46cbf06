"""Configs: frozen dataclasses built from `configs/<env>.yaml` plus dotted overrides, validated once.

    config = load_config("nav1", overrides=["task.lr=1e-4", "num_envs=256"])
    config.task.lr            # 1e-4
    config_to_dict(config)    # plain dict (what is written as config.json)

A config is a tree of frozen dataclasses whose fields are plain Python values (ints, floats, strings,
tuples), so every field is static: it can close over a jitted function or be a static argument, and
nothing downstream can change it. The builder (`from_dict`) checks keys and types against the dataclass
fields and each dataclass checks its own values in `__post_init__`; every error is a `ConfigError`
that names the dotted key, the bad value and what is allowed.

Adding a learner section (`safety:`, `baselines:`, `eval:`) = write its frozen dataclass with a
`__post_init__` that calls the `_check_*` helpers below, and add a field of that type to `Config`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Iterable, Optional

import envs_mjx
from tasrl_jax.config_io import (
    ConfigError,
    _check_choice,
    _check_positive,
    _check_range,
    apply_overrides,
    config_to_dict,  # noqa: F401  (part of this module's API: config.json)
    from_dict,
    read_yaml,
)
from tasrl_jax.onpolicy.config import ONPOLICY_ALGORITHMS, OnPolicyConfig

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
ACTIVATIONS = ("relu", "tanh", "elu", "gelu", "swish")
# π_safe's action in evaluation (SafetyConfig.safe_action): Algorithm 2's sample, or its mean.
SAFE_ACTIONS = ("sample", "mean")
LOOKAHEAD_FROM = ("next_obs", "model")  # tasrl_jax.tasrl.losses.critic_target
DUAL_RULES = ("ascent", "log_adam")  # BaselinesConfig.dual_rule
SAC_OBJECTIVES = ("reward", "cost")


# --- sections -----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SACConfig:
    """One SAC learner (the task policy π_task or the adversary π_adv, Q_adv).

    objective: "reward" trains on reward_scale * (reward - cost_penalty * C); "cost" trains on C itself
        (the adversary: Q_adv then estimates the discounted probability of a violation, so neither
        scale nor penalty applies to it).
    num_envs: parallel envs of this stage (and of the baselines, which train with the task section);
        None = the run's num_envs (train.py --num-envs). The maze's π_task needs 64 envs of data per
        iteration, while its safety stage keeps 16 so that its forks stay CPU-sized.
    hidden_sizes / activation: the MLP of the policy and of each of the twin critics.
    normalize_observations: divide observations by the env's `observation_scale` (its typical extent
        per dimension, e.g. maze (0.3, 0.3)) before either network, so inputs are O(1). Off by default;
        networks of a config with it on must be built with the env's scale (make_sac_networks checks).
    critic_layer_norm: LayerNorm in every hidden layer of the twin critics (as in RLPD / REDQ-style
        critics): it keeps Q from extrapolating far beyond its targets at actions and states the
        buffer rarely holds (the maze's goal, one step from a wall whose crashes are valued -penalty).
    lr: Adam step size of policy and critics; alpha_lr: of the log temperature.
    candidates: policies of this stage trained per seed (one vmap over seeds x candidates); each seed's
        policy is the best of its candidates by its own objective (eval.json "selected_seeds": highest
        deterministic success for the task, violation rate for the adversary). SAC on a sparse cost
        collapses on some seeds (docs/results.md), so the adversary trains a few and keeps the best; the
        task's value also applies to the baselines (each is the task section's SAC), so π_task's row and
        theirs are selected alike.
    exploring_starts: share of training episodes (not evaluation ones) that start uniformly over the
        env's free space (envs_mjx.ExploringStarts) instead of its start distribution, so the critic
        also learns states the policy never reaches from the start — the shield evaluates Q_adv
        wherever π_task, π_safe or a perturbation take the agent.
    entropy_backup: keep the entropy bonus in the critic's target (standard SAC). False makes Q the
        expected discounted reward alone (the policy still maximises Q + α·entropy): the adversary's
        Q_adv is then the discounted violation probability, and the bonus no longer makes ending an
        episode (by a violation or by leaving the arena) worth more or less than it is.
    q_target_bounds: None, or (low, high): the critic's TD targets are clipped into this range. For
        the adversary without entropy backup Q_adv is a discounted probability, so [0, 1]: over-
        estimates above 1 fed back through the bootstrap otherwise (nav2: Q_adv 1.15-1.26 at the start,
        above its own pre-violation values 0.9-1.0; docs/results.md).
    initial_alpha: starting temperature α; target_entropy: None means −|A| for the action normalised
        to [−1, 1]^A (−|A| + Σ log((high − low)/2) for the env's own bounds; see sac.train).
    batch_size, discount (γ), tau (τ, Polyak rate of the target critics).
    buffer_capacity: transitions kept per seed (a ring buffer on the device).
    terminal_fraction: share of each batch drawn from a second ring buffer (terminal_capacity slots)
        that keeps only the transitions ending an episode by termination (violations, goal arrivals);
        0 = plain uniform replay. See SACTrainer.sample_batch for why.
    num_iterations: training iterations; each steps every env once (num_envs env steps) and then does
        updates_per_iteration gradient steps.
    warmup_iterations: iterations of uniform random actions that fill the buffer before learning
        (at least enough for one batch: max(warmup_iterations, ceil(batch_size / num_envs))).
    log_every: iterations per jitted chunk (one progress line, one metrics row per seed).
    checkpoint_every / eval_every: in iterations, multiples of log_every; 0 = only at the end.
    eval_episodes: episodes of the deterministic policy per evaluation (per seed).
    """

    objective: str = "reward"
    num_envs: Optional[int] = None
    hidden_sizes: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    normalize_observations: bool = False
    critic_layer_norm: bool = False
    lr: float = 1e-4
    alpha_lr: float = 3e-4
    initial_alpha: float = 1.0
    entropy_backup: bool = True
    candidates: int = 1
    exploring_starts: float = 0.0
    target_entropy: Optional[float] = None
    batch_size: int = 64
    discount: float = 0.99
    tau: float = 0.005
    reward_scale: float = 1.0
    cost_penalty: float = 0.0
    buffer_capacity: int = 1_000_000
    q_target_bounds: Optional[tuple[float, float]] = None
    terminal_fraction: float = 0.0
    terminal_capacity: int = 10_000
    num_iterations: int = 1000
    updates_per_iteration: int = 1
    warmup_iterations: int = 10
    log_every: int = 50
    checkpoint_every: int = 0
    eval_every: int = 0
    eval_episodes: int = 100

    def __post_init__(self):
        _check_choice("objective", self.objective, SAC_OBJECTIVES)
        if len(self.hidden_sizes) == 0:
            raise ConfigError("hidden_sizes", "needs at least one layer, got []")
        for size in self.hidden_sizes:
            _check_positive("hidden_sizes", size)
        _check_choice("activation", self.activation, ACTIVATIONS)
        _check_positive("lr", self.lr)
        _check_positive("alpha_lr", self.alpha_lr)
        _check_positive("initial_alpha", self.initial_alpha)
        _check_positive("candidates", self.candidates)
        if self.num_envs is not None:
            _check_positive("num_envs", self.num_envs)
        _check_range("exploring_starts", self.exploring_starts, 0.0, 1.0)
        _check_positive("batch_size", self.batch_size)
        _check_range("discount", self.discount, 0.0, 1.0, high_open=True)
        _check_range("tau", self.tau, 0.0, 1.0, low_open=True)
        _check_positive("reward_scale", self.reward_scale)
        _check_positive("cost_penalty", self.cost_penalty, allow_zero=True)
        if self.objective == "cost" and (self.reward_scale != 1.0 or self.cost_penalty != 0.0):
            raise ConfigError(
                "objective",
                "'cost' trains on C alone (Q_adv must stay a discounted violation probability); "
                f"reward_scale must be 1 and cost_penalty 0, got {self.reward_scale} and {self.cost_penalty}",
            )
        _check_positive("buffer_capacity", self.buffer_capacity)
        if self.buffer_capacity < self.batch_size:
            raise ConfigError(
                "buffer_capacity",
                f"must be >= batch_size ({self.batch_size}), got {self.buffer_capacity}",
            )
        if self.q_target_bounds is not None:
            bounds = tuple(self.q_target_bounds)
            if len(bounds) != 2 or not all(math.isfinite(b) for b in bounds) or not bounds[0] < bounds[1]:
                raise ConfigError(
                    "q_target_bounds", f"must be [low, high] with low < high, got {self.q_target_bounds!r}"
                )
        _check_range("terminal_fraction", self.terminal_fraction, 0.0, 1.0, high_open=True)
        _check_positive("terminal_capacity", self.terminal_capacity)
        _check_positive("num_iterations", self.num_iterations)
        _check_positive("updates_per_iteration", self.updates_per_iteration, allow_zero=True)
        _check_positive("warmup_iterations", self.warmup_iterations, allow_zero=True)
        _check_positive("log_every", self.log_every)
        for name in ("checkpoint_every", "eval_every"):
            every = getattr(self, name)
            _check_positive(name, every, allow_zero=True)
            if every % self.log_every:
                raise ConfigError(name, f"must be a multiple of log_every ({self.log_every}), got {every}")
        _check_positive("eval_episodes", self.eval_episodes)


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """TAS-RL's safety learner (Algorithm 1): π_safe, Q_est and the VAE (the paper's App. A and Table 3).

    hidden_sizes / activation: π_safe and each Q_est head (Table 3); initial_log_std: π_safe's
        state-independent log-std at the start (log 0.1).
    lr: π_safe's Adam step (Table 3's learning rate); critic_lr: Q_est's; vae_lr: the VAE's.
    vae_hidden_sizes: encoder and decoder MLPs; vae_beta_kl: β_KL (0 = the public code's deterministic
        auto-encoder).
    beta (β): probability that a behaviour action comes from π_task; eta (η): else from π_adv with this
        probability, else uniform.
    lookahead: m, the VAE look-ahead steps in the Q_est target; lookahead_from: where they start,
        "next_obs" (Algorithm 1, the public code: the stored s') or "model" (VAE(s, a) for the sampled a, so the target
        follows that action beyond one step); fork_every: fork the behaviour envs at
        every k-th step (1 = every step, as the paper); safety_horizon: the steps π_safe plays from
        each fork (None = to the episode's end, as Algorithm 1 on episodes that end at a violation;
        a bound for long episodes that do not, as Safety Gym's 1 000 steps).
    batch_size / updates_per_iteration: each update step draws one batch for the VAE, Q_est and π_safe.
    buffer_capacity: D_safe's size (the newest transitions are kept).
    num_iterations: behaviour episodes of `num_envs` envs; log_every: iterations per jitted chunk.
    checkpoint_every / eval_every: iterations, multiples of log_every (0 = only at the end).
    eval_episodes: episodes per evaluation; eval_threshold: T_shield used for the evaluation that
        keeps the best model (a run folder's threshold.json, if it exists, wins).
    safe_action: π_safe's action wherever it is evaluated (training evaluation, threshold sweep,
        summary, eval.py): "sample" (Algorithm 2's a ~ π_safe(s)) or "mean" (its mean action, as
        π_task is evaluated). Training always samples.
    clip_samples: clip π_safe's samples into the env's action box before anything reads them (the
        safety rollouts, Q_est's regression input and target, π_safe's loss), so Q_est and Q_adv are
        read at the action the env executes (it clips) instead of extrapolated outside the box.
        False reproduces the public code's unclipped Gaussian.
    critic_uniform_actions: the share of Q_est's regression actions drawn uniformly from the action box
        instead of from π_safe (0 = Algorithm 1: all from π_safe), so Q_est learns how the risk depends
        on the action, which π_safe's loss follows (tasrl_jax.tasrl.losses.critic_target).
    log_prob_weight: the weight of π_safe's −log π_safe(a | s) term (1 = the public code's objective,
        which narrows π_safe at every step; 0 leaves its width to the risk term; tasrl_jax.tasrl.losses).
    policy_warmup_iterations: iterations whose updates fit the VAE and Q_est but leave π_safe as it is
        (0 = Algorithm 1: π_safe learns from the first update), so π_safe's first step follows a fitted
        model; 3 did not stop nav1's early falls (docs/safety_stability.md, last section).
    """

    hidden_sizes: tuple[int, ...] = (512, 512)
    activation: str = "relu"
    initial_log_std: float = -2.302585092994046
    lr: float = 3e-4
    critic_lr: float = 3e-4
    vae_lr: float = 1e-3
    vae_hidden_sizes: tuple[int, ...] = (256, 256)
    vae_beta_kl: float = 0.0
    beta: float = 0.7
    eta: float = 0.5
    lookahead: int = 2
    lookahead_from: str = "next_obs"
    fork_every: int = 1
    safety_horizon: int | None = None
    batch_size: int = 256
    updates_per_iteration: int = 64
    buffer_capacity: int = 1_000_000
    num_iterations: int = 20
    log_every: int = 1
    checkpoint_every: int = 0
    eval_every: int = 1
    eval_episodes: int = 100
    eval_threshold: float = 0.8
    safe_action: str = "sample"
    clip_samples: bool = False
    critic_uniform_actions: float = 0.0
    log_prob_weight: float = 1.0
    policy_warmup_iterations: int = 0

    def __post_init__(self):
        for name in ("hidden_sizes", "vae_hidden_sizes"):
            sizes = getattr(self, name)
            if len(sizes) == 0:
                raise ConfigError(name, "needs at least one layer, got []")
            for size in sizes:
                _check_positive(name, size)
        _check_choice("activation", self.activation, ACTIVATIONS)
        for name in ("lr", "critic_lr", "vae_lr", "batch_size", "buffer_capacity", "num_iterations",
                     "log_every", "eval_episodes", "fork_every", "updates_per_iteration"):
            _check_positive(name, getattr(self, name))
        if self.safety_horizon is not None:
            _check_positive("safety_horizon", self.safety_horizon)
        _check_positive("vae_beta_kl", self.vae_beta_kl, allow_zero=True)
        _check_choice("safe_action", self.safe_action, SAFE_ACTIONS)
        _check_positive("lookahead", self.lookahead, allow_zero=True)
        _check_choice("lookahead_from", self.lookahead_from, LOOKAHEAD_FROM)
        _check_range("beta", self.beta, 0.0, 1.0)
        _check_range("eta", self.eta, 0.0, 1.0)
        _check_range("critic_uniform_actions", self.critic_uniform_actions, 0.0, 1.0)
        _check_positive("log_prob_weight", self.log_prob_weight, allow_zero=True)
        _check_positive("policy_warmup_iterations", self.policy_warmup_iterations, allow_zero=True)
        if self.buffer_capacity < self.batch_size:
            raise ConfigError("buffer_capacity",
                              f"must be >= batch_size ({self.batch_size}), got {self.buffer_capacity}")
        for name in ("checkpoint_every", "eval_every"):
            every = getattr(self, name)
            _check_positive(name, every, allow_zero=True)
            if every % self.log_every:
                raise ConfigError(name, f"must be a multiple of log_every ({self.log_every}), got {every}")


@dataclasses.dataclass(frozen=True)
class ThresholdConfig:
    """What the pipeline's threshold tool and closing summary play (tasrl_jax.threshold, tasrl_jax.summary).

    episodes: the Q_adv collection (half behaviour mixture, half π_adv; the paper's 1 000).
    sweep_points: sensitivity thresholds, evenly over the Q_adv range seen (T_shield is added);
        sweep_episodes: episodes per threshold and AAA rate; summary_episodes: per summary row.
    """

    episodes: int = 1000
    sweep_points: int = 21
    sweep_episodes: int = 100
    summary_episodes: int = 100

    def __post_init__(self):
        if self.episodes < 2:
            raise ConfigError("episodes", f"must be >= 2 (half behaviour mixture, half π_adv), got {self.episodes}")
        for name in ("sweep_points", "sweep_episodes", "summary_episodes"):
            _check_positive(name, getattr(self, name))


BASELINE_ALGORITHMS = ("rp", "lr", "rspo", "rcpo", "sqrl", "rrl_mf")


@dataclasses.dataclass(frozen=True)
class OfflineConfig:
    """Recovery RL's offline safety phase (tasrl_jax.baselines.offline): before task training, every
    Q_risk method (LR, RSPO, RCPO, SQRL, RRL-MF; not RP) pre-trains Q_risk, and RRL-MF π_rec beside it,
    on constraint demonstrations of the env's generator. Defaults are Recovery RL's (arg_utils.py).

    enabled: run the phase (on, as in Recovery RL; off = Q_risk learns online only).
    num_transitions: demonstrations kept, the first in the order generated (--num_unsafe_transitions).
    pretrain_steps: Q_risk steps on them (--critic_safe_pretraining_steps); batch_size: per step
        (--batch_size; Recovery RL takes min(batch_size, demonstrations)).
    violation_fraction: share of each batch drawn among the violating demonstrations (--pos_fraction;
        0 = uniform, Recovery RL's default).
    """

    enabled: bool = True
    num_transitions: int = 10_000
    pretrain_steps: int = 10_000
    batch_size: int = 256
    violation_fraction: float = 0.0

    def __post_init__(self):
        for name in ("num_transitions", "pretrain_steps", "batch_size"):
            _check_positive(name, getattr(self, name))
        _check_range("violation_fraction", self.violation_fraction, 0.0, 1.0, high_open=True)


@dataclasses.dataclass(frozen=True)
class BaselinesConfig:
    """The safe-RL baselines (the paper's App. E, tasrl_jax.baselines). Each is the `task` section's SAC (networks,
    optimiser, budget, reward_scale and cost_penalty) plus its own rule; defaults are Table 4's nav1 row.

    risk_hidden_sizes / risk_activation: each of Q_risk's twin MLPs (Table 4: 2 × 256; the sigmoid
        output is fixed); risk_lr: its Adam step; risk_tau: Polyak rate of its target network.
    risk_discount: γ_risk in the target C + (1 − C)·γ_risk·Q̄_risk(s', a'); risk_threshold: ε_risk.
    rp_penalty: RP's λ in reward − λ·C (env reward units, added to task.cost_penalty).
    lr_multiplier / rcpo_multiplier / sqrl_multiplier: the initial ν of LR, λ of RCPO, ν of SQRL (Table
        4), then dual ascent ν ← max(0, ν + multiplier_lr · (E[Q_risk(s, a ~ π)] − ε_risk)) per step.
    rspo_multiplier: λ_0 of RSPO's schedule λ_t = λ_0 · max(0, 1 − t / T), T = all gradient steps.
    Multipliers are in env reward units: the losses apply task.reward_scale to them as to the reward.
    multiplier_lr: the dual-ascent step (not in Table 4).
    dual_rule: how ν / λ of LR, RCPO and SQRL move: "ascent", the projected step above; or "log_adam",
        Recovery RL's: Adam at log_multiplier_lr on log ν with the loss log ν · (ε_risk − E[Q_risk]), RCPO's
        expectation over the replayed actions (recovery_rl/sac.py), so ν moves by about a factor
        exp(log_multiplier_lr) per step.
    sqrl_samples: N actions drawn from π per state for SQRL's rejection sampling.
    recovery_hidden_sizes / recovery_lr: RRL-MF's recovery policy π_rec (it minimises Q_risk).
    offline: Recovery RL's offline safety phase of every Q_risk method (OfflineConfig).
    """

    risk_hidden_sizes: tuple[int, ...] = (256, 256)
    risk_activation: str = "relu"
    risk_lr: float = 3e-4
    risk_tau: float = 0.005
    risk_discount: float = 0.8
    risk_threshold: float = 0.3
    rp_penalty: float = 1000.0
    lr_multiplier: float = 5000.0
    rspo_multiplier: float = 1000.0
    rcpo_multiplier: float = 1000.0
    sqrl_multiplier: float = 5000.0
    multiplier_lr: float = 1.0
    dual_rule: str = "ascent"  # stays: a run saved before the key existed trained with it (config_differences)
    log_multiplier_lr: float = 3e-5
    sqrl_samples: int = 100
    recovery_hidden_sizes: tuple[int, ...] = (256, 256)
    recovery_lr: float = 3e-4
    offline: OfflineConfig = OfflineConfig()

    def __post_init__(self):
        for name in ("risk_hidden_sizes", "recovery_hidden_sizes"):
            sizes = getattr(self, name)
            if len(sizes) == 0:
                raise ConfigError(name, "needs at least one layer, got []")
            for size in sizes:
                _check_positive(name, size)
        _check_choice("risk_activation", self.risk_activation, ACTIVATIONS)
        for name in ("risk_lr", "recovery_lr", "multiplier_lr", "log_multiplier_lr", "sqrl_samples"):
            _check_positive(name, getattr(self, name))
        _check_choice("dual_rule", self.dual_rule, DUAL_RULES)
        _check_range("risk_tau", self.risk_tau, 0.0, 1.0, low_open=True)
        _check_range("risk_discount", self.risk_discount, 0.0, 1.0, high_open=True)
        _check_range("risk_threshold", self.risk_threshold, 0.0, 1.0)
        for name in ("rp_penalty", "lr_multiplier", "rspo_multiplier", "rcpo_multiplier", "sqrl_multiplier"):
            _check_positive(name, getattr(self, name), allow_zero=True)
        if self.dual_rule == "log_adam":  # log ν of 0 is −∞: the rule cannot start there
            for name in ("lr_multiplier", "rcpo_multiplier", "sqrl_multiplier"):
                _check_positive(name, getattr(self, name))


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything one env's runs need: shared keys plus one section per learner.

    env: the envs_mjx name; num_envs: parallel envs per seed; seed: the root RNG seed; num_seeds: seeds
    trained at once as a vmap in every stage, seed i being the run of root seed + i alone
    (tasrl_jax.driver.seed_roots).
    """

    env: str = "nav1"
    num_envs: int = 256
    seed: int = 0
    num_seeds: int = 1
    task: SACConfig = SACConfig(objective="reward")
    adversary: SACConfig = SACConfig(objective="cost", hidden_sizes=(512, 512), lr=3e-4)
    safety: SafetyConfig = SafetyConfig()
    threshold: ThresholdConfig = ThresholdConfig()
    baselines: BaselinesConfig = BaselinesConfig()
    # The on-policy learners (train.py --algo trpo|cpo|ppo_lag); CPO with the TAS-RL code's trust region.
    trpo: OnPolicyConfig = OnPolicyConfig(algo="trpo")
    cpo: OnPolicyConfig = OnPolicyConfig(algo="cpo", max_kl=0.001, damping=0.01)
    ppo_lag: OnPolicyConfig = OnPolicyConfig(algo="ppo_lag")

    def __post_init__(self):
        _check_choice("env", self.env, envs_mjx.env_names())
        _check_positive("num_envs", self.num_envs)
        _check_positive("seed", self.seed, allow_zero=True)
        _check_positive("num_seeds", self.num_seeds)
        for name in ONPOLICY_ALGORITHMS:
            if getattr(self, name).algo != name:
                raise ConfigError(f"{name}.algo", f"the {name} section trains {name}, got {getattr(self, name).algo!r}")
        for name in ("task", "adversary"):
            section = getattr(self, name)
            envs = self.envs_of(name)
            if section.buffer_capacity < envs:
                raise ConfigError(
                    f"{name}.buffer_capacity",
                    f"must be >= num_envs ({envs}): one iteration writes num_envs transitions, "
                    f"got {section.buffer_capacity}",
                )


    def envs_of(self, section: str) -> int:
        """Parallel envs of SAC section `section` ("task", "adversary"): its own num_envs, else the run's."""
        own = getattr(self, section).num_envs
        return self.num_envs if own is None else own


def load_config(
    env: str | None = None,
    overrides: Iterable[str] = (),
    path: str | Path | None = None,
    defaults: bool = False,
) -> Config:
    """The Config of `env` from `configs/<env>.yaml` (or `path`) with dotted `overrides` applied.

    The file's `env` key, if present, must agree with `env`; with `path` and no `env`, the file names
    the env. defaults: start from the built-in defaults (Config's) instead of a file, for an env
    registered with envs_mjx.register that has no config file.
    """
    if defaults:
        data = {"env": env}
    else:
        if path is None:
            if env is None:
                raise ConfigError("env", "give an env name or a config path")
            path = CONFIG_DIR / f"{env}.yaml"
            if not path.is_file():
                raise ConfigError("env", f"no config file {path}; envs with configs: "
                                         f"{', '.join(p.stem for p in sorted(CONFIG_DIR.glob('*.yaml')))}")
        data = read_yaml(path)
        if env is not None:
            if data.get("env", env) != env:
                raise ConfigError("env", f"{path} is for env {data['env']!r}, not {env!r}")
            data["env"] = env
        elif "env" not in data:
            raise ConfigError("env", f"{path} has no env key; give --env or add `env: <name>` to it")
    data = apply_overrides(data, overrides)
    return from_dict(Config, data)


def config_from_json_dict(data: dict) -> Config:
    """Rebuild a Config from `config_to_dict` output (e.g. a run folder's config.json)."""
    return from_dict(Config, data)
