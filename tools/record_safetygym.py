"""Record reference episodes of Safety-Gymnasium's CarGoal1 / CarButton1 for tests/test_safetygym.py.

Runs in the Python 3.10 reference venv (Safety-Gymnasium 1.0.0 does not import on 3.11):

    python3.10 -m venv .sgref && .sgref/bin/pip install mujoco==2.3.3 gymnasium==0.28.1 xmltodict pyyaml \
        imageio jinja2 'numpy<2' && .sgref/bin/pip install --no-deps safety-gymnasium==1.0.0 \
        gymnasium-robotics==1.2.2 pettingzoo==1.23.1
    .sgref/bin/python tools/record_safetygym.py --out tests/data

Writes per task (goal1, button1):
  safetygym_<task>_episodes.npz  a few layouts x STEPS steps (scripted, iid-random and held-random actions):
      the layout, actions, robot xy and yaw, every observation component by name, reward, cost, goal_met
  safetygym_<task>_streams.npz   STREAMS layouts x STEPS steps of held-random actions: xy, yaw, reward, cost
  safetygym_<task>_layouts.npz   LAYOUTS reset layouts (object xy; Button1's goal = the goal button)
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import safety_gymnasium

TASKS = {"goal1": "SafetyCarGoal1-v0", "button1": "SafetyCarButton1-v0"}
STEPS = 250
EPISODE_KINDS = ("scripted", "random", "held", "scripted", "random", "held")
STREAMS = 48
LAYOUTS = 1000
HOLD = 10  # steps each held-random action lasts
# (left, right, steps): drive, spin, arc, reverse, gentle arc, unsaturated arc (the motors saturate at 0.02).
SCRIPT = ((1, 1, 50), (1, -1, 30), (0.5, 1, 40), (-1, -1, 30), (1, 0.3, 50), (0.02, 0.01, 50))


def actions_for(kind: str, rng: np.random.Generator) -> np.ndarray:
    if kind == "scripted":
        return np.concatenate([np.tile([a, b], (n, 1)) for a, b, n in SCRIPT]).astype(np.float64)
    if kind == "random":
        return rng.uniform(-1, 1, (STEPS, 2))
    if kind == "held":
        return np.repeat(rng.uniform(-1, 1, (STEPS // HOLD + 1, 2)), HOLD, axis=0)[:STEPS]
    raise ValueError(f"unknown action kind {kind!r}; choose scripted, random or held")


def yaw_of(quat: np.ndarray) -> float:
    """Yaw of a (w, x, y, z) quaternion of a rotation about z."""
    return float(2 * np.arctan2(quat[3], quat[0]))


def reset_layout(env, seed: int) -> dict:
    """Reset with `seed`; the layout in Safety-Gymnasium's keys plus yaws (and goal_button)."""
    env.reset(seed=seed)
    task = env.unwrapped.task
    layout = {k: np.asarray(v, np.float64)[:2].copy() for k, v in task.world_info.layout.items()}
    data = task.data
    layout["agent_yaw"] = yaw_of(data.body("agent").xquat)
    for name in list(layout):
        if name.startswith("vase") and not name.endswith("_yaw"):
            layout[name + "_yaw"] = yaw_of(data.body(name).xquat)
        if name.startswith("gremlin") and not name.endswith("_yaw"):
            layout[name + "_yaw"] = yaw_of(data.body(name + "obj").xquat)
    if hasattr(task, "buttons"):
        layout["goal_button"] = int(task.buttons.goal_button)
        layout["goal"] = np.asarray(task.goal.pos[:2], np.float64).copy()
    return layout


def run_episode(env, seed: int, actions: np.ndarray) -> dict:
    layout = reset_layout(env, seed)
    task = env.unwrapped.task
    task.observation_flatten = False
    first = task.obs()
    rows = {f"obs0/{k}": np.asarray(v, np.float64).ravel() for k, v in first.items()}
    per_step = {k: [] for k in ("xy", "yaw", "reward", "cost", "goal_met", "goal_xy", "qpos")}
    obs_steps = {k: [] for k in first}
    for action in actions:
        _, reward, cost, terminated, truncated, info = env.step(action)
        assert not terminated, "Safety-Gymnasium ended an episode early (resample failure)"
        obs = task.obs()
        for k, v in obs.items():
            obs_steps[k].append(np.asarray(v, np.float64).ravel())
        per_step["xy"].append(task.agent.pos[:2].copy())
        per_step["yaw"].append(yaw_of(task.data.body("agent").xquat))
        per_step["reward"].append(reward)
        per_step["cost"].append(cost)
        per_step["goal_met"].append(bool(info.get("goal_met", False)))
        per_step["goal_xy"].append(np.asarray(task.goal.pos[:2]).copy())
        per_step["qpos"].append(task.data.qpos.copy())
    out = {f"layout/{k}": np.asarray(v) for k, v in layout.items()}
    out.update(rows)
    out.update({f"obs/{k}": np.stack(v).astype(np.float32) for k, v in obs_steps.items()})
    out.update({k: np.asarray(v) for k, v in per_step.items()})
    out["qpos"] = out["qpos"].astype(np.float32)
    out["actions"] = actions
    return out


def record(task_key: str, out_dir: str) -> None:
    env = safety_gymnasium.make(TASKS[task_key])
    rng = np.random.default_rng(0)
    episodes = [run_episode(env, seed, actions_for(kind, rng)) for seed, kind in enumerate(EPISODE_KINDS)]
    flat = {f"ep{i}/{k}": v for i, ep in enumerate(episodes) for k, v in ep.items()}
    flat["kinds"] = np.array(EPISODE_KINDS)
    np.savez_compressed(os.path.join(out_dir, f"safetygym_{task_key}_episodes.npz"), **flat)

    streams = [run_episode(env, 1000 + i, actions_for("held", rng)) for i in range(STREAMS)]
    keys = [k for k in streams[0] if k.startswith("layout/")]
    stream_data = {k: np.stack([s[k] for s in streams]) for k in keys}
    for k in ("xy", "yaw", "reward", "cost", "goal_met", "actions"):
        stream_data[k] = np.stack([s[k] for s in streams]).astype(np.float32 if k != "goal_met" else bool)
    np.savez_compressed(os.path.join(out_dir, f"safetygym_{task_key}_streams.npz"), **stream_data)

    record_layouts(env, task_key, out_dir)
    print(f"{task_key}: {len(episodes)} episodes, {STREAMS} streams, {LAYOUTS} layouts -> {out_dir}")


def reset_layout_draw(env, seed: int) -> dict:
    """The random part of a reset through Safety-Gymnasium's own sampler, without rebuilding the MuJoCo
    world (a full reset costs ~0.1 s): `build_layout`, then the goal redraw (Goal1, `build_goal_position`)
    or the goal button's xy (Button1, `build_goal_button`)."""
    task = env.unwrapped.task
    rg = task.random_generator
    rg.set_random_seed(seed)
    layout = {k: np.asarray(v)[:2].copy() for k, v in rg.build_layout().items()}
    if hasattr(task, "buttons"):
        layout["goal"] = layout[f"button{rg.choice(task.buttons.num)}"]
    else:
        rg.layout = dict(layout)
        del rg.layout["goal"]
        for _ in range(10000):
            if rg.sample_goal_position():
                break
        layout["goal"] = rg.layout["goal"]
    return layout


def record_layouts(env, task_key: str, out_dir: str) -> None:
    env.reset(seed=0)
    layouts = [reset_layout_draw(env, 100_000 + i) for i in range(LAYOUTS)]
    names = list(layouts[0])
    np.savez_compressed(
        os.path.join(out_dir, f"safetygym_{task_key}_layouts.npz"),
        names=np.array(names), xy=np.stack([np.stack([lay[k] for k in names]) for lay in layouts]).astype(np.float32),
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="tests/data")
    parser.add_argument("--task", choices=sorted(TASKS), nargs="*", default=sorted(TASKS))
    parser.add_argument("--layouts-only", action="store_true", help="only the layouts file")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    for task_key in args.task:
        if args.layouts_only:
            record_layouts(safety_gymnasium.make(TASKS[task_key]), task_key, args.out)
        else:
            record(task_key, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
