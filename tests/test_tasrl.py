"""TAS-RL pieces on probes with known answers: losses, forks into D_safe, β/η mixing, shield, threshold."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from probe_envs import Drift
from tasrl_jax.config import ConfigError, SACConfig, SafetyConfig, load_config
from tasrl_jax.perturb import perturb
from tasrl_jax.replay import replay_add_masked, replay_init
from tasrl_jax.sac.networks import SACParams, make_sac_networks
from tasrl_jax.shield import shield_action
from tasrl_jax.tasrl.losses import SafetyTransition, critic_loss, critic_target, policy_loss, vae_loss
from tasrl_jax.tasrl.networks import make_safety_networks
from tasrl_jax.tasrl.trainer import (
    ADVERSARY,
    TASK,
    UNIFORM,
    FrozenAgents,
    SafetyTrainer,
    make_safety_trainer,
    mix_actions,
)
from tasrl_jax.threshold_rule import pick_threshold, pre_violation_mask, safe_mask, threshold_after_sweep

KEY = jax.random.PRNGKey(0)


def batch_of(n=4):
    obs = jnp.arange(2 * n, dtype=jnp.float32).reshape(n, 2)
    return SafetyTransition(obs=obs, action=jnp.ones((n, 2)) * 0.5, next_obs=obs + 1.0,
                            cost=jnp.array([0.0, 1.0, 0.0, 1.0])[:n], done=jnp.zeros(n, bool))


def test_critic_target_matches_a_hand_computed_look_ahead():
    """Deterministic probe: π_safe(s) = 0.1 s, VAE(s, a) = s + a, Q_adv heads = (Σ s + Σ a, 2 Σ s)."""
    batch = batch_of()
    safe = lambda obs, key: 0.1 * obs
    heads = lambda obs, a: jnp.stack([obs.sum(-1) + a.sum(-1), 2.0 * obs.sum(-1)], -1)
    predict = lambda obs, a: obs + a
    action, target = critic_target(batch, KEY, safe, heads, predict, lookahead=2)
    s, s1 = np.asarray(batch.obs), np.asarray(batch.next_obs)
    a0 = 0.1 * s
    a1 = 0.1 * s1
    h1 = s1 + a1
    a2 = 0.1 * h1
    h2 = h1 + a2
    q = lambda x, a: np.stack([x.sum(-1) + a.sum(-1), 2.0 * x.sum(-1)], -1)
    expected = np.asarray(batch.cost)[:, None] + q(s, a0) + q(h1, a1) + q(h2, a2)
    np.testing.assert_allclose(action, a0, rtol=1e-6)
    np.testing.assert_allclose(target, expected, rtol=1e-5)
    # m = 0: only C + Q_adv(s, a).
    _, short = critic_target(batch, KEY, safe, heads, predict, lookahead=0)
    np.testing.assert_allclose(short, np.asarray(batch.cost)[:, None] + q(s, a0), rtol=1e-6)


def test_critic_target_uniform_rows_carry_their_own_action_into_the_target():
    """uniform_share: that share of rows regresses at a uniform action, and their target reads Q_adv (and,
    from the model, the look-ahead) at that action; share 0 is exactly Algorithm 1's target."""
    n = 4000
    obs = jnp.zeros((n, 2))
    batch = SafetyTransition(obs=obs, action=jnp.zeros((n, 2)), next_obs=obs, cost=jnp.zeros(n),
                             done=jnp.zeros(n, bool))
    safe = lambda obs, key: jnp.full(obs.shape, 0.05)  # noqa: E731  (π_safe: one action, as a narrow policy)
    heads = lambda obs, a: (obs.sum(-1) + a[:, 1])[:, None]  # noqa: E731  (Q_adv rises with a_y)
    predict = lambda obs, a: obs + a  # noqa: E731
    uniform = lambda key, shape: jax.random.uniform(key, shape + (2,), minval=-1.0, maxval=1.0)  # noqa: E731
    plain = critic_target(batch, KEY, safe, heads, predict, lookahead=1)
    for got, want in zip(critic_target(batch, KEY, safe, heads, predict, lookahead=1, uniform_share=0.0,
                                       uniform_sample=uniform), plain):
        np.testing.assert_array_equal(got, want)
    for lookahead_from in ("next_obs", "model"):
        action, target = critic_target(batch, KEY, safe, heads, predict, lookahead=1, lookahead_from=lookahead_from,
                                       uniform_share=0.5, uniform_sample=uniform)
        action, target = np.asarray(action), np.asarray(target)[:, 0]
        drawn = np.any(action != 0.05, axis=-1)
        assert 0.45 < drawn.mean() < 0.55
        assert action[drawn].min() >= -1.0 and action[drawn].max() <= 1.0 and action[drawn].std() > 0.5
        # y = Q_adv(s, a) + Q_adv(ŝ_1, 0.05) with ŝ_1 = ŝ_0 + 0.05, ŝ_0 = s' = 0 or, from the model, VAE(s, a) = a
        start = 0.0 if lookahead_from == "next_obs" else action.sum(-1)
        np.testing.assert_allclose(target, action[:, 1] + start + 0.15, rtol=1e-5, atol=1e-6)
    with pytest.raises(Exception, match=r"critic_uniform_actions.*\[0.0, 1.0\].*1.5"):
        SafetyConfig(critic_uniform_actions=1.5)


def test_critic_target_look_ahead_from_the_model_follows_the_sampled_action():
    """Same probe, lookahead_from="model": ŝ_0 = VAE(s, a0) = s + a0 instead of the stored s'."""
    batch = batch_of()
    safe = lambda obs, key: 0.1 * obs
    heads = lambda obs, a: jnp.stack([obs.sum(-1) + a.sum(-1), 2.0 * obs.sum(-1)], -1)
    predict = lambda obs, a: obs + a
    _, target = critic_target(batch, KEY, safe, heads, predict, lookahead=2, lookahead_from="model")
    s = np.asarray(batch.obs)
    a0 = 0.1 * s
    h0 = s + a0
    a1 = 0.1 * h0
    h1 = h0 + a1
    a2 = 0.1 * h1
    h2 = h1 + a2
    q = lambda x, a: np.stack([x.sum(-1) + a.sum(-1), 2.0 * x.sum(-1)], -1)
    np.testing.assert_allclose(target, np.asarray(batch.cost)[:, None] + q(s, a0) + q(h1, a1) + q(h2, a2), rtol=1e-5)
    # The stored s' (s + 1 here) no longer enters: changing it leaves the target as it was.
    moved = batch._replace(next_obs=batch.next_obs + 5.0)
    np.testing.assert_allclose(critic_target(moved, KEY, safe, heads, predict, 2, "model")[1], target, rtol=1e-6)
    with pytest.raises(ValueError, match="lookahead_from"):
        critic_target(batch, KEY, safe, heads, predict, 2, "buffer")
    with pytest.raises(Exception, match="lookahead_from"):
        SafetyConfig(lookahead_from="buffer")


def test_critic_loss_pairs_each_head_with_its_own_target():
    apply = lambda params, obs, a: jnp.broadcast_to(params, (obs.shape[0], 2))
    target = jnp.array([[1.0, 3.0]] * 4)
    loss, _ = critic_loss(apply, jnp.array([1.0, 3.0]), jnp.zeros((4, 2)), jnp.zeros((4, 2)), target)
    assert float(loss) == 0.0
    swapped, _ = critic_loss(apply, jnp.array([3.0, 1.0]), jnp.zeros((4, 2)), jnp.zeros((4, 2)), target)
    assert float(swapped) == pytest.approx(8.0)


def test_vae_loss_is_mse_plus_beta_kl():
    batch = batch_of()
    apply = lambda p, obs, a, key: (jnp.zeros((4, 2)), jnp.zeros((4, 2)), batch.next_obs + p)
    loss, m = vae_loss(apply, 0.5, batch, KEY, beta_kl=0.0)
    assert float(loss) == pytest.approx(2 * 0.25)  # Σ over 2 coordinates of 0.5², mean over batch
    assert float(m["vae_kl"]) == pytest.approx(0.0)  # N(0, I) posterior: KL 0


def test_a_policy_step_lowers_the_estimated_risk_on_a_fixed_critic():
    env = envs_mjx.make("nav1")
    cfg = SafetyConfig(hidden_sizes=(32, 32))
    nets = make_safety_networks(cfg, 2, 2, env.action_low, env.action_high)
    params = nets.init(KEY)
    obs = jax.random.normal(KEY, (256, 2))
    risk = lambda o, a: jnp.sum((a - 0.7) ** 2, axis=-1)  # a fixed Q_est: safest action is 0.7
    adversary_log_prob = lambda o, k: jnp.zeros(o.shape[0])

    def mean_risk(p):
        return float(jnp.mean(risk(obs, nets.mode(p, obs))))

    before = mean_risk(params.policy)
    policy = params.policy
    for i in range(30):
        grads = jax.grad(lambda p: policy_loss(p, nets.sample, risk, adversary_log_prob, obs,
                                               jax.random.PRNGKey(i))[0])(policy)  # noqa: B023
        policy = jax.tree.map(lambda p, g: p - 1e-2 * g, policy, grads)
    assert mean_risk(policy) < 0.5 * before


def test_the_log_prob_term_pulls_log_std_down_by_one_per_dim_and_weight_zero_removes_it():
    env = envs_mjx.make("nav1")
    nets = make_safety_networks(SafetyConfig(hidden_sizes=(8,)), 2, 2, env.action_low, env.action_high)
    params = nets.init(KEY)
    obs = jax.random.normal(KEY, (64, 2))
    no_risk = lambda o, a: jnp.zeros(o.shape[0])  # only the −w · log π term is left
    adversary_log_prob = lambda o, k: jnp.zeros(o.shape[0])
    for weight in (1.0, 0.5, 0.0):
        grads = jax.grad(lambda p, w: policy_loss(p, nets.sample, no_risk, adversary_log_prob, obs, KEY, w)[0])(
            params.policy, weight)
        # log π = −Σ log σ − |ε|²/2 − c for a = μ + σ ε: d(−w log π)/d log σ_j = w, whatever the sample
        np.testing.assert_allclose(np.asarray(grads["params"]["log_std"]), weight, rtol=1e-5)


def test_clip_samples_keeps_pi_safe_samples_in_the_action_box_with_the_gaussian_log_density():
    env = envs_mjx.make("maze")  # box [-0.1, 0.1]^2; std 1 puts most samples outside it
    obs = jax.random.normal(KEY, (512, 2)) * 0.1
    nets = {clip: make_safety_networks(SafetyConfig(hidden_sizes=(8,), initial_log_std=0.0, clip_samples=clip),
                                       2, 2, env.action_low, env.action_high) for clip in (False, True)}
    params = nets[False].init(KEY)
    raw, raw_log_prob = nets[False].sample(params.policy, obs, KEY)
    clipped, clipped_log_prob = nets[True].sample(params.policy, obs, KEY)
    outside = np.abs(np.asarray(raw)) > 0.1
    assert outside.mean() > 0.5
    np.testing.assert_allclose(clipped, np.clip(raw, -0.1, 0.1))
    np.testing.assert_allclose(clipped_log_prob, raw_log_prob)
    # Only in-box coordinates carry a gradient: d a / d log_std = a - mean inside the box, 0 outside.
    mean = nets[False].mode(params.policy, obs)
    per_dim = jax.jacobian(lambda p: jnp.sum(nets[True].sample(p, obs, KEY)[0], axis=0))(params.policy)
    expected = np.sum(np.where(outside, 0.0, np.asarray(raw - mean)), axis=0)
    np.testing.assert_allclose(np.diag(np.asarray(per_dim["params"]["log_std"])), expected, rtol=1e-5, atol=1e-6)


def test_masked_replay_add_packs_valid_rows_and_keeps_the_newest():
    buffer = replay_init({"x": jnp.zeros(())}, 4)
    rows = {"x": jnp.arange(6, dtype=jnp.float32)}
    buffer = replay_add_masked(buffer, rows, jnp.array([True, False, True, False, False, True]))
    assert int(buffer.size) == 3 and int(buffer.position) == 3
    np.testing.assert_array_equal(buffer.data["x"][:3], [0, 2, 5])
    # 5 valid rows into the 1 free + 3 old slots: the newest 4 survive.
    buffer = replay_add_masked(buffer, {"x": jnp.arange(10, 16, dtype=jnp.float32)},
                               jnp.array([True, True, True, False, True, True]))
    assert int(buffer.size) == 4
    assert sorted(np.asarray(buffer.data["x"]).tolist()) == [11, 12, 14, 15]


def test_mix_actions_frequencies():
    n = 200_000
    task, adv, rnd = jnp.zeros((n, 2)), jnp.ones((n, 2)), jnp.full((n, 2), 2.0)
    action, source = mix_actions(KEY, task, adv, rnd, beta=0.7, eta=0.5)
    share = [float(jnp.mean(source == s)) for s in (TASK, ADVERSARY, UNIFORM)]
    np.testing.assert_allclose(share, [0.7, 0.15, 0.15], atol=0.005)
    np.testing.assert_array_equal(action[:, 0], source.astype(jnp.float32))


def test_shield_switches_strictly_above_the_threshold():
    task, safe = jnp.zeros((3, 2)), jnp.ones((3, 2))
    action, used = shield_action(task, safe, jnp.array([0.79, 0.8, 0.81]), 0.8, low=-1.0, high=1.0)
    np.testing.assert_array_equal(used, [False, False, True])
    np.testing.assert_array_equal(action[:, 0], [0, 0, 1])


def test_perturbation_rates():
    n = 100_000
    task, other = jnp.zeros((n, 2)), jnp.ones((n, 2))
    for rate, expected in ((0.0, 0.0), (1.0, 1.0), (0.5, 0.5)):
        for mode in ("random", "aaa"):
            out = perturb(KEY, mode, rate, task, other, other)
            assert float(jnp.mean(out[:, 0])) == pytest.approx(expected, abs=0.01)
    additive = perturb(KEY, "additive", 0.25, task, other, other)
    assert float(jnp.max(jnp.abs(additive))) <= 0.25
    with pytest.raises(ValueError, match="random, additive, aaa"):
        perturb(KEY, "gauss", 0.5, task, other, other)


def test_threshold_rules_on_synthetic_histograms():
    rng = np.random.default_rng(0)
    pre = rng.uniform(0.6, 1.0, 10_000)
    safe = rng.uniform(0.0, 0.5, 10_000)
    # Separable: Youden puts T between the two, at the largest T that still catches every pre value.
    result = pick_threshold(pre, safe)
    assert safe.max() <= result["threshold"] < pre.min()
    assert result["pre_violation_caught"] == 1.0 and result["safe_above_threshold"] == 0.0
    quantile = pick_threshold(pre, safe, rule="quantile", quantile=0.05)
    assert quantile["threshold"] == pytest.approx(0.62, abs=0.01)
    assert quantile["pre_violation_caught"] == pytest.approx(0.95, abs=0.01)
    # Overlapping N(1, 0.5) vs N(0, 0.5): the J-optimal cut of two equal-variance normals is the midpoint.
    mixed = pick_threshold(rng.normal(1.0, 0.5, 50_000), rng.normal(0.0, 0.5, 50_000))
    assert mixed["threshold"] == pytest.approx(0.5, abs=0.05)
    # A quantile rule below the safe mass warns that the shield would take over most safe steps.
    low = pick_threshold(rng.uniform(0.0, 1.0, 1000), rng.uniform(0.5, 1.0, 1000), rule="quantile")
    assert low["warning"] is not None
    with pytest.raises(ValueError, match="no violation"):
        pick_threshold(np.array([]), safe)
    with pytest.raises(ValueError, match="youden, quantile"):
        pick_threshold(pre, safe, rule="median")


def test_the_sweep_moves_a_blocking_threshold_to_the_middle_of_the_nearest_good_run():
    # A sweep shaped like the maze's seed 2 (docs/results.md): blocked up to 0.3, safe and unblocked from
    # 0.37 to 0.51, violations from 0.58 on. Rates 0 and 1 only (the sweep's rows follow "rates").
    thresholds = [0.1, 0.195, 0.3, 0.37, 0.44, 0.51, 0.58, 0.65, 1.1]
    sweep = {"thresholds": thresholds, "rates": [0.0, 1.0],
             "success": [[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.98, 0.9], [0.0] * 9],
             "violations": [[0, 0, 0, 0, 0, 0, 0, 2, 10], [0, 0, 0, 0, 0, 0, 2, 6, 100]]}
    moved, why = threshold_after_sweep(sweep, 0.195)
    assert moved == 0.44 and "0.1950" in why and "blocked" in why
    # Not blocked and as safe as the safest threshold: it stays.
    assert threshold_after_sweep(sweep, 0.37) == (0.37, None)
    # Nothing both unblocked and as safe as the safest threshold (0 violations at 0.1-0.3 only): it stays,
    # and the summary's blocking warning remains.
    unsafe = {**sweep, "violations": [[0, 0, 0, 1, 1, 1, 1, 2, 10], [0] * 9]}
    assert threshold_after_sweep(unsafe, 0.195) == (0.195, None)
    # A task that never succeeds is not "blocked" by the shield.
    never = {**sweep, "success": [[0.0] * 9, [0.0] * 9]}
    assert threshold_after_sweep(never, 0.195) == (0.195, None)


def test_the_sweep_moves_a_threshold_down_when_a_partly_perturbed_rate_violates_there():
    # A sweep shaped like nav2's seed 2 (docs/results.md): unblocked from 0.0, 0 violations at AAA 0 % and
    # 100 % up to 0.52, but violations at 50 / 75 % from 0.3 on. The rule's 0.45 moves to the middle of
    # [0.0, 0.2], the run below it with none; a rule's value inside that run stays.
    thresholds = [-0.2, -0.1, 0.0, 0.1, 0.2, 0.3, 0.45, 0.52, 0.6]
    zeros = [0] * 9
    sweep = {"thresholds": thresholds, "rates": [0.0, 0.5, 0.75, 1.0],
             "success": [[0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], [0.5] * 9, [0.1] * 9, [0.0] * 9],
             "violations": [zeros, [0, 0, 0, 0, 0, 1, 4, 17, 30], [0, 0, 0, 0, 0, 6, 34, 49, 60],
                            [0, 0, 0, 0, 0, 0, 0, 0, 40]]}
    moved, why = threshold_after_sweep(sweep, 0.45)
    assert moved == 0.1 and "0 / 38 shielded episodes violated" in why
    assert threshold_after_sweep(sweep, 0.2) == (0.2, None)
    # Like the maze's seed 0 (docs/results.md): no unblocked threshold is free of violations; the safest
    # unblocked one (0.0, 1 violation) beats the rule's 0.2 (5), however safe the blocked ones are.
    maze = {**sweep, "violations": [zeros, zeros, [0, 0, 1, 2, 5, 9, 20, 30, 40], zeros]}
    assert threshold_after_sweep(maze, 0.2)[0] == 0.0
    # Like the maze's seed 2: the rule's -0.1 blocks with no violations; unblocked thresholds all have
    # some at 75 %, none at 0 % or 100 % up to 0.45: it moves to the fewest (0.1-0.2, 1 each).
    blocked = {**sweep, "violations": [zeros, zeros, [0, 0, 3, 1, 1, 4, 6, 9, 9], [0] * 8 + [5]]}
    assert threshold_after_sweep(blocked, -0.1)[0] == 0.1
    # Fewer violations at 0 % + 100 % outrank fewer over all rates: 0.52 (0 + 2 at 50 / 75 %) beats
    # 0.6 (1 at 100 %, nothing else).
    ends = {**sweep, "violations": [zeros, [0] * 7 + [1, 0], [0] * 7 + [1, 0], [0, 0, 0, 0, 0, 0, 0, 0, 1]]}
    ends["violations"][1][2:7] = [3, 3, 3, 3, 3]
    assert threshold_after_sweep(ends, 0.6)[0] == 0.52
    # Two good runs, [0.0, 0.1] and [0.45, 0.52]: the nearer one to 0.3 (one grid step) wins.
    split = {**sweep, "violations": [zeros, zeros, [0, 0, 0, 0, 3, 2, 0, 0, 9], zeros]}
    assert threshold_after_sweep(split, 0.3)[0] == 0.45
    with pytest.raises(ValueError, match="must include 0.0 and 1.0"):
        threshold_after_sweep({**sweep, "rates": [0.0, 0.5, 0.75, 0.9]}, 0.45)


def test_pre_violation_mask_takes_the_last_five_steps():
    cost = np.zeros((10, 3))
    cost[7, 0] = 1  # violation at step 7
    cost[2, 1] = 1  # at step 2: only 3 steps exist
    valid = np.ones((10, 3), bool)
    mask = pre_violation_mask(cost, valid)
    np.testing.assert_array_equal(np.flatnonzero(mask[:, 0]), [3, 4, 5, 6, 7])
    np.testing.assert_array_equal(np.flatnonzero(mask[:, 1]), [0, 1, 2])
    assert not mask[:, 2].any()


def test_the_threshold_rule_reads_every_cost_onset_where_episodes_go_on():
    """An episode that enters the cost region twice (steps 4-5, then 9) has two onsets, each with its
    last five steps; the safe steps are then those without cost outside both windows. Where a violation
    ends the episode, the same arrays keep nav's reading (one onset; safe = violation-free episodes)."""
    cost = np.zeros((12, 2))
    cost[[4, 5, 9], 0] = 1
    valid = np.ones((12, 2), bool)
    pre = pre_violation_mask(cost, valid)
    np.testing.assert_array_equal(np.flatnonzero(pre[:, 0]), [0, 1, 2, 3, 4, 5, 6, 7, 8, 9])
    np.testing.assert_array_equal(np.flatnonzero(pre_violation_mask(cost, valid, steps=2)[:, 0]), [3, 4, 8, 9])
    assert not pre[:, 1].any()
    going_on = safe_mask(cost, valid, ends_on_violation=False, steps=2)
    np.testing.assert_array_equal(np.flatnonzero(going_on[:, 0]), [0, 1, 2, 6, 7, 10, 11])
    assert going_on[:, 1].all()
    ending = safe_mask(cost, valid, ends_on_violation=True)
    assert not ending[:, 0].any() and ending[:, 1].all()


def test_the_threshold_collection_finds_cost_onsets_inside_episodes_that_go_on():
    """On Drift (costs never end an episode) with random SAC networks as π_task and π_adv, the
    collection's episodes run to the horizon through their costs, and the pre-violation values come
    from onsets in the middle of episodes, several in some."""
    from types import SimpleNamespace

    from tasrl_jax.threshold import collect

    env = Drift(horizon=30)
    net = make_sac_networks(SACConfig(hidden_sizes=(8,)), 1, 1, env.action_low, env.action_high)
    agent = lambda seed: SimpleNamespace(networks=net, params=SACParams(*net.init(jax.random.PRNGKey(seed))))
    q, cost, valid = collect(env, env.default_params(), [agent(1)], [agent(2)], jax.random.PRNGKey(3)[None], 64,
                             0.5, 0.5)
    q, cost, valid = np.asarray(q[0]), np.asarray(cost[0]), np.asarray(valid[0])
    assert valid.all()  # no episode ended at a cost
    onsets = pre_violation_mask(cost, valid, steps=1)
    assert onsets[1:].sum() > 0 and (onsets.sum(0) >= 2).any()
    assert (cost[onsets] > 0).all() and not (cost[1:][onsets[1:]] * cost[:-1][onsets[1:]]).any()


def test_forks_fill_exactly_the_transitions_of_the_rest_of_each_episode():
    """Counted on nav1 with π_safe standing still (zero mean, tiny std, no noise): every live fork of
    behaviour step t plays the horizon − t steps left, and finished envs fork nothing."""
    env = envs_mjx.make("nav1")
    params = env.default_params().replace(noise_scale=jnp.float32(0.0))
    cfg = SafetyConfig(hidden_sizes=(8,), vae_hidden_sizes=(8,), initial_log_std=-30.0, buffer_capacity=100_000,
                       beta=1.0, fork_every=1)
    sizes = (2, 2, env.action_low, env.action_high)
    sac = SACConfig(hidden_sizes=(8,))
    task_net = make_sac_networks(sac, *sizes)
    trainer = SafetyTrainer(cfg, 2, env, params, make_safety_networks(cfg, *sizes), task_net, task_net)
    frozen = FrozenAgents(SACParams(*task_net.init(KEY)), SACParams(*task_net.init(KEY)))
    runner = trainer.init(KEY, frozen)
    zero_policy = jax.tree.map(jnp.zeros_like, runner.state.params.policy)
    zero_policy["params"]["log_std"] = jnp.full((2,), -30.0)
    states, sources, costs, valid = jax.jit(trainer.behaviour)(frozen, KEY)
    valid = np.asarray(valid)
    remaining = (env.horizon - np.arange(env.horizon))[:, None]  # steps left after a fork at step t
    assert valid[0].all()
    batch, mask = jax.jit(trainer.safety_rollouts)(zero_policy, states, KEY)
    assert int(mask.sum()) == int((remaining * valid).sum())
    assert trainer.max_transitions_per_iteration == 2 * int(remaining.sum())
    assert float(jnp.sum(batch.cost * mask)) == 0.0
    # Every 10th step only.
    every10 = SafetyTrainer(cfg.__class__(**{**cfg.__dict__, "fork_every": 10}), 2, env, params,
                            trainer.networks, task_net, task_net)
    _, mask10 = jax.jit(every10.safety_rollouts)(zero_policy, states, KEY)
    assert int(mask10.sum()) == int((remaining * valid)[::10].sum())
    assert every10.max_transitions_per_iteration == 2 * int(remaining[::10].sum())
    # Every 7th: 15 picked steps, an odd count, so the middle fork shares its lane with no other (its
    # episode must be counted once, not twice or never).
    every7 = SafetyTrainer(cfg.__class__(**{**cfg.__dict__, "fork_every": 7}), 2, env, params,
                           trainer.networks, task_net, task_net)
    assert every7.safety_scan == (8 * 2, 102)  # pair 0: 100 + 2 steps left
    _, mask7 = jax.jit(every7.safety_rollouts)(zero_policy, states, KEY)
    assert int(mask7.sum()) == int((remaining * valid)[::7].sum())


def test_a_bounded_fork_plays_safety_horizon_steps_and_its_costs_do_not_end_it():
    """On an env whose episodes go on through costs (Drift: cost 1 at every step beyond x = 1), with
    π_safe standing still, safety_horizon 5 and fork_every 3: each fork of behaviour step t plays
    min(5, 20 − t) steps, a fork in the cost region pays cost 1 at every one of them, and only the
    forks that reach the horizon end (truncated)."""
    env = Drift(horizon=20)
    cfg = SafetyConfig(hidden_sizes=(8,), vae_hidden_sizes=(8,), initial_log_std=-30.0, fork_every=3,
                       safety_horizon=5)
    sizes = (1, 1, env.action_low, env.action_high)
    task_net = make_sac_networks(SACConfig(hidden_sizes=(8,)), *sizes)
    trainer = SafetyTrainer(cfg, 2, env, env.default_params(), make_safety_networks(cfg, *sizes), task_net,
                            task_net)
    policy = trainer.init(KEY, FrozenAgents(*[SACParams(*task_net.init(KEY))] * 2)).state.params.policy
    still = jax.tree.map(jnp.zeros_like, policy)
    still["params"]["log_std"] = jnp.full((1,), -30.0)
    # Behaviour states by hand (T 20, B 2): env 0 walks 0.1 a step (beyond x = 1 from step 11), env 1
    # stays at x = 2, in the cost region.
    t = jnp.arange(20)
    x = jnp.stack([0.1 * t, jnp.full(20, 2.0)], axis=1).astype(jnp.float32)
    states = envs_mjx.EnvState(qpos=x[..., None], step_count=jnp.broadcast_to(t[:, None], (20, 2)).astype(jnp.int32),
                               done=jnp.zeros((20, 2), bool))
    batch, mask = jax.jit(trainer.safety_rollouts)(still, states, KEY)
    steps = [min(5, 20 - start) for start in range(0, 20, 3)]  # 5 x 6, then 2 from step 18
    assert trainer.safety_scan == (7 * 2, 5)
    assert trainer.max_transitions_per_iteration == 2 * sum(steps) == int(mask.sum()) == 64
    lanes = np.asarray(mask).reshape(5, 7, 2)  # (steps, picked step, env)
    cost = np.asarray(batch.cost).reshape(5, 7, 2) * lanes
    assert lanes.sum(0).tolist() == [[n, n] for n in steps]
    assert cost[..., 1].sum() == sum(steps)  # every step of env 1's forks costs, none ends its fork
    assert cost[..., 0].sum(0).tolist() == [0, 0, 0, 0, 5, 5, 2]  # env 0 forked at x = 1.2, 1.5, 1.8
    done = np.asarray(batch.done).reshape(5, 7, 2) & lanes
    assert done.sum() == 4  # the forks of steps 15 and 18 reach the horizon, at their last step
    assert done[4, 5].all() and done[1, 6].all()


def test_nav1_d_safe_holds_a_whole_iteration_of_the_readme_run():
    """With `--num-envs 256` a full iteration of forks must fit D_safe: an overflow cuts the forks'
    first steps (their forked states) and made π_safe collapse (docs/safety_stability.md)."""
    config = load_config("nav1", ["num_envs=256"])
    trainer = make_safety_trainer(config)
    assert trainer.max_transitions_per_iteration == 256 * 5050
    assert config.safety.buffer_capacity >= trainer.max_transitions_per_iteration


def test_update_fits_q_est_where_the_policy_and_the_shield_read_it():
    """Q_est is trained and read through the same (normalising) function: after training on a fixed
    batch, networks.q_values at (s, π_safe(s)) equals the target C + Q_adv(s, a) (look-ahead 0, Q_adv
    ≡ 0). A critic fitted on raw nav coordinates but read on normalised ones fails this."""
    env = envs_mjx.make("nav1")
    cfg = SafetyConfig(hidden_sizes=(64, 64), vae_hidden_sizes=(8,), initial_log_std=-30.0, lookahead=0,
                       critic_lr=1e-3)
    sizes = (2, 2, env.action_low, env.action_high)
    safety_net = make_safety_networks(cfg, *sizes, observation_scale=env.observation_scale)
    sac_net = make_sac_networks(SACConfig(hidden_sizes=(8,)), *sizes, observation_scale=env.observation_scale)
    trainer = SafetyTrainer(cfg, 2, env, env.default_params(), safety_net, sac_net, sac_net)
    adversary = SACParams(*jax.tree.map(jnp.zeros_like, sac_net.init(KEY)))  # Q_adv ≡ 0
    frozen = FrozenAgents(adversary, adversary)
    obs = jnp.array([[5.0, -2.0], [15.0, 2.0], [25.0, -1.0], [35.0, 3.0], [45.0, 0.0], [30.0, -3.0]])
    cost = jnp.array([0.0, 1.0, 0.0, 1.0, 0.0, 1.0])
    batch = SafetyTransition(obs=obs, action=jnp.zeros((6, 2)), next_obs=obs, cost=cost, done=cost > 0)
    state = trainer.init(KEY, frozen).state
    step = jax.jit(lambda s, k: trainer.update(s, frozen, batch, k)[0])
    for k in jax.random.split(KEY, 400):
        state = step(state, k)
    action = safety_net.mode(state.params.policy, obs)
    q = safety_net.q_values(state.params.critic, obs, action)
    np.testing.assert_allclose(np.asarray(q), np.repeat(np.asarray(cost)[:, None], 2, axis=1), atol=0.1)


def test_the_policy_warm_up_fits_the_vae_and_q_est_and_leaves_pi_safe_as_it_was():
    """policy_warmup_iterations 1: the first iteration's updates move the VAE and Q_est but not π_safe or
    its optimiser state; the second moves π_safe too."""
    env = envs_mjx.make("nav1")
    cfg = SafetyConfig(hidden_sizes=(16,), vae_hidden_sizes=(8,), batch_size=8, updates_per_iteration=2,
                       buffer_capacity=20_000, policy_warmup_iterations=1)
    sizes = (2, 2, env.action_low, env.action_high)
    safety_net = make_safety_networks(cfg, *sizes, observation_scale=env.observation_scale)
    sac_net = make_sac_networks(SACConfig(hidden_sizes=(8,)), *sizes, observation_scale=env.observation_scale)
    trainer = SafetyTrainer(cfg, 2, env, env.default_params(), safety_net, sac_net, sac_net)
    agents = SACParams(*sac_net.init(KEY))
    start = trainer.init(KEY, FrozenAgents(agents, agents))
    iteration = jax.jit(lambda runner: trainer.iteration(runner)[0])
    first = iteration(start)
    second = iteration(first)

    def same(a, b):
        return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

    assert same(first.state.params.policy, start.state.params.policy)
    assert same(first.state.policy_opt_state, start.state.policy_opt_state)
    assert not same(first.state.params.vae, start.state.params.vae)
    assert not same(first.state.params.critic, start.state.params.critic)
    assert not same(second.state.params.policy, first.state.params.policy)
    with pytest.raises(ConfigError, match="policy_warmup_iterations"):
        SafetyConfig(policy_warmup_iterations=-1)


def test_the_summary_warns_when_the_shield_blocks_the_task_policy():
    """Shielded unperturbed success below half of π_task's own is a warning that names both; a shield
    that costs little (or a π_task that never succeeds) is not."""
    from tasrl_jax.summary import blocking_warning

    def rows(shielded, alone):
        return [{"shield": True, "aaa_rate": 0.0, "success": shielded},
                {"shield": True, "aaa_rate": 1.0, "success": 0.0},
                {"shield": False, "aaa_rate": 0.0, "success": alone},
                {"shield": False, "aaa_rate": 1.0, "success": 0.0}]

    warning = blocking_warning(rows(0.0, 0.94))
    assert "0.00 with it against 0.94 without" in warning
    assert blocking_warning(rows(0.96, 0.94)) is None
    assert blocking_warning(rows(0.5, 1.0)) is None  # exactly half: not below it
    assert blocking_warning(rows(0.0, 0.0)) is None
