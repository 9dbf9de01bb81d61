"""Wong's shear-displacement track law F = N μ f(λL/K) (paper 1, eq. 8; REFERENCE §1) and the surface presets.

Reference values come from mpmath at 50 digits when it is installed, else from float64 forms that are accurate
where they are used (the closed form away from 0, a long Taylor series near 0).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack.errors import ParameterError
from jaxtrack.terrain import SURFACES, series_switch, shear_fraction, surface, track_traction

try:
    import mpmath
except ImportError:  # pragma: no cover - exercised only where mpmath is missing
    mpmath = None


def reference_fraction(a):
    """(f(a), f'(a)) of f(a) = 1 − (1 − e^(−a))/a, odd-extended, to ~1e-16 relative."""
    sign = -1.0 if a < 0 else 1.0
    b = abs(a)
    if mpmath is not None:
        if b == 0:
            return 0.0, 0.5
        # The closed forms cancel about log10(1/b) digits (value) and 2 log10(1/b) (slope): carry enough.
        digits = 40 + 2 * max(0, math.ceil(-math.log10(b)))
        with mpmath.workdps(digits):
            x = mpmath.mpf(b)
            value = 1 - (1 - mpmath.exp(-x)) / x
            slope = (1 - mpmath.exp(-x) * (1 + x)) / x**2  # d/dx of the above, in closed form
            return sign * float(value), float(slope)
    if b < 1.0:
        # f(b) = Σ_{k≥1} (−1)^(k+1) b^k/(k+1)!, f'(b) = Σ_{k≥1} (−1)^(k+1) k b^(k−1)/(k+1)!; 40 terms is exact here.
        value = sum((-1) ** (k + 1) * b**k / math.factorial(k + 1) for k in range(1, 40))
        slope = sum((-1) ** (k + 1) * k * b ** (k - 1) / math.factorial(k + 1) for k in range(1, 40))
        return sign * value, slope
    return sign * (1 + math.expm1(-b) / b), (1 - math.exp(-b) * (1 + b)) / b**2


# Representative parameters: N = m g / 2 of the 5.3 kg robot, carpet μ and K, L = 0.25 m.
N, MU, K, L = 26.0, 0.6, 0.015, 0.25


def test_zero_at_zero_slip():
    assert float(track_traction(0.0, N, MU, K, L)) == 0.0
    assert float(track_traction(-0.0, N, MU, K, L)) == 0.0
    assert float(shear_fraction(0.0)) == 0.0


@pytest.mark.parametrize(
    "normal, mu, modulus, length", [(26.0, 0.6, 0.015, 0.25), (20.8, 0.8, 0.006, 0.3), (1.0, 0.5, 0.025, 0.1)]
)
def test_slope_at_zero_is_mu_n_l_over_2k(normal, mu, modulus, length):
    slope = jax.grad(track_traction)(0.0, normal, mu, modulus, length)
    expected = mu * normal * length / (2.0 * modulus)
    assert abs(float(slope) - expected) <= 1e-12 * expected
    # The parameter gradients at zero slip are finite (and zero: F vanishes identically in them there).
    grads = jax.grad(track_traction, argnums=(1, 2, 3, 4))(0.0, normal, mu, modulus, length)
    assert all(np.isfinite(float(g)) and float(g) == 0.0 for g in grads)


@pytest.mark.parametrize("slip", [0.05, 0.3, 1.0])
def test_tends_to_mu_n_at_large_slip(slip):
    # With L/K = 0.25/1e-5, a = λL/K ≥ 1250: 1 − f(a) = (1 − e^(−a))/a lies in (0, 1/a].
    modulus = 1e-5
    a = slip * L / modulus
    force = float(track_traction(slip, N, MU, modulus, L))
    gap = (MU * N - force) / (MU * N)
    assert 0.0 < gap <= (1.0 / a) * (1 + 1e-12)
    assert gap == pytest.approx(1.0 / a, rel=1e-12)  # e^(−a) is below float64 resolution here
    assert float(track_traction(-slip, N, MU, modulus, L)) == -force


def test_odd_in_slip():
    slips = jnp.asarray(np.sort(np.concatenate([np.logspace(-14, 1, 200), [0.0999999, 0.1, 0.1000001]])))
    positive = track_traction(slips, N, MU, K, L)
    negative = track_traction(-slips, N, MU, K, L)
    np.testing.assert_array_equal(np.asarray(negative), -np.asarray(positive))
    slope_pos = jax.vmap(jax.grad(track_traction), in_axes=(0, None, None, None, None))(slips, N, MU, K, L)
    slope_neg = jax.vmap(jax.grad(track_traction), in_axes=(0, None, None, None, None))(-slips, N, MU, K, L)
    np.testing.assert_array_equal(np.asarray(slope_neg), np.asarray(slope_pos))  # f' is even
    assert np.all(np.diff(np.asarray(positive)) > 0)  # strictly increasing


# Slips at which the law is evaluated against the high-precision reference; K/L = 1 makes a = λ. The points around
# 0.1 straddle the switch from the Taylor series to the closed form.
REFERENCE_ARGUMENTS = [1e-12, 1e-8, 1e-4, 0.01, 0.05, 0.0999999, 0.1, 0.1000001, 0.3, 1.0, 3.0, 30.0]


@pytest.mark.parametrize("a", REFERENCE_ARGUMENTS + [-x for x in REFERENCE_ARGUMENTS])
def test_value_and_gradient_match_high_precision_reference(a):
    value = float(shear_fraction(jnp.float64(a)))
    slope = float(jax.grad(shear_fraction)(jnp.float64(a)))
    ref_value, ref_slope = reference_fraction(a)
    # Value: the series is truncated after a^8/9! (error < a^9/10! ≈ 3e-16 absolute at the switch, 6e-15 relative)
    # and the closed form loses ~1.3 digits to cancellation at a = 0.1; 1e-14 relative covers both with margin.
    assert abs(value - ref_value) <= 1e-14 * abs(ref_value)
    # Gradient: the differentiated series drops one more term (9 a^8/10! ≈ 2.5e-14 absolute at the switch).
    assert abs(slope - ref_slope) <= 1e-13 * abs(ref_slope)


def test_gradient_exact_at_and_near_zero_through_track_law():
    for slip in [0.0, 1e-300, 1e-12, -1e-12, 1e-8]:
        value, slope = jax.value_and_grad(track_traction)(slip, N, MU, K, L)
        ref_value, ref_slope = reference_fraction(slip * L / K)
        assert np.isfinite(float(value)) and np.isfinite(float(slope))
        assert abs(float(value) - N * MU * ref_value) <= 1e-14 * max(abs(N * MU * ref_value), 1e-300)
        assert abs(float(slope) - N * MU * ref_slope * L / K) <= 1e-13 * N * MU * ref_slope * L / K
    # Second derivative is finite too (f''(0±) = ∓1/3: the odd extension is C¹, not C²).
    curvature = jax.grad(jax.grad(shear_fraction))
    assert float(curvature(1e-9)) == pytest.approx(-1.0 / 3.0, rel=1e-6)
    assert float(curvature(-1e-9)) == pytest.approx(1.0 / 3.0, rel=1e-6)


def test_f_is_inverse_e_at_unit_argument():
    # λ L / K = 1  =>  f = 1 − (1 − e^(−1)) = e^(−1).
    slip = K / L
    force = float(track_traction(slip, 1.0, 1.0, K, L))
    assert abs(force - math.exp(-1.0)) <= 2e-16
    assert float(shear_fraction(1.0)) == pytest.approx(math.exp(-1.0), rel=1e-15)


def test_depends_only_on_slip_times_length_over_modulus():
    for slip, modulus, length in [(0.2, 0.01, 0.25), (0.1, 0.02, 1.0), (0.4, 0.005, 0.0625)]:
        a = slip * length / modulus
        assert float(track_traction(slip, N, MU, modulus, length)) == pytest.approx(
            N * MU * float(shear_fraction(a)), rel=1e-15
        )


def test_float32_value_and_gradient_finite_and_accurate():
    args = np.array([0.0, 1e-30, 1e-12, 1e-8, 1e-4, 0.0999999, 0.1, 0.1000001, 0.3, 1.0, 30.0, 1e4], dtype=np.float32)
    args = np.concatenate([args, -args[1:]])
    values = np.asarray(shear_fraction(jnp.asarray(args, jnp.float32)))
    slopes = np.asarray(jax.vmap(jax.grad(shear_fraction))(jnp.asarray(args, jnp.float32)))
    assert values.dtype == np.float32 and slopes.dtype == np.float32
    assert np.all(np.isfinite(values)) and np.all(np.isfinite(slopes))
    eps = float(np.finfo(np.float32).eps)
    for a, value, slope in zip(args, values, slopes):
        ref_value, ref_slope = reference_fraction(float(a))
        # Small branch (|a| below float32's switch at ln(2)/2): a few ulps, relative. Closed branch: f = 1 + e/a with
        # e = e^(−a) − 1 cancels, so its error is a few ulps of the O(1) terms, absolute: ≤ 4 eps for f and
        # ≤ 4 eps/|a| for f' = −e^(−a)/a − e/a² (the test below). With the switch at 0.1 (until 2026-12-24) the
        # closed form at a = 0.1 was 1.8e-7 (f) and 2.8e-6 (f') off, 4e-6 and 6e-6 relative; float64 does not have
        # this issue (test above, 1e-14).
        closed = abs(float(a)) >= series_switch(jnp.float32)
        assert abs(value - ref_value) <= 1e-6 * abs(ref_value) + (4 * eps if closed else 0.0)
        assert abs(slope - ref_slope) <= 1e-6 * abs(ref_slope) + (4 * eps / abs(float(a)) if closed else 0.0)
    # The track law itself in float32 at zero slip: value 0, slope μ N L / (2K).
    f32 = jnp.float32
    slope = jax.grad(track_traction)(f32(0.0), f32(N), f32(MU), f32(K), f32(L))
    assert slope.dtype == jnp.float32
    assert float(slope) == pytest.approx(MU * N * L / (2 * K), rel=1e-6)


def test_float32_small_branch_within_two_ulps():
    # In float32, below the switch ln(2)/2 (where Cephes expf needs no range reduction, jaxtrack.terrain.series_switch)
    # f = a P(−a) and f' = 1 − (1 + a) P(−a) with the exp's own polynomial P: no cancellation, so value and slope
    # (f' through jax.grad, the custom JVP, and the Newton's written-out pair) stay within 2 ulps of the reference,
    # relative (measured 2026-12-25: 0.95 and 1.57 ulps over 3,000 points).
    from jaxtrack.terrain import shear_fraction_and_slope_positive

    assert series_switch(jnp.float32) == pytest.approx(0.5 * math.log(2.0), rel=1e-15)
    assert series_switch(jnp.float64) == 0.1
    switch = np.float32(series_switch(jnp.float32))
    args = np.geomspace(1e-8, np.nextafter(switch, np.float32(0)), 400).astype(np.float32)
    values = np.asarray(shear_fraction(jnp.asarray(args)))
    slopes = np.asarray(jax.vmap(jax.grad(shear_fraction))(jnp.asarray(args)))
    written_value, written_slope = (np.asarray(x) for x in shear_fraction_and_slope_positive(jnp.asarray(args)))
    reference = np.array([reference_fraction(float(a)) for a in args])
    eps = float(np.finfo(np.float32).eps)
    for computed, column in ((values, 0), (slopes, 1), (written_value, 0), (written_slope, 1)):
        assert computed.dtype == np.float32
        assert np.max(np.abs(computed - reference[:, column]) / np.abs(reference[:, column])) <= 2 * eps
    # The value function and its gradient are the written-out pair, bitwise (one evaluation for both).
    assert np.array_equal(values, written_value) and np.array_equal(slopes, written_slope)


def test_float32_closed_branch_within_a_few_ulps_of_the_order_one_terms():
    # Above the switch f = 1 + e/a and f' = −(e + f)/a with e = exp(−a) − 1 (jaxtrack.fastmath.exp_parts_float32):
    # the error is rounding of the O(1) terms, ≤ 4 ulps of 1 for f and ≤ 4 ulps / a for f', over ln(2)/2 ≤ a ≤ 100
    # (measured 2026-12-25: 1.36 ulps and 1.76 ulps / a at the switch).
    from jaxtrack.terrain import shear_fraction_and_slope_positive

    args = np.geomspace(series_switch(jnp.float32), 100.0, 400).astype(np.float32)
    args[0] = np.nextafter(np.float32(series_switch(jnp.float32)), np.float32(1))
    values = np.asarray(shear_fraction(jnp.asarray(args)))
    slopes = np.asarray(jax.vmap(jax.grad(shear_fraction))(jnp.asarray(args)))
    written_value, written_slope = (np.asarray(x) for x in shear_fraction_and_slope_positive(jnp.asarray(args)))
    reference = np.array([reference_fraction(float(a)) for a in args])
    eps = float(np.finfo(np.float32).eps)
    for computed in (values, written_value):
        assert np.all(np.abs(computed - reference[:, 0]) <= 4 * eps)
    for computed in (slopes, written_slope):
        assert np.all(np.abs(computed - reference[:, 1]) <= 4 * eps / args)


def test_float32_switch_is_where_the_exp_reduces_its_argument():
    # The small branch is taken exactly where Cephes expf's k = round(−a log₂e) is 0 (r = −a exactly there), and the
    # two branches meet at the switch within the closed branch's bound.
    from jaxtrack import fastmath
    from jaxtrack.terrain import shear_fraction_and_slope_positive

    switch = np.float32(series_switch(jnp.float32))
    around = np.array([np.nextafter(switch, np.float32(0)), switch, np.nextafter(switch, np.float32(1))], np.float32)
    k, r, _, _ = (np.asarray(x) for x in fastmath.exp_parts_float32(-jnp.asarray(around)))
    assert list(k) == [0.0, 0.0, -1.0] and r[0] == -around[0] and r[1] == -around[1]
    value, slope = (np.asarray(x) for x in shear_fraction_and_slope_positive(jnp.asarray(around)))
    reference = np.array([reference_fraction(float(a)) for a in around])
    eps = float(np.finfo(np.float32).eps)
    assert np.all(np.abs(value - reference[:, 0]) <= 2 * eps * reference[:, 0] + (0, 0, 4 * eps))
    assert np.all(np.abs(slope - reference[:, 1]) <= 2 * eps * reference[:, 1] + (0, 0, 4 * eps / around[2]))


def test_surface_presets_and_unknown_name():
    for name, preset in SURFACES.items():
        assert surface(name) is preset
        assert 0 < preset.friction < 1.5 and 1e-3 <= preset.shear_modulus <= 0.05
    with pytest.raises(ParameterError, match="'ice'.*allowed: carpet, concrete, firm_sand, loose_sand"):
        surface("ice")
