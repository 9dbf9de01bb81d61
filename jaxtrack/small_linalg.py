"""Small dense linear algebra written out in scalars, for one vehicle's step under ``vmap``.

Why not ``jnp.linalg.solve``/``inv``: on the CPU they call LAPACK (``getrf``) through an XLA custom call, which for a
batch of matrices splits the batch over XLA's intra-op thread pool and blocks its own thread until the pieces are
done (``jax::ParallelBatchMap``). With the batch sharded over several host devices, each device's program does that
at the same moment on the same pool, every pool thread ends up blocked waiting for work queued behind it, and the
program deadlocks (the rover loop at batch 1024 over two host devices, jax 0.10.2: 0 % CPU, both pool threads in
``LuDecomposition::Kernel`` → ``BlockingCounter::Wait``; at batch 64 the batch is not split and it ran). Written out
in scalars the solve is ordinary elementwise arithmetic: under ``vmap`` each entry is a (B,) array, which XLA fuses
and vectorises along the batch, with no custom call and no thread-pool wait.
"""

from __future__ import annotations

import jax.numpy as jnp


def solve(matrix, rhs):
    """x (n,) with ``matrix`` (n, n) · x = ``rhs`` (n,), by Gaussian elimination with partial pivoting.

    The pivot of column k is the entry of largest magnitude among rows k..n−1 (as LAPACK's ``getrf``), found by
    compare-and-swap of row k with each later row in turn (ties keep the earlier row); the other rows only change
    places, which does not change the solution. Static loops over n (meant for n up to about 10: the work is
    n³/3 multiply-adds and about n³/3 selects). Differentiable (the pivot choice is piecewise constant). A singular
    matrix gives Inf/NaN, as a zero pivot would.
    """
    n = rhs.shape[0]
    if matrix.shape != (n, n):
        raise ValueError(f"solve: matrix shape {matrix.shape} does not match rhs shape {rhs.shape}")
    rows = [[matrix[i, j] for j in range(n)] + [rhs[i]] for i in range(n)]
    for k in range(n):
        for i in range(k + 1, n):
            swap = jnp.abs(rows[i][k]) > jnp.abs(rows[k][k])
            upper = [jnp.where(swap, b, a) for a, b in zip(rows[k][k:], rows[i][k:])]
            lower = [jnp.where(swap, a, b) for a, b in zip(rows[k][k:], rows[i][k:])]
            rows[k] = rows[k][:k] + upper
            rows[i] = rows[i][:k] + lower
        pivot = rows[k][k]
        for i in range(k + 1, n):
            factor = rows[i][k] / pivot
            rows[i] = rows[i][:k + 1] + [a - factor * b for a, b in zip(rows[i][k + 1:], rows[k][k + 1:])]
    solution = [None] * n
    for k in reversed(range(n)):
        total = rows[k][n]
        for j in range(k + 1, n):
            total = total - rows[k][j] * solution[j]
        solution[k] = total / rows[k][k]
    return jnp.stack(solution)


def inverse2(matrix):
    """Inverse of a 2×2 ``matrix`` (2, 2) by its adjugate over the determinant."""
    (a, b), (c, d) = [[matrix[r, col] for col in range(2)] for r in range(2)]
    determinant = a * d - b * c
    return jnp.stack([jnp.stack([d, -b]), jnp.stack([-c, a])]) / determinant
