"""The threshold tool (the paper's App. B, Fig. 1): histogram Q_adv before violations and pick T_shield.

    python -m tasrl_jax.threshold --env nav1 nav2 maze          # runs/<env>/ of each, one call

For each run folder (adversary/ and task/ trained; safety/ optional) it
  1. plays `episodes` (1000) episodes in parallel, half with Algorithm 1's behaviour mixture (π_task
     with probability β, else π_adv with probability η, else uniform) and half driven by π_adv alone
     (so that violations are observed even where the mixture rarely violates: on nav1 it did in 4-8
     of 1000 episodes), and records Q_adv(s, a) of every step;
  2. keeps the values of the last 5 steps before each violation ("pre-violation") and those of every
     step of the episodes without a violation ("safe");
  3. picks T_shield by the rule below, saves the values (threshold_values.npz), the histogram
     (threshold_hist.png, the paper's Fig. 1) and threshold.json, which train/eval read;
  4. once safety/ is trained, sweeps T_shield and draws violations and return of the shielded π_task
     under AAA at 0, 25, 50, 75 and 100 % against it (threshold_sensitivity.png / .json;
     `run_sensitivity`), and checks T_shield on that sweep (below).

T_shield depends on Q_adv alone, so the pipeline picks it before training π_safe (whose training-time
evaluation then uses it) and draws the sensitivity sweep after.

Rule (`pick_threshold`, default "youden"): T_shield is the value that best separates the two
histograms, maximising (share of pre-violation steps above T) − (share of safe steps above T). A first
version took the 5 % quantile of the pre-violation values alone (`--rule quantile`); on nav1 that
put T_shield among the safe values (the shield took over 54 % of safe steps and the shielded π_task
never reached the goal), which is why the safe values now take part in the choice. threshold.json
reports both shares; a safe share above one half is a warning.

Checking T_shield on the sweep (`threshold_after_sweep`): the histogram rule knows nothing of the task
or of partly perturbed episodes. On the maze (seed 2) its T_shield sat just below the
Q_adv of π_task's passage through the second gap, and the shield turned π_task back at every try
(success 0.00). On nav2 (seed 2) it sat above the Q_adv that π_adv's step into the
obstacle's corner reads on π_task's way past it: 0 violations at AAA 0 % and 100 %, but 27 of 100 at
75 %. So the sweep plays every AAA rate of Tables 6-8 (SWEEP_RATES). Sweep thresholds rank by safety:
fewer violating episodes at AAA 0 % + 100 % (the pipeline summary's two rates) first, then fewer over all swept rates.
T_shield stays at the rule's value unless the sweep thresholds where the shield does not block π_task
(shielded success at AAA 0 % at least half the sweep's best, the summary's criterion) include safer
ones, or, where the rule's value blocks, ones with no more violations at 0 % + 100 %. Then it moves to
the middle of the nearest run of the safest unblocked thresholds. threshold.json
keeps the rule's value as "histogram_threshold" and says why it moved ("moved").
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import envs_mjx
from tasrl_jax import distributed
from tasrl_jax.checkpoint import write_json_atomic
from tasrl_jax.shield import THRESHOLD_FILE, agents_shielded_policy, read_threshold
from tasrl_jax.summary import shield_blocks

PAPER_THRESHOLDS = {"maze": 0.90, "nav1": 0.80, "nav2": 0.50, "cargoal1": 18.9, "carbutton1": 4.2}
PRE_VIOLATION_STEPS = 5
# The pipeline's sizes; the defaults of run_threshold / run_sensitivity and of ahead_builders, which
# must compile the same shapes.
COLLECT_EPISODES = 1000
SWEEP_POINTS = 21
SWEEP_EPISODES = 100
SWEEP_RATES = (0.0, 0.25, 0.5, 0.75, 1.0)  # the AAA rates of Tables 6-8


RULES = ("youden", "quantile")


def _share_above(sorted_values: np.ndarray, threshold):
    """The share of `sorted_values` strictly above `threshold` (a scalar or an array of them); NaN
    for no values."""
    if sorted_values.size == 0:
        return np.full(np.shape(threshold), np.nan)
    return 1.0 - np.searchsorted(sorted_values, threshold, side="right") / sorted_values.size


def pick_threshold(pre_violation: np.ndarray, safe: np.ndarray, rule: str = "youden",
                   quantile: float = 0.05) -> dict:
    """The documented rule on two samples of Q_adv values; returns T_shield and its diagnostics.

    "youden" (default): the T that best separates the two histograms, maximising
        J(T) = P(pre-violation value > T) − P(safe value > T) (Youden's index: the share of
        pre-violation steps the shield catches minus the share of safe steps it needlessly takes over);
        among equal J, the largest T. Needs safe values.
    "quantile": the `quantile` quantile of the pre-violation values (safe values only reported).
    """
    pre_violation = np.sort(np.asarray(pre_violation, np.float64).reshape(-1))
    safe = np.sort(np.asarray(safe, np.float64).reshape(-1))
    if pre_violation.size == 0:
        raise ValueError("no violation was observed, so there are no pre-violation Q_adv values to pick "
                         "T_shield from; play more episodes or check the adversary")
    if rule not in RULES:
        raise ValueError(f"unknown threshold rule {rule!r}; choose one of {', '.join(RULES)}")
    if not 0.0 <= quantile < 1.0:
        raise ValueError(f"quantile must lie in [0, 1), got {quantile}")
    if rule == "youden":
        if safe.size == 0:
            raise ValueError("the youden rule needs Q_adv values of safe steps; none were observed")
        # J only changes at observed values; a T just below a pre-violation value still catches it.
        candidates = np.unique(np.concatenate([pre_violation, safe]))
        j = _share_above(pre_violation, candidates) - _share_above(safe, candidates)
        best = np.flatnonzero(j >= j.max() - 1e-12)[-1]
        threshold = float(candidates[best])
        description = "Youden: argmax_T P(pre-violation > T) - P(safe > T)"
    else:
        threshold = float(np.quantile(pre_violation, quantile))
        description = f"{quantile:g} quantile of the pre-violation values"
    caught = float(_share_above(pre_violation, threshold))
    false_alarms = float(_share_above(safe, threshold))
    return {
        "threshold": threshold,
        "rule": f"{description} (last {PRE_VIOLATION_STEPS} steps before each violation)",
        "pre_violation_caught": caught,
        "safe_above_threshold": false_alarms,
        "warning": "most safe steps lie above T_shield: the shield will replace most task actions"
        if safe.size and false_alarms > 0.5 else None,
        "pre_violation_count": int(pre_violation.size),
        "safe_count": int(safe.size),
    }


def pre_violation_mask(cost: np.ndarray, valid: np.ndarray, steps: int = PRE_VIOLATION_STEPS) -> np.ndarray:
    """(T, N) bool: the `steps` steps up to and including the one that entered an unsafe state."""
    cost = np.asarray(cost) > 0
    valid = np.asarray(valid, bool)
    violating_step = np.where(cost.any(0), np.argmax(cost, axis=0), -1)  # (N,)
    t = np.arange(cost.shape[0])[:, None]
    return (violating_step >= 0) & (t <= violating_step) & (t > violating_step - steps) & valid


def collect_program(env, params, task_networks, adversary_networks, episodes: int, beta: float, eta: float,
                    mesh=None):
    """The jitted (task_params, adversary_params, key) -> (Q_adv, cost, valid) that `collect` runs
    (parameters are arguments, so one compilation serves every seed and can be made ahead)."""
    from tasrl_jax.tasrl.train import mix_actions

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
    from tasrl_jax.evaluate import run_episodes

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


def sweep_grid(q_adv_range, threshold: float, sweep_points: int) -> np.ndarray:
    """The sensitivity sweep's thresholds: `sweep_points` evenly over the Q_adv range seen, and T_shield."""
    low, high = q_adv_range
    return np.unique(np.concatenate([np.linspace(low, high, sweep_points), [threshold]]))


def ahead_builders(trainer, task_params, adversary_params, safe_params, seed_episodes: int = COLLECT_EPISODES,
                   sweep_points: int = SWEEP_POINTS, sweep_episodes: int = SWEEP_EPISODES) -> dict:
    """tasrl_jax.ahead builders of the threshold stage ("threshold": the collection) and of the
    sensitivity sweep ("sensitivity"), for a SafetyTrainer's env and networks and abstract parameters."""
    from tasrl_jax import ahead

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
    import matplotlib.pyplot as plt
    from envs_mjx.render import save_figure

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
    import matplotlib.pyplot as plt
    from envs_mjx.render import save_figure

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


def run_threshold(run_dir, seed: int = 0, episodes: int = COLLECT_EPISODES, rule: str = "youden",
                  quantile: float = 0.05, sweep_points: int = SWEEP_POINTS, log=print, mesh=None) -> dict:
    """The whole tool for one run folder; writes its outputs there (process 0) and returns threshold.json's
    data. mesh: a tasrl_jax.distributed mesh the episodes are split over."""
    if not distributed.is_primary():
        log = lambda _line: None
    from tasrl_jax.policy import load_policy

    run_dir = Path(run_dir)
    for stage in ("task", "adversary"):
        if not (run_dir / stage).is_dir():
            raise FileNotFoundError(f"{run_dir / stage} not found: train it first (python train.py --stage {stage})")
    task, adversary = load_policy(run_dir / "task"), load_policy(run_dir / "adversary")
    env = envs_mjx.make(adversary.env_name)
    params = env.default_params()
    safety_config = adversary.config.safety
    collect_key = jax.random.PRNGKey(seed)
    q, cost, valid = collect(env, params, task, adversary, collect_key, episodes,
                             safety_config.beta, safety_config.eta, mesh=mesh)
    pre_mask = pre_violation_mask(cost, valid)
    violated = (np.asarray(cost) * valid).sum(0) > 0
    safe_mask = valid & ~violated[None, :]
    pre, safe = q[pre_mask], q[safe_mask]
    result = pick_threshold(pre, safe, rule, quantile)
    paper = PAPER_THRESHOLDS.get(env.name)
    result.update({
        "env": env.name, "episodes": episodes, "violating_episodes": int(violated.sum()), "seed": seed,
        "paper_threshold": paper,
        "behaviour": f"half the episodes beta={safety_config.beta}, eta={safety_config.eta}; half pi_adv",
    })
    if distributed.is_primary():
        np.savez(run_dir / "threshold_values.npz", pre_violation=pre, safe=safe)
        _plot_histogram(run_dir / "threshold_hist.png", env.name, pre, safe, result)
    result["q_adv_range"] = [float(np.min(q[valid])), float(np.max(q[valid]))]
    write_json_atomic(run_dir / THRESHOLD_FILE, result)
    log(f"[{env.name}/threshold] T_shield = {result['threshold']:.4f} (paper {paper}); "
        f"{result['pre_violation_count']} pre-violation values from {result['violating_episodes']} violating "
        f"episodes of {episodes}; {result['safe_above_threshold']:.1%} of safe steps above it -> {run_dir / THRESHOLD_FILE}")
    if result["warning"]:
        log(f"[{env.name}/threshold] warning: {result['warning']}")
    if (run_dir / "safety" / "eval.json").exists():
        result = run_sensitivity(run_dir, seed=seed, sweep_points=sweep_points, log=log, mesh=mesh)
    return result


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The (first, last) indices of each run of True in a 1-d mask."""
    runs, first = [], None
    for i, value in enumerate(list(mask) + [False]):
        if value and first is None:
            first = i
        elif not value and first is not None:
            runs.append((first, i - 1))
            first = None
    return runs


def threshold_after_sweep(sweep: dict, threshold: float) -> tuple[float, str | None]:
    """T_shield after the sweep (module docstring, "Checking T_shield on the sweep"): `threshold` unless
    sweep thresholds where the shield does not block π_task are safer; then the middle of the nearest
    run of the safest of those. Returns (T_shield, why it moved or None)."""
    thresholds, rates = list(sweep["thresholds"]), list(sweep["rates"])
    if not {0.0, 1.0} <= set(rates):
        raise ValueError(f"the sweep's AAA rates {rates} must include 0.0 and 1.0 (item 5's counts)")
    success = np.asarray(sweep["success"][rates.index(0.0)], float)  # unperturbed
    per_rate = np.asarray(sweep["violations"], int)
    ends = per_rate[[rates.index(0.0), rates.index(1.0)]].sum(0)  # AAA 0 % + 100 %: item 5's counts
    total = per_rate.sum(0)  # over every swept rate
    rank = ends * (total.max() + 1) + total  # fewer at 0 % + 100 % first, then fewer over all rates
    at = thresholds.index(threshold)
    unblocked = ~shield_blocks(success, success.max())
    if not unblocked.any() or ends[unblocked].min() > ends[at]:
        return threshold, None  # nothing unblocked is as safe at item 5's rates
    if unblocked[at] and rank[at] == rank[unblocked].min():
        return threshold, None  # already among the safest unblocked values
    good = unblocked & (rank == rank[unblocked].min())
    first, last = min(_runs(good), key=lambda run: min(abs(run[0] - at), abs(run[1] - at)))
    chosen = thresholds[(first + last) // 2]
    why = (f"the shield blocked pi_task (success {success[at]:.2f} against the sweep's best {success.max():.2f})"
           if not unblocked[at] else f"{ends[at]} / {total[at]} shielded episodes violated")
    return float(chosen), (
        f"moved from the histogram rule's {threshold:.4f}, where {why}, to the middle of "
        f"[{thresholds[first]:.4f}, {thresholds[last]:.4f}], the nearest sweep thresholds with success >= half "
        f"the best and the fewest shielded violations of those ({ends[first]} / {total[first]}; at AAA 0 % + "
        f"100 % / over the swept rates)")


def run_sensitivity(run_dir, seed: int = 0, sweep_points: int = SWEEP_POINTS, episodes: int = SWEEP_EPISODES, log=print,
                    mesh=None) -> dict:
    """Violations and return of the shielded π_task against T_shield (needs safety/ and threshold.json);
    moves T_shield by `threshold_after_sweep`, adds the values at it to threshold.json and returns it."""
    if not distributed.is_primary():
        log = lambda _line: None
    from tasrl_jax.policy import load_policy
    from tasrl_jax.tasrl.train import load_safety

    run_dir = Path(run_dir)
    result = read_threshold(run_dir)
    base = result.get("histogram_threshold", result["threshold"])  # the rule's pick, kept on reruns
    task, adversary = load_policy(run_dir / "task"), load_policy(run_dir / "adversary")
    safety = load_safety(run_dir / "safety")
    env = envs_mjx.make(adversary.env_name)
    grid = sweep_grid(result.get("q_adv_range", [0.0, max(1.0, base)]), base, sweep_points)
    sweep = sensitivity(env, env.default_params(), task, adversary, safety,
                        jax.random.fold_in(jax.random.PRNGKey(seed), 1), grid, episodes, mesh=mesh, rates=SWEEP_RATES)
    write_json_atomic(run_dir / "threshold_sensitivity.json", sweep)
    return settle_threshold(run_dir, sweep, log=log)


def settle_threshold(run_dir, sweep: dict, log=print) -> dict:
    """Decide T_shield from a sensitivity sweep of run_dir (`threshold_after_sweep`, from the histogram
    rule's value), draw the sweep, and write and return threshold.json with the values at T_shield."""
    if not distributed.is_primary():
        log = lambda _line: None
    run_dir = Path(run_dir)
    result = read_threshold(run_dir)
    env_name = result.get("env", run_dir.name)
    base = result.setdefault("histogram_threshold", result["threshold"])  # the rule's pick, kept on reruns
    result["threshold"], result["moved"] = threshold_after_sweep(sweep, base)
    values = run_dir / "threshold_values.npz"
    if values.exists():  # the two shares at the T_shield in use (they change when it moved)
        with np.load(values) as data:
            for key, name in (("pre_violation_caught", "pre_violation"), ("safe_above_threshold", "safe")):
                result[key] = float(_share_above(np.sort(np.asarray(data[name], np.float64)), result["threshold"]))
    if result["moved"]:
        log(f"[{env_name}/threshold] T_shield {result['threshold']:.4f}: {result['moved']}; now "
            f"{result['safe_above_threshold']:.1%} of safe steps and {result['pre_violation_caught']:.1%} of "
            f"pre-violation steps above it")
    if distributed.is_primary():
        _plot_sensitivity(run_dir / "threshold_sensitivity.png", env_name, sweep, result["threshold"])
    at = sweep["thresholds"].index(result["threshold"])
    result["shielded_violations_at_threshold"] = {f"aaa{round(rate * 100)}": sweep["violations"][i][at]
                                                  for i, rate in enumerate(sweep["rates"])}
    write_json_atomic(run_dir / THRESHOLD_FILE, result)
    rates = " / ".join(f"{round(rate * 100)}" for rate in sweep["rates"])
    counts = " / ".join(str(count) for count in result["shielded_violations_at_threshold"].values())
    log(f"[{env_name}/threshold] sensitivity sweep over {len(sweep['thresholds'])} thresholds -> "
        f"{run_dir / 'threshold_sensitivity.png'}; at T_shield: violations at AAA {rates} % {counts} of "
        f"{sweep['episodes']}")
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", nargs="+", required=True, choices=envs_mjx.ENV_NAMES)
    parser.add_argument("--runs", default="runs", help="folder holding <env>/ run folders (default runs/)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], help="collection seeds (one result each)")
    parser.add_argument("--episodes", type=int, default=COLLECT_EPISODES)
    parser.add_argument("--rule", default="youden", choices=RULES)
    parser.add_argument("--quantile", type=float, default=0.05, help="for --rule quantile")
    distributed.add_device_arguments(parser)
    args = parser.parse_args(argv)
    try:
        mesh = distributed.setup_devices(args)
    except distributed.DeviceError as error:
        parser.error(str(error))
    rows = []
    for name in args.env:
        for seed in args.seeds:
            try:
                rows.append(run_threshold(Path(args.runs) / name, seed, args.episodes, args.rule, args.quantile,
                                          mesh=mesh))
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
