"""Several devices (tasrl_jax.distributed) on CPU-simulated devices: a tiny SAC run and a TAS-RL safety
iteration split over 4 devices equal the single-device results for the same seed within float
tolerance; a checkpoint written with 4 devices loads with 1; an uneven batch and --devices 5 give
clear errors.

XLA_FLAGS=--xla_force_host_platform_device_count=4 must be set before JAX starts, so the 4-device run
is a subprocess (tests/distributed_worker.py); the 1-device reference runs beside it in a second one.
This pytest process itself has one CPU device: it restores both checkpoints here.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from tasrl_jax import checkpoint as ckpt
from tasrl_jax import distributed
from tasrl_jax.config import load_config
from tasrl_jax.driver import seed_keys
from tasrl_jax.sac.trainer import make_trainer

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
from distributed_worker import TINY, line_env  # noqa: E402

RTOL, ATOL = 1e-4, 1e-5


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("distributed")
    root = HERE.parent
    base = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env = {**base, "PYTHONPATH": os.pathsep.join(filter(None, [str(root), base.get("PYTHONPATH")]))}
    procs = {
        n: subprocess.Popen(
            [sys.executable, str(HERE / "distributed_worker.py"), str(out), str(n)], cwd=root,
            env={**env, **({"XLA_FLAGS": f"--xla_force_host_platform_device_count={n}"} if n > 1 else {})},
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )
        for n in (4, 1)
    }
    for n, proc in procs.items():
        output, _ = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"worker with {n} device(s) failed:\n{output[-4000:]}"
    return out, {n: json.loads((out / f"d{n}" / "result.json").read_text()) for n in procs}


def close(a, b):
    """Every leaf of a equals b within RTOL/ATOL (the worst leaf's name in the message otherwise)."""
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=RTOL, atol=ATOL,
                                   err_msg=jax.tree_util.keystr(path))


def test_the_worker_saw_its_devices(runs):
    _, results = runs
    assert results[4]["devices"] == 4 and results[4]["mesh"] == 4
    assert results[1]["devices"] == 1 and results[1]["mesh"] == 1
    # 2 seeds do not divide over 4 devices: the env batch is split; 4 seeds would be split instead.
    assert results[4]["layout"] == "envs" and results[4]["layout_seeds_divisible"] == "seeds"


def test_sac_on_4_devices_equals_1_device_and_its_checkpoint_loads_on_1(runs):
    out, results = runs
    assert jax.device_count() == 1  # this process: the checkpoint written with 4 devices loads here
    config = load_config("nav1", TINY)
    trainer = make_trainer(config, "task", env=line_env())
    abstract = jax.eval_shape(jax.vmap(trainer.init), seed_keys(config)[0])
    one, four = (ckpt.restore_checkpoint(out / f"d{n}" / "task", {"state": abstract})["state"] for n in (1, 4))
    close(four, one)
    # The evaluation (6 episodes per seed: padded to 8 on 4 devices, the padding dropped) agrees too.
    for name, value in results[1]["sac_eval"].items():
        np.testing.assert_allclose(results[4]["sac_eval"][name], value, rtol=RTOL, atol=ATOL, err_msg=name)
    # The restored state continues on one device.
    runner = jax.device_put(four)
    assert int(runner.iteration[0]) == config.task.num_iterations


def test_a_safety_iteration_on_4_devices_equals_1_device(runs):
    out, results = runs
    assert results[4]["safety_buffer_size"] == results[1]["safety_buffer_size"] > 0
    one, four = (np.load(out / f"d{n}" / "safety_runner.npz") for n in (1, 4))
    assert one.files == four.files
    for name in one.files:
        np.testing.assert_allclose(four[name], one[name], rtol=RTOL, atol=ATOL, err_msg=f"leaf {name}")


def test_uneven_batches_and_too_many_devices_give_clear_errors(runs):
    _, results = runs
    four = results[4]
    assert "num_envs=6" in four["uneven_sac_error"] and "--devices 4" in four["uneven_sac_error"]
    assert "num_seeds=2" in four["uneven_sac_error"]
    assert "num_envs=6" in four["uneven_safety_error"] and "--devices 4" in four["uneven_safety_error"]
    assert "6" in four["shard_error"] and "--devices 4" in four["shard_error"]
    assert "--devices 5" in four["devices_error"] and "4 cpu device" in four["devices_error"]


def test_train_py_rejects_more_devices_than_there_are(capsys):
    import train

    with pytest.raises(SystemExit) as exit_info:
        train.main(["--env", "nav1", "--devices", str(jax.device_count() + 1)])
    assert exit_info.value.code == 2
    assert f"--devices {jax.device_count() + 1}" in capsys.readouterr().err


def test_one_device_helpers_are_the_identity_and_padding_rounds_up():
    mesh = distributed.make_batch_mesh(1)
    tree = {"x": np.arange(6.0)}
    assert distributed.shard_leading(tree, mesh) is tree and distributed.replicate(tree, mesh) is tree
    assert distributed.padded_size(10, mesh) == 10
    assert [distributed.padded_size(n, mesh4) for n, mesh4 in [(10, _FakeMesh(4)), (8, _FakeMesh(4))]] == [12, 8]


class _FakeMesh:
    """Only what padded_size / mesh_size read: the device count."""

    def __init__(self, size):
        self.size = size


@pytest.mark.slow
def test_two_processes_on_the_cpu_give_the_one_process_results(tmp_path):
    """The README's two-process example (jax.distributed over localhost, one CPU device each), on a tiny
    task stage: process 0 alone writes, and its results equal a one-process run's."""
    import socket

    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        port = probe.getsockname()[1]
    tiny = ["--env", "nav1", "--stage", "task", "--num-envs", "8", "--seed", "0",
            "--set", "task.hidden_sizes=[16,16]", "--set", "task.num_iterations=10", "--set", "task.log_every=10",
            "--set", "task.eval_episodes=10", "--set", "task.checkpoint_every=10"]
    root = HERE.parent
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    commands = [[*tiny, "--out", str(tmp_path / "two"), "--coordinator", f"localhost:{port}",
                 "--num-processes", "2", "--process-id", str(i)] for i in (0, 1)]
    commands.append([*tiny, "--out", str(tmp_path / "one"), "--devices", "1"])
    procs = [subprocess.Popen([sys.executable, "train.py", *c], cwd=root, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for c in commands]
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    for proc, output in zip(procs, outputs):
        assert proc.returncode == 0, output[-3000:]
    assert "[nav1/task] done" in outputs[0] and "[nav1/task]" not in outputs[1]  # process 1 is silent
    two, one = (json.loads((tmp_path / name / "task" / "eval.json").read_text()) for name in ("two", "one"))
    for name, value in one.items():
        if isinstance(value, list):
            np.testing.assert_allclose(two[name], value, rtol=RTOL, atol=ATOL, err_msg=name)
