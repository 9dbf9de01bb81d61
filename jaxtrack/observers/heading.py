"""Heading Kalman filter on gyro and accelerometer (paper 1, Section V-A: "the Kalman filter was applied to the
measured acceleration and angular velocity to estimate the turning angle").

The paper gives no model; this is the linear, time-varying filter we chose. State s = (φ, ω, b_g): heading [rad],
yaw rate [rad/s] and gyro bias [rad/s]. Process (sample T): φ⁺ = φ + T ω, ω⁺ = ω + w_ω, b_g⁺ = b_g + w_b, with white
w_ω ~ N(0, q_ω T), w_b ~ N(0, q_b T). Measurements:

* gyro:  z_g = ω + b_g + n_g,   n_g ~ N(0, r_g);
* lateral accelerometer: z_a = a_y ≈ v̂_x ω + n_a (the centripetal term of eq. 6/28 with small lateral slip
  acceleration), n_a ~ N(0, r_a), with v̂_x the estimated translational velocity, so H = [0, v̂_x, 0].

The accelerometer row makes the gyro bias observable whenever the vehicle moves; at rest the filter integrates the
gyro. The update is the Joseph form (numerically symmetric covariance), written out for 3 states (no LAPACK call).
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
    """mean: (3,) (φ [rad], ω [rad/s], b_g [rad/s]); covariance: (3, 3)."""

    mean: jax.Array
    covariance: jax.Array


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
    mean = jnp.stack([heading, jnp.zeros((), dtype), jnp.asarray(gyro_offset, dtype)])
    covariance = jnp.diag(jnp.stack([jnp.asarray(1e-8, dtype), jnp.asarray(1e-4, dtype), params.initial_bias_var.astype(dtype)]))
    return HeadingState(mean, covariance)


def _update(mean, covariance, row, measurement, noise):
    innovation = measurement - row @ mean
    ph = covariance @ row
    gain = ph / (row @ ph + noise)
    mean = mean + gain * innovation
    identity_minus = jnp.eye(3, dtype=mean.dtype) - jnp.outer(gain, row)
    covariance = identity_minus @ covariance @ identity_minus.T + noise * jnp.outer(gain, gain)
    return mean, covariance


def step(params: HeadingParams, state: HeadingState, gyro, lateral_accel, forward_speed) -> HeadingState:
    """Predict over one period, then update with the gyro and the lateral accelerometer.

    Args:
      gyro: () [rad/s] measured yaw rate; lateral_accel: () [m/s²] measured a_y; forward_speed: () [m/s] v̂_x.
    """
    dtype = state.mean.dtype
    period = params.period
    transition = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype).at[0, 1].set(period)
    process = jnp.diag(jnp.stack([jnp.zeros((), dtype), params.yaw_rate_walk * period, params.bias_walk * period]))
    mean = transition @ state.mean
    covariance = transition @ state.covariance @ transition.T + process
    mean, covariance = _update(mean, covariance, jnp.array([0.0, 1.0, 1.0], dtype), gyro, params.gyro_noise)
    accel_row = jnp.stack([jnp.zeros((), dtype), forward_speed, jnp.zeros((), dtype)])
    mean, covariance = _update(mean, covariance, accel_row, lateral_accel, params.accel_noise)
    return HeadingState(mean, 0.5 * (covariance + covariance.T))
