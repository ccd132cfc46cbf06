"""car_goal1 / car_button1 layouts against 1 000 recorded Safety-Gymnasium 1.0.0 layouts per task
(`tools/record_safetygym.py --layouts-only`): keepouts never violated, and the hazard-goal distances
distributed alike by two-sample Kolmogorov-Smirnov tests.

Each KS test is at significance level ALPHA = 0.01 on 1 000 independent layouts a side (one distance per
layout: the goal to hazard0, and the goal to its nearest hazard); the four tests together would fail a
correct sampler with probability <= 4 %. The seeds are fixed, so the outcome is reproducible.
"""

import pathlib

import jax
import numpy as np
import pytest
from scipy import stats

from envs_mjx.safetygym import CarTask

DATA = pathlib.Path(__file__).parent / "data"
TASKS = ("goal1", "button1")
ALPHA = 0.01
LAYOUTS = 1000
TOLERANCE = 1e-5  # float32 positions: a candidate accepted at exactly the keepout may read 1e-7 closer


def recorded(task: str) -> dict[str, np.ndarray]:
    """Safety-Gymnasium's layouts as {name: (LAYOUTS, 2)}; Button1's `goal` is the goal button."""
    data = np.load(DATA / f"safetygym_{task}_layouts.npz")
    return {str(n): data["xy"][:, i].astype(np.float64) for i, n in enumerate(data["names"])}


def sampled(env: CarTask, seed: int = 0) -> dict[str, np.ndarray]:
    """LAYOUTS resets of our sampler (one jit) as {name: (LAYOUTS, 2)}; Button1's `goal` is the goal button's
    xy, as in the recorded file. `lax.map`, not `vmap`: a vmapped rejection loop runs every layout for the
    batch's largest number of whole-layout attempts (Button1: mean 54, max ~440 in 1 000), 8x the work."""
    keys = jax.random.split(jax.random.PRNGKey(seed), LAYOUTS)
    xy, _, goal_button = jax.jit(lambda k: jax.lax.map(env.sample_reset_layout, k))(keys)
    xy, goal_button = np.asarray(xy, np.float64), np.asarray(goal_button)
    out = {n: xy[:, i] for i, n in enumerate(env.placement.names)}
    if env.task == "button1":
        out["goal"] = np.stack([out[f"button{b}"][k] for k, b in enumerate(goal_button)])
    return out


def keepout_violations(layouts: dict[str, np.ndarray], env: CarTask) -> list[str]:
    """Every pair (and every object outside its shrunk extents) closer than the keepouts allow. Button1's
    goal sits on a button, so it is left out there."""
    names = [n for n in env.placement.names if not (env.task == "button1" and n == "goal")]
    keep = dict(zip(env.placement.names, env.placement.keepouts.astype(np.float64)))
    problems = []
    for i, a in enumerate(names):
        bound = 1.5 - keep[a] + TOLERANCE
        if np.abs(layouts[a]).max() > bound:
            problems.append(f"{a} outside +-{bound:.3f}")
        for b in names[:i]:
            dist = np.linalg.norm(layouts[a] - layouts[b], axis=-1)
            if dist.min() < keep[a] + keep[b] - TOLERANCE:
                problems.append(f"{a}-{b} {dist.min():.4f} < {keep[a] + keep[b]:.3f}")
    return problems


def hazard_goal_distances(layouts: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    hazards = np.stack([v for k, v in sorted(layouts.items()) if k.startswith("hazard")], 1)  # (L, H, 2)
    dist = np.linalg.norm(hazards - layouts["goal"][:, None], axis=-1)
    return {"goal-hazard0": dist[:, 0], "goal-nearest hazard": dist.min(1)}


@pytest.fixture(scope="module", params=TASKS)
def layouts(request):
    env = CarTask(request.param)
    return env, sampled(env), recorded(request.param)


def test_recorded_file_has_the_placement_objects(layouts):
    env, ours, theirs = layouts
    assert set(theirs) == set(ours) == set(env.placement.names)
    assert all(v.shape == (LAYOUTS, 2) for v in theirs.values())


def test_keepouts_never_violated(layouts):
    """Ours, and Safety-Gymnasium's under our keepout table (which checks the table itself)."""
    env, ours, theirs = layouts
    assert keepout_violations(ours, env) == []
    assert keepout_violations(theirs, env) == []


def test_hazard_goal_distances_pass_ks(layouts):
    env, ours, theirs = layouts
    mine, ref = hazard_goal_distances(ours), hazard_goal_distances(theirs)
    for name in mine:
        result = stats.ks_2samp(mine[name], ref[name])
        print(f"{env.task} {name}: KS D = {result.statistic:.4f}, p = {result.pvalue:.3f}, "
              f"means {mine[name].mean():.4f} / {ref[name].mean():.4f}")
        assert result.pvalue > ALPHA, (env.task, name, result.statistic, result.pvalue)
