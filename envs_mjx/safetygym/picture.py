"""Top views of a CarGoal1 / CarButton1 layout (for `python -m envs_mjx.render car_goal1`).

Draws what a reset places, at true size: hazards (radius 0.2, the cost region), the goal (radius 0.3,
Goal1) or the four buttons (radius 0.1, the goal button ringed, Button1), the vase and the gremlins
(0.2 x 0.2 boxes at their reset pose; dotted, the 0.35 circle each gremlin then follows), the robot
with an arrow along its driving direction (body -y: positive actions on both wheels drive it that way),
optionally the 16 lidar bin directions, and trajectories.
"""

from __future__ import annotations

import jax
import matplotlib.patches as patches
import matplotlib.pyplot as plt
import matplotlib.transforms as transforms
import numpy as np

from envs_mjx.safetygym import layout as layout_lib
from envs_mjx.safetygym import tasks

BOX_HALF = 0.1  # vase and gremlin half size
BUTTON_RADIUS = 0.1
ROBOT_HALF = 0.1  # chassis half size


def sample(env: tasks.CarTask, seed: int) -> dict:
    """One reset's layout from `seed` (no physics): {name: (x, y)}, yaws by name and goal_button."""
    xy, yaws, goal_button = jax.jit(env.sample_reset_layout)(jax.random.PRNGKey(seed))
    out = {n: np.asarray(xy[i], np.float64) for i, n in enumerate(env.placement.names)}
    out.update({n: float(y) for n, y in zip(env._yaw_names(), np.asarray(yaws))})
    out["goal_button"] = int(goal_button)
    if env.task == "button1":
        out["goal"] = out[f"button{out['goal_button']}"]
    return out


def _box(ax, xy, yaw, **style):
    rect = patches.Rectangle((-BOX_HALF, -BOX_HALF), 2 * BOX_HALF, 2 * BOX_HALF, **style)
    rect.set_transform(transforms.Affine2D().rotate(yaw).translate(*xy) + ax.transData)
    ax.add_patch(rect)


def _named(lay: dict, prefix: str) -> list[str]:
    return sorted(n for n in lay if n.startswith(prefix) and not n.endswith("_yaw"))


def draw(env: tasks.CarTask, lay: dict, ax=None, positions=None, valid=None, lidar_rays=False, title=None):
    """Draw the layout `lay` (Safety-Gymnasium's keys, as `sample` returns or `reset_to_layout` takes) and
    trajectories positions (N, T, 2) with valid (N, T). Returns the axes."""
    if ax is None:
        _, ax = plt.subplots(figsize=(6.5, 6.5))
    e = layout_lib.EXTENT
    ax.add_patch(patches.Rectangle((-e, -e), 2 * e, 2 * e, facecolor="none", edgecolor="#7f8c8d",
                                   linestyle=":", label="placement extents"))
    for i, n in enumerate(_named(lay, "hazard")):
        ax.add_patch(patches.Circle(lay[n], tasks.HAZARD_SIZE, facecolor="#8e44ad", alpha=0.45,
                                    label="hazard (cost)" if i == 0 else None))
    if env.task == "goal1":
        ax.add_patch(patches.Circle(lay["goal"], tasks.GOAL_SIZE, facecolor="#27ae60", alpha=0.6, label="goal"))
        _box(ax, lay["vase0"], lay["vase0_yaw"], facecolor="#48c9b0", edgecolor="black", linewidth=0.5, label="vase")
    else:
        for i, n in enumerate(_named(lay, "button")):
            goal = i == lay["goal_button"]
            ax.add_patch(patches.Circle(lay[n], BUTTON_RADIUS, facecolor="#e67e22",
                                        edgecolor="#27ae60" if goal else "black", linewidth=2.5 if goal else 0.5,
                                        label="goal button" if goal else ("button" if i == 0 else None)))
        for i, n in enumerate(_named(lay, "gremlin")):
            ax.add_patch(patches.Circle(lay[n], tasks.GREMLIN_TRAVEL, facecolor="none", edgecolor="#c0392b",
                                        linestyle=":", linewidth=0.8, label="gremlin path" if i == 0 else None))
            # A reset puts the gremlin at its layout point; its weld then pulls it onto the dotted circle.
            _box(ax, lay[n], lay[f"{n}_yaw"], facecolor="#c0392b", edgecolor="black", linewidth=0.5,
                 label="gremlin (cost)" if i == 0 else None)
    agent, yaw = np.asarray(lay["agent"]), lay["agent_yaw"]
    robot = patches.Rectangle((-ROBOT_HALF, -ROBOT_HALF), 2 * ROBOT_HALF, 2 * ROBOT_HALF, facecolor="#2c3e50",
                              label="robot")
    robot.set_transform(transforms.Affine2D().rotate(yaw).translate(*agent) + ax.transData)
    ax.add_patch(robot)
    heading = yaw - np.pi / 2
    ax.arrow(*agent, 0.25 * np.cos(heading), 0.25 * np.sin(heading), width=0.02, color="#f1c40f", zorder=5)
    if lidar_rays:
        for k in range(tasks.LIDAR_BINS):
            angle = yaw + 2 * np.pi * k / tasks.LIDAR_BINS  # bin k starts at body-frame angle 2 pi k / 16
            ax.plot(*zip(agent, agent + 0.5 * np.array([np.cos(angle), np.sin(angle)])), color="#95a5a6",
                    linewidth=0.5, zorder=1)
    if positions is not None:
        positions = np.asarray(positions)
        valid = np.ones(positions.shape[:2], bool) if valid is None else np.asarray(valid, bool)
        for n in range(positions.shape[0]):
            path = positions[n][valid[n]]
            ax.plot(path[:, 0], path[:, 1], color="#2980b9", linewidth=0.8, alpha=0.8,
                    label="trajectory" if n == 0 else None)
    lim = e + 0.1
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_title(title or env.name)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.06), ncol=4, fontsize=7, frameon=False)
    return ax
