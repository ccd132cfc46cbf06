"""MJX's Cholesky factorisations and triangular solves on the CPU without jaxlib's thread-pool deadlock.

jaxlib 0.10's CPU LAPACK kernels (`potrf`, `trsm`) split a batch whose work passes 2e5 FLOP over XLA's
intra-op thread pool and block the calling thread until the parts are done. XLA runs independent
operations on that same pool, so when every pool thread is such a caller (two on a 2-core CPU), no thread
is left to run the parts and the program hangs with no CPU time: 64 CarButton1 envs and 1 024 CarGoal1
envs did (MJX factorises the mass matrix and every Newton step with `jax.scipy.linalg.cho_factor`).

`lower_cpu_lapack_in_inline_batches()` makes the CPU lowering of those two primitives call LAPACK on
batches below the kernels' split threshold, one after another (a `lax.map`), so the kernels always run
on the calling thread. The results are LAPACK's, matrix by matrix; a batch already below the threshold
compiles exactly as before. GPU lowerings are untouched.
"""

from __future__ import annotations

import math

import jax
from jax._src.interpreters import mlir
from jax._src.lax import linalg as lax_linalg

# jaxlib's GetLapackBatchChunkSize: a batch runs on the calling thread when batch * cost < this many FLOP.
SPLIT_WORK = 200_000


def inline_batch(cost_per_matrix: int) -> int:
    """The most matrices one LAPACK call may take and still run on the calling thread."""
    return max(1, (SPLIT_WORK - 1) // max(cost_per_matrix, 1))


def _cholesky_cost(shape):
    return shape[-1] ** 3 // 3  # jaxlib's CholeskyFactorization


def _trsm_cost(a_shape, b_shape, *, left_side, **_):
    rows, cols = b_shape[-2:]
    return rows * cols * (rows if left_side else cols)  # jaxlib's TriMatrixEquationSolver


# primitive: (the name of jax's CPU lowering in jax._src.lax.linalg, jaxlib's FLOP estimate per matrix)
_LAPACK = {
    lax_linalg.cholesky_p: ("_cholesky_cpu_lowering", _cholesky_cost),
    lax_linalg.triangular_solve_p: ("_triangular_solve_cpu_lower", _trsm_cost),
}


def _looped_rule(primitive, original, cost):
    """A lowering that keeps jax's (`original`) when the whole batch runs inline, else loops over inline
    batches."""

    def rule(ctx, *operands, **params):
        shapes = [aval.shape for aval in ctx.avals_in]
        batch = shapes[0][:-2]
        count, chunk = math.prod(batch), inline_batch(cost(*shapes, **params))
        if count <= chunk or any(shape[:-2] != batch for shape in shapes):
            return original(ctx, *operands, **params)

        def loop(*xs):
            flat = [x.reshape(count, *x.shape[-2:]) for x in xs]
            out = jax.lax.map(lambda args: primitive.bind(*args, **params), flat, batch_size=chunk)
            return out.reshape(*batch, *out.shape[-2:])

        return mlir.lower_fun(loop, multiple_results=False)(ctx, *operands)

    return rule


def lower_cpu_lapack_in_inline_batches() -> bool:
    """Register the looped CPU lowerings (idempotent; programs compiled before keep theirs). False, and
    nothing changed, where this jax names its CPU lowerings otherwise (the rules are jax 0.10's)."""
    originals = {primitive: getattr(lax_linalg, name, None) for primitive, (name, _) in _LAPACK.items()}
    if None in originals.values():
        return False
    for primitive, (_, cost) in _LAPACK.items():
        mlir.register_lowering(primitive, _looped_rule(primitive, originals[primitive], cost), platform="cpu")
    return True
