"""Ground models: crawler traction (Wong's shear-displacement law) and named surface presets.

Track traction (paper 1, eq. 8; Wong, *Theory of Ground Vehicles*, 4th ed., ch. 2): with uniform ground pressure
under a rigid track of contact length L, the shear displacement grows linearly from the front of the contact patch,
j(x) = λ x, and Janosi–Hanamoto's law τ = τ_max (1 − e^(−j/K)) integrates to

    F = N μ f(a),   f(a) = 1 − (1 − e^(−a)) / a,   a = λ L / K.

``f`` is extended as an odd function of the slip (a skidding track pushes backwards with the same law). It is 0/0 at
a = 0; below a switch its Taylor series f(a) = Σ_k (−1)^(k+1) a^k / (k+1)! is used (to k = 8; in float32 a form of
it without a polynomial of its own, below), and both branches
are evaluated on safe arguments (the "double where" trick) so that the value *and* the gradient are exact and finite
at zero slip: f(0) = 0, f'(0) = 1/2, hence dF/dλ(0) = N μ L / (2K).

The switch and the closed form's e^(−a) − 1 depend on the precision (:func:`series_switch`):

- float64: switch at |a| = 0.1, ``expm1``; the series' truncation is below 1e-14 relative (the first omitted term
  over f ≈ a/2 is 2 a⁸/10! ≈ 6e-15 at the switch).
- float32 (since 2026-12-25, :func:`_fraction_and_slope_float32`): one Cephes exp of −a
  (:func:`jaxtrack.fastmath.exp_parts_float32`, −a = k ln 2 + r, e^r = 1 + r + r² P(r)) gives both branches. Below
  the switch ln(2)/2 the reduction takes k = 0 and r = −a exactly, so e^(−a) − 1 = −a + a² P(−a) and
  f = a P(−a), f' = 1 − (1 + a) P(−a): the series in the exp's own minimax polynomial, within 2 ulps relative
  (tested), with no second polynomial; above it the closed form with e^(−a) − 1 from the same pieces, within
  4 ulps of the O(1) terms, absolute (e^(−a) ≤ 0.71 there; tested). ``jax.grad`` of f takes f' from the same
  evaluation (a custom JVP). The crawler Newton iteration went from 156 to 124 counted operations and the circle
  loop ran ×1.06–1.08 faster (in-process alternation with the version below, 14 rounds each in two runs, batch
  4096, two host devices, 2026-12-25). Before: the Taylor series of f and of f' to |a| = 0.5 (eight terms each;
  the first omitted term 2.5e-9 of f there) and e^(−a) − 1 as :func:`jaxtrack.fastmath.exp` minus one above it
  (XLA:CPU's float32 ``expm1`` took 3.3 cycles per element on the project's Zen 5 VM against 1.0 for that exp;
  ~3 % of the circle loop, 2026-12-24); from 17:35 to 18:40 UTC on 2026-12-24 the switch at 0.1 with five terms;
  before that, the float64 rule.
- Narrower dtypes (float16, bfloat16): the series to |a| = 0.5 and e^(−a) − 1 as ``jnp.exp`` minus one.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtrack import fastmath
from jaxtrack.errors import ParameterError

# f(a) = Σ_k c_k a^k, k = 1..8: a/2! − a²/3! + a³/4! − … − a⁸/9!
_SERIES_COEFFICIENTS = (1 / 2, -1 / 6, 1 / 24, -1 / 120, 1 / 720, -1 / 5040, 1 / 40320, -1 / 362880)


def series_switch(dtype) -> float:
    """|a| below which f takes its small-argument form: the Taylor series to |a| = 0.1 in float64 (and in dtypes
    narrower than float32, to 0.5); in float32 a P(−a) with the exp's own polynomial, below ln(2)/2, where the exp
    needs no range reduction (module docstring)."""
    bits = jnp.finfo(dtype).bits
    if bits == 32:
        return _FLOAT32_SWITCH
    return 0.5 if bits < 32 else 0.1


# Where Cephes expf's range reduction of −a takes k = round(−a log₂e) = 0: a log₂e ≤ 1/2 (round half to even).
_FLOAT32_SWITCH = 0.5 * math.log(2.0)


def _exp_minus_one(x):
    """e^x − 1 for the closed branch's x = −a ≤ −(the switch): ``expm1`` in float64, exp − 1 in narrower dtypes."""
    if jnp.finfo(x.dtype).bits <= 32:
        return fastmath.exp(x) - 1.0
    return jnp.expm1(x)


def _branches(a):
    """(small, a_series, series, a_closed) of f(a), a >= 0, in float64 (and dtypes narrower than float32): which
    elements take the series, the safe arguments of both branches (the "double where"), and the series value in
    Horner form."""
    small = a < series_switch(a.dtype)
    a_series = jnp.where(small, a, 0.0)
    series = jnp.zeros_like(a_series)
    for c in reversed(_SERIES_COEFFICIENTS):
        series = (series + c) * a_series
    return small, a_series, series, jnp.where(small, 1.0, a)


def _fraction_and_slope_float32(a):
    """f(a) and f'(a) for float32 a >= 0, from one Cephes exp of −a (:func:`jaxtrack.fastmath.exp_parts_float32`:
    −a = k ln 2 + r, e^r = 1 + r + r² P(r)).

    Where k = 0 (a < ln(2)/2), r = −a exactly and e^(−a) − 1 = −a + a² P(−a), so f = 1 + (e^(−a) − 1)/a = a P(−a)
    and f' = −(e^(−a) − 1 + f)/a = 1 − (1 + a) P(−a): the series of f in the exp's own minimax polynomial, with no
    cancellation and no second polynomial. Elsewhere the closed form, f = 1 + e/a and f' = −(e + f)/a with
    e = e^(−a) − 1 from the same pieces. One polynomial and one divide per element, where the Taylor series of f
    and of f' below 0.5 took two more polynomials of eight terms besides the exp (the crawler Newton iteration:
    156 counted operations before, 2026-12-25)."""
    k, r, polynomial, scale = fastmath.exp_parts_float32(-a)
    small = k == 0
    em1 = (polynomial * (r * r) + r + 1.0) * scale - 1.0
    inverse = 1.0 / jnp.where(small, 1.0, a)
    closed = 1.0 + em1 * inverse
    closed_slope = -(em1 + closed) * inverse
    return jnp.where(small, a * polynomial, closed), jnp.where(small, 1.0 - (1.0 + a) * polynomial, closed_slope)


@jax.custom_jvp
def _shear_fraction_positive_float32(a):
    return _fraction_and_slope_float32(a)[0]


@_shear_fraction_positive_float32.defjvp
def _shear_fraction_positive_float32_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    value, slope = _fraction_and_slope_float32(a)
    return value, slope * da


def _shear_fraction_positive(a):
    """f(a) for a >= 0 (dimensionless), exact value and gradient at a = 0."""
    if a.dtype == jnp.float32:
        return _shear_fraction_positive_float32(a)
    small, _, series, a_closed = _branches(a)
    closed = 1.0 + _exp_minus_one(-a_closed) / a_closed
    return jnp.where(small, series, closed)


def shear_fraction_and_slope_positive(a):
    """f(a) and f'(a) for a >= 0 (dimensionless, any shape), written out: what ``jax.jvp`` of
    :func:`_shear_fraction_positive` gives, to rounding, in fewer operations (for Newton iterations,
    :func:`jaxtrack.plants.tracked._crawler_problem`). float32: :func:`_fraction_and_slope_float32`. Other dtypes:
    series below the switch, f'(a) = Σ_k k c_k a^(k−1); closed form above, with e = e^(−a) − 1: f = 1 + e/a,
    f' = −(e + f)/a (one divide instead of the quotient rule's four)."""
    if a.dtype == jnp.float32:
        return _fraction_and_slope_float32(a)
    small, a_series, series, a_closed = _branches(a)
    series_slope = jnp.zeros_like(a_series)
    for k in range(len(_SERIES_COEFFICIENTS), 1, -1):
        series_slope = (series_slope + k * _SERIES_COEFFICIENTS[k - 1]) * a_series
    series_slope = series_slope + _SERIES_COEFFICIENTS[0]
    inverse = 1.0 / a_closed
    em1 = _exp_minus_one(-a_closed)
    closed = 1.0 + em1 * inverse
    closed_slope = -(em1 + closed) * inverse
    return jnp.where(small, series, closed), jnp.where(small, series_slope, closed_slope)


def shear_fraction(a):
    """Odd shear-displacement traction fraction f(a) ∈ (−1, 1) of a = λ L / K (dimensionless, any shape)."""
    return _odd_fraction(jnp.asarray(a))


def _odd_fraction(a):
    # sign(a) * f(|a|) written without sign() so that the derivative at a = 0 is f'(0) = 1/2, not 0.
    positive = a >= 0
    a_abs = jnp.where(positive, a, -a)
    value = _shear_fraction_positive(a_abs)
    return jnp.where(positive, value, -value)


def track_traction(slip, normal_force, mu, shear_modulus, contact_length):
    """Crawler driving force F = N μ f(λ L / K) of Wong's shear-displacement law (paper 1, eq. 8).

    Args:
      slip: λ, slip ratio [-], any shape; positive when the crawler runs faster than the ground (driving).
      normal_force: N, normal load on the crawler [N], broadcastable with ``slip``.
      mu: μ, friction coefficient [-] (τ_max = μ p, cohesion neglected).
      shear_modulus: K, shear deformation modulus [m].
      contact_length: L, track contact length [m].

    Returns:
      Driving force [N], same shape as ``slip``; odd in ``slip``, zero at zero slip with slope N μ L / (2K),
      tending to ± N μ at large |slip|.
    """
    slip = jnp.asarray(slip)
    return normal_force * mu * _odd_fraction(slip * contact_length / shear_modulus)


class Surface(NamedTuple):
    """Ground surface seen by a rubber crawler.

    Fields:
      friction: μ [-], longitudinal friction coefficient of eq. (8).
      shear_modulus: K [m], shear deformation modulus of Janosi's law.
      lateral_friction: μ_t [-], lateral (skid-steering) resistance coefficient (Wong's simple kinetic model).
      rolling_resistance: f_r [-], motion-resistance coefficient (resistance force / normal load).
    """

    friction: float
    shear_modulus: float
    lateral_friction: float
    rolling_resistance: float


# Presets for a small rubber-tracked robot. Sources: Wong, Theory of Ground Vehicles (4th ed.), Table 2.x shear
# moduli (rubber track on concrete K ≈ 5–10 mm, grass/carpet 10–20 mm, firm sand ≈ 10 mm, loose sand 20–30 mm) and
# friction (rubber on dry concrete 0.7–0.9, tan φ ≈ 0.53–0.70 on dry sand); lateral coefficients μ_t,max 0.5–0.8 on
# firm ground (Wong ch. 7, skid steering); motion resistance of tracks 0.03–0.06 on firm ground, 0.08–0.15 on loose
# sand (Wong, Table 7.x). ../shared/REFERENCE.md §1 collects these ranges. Chosen as mid-range values.
SURFACES: dict[str, Surface] = {
    "concrete": Surface(friction=0.8, shear_modulus=0.006, lateral_friction=0.7, rolling_resistance=0.03),
    "carpet": Surface(friction=0.6, shear_modulus=0.015, lateral_friction=0.55, rolling_resistance=0.05),
    "firm_sand": Surface(friction=0.6, shear_modulus=0.012, lateral_friction=0.5, rolling_resistance=0.06),
    "loose_sand": Surface(friction=0.5, shear_modulus=0.025, lateral_friction=0.45, rolling_resistance=0.10),
}


def surface(name: str) -> Surface:
    """The named surface preset; raises :class:`ParameterError` naming the allowed presets."""
    try:
        return SURFACES[name]
    except KeyError:
        raise ParameterError(
            f"terrain.surface: unknown surface {name!r}; allowed: {', '.join(sorted(SURFACES))}"
        ) from None
