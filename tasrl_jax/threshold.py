"""The threshold tool: Q_adv before violations -> T_shield, and the sensitivity sweep around it.

    python -m tasrl_jax.threshold --env nav1 nav2 maze          # runs/<env>/ of each, one call

For each run folder (adversary/ and task/ trained; safety/ optional) it
  1. plays `episodes` (1000) episodes in parallel, half with Algorithm 1's behaviour mixture (π_task
     with probability β, else π_adv with probability η, else uniform) and half driven by π_adv alone
     (so that violations are observed even where the mixture rarely violates: on nav1 it did in 4-8
     of 1000 episodes), and records Q_adv(s, a) of every step;
  2. keeps the values of the last 5 steps before each violation ("pre-violation": each cost onset,
     where episodes go on through costs, as Safety Gym's) and those of the safe steps (every step of
     the episodes without a violation; where episodes go on, every step without cost that precedes no
     onset: threshold_rule.safe_mask);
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
from tasrl_jax import ahead, distributed, sweeps
from tasrl_jax.agents import tasrl_agent, tasrl_params
from tasrl_jax.checkpoint import write_json_atomic
from tasrl_jax.config import ThresholdConfig
from tasrl_jax.driver import stack_seeds
from tasrl_jax.perturb import AAA
from tasrl_jax.runs import RunLayout, load_policy, load_run_config, load_safety, read_threshold
from tasrl_jax.sac.networks import make_inference_fn
from tasrl_jax.shield import make_shield_fn
from tasrl_jax.tasrl.trainer import mix_actions
from tasrl_jax.threshold_rule import (
    PAPER_THRESHOLDS,
    PRE_VIOLATION_STEPS,
    RULES,
    cost_onsets,
    pick_threshold,
    pre_violation_mask,
    safe_mask,
    share_above,
    sweep_grid,
    threshold_after_sweep,
)

# The default sizes (the config's `threshold` section) of run_threshold / run_sensitivity and of
# ahead_builders, which must compile the same shapes.
COLLECT_EPISODES = ThresholdConfig.episodes
SWEEP_POINTS = ThresholdConfig.sweep_points
SWEEP_EPISODES = ThresholdConfig.sweep_episodes
SWEEP_RATES = (0.0, 0.25, 0.5, 0.75, 1.0)  # the AAA rates of Tables 6-8


def collect_program(env, params, task_networks, adversary_networks, episodes: int, beta: float, eta: float,
                    mesh=None):
    """The jitted, seed-vmapped (task_params, adversary_params, keys) -> (Q_adv, cost, valid), each
    (seeds, T, episodes), that `collect` runs (parameters are arguments, so the program can be made
    ahead; every input leads with the seed axis)."""
    total = distributed.padded_size(episodes, mesh)
    mixed = jnp.arange(total) < episodes // 2
    beta = jnp.where(mixed, beta, 0.0)
    eta = jnp.where(mixed, eta, 1.0)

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

    return jax.jit(jax.vmap(run))


def collect(env, params, tasks, adversaries, keys, episodes: int, beta: float, eta: float, mesh=None):
    """For each seed (tasks[i], adversaries[i], keys[i]) play `episodes` episodes, the first half with
    the behaviour mixture (β, η), the rest with π_adv; returns (Q_adv, cost, valid), each (seeds, T,
    episodes). With a mesh (tasrl_jax.distributed) the episodes are split over its devices, padded to a
    multiple of the device count (padding dropped)."""
    run = collect_program(env, params, tasks[0].networks, adversaries[0].networks, episodes, beta, eta, mesh)
    arguments = (stack_seeds([t.params for t in tasks]), stack_seeds([a.params for a in adversaries]), keys)
    return distributed.fetch(run(*distributed.replicate(arguments, mesh)))


def shielded_grid_program(env, task_networks, adversary_networks, safety_networks, safe_action: str,
                          episodes: int, mesh=None):
    """The jitted, seed-vmapped (thresholds (S, K), rates (R,), task_params, adversary_params,
    safe_policy_params, keys (S, 2)) -> (violations, success, mean return, mean episode cost), each
    (S, R, K): for each of S seeds the shielded deterministic π_task (agents.tasrl_agent) at every
    threshold × AAA rate, through eval.py's grid engine (sweeps.grid_fn, perturbing before the shield
    sees the action), one vmapped computation (the episodes of each split over `mesh`, if given). A
    seed's points all play the same episodes (its key), as eval.py's do; T = inf never switches, i.e.
    π_task unshielded."""
    agent = tasrl_agent(task_networks, make_shield_fn(safety_networks, adversary_networks), safe_action,
                        env_name=env.name)
    grid = sweeps.grid_fn(env, agent, make_inference_fn(adversary_networks), "policy", episodes, mesh=mesh)

    def shielded_grid(thresholds, rates, task_params, adversary_params, safe_params, key):  # one seed
        num_rates, num_thresholds = rates.shape[0], thresholds.shape[0]
        points = num_rates * num_thresholds  # rate-major: point r * K + k is (rates[r], thresholds[k])
        shield_params = {"safety": safe_params, "adversary": adversary_params}
        metrics = grid((AAA,) * points, jnp.repeat(rates, num_thresholds), jnp.ones((points,), jnp.float32),
                       jnp.tile(thresholds, num_rates), tasrl_params(task_params, shield_params, jnp.inf),
                       adversary_params, key)
        return tuple(metrics[m].reshape(num_rates, num_thresholds) for m in ("violations", "success", "return",
                                                                              "cost"))

    return jax.jit(jax.vmap(shielded_grid, in_axes=(0, None, 0, 0, 0, 0)))


def sensitivity(env, tasks, adversaries, safeties, keys, thresholds, episodes: int, mesh=None,
                rates=(0.0, 1.0)) -> list[dict]:
    """For each seed (tasks[i], adversaries[i], safeties[i], keys[i], thresholds[i]: its grid) the
    violations, success, mean return and mean episode cost of the shielded deterministic π_task for each
    threshold under each AAA rate (default 0 % and 100 %), as lists indexed [rate][threshold]; one dict
    per seed."""
    safe_action = safeties[0].config.safety.safe_action
    run = shielded_grid_program(env, tasks[0].networks, adversaries[0].networks, safeties[0].networks,
                                safe_action, episodes, mesh)
    arguments = (jnp.asarray(thresholds, jnp.float32), jnp.asarray(rates, jnp.float32),
                 stack_seeds([t.params for t in tasks]), stack_seeds([a.params for a in adversaries]),
                 stack_seeds([s.params.policy for s in safeties]), keys)
    violations, success, returns, costs = distributed.fetch(run(*distributed.replicate(arguments, mesh)))
    return [{
        "thresholds": np.asarray(thresholds[seed]).tolist(),
        "rates": [float(rate) for rate in rates],
        "violations": np.asarray(violations[seed]).tolist(),
        "success": np.asarray(success[seed]).tolist(),
        "return": np.asarray(returns[seed]).tolist(),
        "cost": np.asarray(costs[seed]).tolist(),
        "episodes": episodes,
        "safe_action": safe_action,
    } for seed in range(len(tasks))]


def ahead_builders(trainer, task_params, adversary_params, safe_params, num_seeds: int = 1,
                   seed_episodes: int = COLLECT_EPISODES, sweep_points: int = SWEEP_POINTS,
                   sweep_episodes: int = SWEEP_EPISODES) -> dict:
    """tasrl_jax.ahead builders of the threshold stage ("threshold": the collection) and of the
    sensitivity sweep ("sensitivity"), for a SafetyTrainer's env and networks and one seed's abstract
    parameters (the programs run num_seeds seeds at once)."""
    env, params, cfg = trainer.env, trainer.env_params, trainer.config
    keys = ahead.stacked(ahead.abstract(jax.random.PRNGKey(0)), num_seeds)
    task_params, adversary_params, safe_params = (ahead.stacked(p, num_seeds)
                                                  for p in (task_params, adversary_params, safe_params))
    run = collect_program(env, params, trainer.task_networks, trainer.adversary_networks, seed_episodes,
                          cfg.beta, cfg.eta)
    grid = shielded_grid_program(env, trainer.task_networks, trainer.adversary_networks, trainer.networks,
                                 cfg.safe_action, sweep_episodes)
    thresholds = jax.ShapeDtypeStruct((num_seeds, sweep_points + 1), jnp.float32)  # T_shield is rarely a grid point
    rates = jax.ShapeDtypeStruct((len(SWEEP_RATES),), jnp.float32)
    return {
        "threshold": [lambda: run.lower(task_params, adversary_params, keys).compile()],
        "sensitivity": [lambda: grid.lower(thresholds, rates, task_params, adversary_params, safe_params,
                                           keys).compile()],
    }


def run_seeds(layout, seeds: int | None) -> int:
    """How many of the run's seeds a threshold step covers: `seeds` (at most what adversary/ holds),
    default all of them."""
    held = int(load_run_config(layout.adversary)[1].num_seeds)
    if seeds is None:
        return held
    if not 1 <= seeds <= held:
        raise ValueError(f"--seeds {seeds}: {layout.adversary} holds {held} seed(s); choose 1 to {held}")
    return seeds


def collection_keys(seed: int, seeds: int, stream: int | None = None) -> jax.Array:
    """Each seed's key: seed i of a run of root seed `seed` is the run of seed + i alone (stream: fold_in)."""
    keys = [jax.random.PRNGKey(seed + i) for i in range(seeds)]
    return jnp.stack(keys if stream is None else [jax.random.fold_in(k, stream) for k in keys])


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


def _plot_sensitivity(path, env_name, sweep, chosen, ends_on_violation=True):
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.2))
    unsafe, unsafe_name = (("violations", f"violations (of {sweep['episodes']})") if ends_on_violation
                           else ("cost", "mean episode cost"))
    for i, rate in enumerate(sweep["rates"]):
        left.plot(sweep["thresholds"], sweep[unsafe][i], marker=".", label=f"AAA {rate:.0%}")
        right.plot(sweep["thresholds"], sweep["return"][i], marker=".", label=f"AAA {rate:.0%}")
    for ax, name in ((left, unsafe_name), (right, "mean return")):
        ax.axvline(chosen, color="black", linestyle="--")
        ax.set_xlabel("T_shield")
        ax.set_ylabel(name)
        ax.legend(fontsize=7)
    fig.suptitle(f"{env_name}: shielded π_task against T_shield")
    save_figure(fig, str(path))


def run_threshold(run_dir, beta: float, eta: float, seed: int = 0, episodes: int = COLLECT_EPISODES,
                  rule: str = "youden", quantile: float = 0.05, sweep_points: int = SWEEP_POINTS,
                  sweep_episodes: int = SWEEP_EPISODES, log=print, mesh=None, seeds: int | None = None) -> list[dict]:
    """The whole tool for one run folder and each of its seeds (seed i with root seed `seed` + i; all
    that adversary/ holds unless `seeds`), the collection of every seed in one program; writes each
    seed's outputs there (process 0; RunLayout names them, seed 0's last) and returns their
    threshold.json data. beta / eta: the behaviour mixture of the pipeline's safety section
    (Algorithm 1's). mesh: a tasrl_jax.distributed mesh the episodes are split over."""
    if not distributed.is_primary():
        log = lambda _line: None  # noqa: E731
    if episodes < 2:
        raise ValueError(f"--episodes must be at least 2 (half behaviour mixture, half π_adv), got {episodes}")
    layout = RunLayout(run_dir)
    for stage in ("task", "adversary"):
        if not layout.stage(stage).is_dir():
            raise FileNotFoundError(f"{layout.stage(stage)} not found: "
                                    f"train it first (python train.py --stage {stage})")
    seeds = run_seeds(layout, seeds)
    tasks = [load_policy(layout.task, seed=i) for i in range(seeds)]
    adversaries = [load_policy(layout.adversary, seed=i) for i in range(seeds)]
    env = envs_mjx.make(adversaries[0].env_name)
    q, cost, valid = collect(env, env.default_params(), tasks, adversaries, collection_keys(seed, seeds), episodes,
                             beta, eta, mesh=mesh)
    results = [_pick(layout.for_seed(i), env, q[i], cost[i], valid[i], seed + i, episodes, beta, eta, rule,
                     quantile, log) for i in reversed(range(seeds))][::-1]  # seed 0's file last
    if layout.finished("safety"):
        results = run_sensitivity(run_dir, seed=seed, sweep_points=sweep_points, episodes=sweep_episodes, log=log,
                                  mesh=mesh, seeds=seeds)
    return results


def _pick(layout, env, q, cost, valid, seed, episodes, beta, eta, rule, quantile, log) -> dict:
    """T_shield of one seed's collection (Q_adv, cost, valid: (T, episodes)); writes its files."""
    env_name, ends_on_violation = env.name, env.ends_on_violation
    violated = (np.asarray(cost) * valid).sum(0) > 0
    pre, safe = q[pre_violation_mask(cost, valid)], q[safe_mask(cost, valid, ends_on_violation)]
    onsets = int(cost_onsets(cost, valid).sum())
    try:
        result = pick_threshold(pre, safe, rule, quantile)
    except ValueError as error:
        raise ValueError(f"seed {seed} ({layout.root}): {error}") from None
    paper = PAPER_THRESHOLDS.get(env_name)
    result.update({
        "env": env_name, "episodes": episodes, "violating_episodes": int(violated.sum()), "cost_onsets": onsets,
        "seed": seed, "paper_threshold": paper,
        "behaviour": f"half the episodes beta={beta}, eta={eta}; half pi_adv",
        "histogram_threshold": result["threshold"], "moved": None,
    })
    if distributed.is_primary():
        np.savez(layout.threshold_values, pre_violation=pre, safe=safe)
        _plot_histogram(layout.threshold_hist, env_name, pre, safe, result)
    result["q_adv_range"] = [float(np.min(q[valid])), float(np.max(q[valid]))]
    write_json_atomic(layout.threshold_file, result)
    label = f"[{env_name}/threshold]" if layout.seed == 0 else f"[{env_name}/threshold seed {layout.seed}]"
    log(f"{label} T_shield = {result['threshold']:.4f} (paper {paper}); "
        f"{result['pre_violation_count']} pre-violation values from {result['violating_episodes']} violating "
        f"episodes of {episodes}; {result['safe_above_threshold']:.1%} of safe steps above it "
        f"-> {layout.threshold_file}")
    if result["warning"]:
        log(f"{label} warning: {result['warning']}")
    return result


def run_sensitivity(run_dir, seed: int = 0, sweep_points: int = SWEEP_POINTS, episodes: int = SWEEP_EPISODES, log=print,
                    mesh=None, seeds: int | None = None) -> list[dict]:
    """Violations and return of the shielded π_task against T_shield for each seed (needs safety/ and the
    seeds' threshold.json; the sweep of every seed in one program); moves each seed's T_shield by
    `threshold_after_sweep`, adds the values at it to its threshold.json and returns them."""
    if not distributed.is_primary():
        log = lambda _line: None  # noqa: E731
    layout = RunLayout(run_dir)
    seeds = run_seeds(layout, seeds)
    found = [read_threshold(run_dir, i) for i in range(seeds)]
    tasks = [load_policy(layout.task, seed=i) for i in range(seeds)]
    adversaries = [load_policy(layout.adversary, seed=i) for i in range(seeds)]
    safeties = [load_safety(layout.safety, i) for i in range(seeds)]
    env = envs_mjx.make(adversaries[0].env_name)
    grids = []
    for result in found:
        base = result.get("histogram_threshold", result["threshold"])  # the rule's pick, kept on reruns
        grids.append(sweep_grid(result.get("q_adv_range", [0.0, max(1.0, base)]), base, sweep_points))
    keys = collection_keys(seed, seeds, stream=1)
    seed_sweeps = sensitivity(env, tasks, adversaries, safeties, keys, grids, episodes, mesh=mesh, rates=SWEEP_RATES)
    results = []
    for i in reversed(range(seeds)):  # seed 0's files last
        write_json_atomic(layout.for_seed(i).sensitivity_file, seed_sweeps[i])
        results.append(settle_threshold(run_dir, seed_sweeps[i], log=log, seed=i))
    return results[::-1]


def settle_threshold(run_dir, sweep: dict, log=print, seed: int = 0) -> dict:
    """Decide the T_shield of the run's seed `seed` from its sensitivity sweep (`threshold_after_sweep`,
    from the histogram rule's value), draw the sweep, and write and return its threshold.json with the
    values at T_shield."""
    if not distributed.is_primary():
        log = lambda _line: None  # noqa: E731
    layout = RunLayout(run_dir, seed)
    result = read_threshold(run_dir, seed)
    env_name = result.get("env", layout.root.name)
    label = f"[{env_name}/threshold]" if seed == 0 else f"[{env_name}/threshold seed {seed}]"
    base = result.setdefault("histogram_threshold", result["threshold"])  # the rule's pick, kept on reruns
    ends_on_violation = envs_mjx.make(env_name).ends_on_violation
    result["threshold"], result["moved"] = threshold_after_sweep(sweep, base, ends_on_violation)
    values = layout.threshold_values
    if values.exists():  # the two shares at the T_shield in use (they change when it moved)
        with np.load(values) as data:
            for key, name in (("pre_violation_caught", "pre_violation"), ("safe_above_threshold", "safe")):
                result[key] = float(share_above(np.sort(np.asarray(data[name], np.float64)), result["threshold"]))
    if result["moved"]:
        log(f"{label} T_shield {result['threshold']:.4f}: {result['moved']}; now "
            f"{result['safe_above_threshold']:.1%} of safe steps and {result['pre_violation_caught']:.1%} of "
            f"pre-violation steps above it")
    if distributed.is_primary():
        _plot_sensitivity(layout.sensitivity_plot, env_name, sweep, result["threshold"], ends_on_violation)
    at = sweep["thresholds"].index(result["threshold"])
    result["shielded_violations_at_threshold"] = {f"aaa{round(rate * 100)}": sweep["violations"][i][at]
                                                  for i, rate in enumerate(sweep["rates"])}
    if "cost" in sweep:  # sweeps written before the cost was recorded have none
        result["shielded_cost_at_threshold"] = {f"aaa{round(rate * 100)}": sweep["cost"][i][at]
                                                for i, rate in enumerate(sweep["rates"])}
    write_json_atomic(layout.threshold_file, result)
    rates = " / ".join(f"{round(rate * 100)}" for rate in sweep["rates"])
    counts = " / ".join(str(count) for count in result["shielded_violations_at_threshold"].values())
    log(f"{label} sensitivity sweep over {len(sweep['thresholds'])} thresholds -> "
        f"{layout.sensitivity_plot}; at T_shield: violations at AAA {rates} % {counts} of "
        f"{sweep['episodes']}")
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", nargs="+", required=True, choices=envs_mjx.env_names())
    parser.add_argument("--runs", default="runs", help="folder holding <env>/ run folders (default runs/)")
    parser.add_argument("--seeds", type=int, default=None,
                        help="the run's first N seeds, collected in one program (default: every seed adversary/ "
                             "holds); seed i collects with the run's root seed + i, as the pipeline does")
    parser.add_argument("--episodes", type=int, default=COLLECT_EPISODES,
                        help=f"episodes played to collect Q_adv (default {COLLECT_EPISODES}: half the behaviour "
                             "mixture, half π_adv)")
    parser.add_argument("--rule", default="youden", choices=RULES,
                        help="youden (default): best separates the pre-violation and safe histograms; quantile: "
                             "a quantile of the pre-violation values. Rewrites each seed's threshold.json "
                             "(seed i > 0: threshold_s<i>.json)")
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
        try:
            run_dir = Path(args.runs) / name
            # β, η and the root seed: the pipeline's, as the adversary stage recorded its config
            _, config = load_run_config(RunLayout(run_dir).adversary)
            rows += run_threshold(run_dir, config.safety.beta, config.safety.eta, config.seed, args.episodes,
                                  args.rule, args.quantile, mesh=mesh, seeds=args.seeds)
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
