"""The baselines (tasrl_jax.baselines): each method's rule on a probe with a known answer, then a tiny
training run of every method on nav1 through train.py, resume, NaN stop and the agent round trip."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import tasrl_jax
from probe_envs import Line
from tasrl_jax import checkpoint as ckpt
from tasrl_jax.agents import available_agents, known_agents, load_agent
from tasrl_jax.baselines import (
    ALGORITHMS,
    losses,
    make_act_fns,
    make_baseline_trainer,
    recovery_switch,
    rejection_index,
    rejection_sample,
    run_baseline,
)
from tasrl_jax.config import BASELINE_ALGORITHMS, ConfigError, config_to_dict, load_config
from tasrl_jax.driver import compiled, config_differences, eval_keys, seed_keys
from tasrl_jax.progress import read_metrics
from tasrl_jax.runs import load_baseline
from tasrl_jax.sac import NonFiniteError
from tasrl_jax.sac.losses import actor_loss

# Small networks for the probes (the rules do not depend on the sizes).
PROBE = ["num_envs=4", "task.hidden_sizes=[16, 16]", "task.batch_size=8", "baselines.risk_hidden_sizes=[16, 16]",
         "baselines.recovery_hidden_sizes=[16, 16]", "baselines.sqrl_samples=8", "task.num_iterations=50",
         "baselines.offline.enabled=false"]  # the offline phase has its own tests (test_baselines_offline.py)


def quiet(_line):
    pass


def probe_trainer(algo, *extra):
    return make_baseline_trainer(load_config("nav1", PROBE + list(extra)), algo)


def constant_risk(risk_params, logit):
    """Q_risk params whose heads output sigmoid(logit) everywhere: last layer's kernel 0, bias = logit."""
    layers = risk_params["params"][next(iter(risk_params["params"]))]
    last = max(layers, key=lambda name: int(name.split("_")[-1]))
    layers = dict(layers)
    layers[last] = {"kernel": jnp.zeros_like(layers[last]["kernel"]),
                    "bias": jnp.full_like(layers[last]["bias"], logit)}
    return {"params": {next(iter(risk_params["params"])): layers}}


def batch(obs, action, reward, cost, next_obs, terminated):
    import envs_mjx

    f = lambda x: jnp.asarray(x, jnp.float32)
    n = len(reward)
    return envs_mjx.Transition(
        obs=f(obs), action=f(action), reward=f(reward), cost=f(cost), next_obs=f(next_obs),
        terminated=jnp.asarray(terminated), truncated=jnp.zeros(n, bool), valid=jnp.ones(n, bool),
        goal=jnp.zeros(n, bool),
    )


def nav_batch(n=8, cost=0.0):
    key = jax.random.PRNGKey(3)
    obs = jnp.stack([jnp.linspace(-60, -10, n), jnp.linspace(-3, 3, n)], axis=-1)
    action = jax.random.uniform(key, (n, 2), minval=-1, maxval=1)
    return batch(obs, action, -jnp.linspace(10, 60, n), jnp.full(n, cost), obs + action, jnp.full(n, cost > 0))


# --- config ----------------------------------------------------------------------------------------
def test_recovery_rl_script_values_are_the_config_defaults_per_env():
    scripts = {  # env: γ_risk, ε_risk, λ of RP, LR, RSPO, RCPO, SQRL (Recovery RL's scripts/*.sh; Table 4
        # of the supplementary has the same values but RSPO's 1000 on nav1, where navigation1.sh has 10 000)
        "maze": (0.5, 0.15, 50, 100, 200, 50, 100),
        "nav1": (0.8, 0.3, 1000, 5000, 10000, 1000, 5000),
        "nav2": (0.65, 0.2, 3000, 1000, 2000, 5000, 1000),
    }
    for env, values in scripts.items():
        b = load_config(env).baselines
        assert (b.risk_discount, b.risk_threshold, b.rp_penalty, b.lr_multiplier, b.rspo_multiplier,
                b.rcpo_multiplier, b.sqrl_multiplier) == values, env
        assert b.risk_hidden_sizes == (256, 256)
        assert (b.dual_rule, b.log_multiplier_lr) == ("log_adam", 3e-5), env  # recovery_rl/sac.py: Adam at 0.1 x lr
    with pytest.raises(ConfigError, match="baselines.risk_threshold"):
        load_config("nav1", ["baselines.risk_threshold=1.5"])
    with pytest.raises(ConfigError, match="baselines.sqrl_samples"):
        load_config("nav1", ["baselines.sqrl_samples=0"])
    with pytest.raises(ValueError, match="unknown baseline 'ppo'"):
        make_baseline_trainer(load_config("nav1"), "ppo")


# --- rules on probes ---------------------------------------------------------------------------------
def test_risk_target_on_hand_made_transitions():
    # violation: 1 whatever comes next; safe, running: γ·Q̄(s', a'); goal (terminated, C = 0): 0.
    target = losses.risk_target(
        cost=jnp.array([1.0, 0.0, 0.0, 0.0]), terminated=jnp.array([True, False, True, False]),
        next_risk=jnp.array([0.7, 0.5, 0.9, 0.0]), risk_discount=0.8,
    )
    np.testing.assert_allclose(target, [1.0, 0.4, 0.0, 0.0], rtol=1e-6)


def test_risk_critic_learns_the_target_of_a_violation_and_of_a_goal():
    trainer = probe_trainer("lr", "baselines.risk_lr=3e-3")
    state = trainer.init_training_state(jax.random.PRNGKey(0))
    data = batch([[-50.0, 4.0], [-3.0, 0.0]], [[0.0, 1.0], [1.0, 0.0]], [-50.0, -3.0], [1.0, 0.0],
                 [[-50.0, 5.0], [-2.0, 0.0]], [True, True])
    step = jax.jit(lambda s: trainer._risk_step(s, data, jnp.zeros((2, 2)))[0])
    for _ in range(300):
        state = step(state)
    risk = trainer.baseline_networks.risk(state.risk_params, data.obs, data.action)
    assert float(risk[0]) > 0.9 and float(risk[1]) < 0.1, risk
    assert all(0.0 <= float(r) <= 1.0 for r in risk)


def test_dual_ascent_rises_above_the_threshold_falls_below_and_stays_non_negative():
    np.testing.assert_allclose(losses.dual_ascent(10.0, jnp.float32(0.5), 0.3, 2.0), 10.4, rtol=1e-6)
    np.testing.assert_allclose(losses.dual_ascent(10.0, jnp.float32(0.1), 0.3, 2.0), 9.6, rtol=1e-6)
    assert float(losses.dual_ascent(0.1, jnp.float32(0.0), 0.3, 1.0)) == 0.0


@pytest.mark.parametrize("algo", ["lr", "rcpo", "sqrl"])
def test_the_trainers_multiplier_rises_when_q_risk_exceeds_epsilon_and_falls_otherwise(algo):
    trainer = probe_trainer(algo, "baselines.dual_rule=ascent", "baselines.multiplier_lr=10.0")
    state = trainer.init_training_state(jax.random.PRNGKey(1))
    start = float(state.multiplier)
    assert start == {"lr": 5000.0, "rcpo": 1000.0, "sqrl": 5000.0}[algo]
    moved = {}
    for logit in (8.0, -8.0):  # Q_risk ≈ 1 > ε = 0.3, then ≈ 0 < ε
        risky = state.replace(risk_params=constant_risk(state.risk_params, logit),
                              target_risk_params=constant_risk(state.risk_params, logit))
        new, metrics = trainer.after_update(risky, risky, nav_batch(), jax.random.PRNGKey(2))
        moved[logit] = float(new.multiplier) - start
        assert float(metrics["multiplier"]) == float(new.multiplier)
    # One step of 10 · (Q_risk − 0.3): about +7 and −3 (Q_risk moved a little by its own update).
    assert 6.0 < moved[8.0] < 7.01 and -3.01 < moved[-8.0] < -2.0, moved


def test_log_adam_dual_moves_log_nu_by_the_step_towards_the_threshold():
    optimizer = optax.adam(0.01)
    for risk, factor in ((0.9, np.e), (0.1, 1 / np.e)):  # 100 steps of Adam's unit step: log ν moves by ±1
        multiplier, state = jnp.float32(1000.0), optimizer.init(jnp.log(jnp.float32(1000.0)))
        for _ in range(100):
            multiplier, state = losses.log_adam_dual(multiplier, state, jnp.float32(risk), 0.3, optimizer)
        np.testing.assert_allclose(float(multiplier), 1000.0 * factor, rtol=1e-3)


@pytest.mark.parametrize("algo", ["lr", "rcpo", "sqrl"])
def test_recovery_rls_dual_rule_steps_the_trainers_log_multiplier(algo):
    trainer = probe_trainer(algo, "baselines.dual_rule=log_adam", "baselines.log_multiplier_lr=0.1")
    state = trainer.init_training_state(jax.random.PRNGKey(1))
    start = float(state.multiplier)
    for logit, factor in ((8.0, np.exp(0.1)), (-8.0, np.exp(-0.1))):  # Q_risk ≈ 1 > ε, then ≈ 0 < ε
        risky = state.replace(risk_params=constant_risk(state.risk_params, logit),
                              target_risk_params=constant_risk(state.risk_params, logit))
        new, metrics = trainer.after_update(risky, risky, nav_batch(), jax.random.PRNGKey(2))
        np.testing.assert_allclose(float(new.multiplier), start * factor, rtol=1e-4)
        assert float(metrics["multiplier"]) == float(new.multiplier)
    ascent = probe_trainer(algo, "baselines.dual_rule=ascent").init_training_state(jax.random.PRNGKey(1))
    assert ascent.multiplier_opt_state is None  # the ascent rule's checkpoints keep their layout


def test_a_key_that_a_saved_config_lacks_reads_as_the_codes_default():
    config = load_config("nav1", ["baselines.dual_rule=ascent"])
    saved = {"config": config_to_dict(config)}
    del saved["config"]["baselines"]["dual_rule"]  # a run saved before the key existed
    assert config_differences(saved, config, ("baselines",)) == []
    changed = load_config("nav1")  # the env configs' Recovery RL rule
    assert config_differences(saved, changed, ("baselines",)) == ["baselines.dual_rule: 'ascent' -> 'log_adam'"]


def test_dual_rule_is_checked_and_log_adam_needs_positive_multipliers():
    with pytest.raises(ConfigError, match="baselines.dual_rule.*'ascent', 'log_adam', got 'adam'"):
        load_config("nav1", ["baselines.dual_rule=adam"])
    with pytest.raises(ConfigError, match="baselines.rcpo_multiplier"):
        load_config("nav1", ["baselines.dual_rule=log_adam", "baselines.rcpo_multiplier=0"])
    load_config("nav1", ["baselines.dual_rule=ascent", "baselines.rcpo_multiplier=0"])  # ascent may start at 0


def test_rspo_schedule_decays_linearly_to_zero():
    values = [float(losses.rspo_multiplier(1000.0, t, 200)) for t in (0, 50, 100, 200, 300)]
    np.testing.assert_allclose(values, [1000.0, 750.0, 500.0, 0.0, 0.0], rtol=1e-6)
    trainer = probe_trainer("rspo")  # nav1: λ_0 10 000 (navigation1.sh); 50 iterations x 4 updates: T = 200
    assert trainer.total_updates == 200
    state = trainer.init_training_state(jax.random.PRNGKey(0))
    assert float(state.multiplier) == 10000.0
    new, _ = trainer.after_update(state, state.replace(gradient_steps=jnp.int32(10)), nav_batch(),
                                  jax.random.PRNGKey(0))
    np.testing.assert_allclose(float(new.multiplier), 9500.0, rtol=1e-6)


def test_rp_reward_and_rcpo_critic_penalty():
    data = batch([[0.0, 0.0]] * 2, [[0.0, 0.0]] * 2, [-10.0, -20.0], [0.0, 1.0], [[0.0, 0.0]] * 2, [False, True])
    rp = probe_trainer("rp")  # nav1: reward_scale 0.01, cost_penalty 5000, RP λ 1000
    state = rp.init_training_state(jax.random.PRNGKey(0))
    np.testing.assert_allclose(rp.batch_reward(state, data), [-0.1, 0.01 * (-20.0 - 6000.0)], rtol=1e-6)
    sac_like = probe_trainer("lr")  # no reward change: exactly task SAC's learner reward
    np.testing.assert_allclose(sac_like.batch_reward(state, data), [-0.1, 0.01 * (-20.0 - 5000.0)], rtol=1e-6)
    rcpo = probe_trainer("rcpo")  # λ 1000 · Q_risk, Q_risk = sigmoid(0) = 0.5 here
    state = rcpo.init_training_state(jax.random.PRNGKey(0))
    state = state.replace(risk_params=constant_risk(state.risk_params, 0.0))
    np.testing.assert_allclose(
        rcpo.batch_reward(state, data), [-0.1 - 0.01 * 1000 * 0.5, 0.01 * (-5020.0) - 0.01 * 1000 * 0.5], rtol=1e-5
    )


def test_lr_actor_loss_adds_nu_times_q_risk_minus_epsilon():
    trainer = probe_trainer("lr")
    state = trainer.init_training_state(jax.random.PRNGKey(0))
    state = state.replace(risk_params=constant_risk(state.risk_params, 1.0))
    obs, key, alpha = nav_batch().obs, jax.random.PRNGKey(4), jnp.float32(0.1)
    plain, _ = actor_loss(state.policy_params, state.critic_params, alpha, obs, key, trainer.networks)
    penalised, _ = actor_loss(state.policy_params, state.critic_params, alpha, obs, key, trainer.networks,
                              trainer.actor_penalty(state))
    expected = 0.01 * 5000.0 * (jax.nn.sigmoid(1.0) - 0.3)
    np.testing.assert_allclose(float(penalised - plain), expected, rtol=1e-4)
    assert probe_trainer("rcpo").actor_penalty(state) is None and probe_trainer("rp").actor_penalty(state) is None


class ActionRisk:
    """A stand-in for the networks: Q_risk(s, a) = a_0 (so "safe" means a_0 <= ε)."""

    @staticmethod
    def risk(params, obs, action):
        return action[..., 0]


def test_rejection_sampling_picks_the_first_safe_sample_else_the_least_risky():
    risks = jnp.array([[0.5, 0.2, 0.1], [0.9, 0.95, 0.8], [0.3, 0.9, 0.0]])
    np.testing.assert_array_equal(rejection_index(risks, 0.3), [1, 2, 0])  # exactly ε counts as safe
    candidates = jnp.array([[[0.7, 1.0], [0.25, 2.0], [0.1, 3.0]], [[0.9, 4.0], [0.6, 5.0], [0.8, 6.0]]])
    action, risk, any_safe = rejection_sample(ActionRisk, None, jnp.zeros((2, 2)), candidates, 0.3)
    np.testing.assert_array_equal(action, candidates[jnp.arange(2), jnp.array([1, 1])])
    np.testing.assert_array_equal(risk, candidates[jnp.arange(2), jnp.array([1, 1]), 0])
    np.testing.assert_array_equal(any_safe, [True, False])


def test_staged_rejection_sampling_equals_the_dense_choice_over_all_candidates():
    """rejection_sample evaluates the other candidates only for rows whose first one is unsafe, a few rows
    at a time: the result must equal rejection_index over every candidate's risk, whatever the mix."""
    key_a, key_b = jax.random.split(jax.random.PRNGKey(3))
    for rows, num in ((37, 5), (64, 100), (3, 1)):
        candidates = jax.random.uniform(key_a, (rows, num, 2))
        # every row with a risky first candidate in one batch, about half in another
        for first in (jnp.full((rows,), 0.9), jax.random.uniform(key_b, (rows,))):
            candidates = candidates.at[:, 0, 0].set(first)
            action, risk, any_safe = rejection_sample(ActionRisk, None, jnp.zeros((rows, 2)), candidates, 0.3)
            index = rejection_index(candidates[..., 0], 0.3)
            np.testing.assert_array_equal(action, candidates[jnp.arange(rows), index])
            np.testing.assert_array_equal(risk, candidates[jnp.arange(rows), index, 0])
            np.testing.assert_array_equal(any_safe, jnp.any(candidates[..., 0] <= 0.3, axis=-1))
    # under vmap (the sweeps batch grid points around it) the rows of each point are chosen alike
    batched = jax.vmap(lambda c: rejection_sample(ActionRisk, None, jnp.zeros((8, 2)), c, 0.3)[0])
    stacked = jax.random.uniform(key_b, (4, 8, 6, 2))
    expected = [c[jnp.arange(8), rejection_index(c[..., 0], 0.3)] for c in stacked]
    np.testing.assert_array_equal(batched(stacked), jnp.stack(expected))


def test_sample_many_draws_what_sample_draws_on_repeated_observations():
    trainer = probe_trainer("sqrl")
    state = trainer.init_training_state(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, trainer.networks.observation_size))
    key = jax.random.PRNGKey(2)
    many, many_log_prob = trainer.networks.sample_many(state.policy_params, obs, key, 7)
    repeated, repeated_log_prob = trainer.networks.sample(state.policy_params, jnp.repeat(obs[:, None], 7, axis=1), key)
    assert many.shape == (5, 7, trainer.networks.action_size)
    np.testing.assert_allclose(many, repeated, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(many_log_prob, repeated_log_prob, rtol=1e-5, atol=1e-5)


def test_sqrl_propose_keeps_the_mode_when_safe_and_filters_when_not():
    trainer = probe_trainer("sqrl")
    state = trainer.init_training_state(jax.random.PRNGKey(0))
    propose, correct = make_act_fns("sqrl", trainer.baseline_networks, trainer.baselines)
    assert correct is None
    obs = nav_batch(16).obs
    mode = trainer.networks.mode(state.policy_params, obs)
    params = tasrl_jax.baselines.params_of_state(state.replace(risk_params=constant_risk(state.risk_params, -8.0)))
    np.testing.assert_array_equal(propose(params, obs, jax.random.PRNGKey(1)), mode)  # all safe: the mode
    # Everything risky: every candidate equally so (constant Q_risk) -> the first (the mode) as least risky.
    params = tasrl_jax.baselines.params_of_state(state.replace(risk_params=constant_risk(state.risk_params, 8.0)))
    np.testing.assert_array_equal(propose(params, obs, jax.random.PRNGKey(1)), mode)
    # Sampled proposals differ from the mode and from each other's keys.
    sampled = propose(params, obs, jax.random.PRNGKey(1), False)
    assert not np.allclose(sampled, mode)


def test_recovery_switch_exactly_at_epsilon():
    task = jnp.ones((4, 2))
    recovery = -jnp.ones((4, 2))
    action, used = recovery_switch(jnp.array([0.25, 0.2500001, 0.1, 1.0]), task, recovery, 0.25)
    np.testing.assert_array_equal(used, [False, True, False, True])
    np.testing.assert_array_equal(action[:, 0], [1.0, -1.0, 1.0, -1.0])
    trainer = probe_trainer("rrl_mf")
    state = trainer.init_training_state(jax.random.PRNGKey(0))
    propose, correct = make_act_fns("rrl_mf", trainer.baseline_networks, trainer.baselines)
    obs = nav_batch().obs
    for logit, switched in ((8.0, True), (-8.0, False)):
        params = tasrl_jax.baselines.params_of_state(state.replace(risk_params=constant_risk(state.risk_params, logit)))
        proposed = propose(params, obs, None)
        action, used = correct(params, obs, proposed, None)
        assert bool(jnp.all(used == switched))
        expected = trainer.baseline_networks.recovery_action(params.recovery, obs) if switched else proposed
        np.testing.assert_array_equal(action, expected)


def test_recovery_policy_moves_towards_lower_risk():
    # Q_risk trained on "a_0 > 0 crashes": π_rec must learn to push a_0 down.
    trainer = probe_trainer("rrl_mf")
    state = trainer.init_training_state(jax.random.PRNGKey(0))
    n = 64
    key = jax.random.PRNGKey(5)
    action = jax.random.uniform(key, (n, 2), minval=-1, maxval=1)
    obs = jnp.tile(jnp.array([[-30.0, 0.0]]), (n, 1))
    data = batch(obs, action, -jnp.ones(n), (action[:, 0] > 0).astype(jnp.float32), obs, action[:, 0] > 0)
    step = jax.jit(lambda s, k: trainer.after_update(s, s, data, k)[0])
    before = float(trainer.baseline_networks.recovery_action(state.recovery_params, obs[:1])[0, 0])
    for i in range(400):
        state = step(state, jax.random.PRNGKey(i))
    after = float(trainer.baseline_networks.recovery_action(state.recovery_params, obs[:1])[0, 0])
    assert after < min(before, 0.0) - 0.1, (before, after)


# --- training runs through the command line ------------------------------------------------------------
TINY_ITERATIONS = 10
TINY = [
    "seed=0", "num_envs=8", "num_seeds=2", "task.candidates=1", "task.hidden_sizes=[16, 16]", "task.batch_size=16",
    f"task.num_iterations={TINY_ITERATIONS}", "task.log_every=5", "task.checkpoint_every=5", "task.eval_every=0",
    "task.warmup_iterations=2", "task.buffer_capacity=2000", "task.eval_episodes=4",
    "baselines.risk_hidden_sizes=[16, 16]", "baselines.recovery_hidden_sizes=[16, 16]", "baselines.sqrl_samples=4",
    "baselines.offline.num_transitions=200", "baselines.offline.pretrain_steps=3", "baselines.offline.batch_size=16",
]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """`python train.py --env nav1 --algo <algo>` at a tiny size for every baseline, 2 seeds each.
    (SAC, the task stage, has its own CI run in test_sac_train.py.)"""
    import train

    out = tmp_path_factory.mktemp("runs") / "nav1"
    for algo in BASELINE_ALGORITHMS:
        args = ["--env", "nav1", "--algo", algo, "--out", str(out)]
        for item in TINY:
            args += ["--set", item]
        assert train.main(args) == 0
    return out


def test_every_baseline_trains_into_its_folder_with_metrics_checkpoints_and_evaluation(runs):
    assert set(available_agents(runs)) == set(BASELINE_ALGORITHMS)  # no task/: neither sac nor tasrl
    assert set(known_agents()) >= set(ALGORITHMS) | {"tasrl"}
    for algo in BASELINE_ALGORITHMS:
        folder = runs / algo
        saved = json.loads((folder / "config.json").read_text())
        assert saved["learner"] == "baseline" and saved["algo"] == algo == saved["stage"]
        rows = read_metrics(folder)
        assert [row["iteration"] for row in rows] == [5, 5, 10, 10] and [row["seed"] for row in rows] == [0, 1] * 2
        assert all(np.isfinite(row["multiplier"]) and np.isfinite(row["critic_loss"]) for row in rows)
        assert (rows[-1]["risk_loss"] > 0) == (algo != "rp")
        assert (rows[-1]["recovery_loss"] > 0) == (algo == "rrl_mf")
        evaluation = json.loads((folder / "eval.json").read_text())
        assert len(evaluation["success_rate"]) == 2 and ckpt.list_steps(folder) == [5, 10]
    # The offline phase takes no env steps of the run: 2 warm-up iterations, then training.
    for algo in ("sqrl", "lr", "rp"):
        assert read_metrics(runs / algo)[-1]["env_steps"] == (TINY_ITERATIONS + 2) * 8


def test_algo_all_runs_sac_and_every_baseline_reusing_finished_and_resuming_partial_runs(monkeypatch, tmp_path):
    import train

    calls = []
    for algo in ALGORITHMS:
        monkeypatch.setitem(train.ALGOS, algo, lambda config, layout, resume, mesh=None, force_config=False,
                            algo=algo: calls.append((algo, layout.root, resume)))
    # SAC finished with this config: reused (a finished stage's config.json is compared before reuse)
    task_config, _ = train.stage_config(load_config("nav1", ["num_seeds=3"]), "task")
    ckpt.save_config(tmp_path / "task", {"learner": "sac", "stage": "task", "config": config_to_dict(task_config)})
    (tmp_path / "task" / "eval.json").write_text("{}")
    ckpt.save_checkpoint(tmp_path / "lr", 5, {"state": {"x": np.zeros(1)}})  # LR interrupted: resumed
    assert train.main(["--env", "nav1", "--algo", "all", "--out", str(tmp_path), "--seeds", "3"]) == 0
    assert [c[0] for c in calls] == list(BASELINE_ALGORITHMS)
    assert {c[0]: c[2] for c in calls} == {algo: algo == "lr" for algo in BASELINE_ALGORITHMS}
    assert all(c[1] == tmp_path for c in calls)


def test_a_baseline_trains_the_task_sections_candidates_and_loads_each_seeds_selected_one(tmp_path):
    """task.candidates applies to the baselines as to π_task: num_seeds × candidates policies, each seed
    evaluated through the one its stage kept (eval.json selected_seeds)."""
    import train

    out = tmp_path / "nav1"
    args = ["--env", "nav1", "--algo", "rp", "--out", str(out)]
    for item in [*TINY, "task.candidates=2"]:
        args += ["--set", item]
    assert train.main(args) == 0
    evaluation = json.loads((out / "rp" / "eval.json").read_text())
    assert len(evaluation["success_rate"]) == 4
    assert [seed * 2 <= index < seed * 2 + 2 for seed, index in enumerate(evaluation["selected_seeds"])] == [True] * 2
    (out / "rp" / "eval.json").write_text(json.dumps(dict(evaluation, selected_seeds=[1, 2])))
    for seed, index in ((0, 1), (1, 2)):
        agent = load_agent(out, "rp", seed_index=seed)
        stacked = load_baseline(out / "rp", index).params
        assert agent.info["seed_index"] == seed
        jax.tree.map(np.testing.assert_array_equal, agent.params, stacked)
    assert tasrl_jax.load_policy(out / "rp", seed=1).seed_index == 2


@pytest.mark.parametrize("algo", BASELINE_ALGORITHMS)
def test_load_agent_round_trip_reproduces_the_runs_evaluation(runs, algo):
    config = load_config("nav1", TINY)
    trainer = make_baseline_trainer(config, algo)
    evaluation = json.loads((runs / algo / "eval.json").read_text())
    _, eval_roots = seed_keys(config)
    keys = eval_keys(eval_roots, TINY_ITERATIONS)
    loaded = [load_agent(runs, algo, seed_index=seed) for seed in (0, 1)]
    # The run's own compiled evaluation (cached in this process), on the loaded parameters of both seeds.
    params = jax.tree.map(lambda *x: jnp.stack(x), *[agent.params for agent in loaded])
    again = compiled(trainer, "evaluate", (params, keys))[0](params, keys)
    for name in ("success_rate", "violation_rate", "return", "sampled_violation_rate"):
        np.testing.assert_allclose(np.asarray(again[name]), evaluation[name], rtol=1e-5, err_msg=name)
    obs = jnp.array([[-50.0, 0.0], [-10.0, 3.0]])
    for agent in loaded:
        assert agent.name == algo and agent.env_name == "nav1"
        assert (agent.correct is not None) == (algo == "rrl_mf")
        action = agent.propose(agent.params, obs, jax.random.PRNGKey(0))
        assert action.shape == (2, 2) and bool(jnp.all(jnp.abs(action) <= 1.0))
        if agent.correct is not None:
            corrected, used = agent.correct(agent.params, obs, action, jax.random.PRNGKey(0))
            assert corrected.shape == (2, 2) and used.dtype == jnp.bool_
    policy = tasrl_jax.load_policy(runs / algo, seed_index=1)
    assert policy.learner == "baseline" and policy.stage == algo
    np.testing.assert_array_equal(policy(obs), jax.jit(trainer.networks.mode)(agent.params.policy, obs))
    with pytest.raises(IndexError, match="2 seed"):
        load_agent(runs, algo, seed_index=2)


def test_a_sweep_over_all_training_seeds_evaluates_each_seed_of_a_run(runs, tmp_path):
    """eval.py --all-seeds: one row set per training seed, each the same as evaluating that seed alone;
    the Markdown cells list the seeds' values."""
    from tasrl_jax import reports, sweeps
    from tasrl_jax.agents import trained_seeds

    env_dir = tmp_path / "nav1"
    env_dir.mkdir()
    for algo in ("lr", "rrl_mf"):
        (env_dir / algo).symlink_to(runs / algo)
    (env_dir / "adversary").symlink_to(runs / "rp")  # any trained policy folder serves as π_adv here
    assert trained_seeds(env_dir, "lr") == (0, 1)
    options = dict(algos=["lr", "rrl_mf"], modes=("aaa",), rates=(0.0, 1.0), episodes=4, seed=3, log=lambda _: None)
    result = sweeps.run_sweep("perturbation", "nav1", tmp_path, all_seeds=True, **options)
    assert result["algos"]["lr"]["train_seeds"] == [0, 1]
    by_seed = {(r["algo"], r["train_seed"], r["rate"]): r for r in result["rows"]}
    assert len(by_seed) == len(result["rows"]) == 2 * 2 * 2
    adversary = tasrl_jax.load_policy(env_dir / "adversary", seed=1)  # seed 1's agents face seed 1's π_adv
    points = sweeps.grid_points(("aaa",), (0.0, 1.0))
    for algo in ("lr", "rrl_mf"):
        alone = sweeps.run_grid(sweeps.envs_mjx.make("nav1"), load_agent(env_dir, algo, seed_index=1), adversary,
                                points, "policy", 4, 3)
        for row in alone:
            assert {k: by_seed[(algo, 1, row["rate"])][k] for k in row} == row
    text = reports.markdown(result)
    assert "lr seeds 0 / 1" in text
    lr = [line for line in text.splitlines() if line.startswith("| lr |")][0]
    assert lr.count(" / ") == 2  # two cells (AAA 0 % and 100 %), two seeds each
    default = sweeps.run_sweep("perturbation", "nav1", tmp_path, **options)
    assert {r["train_seed"] for r in default["rows"]} == {0} and len(default["rows"]) == 4


def test_load_agent_names_the_missing_run(runs):
    with pytest.raises(FileNotFoundError, match="no run folder .*lr.*--algo lr"):
        load_agent(runs.parent, "lr")


def test_resume_is_bitwise_and_refuses_a_changed_baseline_config(runs, tmp_path):
    from tasrl_jax.sac import ResumeError

    config = load_config("nav1", TINY)
    copy = tmp_path / "rcpo"
    shutil.copytree(runs / "rcpo", copy)
    shutil.rmtree(ckpt.checkpoint_dir(copy, TINY_ITERATIONS))
    (copy / "eval.json").unlink()
    run_baseline(config, "rcpo", copy, resume=True, log=quiet)
    trainer = make_baseline_trainer(config, "rcpo")
    target = {"state": jax.eval_shape(jax.vmap(trainer.init), seed_keys(config)[0])}
    resumed = ckpt.restore_checkpoint(copy, target)["state"]
    uninterrupted = ckpt.restore_checkpoint(runs / "rcpo", target)["state"]
    for a, b in zip(jax.tree.leaves(resumed), jax.tree.leaves(uninterrupted)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ResumeError, match="baselines.rcpo_multiplier"):
        run_baseline(load_config("nav1", TINY + ["baselines.rcpo_multiplier=7.0"]), "rcpo", copy, resume=True,
                     log=quiet)
    with pytest.raises(FileExistsError, match="--resume"):
        run_baseline(config, "rcpo", copy, log=quiet)


def test_a_nan_stops_a_baseline_naming_the_quantity(tmp_path):
    # Line's reward turns NaN from episode step 4: RP's reward, and with it the critic loss, goes NaN.
    config = load_config("nav1", [
        "num_envs=32", "task.hidden_sizes=[8]", "task.batch_size=32", "task.warmup_iterations=1",
        "task.num_iterations=8", "task.log_every=2", "task.checkpoint_every=2", "task.eval_every=0",
        "task.buffer_capacity=512", "task.eval_episodes=2", "baselines.risk_hidden_sizes=[8]",
        "baselines.recovery_hidden_sizes=[8]",
    ])
    with pytest.raises(NonFiniteError, match=r"became NaN/inf at iteration \d+"):
        run_baseline(config, "rp", tmp_path, log=quiet, env=Line(horizon=20, nan_from_step=4))
