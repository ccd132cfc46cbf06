"""TRPO, CPO and PPO-Lagrangian (tasrl_jax.onpolicy): probes with known answers, and one learning run."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.flatten_util import ravel_pytree

import envs_mjx
from tasrl_jax.checkpoint import restore_checkpoint, save_checkpoint
from tasrl_jax.config_io import ConfigError
from tasrl_jax.onpolicy import OnPolicyConfig, make_inference_fn, make_onpolicy_trainer
from tasrl_jax.onpolicy.networks import RunningStats, gaussian_kl, make_onpolicy_networks
from tasrl_jax.onpolicy.rollout import gae
from tasrl_jax.onpolicy.trust_region import (
    CPO_INFEASIBLE,
    CPO_INFEASIBLE_NOW,
    CPO_PARTLY_FEASIBLE,
    conjugate_gradient,
    cpo_step,
    fisher_vector_product,
)
from tasrl_jax.onpolicy.updates import LagrangeState, PolicyData, ppo_update, trpo_update, update_multiplier

TINY = OnPolicyConfig(hidden_sizes=(8,), num_envs=4, steps_per_iteration=8, value_minibatches=2, ppo_minibatches=2,
                      value_epochs=2, ppo_epochs=2)


def random_spd(key, n):
    a = jax.random.normal(key, (n, n))
    return a @ a.T / n + 0.1 * jnp.eye(n)


def tiny_policy_batch(key, config=TINY, batch=16, obs_size=3, action_size=2):
    networks = make_onpolicy_networks(config, obs_size, action_size, -np.ones(action_size), np.ones(action_size))
    init_key, obs_key, action_key, adv_key = jax.random.split(key, 4)
    policy_params, _ = networks.init(init_key)
    obs = jax.random.normal(obs_key, (batch, obs_size))
    stats = RunningStats.create(obs_size).update(obs)
    data = PolicyData(obs, stats, 0.5 * jax.random.normal(action_key, (batch, action_size)),
                      jax.random.normal(adv_key, (batch,)), jnp.zeros((batch,)), 100.0)
    return networks, policy_params, data


def test_config_errors_name_key_value_and_choices():
    with pytest.raises(ConfigError, match=r"'algo'.*'trpo', 'cpo', 'ppo_lag'.*'sac'"):
        OnPolicyConfig(algo="sac")
    with pytest.raises(ConfigError, match=r"'max_kl'.*> 0.*-0.1"):
        OnPolicyConfig(max_kl=-0.1)
    with pytest.raises(ConfigError, match=r"'ppo_minibatches'.*divide.*16000.*7"):
        OnPolicyConfig(ppo_minibatches=7)
    with pytest.raises(ConfigError, match=r"'lagrangian_optimizer'.*'pid', 'adam'.*'sgd'"):
        OnPolicyConfig(lagrangian_optimizer="sgd")
    with pytest.raises(ConfigError, match=r"'ppo_target_kl'.*-0.02"):
        OnPolicyConfig(ppo_target_kl=-0.02)


def test_conjugate_gradient_solves_random_spd_system():
    a_key, b_key = jax.random.split(jax.random.PRNGKey(0))
    a = random_spd(a_key, 8)
    b = jax.random.normal(b_key, (8,))
    x = jax.jit(lambda a, b: conjugate_gradient(lambda v: a @ v, b, iterations=20))(a, b)
    np.testing.assert_allclose(x, np.linalg.solve(np.asarray(a, np.float64), np.asarray(b, np.float64)), rtol=1e-3,
                               atol=1e-4)


def test_fisher_vector_product_equals_dense_fisher_times_v():
    networks, policy_params, data = tiny_policy_batch(jax.random.PRNGKey(1))
    theta, unravel = ravel_pytree(policy_params)
    dist_fn = lambda t: networks.distribution(unravel(t), data.stats, data.obs)
    old = jax.lax.stop_gradient(dist_fn(theta))
    mean_kl = lambda t: jnp.mean(gaussian_kl(*old, *dist_fn(t)))
    fisher = jax.jit(jax.hessian(mean_kl))(theta)  # the Hessian of the KL at θ_old is the Fisher
    v = jax.random.normal(jax.random.PRNGKey(2), theta.shape)
    fvp = jax.jit(lambda v, damping: fisher_vector_product(dist_fn, theta, damping)(v))
    np.testing.assert_allclose(fvp(v, 0.0), fisher @ v, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(fvp(v, 0.3), fisher @ v + 0.3 * v, rtol=1e-4, atol=1e-6)


def test_trpo_step_stays_inside_the_kl_trust_region_and_improves_the_surrogate():
    config = OnPolicyConfig(hidden_sizes=(8,), max_kl=0.01)
    networks, policy_params, data = tiny_policy_batch(jax.random.PRNGKey(3), config, batch=64)
    new_params, metrics = jax.jit(lambda p, d: trpo_update(networks, config, p, d))(policy_params, data)
    assert metrics["line_search_steps"] < config.line_search_steps  # a step was taken
    assert 0.0 < metrics["kl"] <= config.max_kl
    assert metrics["surrogate_gain"] > 0.0
    old_flat, new_flat = ravel_pytree(policy_params)[0], ravel_pytree(new_params)[0]
    assert not np.allclose(old_flat, new_flat)


def cpo_problem(seed, n=5):
    f_key, g_key, b_key = jax.random.split(jax.random.PRNGKey(seed), 3)
    fisher = random_spd(f_key, n)
    g, b = jax.random.normal(g_key, (n,)), jax.random.normal(b_key, (n,))
    f_inv = jnp.linalg.inv(fisher)
    return fisher, g, b, f_inv @ g, f_inv @ b


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("c_fraction, expected_case", [(-0.5, CPO_PARTLY_FEASIBLE), (0.5, CPO_INFEASIBLE_NOW)])
def test_cpo_step_is_the_optimum_of_the_linearised_problem_when_feasible(seed, c_fraction, expected_case):
    max_kl = 0.01
    fisher, g, b, f_inv_g, f_inv_b = cpo_problem(seed)
    # |c| = half the largest cost change the trust region allows: the constraint cuts the region.
    c = c_fraction * jnp.sqrt(2.0 * max_kl * (b @ f_inv_b))
    x, case = jax.jit(cpo_step)(g, b, c, f_inv_g, f_inv_b, max_kl)
    assert int(case) == expected_case
    assert float(c + b @ x) <= 1e-5  # the linearised cost constraint holds
    assert float(0.5 * x @ fisher @ x) <= max_kl * (1 + 1e-3)  # inside the trust region
    # No feasible point of the trust region does better on gᵀx (random points of the ellipsoid).
    chol = jnp.linalg.cholesky(jnp.linalg.inv(fisher))
    u = jax.random.normal(jax.random.PRNGKey(seed + 10), (100_000, g.shape[0]))
    radius = jax.random.uniform(jax.random.PRNGKey(seed + 20), (100_000, 1)) ** (1 / g.shape[0])
    points = jnp.sqrt(2 * max_kl) * radius * (u / jnp.linalg.norm(u, axis=1, keepdims=True)) @ chol.T
    feasible = c + points @ b <= 0
    assert int(feasible.sum()) > 100
    assert float(jnp.max(jnp.where(feasible, points @ g, -jnp.inf))) <= float(g @ x) + 1e-6


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cpo_step_is_the_pure_recovery_step_when_infeasible(seed):
    max_kl = 0.01
    fisher, g, b, f_inv_g, f_inv_b = cpo_problem(seed)
    c = 2.0 * jnp.sqrt(2.0 * max_kl * (b @ f_inv_b))  # twice what the whole trust region can remove
    x, case = jax.jit(cpo_step)(g, b, c, f_inv_g, f_inv_b, max_kl)
    assert int(case) == CPO_INFEASIBLE
    np.testing.assert_allclose(x, -jnp.sqrt(2 * max_kl / (b @ f_inv_b)) * f_inv_b, rtol=1e-5)
    np.testing.assert_allclose(0.5 * x @ fisher @ x, max_kl, rtol=1e-3)  # on the trust region's edge


def test_gae_by_hand_with_truncation_and_termination():
    # t=1 is truncated (bootstraps from V(final_obs) = 9, cuts the chain); t=3 terminates (no bootstrap).
    reward = jnp.array([1.0, 2.0, 3.0, 4.0])[:, None]
    value = jnp.array([0.5, 0.6, 0.7, 0.8])[:, None]
    next_value = jnp.array([0.6, 9.0, 0.8, 5.0])[:, None]
    terminated = jnp.array([False, False, False, True])[:, None]
    done = jnp.array([False, True, False, True])[:, None]
    advantage, returns = gae(reward, value, next_value, terminated, done, gamma=0.9, lam=0.8)
    # δ = (1.04, 9.5, 3.02, 3.2); A3 = 3.2, A2 = 3.02 + 0.72·3.2, A1 = 9.5, A0 = 1.04 + 0.72·9.5.
    np.testing.assert_allclose(advantage[:, 0], [7.88, 9.5, 5.324, 3.2], rtol=1e-6)
    np.testing.assert_allclose(returns[:, 0], [8.38, 10.1, 6.024, 4.0], rtol=1e-6)


@pytest.mark.parametrize("gains", [dict(lagrangian_ki=0.1), dict(lagrangian_ki=0.1, lagrangian_kp=0.05,
                                                                  lagrangian_kd=0.02)])
def test_lagrange_multiplier_rises_above_the_cost_limit_and_falls_below_it(gains):
    config = OnPolicyConfig(algo="ppo_lag", cost_limit=25.0, **gains)
    lagrange, multipliers = LagrangeState.create(0.0), []
    for episode_cost in [40.0] * 10 + [10.0] * 30:
        lagrange = update_multiplier(lagrange, jnp.float32(episode_cost), config)
        multipliers.append(float(lagrange.multiplier))
    above, below = np.array(multipliers[1:10]), np.array(multipliers[11:])
    assert np.all(np.diff(above) > 0)
    assert np.all(np.diff(below) <= 0) and multipliers[10] < multipliers[9]
    assert multipliers[-1] == 0.0  # projected: never negative


def test_adam_multiplier_moves_by_its_learning_rate_and_stays_non_negative():
    """OmniSafe's λ: Adam on −λ·e. With a constant error Adam's bias-corrected step is exactly lr, so 10
    iterations at cost 40 against 25 take λ from 0.001 to 0.001 + 10·0.035; below the limit it turns and
    falls, to 0 and no further."""
    config = OnPolicyConfig(algo="ppo_lag", cost_limit=25.0, lagrangian_optimizer="adam", lagrangian_lr=0.035,
                            lagrangian_init=0.001)
    lagrange, multipliers = LagrangeState.create(config.lagrangian_init), []
    for episode_cost in [40.0] * 10 + [10.0] * 40:
        lagrange = update_multiplier(lagrange, jnp.float32(episode_cost), config)
        multipliers.append(float(lagrange.multiplier))
    np.testing.assert_allclose(multipliers[:10], 0.001 + 0.035 * np.arange(1, 11), rtol=1e-5)
    peak = int(np.argmax(multipliers))  # Adam's momentum carries λ up a few iterations past the switch
    assert 10 <= peak <= 14 and np.all(np.diff(multipliers[peak:]) <= 0)
    assert np.all(np.abs(np.diff(multipliers)) <= 0.035 * 1.001)
    assert multipliers[-1] == 0.0
    assert float(lagrange.integral) == 0.0  # the PID's memory stays untouched


def test_ppo_epochs_stop_once_the_batch_kl_passes_the_target():
    config = OnPolicyConfig(**{**TINY.__dict__, "algo": "ppo_lag", "ppo_epochs": 6, "policy_lr": 1e-2})
    networks, params, data = tiny_policy_batch(jax.random.PRNGKey(4), config)
    optimizer = optax.adam(config.policy_lr)

    def update(target_kl):
        cfg = OnPolicyConfig(**{**config.__dict__, "ppo_target_kl": target_kl})
        return ppo_update(networks, cfg, optimizer, params, optimizer.init(params), data, 0.0, jax.random.PRNGKey(5))

    batch_kl = lambda p: float(jnp.mean(gaussian_kl(*networks.distribution(params, data.stats, data.obs),  # noqa: E731
                                                    *networks.distribution(p, data.stats, data.obs))))
    free, _, free_metrics = update(1e9)
    assert float(free_metrics["ppo_epochs"]) == 6
    off, _, off_metrics = update(0.0)  # no early stop: the same epochs, the same shuffles
    for a, b in zip(jax.tree.leaves(free), jax.tree.leaves(off)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert float(free_metrics["kl"]) == pytest.approx(batch_kl(free), rel=1e-5)
    assert float(off_metrics["kl"]) == pytest.approx(batch_kl(off), rel=1e-5)  # one "kl" with or without a target
    one, _, one_metrics = update(1e-9)
    assert float(one_metrics["ppo_epochs"]) == 1  # one epoch always runs, then the KL is above 1e-9
    assert batch_kl(one) > 1e-9 and float(one_metrics["kl"]) == pytest.approx(batch_kl(one), rel=1e-5)
    assert batch_kl(one) < batch_kl(free)
    middle = update(0.5 * batch_kl(free))[2]
    assert 1 <= float(middle["ppo_epochs"]) < 6 and float(middle["kl"]) > 0.5 * batch_kl(free)


# CPO runs every part of the trainer TRPO does; each case compiles twice (~1 min on a 2-core CPU).
@pytest.mark.parametrize("algo", ["cpo", pytest.param("trpo", marks=pytest.mark.slow),
                                  pytest.param("ppo_lag", marks=pytest.mark.slow)])
def test_one_seed_in_a_vmap_equals_that_seed_alone(algo):
    trainer = make_onpolicy_trainer(OnPolicyConfig(**{**TINY.__dict__, "algo": algo}), envs_mjx.make("nav1"))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    runners, metrics = jax.jit(jax.vmap(lambda k: trainer.run(trainer.init(k), 2)))(keys)
    alone, alone_metrics = jax.jit(lambda k: trainer.run(trainer.init(k), 2))(keys[1])
    # Batched matmuls sum in another order: float32 differences of ~1e-4 relative after CG and two
    # iterations; a lane that saw another seed's data would differ at O(1).
    for batched, single in zip(jax.tree.leaves((runners, metrics)), jax.tree.leaves((alone, alone_metrics))):
        np.testing.assert_allclose(batched[1], single, rtol=1e-3, atol=1e-4)
    for name in ("episodes", "successes", "violations", "line_search_steps"):
        np.testing.assert_array_equal(metrics[name][1], alone_metrics[name])
    assert bool(jnp.all(metrics["finite"]))


def test_trpo_learns_nav1():
    """Seed 0, 30 iterations of 32 envs × 100 steps (96 000 env steps): the clipped-mean policy reaches
    the goal without a violation in at least 90 % of 100 episodes (it starts at 0 %)."""
    config = OnPolicyConfig(algo="trpo", hidden_sizes=(64, 64), num_envs=32, steps_per_iteration=100,
                            reward_scale=0.01, cost_penalty=5000.0, value_minibatches=4)
    trainer = make_onpolicy_trainer(config, envs_mjx.make("nav1"))
    runner = trainer.init(jax.random.PRNGKey(0))
    evaluate = jax.jit(lambda r, k: trainer.evaluate(r, k, 100))
    before = evaluate(runner, jax.random.PRNGKey(1))
    runner, _ = jax.jit(lambda r: trainer.run(r, 30))(runner)
    after = evaluate(runner, jax.random.PRNGKey(1))
    assert float(before["success_rate"]) == 0.0
    assert float(after["success_rate"]) >= 0.9


def test_observation_statistics_are_saved_in_the_checkpointed_runner(tmp_path):
    trainer = make_onpolicy_trainer(TINY, envs_mjx.make("nav1"))
    runner = trainer.init(jax.random.PRNGKey(0))
    stats = runner.training_state.obs_stats.update(jnp.full((5, 2), 3.0))
    runner = runner.replace(training_state=runner.training_state.replace(obs_stats=stats))
    save_checkpoint(tmp_path, 1, {"runner": runner})
    restored = restore_checkpoint(tmp_path, {"runner": runner})["runner"]
    assert float(restored.training_state.obs_stats.count) == TINY.num_envs + 5
    for saved, loaded in zip(jax.tree.leaves(runner), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(saved, loaded)
    act = make_inference_fn(trainer.networks)
    obs = jnp.array([[-50.0, 0.0]])
    np.testing.assert_array_equal(act(trainer.policy_params(runner), obs), act(trainer.policy_params(restored), obs))
