"""Orbax checkpoints of any pytrees, written atomically, with a config JSON beside them.

Layout of a run folder:

    run_dir/config.json                     the config the run was built from (atomic write)
    run_dir/checkpoints/00000200/           one complete checkpoint (step 200)
        <item>/                             one orbax pytree per item (e.g. "state", "params")
        config.json                         the same config, so a checkpoint folder stands alone
        meta.json                           step, metadata, SHA-256 of every item file; written last
    run_dir/checkpoints/.tmp-...            a save in progress (or one killed mid-save): ignored

    save_checkpoint(run_dir, step, {"state": runner, "params": params}, config=cfg_dict, metadata={})
    step = latest_step(run_dir)                                         # None if none
    items = restore_checkpoint(run_dir, {"params": abstract_params})    # latest step by default

Atomicity: a checkpoint is written into a hidden temporary folder, then moved into place with one
`os.rename` (atomic on POSIX within a file system). A run killed at any moment of a save therefore
leaves either the previous checkpoints only or the new one complete; `latest_step` only lists folders
whose meta.json exists. Older checkpoints are deleted only after the new one is in place.

Integrity: meta.json records the SHA-256 of every file of every item ("checksums": {"<item>/<path>":
hex}); `restore_checkpoint` verifies the files of the items it reads first, so a weight file changed
on disk (even with its size unchanged) is a CheckpointError naming the file, never silently loaded
weights. Checkpoints saved before checksums were recorded have no "checksums" key and load unverified.

Several devices / processes (tasrl_jax.distributed): what is saved is a whole host copy (arrays split
over devices are gathered first), written by process 0 only, so a checkpoint does not depend on the
device count; restored arrays land on one local device and the caller places them on its mesh.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from tasrl_jax import atomic, distributed

CHECKPOINTS = "checkpoints"
CONFIG_FILE = "config.json"
META_FILE = "meta.json"
_TMP_PREFIX = ".tmp-"
_OLD_PREFIX = ".old-"


class CheckpointError(RuntimeError):
    """A checkpoint or run folder that is missing, incomplete or does not match what was asked for."""


def _checkpointer():
    import orbax.checkpoint as ocp

    if jax.process_count() == 1:
        return ocp.StandardCheckpointer()
    # Several processes: each process reads, and process 0 alone writes, without orbax's barriers.
    me = jax.process_index()
    options = ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me})
    return ocp.StandardCheckpointer(multiprocessing_options=options)


# --- JSON --------------------------------------------------------------------------------------
def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write `data` as JSON to `path` via a temporary file and os.replace (never a half-written file;
    mode from the umask; a failed write leaves no temp file and raises atomic.OutputError naming `path`).
    Only process 0 writes (the others return at once)."""
    if not distributed.is_primary():
        return
    atomic.write_atomic(path, lambda handle: json.dump(data, handle, indent=2, sort_keys=True, default=_json_default))


def _json_default(value):
    if isinstance(value, (np.generic, jax.Array)):
        return np.asarray(value).tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def read_json(path: str | Path) -> Any:
    """The JSON at `path`, or a CheckpointError naming the path (missing or corrupt)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"missing file {path}")
    try:
        with open(path, encoding="utf-8") as handle:
            return json.load(handle)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"corrupt JSON in {path}: {error}") from None
    except OSError as error:
        raise CheckpointError(f"cannot read {path}: {error.strerror or error}") from None


def read_json_object(path: str | Path) -> dict:
    """read_json for files that must hold a JSON object (config.json, meta.json)."""
    data = read_json(path)
    if not isinstance(data, dict):
        raise CheckpointError(f"corrupt {Path(path).name} in {Path(path).parent}: expected a JSON object, "
                              f"got {type(data).__name__}")
    return data


def save_config(run_dir: str | Path, config: Mapping) -> None:
    write_json_atomic(Path(run_dir) / CONFIG_FILE, dict(config))


def load_config_dict(run_dir: str | Path) -> dict:
    return read_json_object(Path(run_dir) / CONFIG_FILE)


# --- checkpoints ---------------------------------------------------------------------------------
def checkpoint_dir(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / CHECKPOINTS / f"{step:08d}"


def list_steps(run_dir: str | Path) -> list[int]:
    """Steps of the complete checkpoints in run_dir, ascending."""
    root = Path(run_dir) / CHECKPOINTS
    if not root.is_dir():
        return []
    steps = []
    for child in root.iterdir():
        if child.name.startswith(".") or not child.name.isdigit():
            continue
        if (child / META_FILE).is_file():
            steps.append(int(child.name))
    return sorted(steps)


def latest_step(run_dir: str | Path) -> int | None:
    steps = list_steps(run_dir)
    return steps[-1] if steps else None


def _empty(x) -> bool:
    return math.prod(np.shape(x)) == 0


def _save_item(path: Path, tree: Any) -> None:
    """One pytree with orbax (synchronously). orbax cannot save an array without elements (CarGoal1's
    state has no mocap bodies): such a leaf is stored as a 0-d placeholder of its dtype, and restore
    rebuilds it from the target's shape."""
    checkpointer = _checkpointer()
    tree = jax.tree.map(lambda x: np.zeros((), _dtype(x)) if _empty(x) else x, tree)
    checkpointer.save(path.resolve(), tree)  # orbax needs an absolute path
    checkpointer.wait_until_finished()


def save_checkpoint(
    run_dir: str | Path,
    step: int,
    items: Mapping[str, Any],
    config: Mapping | None = None,
    metadata: Mapping | None = None,
    keep: int = 2,
) -> Path:
    """Save the pytrees `items` ({name: pytree}) as checkpoint `step` of run_dir, atomically.

    Keeps the newest `keep` checkpoints (0 = keep all). Returns the checkpoint folder.
    """
    if not items:
        raise ValueError("save_checkpoint needs at least one item")
    # Every process takes part in gathering arrays split over processes; process 0 alone writes.
    host_items = {name: distributed.fetch(tree) for name, tree in items.items()}
    if not distributed.is_primary():
        return checkpoint_dir(run_dir, step)
    root = Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    _remove_stale(root)
    final = checkpoint_dir(run_dir, step)
    tmp = root / f"{_TMP_PREFIX}{step:08d}-{os.getpid()}-{time.time_ns()}"
    tmp.mkdir()
    for name in items:
        if not name or name.startswith(".") or "/" in name or name in (CONFIG_FILE, META_FILE):
            raise ValueError(f"bad checkpoint item name {name!r}")
        _save_item(tmp / name, host_items[name])
    if config is not None:
        write_json_atomic(tmp / CONFIG_FILE, dict(config))
    # meta.json last: a folder without it is never listed as a checkpoint.
    checksums = {key: digest for name in items for key, digest in _item_checksums(tmp, name).items()}
    meta = {"step": step, "items": sorted(items), **dict(metadata or {}), "checksums": checksums}
    write_json_atomic(tmp / META_FILE, meta)
    if final.exists():
        old = root / f"{_OLD_PREFIX}{step:08d}-{os.getpid()}-{time.time_ns()}"
        os.rename(final, old)
        os.rename(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, final)
    _fsync_dir(root)
    if keep > 0:
        for old_step in list_steps(run_dir)[:-keep]:
            shutil.rmtree(checkpoint_dir(run_dir, old_step), ignore_errors=True)
    return final


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _remove_stale(root: Path) -> None:
    """Delete temporary folders of saves that never finished (a crash mid-save)."""
    for child in root.iterdir():
        if child.name.startswith((_TMP_PREFIX, _OLD_PREFIX)):
            shutil.rmtree(child, ignore_errors=True)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _item_checksums(folder: Path, name: str) -> dict[str, str]:
    """{"<name>/<relative path>": SHA-256} of every file of item `name` in checkpoint `folder`."""
    files = sorted(path for path in (folder / name).rglob("*") if path.is_file())
    return {path.relative_to(folder).as_posix(): _sha256(path) for path in files}


def verify_item(folder: Path, name: str, meta: Mapping) -> None:
    """Check the files of item `name` against meta.json's checksums; CheckpointError naming the first file
    that is missing or differs. A checkpoint without checksums (saved by an older version) passes."""
    recorded = meta.get("checksums")
    if recorded is None:
        return
    if not isinstance(recorded, dict):
        raise CheckpointError(f"corrupt {folder / META_FILE}: 'checksums' is not a mapping")
    for key, expected in sorted(recorded.items()):
        if not key.startswith(f"{name}/"):
            continue
        path = folder / key
        if not path.is_file():
            raise CheckpointError(f"checkpoint file {path} is missing (listed in {folder / META_FILE})")
        actual = _sha256(path)
        if actual != expected:
            raise CheckpointError(f"checkpoint file {path} is corrupt: its SHA-256 {actual[:16]}… differs from "
                                  f"{expected[:16]}… recorded in {folder / META_FILE}")


def read_meta(run_dir: str | Path, step: int | None = None) -> dict:
    step = _resolve_step(run_dir, step)
    return read_json_object(checkpoint_dir(run_dir, step) / META_FILE)


def _dtype(x):
    return x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype


def _resolve_step(run_dir: str | Path, step: int | None) -> int:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"no run folder at {run_dir}")
    if step is None:
        step = latest_step(run_dir)
        if step is None:
            raise CheckpointError(f"no complete checkpoint in {run_dir / CHECKPOINTS}")
    elif step not in list_steps(run_dir):
        raise CheckpointError(f"no complete checkpoint for step {step} in {run_dir / CHECKPOINTS}")
    return step


def restore_checkpoint(
    run_dir: str | Path, targets: Mapping[str, Any], step: int | None = None
) -> dict[str, Any]:
    """Restore the items named in `targets` of checkpoint `step` (default: the latest).

    Each target is a pytree of arrays or jax.ShapeDtypeStruct that fixes the structure, shapes and
    dtypes; a checkpoint that does not match, or whose files differ from the checksums in its meta.json,
    raises CheckpointError naming the folder or file.
    """
    step = _resolve_step(run_dir, step)
    folder = checkpoint_dir(run_dir, step)
    meta = read_meta(run_dir, step)
    restored = {}
    for name, target in targets.items():
        path = folder / name
        if not path.is_dir():
            raise CheckpointError(f"checkpoint {folder} has no item {name!r}")
        verify_item(folder, name, meta)
        # Several processes: onto this process's first device (orbax's default may be another's).
        local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0]) if jax.process_count() > 1 else None
        shape = lambda x: () if _empty(x) else np.shape(x)
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(shape(x), _dtype(x), sharding=local),  # noqa: B023
                                target)
        try:
            tree = _checkpointer().restore(path.resolve(), abstract)
        except Exception as error:  # orbax raises many types for a corrupt or mismatched tree
            raise CheckpointError(f"cannot restore {path}: {type(error).__name__}: {error}") from error
        restored[name] = jax.tree.map(lambda x, r: jnp.zeros(np.shape(x), _dtype(x)) if _empty(x) else r,
                                      target, tree)
    return restored
