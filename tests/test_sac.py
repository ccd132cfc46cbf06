"""SAC: the policy distribution, the losses on probe problems with known answers, target-network and
temperature updates, and the bootstrap rule (time limits bootstrap, terminations do not)."""

import dataclasses
import math

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from probe_envs import OneStep
from tasrl_jax.config import Config, ConfigError, SACConfig
from tasrl_jax.driver import seed_keys
from tasrl_jax.networks import (
    squashed_gaussian_log_prob,
    squashed_gaussian_mode,
    squashed_gaussian_sample,
)
from tasrl_jax.sac.losses import SACBatch, actor_loss, alpha_loss, critic_loss, polyak_update
from tasrl_jax.sac.networks import SACParams, make_critic_fn, make_inference_fn, make_sac_networks
from tasrl_jax.sac.trainer import default_target_entropy, make_trainer

KEY = jax.random.PRNGKey(0)


# --- the squashed Gaussian ---------------------------------------------------------------------------
def test_squashed_gaussian_density_integrates_to_one_on_an_asymmetric_box():
    low, high = np.array([-0.1]), np.array([0.3])
    mean, log_std = jnp.array([0.4]), jnp.array([-0.3])
    grid = jnp.linspace(-0.1, 0.3, 200_001)[1:-1, None]
    density = jnp.exp(squashed_gaussian_log_prob(grid, mean, log_std, low, high))
    integral = float(jnp.trapezoid(density, grid[:, 0]))
    assert integral == pytest.approx(1.0, abs=2e-3)


def test_squashed_gaussian_sample_log_prob_matches_density_and_stays_in_bounds():
    low, high = np.array([-1.0, -0.1]), np.array([1.0, 0.1])
    mean = jax.random.normal(KEY, (1000, 2))
    log_std = jnp.full((1000, 2), -0.5)
    action, log_prob = squashed_gaussian_sample(jax.random.PRNGKey(1), mean, log_std, low, high)
    assert action.shape == (1000, 2) and log_prob.shape == (1000,)
    assert bool(jnp.all((action >= low) & (action <= high)))
    # Away from the saturated edges the inverse is exact enough to compare the two formulas.
    inner = jnp.all(jnp.abs((action - (low + high) / 2) / ((high - low) / 2)) < 0.99, axis=-1)
    direct = squashed_gaussian_log_prob(action, mean, log_std, low, high)
    np.testing.assert_allclose(np.asarray(log_prob)[inner], np.asarray(direct)[inner], atol=1e-3)
    mode = squashed_gaussian_mode(mean, low, high)
    np.testing.assert_allclose(mode, (low + high) / 2 + (high - low) / 2 * np.tanh(mean), rtol=1e-6)


def test_twin_critics_are_independent_and_the_critic_fn_takes_their_minimum():
    networks = make_sac_networks(SACConfig(hidden_sizes=(16,)), 3, 2, [-1, -1], [1, 1])
    policy_params, critic_params = jax.jit(networks.init)(KEY)
    obs = jax.random.normal(jax.random.PRNGKey(2), (50, 3))
    action = jax.random.uniform(jax.random.PRNGKey(3), (50, 2), minval=-1, maxval=1)
    q = jax.jit(networks.q_values)(critic_params, obs, action)
    assert q.shape == (50, 2)
    assert float(jnp.max(jnp.abs(q[:, 0] - q[:, 1]))) > 1e-3  # separately initialised heads
    critic = jax.jit(make_critic_fn(networks))(SACParams(policy_params, critic_params), obs, action)
    np.testing.assert_array_equal(critic, jnp.min(q, axis=-1))
    kernels = [leaf for leaf in jax.tree.leaves(critic_params) if leaf.ndim == 3]
    assert kernels and all(leaf.shape[0] == 2 for leaf in kernels)  # one stacked set of weights per head


def test_critic_layer_norm_normalises_each_hidden_layer_of_the_critics_only():
    networks = make_sac_networks(SACConfig(hidden_sizes=(16, 8), critic_layer_norm=True), 3, 2, [-1, -1], [1, 1])
    policy_params, critic_params = networks.init(KEY)
    norms = critic_params["params"]["VmapMLP_0"]
    assert sorted(k for k in norms if k.startswith("LayerNorm")) == ["LayerNorm_0", "LayerNorm_1"]
    assert norms["LayerNorm_0"]["scale"].shape == (2, 16)  # one per twin head
    assert not any("LayerNorm" in str(path) for path, _ in jax.tree_util.tree_leaves_with_path(policy_params))
    # A normalised hidden layer is invariant to scaling its pre-activations: scaling the first kernel
    # and bias by 10 changes nothing downstream.
    scaled = jax.tree_util.tree_map_with_path(
        lambda path, x: x * 10.0 if "Dense_0" in str(path) else x, critic_params
    )
    obs = jax.random.normal(jax.random.PRNGKey(2), (20, 3))
    action = jax.random.uniform(jax.random.PRNGKey(3), (20, 2), minval=-1, maxval=1)
    np.testing.assert_allclose(
        networks.q_values(scaled, obs, action), networks.q_values(critic_params, obs, action), rtol=1e-3, atol=1e-4
    )
    plain = make_sac_networks(SACConfig(hidden_sizes=(16, 8)), 3, 2, [-1, -1], [1, 1])
    assert not any("LayerNorm" in str(path) for path, _ in jax.tree_util.tree_leaves_with_path(plain.init(KEY)[1]))


def test_inference_fn_is_deterministic_without_a_key_and_samples_with_one():
    networks = make_sac_networks(SACConfig(hidden_sizes=(16,)), 2, 2, [-1, -1], [1, 1])
    params = SACParams(*jax.jit(networks.init)(KEY))
    act = jax.jit(make_inference_fn(networks))
    obs = jnp.ones((4, 2))
    np.testing.assert_array_equal(act(params, obs, None), act(params, obs, None))
    a1, a2 = act(params, obs, jax.random.PRNGKey(1)), act(params, obs, jax.random.PRNGKey(2))
    assert not np.allclose(a1, a2)


# --- losses with hand-computable values ------------------------------------------------------------
def _zero(tree):
    return jax.tree.map(jnp.zeros_like, tree)


@pytest.fixture(scope="module")
def small_networks():
    networks = make_sac_networks(SACConfig(hidden_sizes=(8,)), 2, 2, [-1, -1], [1, 1])
    policy_params, critic_params = jax.jit(networks.init)(KEY)
    return networks, policy_params, critic_params


def _batch():
    obs = jax.random.normal(jax.random.PRNGKey(4), (6, 2))
    return SACBatch(
        obs=obs,
        action=jax.random.uniform(jax.random.PRNGKey(5), (6, 2), minval=-1, maxval=1),
        reward=jnp.array([1.0, -2.0, 0.5, 3.0, 0.0, -1.0]),
        next_obs=obs + 1.0,
        terminated=jnp.array([True, False, True, False, False, True]),
    )


def test_critic_target_is_reward_plus_discounted_soft_value_unless_terminated(small_networks):
    networks, policy_params, critic_params = small_networks
    batch, gamma, alpha, key = _batch(), 0.9, 0.3, jax.random.PRNGKey(6)
    # With all-zero critics Q ≡ 0, so y = r + γ (1 − terminated)(0 − α log π(a' | s')) and the loss is
    # 0.5 · mean(y²) over the batch and both heads.
    zero = _zero(critic_params)
    _, next_log_prob = jax.jit(networks.sample)(policy_params, batch.next_obs, key)
    target = batch.reward + gamma * (1.0 - batch.terminated) * (-alpha * next_log_prob)
    loss_fn = jax.jit(lambda c, t: critic_loss(c, t, policy_params, alpha, batch, key, networks, gamma))
    loss, aux = loss_fn(zero, zero)
    assert float(loss) == pytest.approx(float(0.5 * jnp.mean(target**2)), rel=1e-5)
    assert float(aux["target_mean"]) == pytest.approx(float(jnp.mean(target)), rel=1e-5)
    # No gradient flows into the target critics.
    grad = jax.jit(jax.grad(lambda t: loss_fn(zero, t)[0]))(zero)
    assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in jax.tree.leaves(grad))


def test_critic_target_without_entropy_backup_is_the_plain_discounted_reward(small_networks):
    networks, policy_params, critic_params = small_networks
    batch, gamma, alpha, key = _batch(), 0.9, 0.3, jax.random.PRNGKey(6)
    zero = _zero(critic_params)
    # Q ≡ 0 and no −α log π term: y = r exactly, whatever the temperature.
    loss, aux = critic_loss(zero, zero, policy_params, alpha, batch, key, networks, gamma, entropy_backup=False)
    assert float(aux["target_mean"]) == pytest.approx(float(jnp.mean(batch.reward)), rel=1e-6)
    assert float(loss) == pytest.approx(float(0.5 * jnp.mean(batch.reward**2)), rel=1e-5)
    with_backup = critic_loss(zero, zero, policy_params, alpha, batch, key, networks, gamma)[1]["target_mean"]
    assert float(with_backup) != pytest.approx(float(aux["target_mean"]))


def test_critic_target_bounds_clip_the_target_into_the_value_range(small_networks):
    networks, policy_params, critic_params = small_networks
    batch, gamma, alpha, key = _batch(), 0.9, 0.3, jax.random.PRNGKey(6)
    zero = _zero(critic_params)
    # Q ≡ 0, no entropy term: y = r = (1, −2, 0.5, 3, 0, −1), clipped into [0, 1] -> (1, 0, 0.5, 1, 0, 0).
    _, aux = critic_loss(zero, zero, policy_params, alpha, batch, key, networks, gamma, entropy_backup=False,
                         target_bounds=(0.0, 1.0))
    assert float(aux["target_mean"]) == pytest.approx(2.5 / 6, rel=1e-6)
    with pytest.raises(ConfigError, match="q_target_bounds"):
        SACConfig(q_target_bounds=(1.0, 0.0))


def test_actor_loss_is_alpha_log_prob_minus_min_q(small_networks):
    networks, policy_params, critic_params = small_networks
    obs, alpha, key = _batch().obs, 0.7, jax.random.PRNGKey(7)
    action, log_prob = jax.jit(networks.sample)(policy_params, obs, key)
    q = jnp.min(jax.jit(networks.q_values)(critic_params, obs, action), axis=-1)
    loss, returned_log_prob = jax.jit(lambda p, c: actor_loss(p, c, alpha, obs, key, networks))(policy_params,
                                                                                               critic_params)
    assert float(loss) == pytest.approx(float(jnp.mean(alpha * log_prob - q)), rel=1e-5)
    np.testing.assert_allclose(returned_log_prob, log_prob, rtol=1e-6)


def test_temperature_gradient_raises_alpha_below_the_target_entropy_and_lowers_it_above():
    log_prob = jnp.array([1.0, 2.0, 3.0])  # entropy estimate −mean log π = −2
    grad_low_target = jax.grad(alpha_loss)(jnp.log(0.5), log_prob, -5.0)  # entropy above target
    grad_high_target = jax.grad(alpha_loss)(jnp.log(0.5), log_prob, 1.0)  # entropy below target
    # Gradient descent: a positive gradient lowers log α.
    assert float(grad_low_target) == pytest.approx(0.5 * (-2.0 + 5.0))
    assert float(grad_high_target) == pytest.approx(0.5 * (-2.0 - 1.0))


def test_polyak_update_moves_targets_by_tau():
    target, online = {"w": jnp.array([0.0, 10.0])}, {"w": jnp.array([1.0, 0.0])}
    np.testing.assert_allclose(polyak_update(target, online, 0.005)["w"], [0.005, 9.95], rtol=1e-6)


# --- one SAC update step of the trainer ---------------------------------------------------------------
def _trainer(env, **sac):
    section = SACConfig(
        **{
            "hidden_sizes": (16, 16), "batch_size": 32, "buffer_capacity": 256, "warmup_iterations": 4,
            "num_iterations": 10, "log_every": 5, **sac,
        }
    )
    return make_trainer(Config(env="nav1", num_envs=8, task=section), "task", env=env)


@pytest.fixture(scope="module")
def update_case():
    trainer = _trainer(OneStep(terminal=True))
    runner = jax.jit(trainer.init)(KEY)
    new, metrics = jax.jit(trainer.update)(runner.training_state, runner.buffer, jax.random.PRNGKey(8))
    return trainer, runner, new, metrics


def test_update_moves_target_critics_by_tau_toward_the_new_critics(update_case):
    trainer, runner, new, _ = update_case
    old = runner.training_state
    tau = trainer.config.tau
    expected = jax.tree.map(lambda t, c: (1 - tau) * t + tau * c, old.target_critic_params, new.critic_params)
    for got, want in zip(jax.tree.leaves(new.target_critic_params), jax.tree.leaves(expected)):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    changed = [float(jnp.max(jnp.abs(a - b)))
               for a, b in zip(jax.tree.leaves(new.critic_params), jax.tree.leaves(old.critic_params))]
    assert max(changed) > 0 and int(new.gradient_steps) == 1


def test_update_moves_the_temperature_toward_the_target_entropy(update_case):
    trainer, runner, new, _ = update_case
    old = runner.training_state
    # The policy's entropy on the batch's observations (all 0 here), from many samples.
    obs = jnp.zeros((20_000, 1))
    _, log_prob = jax.jit(trainer.networks.sample)(old.policy_params, obs, jax.random.PRNGKey(9))
    entropy = -float(jnp.mean(log_prob))
    assert abs(entropy - trainer.target_entropy) > 0.2  # far enough from the target for a clear sign
    change = float(new.log_alpha - old.log_alpha)
    # Adam's first step is ±alpha_lr: α rises iff the entropy is below the target.
    assert change == pytest.approx(trainer.config.alpha_lr * np.sign(trainer.target_entropy - entropy), rel=1e-3)


def test_default_target_entropy_is_minus_action_size_in_the_normalised_box():
    import envs_mjx

    assert default_target_entropy(envs_mjx.make("nav1")) == pytest.approx(-2.0)

    class Small:
        action_size = 2
        action_low = np.array([-0.1, -0.1])
        action_high = np.array([0.1, 0.1])

    assert default_target_entropy(Small) == pytest.approx(-2.0 + 2 * math.log(0.1))


# --- probe problems trained end to end (auto-reset env -> buffer -> losses) ----------------------------
PROBE = dict(
    hidden_sizes=(32, 32), lr=1e-3, batch_size=64, discount=0.5, initial_alpha=1e-3, alpha_lr=1e-6,
    updates_per_iteration=4, num_iterations=300, buffer_capacity=4096,
    # 400 uniform actions: the policy soon samples only near its optimum, and Q is checked on [−1, 1].
    warmup_iterations=50,
)


def _train_probe(terminal: bool):
    trainer = _trainer(OneStep(terminal=terminal), **PROBE)
    runner, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(1))
    params = trainer.params(runner)
    obs = jnp.zeros((5, 1))
    actions = jnp.array([[-1.0], [-0.5], [0.0], [0.5], [1.0]])
    q = make_critic_fn(trainer.networks)(params, obs, actions)
    best = make_inference_fn(trainer.networks)(params, obs[:1], None)
    return runner, np.asarray(q), float(best[0, 0])


def test_bandit_policy_moves_to_the_best_action_and_q_learns_the_reward():
    runner, q, best = _train_probe(terminal=True)
    # Q*(0, a) = 1 − (a − 0.5)² exactly (every step terminates: no bootstrap).
    expected = 1.0 - (np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) - 0.5) ** 2
    np.testing.assert_allclose(q, expected, atol=0.1)
    assert best == pytest.approx(0.5, abs=0.05)
    assert not bool(jnp.any(runner.buffer.data.truncated[: int(runner.buffer.size)]))


def test_time_limit_truncation_bootstraps():
    runner, q, best = _train_probe(terminal=False)
    # Every step is a truncation to the same observation: Q*(0, a) = r(a) + γ / (1 − γ) with γ = 0.5
    # (the entropy term is ~α = 1e-3 small). Without bootstrapping Q would be r(a), ~1 lower.
    expected = 1.0 - (np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) - 0.5) ** 2 + 1.0
    np.testing.assert_allclose(q, expected, atol=0.15)
    assert best == pytest.approx(0.5, abs=0.05)
    data = runner.buffer.data
    assert bool(jnp.all(data.truncated[: int(runner.buffer.size)]))
    assert not bool(jnp.any(data.terminated[: int(runner.buffer.size)]))


def test_terminal_replay_keeps_the_terminated_transitions_and_mixes_them_into_each_batch():
    import envs_mjx
    from tasrl_jax.replay import replay_init, replay_sample

    nav1 = envs_mjx.make("nav1")  # a near-uniform policy hits a wall in a few % of its steps
    trainer = _trainer(nav1, terminal_fraction=0.25, terminal_capacity=64, buffer_capacity=4096)
    runner = jax.jit(lambda key: trainer.run(trainer.init(key), 40)[0])(KEY)
    main, terminal = runner.buffer, runner.terminal_buffer
    size, count = int(main.size), int(terminal.size)
    assert size == 44 * 8  # 4 warm-up + 40 iterations of 8 envs, nothing overwritten
    # The terminal buffer holds exactly the terminated transitions of the main one, in order.
    ended = np.asarray(main.data.terminated[:size])
    assert 0 < count == ended.sum() and bool(jnp.all(terminal.data.terminated[:count]))
    np.testing.assert_array_equal(terminal.data.obs[:count], main.data.obs[:size][ended])
    key = jax.random.PRNGKey(5)
    batch = trainer.sample_batch(main, terminal, key)
    assert batch.obs.shape == (32, 2)
    assert bool(jnp.all(batch.terminated[-8:])) and float(jnp.mean(main.data.terminated[:size])) < 0.25
    np.testing.assert_array_equal(batch.obs[:24], replay_sample(main, jax.random.split(key)[0], 32).obs[:24])
    # Before the first termination the whole batch is uniform over the main buffer.
    empty = replay_init(trainer.dummy_transition(), 64)
    np.testing.assert_array_equal(trainer.sample_batch(main, empty, key).obs,
                                  replay_sample(main, jax.random.split(key)[0], 32).obs)
    # terminal_fraction 0 (the default): no second buffer, and sampling is plain replay_sample.
    plain = _trainer(nav1, buffer_capacity=4096)
    plain_runner = jax.jit(plain.init)(KEY)
    assert type(plain_runner).__name__ == "Runner"  # the layout older checkpoints were written with
    np.testing.assert_array_equal(plain.sample_batch(main, None, key).obs, replay_sample(main, key, 32).obs)


def test_seeds_are_different_runs():

    config = Config(env="nav1", num_envs=8, num_seeds=3, task=SACConfig(hidden_sizes=(8,), buffer_capacity=64))
    keys, eval_roots = seed_keys(config)
    assert len({tuple(np.asarray(k)) for k in keys} | {tuple(np.asarray(k)) for k in eval_roots}) == 6
    networks = make_sac_networks(config.task, 2, 2, [-1, -1], [1, 1])
    params = jax.jit(jax.vmap(networks.init))(keys)
    flat = jax.vmap(lambda tree: jax.flatten_util.ravel_pytree(tree)[0])(params)
    assert not np.allclose(flat[0], flat[1]) and not np.allclose(flat[1], flat[2])
    # A different root seed gives different keys again.
    other, _ = seed_keys(dataclasses.replace(config, seed=1))
    assert not np.array_equal(other, keys)
