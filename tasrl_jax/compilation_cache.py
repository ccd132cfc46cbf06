"""The persistent XLA compilation cache that train.py and eval.py turn on.

On a GPU most of a fresh nav1 pipeline's wall time is compilation (bench/RESULTS.md), and a later run
with the same shapes (another seed, a resumed stage, a sweep's re-evaluation) compiles the same
programs again. JAX's own cache keys each program by its HLO, options and versions, so a hit is the
same executable; a cold run only pays the writes.
"""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_DIRECTORY = Path("~/.cache/tasrl-jax/xla")
OFF = "off"


def default_directory() -> str:
    """JAX's own variable when set (JAX_COMPILATION_CACHE_DIR), else ~/.cache/tasrl-jax/xla."""
    return os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(DEFAULT_DIRECTORY)


def enable_compilation_cache(directory: str | os.PathLike) -> Path | None:
    """Cache compiled programs in `directory` ("off": no cache); returns the folder used."""
    if str(directory) == OFF:
        return None
    path = Path(directory).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ValueError(f"--compilation-cache {directory!s}: cannot create the folder ({error}); "
                         f"give a writable folder or '{OFF}'") from error
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    return path


def add_argument(parser) -> None:
    """The --compilation-cache option, the same in every command line."""
    parser.add_argument(
        "--compilation-cache", default=default_directory(), metavar="DIR",
        help=f"persistent XLA compilation cache (default: $JAX_COMPILATION_CACHE_DIR or {DEFAULT_DIRECTORY}; "
             f"'{OFF}' to compile everything afresh)",
    )
