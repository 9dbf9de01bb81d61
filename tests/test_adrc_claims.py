"""Claims of issue 4 about Han's ADRC blocks (jaxtrack.controllers.adrc), against forms written here independently.

* fhan (Han 2009, the paper's eq. 14 without its misprints) equals Han's older "fst" synthesis function of the
  discrete tracking differentiator (Han & Wang, "The tracking differentiator", 1994; Han, "Nonlinear PID", 1995),
  transcribed below from those papers in plain Python:

      δ = r h,  δ0 = δ h,  y = x1 + h x2,  a0 = √(δ² + 8 r |y|)
      a = x2 + y/h                    if |y| ≤ δ0
          x2 + (a0 − δ)/2 · sign(y)   otherwise
      fst = −r a/δ  if |a| ≤ δ,  −r sign(a)  otherwise

  fhan's internal a is h times fst's and its thresholds d = r h² and d are δ0 and h δ, so the two agree everywhere
  (also on the switching boundaries, where both are continuous).
* The TD with r0 = 50 and h0 = h = 0.01 reaches a unit step in about 0.3 s (the minimum time of the acceleration
  bound is 2 √(1/r0) = 0.283 s) and stays there.
* fal(e, α, δ) is continuous at |e| = δ.

Float64 (conftest).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack.controllers import adrc


def fst(x1: float, x2: float, r: float, h: float) -> float:
    """Han's fst(x1, x2, r, h) of the discrete TD (module docstring), plain Python."""
    delta = r * h
    delta0 = delta * h
    y = x1 + h * x2
    a0 = math.sqrt(delta * delta + 8.0 * r * abs(y))
    a = x2 + y / h if abs(y) <= delta0 else x2 + 0.5 * (a0 - delta) * math.copysign(1.0, y)
    return -r * a / delta if abs(a) <= delta else -r * math.copysign(1.0, a)


@pytest.mark.parametrize("r, h", [(50.0, 0.01), (2.0, 0.1), (400.0, 0.002)])
def test_fhan_equals_hans_fst_form(r, h):
    rng = np.random.default_rng(0)
    # Random points on the scales of the switching zones and far outside them, plus points on the boundaries
    # |y| = r h² and |a| = r h² (fhan's thresholds) where the fsg form switches.
    d = r * h * h
    x1 = np.concatenate([rng.normal(0, 1, 400) * d, rng.normal(0, 1, 400) * 100 * d, rng.normal(0, 1, 200)])
    x2 = np.concatenate([rng.normal(0, 1, 400) * d / h, rng.normal(0, 1, 400) * 30 * d / h, rng.normal(0, 1, 200)])
    x2_edge = rng.normal(0, 1, 100) * d / h
    x1 = np.concatenate([x1, d - h * x2_edge, -d - h * x2_edge])  # |y| = d exactly
    x2 = np.concatenate([x2, x2_edge, x2_edge])
    fhan = np.asarray(jax.jit(adrc.fhan)(jnp.asarray(x1), jnp.asarray(x2), r, h))
    reference = np.array([fst(a, b, r, h) for a, b in zip(x1, x2)])
    np.testing.assert_allclose(fhan, reference, rtol=1e-10, atol=1e-10 * r)
    assert np.any(np.abs(reference) < r) and np.any(np.abs(reference) == r)  # both the linear and bang-bang zones


def test_td_recursion_with_fst_is_the_library_td():
    params = adrc.default_params(dtype=jnp.float64)
    state = jnp.zeros(2)
    x1, x2 = 0.0, 0.0
    for k in range(60):
        reference = 1.0 if k < 40 else -0.5
        state = adrc.td_step(params, state, reference)
        x1, x2 = x1 + 0.01 * x2, x2 + 0.01 * fst(x1 - reference, x2, 50.0, 0.01)  # both from the old values
        np.testing.assert_allclose(np.asarray(state), [x1, x2], rtol=1e-12, atol=1e-12)


def test_td_reaches_a_unit_step_in_about_03_s_and_stays_there():
    params = adrc.default_params(dtype=jnp.float64)  # r0 = 50, h0 = h = 0.01
    assert float(params.td_speed) == 50.0 and float(params.td_filter) == float(params.period) == 0.01

    def body(state, _):
        new = adrc.td_step(params, state, 1.0)
        return new, new

    _, trajectory = jax.lax.scan(body, jnp.zeros(2), None, length=1000)  # 10 s
    trajectory = np.asarray(trajectory)
    time = 0.01 * np.arange(1, 1001)
    off = np.abs(trajectory[:, 0] - 1.0) > 1e-9
    arrival = time[np.nonzero(off)[0].max() + 1]  # from here on v1 = 1 to 1e-9
    # Measured: 0.30 s (v1 = 0.99905 at 0.28 s, 1.00052 at 0.29 s, 1 to rounding from 0.30 s); minimum time 0.283 s.
    assert 2 * math.sqrt(1 / 50.0) <= arrival <= 0.32
    assert np.max(trajectory[:, 0]) - 1.0 < 50.0 * 0.01**2 / 4  # overshoot below the last sample's quantum
    settled = time >= arrival
    assert np.all(np.abs(trajectory[settled, 0] - 1.0) < 1e-9) and np.all(np.abs(trajectory[settled, 1]) < 1e-9)


@pytest.mark.parametrize("alpha", [0.25, 0.5, 0.67, 0.75, 1.5])
@pytest.mark.parametrize("delta", [0.02, 1.0, 3.0])
def test_fal_is_continuous_at_delta(alpha, delta):
    for edge in (delta, -delta):
        at = float(adrc.fal(jnp.asarray(edge), alpha, delta))
        assert at == pytest.approx(math.copysign(delta**alpha, edge), rel=1e-14)  # both branches give δ^α there
        slope = max(delta ** (alpha - 1.0), alpha * delta ** (alpha - 1.0))
        for step in (1e-3, 1e-6, 1e-9):
            eps = step * delta
            inside = float(adrc.fal(jnp.asarray(edge - math.copysign(eps, edge)), alpha, delta))
            outside = float(adrc.fal(jnp.asarray(edge + math.copysign(eps, edge)), alpha, delta))
            # |fal(δ ± ε) − fal(δ)| ≤ (that side's slope) ε (1 + O(ε)) plus rounding: the jump vanishes with ε.
            rounding = 1e-14 * max(1.0, abs(at))
            assert abs(inside - at) <= eps * delta ** (alpha - 1.0) * (1.0 + 1e-3) + rounding
            assert abs(outside - at) <= eps * alpha * delta ** (alpha - 1.0) * (1.0 + 1e-2) + rounding
            assert abs(outside - inside) <= 2.0 * eps * slope * (1.0 + 1e-2) + 2 * rounding
