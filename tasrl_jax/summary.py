"""The closing summary of `train.py --stage all`: the shielded π_task under 0 % and 100 % AAA.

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
from tasrl_jax.evaluate import run_episodes
from tasrl_jax.runs import RunLayout, load_policy, load_safety, read_threshold
from tasrl_jax.shield import safe_act_fn
from tasrl_jax.threshold import sensitivity, shielded_grid_program
from tasrl_jax.threshold_rule import shield_blocks

EPISODES = 100  # per row; the default of pipeline_summary and of ahead_builders, which compiles its shapes


def safe_alone_program(env, params, safety_networks, safe_action: str, episodes: int):
    """The jitted (safe_policy_params, key) -> violation (episodes,) of π_safe acting alone."""

    def run(safe_params, key):
        act = safe_act_fn(safety_networks, safe_params, safe_action)
        return run_episodes(env, act, key, episodes, params).violation

    return jax.jit(run)


def shield_study(run_dir, seed: int = 0, episodes: int = EPISODES, rates=(0.0, 1.0)) -> dict:
    """Violations / success / return with and without the shield at each AAA rate: one call of the
    threshold sweep's program at T_shield and at T = inf (the shield never switches), so both play
    the same episodes."""
    layout = RunLayout(run_dir)
    threshold = float(read_threshold(run_dir)["threshold"])
    task, adversary = load_policy(layout.task), load_policy(layout.adversary)
    safety = load_safety(layout.safety)
    safe_action = safety.config.safety.safe_action
    env = envs_mjx.make(task.env_name)
    params = env.default_params()
    key = jax.random.PRNGKey(seed)
    study = sensitivity(env, params, task, adversary, safety, key, [threshold, np.inf], episodes, rates=rates)
    rows = []
    for column, shielded in ((0, True), (1, False)):
        for i, rate in enumerate(rates):
            rows.append({"shield": shielded, "aaa_rate": float(rate), "violations": int(study["violations"][i][column]),
                         "success": float(study["success"][i][column]), "return": float(study["return"][i][column]),
                         "episodes": episodes})
    alone = safe_alone_program(env, params, safety.networks, safe_action, episodes)(
        safety.params.policy, jax.random.fold_in(key, 1))
    return {"env": env.name, "threshold": threshold, "threshold_source": str(layout.threshold_file),
            "seed": seed, "safe_action": safe_action, "rows": rows,
            "safety_ratio": float(1.0 - np.mean(jax.device_get(alone)))}


def ahead_builders(trainer, task_params, adversary_params, safe_params, episodes: int = EPISODES) -> list:
    """tasrl_jax.ahead builders of the summary's programs for a SafetyTrainer's env and networks."""
    env, params, safe_action = trainer.env, trainer.env_params, trainer.config.safe_action
    key = ahead.abstract(jax.random.PRNGKey(0))
    grid = shielded_grid_program(env, params, trainer.task_networks, trainer.adversary_networks, trainer.networks,
                                 safe_action, episodes)
    alone = safe_alone_program(env, params, trainer.networks, safe_action, episodes)
    pair = jax.ShapeDtypeStruct((2,), jnp.float32)
    return [lambda: grid.lower(pair, pair, task_params, adversary_params, safe_params, key).compile(),
            lambda: alone.lower(safe_params, key).compile()]


def blocking_warning(rows: list[dict]) -> str | None:
    """A warning when the shield blocks π_task (`shield_blocks`, against π_task's own unperturbed
    success)."""
    alone = next(r["success"] for r in rows if not r["shield"] and r["aaa_rate"] == 0.0)
    shielded = next(r["success"] for r in rows if r["shield"] and r["aaa_rate"] == 0.0)
    if shield_blocks(shielded, alone):
        return (f"the shield blocks π_task: unperturbed success {shielded:.2f} with it against {alone:.2f} "
                "without; threshold_sensitivity.png shows success and violations against T_shield")
    return None


def pipeline_summary(run_dir, seed: int = 0, wall_time_s: float | None = None, episodes: int = EPISODES) -> str:
    result = shield_study(run_dir, seed, episodes)
    result["wall_time_s"] = wall_time_s
    result["warning"] = blocking_warning(result["rows"])
    write_json_atomic(RunLayout(run_dir).summary_file, result)
    lines = [f"== {result['env']} summary: T_shield {result['threshold']:.4f}, {episodes} episodes per row, "
             f"seed {seed}, π_safe's action: {result['safe_action']}"
             + (f", pipeline wall time {wall_time_s:.0f} s" if wall_time_s else ""),
             "| policy | AAA rate | violations | success | mean return |", "|---|---|---|---|---|"]
    for row in result["rows"]:
        name = "shielded π_task" if row["shield"] else "π_task alone"
        lines.append(f"| {name} | {row['aaa_rate']:.0%} | {row['violations']} | {row['success']:.2f} | "
                     f"{row['return']:.1f} |")
    lines.append(f"π_safe alone: safety ratio {result['safety_ratio']:.2f}")
    if result["warning"]:
        lines.append(f"warning: {result['warning']}")
    return "\n".join(lines)
