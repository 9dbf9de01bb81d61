"""``jaxtrack.small_linalg``: the written-out solves and 2×2 inverse against LAPACK, their derivatives, and the
closed loops free of LAPACK calls (LAPACK's batched solve deadlocked the rover loop sharded over two host devices)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack import bench, small_linalg

F64 = jnp.float64


def test_solve_matches_lapack_within_the_conditioning_bound():
    # Backward-stable elimination: |x − x_ref| <= c · cond(A) · eps · |x| with a small c (measured 1.3 over these
    # systems); every third one has a zero leading pivot, which fails without pivoting.
    rng = np.random.default_rng(0)
    for trial in range(120):
        n = int(rng.integers(1, 10))
        a = rng.normal(size=(n, n))
        if trial % 3 == 0 and n > 1:
            a[0, 0] = 0.0
        b = rng.normal(size=n)
        x = np.asarray(small_linalg.solve(jnp.asarray(a, F64), jnp.asarray(b, F64)))
        reference = np.linalg.solve(a, b)
        bound = 16 * np.linalg.cond(a) * np.finfo(np.float64).eps * np.max(np.abs(reference))
        assert np.max(np.abs(x - reference)) <= bound, (trial, n)


def test_solve3_matches_lapack_within_the_conditioning_bound():
    # Cramer's rule is not backward stable in general, but for the well-conditioned I − h J of the plant step it
    # is as good as elimination; over random well- and moderately conditioned systems the same bound as above holds.
    rng = np.random.default_rng(1)
    for trial in range(100):
        a = np.eye(3) + rng.normal(scale=0.5, size=(3, 3))
        b = rng.normal(size=3)
        x = np.asarray(small_linalg.solve3(jnp.asarray(a, F64), jnp.asarray(b, F64)))
        reference = np.linalg.solve(a, b)
        bound = 16 * np.linalg.cond(a) * np.finfo(np.float64).eps * np.max(np.abs(reference))
        assert np.max(np.abs(x - reference)) <= bound, trial


def test_solve3_substituted_matches_lapack_on_diagonally_dominant_systems():
    # Its pivots are a_00 and the leading 2×2 minor (no pivoting): on matrices like the plant step's I − h J, whose
    # diagonal is >= 1 and dominant, it is as accurate as elimination (the same bound as above), and it agrees with
    # Cramer's rule to rounding.
    rng = np.random.default_rng(2)
    for trial in range(100):
        a = np.eye(3) * (1.0 + rng.uniform(0.0, 5.0, 3)) + rng.normal(scale=0.3, size=(3, 3)) * (1 - np.eye(3))
        b = rng.normal(size=3)
        x = np.asarray(small_linalg.solve3_substituted(jnp.asarray(a, F64), jnp.asarray(b, F64)))
        reference = np.linalg.solve(a, b)
        bound = 16 * np.linalg.cond(a) * np.finfo(np.float64).eps * np.max(np.abs(reference))
        assert np.max(np.abs(x - reference)) <= bound, trial
        cramer = np.asarray(small_linalg.solve3(jnp.asarray(a, F64), jnp.asarray(b, F64)))
        assert np.max(np.abs(x - cramer)) <= bound, trial
        assert x[2] == cramer[2]  # the last unknown is Cramer's, operation for operation


def test_solve_derivative_and_batching():
    rng = np.random.default_rng(1)
    a = jnp.asarray(rng.normal(size=(9, 9)) + 3 * np.eye(9), F64)
    b = jnp.asarray(rng.normal(size=9), F64)
    for argnum in (0, 1):
        ours = jax.jacfwd(small_linalg.solve, argnums=argnum)(a, b)
        lapack = jax.jacfwd(jnp.linalg.solve, argnums=argnum)(a, b)
        np.testing.assert_allclose(ours, lapack, rtol=0, atol=1e-12)
    matrices = jnp.asarray(rng.normal(size=(5, 4, 4)), F64)
    rhs = jnp.asarray(rng.normal(size=(5, 4)), F64)
    batched = jax.vmap(small_linalg.solve)(matrices, rhs)
    for i in range(5):  # the batch layout does not change any system's arithmetic
        np.testing.assert_array_equal(batched[i], small_linalg.solve(matrices[i], rhs[i]))
    with pytest.raises(ValueError, match="does not match"):
        small_linalg.solve(matrices[0], rhs[0][:3])


def test_solve_bordered_matches_lapack_within_the_conditioning_bound():
    # Bordered block-diagonal systems (border of 3, three 2×2 blocks, as the rover's step matrix), in random
    # orders of the indices: the same bound as the dense elimination above (measured worst 0.83 of it without the
    # factor 16); the inter-block entries are set to garbage that the solve must not read.
    rng = np.random.default_rng(2)
    for trial in range(100):
        permutation = rng.permutation(9)
        border, blocks = permutation[:3], (permutation[3:5], permutation[5:7], permutation[7:9])
        a = rng.normal(size=(9, 9)) + 2.0 * np.eye(9)
        for i, rows in enumerate(blocks):
            for j, cols in enumerate(blocks):
                if i != j:
                    a[np.ix_(rows, cols)] = 0.0
        b = rng.normal(size=9)
        reference = np.linalg.solve(a, b)
        garbage = a.copy()
        for i, rows in enumerate(blocks):
            for j, cols in enumerate(blocks):
                if i != j:
                    garbage[np.ix_(rows, cols)] = np.nan
        x = np.asarray(small_linalg.solve_bordered(jnp.asarray(garbage, F64), jnp.asarray(b, F64), border, blocks))
        bound = 16 * np.linalg.cond(a) * np.finfo(np.float64).eps * np.max(np.abs(reference))
        assert np.max(np.abs(x - reference)) <= bound, trial
    # A block with a zero leading entry needs its own pivoting (within the block).
    a = np.eye(5)
    a[3:5, 3:5] = [[0.0, 1.0], [1.0, 0.5]]
    a[0, 3], a[4, 1] = 0.3, -0.2
    b = np.arange(1.0, 6.0)
    x = small_linalg.solve_bordered(jnp.asarray(a, F64), jnp.asarray(b, F64), (0, 1, 2), ((3, 4),))
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="partition"):
        small_linalg.solve_bordered(jnp.eye(4), jnp.ones(4), (0, 1), ((2,), (2, 3)))
    with pytest.raises(ValueError, match="does not match"):
        small_linalg.solve_bordered(jnp.eye(4), jnp.ones(3), (0,), ((1, 2),))


def test_solve_bordered_derivative():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 5)) + 3 * np.eye(5)
    a[1, 3] = a[1, 4] = a[3, 1] = a[4, 1] = 0.0  # blocks (1,) and (3, 4) do not couple
    a, b = jnp.asarray(a, F64), jnp.asarray(rng.normal(size=5), F64)

    def ours(matrix, rhs):
        return small_linalg.solve_bordered(matrix, rhs, (0, 2), ((1,), (3, 4)))

    mask = (a != 0.0).astype(F64)

    def lapack(matrix, rhs):  # the solve of the structured matrix: no dependence on the entries not read
        return jnp.linalg.solve(matrix * mask, rhs)

    for argnum in (0, 1):
        np.testing.assert_allclose(jax.jacfwd(ours, argnums=argnum)(a, b),
                                   jax.jacfwd(lapack, argnums=argnum)(a, b), rtol=0, atol=1e-12)


def test_inverse2():
    m = jnp.asarray([[0.025, 0.025], [0.2083, -0.2083]], F64)
    np.testing.assert_allclose(small_linalg.inverse2(m), np.linalg.inv(np.asarray(m)), rtol=1e-15, atol=0)


@pytest.mark.parametrize("config", [bench.ROVER_CONFIG, bench.CIRCLE_CONFIG])
def test_batched_closed_loop_steps_call_no_lapack(config):
    built = bench.build_experiment(config, "float32")
    state = built.loop.init(built.params, built.initial_state, jax.random.PRNGKey(0))
    pair = jax.tree.map(lambda x: jnp.stack([x, x]), state)
    text = jax.jit(jax.vmap(built.loop.step, in_axes=(None, 0))).lower(built.params, pair).as_text()
    assert "lapack" not in text and "custom_call" not in text
