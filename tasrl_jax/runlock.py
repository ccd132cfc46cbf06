"""One writer per run folder: a lock file holding the writer's pid and host.

    with run_lock("runs/nav1/task"):       # RunLockError if another live process holds it
        ...train, checkpoint, write metrics...

The lock is <folder>/run.lock, JSON {"pid", "host", "started", "command"}, created atomically (written
in full beside it, then hard-linked into place, which fails if the name exists), so a reader never sees
a half-written lock and two processes never both create it. A second writer gets a RunLockError whose
one line names the holder. A lock left by a process that died (its pid no longer runs on this host) is
stale: it is taken over with a message on stderr. A lock from another host is never taken over (its
pid cannot be checked from here): the message says to delete the file if that run is gone. The check
and the take-over run under an flock of the folder, so two processes on one host cannot both take
over the same stale lock. Taking the lock again in the process that holds it is allowed (nested
stages); it is released when the outermost holder leaves.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Iterator

LOCK_FILE = "run.lock"
_held: dict[Path, int] = {}  # lock path -> nesting depth, in this process


class RunLockError(RuntimeError):
    """The run folder is locked by another writer (or its lock file cannot be read or made)."""


def _holder(path: Path) -> dict | None:
    """The lock's content, or None if the file is gone; RunLockError if it cannot be read."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        int(data["pid"]), str(data["host"])
        return data
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise RunLockError(f"cannot read the lock {path} ({error}); delete it if no run writes into "
                           f"{path.parent}") from None


def _describe(holder: dict) -> str:
    since = f" since {holder['started']}" if "started" in holder else ""
    command = f" (`{holder['command']}`)" if holder.get("command") else ""
    return f"pid {holder['pid']} on host {holder['host']}{since}{command}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


def _create(path: Path) -> bool:
    """Create the lock holding this process atomically; False if it already exists."""
    me = {"pid": os.getpid(), "host": socket.gethostname(), "command": " ".join(sys.argv),
          "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            json.dump(me, handle)
        os.link(tmp, path)
        return True
    except FileExistsError:
        return False
    except OSError as error:
        raise RunLockError(f"cannot create the lock {path}: {error.strerror or error}") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


@contextlib.contextmanager
def _folder_guard(folder: Path) -> Iterator[None]:
    """An exclusive flock of the folder for the check-and-take-over (local processes only; a file system
    without flock leaves only the take-over of a stale lock unguarded, creation stays atomic)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _is_mine(holder: dict | None) -> bool:
    return holder is not None and int(holder["pid"]) == os.getpid() and holder["host"] == socket.gethostname()


def acquire(folder: str | Path) -> Path:
    """Take the lock of `folder` (created if missing); its path. RunLockError naming the holder if held."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise RunLockError(f"cannot use {folder} as a run folder: {error.strerror or error}") from None
    path = (folder / LOCK_FILE).resolve()
    if path in _held:
        _held[path] += 1
        return path
    with _folder_guard(folder):
        for _ in range(3):
            if _create(path):
                break
            holder = _holder(path)
            if holder is None:
                continue  # released between the two looks: try again
            if _is_mine(holder):
                break  # left by this very process: ours again
            if holder["host"] != socket.gethostname() or _alive(int(holder["pid"])):
                raise RunLockError(f"{folder} is in use by another writer: {_describe(holder)}; wait for it, "
                                   f"write elsewhere, or delete {path} if that run is gone")
            print(f"taking over the stale lock {path}: {_describe(holder)} is no longer running", file=sys.stderr)
            path.unlink(missing_ok=True)
        else:
            raise RunLockError(f"cannot take the lock {path}: other writers keep taking it")
    _held[path] = 1
    return path


def release(path: Path) -> None:
    """Give back a lock taken by `acquire` (removed when the outermost holder releases it)."""
    _held[path] -= 1
    if _held[path] > 0:
        return
    del _held[path]
    with _folder_guard(path.parent):
        if _is_mine(_holder(path)):
            path.unlink(missing_ok=True)


@contextlib.contextmanager
def run_lock(folder: str | Path) -> Iterator[Path]:
    """Hold the lock of run folder `folder` for the block (see the module docstring); yields its path."""
    path = acquire(folder)
    try:
        yield path
    finally:
        release(path)
