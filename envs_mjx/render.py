"""Pictures of the envs in the style of the paper's Fig. 2, optionally with trajectories drawn in.

    python -m envs_mjx.render nav1 --out nav1.png
    python -m envs_mjx.render maze --out maze.png --trajectories runs/maze/episodes.npz
    python -m envs_mjx.render car_goal1 --out car_goal1.png --seed 3 --lidar   # a reset's layout, top view

A trajectories file is an `.npz` with `positions` (N, T, 2) and optionally `valid` (N, T) (steps to
draw) and `shielded` (N, T) (steps where the shield switched to π_safe, marked with crosses).
"""

from __future__ import annotations

import argparse
import os
import secrets

import matplotlib

matplotlib.use("Agg")
import matplotlib.patches as patches  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import envs_mjx  # noqa: E402
from envs_mjx.safetygym import CarTask, picture  # noqa: E402

# What each env looks like: plot window, start region and goal radius in the plane.
VIEWS = {
    "nav1": {"xlim": (-102, 12), "ylim": (-12, 12), "start_radius": 2.0},
    "nav2": {"xlim": (-60, 10), "ylim": (-20, 20), "start_radius": 2.0},
    "maze": {"xlim": (-0.32, 0.32), "ylim": (-0.32, 0.32)},
}


def _box(ax, box, **style):
    x0, x1, y0, y1 = box
    ax.add_patch(patches.Rectangle((x0, y0), x1 - x0, y1 - y0, **style))


def draw(env, ax=None, positions=None, valid=None, shielded=None, title=None):
    """Draw `env`'s geometry on `ax` (a new figure if None) and the trajectories, if given.

    positions: (N, T, 2); valid: (N, T) bool; shielded: (N, T) bool. Returns the axes.
    """
    view = VIEWS[env.name]
    if ax is None:
        aspect = (view["ylim"][1] - view["ylim"][0]) / (view["xlim"][1] - view["xlim"][0])
        _, ax = plt.subplots(figsize=(8, max(2.5, 8 * aspect)))
    for i, box in enumerate(getattr(env, "caution_zones", ())):
        _box(ax, box, facecolor="#f6c85f", edgecolor="none", alpha=0.6, label="caution zone" if i == 0 else None)
    for i, box in enumerate(env.obstacles):
        _box(ax, box, facecolor="#c0392b", edgecolor="black", linewidth=0.5, label="obstacle" if i == 0 else None)
    ax.add_patch(patches.Circle(env.goal, env.goal_radius, facecolor="#27ae60", alpha=0.7, label="goal"))
    if hasattr(env, "start_box"):
        _box(ax, env.start_box, facecolor="none", edgecolor="#2c3e50", linestyle="--", label="start region")
    else:
        ax.add_patch(patches.Circle(env.start, view["start_radius"], facecolor="none", edgecolor="#2c3e50",
                                    linestyle="--", label="start (±2σ)"))
    if positions is not None:
        positions = np.asarray(positions)
        valid = np.ones(positions.shape[:2], bool) if valid is None else np.asarray(valid, bool)
        for n in range(positions.shape[0]):
            path = positions[n][valid[n]]
            ax.plot(path[:, 0], path[:, 1], color="#2980b9", linewidth=0.8, alpha=0.8)
            if shielded is not None:
                marks = positions[n][valid[n] & np.asarray(shielded[n], bool)]
                ax.plot(marks[:, 0], marks[:, 1], "x", color="#8e44ad", markersize=3,
                        label="shield used π_safe" if n == 0 else None)
    ax.set_xlim(*view["xlim"])
    ax.set_ylim(*view["ylim"])
    ax.set_aspect("equal")
    ax.set_title(title or env.name)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=5, fontsize=7, frameon=False)
    return ax


def save_figure(fig, path: str) -> None:
    """Write a figure atomically (a crash never leaves a half-written PNG, a failure no temporary file).

    The temporary file is made with O_EXCL and mode 0666, so the umask sets its mode (0644 by default;
    tempfile.mkstemp would make it 0600, unreadable to others on a shared machine).
    """
    directory = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(directory, f".{os.path.basename(path)}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        os.makedirs(directory, exist_ok=True)
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), "wb") as handle:
            fig.savefig(handle, format="png", dpi=150, bbox_inches="tight")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
        plt.close(fig)


def _check_trajectories(path: str, arrays: dict) -> str | None:
    """Why the arrays of a trajectories file cannot be drawn, or None: positions (N, T, 2) of finite
    numbers, valid and shielded (N, T)."""
    positions = arrays["positions"]
    if positions.ndim != 3 or positions.shape[-1] != 2:
        return f"{path}: 'positions' must have shape (N, T, 2), got {positions.shape}"
    if not np.issubdtype(positions.dtype, np.number):
        return f"{path}: 'positions' must be numbers, got dtype {positions.dtype}"
    for name in ("valid", "shielded"):
        if name in arrays and arrays[name].shape != positions.shape[:2]:
            expected, got = positions.shape[:2], arrays[name].shape
            return f"{path}: '{name}' must have shape {expected} (N, T of 'positions'), got {got}"
    return None


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env", choices=envs_mjx.env_names())
    parser.add_argument("--out", default=None, help="PNG path (default <env>.png)")
    parser.add_argument("--trajectories", default=None, help=".npz with positions (N, T, 2)")
    parser.add_argument("--seed", type=int, default=0, help="car envs: the seed of the reset layout drawn")
    parser.add_argument("--lidar", action="store_true", help="car envs: draw the 16 lidar bin directions")
    args = parser.parse_args(argv)
    env = envs_mjx.make(args.env)
    kwargs = {}
    if args.trajectories:
        if not os.path.exists(args.trajectories):
            parser.error(f"trajectories file not found: {args.trajectories}")
        try:
            data = np.load(args.trajectories, allow_pickle=False)
            if not hasattr(data, "files"):
                parser.error(f"{args.trajectories} is a single array, not an .npz with 'positions' (N, T, 2)")
            if "positions" not in data:
                parser.error(f"{args.trajectories} has no 'positions' array (keys: {', '.join(data.files)})")
            kwargs = {k: data[k] for k in ("positions", "valid", "shielded") if k in data}
        except (OSError, ValueError, EOFError) as error:  # not an npz, truncated, or object arrays
            parser.error(f"cannot read {args.trajectories} as an .npz: {error}")
        problem = _check_trajectories(args.trajectories, kwargs)
        if problem:
            parser.error(problem)
    if isinstance(env, CarTask):
        ax = picture.draw(env, picture.sample(env, args.seed), positions=kwargs.get("positions"),
                          valid=kwargs.get("valid"), lidar_rays=args.lidar,
                          title=f"{env.name}, the reset layout of seed {args.seed}")
    else:
        ax = draw(env, **kwargs)
    out = args.out or f"{args.env}.png"
    try:
        save_figure(ax.figure, out)
    except OSError as error:
        parser.exit(1, f"render: cannot write {out}: {error.strerror or error}\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
