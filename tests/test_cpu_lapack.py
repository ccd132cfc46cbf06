"""envs_mjx.cpu_lapack: on the CPU, MJX's Cholesky factorisations and triangular solves are lowered in
batches small enough for jaxlib's LAPACK kernels to run them on the calling thread."""

import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import cpu_lapack

N = 35  # CarButton1's dofs (welded gremlins): 13 matrices per inline LAPACK call
ROOT = pathlib.Path(__file__).parents[1]


def spd(batch: int, seed: int = 0) -> jax.Array:
    x = np.random.default_rng(seed).normal(size=(batch, N, N))
    return jnp.asarray(x @ np.swapaxes(x, -1, -2) + N * np.eye(N), jnp.float32)


def test_a_batch_over_the_threshold_loops_over_inline_batches_and_gives_lapacks_results():
    assert cpu_lapack.lower_cpu_lapack_in_inline_batches()  # the pinned jax names its CPU lowerings so
    chunk = cpu_lapack.inline_batch(N**3 // 3)
    assert chunk == 13  # 13 * 14 291 FLOP < 2e5 <= 14 * 14 291
    a = spd(100)
    b = jnp.asarray(np.random.default_rng(1).normal(size=(100, N, 1)), jnp.float32)

    def factor_and_solve(a, b):
        factor = jax.scipy.linalg.cho_factor(a)
        return factor[0], jax.scipy.linalg.cho_solve(factor, b)

    program = jax.jit(jax.vmap(factor_and_solve))
    assert "stablehlo.while" in program.lower(a, b).as_text()  # 100 matrices: a loop of LAPACK calls
    assert "stablehlo.while" not in program.lower(a[:chunk], b[:chunk]).as_text()  # as jax lowers them
    factors, solutions = program(a, b)
    for start in range(0, 100, chunk):  # each inline batch alone, lowered as jax lowers it
        f, s = program(a[start:start + chunk], b[start:start + chunk])
        np.testing.assert_array_equal(np.triu(factors[start:start + chunk]), np.triu(f))
        np.testing.assert_array_equal(solutions[start:start + chunk], s)
    np.testing.assert_allclose(jnp.einsum("bij,bjk->bik", a, solutions), b, atol=1e-4)


FOUR_FACTORISATIONS = """
import jax, jax.numpy as jnp
from envs_mjx import cpu_lapack
cpu_lapack.lower_cpu_lapack_in_inline_batches()
x = jax.random.normal(jax.random.PRNGKey(0), (256, 35, 35))
a = x @ jnp.swapaxes(x, -1, -2) + 35 * jnp.eye(35)
def body(i, c):
    return tuple(ci + 1e-3 * jnp.linalg.cholesky(0.01 * jnp.sin(ci) + ci) for ci in c)
out = jax.jit(lambda a: jax.lax.fori_loop(0, 20, body, tuple(a * (j + 1) for j in range(4))))(a)
print("finished", bool(jnp.isfinite(out[0]).all()))
"""


def test_four_independent_batched_factorisations_finish():
    """Four independent Cholesky factorisations of 256 matrices in a loop: with jax's own lowering this
    program hangs with no CPU time on a 2-core CPU (both pool threads wait in `ParallelBatchMap`); with
    the looped lowering it takes a few seconds."""
    run = subprocess.run([sys.executable, "-c", FOUR_FACTORISATIONS], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip().endswith("finished True")
