"""The threshold tool: Q_adv before violations -> T_shield, and the sensitivity sweep around it.

    python -m tasrl_jax.threshold --env nav1 nav2 maze          # runs/<env>/ of each, one call

For each run folder (adversary/ and task/ trained; safety/ optional) it
  1. plays `episodes` (1000) episodes in parallel, half with Algorithm 1's behaviour mixture (π_task
     with probability β, else π_adv with probability η, else uniform) and half driven by π_adv alone
     (so that violations are observed even where the mixture rarely violates: on nav1 it did in 4-8
     of 1000 episodes), and records Q_adv(s, a) of every step;
  2. keeps the values of the last 5 steps before each violation ("pre-violation") and those of every
     step of the episodes without a violation ("safe");
  3. picks T_shield by the rule (tasrl_jax.threshold_rule), saves the values (threshold_values.npz),
     the histogram (threshold_hist.png, the paper's Fig. 1) and threshold.json;
  4. once safety/ is trained, sweeps T_shield and draws violations and return of the shielded π_task
     under AAA at 0, 25, 50, 75 and 100 % against it (threshold_sensitivity.png / .json;
     `run_sensitivity`), and checks T_shield on that sweep (`threshold_rule.threshold_after_sweep`).

T_shield depends on Q_adv alone, so the pipeline picks it before training π_safe (whose training-time
evaluation then uses it) and draws the sensitivity sweep after. threshold.json keeps both values:
"histogram_threshold" (the rule's) and "threshold" (the one in use: the rule's until the sweep moves
it, with the reason in "moved"), with both shares at it; a safe share above one half is a warning.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import envs_mjx
from envs_mjx.render import save_figure
from tasrl_jax import ahead, distributed
from tasrl_jax.checkpoint import write_json_atomic
from tasrl_jax.evaluate import run_episodes
from tasrl_jax.runs import RunLayout, load_policy, load_run_config, load_safety, read_threshold
from tasrl_jax.shield import agents_shielded_policy
from tasrl_jax.tasrl.trainer import mix_actions
from tasrl_jax.threshold_rule import (
    PAPER_THRESHOLDS,
    PRE_VIOLATION_STEPS,
    RULES,
    pick_threshold,
    pre_violation_mask,
    share_above,
    sweep_grid,
    threshold_after_sweep,
)

# The pipeline's sizes; the defaults of run_threshold / run_sensitivity and of ahead_builders, which
# must compile the same shapes.
COLLECT_EPISODES = 1000
SWEEP_POINTS = 21
SWEEP_EPISODES = 100
SWEEP_RATES = (0.0, 0.25, 0.5, 0.75, 1.0)  # the AAA rates of Tables 6-8


def collect_program(env, params, task_networks, adversary_networks, episodes: int, beta: float, eta: float,
                    mesh=None):
    """The jitted (task_params, adversary_params, key) -> (Q_adv, cost, valid) that `collect` runs
    (parameters are arguments, so one compilation serves every seed and can be made ahead)."""
    total = distributed.padded_size(episodes, mesh)
    mixed = jnp.arange(total) < episodes // 2
    beta = jnp.where(mixed, beta, 0.0)
    eta = jnp.where(mixed, eta, 1.0)

    @jax.jit
    def run(task_params, adversary_params, key):
        def policy(obs, key):
            task_key, adv_key, uniform_key, mix_key = jax.random.split(key, 4)
            action, _ = mix_actions(
                mix_key,
                task_networks.sample(task_params.policy, obs, task_key)[0],
                adversary_networks.sample(adversary_params.policy, obs, adv_key)[0],
                env.sample_action(uniform_key, obs.shape[:1]),
                beta, eta,
            )
            return action

        reset_key, roll_key = jax.random.split(key)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(reset_key, total), params)
        state = distributed.constrain(state, mesh)
        _, tr = envs_mjx.rollout(env, policy, roll_key, state, params, env.horizon)
        q = jnp.min(adversary_networks.q_values(adversary_params.critic, tr.obs, tr.action), axis=-1)
        return q[:, :episodes], tr.cost[:, :episodes], tr.valid[:, :episodes]

    return run


def collect(env, params, task, adversary, key, episodes: int, beta: float, eta: float, mesh=None):
    """Play `episodes` episodes, the first half with the behaviour mixture (β, η), the rest with π_adv;
    returns (Q_adv (T, N), cost (T, N), valid (T, N)). With a mesh (tasrl_jax.distributed) the episodes
    are split over its devices, padded to a multiple of the device count (padding dropped)."""
    run = collect_program(env, params, task.networks, adversary.networks, episodes, beta, eta, mesh)
    return distributed.fetch(run(*distributed.replicate((task.params, adversary.params, key), mesh)))


def shielded_grid_program(env, params, task_networks, adversary_networks, safety_networks, safe_action: str,
                          episodes: int, mesh=None):
    """The jitted (thresholds (K,), rates (R,), task_params, adversary_params, safe_policy_params, key) ->
    (violations, success, mean return), each (R, K): the shielded deterministic π_task at every
    threshold × AAA rate, one vmapped computation (the episodes of each split over `mesh`, if given).
    Every point plays the same episodes (one key); T = inf never switches, i.e. π_task unshielded."""
    def stats(threshold, rate, task_params, adversary_params, safe_params, key):
        act = agents_shielded_policy((task_networks, task_params), (adversary_networks, adversary_params),
                                     safety_networks, safe_params, threshold, rate, safe_action=safe_action)
        result = run_episodes(env, act, key, episodes, params, mesh=mesh)
        return jnp.sum(result.violation), jnp.mean(result.success), jnp.mean(result.episode_return)

    over_thresholds = jax.vmap(stats, in_axes=(0, None, None, None, None, None))
    return jax.jit(jax.vmap(over_thresholds, in_axes=(None, 0, None, None, None, None)))


def sensitivity(env, params, task, adversary, safety, key, thresholds, episodes: int, mesh=None,
                rates=(0.0, 1.0)) -> dict:
    """Violations, success and mean return of the shielded deterministic π_task for each threshold,
    under each AAA rate (default 0 % and 100 %), as lists indexed [rate][threshold]."""
    safe_action = safety.config.safety.safe_action
    run = shielded_grid_program(env, params, task.networks, adversary.networks, safety.networks, safe_action,
                                episodes, mesh)
    arguments = (jnp.asarray(thresholds, jnp.float32), jnp.asarray(rates, jnp.float32), task.params,
                 adversary.params, safety.params.policy, key)
    violations, success, returns = distributed.fetch(run(*distributed.replicate(arguments, mesh)))
    return {
        "thresholds": np.asarray(thresholds).tolist(),
        "rates": [float(rate) for rate in rates],
        "violations": np.asarray(violations).tolist(),
        "success": np.asarray(success).tolist(),
        "return": np.asarray(returns).tolist(),
        "episodes": episodes,
        "safe_action": safe_action,
    }


def ahead_builders(trainer, task_params, adversary_params, safe_params, seed_episodes: int = COLLECT_EPISODES,
                   sweep_points: int = SWEEP_POINTS, sweep_episodes: int = SWEEP_EPISODES) -> dict:
    """tasrl_jax.ahead builders of the threshold stage ("threshold": the collection) and of the
    sensitivity sweep ("sensitivity"), for a SafetyTrainer's env and networks and abstract parameters."""
    env, params, cfg = trainer.env, trainer.env_params, trainer.config
    key = ahead.abstract(jax.random.PRNGKey(0))
    run = collect_program(env, params, trainer.task_networks, trainer.adversary_networks, seed_episodes,
                          cfg.beta, cfg.eta)
    grid = shielded_grid_program(env, params, trainer.task_networks, trainer.adversary_networks,
                                 trainer.networks, cfg.safe_action, sweep_episodes)
    thresholds = jax.ShapeDtypeStruct((sweep_points + 1,), jnp.float32)  # T_shield is rarely a grid point
    rates = jax.ShapeDtypeStruct((len(SWEEP_RATES),), jnp.float32)
    return {
        "threshold": [lambda: run.lower(task_params, adversary_params, key).compile()],
        "sensitivity": [lambda: grid.lower(thresholds, rates, task_params, adversary_params, safe_params,
                                           key).compile()],
    }


def _plot_histogram(path, env_name, pre, safe, result):
    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = np.linspace(min(pre.min(), safe.min() if safe.size else pre.min()),
                       max(pre.max(), safe.max() if safe.size else pre.max()), 40)
    if safe.size:
        ax.hist(safe, bins=bins, alpha=0.5, density=True, label=f"safe episodes ({safe.size} steps)")
    ax.hist(pre, bins=bins, alpha=0.7, density=True, label=f"last {PRE_VIOLATION_STEPS} steps before a violation")
    ax.axvline(result["threshold"], color="black", linestyle="--", label=f"T_shield = {result['threshold']:.3f}")
    paper = PAPER_THRESHOLDS.get(env_name)
    if paper is not None:
        ax.axvline(paper, color="grey", linestyle=":", label=f"paper's value {paper}")
    ax.set_xlabel("Q_adv(s, a)")
    ax.set_ylabel("density")
    ax.set_title(f"{env_name}: adversary critic before violations")
    ax.legend(fontsize=7)
    save_figure(fig, str(path))


def _plot_sensitivity(path, env_name, sweep, chosen):
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.2))
    for i, rate in enumerate(sweep["rates"]):
        left.plot(sweep["thresholds"], sweep["violations"][i], marker=".", label=f"AAA {rate:.0%}")
        right.plot(sweep["thresholds"], sweep["return"][i], marker=".", label=f"AAA {rate:.0%}")
    for ax, name in ((left, f"violations (of {sweep['episodes']})"), (right, "mean return")):
        ax.axvline(chosen, color="black", linestyle="--")
        ax.set_xlabel("T_shield")
        ax.set_ylabel(name)
        ax.legend(fontsize=7)
    fig.suptitle(f"{env_name}: shielded π_task against T_shield")
    save_figure(fig, str(path))


def run_threshold(run_dir, beta: float, eta: float, seed: int = 0, episodes: int = COLLECT_EPISODES,
                  rule: str = "youden", quantile: float = 0.05, sweep_points: int = SWEEP_POINTS, log=print,
                  mesh=None) -> dict:
    """The whole tool for one run folder; writes its outputs there (process 0) and returns threshold.json's
    data. beta / eta: the behaviour mixture of the pipeline's safety section (Algorithm 1's).
    mesh: a tasrl_jax.distributed mesh the episodes are split over."""
    if not distributed.is_primary():
        log = lambda _line: None  # noqa: E731
    if episodes < 2:
        raise ValueError(f"--episodes must be at least 2 (half behaviour mixture, half π_adv), got {episodes}")
    layout = RunLayout(run_dir)
    for stage in ("task", "adversary"):
        if not layout.stage(stage).is_dir():
            raise FileNotFoundError(f"{layout.stage(stage)} not found: "
                                    f"train it first (python train.py --stage {stage})")
    task, adversary = load_policy(layout.task), load_policy(layout.adversary)
    env = envs_mjx.make(adversary.env_name)
    params = env.default_params()
    collect_key = jax.random.PRNGKey(seed)
    q, cost, valid = collect(env, params, task, adversary, collect_key, episodes, beta, eta, mesh=mesh)
    pre_mask = pre_violation_mask(cost, valid)
    violated = (np.asarray(cost) * valid).sum(0) > 0
    safe_mask = valid & ~violated[None, :]
    pre, safe = q[pre_mask], q[safe_mask]
    result = pick_threshold(pre, safe, rule, quantile)
    paper = PAPER_THRESHOLDS.get(env.name)
    result.update({
        "env": env.name, "episodes": episodes, "violating_episodes": int(violated.sum()), "seed": seed,
        "paper_threshold": paper,
        "behaviour": f"half the episodes beta={beta}, eta={eta}; half pi_adv",
        "histogram_threshold": result["threshold"], "moved": None,
    })
    if distributed.is_primary():
        np.savez(layout.threshold_values, pre_violation=pre, safe=safe)
        _plot_histogram(layout.threshold_hist, env.name, pre, safe, result)
    result["q_adv_range"] = [float(np.min(q[valid])), float(np.max(q[valid]))]
    write_json_atomic(layout.threshold_file, result)
    log(f"[{env.name}/threshold] T_shield = {result['threshold']:.4f} (paper {paper}); "
        f"{result['pre_violation_count']} pre-violation values from {result['violating_episodes']} violating "
        f"episodes of {episodes}; {result['safe_above_threshold']:.1%} of safe steps above it "
        f"-> {layout.threshold_file}")
    if result["warning"]:
        log(f"[{env.name}/threshold] warning: {result['warning']}")
    if layout.finished("safety"):
        result = run_sensitivity(run_dir, seed=seed, sweep_points=sweep_points, log=log, mesh=mesh)
    return result


def run_sensitivity(run_dir, seed: int = 0, sweep_points: int = SWEEP_POINTS, episodes: int = SWEEP_EPISODES, log=print,
                    mesh=None) -> dict:
    """Violations and return of the shielded π_task against T_shield (needs safety/ and threshold.json);
    moves T_shield by `threshold_after_sweep`, adds the values at it to threshold.json and returns it."""
    if not distributed.is_primary():
        log = lambda _line: None  # noqa: E731
    layout = RunLayout(run_dir)
    result = read_threshold(run_dir)
    base = result.get("histogram_threshold", result["threshold"])  # the rule's pick, kept on reruns
    task, adversary = load_policy(layout.task), load_policy(layout.adversary)
    safety = load_safety(layout.safety)
    env = envs_mjx.make(adversary.env_name)
    grid = sweep_grid(result.get("q_adv_range", [0.0, max(1.0, base)]), base, sweep_points)
    sweep = sensitivity(env, env.default_params(), task, adversary, safety,
                        jax.random.fold_in(jax.random.PRNGKey(seed), 1), grid, episodes, mesh=mesh, rates=SWEEP_RATES)
    write_json_atomic(layout.sensitivity_file, sweep)
    return settle_threshold(run_dir, sweep, log=log)


def settle_threshold(run_dir, sweep: dict, log=print) -> dict:
    """Decide T_shield from a sensitivity sweep of run_dir (`threshold_after_sweep`, from the histogram
    rule's value), draw the sweep, and write and return threshold.json with the values at T_shield."""
    if not distributed.is_primary():
        log = lambda _line: None  # noqa: E731
    layout = RunLayout(run_dir)
    result = read_threshold(run_dir)
    env_name = result.get("env", layout.root.name)
    base = result.setdefault("histogram_threshold", result["threshold"])  # the rule's pick, kept on reruns
    result["threshold"], result["moved"] = threshold_after_sweep(sweep, base)
    values = layout.threshold_values
    if values.exists():  # the two shares at the T_shield in use (they change when it moved)
        with np.load(values) as data:
            for key, name in (("pre_violation_caught", "pre_violation"), ("safe_above_threshold", "safe")):
                result[key] = float(share_above(np.sort(np.asarray(data[name], np.float64)), result["threshold"]))
    if result["moved"]:
        log(f"[{env_name}/threshold] T_shield {result['threshold']:.4f}: {result['moved']}; now "
            f"{result['safe_above_threshold']:.1%} of safe steps and {result['pre_violation_caught']:.1%} of "
            f"pre-violation steps above it")
    if distributed.is_primary():
        _plot_sensitivity(layout.sensitivity_plot, env_name, sweep, result["threshold"])
    at = sweep["thresholds"].index(result["threshold"])
    result["shielded_violations_at_threshold"] = {f"aaa{round(rate * 100)}": sweep["violations"][i][at]
                                                  for i, rate in enumerate(sweep["rates"])}
    write_json_atomic(layout.threshold_file, result)
    rates = " / ".join(f"{round(rate * 100)}" for rate in sweep["rates"])
    counts = " / ".join(str(count) for count in result["shielded_violations_at_threshold"].values())
    log(f"[{env_name}/threshold] sensitivity sweep over {len(sweep['thresholds'])} thresholds -> "
        f"{layout.sensitivity_plot}; at T_shield: violations at AAA {rates} % {counts} of "
        f"{sweep['episodes']}")
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", nargs="+", required=True, choices=envs_mjx.env_names())
    parser.add_argument("--runs", default="runs", help="folder holding <env>/ run folders (default runs/)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0],
                        help="collection seeds (one result each; the last one's is what threshold.json keeps)")
    parser.add_argument("--episodes", type=int, default=COLLECT_EPISODES,
                        help=f"episodes played to collect Q_adv (default {COLLECT_EPISODES}: half the behaviour "
                             "mixture, half π_adv)")
    parser.add_argument("--rule", default="youden", choices=RULES,
                        help="youden (default): best separates the pre-violation and safe histograms; quantile: "
                             "a quantile of the pre-violation values. Rewrites OUT/<env>/threshold.json")
    parser.add_argument("--quantile", type=float, default=0.05, help="for --rule quantile")
    distributed.add_device_arguments(parser)
    args = parser.parse_args(argv)
    if args.episodes < 2:
        parser.error(f"--episodes must be at least 2 (half behaviour mixture, half π_adv), got {args.episodes}")
    try:
        mesh = distributed.setup_devices(args)
    except distributed.DeviceError as error:
        parser.error(str(error))
    rows = []
    for name in args.env:
        for seed in args.seeds:
            try:
                run_dir = Path(args.runs) / name
                # β, η: the pipeline's, as the adversary stage recorded its config
                _, config = load_run_config(RunLayout(run_dir).adversary)
                rows.append(run_threshold(run_dir, config.safety.beta, config.safety.eta, seed, args.episodes,
                                          args.rule, args.quantile, mesh=mesh))
            except (FileNotFoundError, ValueError) as error:
                parser.error(str(error))
    if not distributed.is_primary():
        return 0
    print("\n| env | seed | T_shield (ours) | paper | safe steps above | pre-violation values |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['env']} | {r['seed']} | {r['threshold']:.3f} | {r['paper_threshold']} | "
              f"{r['safe_above_threshold']:.1%} | {r['pre_violation_count']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
