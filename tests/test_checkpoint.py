"""Orbax checkpoints: round trip of any pytree, config JSON beside it, keeping the newest, atomic saves
(a process killed mid-save keeps its previous checkpoint), and clear errors for missing/corrupt ones."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import struct

from tasrl_jax import checkpoint as ckpt


@struct.dataclass
class State:
    params: dict
    opt_state: object
    key: jax.Array
    count: jax.Array
    flags: jax.Array


def make_state(value: float) -> State:
    params = {"dense": {"kernel": jnp.full((3, 4), value), "bias": jnp.arange(4.0) * value}}
    return State(
        params=params,
        opt_state=optax.adam(1e-3).init(params),
        key=jax.random.split(jax.random.PRNGKey(int(value)), 2),
        count=jnp.asarray(int(value), jnp.int32),
        flags=jnp.array([True, False, bool(value)]),
    )


def assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(x, y)


def test_round_trip_of_a_pytree_with_config_json_beside_it(tmp_path):
    state = make_state(3.0)
    config = {"learner": "test", "lr": 1e-3, "sizes": [64, 64]}
    ckpt.save_config(tmp_path, config)
    folder = ckpt.save_checkpoint(tmp_path, 10, {"state": state}, config=config, metadata={"note": "x"})
    assert ckpt.latest_step(tmp_path) == 10 and folder == ckpt.checkpoint_dir(tmp_path, 10)
    assert ckpt.load_config_dict(tmp_path) == config
    assert ckpt.read_json(folder / ckpt.CONFIG_FILE) == config
    assert ckpt.read_meta(tmp_path)["note"] == "x"
    restored = ckpt.restore_checkpoint(tmp_path, {"state": jax.eval_shape(lambda: state)})["state"]
    assert isinstance(restored, State)
    assert_trees_equal(restored, state)


def test_arrays_without_elements_round_trip(tmp_path):
    """orbax refuses to save a zero-size array; CarGoal1's env state holds one (no mocap bodies, (0, 4))."""
    tree = {"mocap_quat": jnp.zeros((3, 0, 4), jnp.float32), "qpos": jnp.arange(6.0).reshape(3, 2),
            "none": jnp.zeros((0,), jnp.int32)}
    ckpt.save_checkpoint(tmp_path, 1, {"state": tree})
    restored = ckpt.restore_checkpoint(tmp_path, {"state": jax.eval_shape(lambda: tree)})["state"]
    assert restored["mocap_quat"].shape == (3, 0, 4) and restored["none"].dtype == jnp.int32
    assert_trees_equal(restored, tree)


def test_keeps_the_newest_checkpoints_and_restores_any_listed_step(tmp_path):
    for step in (1, 2, 3):
        ckpt.save_checkpoint(tmp_path, step, {"state": make_state(float(step))}, keep=2)
    assert ckpt.list_steps(tmp_path) == [2, 3]
    target = {"state": jax.eval_shape(lambda: make_state(0.0))}
    assert_trees_equal(ckpt.restore_checkpoint(tmp_path, target, step=2)["state"], make_state(2.0))
    with pytest.raises(ckpt.CheckpointError, match="step 1"):
        ckpt.restore_checkpoint(tmp_path, target, step=1)


def test_resaving_a_step_replaces_it(tmp_path):
    ckpt.save_checkpoint(tmp_path, 5, {"state": make_state(1.0)})
    ckpt.save_checkpoint(tmp_path, 5, {"state": make_state(2.0)})
    restored = ckpt.restore_checkpoint(tmp_path, {"state": jax.eval_shape(lambda: make_state(0.0))})
    assert_trees_equal(restored["state"], make_state(2.0))
    assert [p.name for p in (tmp_path / ckpt.CHECKPOINTS).iterdir()] == ["00000005"]


CRASH_SCRIPT = textwrap.dedent(
    """
    import os, sys
    import jax.numpy as jnp
    from tasrl_jax import checkpoint as ckpt

    run_dir, where = sys.argv[1], sys.argv[2]
    ckpt.save_checkpoint(run_dir, 1, {"state": {"w": jnp.ones(3)}, "params": {"p": jnp.ones(2)}})
    if where == "after_first_item":
        real = ckpt._save_item
        def dying(path, tree):
            real(path, tree)
            os._exit(17)  # killed: no cleanup, no finally blocks
        ckpt._save_item = dying
    elif where == "during_item":
        def dying(path, tree):
            path.mkdir()
            (path / "half_written").write_bytes(b"\\0" * 100)
            os._exit(17)
        ckpt._save_item = dying
    elif where == "before_rename":
        def dying(src, dst):
            os._exit(17)
        ckpt.os.rename = dying
    ckpt.save_checkpoint(run_dir, 2, {"state": {"w": jnp.full(3, 2.0)}, "params": {"p": jnp.full(2, 2.0)}})
    """
)


@pytest.mark.parametrize("where", ["during_item", "after_first_item", "before_rename"])
def test_a_process_killed_mid_save_keeps_the_previous_checkpoint(tmp_path, where):
    run_dir = tmp_path / "run"
    result = subprocess.run([sys.executable, "-c", CRASH_SCRIPT, str(run_dir), where], capture_output=True, text=True)
    assert result.returncode == 17, result.stderr
    leftovers = [p.name for p in (run_dir / ckpt.CHECKPOINTS).iterdir() if p.name.startswith(".tmp-")]
    assert leftovers, "the killed save should have left its temporary folder"
    assert ckpt.list_steps(run_dir) == [1]
    target = {"state": {"w": jnp.zeros(3)}, "params": {"p": jnp.zeros(2)}}
    restored = ckpt.restore_checkpoint(run_dir, target)
    np.testing.assert_array_equal(restored["state"]["w"], np.ones(3))
    np.testing.assert_array_equal(restored["params"]["p"], np.ones(2))
    # The next save succeeds and sweeps the debris away.
    ckpt.save_checkpoint(run_dir, 2, {"state": {"w": jnp.full(3, 2.0)}, "params": {"p": jnp.full(2, 2.0)}})
    assert ckpt.list_steps(run_dir) == [1, 2]
    assert not [p for p in (run_dir / ckpt.CHECKPOINTS).iterdir() if p.name.startswith(".")]


def test_missing_and_corrupt_checkpoints_raise_errors_naming_the_path(tmp_path):
    target = {"state": {"w": jnp.zeros(3)}}
    with pytest.raises(ckpt.CheckpointError, match=str(tmp_path / "nope")):
        ckpt.restore_checkpoint(tmp_path / "nope", target)
    with pytest.raises(ckpt.CheckpointError, match="no complete checkpoint"):
        ckpt.restore_checkpoint(tmp_path, target)
    ckpt.save_checkpoint(tmp_path, 1, {"state": {"w": jnp.ones(3)}})
    with pytest.raises(ckpt.CheckpointError, match="no item 'params'"):
        ckpt.restore_checkpoint(tmp_path, {"params": {"w": jnp.zeros(3)}})
    with pytest.raises(ckpt.CheckpointError, match="cannot restore"):
        ckpt.restore_checkpoint(tmp_path, {"state": {"w": jnp.zeros(3), "extra": jnp.zeros(1)}})
    # Corrupt the stored arrays.
    item = ckpt.checkpoint_dir(tmp_path, 1) / "state"
    for root, _, files in os.walk(item):
        for name in files:
            if name not in ("_CHECKPOINT_METADATA",):
                with open(os.path.join(root, name), "wb") as handle:
                    handle.write(b"garbage")
    with pytest.raises(ckpt.CheckpointError, match=str(item)):
        ckpt.restore_checkpoint(tmp_path, target)
    (tmp_path / ckpt.CONFIG_FILE).write_text("{not json")
    with pytest.raises(ckpt.CheckpointError, match="corrupt JSON"):
        ckpt.load_config_dict(tmp_path)


def test_json_writes_are_atomic_replacements(tmp_path):
    path = tmp_path / "x.json"
    ckpt.write_json_atomic(path, {"a": 1, "v": np.float32(2.5), "arr": jnp.arange(2)})
    assert ckpt.read_json(path) == {"a": 1, "v": 2.5, "arr": [0, 1]}
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]
