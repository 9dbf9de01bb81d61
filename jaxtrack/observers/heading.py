"""Heading Kalman filter on gyro and accelerometer (paper 1, Section V-A: "the Kalman filter was applied to the
measured acceleration and angular velocity to estimate the turning angle").

The paper gives no model; this is the linear, time-varying filter we chose. State s = (φ, ω, b_g): heading [rad],
yaw rate [rad/s] and gyro bias [rad/s]. Process (sample T): φ⁺ = φ + T ω, ω⁺ = ω + w_ω, b_g⁺ = b_g + w_b, with white
w_ω ~ N(0, q_ω T), w_b ~ N(0, q_b T). Measurements:

* gyro:  z_g = ω + b_g + n_g,   n_g ~ N(0, r_g);
* lateral accelerometer: z_a = a_y ≈ v̂_x ω + n_a (the centripetal term of eq. 6/28 with small lateral slip
  acceleration), n_a ~ N(0, r_a), with v̂_x the estimated translational velocity, so H = [0, v̂_x, 0].

The accelerometer row makes the gyro bias observable whenever the vehicle moves; at rest the filter integrates the
gyro. The update is the Joseph form (numerically symmetric covariance), written out entry by entry for the 3 states
(below: no batched dots, no LAPACK call).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class HeadingParams(NamedTuple):
    """Noise model [SI]: yaw_rate_walk q_ω [rad²/s³], bias_walk q_b [rad²/s³], gyro_noise r_g = σ_g² [rad²/s²],
    accel_noise r_a = σ_a² [m²/s⁴], initial_bias_var [rad²/s²], period T [s]."""

    yaw_rate_walk: jax.Array
    bias_walk: jax.Array
    gyro_noise: jax.Array
    accel_noise: jax.Array
    initial_bias_var: jax.Array
    period: jax.Array


class HeadingState(NamedTuple):
    """Filter state, one scalar per field (under ``vmap`` each is a (B,) array; why: the note above :func:`step`):
    the mean heading φ [rad], yaw_rate ω [rad/s] and gyro_bias b_g [rad/s], and the upper triangle p_ij of their
    covariance P (3×3, symmetric, index order φ, ω, b_g): p00 [rad²], p01 and p02 [rad²/s], p11, p12 and p22
    [rad²/s²]. :attr:`mean` (…, 3) and :attr:`covariance` (…, 3, 3) stack them."""

    heading: jax.Array
    yaw_rate: jax.Array
    gyro_bias: jax.Array
    p00: jax.Array
    p01: jax.Array
    p02: jax.Array
    p11: jax.Array
    p12: jax.Array
    p22: jax.Array

    @property
    def mean(self) -> jax.Array:
        """(…, 3) (φ [rad], ω [rad/s], b_g [rad/s])."""
        return jnp.stack([self.heading, self.yaw_rate, self.gyro_bias], axis=-1)

    @property
    def covariance(self) -> jax.Array:
        """(…, 3, 3) covariance of the mean, symmetric."""
        return jnp.stack([jnp.stack(row, axis=-1) for row in self._covariance_entries()], axis=-2)

    def _covariance_entries(self):
        """The covariance as a 3×3 nested list of the stored entries (p_ji = p_ij)."""
        return [[self.p00, self.p01, self.p02], [self.p01, self.p11, self.p12], [self.p02, self.p12, self.p22]]


def default_params(period=0.003, gyro_noise_std=0.005, accel_noise_std=0.2, calibration_samples=500.0,
                   dtype=jnp.float32) -> HeadingParams:
    """Gyro noise matched to :func:`jaxtrack.sensors.default_params`; the accelerometer row's noise 0.2 m/s² is ten
    times the sensor's, because its model a_y = v̂_x ω is only as good as v̂_x (a slip-blind v̂_x during a pivot turn
    otherwise talks the filter out of the turn); yaw-rate walk 100 rad²/s³ (≈ the angular accelerations the
    controllers command), bias walk 1e-8 rad²/s³; initial bias variance σ_g²/N of the start-up calibration over
    ``calibration_samples`` gyro samples (:mod:`jaxtrack.sensors`)."""
    values = (100.0, 1e-8, gyro_noise_std**2, accel_noise_std**2, gyro_noise_std**2 / calibration_samples, period)
    return HeadingParams(*(jnp.asarray(v, dtype) for v in values))


def init(params: HeadingParams, heading, gyro_offset=0.0) -> HeadingState:
    """Known initial heading, yaw rate ≈ 0 (vehicle at rest: small variance), bias from the start-up calibration
    ``gyro_offset`` [rad/s] with variance ``params.initial_bias_var``."""
    heading = jnp.asarray(heading)
    dtype = heading.dtype
    zero = jnp.zeros((), dtype)
    return HeadingState(
        heading, zero, jnp.asarray(gyro_offset, dtype),
        jnp.asarray(1e-8, dtype), zero, zero, jnp.asarray(1e-4, dtype), zero, params.initial_bias_var.astype(dtype),
    )


# The filter is written on the entries of its mean and covariance as separate scalars, with the structural zeros
# and ones of the transition and measurement rows folded away in Python (a literal 0.0 or 1.0 below is a structure,
# not a value): under ``vmap`` every term is a (B,) array that XLA fuses into elementwise kernels. Measured on the
# circle loop (2026-12-18, batch 2048 on one device, per-thunk trace): as (3, 3) matrix products the filter became
# (B, 3, 3) batched dots, each its own library call, 8.5 % of the kernel time; the entries stacked back into (3,)
# and (3, 3) state arrays became one concatenate fusion that re-evaluated the shared gain and product terms for
# every entry (6 %); kept as separate state leaves (:class:`HeadingState`) the filter is 0.9 %, and the loop at
# batch 4096 on two devices ran 1.28-1.35 M against 1.15-1.19 M control steps per second. Same arithmetic as the
# matrix form up to the order of each dot's terms (float64 states within 2e-16 relative over 50 steps;
# ``tests/test_observers.py`` checks the filter against a textbook matrix one).


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # the stored entries p_ij of the symmetric covariance


def _is_literal(x, value):
    return type(x) is float and x == value


def _mul(a, b):
    if _is_literal(a, 0.0) or _is_literal(b, 0.0):
        return 0.0
    if _is_literal(a, 1.0):
        return b
    if _is_literal(b, 1.0):
        return a
    return a * b


def _add(a, b):
    if _is_literal(a, 0.0):
        return b
    if _is_literal(b, 0.0):
        return a
    return a + b


def _sub(a, b):
    return a if _is_literal(b, 0.0) else a - b


def _dot(row, column):
    total = 0.0
    for a, b in zip(row, column):
        total = _add(total, _mul(a, b))
    return total


def _matmul(left, right):
    """Product of two 3×3 nested lists (entries arrays or structural literals)."""
    return [[_dot(left[i], [right[k][j] for k in range(3)]) for j in range(3)] for i in range(3)]


def _transpose(matrix):
    return [[matrix[j][i] for j in range(3)] for i in range(3)]


def _update(mean, covariance, row, measurement, noise):
    """One scalar measurement z = h·s + n, n ~ N(0, r), in Joseph form P⁺ = (I − K h)P(I − K h)ᵀ + r K Kᵀ.

    mean: 3 scalars; covariance: 3×3 nested list; row h: 3 entries (arrays or structural 0.0/1.0)."""
    innovation = _sub(measurement, _dot(row, mean))
    ph = [_dot(covariance[i], row) for i in range(3)]
    gain = [p / (_dot(row, ph) + noise) for p in ph]
    mean = [_add(m, g * innovation) for m, g in zip(mean, gain)]
    identity_minus = [[_sub(1.0 if i == j else 0.0, _mul(gain[i], row[j])) for j in range(3)] for i in range(3)]
    covariance = _matmul(_matmul(identity_minus, covariance), _transpose(identity_minus))
    covariance = [[covariance[i][j] + noise * (gain[i] * gain[j]) for j in range(3)] for i in range(3)]
    return mean, covariance


def step(params: HeadingParams, state: HeadingState, gyro, lateral_accel, forward_speed) -> HeadingState:
    """Predict over one period, then update with the gyro and the lateral accelerometer.

    Args:
      gyro: () [rad/s] measured yaw rate; lateral_accel: () [m/s²] measured a_y; forward_speed: () [m/s] v̂_x.
    """
    period = params.period
    transition = [[1.0, period, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    process = [0.0, params.yaw_rate_walk * period, params.bias_walk * period]
    mean = [_dot(transition[i], [state.heading, state.yaw_rate, state.gyro_bias]) for i in range(3)]
    covariance = _matmul(_matmul(transition, state._covariance_entries()), _transpose(transition))
    covariance = [[_add(covariance[i][j], process[i] if i == j else 0.0) for j in range(3)] for i in range(3)]
    mean, covariance = _update(mean, covariance, (0.0, 1.0, 1.0), gyro, params.gyro_noise)
    mean, covariance = _update(mean, covariance, (0.0, forward_speed, 0.0), lateral_accel, params.accel_noise)
    upper = [0.5 * (covariance[i][j] + covariance[j][i]) if i != j else covariance[i][i] for i, j in _UPPER]
    return HeadingState(*mean, *upper)
