"""Compile ahead: the pipeline's later programs compile in background threads while earlier stages run.

A cold nav1 pipeline on one H100 spent 131 s of its 140 s compiling (bench/RESULTS.md), one XLA
program after another, although every program's input shapes follow from the config before any
training starts. XLA releases the GIL while it compiles, so programs lowered with abstract inputs
(jax.ShapeDtypeStruct) compile side by side in threads, and beside the training that runs meanwhile.

What they compile lands in JAX's persistent compilation cache (tasrl_jax.compilation_cache), which
keys each program by its HLO: when a stage later asks for the same program it loads it, and a program
that came out different (a guess at a shape that did not hold) just compiles again. So this can cost
time, never correctness. Before a stage runs, `wait(stage)` lets its programs finish, so the stage does
not compile the same program a second time beside its background copy.

    pending = start(lambda: {"task": [build, ...], "safety": [...]})   # builders, in the order needed
    pending.wait("task")                                              # then run the task stage
    ...
    pending.close()
"""

from __future__ import annotations

import os
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Mapping, Sequence

import jax


def workers(requested: int | None = None) -> int:
    """Threads that compile at once: `requested`, else the cores less one for the stage running
    meanwhile (at least 1), at most 8. 0 turns compiling ahead off."""
    if requested is not None:
        if requested < 0:
            raise ValueError(f"compile-ahead workers must be 0 (off) or more, not {requested}")
        return requested
    return max(1, min(8, (os.cpu_count() or 2) - 1))


def abstract(tree):
    """The jax.ShapeDtypeStruct of every array leaf of `tree` (what lowering needs, no values)."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=getattr(x, "weak_type", False)),
                        tree)


def stacked(tree, n: int):
    """`abstract(tree)` with a leading axis of n (seeds): what a seed-vmapped program takes."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((n,) + x.shape, x.dtype), tree)


def unbatched(tree):
    """`abstract(tree)` without its leading (seed) axis: one seed's parameters."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), tree)


class Pending:
    """Background compilations by stage; `wait(stage)` blocks until that stage's have finished."""

    def __init__(self, planned: Future | None, pool: ThreadPoolExecutor | None):
        self._planned = planned  # -> {stage: [futures]}
        self._pool = pool

    def wait(self, stage: str) -> list[str]:
        """Wait for `stage`'s programs; returns the errors of those that failed (the stage then
        compiles them itself, and a real problem shows there with its own traceback)."""
        if self._planned is None:
            return []
        failed = self._planned.exception()
        if failed is not None:
            return [f"planning: {type(failed).__name__}: {failed}"]
        errors = []
        for future in self._planned.result().get(stage, []):
            error = future.exception()
            if error is not None:
                errors.append(f"{type(error).__name__}: {error}")
        return errors

    def close(self) -> None:
        """Drop the compilations that have not started (a stage that was reused or failed needs none)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def start(plan: Callable[[], Mapping[str, Sequence[Callable[[], object]]]], num_workers: int | None = None) -> Pending:
    """Compile in a thread pool: `plan()` (itself run there, as it traces) returns each stage's builders
    (each lowers and compiles one program), which run in the order given.

    With no workers (num_workers 0), or without a persistent compilation cache to put the programs
    in, nothing runs and every wait returns at once.
    """
    num_workers = workers(num_workers)
    if num_workers <= 0 or not jax.config.jax_compilation_cache_dir:
        return Pending(None, None)
    pool = ThreadPoolExecutor(num_workers, thread_name_prefix="tasrl-ahead")

    def submit_all():
        return {stage: [pool.submit(build) for build in builders] for stage, builders in plan().items()}

    return Pending(pool.submit(submit_all), pool)
