"""`python -m envs_mjx.render car_goal1 / car_button1` writes a PNG of a reset layout (no physics compiled)."""

import numpy as np
import pytest

from envs_mjx.render import main as render_main


@pytest.mark.parametrize("name", ["car_goal1", "car_button1"])
def test_render_writes_a_layout_png(tmp_path, name):
    out = tmp_path / f"{name}.png"
    positions = np.cumsum(np.full((2, 30, 2), 0.02), axis=1)
    np.savez(tmp_path / "traj.npz", positions=positions)
    render_main([name, "--out", str(out), "--seed", "3", "--lidar", "--trajectories", str(tmp_path / "traj.npz")])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 10_000  # a drawn figure, not an empty canvas
