"""TRPO, CPO and PPO-Lag as train.py stages: the one driver trains them into runs/<env>/<algo>/, they
resume, and load as policies and as eval.py agents."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import train
from tasrl_jax import load_policy
from tasrl_jax.agents import available_agents, load_agent
from tasrl_jax.checkpoint import latest_step

BUDGET = ["--env", "nav1", "--num-envs", "8", "--seed", "0"]


def _section(algo, iterations):
    return [f"--set={algo}.{key}={value}" for key, value in (
        ("num_envs", 8), ("steps_per_iteration", 20), ("num_iterations", iterations), ("log_every", 2),
        ("hidden_sizes", "[16,16]"), ("value_epochs", 1), ("value_minibatches", 1), ("ppo_epochs", 1),
        ("ppo_minibatches", 1), ("eval_episodes", 10), ("cost_limit", 0.1))]


@pytest.mark.parametrize("algo", ["trpo", "cpo", "ppo_lag"])
def test_an_onpolicy_learner_trains_loads_and_evaluates_as_an_agent(algo, tmp_path):
    out = tmp_path / "nav1"
    assert train.main([*BUDGET, "--out", str(out), "--algo", algo, *_section(algo, 4)]) == 0
    assert latest_step(out / algo) == 4 and (out / algo / "eval.json").exists()
    evaluation = json.loads((out / algo / "eval.json").read_text())
    assert len(evaluation["success_rate"]) == 1 and 0.0 <= evaluation["cost"][0]
    policy = load_policy(out / algo, env="nav1")
    obs = jnp.zeros((3, 2))
    action = np.asarray(policy(obs))
    assert action.shape == (3, 2) and np.all(np.abs(action) <= 1.0)
    assert algo in available_agents(out)
    agent = load_agent(out, algo)
    assert agent.correct is None and agent.propose(agent.params, obs, None).shape == (3, 2)


def test_an_onpolicy_stage_resumes_and_refuses_a_changed_config(tmp_path, capsys):
    out = tmp_path / "nav1"
    assert train.main([*BUDGET, "--out", str(out), "--algo", "trpo", *_section("trpo", 2)]) == 0
    rows = (out / "trpo" / "metrics.csv").read_text().splitlines()
    assert train.main([*BUDGET, "--out", str(out), "--algo", "trpo", "--resume", *_section("trpo", 4)]) == 0
    resumed = (out / "trpo" / "metrics.csv").read_text().splitlines()
    assert resumed[: len(rows)] == rows and len(resumed) == len(rows) + 1 and latest_step(out / "trpo") == 4
    assert train.main([*BUDGET, "--out", str(out), "--algo", "trpo", "--resume", *_section("trpo", 6),
                       "--set=trpo.max_kl=0.5"]) == 1
    assert "trpo.max_kl: 0.01 -> 0.5" in capsys.readouterr().err
