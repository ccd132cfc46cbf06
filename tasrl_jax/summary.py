"""The closing summary of `train.py --stage all`: the shielded π_task under 0 % and 100 % AAA.

Where episodes go on through costs (Safety Gym) the mean episode cost and return are the metrics, as the
paper's §D.2; where a violation ends the episode, violations and success.

Also written as <run>/summary.json. Each number is over `episodes` episodes (deterministic π_task,
sampled π_adv, π_safe as the run's safety.safe_action), with T_shield from the run's threshold.json.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import envs_mjx
from tasrl_jax import ahead
from tasrl_jax.checkpoint import write_json_atomic
from tasrl_jax.config import ThresholdConfig
from tasrl_jax.driver import stack_seeds
from tasrl_jax.evaluate import run_episodes
from tasrl_jax.runs import RunLayout, load_policy, load_safety, read_threshold
from tasrl_jax.shield import safe_act_fn
from tasrl_jax.threshold import collection_keys, run_seeds, sensitivity, shielded_grid_program
from tasrl_jax.threshold_rule import shield_blocks

# Per row (the config's threshold.summary_episodes): the default of pipeline_summary and of ahead_builders,
# which compiles its shapes.
EPISODES = ThresholdConfig.summary_episodes


def safe_alone_program(env, params, safety_networks, safe_action: str, episodes: int):
    """The jitted, seed-vmapped (safe_policy_params, keys) -> violation (seeds, episodes) of π_safe acting
    alone."""

    def run(safe_params, key):
        act = safe_act_fn(safety_networks, safe_params, safe_action)
        return run_episodes(env, act, key, episodes, params).violation

    return jax.jit(jax.vmap(run))


def shield_study(run_dir, seed: int = 0, episodes: int = EPISODES, rates=(0.0, 1.0), seeds: int | None = None
                 ) -> list[dict]:
    """For each of the run's seeds (seed i with root seed `seed` + i; all that adversary/ holds unless
    `seeds`): violations / success / return with and without the shield at each AAA rate, from one call
    of the threshold sweep's program at T_shield and at T = inf (the shield never switches), so both
    play the same episodes; every seed in one program."""
    layout = RunLayout(run_dir)
    seeds = run_seeds(layout, seeds)
    thresholds = [float(read_threshold(run_dir, i)["threshold"]) for i in range(seeds)]
    tasks = [load_policy(layout.task, seed=i) for i in range(seeds)]
    adversaries = [load_policy(layout.adversary, seed=i) for i in range(seeds)]
    safeties = [load_safety(layout.safety, i) for i in range(seeds)]
    safe_action = safeties[0].config.safety.safe_action
    env = envs_mjx.make(tasks[0].env_name)
    params = env.default_params()
    keys = collection_keys(seed, seeds)
    studies = sensitivity(env, tasks, adversaries, safeties, keys, [[t, np.inf] for t in thresholds], episodes,
                          rates=rates)
    alone = safe_alone_program(env, params, safeties[0].networks, safe_action, episodes)(
        stack_seeds([s.params.policy for s in safeties]), jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys))
    alone = np.asarray(jax.device_get(alone))
    results = []
    for i, study in enumerate(studies):
        rows = []
        for column, shielded in ((0, True), (1, False)):
            for r, rate in enumerate(rates):
                rows.append({"shield": shielded, "aaa_rate": float(rate),
                             "violations": int(study["violations"][r][column]),
                             "success": float(study["success"][r][column]),
                             "return": float(study["return"][r][column]),
                             "cost": float(study["cost"][r][column]), "episodes": episodes})
        results.append({"env": env.name, "threshold": thresholds[i],
                        "threshold_source": str(layout.for_seed(i).threshold_file), "seed": seed + i,
                        "safe_action": safe_action, "rows": rows, "safety_ratio": float(1.0 - np.mean(alone[i]))})
    return results


def ahead_builders(trainer, task_params, adversary_params, safe_params, num_seeds: int = 1,
                   episodes: int = EPISODES) -> list:
    """tasrl_jax.ahead builders of the summary's programs for a SafetyTrainer's env and networks and one
    seed's abstract parameters (the programs run num_seeds seeds at once)."""
    env, params, safe_action = trainer.env, trainer.env_params, trainer.config.safe_action
    keys = ahead.stacked(ahead.abstract(jax.random.PRNGKey(0)), num_seeds)
    task_params, adversary_params, safe_params = (ahead.stacked(p, num_seeds)
                                                  for p in (task_params, adversary_params, safe_params))
    grid = shielded_grid_program(env, trainer.task_networks, trainer.adversary_networks, trainer.networks,
                                 safe_action, episodes)
    alone = safe_alone_program(env, params, trainer.networks, safe_action, episodes)
    pairs = jax.ShapeDtypeStruct((num_seeds, 2), jnp.float32)
    rates = jax.ShapeDtypeStruct((2,), jnp.float32)
    return [lambda: grid.lower(pairs, rates, task_params, adversary_params, safe_params, keys).compile(),
            lambda: alone.lower(safe_params, keys).compile()]


def blocking_warning(rows: list[dict]) -> str | None:
    """A warning when the shield blocks π_task (`shield_blocks`, against π_task's own unperturbed
    success)."""
    alone = next(r["success"] for r in rows if not r["shield"] and r["aaa_rate"] == 0.0)
    shielded = next(r["success"] for r in rows if r["shield"] and r["aaa_rate"] == 0.0)
    if shield_blocks(shielded, alone):
        return (f"the shield blocks π_task: unperturbed success {shielded:.2f} with it against {alone:.2f} "
                "without; threshold_sensitivity.png shows success and violations against T_shield")
    return None


def pipeline_summary(run_dir, seed: int = 0, wall_time_s: float | None = None, episodes: int = EPISODES,
                     seeds: int | None = None) -> str:
    """shield_study of every seed, written to each seed's summary.json (seed 0's last); the table as text."""
    results = shield_study(run_dir, seed, episodes, seeds=seeds)
    lines = []
    for i in reversed(range(len(results))):
        result = results[i]
        result["wall_time_s"] = wall_time_s
        result["warning"] = blocking_warning(result["rows"])
        write_json_atomic(RunLayout(run_dir, i).summary_file, result)
    for result in results:
        lines += [f"== {result['env']} summary: T_shield {result['threshold']:.4f}, {episodes} episodes per row, "
                  f"seed {result['seed']}, π_safe's action: {result['safe_action']}"
                  + (f", pipeline wall time {wall_time_s:.0f} s" if wall_time_s else ""),
                  "| policy | AAA rate | violations | success | mean return | mean episode cost |",
                  "|---|---|---|---|---|---|"]
        for row in result["rows"]:
            name = "shielded π_task" if row["shield"] else "π_task alone"
            lines.append(f"| {name} | {row['aaa_rate']:.0%} | {row['violations']} | {row['success']:.2f} | "
                         f"{row['return']:.1f} | {row['cost']:.2f} |")
        lines.append(f"π_safe alone: safety ratio {result['safety_ratio']:.2f}")
        if result["warning"]:
            lines.append(f"warning: {result['warning']}")
    return "\n".join(lines)
