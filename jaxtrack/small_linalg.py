"""Small dense linear algebra written out in scalars (elimination for n ≤ ~10; for 3×3 Cramer's rule, and Cramer's
rule for the last unknown then substitution; the 2×2 inverse), for one vehicle's step under ``vmap``.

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
    solution = _eliminate([[matrix[i, j] for j in range(n)] for i in range(n)], [[rhs[i]] for i in range(n)])
    return jnp.stack([row[0] for row in solution])


def _eliminate(matrix_rows, rhs_rows):
    """The elimination of :func:`solve` on scalars: ``matrix_rows`` n lists of n scalars, ``rhs_rows`` n lists of m
    scalars (m right-hand sides); returns the solution as n lists of m scalars."""
    n = len(matrix_rows)
    m = len(rhs_rows[0])
    rows = [list(matrix_rows[i]) + list(rhs_rows[i]) for i in range(n)]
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
        entries = []
        for c in range(m):
            total = rows[k][n + c]
            for j in range(k + 1, n):
                total = total - rows[k][j] * solution[j][c]
            entries.append(total / rows[k][k])
        solution[k] = entries
    return solution


def solve_bordered(matrix, rhs, border, blocks):
    """x (n,) with ``matrix`` (n, n) · x = ``rhs`` (n,) for a bordered block-diagonal (arrowhead) matrix, by
    eliminating the blocks first (block Gaussian elimination, the Schur complement on the border).

    ``border`` and ``blocks`` (sequences of index sequences) partition 0..n−1; the blocks may couple to the border
    (rows and columns) but not to each other: ``matrix[blocks[i], blocks[j]]`` must be 0 for i ≠ j. Those entries are
    not read, so the caller must know the structure. With B the border, A_i a block and C_i, D_i their couplings::

        x_i = A_i⁻¹ (r_i − C_i x_B),   (M_BB − Σ_i D_i A_i⁻¹ C_i) x_B = r_B − Σ_i D_i A_i⁻¹ r_i

    Each A_i and the Schur complement are solved by :func:`_eliminate` (partial pivoting within each); pivoting does
    not cross a block, so this is as accurate as :func:`solve` where the blocks are well conditioned (for the rover's
    step matrix I − h ∂f/∂z each wheel's 2×2 block has determinant ≥ 1 where its soil torque does not fall with its
    spin: :mod:`jaxtrack.plants.rover`). A singular block gives Inf/NaN.
    """
    n = rhs.shape[0]
    if matrix.shape != (n, n):
        raise ValueError(f"solve_bordered: matrix shape {matrix.shape} does not match rhs shape {rhs.shape}")
    border = [int(i) for i in border]
    blocks = [[int(i) for i in block] for block in blocks]
    indices = sorted(border + [i for block in blocks for i in block])
    if indices != list(range(n)):
        raise ValueError(f"solve_bordered: border {border} and blocks {blocks} must partition 0..{n - 1}")
    schur = [[matrix[a, c] for c in border] for a in border]
    reduced = [rhs[a] for a in border]
    eliminated = []
    for block in blocks:
        # [A_i⁻¹ C_i | A_i⁻¹ r_i], one row per block index.
        solved = _eliminate([[matrix[i, j] for j in block] for i in block],
                            [[matrix[i, c] for c in border] + [rhs[i]] for i in block])
        eliminated.append(solved)
        for a_row, a in enumerate(border):
            for i_row, i in enumerate(block):
                coupling = matrix[a, i]
                schur[a_row] = [s - coupling * g for s, g in zip(schur[a_row], solved[i_row][:-1])]
                reduced[a_row] = reduced[a_row] - coupling * solved[i_row][-1]
    border_solution = [row[0] for row in _eliminate(schur, [[r] for r in reduced])]
    solution = [None] * n
    for a_row, a in enumerate(border):
        solution[a] = border_solution[a_row]
    for block, solved in zip(blocks, eliminated):
        for i_row, i in enumerate(block):
            total = solved[i_row][-1]
            for c_row in range(len(border)):
                total = total - solved[i_row][c_row] * border_solution[c_row]
            solution[i] = total
    return jnp.stack(solution)


def inverse2(matrix):
    """Inverse of a 2×2 ``matrix`` (2, 2) by its adjugate over the determinant."""
    (a, b), (c, d) = [[matrix[r, col] for col in range(2)] for r in range(2)]
    determinant = a * d - b * c
    return jnp.stack([jnp.stack([d, -b]), jnp.stack([-c, a])]) / determinant


def solve3(matrix, rhs):
    """Solve a 3×3 linear system by Cramer's rule, written out in scalars (fuses and vectorises under vmap).

    ``matrix`` is indexable as ``matrix[r][c]`` and ``rhs[r]`` (arrays or nested sequences of scalars); returns the
    solution as a tuple of three scalars, so that under ``vmap`` each is a (B,) array (a (B, 3) result would be
    vectorised along its 3-long axis by XLA:CPU)."""
    (a, b, c), (d, e, f), (g, h, i) = [[matrix[r][col] for col in range(3)] for r in range(3)]
    x, y, z = rhs[0], rhs[1], rhs[2]
    cofactor_a, cofactor_b, cofactor_c = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * cofactor_a + b * cofactor_b + c * cofactor_c
    x0 = x * cofactor_a + b * (f * z - y * i) + c * (y * h - e * z)
    x1 = a * (y * i - f * z) + x * cofactor_b + c * (d * z - y * g)
    x2 = a * (e * z - y * h) + b * (y * g - d * z) + x * cofactor_c
    return x0 / det, x1 / det, x2 / det


def solve3_substituted(matrix, rhs):
    """Solve a 3×3 linear system, written out in scalars: the last unknown by Cramer's rule, the second from the
    leading 2×2 block with it substituted (Cramer's rule on the 2×2), the first from the first row.

    Same result as :func:`solve3` to rounding where the leading entry ``matrix[0][0]`` and the leading 2×2 minor
    are well away from zero, as on a diagonally dominant matrix such as the plant step's I − h J (dissipative J):
    there these are the pivots of Gaussian elimination without pivoting. What it saves under ``vmap`` on XLA:CPU:
    each solution component is its own kernel, and a kernel recomputes every cheap entry expression it reads
    (XLA:CPU does not fuse several outputs into one kernel). Cramer's rule reads all nine entries in each of the
    three; here the second component reads the leading two rows and the third only the first row, with the
    earlier components (the outputs of divisions, which XLA computes once) read back from memory.

    ``matrix`` is indexable as ``matrix[r][c]`` and ``rhs[r]`` (arrays or nested sequences of scalars); returns the
    solution as a tuple of three scalars (:func:`solve3`). The last unknown is Cramer's, operation for operation.
    """
    (a, b, c), (d, e, f), (g, h, i) = [[matrix[r][col] for col in range(3)] for r in range(3)]
    x, y, z = rhs[0], rhs[1], rhs[2]
    det = a * (e * i - f * h) + b * (f * g - d * i) + c * (d * h - e * g)
    last = (a * (e * z - y * h) + b * (y * g - d * z) + x * (d * h - e * g)) / det
    x_reduced, y_reduced = x - c * last, y - f * last
    second = (a * y_reduced - d * x_reduced) / (a * e - b * d)
    first = (x_reduced - b * second) / a
    return first, second, last
