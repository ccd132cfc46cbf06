"""Configs: YAML loading, dotted overrides, and validation errors that name the key and what is allowed."""

import dataclasses
import math

import pytest

import envs_mjx
from tasrl_jax.config import (
    CONFIG_DIR,
    Config,
    ConfigError,
    SACConfig,
    config_from_json_dict,
    config_to_dict,
    load_config,
)
from tasrl_jax.config_io import from_dict, parse_override


def test_every_shipped_env_has_a_config_file():
    assert all((CONFIG_DIR / f"{name}.yaml").exists() for name in envs_mjx.ENV_NAMES)


@pytest.mark.parametrize("env", ["maze", "nav1", "nav2"])
def test_every_env_config_loads_with_the_spec_defaults(env):
    config = load_config(env)
    assert config.env == env
    assert config.task.objective == "reward" and config.adversary.objective == "cost"
    # The public configs: task hidden maze 512, nav1 128, nav2 512 (changed to 128 in configs/nav2.yaml, a measured
    # choice explained there); adversary 512; γ 0.99 (the maze and nav2 adversaries' 0.5 and 0.65,
    # Table 4's γ_risk, are measured choices explained in their configs); τ 0.005 (the adversary's 0.05 with a plain,
    # entropy-free target is a measured choice explained in the configs: Q_adv is the shield's critic).
    assert config.task.hidden_sizes[0] == {"maze": 512, "nav1": 128, "nav2": 128}[env]
    assert config.adversary.hidden_sizes[0] == 512
    assert config.task.discount == 0.99
    assert config.adversary.discount == {"maze": 0.5, "nav1": 0.99, "nav2": 0.65}[env]
    assert config.task.tau == 0.005 and config.task.entropy_backup
    assert config.adversary.tau == 0.05 and not config.adversary.entropy_backup
    # nav2's violations are 20 steps away, the maze's Q_adv must tell actions apart a step from a wall:
    # terminal replay and [0, 1] targets (their configs say why).
    assert (config.adversary.terminal_fraction, config.adversary.q_target_bounds) == (
        (0.25, (0.0, 1.0)) if env in ("nav2", "maze") else (0.0, None)
    )

@pytest.mark.parametrize("env, beta, threshold", [("car_goal1", 0.65, 18.9), ("car_button1", 0.80, 4.2)])
def test_the_safety_gym_configs_hold_table_3_and_bounded_forks(env, beta, threshold):
    """Table 3's π_safe (256 x 3 ReLU, Adam 1e-4, β 0.65 / 0.80, η 0.5), the paper's T_shield until the
    threshold stage runs, forks bounded for 1 000-step episodes, and the TAS-RL code's TRPO and CPO."""
    config = load_config(env)
    safety = config.safety
    assert (safety.hidden_sizes, safety.activation, safety.lr) == ((256, 256, 256), "relu", 1e-4)
    assert (safety.beta, safety.eta, safety.eval_threshold) == (beta, 0.5, threshold)
    assert safety.safety_horizon is not None and safety.safety_horizon < envs_mjx.make(env).horizon
    assert (config.trpo.gamma, config.trpo.max_kl, config.trpo.damping) == (0.995, 0.01, 0.1)
    assert config.trpo.num_envs * config.trpo.steps_per_iteration == 15_000
    assert (config.cpo.max_kl, config.cpo.damping, config.cpo.cost_limit, config.cpo.hidden_sizes) == (
        0.001, 0.01, 25.0, (512, 512))


def test_a_section_num_envs_replaces_the_runs_for_that_stage_only():
    from tasrl_jax.sac.trainer import make_trainer

    config = load_config("maze")
    assert config.num_envs == 16 and config.task.num_envs == 64 and config.adversary.num_envs is None
    assert (config.envs_of("task"), config.envs_of("adversary")) == (64, 16)
    assert make_trainer(config, "task").num_envs == 64 and make_trainer(config, "adversary").num_envs == 16
    with pytest.raises(ConfigError, match="must be >= num_envs \\(64\\)"):
        load_config("maze", ["task.buffer_capacity=32", "task.batch_size=16"])


def test_dotted_overrides_parse_yaml_values_including_bare_exponents():
    config = load_config("nav1", ["task.lr=1e-4", "adversary.hidden_sizes=[64, 32]", "num_envs=64", "seed=7"])
    assert config.task.lr == 1e-4 and isinstance(config.task.lr, float)
    assert config.adversary.hidden_sizes == (64, 32)
    assert (config.num_envs, config.seed) == (64, 7)
    # Untouched keys of an overridden section keep that section's values from the file.
    assert config.adversary.objective == "cost" and config.adversary.lr == load_config("nav1").adversary.lr
    assert parse_override("task.tau=5e-3") == (["task", "tau"], 0.005)


def test_configs_are_frozen_and_hashable():
    config = load_config("nav1")
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.num_envs = 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.task.lr = 1.0
    assert hash(config) == hash(load_config("nav1"))


def test_round_trip_through_plain_data():
    config = load_config("nav2", ["task.batch_size=32"])
    assert config_from_json_dict(config_to_dict(config)) == config


@pytest.mark.parametrize(
    "override, key, message",
    [
        ("task.lrr=1e-3", "task.lrr", "unknown key; allowed keys of task: objective, num_envs, hidden_sizes"),
        ("task.num_envs=0", "task.num_envs", "must be > 0, got 0"),
        ("task.terminal_fraction=1.0", "task.terminal_fraction", "must lie in [0.0, 1.0)"),
        ("adversary.q_target_bounds=[1.0, 0.0]", "adversary.q_target_bounds", "low < high"),
        ("bogus=1", "bogus", "unknown key; allowed keys: env, num_envs"),
        ("task.lr=fast", "task.lr", "must be a number, got 'fast'"),
        ("task.lr=.nan", "task.lr", "must be a finite number, got nan"),
        ("task.tau=.inf", "task.tau", "must be a finite number"),
        ("task.lr=-1e-4", "task.lr", "must be > 0, got -0.0001"),
        ("task.batch_size=64.5", "task.batch_size", "must be an integer, got 64.5"),
        ("task.batch_size=true", "task.batch_size", "must be an integer, got True"),
        ("task.hidden_sizes=128", "task.hidden_sizes", "must be a list of int"),
        ("task.hidden_sizes=[]", "task.hidden_sizes", "needs at least one layer"),
        ("task.activation=sigmoid", "task.activation", "must be one of 'relu', 'tanh'"),
        ("task.objective=bonus", "task.objective", "must be one of 'reward', 'cost'"),
        ("task.discount=1.0", "task.discount", "must lie in [0.0, 1.0)"),
        ("task.tau=0", "task.tau", "must lie in (0.0, 1.0]"),
        ("task.buffer_capacity=32", "task.buffer_capacity", "must be >= batch_size (256), got 32"),
        ("num_envs=0", "num_envs", "must be > 0, got 0"),
        ("env=cartpole", "env", "must be one of 'nav1', 'nav2', 'maze'"),
        ("task.eval_every=150", "task.eval_every", "must be a multiple of log_every (100)"),
        ("adversary.reward_scale=2.0", "adversary.objective", "'cost' trains on C alone"),
        ("task=3", "task", "must be a mapping of SACConfig fields"),
        ("safety.safe_action=median", "safety.safe_action", "must be one of 'sample', 'mean', got 'median'"),
    ],
)
def test_bad_values_raise_config_errors_naming_the_key(override, key, message):
    with pytest.raises(ConfigError) as info:
        load_config("nav1", [override])
    assert info.value.key == key
    assert message in str(info.value)
    assert repr(key) in str(info.value)


def test_malformed_overrides_and_missing_files():
    with pytest.raises(ConfigError, match="key=value"):
        load_config("nav1", ["task.lr"])
    with pytest.raises(ConfigError, match="empty key part"):
        load_config("nav1", ["task..lr=1"])
    with pytest.raises(ConfigError, match="is a value, not a section"):
        load_config("nav1", ["num_envs.x=1"])
    with pytest.raises(FileNotFoundError, match="no config file"):
        load_config("nav1", path="/nonexistent/nav1.yaml")


def test_yaml_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("task: [unclosed\n")
    with pytest.raises(ConfigError, match=str(bad)):
        load_config(path=bad)
    wrong_env = tmp_path / "other.yaml"
    wrong_env.write_text("env: nav2\n")
    with pytest.raises(ConfigError, match="is for env 'nav2', not 'nav1'"):
        load_config("nav1", path=wrong_env)


def test_dataclasses_validate_when_built_directly():
    with pytest.raises(ConfigError, match="'lr'"):
        SACConfig(lr=0.0)
    with pytest.raises(ConfigError, match="'task.buffer_capacity'"):
        Config(num_envs=512, task=SACConfig(buffer_capacity=256, batch_size=64))
    assert from_dict(SACConfig, {"initial_alpha": 1}).initial_alpha == 1.0  # ints are fine as floats
    assert not math.isnan(from_dict(SACConfig, {}).lr)
