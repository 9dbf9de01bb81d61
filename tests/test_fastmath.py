"""jaxtrack.fastmath against NumPy's libm: sin/cos within 2 ulps on |x| <= 4 rad (float32 against the float64 value,
float64 against NumPy's float64), derivatives, the power, and the wheel-soil kernel free of scalar trig calls."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack import fastmath, terramechanics


def _ulps(got, reference, dtype):
    """|got − reference| in units in the last place of the reference rounded to ``dtype``."""
    spacing = np.spacing(np.abs(reference).astype(dtype)).astype(np.float64)
    return np.abs(np.asarray(got, np.float64) - reference) / spacing


def _angles(limit, count, dtype):
    grid = np.linspace(-limit, limit, count)
    tiny = np.geomspace(1e-30, 1e-2, 200)
    return np.concatenate([grid, tiny, -tiny, [0.0, np.pi / 4, np.pi / 2, np.pi, -np.pi / 2]]).astype(dtype)


def test_sincos_float32_within_two_ulps_on_the_domain():
    x = _angles(fastmath.SINCOS_DOMAIN, 2_000_001, np.float32)
    sin_x, cos_x = jax.jit(fastmath.sincos)(jnp.asarray(x))
    wide = x.astype(np.float64)
    assert _ulps(sin_x, np.sin(wide), np.float32).max() <= 2.0
    assert _ulps(cos_x, np.cos(wide), np.float32).max() <= 2.0


def test_sincos_float32_absolute_error_far_outside_the_domain():
    # Beyond |x| = 4 the result stays within 1e-7 absolutely (relative accuracy degrades near the zeros).
    x = np.linspace(-1000.0, 1000.0, 2_000_001).astype(np.float32)
    sin_x, cos_x = jax.jit(fastmath.sincos)(jnp.asarray(x))
    wide = x.astype(np.float64)
    assert np.abs(np.asarray(sin_x, np.float64) - np.sin(wide)).max() < 1e-7
    assert np.abs(np.asarray(cos_x, np.float64) - np.cos(wide)).max() < 1e-7


def test_sincos_of_a_heading_after_many_turns():
    # The vehicles' headings and the trajectory's phase ω t use it unwrapped: to |x| = 1e4 rad (1,600 turns) the
    # float32 result stays within 1e-7 absolutely (measured 9.1e-8, jnp.sin 3.2e-8: both below the ~6e-8 spacing
    # of float32 values near 1), float64 within 4.5e-16 (measured 2.2e-16).
    for dtype, bound in ((np.float32, 1e-7), (np.float64, 4.5e-16)):
        x = np.random.default_rng(0).uniform(-1e4, 1e4, 400_000).astype(dtype)
        sin_x, cos_x = jax.jit(fastmath.sincos)(jnp.asarray(x))
        wide = x.astype(np.float64)
        assert np.abs(np.asarray(sin_x, np.float64) - np.sin(wide)).max() < bound, dtype
        assert np.abs(np.asarray(cos_x, np.float64) - np.cos(wide)).max() < bound, dtype


def test_sincos_float64_within_two_ulps_of_numpy():
    x = _angles(fastmath.SINCOS_DOMAIN, 400_001, np.float64)
    sin_x, cos_x = jax.jit(fastmath.sincos)(jnp.asarray(x))
    # NumPy's float64 sin/cos are within one ulp themselves: 2 ulps bounds the two errors together. At the zeros
    # (x next to kπ for sin, (k + 1/2)π for cos) the result is ~1e-16 and the three-part π/2 (good to ~1e-31)
    # bounds the error instead: 1e-30 absolute.
    for got, reference in ((sin_x, np.sin(x)), (cos_x, np.cos(x))):
        error = np.abs(np.asarray(got) - reference)
        assert np.all(error <= 2.0 * np.spacing(np.abs(reference)) + 1e-30)


def test_sincos_derivatives_and_non_finite_input():
    x = jnp.linspace(-3.0, 3.0, 61)
    d_sin = jax.vmap(jax.grad(fastmath.sin))(x)
    d_cos = jax.vmap(jax.grad(fastmath.cos))(x)
    np.testing.assert_allclose(d_sin, np.cos(np.asarray(x)), rtol=0, atol=4e-16)
    np.testing.assert_allclose(d_cos, -np.sin(np.asarray(x)), rtol=0, atol=4e-16)
    # Central differences of a composite through both outputs (float64, step 1e-6: truncation ~1e-12).
    def f(t):
        s, c = fastmath.sincos(2.0 * t)
        return s * c + s * s
    h = 1e-6
    for t in (-1.3, 0.2, 0.7):
        fd = (f(t + h) - f(t - h)) / (2 * h)
        np.testing.assert_allclose(jax.grad(f)(t), fd, rtol=1e-8)
    assert np.all(np.isnan(np.asarray(fastmath.sincos(jnp.array([np.nan, np.inf, -np.inf])))))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_positive_power_relative_error(dtype):
    rng = np.random.default_rng(0)
    base = np.geomspace(1e-6, 1.0, 100_000).astype(dtype)
    exponent = rng.uniform(0.3, 1.6, base.size).astype(dtype)
    got = np.asarray(jax.jit(fastmath.positive_power)(jnp.asarray(base), jnp.asarray(exponent)), np.float64)
    reference = np.power(base.astype(np.float64), exponent.astype(np.float64))
    eps = np.finfo(dtype).eps
    # exp(y log x): the rounding of y log x (|y log x| ulps of the exponent) plus a few of exp and log.
    bound = (4.0 + np.abs(exponent * np.log(base.astype(np.float64)))) * eps
    assert np.all(np.abs(got - reference) / reference <= bound)


def test_wheel_soil_node_kernels_call_no_scalar_trig():
    """The Wong–Reece stress integrals lower with no sin/cos/pow over the quadrature nodes (XLA:CPU would turn
    each into a scalar call per node; the module docstring of jaxtrack.fastmath has the measurements)."""
    soil = terramechanics.soil("hit_lss1", jnp.float32)
    wheel = terramechanics.WheelParams(jnp.float32(0.1), jnp.float32(0.06))

    def forces(theta, slip):  # the stress integrals and their forward-mode derivative (the entry-angle Newton's)
        return jax.jvp(lambda t: terramechanics.contact_forces(soil, wheel, t, slip), (theta,), (jnp.ones_like(theta),))

    batch = jnp.full((64,), 0.3, jnp.float32)
    text = jax.jit(jax.vmap(forces)).lower(batch, jnp.full((64,), 0.2, jnp.float32)).compile().as_text()
    nodes = (terramechanics.QUADRATURE_NODES, 2 * terramechanics.QUADRATURE_NODES)
    instructions = re.findall(r"= (\w+)\[([\d,]*)\]\S* ([\w\-]+)\(", text)
    assert any(op == "multiply" for _, _, op in instructions)  # the compiled text was parsed
    for _, shape, op in instructions:
        trailing = shape.split(",")[-1]
        assert not (trailing.isdigit() and int(trailing) in nodes and op in ("sine", "cosine", "power")), (op, shape)


def test_float32_exp_within_an_ulp_and_its_ends():
    """fastmath.exp (Cephes expf) against NumPy's float64 exp on 2.2 M float32 points over its range: within 1 ulp of
    the float32 spacing at the exact value (measured: 0.97); 0 below −87, inf above 88, NaN stays NaN; its JVP is
    e^x dx; float64 goes to jnp.exp."""
    x = np.concatenate([np.linspace(-87.0, 88.0, 2_000_001), np.linspace(-1.0, 1.0, 200_001)]).astype(np.float32)
    value = np.asarray(fastmath.exp(jnp.asarray(x)))
    exact = np.exp(x.astype(np.float64))
    ulp = np.spacing(exact.astype(np.float32)).astype(np.float64)
    assert value.dtype == np.float32 and np.max(np.abs(value - exact) / ulp) <= 1.0
    ends = np.asarray(fastmath.exp(jnp.asarray([-200.0, -87.5, 88.5, np.inf, -np.inf, np.nan, 0.0], jnp.float32)))
    assert ends[0] == 0.0 and ends[1] == 0.0 and ends[2] == np.inf and ends[3] == np.inf and ends[4] == 0.0
    assert np.isnan(ends[5]) and ends[6] == 1.0
    point = jnp.float32(0.7)
    assert float(jax.grad(fastmath.exp)(point)) == float(fastmath.exp(point))
    wide = jnp.asarray(np.linspace(-5.0, 5.0, 101))
    assert wide.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(fastmath.exp(wide)), np.asarray(jnp.exp(wide)))


def test_computed_once_is_exact_and_keeps_a_shared_expression_in_one_kernel():
    """computed_once(x, exact_one(p)) is x bitwise (zeros of both signs, ±inf, NaN, the largest and smallest normal
    numbers, float32 and float64), subnormals flushed to zero as by any XLA:CPU arithmetic (x times a run-time 1),
    with derivative 1; compiled, an expression read by three kernels appears once instead of three times (XLA:CPU
    copies a cheap operand's expression into each kernel that reads it: the reason for computed_once)."""
    for dtype in (np.float32, np.float64):
        info = np.finfo(dtype)
        rng = np.random.default_rng(0)
        x = np.concatenate([
            np.array([0.0, -0.0, np.inf, -np.inf, np.nan, info.max, -info.max, info.tiny, -info.tiny, 1.0, -1.0]),
            rng.normal(size=1000) * 10.0 ** rng.integers(-30, 30, 1000),
            np.array([info.smallest_subnormal, -info.smallest_subnormal, info.tiny / 2]),
        ]).astype(dtype)
        positive = (np.abs(rng.normal(size=x.size)) + 1e-3).astype(dtype)
        one = fastmath.exact_one(jnp.asarray(positive))
        got = np.asarray(jax.jit(fastmath.computed_once)(jnp.asarray(x), one))
        times_one = np.asarray(jax.jit(lambda a, b: a * b)(jnp.asarray(x), jnp.ones(x.size, dtype) + 0 * one))
        normal = slice(0, x.size - 3)
        assert got.dtype == dtype and np.array_equal(got[normal].view(np.uint8), x[normal].view(np.uint8))
        assert np.array_equal(got.view(np.uint8), times_one.view(np.uint8))  # the subnormals: as XLA's own arithmetic
    assert float(jax.grad(lambda v: fastmath.computed_once(v * v, fastmath.exact_one(v + 2.0)))(jnp.float32(1.5))) == 3.0

    def chain(x):  # twenty multiply-adds, cheap enough for XLA to copy into every reader
        t = x
        for _ in range(20):
            t = t * x + 1.0
        return t

    def readers(shared):
        return lambda x: (lambda t: (t * 2.0 + x, t * 3.0 - x, t * t))(shared(x))

    batch = jnp.linspace(0.0, 1.0, 1024, dtype=jnp.float32)

    def multiplies(f):
        return jax.jit(f).lower(batch).compile().as_text().count(" multiply(")

    once = multiplies(readers(lambda x: fastmath.computed_once(chain(x), fastmath.exact_one(x + 1.0))))
    repeated = multiplies(readers(chain))
    assert repeated >= 3 * 20 and once <= 20 + 6, (once, repeated)
