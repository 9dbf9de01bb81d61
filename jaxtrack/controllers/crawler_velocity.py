"""Crawler velocity PI control from the motor encoders: the simplest closed loop, for the first experiment.

Reference: a body speed and yaw-rate profile (v_ref(t), ω_ref(t)) turned into crawler speed references by the
inverse kinematics of eqs. (3)–(4) without slip, v_r,l^ref = v_ref ± (W/2) ω_ref. Speed ramps linearly from 0 to
``speed`` over ``ramp_time``; the yaw rate is ``yaw_rate`` for ``turn_start ≤ t < turn_end`` and 0 otherwise.

Measured crawler speed: backward difference of the quantised encoder angles over one control period,
v_i^enc = R (θ_i,k − θ_i,k−1) / T, smoothed by a first-order low-pass of cutoff g_v (``speed_filter_cutoff``),
discretised by backward Euler, v̄_k = (v̄_{k−1} + g_v T v_k^enc) / (1 + g_v T) (unbiased and stable at any g_v T).
One encoder count is R 2π/3072 / T ≈ 0.034 m/s at 3 ms, so the raw difference is too coarse to close a loop on.
The encoders cannot see slip: that is what the first experiment shows. PI law per crawler, τ_i = K_p e_i + K_i ∫e_i, with conditional-integration anti-windup: the
integrator holds while the output is saturated at ± ``torque_limit`` and the error would drive it further.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack.errors import ParameterError, check_ranges, fill_defaults


class CrawlerVelocityParams(NamedTuple):
    """Gains, limits and reference profile (SI units).

    Fields:
      kp: [N m s/m] proportional gain on the crawler speed error.
      ki: [N m/m] integral gain.
      torque_limit: [N m] controller output saturation.
      speed: [m/s] cruise body speed; ramp_time: [s] time to reach it.
      yaw_rate: [rad/s] commanded yaw rate during the turn; turn_start, turn_end: [s].
      tread: W [m] and sprocket_radius: R [m], the controller's nominal geometry.
      control_period: T [s], the differencing interval of the encoder speed.
      speed_filter_cutoff: g_v [rad/s], low-pass cutoff of the encoder speed.
    """

    kp: jax.Array
    ki: jax.Array
    torque_limit: jax.Array
    speed: jax.Array
    ramp_time: jax.Array
    yaw_rate: jax.Array
    turn_start: jax.Array
    turn_end: jax.Array
    tread: jax.Array
    sprocket_radius: jax.Array
    control_period: jax.Array
    speed_filter_cutoff: jax.Array


class CrawlerVelocityState(NamedTuple):
    """previous_angle: (2,) [rad] last encoder reading; integral: (2,) [m] integrated speed error;
    filtered_speed: (2,) [m/s] low-passed encoder speed."""

    previous_angle: jax.Array
    integral: jax.Array
    filtered_speed: jax.Array


class CrawlerVelocityInfo(NamedTuple):
    """Diagnostics: reference (2,) and measured (2,) crawler speeds [m/s], body speed/yaw-rate reference (2,)."""

    reference_speed: jax.Array
    measured_speed: jax.Array
    body_reference: jax.Array


PARAM_RANGES = {
    "kp": (0.0, 1e4),
    "ki": (0.0, 1e6),
    "torque_limit": (1e-6, 1e5),
    "speed": (-10.0, 10.0),
    "ramp_time": (0.0, 1e4),
    "yaw_rate": (-10.0, 10.0),
    "turn_start": (0.0, 1e5),
    "turn_end": (0.0, 1e5),
    "tread": (1e-3, 10.0),
    "sprocket_radius": (1e-4, 2.0),
    "control_period": (1e-6, 1.0),
    "speed_filter_cutoff": (1e-3, 1e6),
}


def validate_params(params: CrawlerVelocityParams, prefix: str = "controller") -> CrawlerVelocityParams:
    """Finiteness, :data:`PARAM_RANGES` and turn_start ≤ turn_end; one-line :class:`ParameterError`."""
    check_ranges(params, PARAM_RANGES, prefix)
    if np.any(np.asarray(params.turn_end) < np.asarray(params.turn_start)):
        raise ParameterError(f"{prefix}.turn_end: must be >= turn_start")
    return params


def body_reference(params: CrawlerVelocityParams, time):
    """(2,) [m/s, rad/s] the body speed and yaw-rate reference at ``time`` [s]."""
    ramp = jnp.clip(time / jnp.maximum(params.ramp_time, 1e-9), 0.0, 1.0)
    turning = (time >= params.turn_start) & (time < params.turn_end)
    return jnp.stack([params.speed * ramp, jnp.where(turning, params.yaw_rate, 0.0)])


def init(params: CrawlerVelocityParams, measurement) -> CrawlerVelocityState:
    """Start with the current encoder angles and an empty integrator."""
    angle = measurement.encoder_angle
    return CrawlerVelocityState(angle, jnp.zeros_like(angle), jnp.zeros_like(angle))


def step(params: CrawlerVelocityParams, state: CrawlerVelocityState, measurement, time):
    """One control period: returns (state, torque (2,) [N m], :class:`CrawlerVelocityInfo`)."""
    reference = body_reference(params, time)
    half_tread = 0.5 * params.tread
    crawler_reference = jnp.stack([reference[0] + half_tread * reference[1], reference[0] - half_tread * reference[1]])
    angle = measurement.encoder_angle
    raw_speed = params.sprocket_radius * (angle - state.previous_angle) / params.control_period
    filter_gain = params.speed_filter_cutoff * params.control_period
    measured = (state.filtered_speed + filter_gain * raw_speed) / (1.0 + filter_gain)
    error = crawler_reference - measured
    unsaturated = params.kp * error + params.ki * state.integral
    torque = jnp.clip(unsaturated, -params.torque_limit, params.torque_limit)
    winding_up = (jnp.abs(unsaturated) > params.torque_limit) & (jnp.sign(error) == jnp.sign(unsaturated))
    integral = state.integral + jnp.where(winding_up, 0.0, error * params.control_period)
    info = CrawlerVelocityInfo(crawler_reference, measured, reference)
    return CrawlerVelocityState(angle, integral, measured), torque, info


@dataclasses.dataclass(frozen=True)
class CrawlerVelocityController:
    """:func:`init` / :func:`step` as an engine component."""

    def init(self, params: CrawlerVelocityParams, measurement) -> CrawlerVelocityState:
        """:func:`init`."""
        return init(params, measurement)

    def step(self, params: CrawlerVelocityParams, state: CrawlerVelocityState, measurement, time):
        """:func:`step`."""
        return step(params, state, measurement, time)


def default_params(dtype=jnp.float32, **overrides) -> CrawlerVelocityParams:
    """Gains for the 5.3 kg vehicle: K_p = 2 N m s/m (force gain 40 N s/m per crawler, ≈ 70 ms time constant for
    half the vehicle mass), K_i = 20 N m/m, encoder speed filter 50 rad/s; 0.2 m/s after a 1 s ramp, a 0.5 rad/s turn from 4 s to 7 s."""
    values = dict(
        kp=2.0,
        ki=20.0,
        torque_limit=1.0,
        speed=0.2,
        ramp_time=1.0,
        yaw_rate=0.5,
        turn_start=4.0,
        turn_end=7.0,
        tread=0.24,
        sprocket_radius=0.05,
        control_period=0.003,
        speed_filter_cutoff=50.0,
    )
    values = fill_defaults(values, overrides, "controller")
    return CrawlerVelocityParams(**{k: jnp.asarray(v, dtype) for k, v in values.items()})
