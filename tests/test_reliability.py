"""What the library guarantees when inputs, files or other processes misbehave (docs/reliability.md).

Tiny and CPU-fast: property tests of the fail-closed shield, checkpoint integrity, the run-folder lock,
file modes and the clear one-line errors of the readers and command-line tools.
"""

from __future__ import annotations

import json
import math
import os
import re
import socket
import stat
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from envs_mjx.render import main as render_main
from envs_mjx.render import save_figure
from tasrl_jax import checkpoint as ckpt
from tasrl_jax import reports
from tasrl_jax.atomic import OutputError
from tasrl_jax.config import SACConfig, SafetyConfig
from tasrl_jax.progress import MetricsWriter
from tasrl_jax.runlock import LOCK_FILE, RunLockError, run_lock
from tasrl_jax.runs import read_threshold
from tasrl_jax.sac.networks import make_sac_networks
from tasrl_jax.shield import check_threshold, make_shield_fn, shield_action, shield_decision
from tasrl_jax.tasrl.networks import make_safety_networks

ROOT = Path(__file__).resolve().parents[1]
B, A, OBS = 6, 2, 2
# No subnormals: XLA on the CPU flushes them to zero, so a box bound of 1e-45 would read as 0.
ANY_FLOAT = st.floats(width=32, allow_nan=True, allow_infinity=True, allow_subnormal=False)
FINITE = st.floats(-1e6, 1e6, width=32, allow_subnormal=False)


# --- the fail-closed shield (Algorithm 2) -------------------------------------------------------------
def _rows(shape, elements=ANY_FLOAT):
    return hnp.arrays(np.float32, shape, elements=elements)


@st.composite
def _boxes(draw):
    low = np.array(draw(st.lists(st.floats(-10, 10, width=32, allow_subnormal=False), min_size=A, max_size=A)))
    width = np.array(draw(st.lists(st.floats(2.0**-10, 20, width=32), min_size=A, max_size=A)))
    low, width = low.astype(np.float32), width.astype(np.float32)
    return low, (low + width).astype(np.float32)


_decide = jax.jit(lambda task, safe, q, t, low, high, obs: shield_decision(task, safe, q, t, low=low, high=high,
                                                                            obs=obs))


def _check_contract(obs, task, safe, q, threshold, box):
    low, high = box
    action, info = _decide(task, safe, q, np.float32(threshold), low, high, obs)
    action, used, non_finite, fallback = map(np.asarray, (action, *info))
    expected_non_finite = (~np.isfinite(obs).all(-1) | ~np.isfinite(task).all(-1) | ~np.isfinite(q)
                           | math.isnan(threshold))  # T = +inf is "shield off", −inf "always π_safe"
    with np.errstate(invalid="ignore"):
        above = q > np.float32(threshold)
    np.testing.assert_array_equal(non_finite, expected_non_finite)
    np.testing.assert_array_equal(used, expected_non_finite | above)  # fail closed, else exactly Algorithm 2
    assert np.isfinite(action).all()
    assert (action >= low).all() and (action <= high).all()
    safe_finite = np.isfinite(safe).all(-1)
    np.testing.assert_array_equal(fallback, used & ~safe_finite)
    rows = used & safe_finite
    np.testing.assert_array_equal(action[rows], np.clip(safe, low, high)[rows])
    np.testing.assert_array_equal(action[fallback], np.broadcast_to((low + high) / 2, action.shape)[fallback])
    np.testing.assert_array_equal(action[~used], np.clip(task, low, high)[~used])


@settings(max_examples=300, deadline=None)
@given(obs=_rows((B, OBS)), task=_rows((B, A)), safe=_rows((B, A)), q=_rows((B,)), threshold=ANY_FLOAT, box=_boxes())
def test_shield_fails_closed_on_any_input(obs, task, safe, q, threshold, box):
    _check_contract(obs, task, safe, q, threshold, box)


@settings(max_examples=200, deadline=None)
@given(obs=_rows((B, OBS), FINITE), task=_rows((B, A), FINITE), safe=_rows((B, A), FINITE), q=_rows((B,), FINITE),
       threshold=FINITE, box=_boxes())
def test_shield_on_finite_inputs_is_algorithm_2(obs, task, safe, q, threshold, box):
    """Finite inputs (the ordinary case, drawn densely): the task action passes exactly when Q_adv <= T."""
    _check_contract(obs, task, safe, q, threshold, box)


def test_shield_non_finite_cases_named_in_the_issue():
    """The issue's cases: NaN/±inf in the obs or the task action, a NaN Q_adv or threshold, a NaN π_safe;
    and T = +inf, the summary's explicit "no shield", which lets finite rows pass but not a NaN obs."""
    task, safe = np.full((5, 2), 0.5, np.float32), np.full((5, 2), -0.25, np.float32)
    obs = np.array([[-50, 4.6], [np.nan, 4.6], [np.inf, 4.6], [-np.inf, 4.6], [-50, 4.6]], np.float32)
    q = np.array([0.1, 0.1, 0.1, 0.1, np.nan], np.float32)
    action, info = shield_decision(task, safe, q, 0.849, low=-1.0, high=1.0, obs=obs)
    np.testing.assert_array_equal(info.used_safety, [False, True, True, True, True])
    np.testing.assert_array_equal(info.non_finite_input, [False, True, True, True, True])
    np.testing.assert_array_equal(action[:, 0], [0.5, -0.25, -0.25, -0.25, -0.25])
    bad_task = np.array([[np.nan, 0.0], [np.inf, 0.0]], np.float32)
    action, used = shield_action(bad_task, safe[:2], np.zeros(2, np.float32), 1e9, low=-1.0, high=1.0)
    assert bool(used.all()) and np.asarray(action).tolist() == [[-0.25, -0.25]] * 2
    action, info = shield_decision(task[:1], safe[:1], q[:1], math.nan, low=-1.0, high=1.0)
    assert bool(info.used_safety[0]) and bool(info.non_finite_input[0])
    action, info = shield_decision(task[:1], np.full((1, 2), np.nan), np.ones(1), 0.0, low=[-0.1, -0.1],
                                   high=[0.1, 0.1])
    assert bool(info.fallback[0]) and np.asarray(action).tolist() == [[0.0, 0.0]]  # the centre of the box
    action, info = shield_decision(task, safe, np.zeros(5, np.float32), math.inf, low=-1.0, high=1.0, obs=obs)
    np.testing.assert_array_equal(info.used_safety, [False, True, True, True, False])


def _tiny_shield_fn():
    sac = SACConfig(hidden_sizes=(8,))
    adversary = make_sac_networks(sac, OBS, A, -np.ones(A), np.ones(A), observation_scale=np.ones(OBS))
    safety = make_safety_networks(SafetyConfig(hidden_sizes=(8,), vae_hidden_sizes=(8,)), OBS, A, -np.ones(A),
                                  np.ones(A))
    key = jax.random.PRNGKey(0)
    adversary_policy, adversary_critic = adversary.init(key)
    params = {"adversary": _Params(adversary_policy, adversary_critic), "safety": safety.init(key).policy}
    return jax.jit(make_shield_fn(safety, adversary)), params


class _Params:
    def __init__(self, policy, critic):
        self.policy, self.critic = policy, critic


jax.tree_util.register_pytree_node(_Params, lambda p: ((p.policy, p.critic), None), lambda _, c: _Params(*c))


def test_composed_shield_hands_non_finite_observations_to_the_fallback():
    """Shield.act's function (Q_adv and π_safe networks): a NaN obs makes π_safe's output NaN too, so the
    row gets the centre of the box, flagged, with any threshold (the issue's −1e9 and 1e9 included)."""
    act, params = _tiny_shield_fn()
    obs = jnp.array([[-50.0, 4.6], [jnp.nan, 4.6], [jnp.inf, 0.0]])
    task = jnp.full((3, 2), 0.5)
    for threshold in (-1e9, 1e9):
        action, used = act(params, obs, task, None, threshold)
        assert bool(used[1]) and bool(used[2]) and bool(used[0]) == (threshold < 0)
        assert np.isfinite(np.asarray(action)).all() and np.abs(np.asarray(action)).max() <= 1.0
    action, used = act(params, obs, jnp.array([[jnp.nan, 0.0]] * 3), jax.random.PRNGKey(1), 1e9)
    assert bool(used.all()) and np.isfinite(np.asarray(action)).all()


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, "0.8x", None, [0.8]])
def test_non_finite_threshold_is_refused(value):
    with pytest.raises(ValueError, match="T_shield must be a finite number"):
        check_threshold(value)
    assert check_threshold("0.849") == pytest.approx(0.849)


# A NaN / inf in threshold.json is refused once the loader (runs.read_threshold) calls check_threshold.
@pytest.mark.parametrize("text", ['{"threshold": "x"}', "[1]", '{"rule": "q"}'])
def test_threshold_file_with_bad_value_names_the_file(tmp_path, text):
    (tmp_path / "threshold.json").write_text(text)
    with pytest.raises(ValueError, match="threshold.json is not a valid threshold file"):
        read_threshold(tmp_path)


def test_threshold_file_of_random_bytes_names_the_file(tmp_path):
    (tmp_path / "threshold.json").write_bytes(np.random.default_rng(0).bytes(300))
    with pytest.raises(ValueError, match="threshold.json is not a valid threshold file"):
        read_threshold(tmp_path)


# --- checkpoint integrity -----------------------------------------------------------------------------
def _saved_checkpoint(run_dir):
    tree = {"critic": {"kernel": jax.random.normal(jax.random.PRNGKey(0), (64, 64)), "bias": jnp.ones(64)}}
    folder = ckpt.save_checkpoint(run_dir, 3, {"params": tree})
    return folder, {"params": jax.eval_shape(lambda: tree)}, tree


def test_checkpoint_records_a_sha256_per_file_and_loads_when_intact(tmp_path):
    folder, target, tree = _saved_checkpoint(tmp_path)
    checksums = ckpt.read_meta(tmp_path)["checksums"]
    files = sorted(p.relative_to(folder).as_posix() for p in (folder / "params").rglob("*") if p.is_file())
    assert sorted(checksums) == files and all(len(h) == 64 for h in checksums.values())
    restored = ckpt.restore_checkpoint(tmp_path, target)["params"]
    np.testing.assert_array_equal(restored["critic"]["kernel"], tree["critic"]["kernel"])


def test_flipped_bytes_in_a_weight_file_fail_the_load_naming_the_file(tmp_path):
    folder, target, _ = _saved_checkpoint(tmp_path)
    # The array data: orbax's (ocdbt) data files live in folders named d/; the kernel's is the largest.
    data_files = [p for p in (folder / "params").rglob("*") if p.is_file() and p.parent.name == "d"]
    weights = max(data_files, key=lambda p: p.stat().st_size)
    data = bytearray(weights.read_bytes())
    assert len(data) > 4000
    data[1000:3000] = np.random.default_rng(3).bytes(2000)  # 2 000 random bytes, size unchanged
    weights.write_bytes(bytes(data))
    with pytest.raises(ckpt.CheckpointError, match=f"checkpoint file {weights} is corrupt: its SHA-256"):
        ckpt.restore_checkpoint(tmp_path, target)


def test_checkpoint_without_checksums_still_loads(tmp_path):
    """A checkpoint saved before checksums were recorded: meta.json without "checksums" loads unverified."""
    folder, target, tree = _saved_checkpoint(tmp_path)
    meta = json.loads((folder / ckpt.META_FILE).read_text())
    del meta["checksums"]
    (folder / ckpt.META_FILE).write_text(json.dumps(meta))
    restored = ckpt.restore_checkpoint(tmp_path, target)["params"]
    np.testing.assert_array_equal(restored["critic"]["bias"], tree["critic"]["bias"])


def test_a_relative_run_folder_saves_and_loads(tmp_path, monkeypatch):
    """orbax wants absolute paths; a relative --out such as runs/nav1 must work all the same."""
    monkeypatch.chdir(tmp_path)
    _, target, tree = _saved_checkpoint(Path("runs") / "nav1")
    restored = ckpt.restore_checkpoint(Path("runs") / "nav1", target)["params"]
    np.testing.assert_array_equal(restored["critic"]["kernel"], tree["critic"]["kernel"])


@pytest.mark.parametrize("content", [np.random.default_rng(1).bytes(500), b"[1, 2]", b"\xff\xfe{"])
def test_corrupt_config_json_is_one_clear_error_naming_the_file(tmp_path, content):
    (tmp_path / ckpt.CONFIG_FILE).write_bytes(content)
    with pytest.raises(ckpt.CheckpointError) as info:
        ckpt.load_config_dict(tmp_path)
    message = str(info.value)
    assert "\n" not in message and ckpt.CONFIG_FILE in message and str(tmp_path) in message


def test_observations_of_the_wrong_shape_are_a_clear_error():
    networks = make_sac_networks(SACConfig(hidden_sizes=(8,)), OBS, A, -np.ones(A), np.ones(A))
    policy, critic = networks.init(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"SAC observations must have shape \(\.\.\., 2\), got \(3, 5\)"):
        networks.mode(policy, jnp.zeros((3, 5)))
    with pytest.raises(ValueError, match=r"SAC critic actions must have shape \(\.\.\., 2\), got \(3, 1\)"):
        networks.q_values(critic, jnp.zeros((3, 2)), jnp.zeros((3, 1)))
    assert networks.mode(policy, jnp.zeros((3, 2))).shape == (3, 2)


# --- file modes, NaN in metrics, full disks ---------------------------------------------------------
@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def _result():
    row = {"env": "nav1", "algo": "sac", "place": "policy", "perturbation": "random", "rate": 0.0, "factor": 1.0,
           "threshold": None, "episodes": 2, "violations": 1, "success": 0.5, "return": -3.0, "shield_rate": None,
           "length": 10.0, "seed": 0, "train_seed": 0}
    return {"sweep": "perturbation", "env": "nav1", "seed": 0, "episodes": 2, "runs": "runs/nav1",
            "modes": ["random"], "rates": [0.0], "factors": [1.0], "places": ["policy"], "algos": {"sac": {}},
            "rows": [row]}


def _mode(path):
    return stat.S_IMODE(Path(path).stat().st_mode)


def test_files_are_written_with_the_umask(tmp_path, umask_022):
    ckpt.write_json_atomic(tmp_path / "a.json", {"x": 1})
    paths = reports.write_results(_result(), tmp_path / "results")
    fig = plt.figure()
    save_figure(fig, str(tmp_path / "fig.png"))
    writer = MetricsWriter(tmp_path / "run")
    writer.write([{"iteration": 1, "loss": 0.5}])
    written = [tmp_path / "a.json", *paths.values(), tmp_path / "fig.png", writer.csv_path, writer.jsonl_path]
    assert {str(p): oct(_mode(p)) for p in written} == {str(p): "0o644" for p in written}


def test_nan_is_written_as_nan_in_metrics_csv_also_after_a_resume(tmp_path):
    rows = [{"iteration": i, "loss": 0.5, "eval": math.nan} for i in (1, 2, 3)]
    MetricsWriter(tmp_path).write(rows)
    assert (tmp_path / "metrics.csv").read_text().splitlines()[1] == "1,0.5,nan"
    resumed = MetricsWriter(tmp_path, resume_from=2)
    resumed.write([{"iteration": 3, "loss": 0.25, "eval": math.nan}])
    assert (tmp_path / "metrics.csv").read_text().splitlines() == ["iteration,loss,eval", "1,0.5,nan", "2,0.5,nan",
                                                                    "3,0.25,nan"]


def _full_disk(monkeypatch):
    def fsync(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", fsync)


def test_full_disk_during_results_writes_is_one_error_and_leaves_no_temp_file(tmp_path, monkeypatch):
    out = tmp_path / "results"
    reports.write_results(_result(), out)
    before = {p.name: p.read_bytes() for p in (out / "nav1").iterdir()}
    _full_disk(monkeypatch)
    changed = dict(_result(), seed=7)
    with pytest.raises(OutputError, match=r"cannot write .*nav1/perturbation\.csv: No space left on device"):
        reports.write_results(changed, out)
    with pytest.raises(OutputError, match=r"cannot write .*x\.json: No space left on device"):
        ckpt.write_json_atomic(out / "x.json", {"a": 1})
    assert {p.name: p.read_bytes() for p in (out / "nav1").iterdir()} == before  # no temp file, old files kept
    assert sorted(p.name for p in out.iterdir()) == ["nav1"]


def test_full_disk_during_metrics_writes_cuts_both_files_back(tmp_path, monkeypatch):
    writer = MetricsWriter(tmp_path)
    writer.write([{"iteration": 1, "loss": 0.5}])
    files = lambda: {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}  # noqa: E731
    before = files()
    _full_disk(monkeypatch)
    with pytest.raises(OutputError, match=r"cannot write .*metrics\.csv: No space left on device"):
        writer.write([{"iteration": 2, "loss": 0.25}])
    assert files() == before


# --- command-line tools: one line, no traceback -------------------------------------------------------
def _one_line_error(result):
    assert result.returncode != 0 and "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) <= 3, result.stderr  # argparse may print its usage line first
    return lines[-1]


def test_progress_on_a_missing_folder_is_one_line(tmp_path):
    result = subprocess.run([sys.executable, "-m", "tasrl_jax.progress", str(tmp_path / "nope"), "--out",
                             str(tmp_path / "p.png")], capture_output=True, text=True, cwd=ROOT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert f"no metrics.jsonl in {tmp_path / 'nope'}" in _one_line_error(result)


@pytest.mark.parametrize("arrays, message", [
    ({"positions": np.zeros((4, 2))}, r"'positions' must have shape \(N, T, 2\), got \(4, 2\)"),
    ({"positions": np.zeros((2, 4, 3))}, r"'positions' must have shape \(N, T, 2\), got \(2, 4, 3\)"),
    ({"positions": np.zeros((2, 4, 2)), "valid": np.ones(4, bool)}, r"'valid' must have shape \(2, 4\)"),
    ({"positions": np.zeros((2, 4, 2)), "shielded": np.ones((4, 2), bool)}, r"'shielded' must have shape"),
])
def test_render_refuses_trajectories_of_the_wrong_rank(tmp_path, capsys, arrays, message):
    path = tmp_path / "episodes.npz"
    np.savez(path, **arrays)
    with pytest.raises(SystemExit) as exit_info:
        render_main(["nav1", "--trajectories", str(path), "--out", str(tmp_path / "x.png")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert str(path) in err and re.search(message, err)
    assert not (tmp_path / "x.png").exists()


def test_render_refuses_a_file_that_is_not_an_npz(tmp_path, capsys):
    path = tmp_path / "episodes.npz"
    path.write_bytes(np.random.default_rng(2).bytes(200))
    with pytest.raises(SystemExit):
        render_main(["nav1", "--trajectories", str(path)])
    assert f"cannot read {path} as an .npz" in capsys.readouterr().err


# --- one writer per run folder ------------------------------------------------------------------------
# The child loads runlock.py by path: it imports nothing else, so it starts in a fraction of a second.
HOLDER = """
import importlib.util, sys, time
spec = importlib.util.spec_from_file_location("runlock", sys.argv[1])
runlock = importlib.util.module_from_spec(spec); spec.loader.exec_module(runlock)
with runlock.run_lock(sys.argv[2]):
    print("locked", flush=True)
    sys.stdin.read()
"""


def _holder_process(folder):
    child = subprocess.Popen([sys.executable, "-c", HOLDER, str(ROOT / "tasrl_jax" / "runlock.py"), str(folder)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "locked"
    return child


def test_a_second_writer_is_refused_naming_the_holder(tmp_path):
    child = _holder_process(tmp_path)
    try:
        holder = json.loads((tmp_path / LOCK_FILE).read_text())
        assert holder["pid"] == child.pid and holder["host"] == socket.gethostname()
        with pytest.raises(RunLockError, match=f"in use by another writer: pid {child.pid} on host"):
            with run_lock(tmp_path):
                pass
    finally:
        child.stdin.close()
        child.wait(timeout=30)
    assert not (tmp_path / LOCK_FILE).exists()  # released when the holder left
    with run_lock(tmp_path) as path:  # free again
        assert json.loads(path.read_text())["pid"] == os.getpid()
    assert not path.exists()


RACER = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("runlock", sys.argv[1])
runlock = importlib.util.module_from_spec(spec); spec.loader.exec_module(runlock)
try:
    with runlock.run_lock(sys.argv[2]):
        print("won", flush=True)
        sys.stdin.read()
except runlock.RunLockError as error:
    print("refused", error, flush=True)
"""


def test_of_writers_started_together_exactly_one_gets_the_folder(tmp_path):
    racers = [subprocess.Popen([sys.executable, "-c", RACER, str(ROOT / "tasrl_jax" / "runlock.py"), str(tmp_path)],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for _ in range(4)]
    try:
        answers = sorted(racer.stdout.readline().split()[0] for racer in racers)
    finally:
        for racer in racers:
            racer.stdin.close()
            racer.wait(timeout=30)
    assert answers == ["refused", "refused", "refused", "won"]


def test_a_stale_lock_of_a_dead_process_is_taken_over_with_a_message(tmp_path, capsys):
    child = _holder_process(tmp_path)
    child.kill()  # no clean exit: the lock file stays behind
    child.wait(timeout=30)
    child.stdin.close()
    assert json.loads((tmp_path / LOCK_FILE).read_text())["pid"] == child.pid
    with run_lock(tmp_path) as path:
        assert json.loads(path.read_text())["pid"] == os.getpid()
        with run_lock(tmp_path):  # nested in the holding process: allowed
            pass
        assert path.exists()
    assert f"taking over the stale lock {path}: pid {child.pid}" in capsys.readouterr().err
    assert not path.exists()


def test_a_lock_from_another_host_is_never_taken_over(tmp_path):
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": 1, "host": "elsewhere.example", "command": "train.py"}))
    with pytest.raises(RunLockError, match=r"pid 1 on host elsewhere\.example .*delete .*run\.lock"):
        with run_lock(tmp_path):
            pass


def test_a_lock_on_a_path_that_is_a_file_is_one_clear_error(tmp_path):
    (tmp_path / "out").write_text("x")
    with pytest.raises(RunLockError, match="cannot use .*out as a run folder"):
        with run_lock(tmp_path / "out"):
            pass
