"""Files written whole or not at all, readable as the process umask says (0644 by default).

    write_atomic(path, lambda handle: handle.write(text))          # temp file beside path, then os.replace
    tmp = write_temp(path, lambda handle: fig.savefig(handle, format="png"), binary=True)
    os.replace(tmp, path)                                           # later, once every staged file exists

A temporary file is created with O_EXCL and mode 0666, so the kernel applies the umask (tempfile.mkstemp
would force 0600 and hide results from teammates on a shared machine). On any failure the temporary
file is removed, and an OSError (a full disk, a missing permission) becomes an `OutputError` whose one
line names the file.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import IO, Callable


class OutputError(OSError):
    """A file could not be written; str() is one line naming the file and the reason."""


def temp_path(path: str | Path) -> Path:
    """A fresh hidden name beside `path`: .<name>.<pid>.<random>.tmp (same file system, so rename is atomic)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


def output_error(path: str | Path, error: OSError) -> OutputError:
    return OutputError(error.errno, f"cannot write {path}: {error.strerror or error}")


def write_temp(path: str | Path, write: Callable[[IO], object], binary: bool = False) -> Path:
    """Write a temporary file beside `path` with `write(handle)`, flushed to disk; its path. Nothing is
    left behind if `write` or the disk fails (OSError -> OutputError naming `path`)."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8"})) as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
    except BaseException as error:
        tmp.unlink(missing_ok=True)
        if isinstance(error, OSError) and not isinstance(error, OutputError):
            raise output_error(path, error) from error
        raise
    return tmp


def replace(tmp: Path, path: str | Path) -> None:
    """os.replace(tmp, path); on failure tmp is removed and the OutputError names `path`."""
    try:
        os.replace(tmp, path)
    except OSError as error:
        Path(tmp).unlink(missing_ok=True)
        raise output_error(path, error) from error


def write_atomic(path: str | Path, write: Callable[[IO], object], binary: bool = False) -> Path:
    """Write `path` through a temporary file and one rename: readers see the old file or the new one."""
    replace(write_temp(path, write, binary), path)
    return Path(path)
