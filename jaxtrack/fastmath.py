"""Elementary functions that XLA:CPU vectorises: sin/cos by Cody–Waite reduction and Cephes polynomials, x^y for
x > 0 as exp(y log x), and a faster float32 exp; and :func:`computed_once`, which keeps XLA:CPU from repeating a
shared expression in every kernel that reads it.

Why: XLA:CPU (jaxlib 0.10.2) vectorises exp, log, tanh and expm1 along the batch but not sin, cos or pow. Measured on
this project's 2-core Xeon, float32 arrays of 73,728 elements (the rover's (B, 3, 2, 48) quadrature nodes at B = 256),
cycles per element: sin 5.8, cos 7.3, pow 10.9, against exp 0.9, log 1.4 and NumPy's own sin 1.2 and pow 2.9. The
Wong–Reece stress integrals of :mod:`jaxtrack.terramechanics` evaluate about six sines or cosines and one power per
node, so those scalar calls were most of the rover step; written as below they are a few dozen multiply-adds that
XLA fuses into the surrounding kernel.

Accuracy (``tests/test_fastmath.py``, against NumPy in float64 and float32):

- :func:`sincos` reduces x by k = round(2x/π) with π/2 split in three parts (Cody–Waite; Cephes ``sinf.c``/``sin.c``
  constants, doubled: the first part has 8 significant bits in float32 and 23 in float64, so k·C₁ is exact for
  |k| < 2¹⁶ and 2³⁰), then evaluates Cephes' minimax polynomials on [−π/4, π/4] (S. L. Moshier, *Cephes Math
  Library*, 1989-2000: ``sinf``/``cosf`` degree 7/8 in float32, ``sin``/``cos`` degree 13/14 in float64). Within
  2 ulps of the correctly rounded value for |x| ≤ :data:`SINCOS_DOMAIN` (asserted; in float64 within 1e-30
  absolute at the zeros kπ/2, where the three-part π/2 bounds it), which holds every angle of a wheel's contact
  patch (|θ| ≤ π/2 and half-differences of such angles) with a wide margin; out to |x| = 1000 the float32 error
  stays below 1e-7 absolute, and out to |x| = 1e4 rad (1,600 turns of a vehicle's unwrapped heading) it is
  9.1e-8 absolute in float32 (jnp.sin: 3.2e-8; the spacing of float32 values near 1 is 6e-8) and 2.2e-16 in
  float64 (tested). The tracked plant's heading, the position controller's heading and the trajectories' phase
  ω t use it since 2026-12-24: XLA:CPU called libm's ``sincosf`` for them one element at a time, 2.9 % of the
  circle loop's samples on the project's Zen 5 VM (``perf``, batch 4096), and the loop ran 5 % faster without.
- :func:`positive_power` is exp(y log x): its relative error is about (1 + |y log x|) ulps (a few ulps for the
  normal stress (cos(θ₁ − δ) − cos θ₁)^n with n ≈ 1 and a gap above 1e-4).

- :func:`exp` in float32 is Cephes ``expf`` (Cody–Waite reduction by ln 2 in two parts, a degree-5 polynomial, the
  power of two set in the exponent bits): within 1 ulp on [−87, 88] (tested on 2.2 M points). XLA:CPU's own
  float32 exp runs vectorised but took 2.1 cycles per element on the project's Zen 5 VM (expm1 3.3), this one
  1.0; :mod:`jaxtrack.terrain` takes e^(−a) − 1 from it in float32 (2026-12-24).

Both are differentiable: :func:`sincos` by a custom JVP (d sin = cos dx, d cos = −sin dx, reusing the pair), the
power through exp and log.

:func:`computed_once` is an exact identity (x divided by a run-time 1.0) that makes XLA:CPU compute a shared
expression once instead of once per kernel that reads it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

SINCOS_DOMAIN = 4.0  # |x| [rad] of the 2-ulp bound (tested); to |x| = 1000 the absolute error stays below 1e-7 in float32

# π/2 = C1 + C2 + C3 (Cephes' π/4 splits DP1, DP2, DP3, doubled: doubling is exact).
_HALF_PI_PARTS = {
    np.dtype(np.float32): (2.0 * 0.78515625, 2.0 * 2.4187564849853515625e-4, 2.0 * 3.77489497744594108e-8),
    np.dtype(np.float64): (
        2.0 * 7.85398125648498535156e-1,
        2.0 * 3.77489470793079817668e-8,
        2.0 * 2.69515142907905952645e-15,
    ),
}
# Polynomials in z = r² on |r| ≤ π/4, highest power first: sin r = r + r z P(z), cos r = 1 − z/2 + z² Q(z).
_SIN_COEFFICIENTS = {
    np.dtype(np.float32): (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1),
    np.dtype(np.float64): (
        1.58962301576546568060e-10,
        -2.50507477628578072866e-8,
        2.75573136213857245213e-6,
        -1.98412698295895385996e-4,
        8.33333333332211858878e-3,
        -1.66666666666666307295e-1,
    ),
}
_COS_COEFFICIENTS = {
    np.dtype(np.float32): (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2),
    np.dtype(np.float64): (
        -1.13585365213876817300e-11,
        2.08757008419747316778e-9,
        -2.75573141792967388112e-7,
        2.48015872888517045348e-5,
        -1.38888888888730564116e-3,
        4.16666666666665929218e-2,
    ),
}


def _horner(coefficients, z):
    result = jnp.full_like(z, coefficients[0])
    for c in coefficients[1:]:
        result = result * z + c
    return result


def _sincos_values(x):
    dtype = np.dtype(x.dtype)
    if dtype not in _HALF_PI_PARTS:
        return jnp.sin(x), jnp.cos(x)  # float16/bfloat16: no tuned constants, XLA's own
    c1, c2, c3 = _HALF_PI_PARTS[dtype]
    k = jnp.round(x * (2.0 / np.pi))
    r = ((x - k * c1) - k * c2) - k * c3
    z = r * r
    sin_r = r + r * z * _horner(_SIN_COEFFICIENTS[dtype], z)
    cos_r = 1.0 - 0.5 * z + z * z * _horner(_COS_COEFFICIENTS[dtype], z)
    quadrant = k.astype(jnp.int32) & 3
    swap = (quadrant & 1) == 1  # odd quadrants exchange sine and cosine
    sin_x = jnp.where(swap, cos_r, sin_r)
    cos_x = jnp.where(swap, sin_r, cos_r)
    sin_x = jnp.where((quadrant & 2) == 2, -sin_x, sin_x)  # quadrants 2, 3: sin changes sign
    cos_x = jnp.where((quadrant == 1) | (quadrant == 2), -cos_x, cos_x)  # quadrants 1, 2: cos changes sign
    return sin_x, cos_x


@jax.custom_jvp
def sincos(x):
    """(sin x, cos x) of a float array, vectorisable on XLA:CPU; accurate for |x| ≤ :data:`SINCOS_DOMAIN`
    (module docstring). Non-finite x gives NaN."""
    return _sincos_values(jnp.asarray(x))


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    sin_x, cos_x = sincos(x)
    return (sin_x, cos_x), (cos_x * dx, -sin_x * dx)


def sin(x):
    """sin x [-] of an angle [rad] (see :func:`sincos`)."""
    return sincos(x)[0]


def cos(x):
    """cos x [-] of an angle [rad] (see :func:`sincos`)."""
    return sincos(x)[1]


def positive_power(base, exponent):
    """base^exponent for base > 0 as exp(exponent · log base); base ≤ 0 gives NaN or 0 as exp(y log x) does, so
    callers keep the base positive (module docstring)."""
    return jnp.exp(exponent * jnp.log(base))


# Cephes expf (S. L. Moshier): x = k ln 2 + r with ln 2 = C1 + C2 (C1 has 9 significant bits, so k C1 is exact for
# |k| < 2^15), e^r = 1 + r + r² P(r) on |r| ≤ ln(2)/2, P of degree 5; peak relative error 1.7e-7 over ±88 (Cephes).
_EXP_LN2_PARTS = (0.693359375, -2.12194440e-4)
_EXP_COEFFICIENTS = (1.9875691500e-4, 1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2, 1.6666665459e-1,
                     5.0000001201e-1)
EXP_RANGE = (-87.0, 88.0)  # float32 arguments whose 2^k stays a normal number; beyond: 0 below, inf above (e^x
# leaves float32's normal numbers at −87.34 and overflows at 88.72: both ends are cut short by under a unit)


def exp_parts_float32(x):
    """The pieces of Cephes ``expf`` for float32 ``x`` (any shape): (k, r, P, 2^k) with x = k ln 2 + r (x clipped to
    :data:`EXP_RANGE`, k a whole float, |r| ≤ ln(2)/2) and e^r = 1 + r + r² P(r), so e^x = (1 + r + r² P) 2^k.
    Where k = 0 (|x| < ln(2)/2), r is x exactly and P(x) = (e^x − 1 − x)/x² to float32 precision: callers that need
    e^x − 1 or (e^x − 1 − x)/x² there take it without the cancellation of e^x − 1
    (:func:`jaxtrack.terrain.shear_fraction_and_slope_positive`)."""
    clamped = jnp.clip(x, *EXP_RANGE)
    k = jnp.round(clamped * np.float32(1.4426950408889634))
    r = clamped - k * np.float32(_EXP_LN2_PARTS[0])
    r = r - k * np.float32(_EXP_LN2_PARTS[1])
    polynomial = _horner(tuple(np.float32(c) for c in _EXP_COEFFICIENTS), r)
    scale = jax.lax.bitcast_convert_type((k.astype(jnp.int32) + 127) << 23, jnp.float32)
    return k, r, polynomial, scale


@jax.custom_jvp
def _exp_float32(x):
    _, r, polynomial, scale = exp_parts_float32(x)
    mantissa = polynomial * (r * r) + r + np.float32(1.0)
    value = mantissa * scale
    value = jnp.where(x > EXP_RANGE[1], np.float32(np.inf), value)
    return jnp.where(x < EXP_RANGE[0], np.float32(0.0), value)


@_exp_float32.defjvp
def _exp_float32_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    value = _exp_float32(x)
    return value, value * dx


def exp(x):
    """e^x, vectorised on XLA:CPU in float32 (Cephes ``expf``: within 1 ulp on :data:`EXP_RANGE`, measured on 2.2 M
    points, ``tests/test_fastmath.py``; 0 below x = −87, where e^x is about float32's smallest normal number, inf
    above 88; NaN stays NaN); other dtypes call ``jnp.exp``. XLA:CPU's own float32 exp took 2.1 cycles per
    element on the project's Zen 5 VM (512-bit vectors; expm1 3.3), this one 1.0."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float32:
        return jnp.exp(x)
    return _exp_float32(x)


def exact_one(positive):
    """1.0 exactly, computed at run time as ``positive / positive`` (``positive`` > 0 and finite; NaN where it is
    NaN or infinite), shaped like it and without a gradient: the divisor of :func:`computed_once`. Shape it like the
    batch (under ``vmap``, a per-vehicle quantity): XLA rewrites a division by a broadcast scalar into a
    multiplication by its reciprocal, which it would repeat like any other cheap operation."""
    return jax.lax.stop_gradient(positive / positive)


def computed_once(x, one):
    """``x`` itself, computed in one kernel for all the kernels that read it (XLA:CPU).

    XLA:CPU (jaxlib 0.10.2) builds one kernel per value that leaves a fusion and copies the whole expression of a
    cheap operand (multiplies, adds, selects, the polynomials of :func:`exp`) into every kernel that reads it; it
    has no multi-output fusion in the default pipeline (its ``xla_cpu_use_multi_output_fusion`` backend option
    made the circle loop ~25 % slower). A floating-point division is "expensive" to its fusion pass and is computed
    once, its result read back from memory. ``x / one``, with ``one`` the exact run-time 1.0 of :func:`exact_one`,
    is such a division and returns x bitwise (−0, ±inf and NaN included; subnormals become zeros, as in every
    XLA:CPU arithmetic operation, which flushes them); its derivative is dx
    (``one`` carries none). Costs one division per element. Measured on the circle loop: the crawler bracket's
    kink residuals (read by both bracket ends) and the driving forces (read by the body update and the outputs)
    computed once, with :func:`jaxtrack.small_linalg.solve3_substituted`, ran 5-7 % faster (in-process alternation,
    batch 4096, 2026-12-24)."""
    return x / one
