"""The benchmark's closed loop written in plain vectorised NumPy: the reference that ``jaxtrack bench`` compares with.

It is the loop of :mod:`jaxtrack.bench` — :class:`jaxtrack.plants.tracked.TrackedVehicle`,
:class:`jaxtrack.sensors.TrackedSensors` and :class:`jaxtrack.controllers.crawler_velocity.CrawlerVelocityController`
composed by :class:`jaxtrack.engine.ClosedLoop` — re-written operation for operation over a batch axis: every array
is (B,) or (B, 2) (right, left crawler) and every parameter is a scalar or (B,) (one value per rollout).

Same algorithm, step by step (see :mod:`jaxtrack.plants.tracked` for the equations):

* crawler speeds by backward Euler with frozen ground speeds, solved by the same bracketed, safeguarded Newton
  iteration with the same iteration limit (:data:`jaxtrack.plants.tracked.CRAWLER_SOLVER_ITERATIONS`), the same
  per-element stop (a Newton step of at most :data:`~jaxtrack.plants.tracked.NEWTON_TOLERANCE_ULPS` ulps, or a
  bracket within that or :data:`~jaxtrack.plants.tracked.NEWTON_BAND_ULPS` ulps of the residual's band,
  freezes the element) and the same loop exit (tested every :data:`~jaxtrack.plants.tracked.NEWTON_UNROLL` iterations),
  the same bracket narrowed at the same kinks, the same start and the same bisection rule; the slope ∂r/∂v that
  JAX gets from ``jax.jvp`` is written out analytically;
* body velocities by the same linearly implicit Euler step ν⁺ = ν + h (I − h ∂a/∂ν)⁻¹ a(ν) under the driving force
  the crawler solve balanced; the 3×3 Jacobian ∂a/∂(v_x, v_y, φ̇) that JAX gets from ``jax.jacfwd`` is derived by
  hand (:func:`body_acceleration_and_jacobian`, checked against ``jax.jacfwd`` in ``tests/test_bench.py``) and the
  system is solved by the same ``jaxtrack.small_linalg.solve3_substituted`` (plain arithmetic, run here on NumPy arrays);
* the same Gauss–Legendre quadrature of the skid-steering resistance, the same pose update at the mid-step heading;
* the same sensors (floor-quantised encoders; gyro, accelerometer and 60 fps camera with per-rollout biases) and the
  same low-passed PI crawler-speed controller with conditional-integration anti-windup, in the engine's order
  (sample at t_k, control, ``substeps`` plant sub-steps with the control held, outputs averaged).

Only the random numbers differ: NumPy's :class:`numpy.random.Generator` replaces JAX's keys (bitwise equality with
threefry is not the point); with every noise and bias standard deviation at zero the two loops compute the same
trajectory up to floating-point rounding (``tests/test_bench.py``).

The Newton slope is written with one-sided derivatives of |·|, max and clip, where JAX splits ties ½/½; the two can
differ only on the exact kinks, which changes the path of an iteration but not the root it converges to.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from jaxtrack.plants.tracked import (
    CRAWLER_SOLVER_ITERATIONS,
    LATERAL_QUADRATURE_NODES,
    NEWTON_BAND_ULPS,
    NEWTON_TOLERANCE_ULPS,
    NEWTON_UNROLL,
)
from jaxtrack.small_linalg import solve3_substituted
from jaxtrack.terrain import series_switch

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(LATERAL_QUADRATURE_NODES)
# f(a) = Σ_k c_k a^k, k = 1..8 (jaxtrack.terrain._shear_fraction_positive), and f'(a) = Σ_k k c_k a^(k−1), below
# jaxtrack.terrain.series_switch(dtype) (ln(2)/2 in float32, where the JAX loop takes the same series as a P(−a)
# from its exp's polynomial, the same function to float32 rounding; 0.1 in float64).
_SERIES = [1 / 2, -1 / 6, 1 / 24, -1 / 120, 1 / 720, -1 / 5040, 1 / 40320, -1 / 362880]
_SERIES_DERIVATIVE = [(k + 1) * c for k, c in enumerate(_SERIES)]


class PlantState(NamedTuple):
    """Batched tracked-vehicle state, one (B,) array per scalar: pose (x, y, φ), body velocity (v_x, v_y, φ̇);
    crawler speeds and sprocket angles (B, 2) (right, left)."""

    x: np.ndarray
    y: np.ndarray
    phi: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    wz: np.ndarray
    crawler_speed: np.ndarray
    sprocket_angle: np.ndarray

    @property
    def pose(self) -> np.ndarray:
        """(B, 3) [m, m, rad]."""
        return np.stack([self.x, self.y, self.phi], axis=-1)

    @property
    def body_velocity(self) -> np.ndarray:
        """(B, 3) [m/s, m/s, rad/s]."""
        return np.stack([self.vx, self.vy, self.wz], axis=-1)


class PlantOutput(NamedTuple):
    """Batched :class:`jaxtrack.plants.tracked.TrackedOutput`: specific_force, driving_force, motor_force,
    slip_ratio (B, 2) and lateral_force (B,)."""

    specific_force: np.ndarray
    driving_force: np.ndarray
    motor_force: np.ndarray
    slip_ratio: np.ndarray
    lateral_force: np.ndarray


class SensorState(NamedTuple):
    """Per-rollout biases and the held camera frame (see :class:`jaxtrack.sensors.SensorState`)."""

    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    camera_position: np.ndarray
    camera_frame: np.ndarray
    gyro_offset: np.ndarray


class Measurement(NamedTuple):
    """What the controller sees (see :class:`jaxtrack.sensors.Measurement`), batched."""

    encoder_angle: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    camera_position: np.ndarray
    camera_fresh: np.ndarray
    gyro_offset: np.ndarray


class ControllerState(NamedTuple):
    """previous_angle, integral, filtered_speed: (B, 2) (see the crawler-velocity controller)."""

    previous_angle: np.ndarray
    integral: np.ndarray
    filtered_speed: np.ndarray


class LoopState(NamedTuple):
    """State of the NumPy loop between ticks (the engine's :class:`jaxtrack.engine.LoopState` without keys)."""

    plant: PlantState
    sensors: SensorState
    controller: ControllerState
    plant_output: PlantOutput
    tick: int


def _pair(value):
    """A parameter () or (B,) made to broadcast against (B, 2) crawler-pair arrays."""
    value = np.asarray(value)
    return value[:, None] if value.ndim == 1 else value


class PlantConstants:
    """The tracked-vehicle parameters as NumPy arrays (each () or (B,)), with the per-rollout constants that every
    sub-step uses computed once. ``*_2`` attributes broadcast against (B, 2) crawler pairs."""

    def __init__(self, params, dtype):
        get = lambda name: np.asarray(getattr(params, name), dtype)  # noqa: E731
        self.dtype = np.dtype(dtype)
        self.mass = get("mass")
        self.half_tread = 0.5 * get("tread")
        self.sprocket_radius = get("sprocket_radius")
        self.yaw_inertia = get("yaw_inertia")
        self.contact_length = get("contact_length")
        self.torque_limit = get("torque_limit")
        self.stall_torque_2 = _pair(get("stall_torque"))
        self.no_load_speed_2 = _pair(get("no_load_speed"))
        self.sliding_velocity_scale = get("sliding_velocity_scale")
        self.slip_velocity_floor = get("slip_velocity_floor")
        normal = 0.5 * self.mass * get("gravity")  # N_r = N_l
        self.crawler_mass = get("motor_inertia") / self.sprocket_radius**2  # J_m / R²
        self.traction_scale_2 = _pair(normal * get("friction"))  # N μ
        self.slip_scale_2 = _pair(self.contact_length / get("shear_modulus"))  # L / K
        self.resistance_scale_2 = _pair(get("rolling_resistance") * normal)  # f_r N
        self.load_per_length = get("lateral_friction") * self.mass * get("gravity") / self.contact_length
        half_length = 0.5 * self.contact_length
        # Quadrature nodes ξ_k and weights, (8,) or (B, 8).
        self.nodes = _pair(half_length) * _GL_NODES.astype(dtype)
        self.weights = _pair(half_length) * _GL_WEIGHTS.astype(dtype)
        self.half_tread_2 = _pair(self.half_tread)
        self.torque_limit_2 = _pair(self.torque_limit)
        self.sprocket_radius_2 = _pair(self.sprocket_radius)
        self.floor_2 = _pair(self.slip_velocity_floor)
        self.scale_2 = _pair(self.sliding_velocity_scale)
        self.crawler_mass_2 = _pair(self.crawler_mass)
        self.bound_2 = self.traction_scale_2  # |F| ≤ N μ
        # N μ f(L/K): the traction where the slip is clipped at ±1 (the crawler bracket's kink nearer to 0)
        self.full_slip_traction_2 = self.traction_scale_2 * _shear_fraction(self.slip_scale_2, False)[0]
        self.signs = np.asarray([1.0, -1.0], dtype)


# --------------------------------------------------------------------------------------------------------------
# Plant


def ground_speed(c: PlantConstants, vx, wz):
    """(B, 2) crawler ground speeds v_x ± (W/2) φ̇."""
    return vx[:, None] + (c.half_tread_2 * c.signs) * wz[:, None]


def _shear_fraction(a_abs, derivative: bool):
    """f(|a|) and, if asked, f'(|a|) for |a| ≥ 0: Taylor series below the switch, closed form above, with
    e^(−a) − 1 as exp − 1 in float32 and expm1 in float64 (as jaxtrack.terrain)."""
    small = a_abs < series_switch(a_abs.dtype)
    a_series = np.where(small, a_abs, 0.0)
    series = np.zeros_like(a_series)
    for coefficient in reversed(_SERIES):
        series = (series + coefficient) * a_series
    a_closed = np.where(small, 1.0, a_abs)
    em1 = np.exp(-a_closed) - 1.0 if a_closed.dtype == np.float32 else np.expm1(-a_closed)
    closed = 1.0 + em1 / a_closed
    value = np.where(small, series, closed)
    if not derivative:
        return value, None
    series_slope = np.zeros_like(a_series)
    for coefficient in reversed(_SERIES_DERIVATIVE[1:]):
        series_slope = (series_slope + coefficient) * a_series
    series_slope += _SERIES_DERIVATIVE[0]
    closed_slope = -(em1 + closed) / a_closed  # d/da [1 + (e^(−a) − 1)/a]
    return value, np.where(small, series_slope, closed_slope)


def driving_forces(c: PlantConstants, speed, ground, derivative: bool = False):
    """F_dr = N μ f(λ L/K) (B, 2), the slip ratios λ (B, 2) and, if asked, ∂F/∂v (the crawler speed)."""
    speed_abs, ground_abs = np.abs(speed), np.abs(ground)
    denominator = np.maximum(np.maximum(speed_abs, ground_abs), c.floor_2)
    ratio = (speed - ground) / denominator
    slip = np.clip(ratio, -1.0, 1.0)
    a = slip * c.slip_scale_2
    value, slope = _shear_fraction(np.abs(a), derivative)
    force = c.traction_scale_2 * np.copysign(value, a)
    if not derivative:
        return force, slip, None
    # ∂λ/∂v inside the clip: (1 − λ ∂D/∂v)/D with ∂D/∂v = sign(v) where D = |v|.
    d_denominator = np.where(denominator == speed_abs, np.sign(speed), 0.0)
    d_slip = np.where(np.abs(ratio) < 1.0, (1.0 - ratio * d_denominator) / denominator, 0.0)
    return force, slip, c.traction_scale_2 * slope * c.slip_scale_2 * d_slip


def motor_force(c: PlantConstants, torque, speed, derivative: bool = False):
    """(B, 2) motor forces under the current limit and the back-EMF lines (``tracked.motor_force``) and, if asked,
    their derivative with respect to the crawler speed."""
    upper_line = c.stall_torque_2 * (1.0 - speed / c.no_load_speed_2)
    lower_line = -c.stall_torque_2 * (1.0 + speed / c.no_load_speed_2)
    upper = np.clip(upper_line, -c.torque_limit_2, c.torque_limit_2)
    lower = np.clip(lower_line, -c.torque_limit_2, c.torque_limit_2)
    bounded = np.minimum(np.maximum(torque, lower), upper)
    force = bounded / c.sprocket_radius_2
    if not derivative:
        return force, None
    slope_line = -c.stall_torque_2 / c.no_load_speed_2 / c.sprocket_radius_2
    inside_limit = lambda line: (line < c.torque_limit_2) & (line > -c.torque_limit_2)  # noqa: E731
    on_line = ((bounded == upper_line) & inside_limit(upper_line)) | ((bounded == lower_line) & inside_limit(lower_line))
    return force, np.where(on_line, slope_line, 0.0)


def solve_crawler_speed(c: PlantConstants, crawler_speed, ground, torque, dt):
    """Backward-Euler crawler speeds (B, 2): the bracketed, safeguarded Newton iteration of
    ``jaxtrack.plants.tracked._solve_crawler_speed``: the same bracket, narrowed by the residual's sign at the same
    kinks, the same start (the previous speed, else the end of monotone convergence), the same iteration limit, early
    exit and bisection rule."""
    mass = c.crawler_mass_2

    def residual(speed, derivative=False):
        force, _, d_force = driving_forces(c, speed, ground, derivative)
        applied, d_applied = motor_force(c, torque, speed, derivative)
        value = mass * (speed - crawler_speed) / dt - applied + force
        return value, (mass / dt + d_force - d_applied if derivative else None)

    force_bound = c.torque_limit_2 / c.sprocket_radius_2
    reach_of_forces = dt * (force_bound + c.bound_2) / mass
    low, high = crawler_speed - reach_of_forces, crawler_speed + reach_of_forces
    reach = np.maximum(np.abs(ground), c.floor_2)
    ahead = ground >= 0
    # At the kink nearer to 0 the slip ratio is ∓1 (tracked._crawler_problem): the traction there is ∓N μ f(L/K).
    near_kink = np.where(ahead, ground - reach, ground + reach)
    near_value = (mass * (near_kink - crawler_speed) / dt - motor_force(c, torque, near_kink)[0]
                  + np.where(ahead, -c.full_slip_traction_2, c.full_slip_traction_2))
    far_kink = np.where(ahead, ground + reach, ground - reach)
    for kink, value in ((near_kink, near_value), (far_kink, residual(far_kink)[0])):
        low = np.where((value <= 0) & (kink > low), kink, low)
        high = np.where((value >= 0) & (kink < high), kink, high)
    # At v_g the slip and so the traction are zero (tracked._crawler_problem): the residual without it.
    value = mass * (ground - crawler_speed) / dt - motor_force(c, torque, ground)[0]
    low = np.where((value <= 0) & (ground > low), ground, low)
    high = np.where((value >= 0) & (ground < high), ground, high)
    # The previous speed where the bracket holds it, else the end of monotone convergence (value = r(v_g): the
    # root is on the concave side when <= 0).
    speed = np.where((crawler_speed > low) & (crawler_speed < high), crawler_speed, np.where(value <= 0, low, high))
    band = 2.0 * (np.abs(crawler_speed) + reach_of_forces)  # M h / J_c (tracked._crawler_problem)
    tolerance_factor = NEWTON_TOLERANCE_ULPS * np.finfo(speed.dtype).eps
    resolution = NEWTON_BAND_ULPS * np.finfo(speed.dtype).eps * band
    done = np.zeros(speed.shape, bool)
    for iteration in range(CRAWLER_SOLVER_ITERATIONS):
        # tracked._newton's exit: checked once per trip of NEWTON_UNROLL iterations, when every element has stopped.
        if iteration % NEWTON_UNROLL == 0 and done.all():
            break
        value, slope = residual(speed, derivative=True)
        step = value / slope
        new_low = np.where(step <= 0, speed, low)
        new_high = np.where(step >= 0, speed, high)
        candidate = speed - step
        inside = (candidate >= new_low) & (candidate <= new_high) & (np.abs(step) < new_high - new_low)
        new_speed = np.where(inside, candidate, 0.5 * (new_low + new_high))
        tolerance = tolerance_factor * np.maximum(np.abs(new_speed), c.floor_2)
        width = new_high - new_low
        # tracked.newton_iteration: the band test stops a Newton point only
        converged = (inside & ((np.abs(step) <= tolerance) | (width <= resolution))) | (width <= tolerance)
        # An element that has stopped keeps its speed (tracked._newton's per-element freeze; its bracket is not read
        # again for its result).
        speed = np.where(done, speed, new_speed)
        low, high = new_low, new_high
        done = done | converged
    return speed


def skid_resistance(c: PlantConstants, vy, wz, jacobian: bool = False):
    """Lateral force F_y and moment M_z (B,) by Gauss–Legendre quadrature and, if asked, their derivatives
    (∂F_y/∂v_y, ∂F_y/∂φ̇ = ∂M_z/∂v_y, ∂M_z/∂φ̇)."""
    scale = c.sliding_velocity_scale
    scale_col = _pair(scale)
    sliding = np.tanh((vy[:, None] + wz[:, None] * c.nodes) / scale_col)  # (B, 8)
    weights, moments = c.weights, c.weights * c.nodes
    load = -c.load_per_length
    lateral = load * np.sum(weights * sliding, axis=-1)
    moment = load * np.sum(moments * sliding, axis=-1)
    if not jacobian:
        return lateral, moment, None
    d_sliding = (1.0 - sliding) * (1.0 + sliding) / scale_col  # 1 − tanh², exact where tanh → ±1
    d_lateral_vy = load * np.sum(weights * d_sliding, axis=-1)
    d_lateral_wz = load * np.sum(moments * d_sliding, axis=-1)
    d_moment_wz = load * np.sum(moments * c.nodes * d_sliding, axis=-1)
    return lateral, moment, (d_lateral_vy, d_lateral_wz, d_moment_wz)


def body_acceleration_and_jacobian(c: PlantConstants, vx, vy, wz, driving_force):
    """(v̇_x, v̇_y, φ̈), each (B,), of eqs. (5)–(7) under the given driving forces (B, 2), and the 3×3 Jacobian
    with respect to (v_x, v_y, φ̇) as a nested tuple ``jac[i][j]`` of (B,) arrays (what ``jax.jacfwd`` of
    ``jaxtrack.plants.tracked._body_acceleration_under_force`` gives), and (F_y, ∂F_y/∂v_y, ∂F_y/∂φ̇)."""
    ground = ground_speed(c, vx, wz)
    tanh_ground = np.tanh(ground / c.scale_2)
    net = driving_force - c.resistance_scale_2 * tanh_ground
    lateral, moment, (d_lat_vy, d_lat_wz, d_mom_wz) = skid_resistance(c, vy, wz, jacobian=True)
    mass, inertia, half = c.mass, c.yaw_inertia, c.half_tread
    net_r, net_l = net[:, 0], net[:, 1]
    accel = (
        (net_r + net_l) / mass + vy * wz,
        lateral / mass - vx * wz,
        (half * (net_r - net_l) + moment) / inertia,
    )
    # ∂net_i/∂g_i = −f_r N (1 − tanh²)/v_s; ∂g/∂v_x = (1, 1), ∂g/∂φ̇ = (W/2, −W/2).
    d_net = -c.resistance_scale_2 * ((1.0 - tanh_ground) * (1.0 + tanh_ground)) / c.scale_2
    d_r, d_l = d_net[:, 0], d_net[:, 1]
    d_sum, d_diff = d_r + d_l, d_r - d_l
    jac = (
        ((d_sum) / mass, wz, half * d_diff / mass + vy),
        (-wz, d_lat_vy / mass, d_lat_wz / mass - vx),
        (half * d_diff / inertia, d_lat_wz / inertia, (half * half * d_sum + d_mom_wz) / inertia),
    )
    return accel, jac, (lateral, d_lat_vy, d_lat_wz)


def plant_step(c: PlantConstants, state: PlantState, torque, dt) -> tuple[PlantState, PlantOutput]:
    """One plant sub-step of ``dt`` [s] under torques (B, 2) [N m] (``jaxtrack.plants.tracked.step``)."""
    ground = ground_speed(c, state.vx, state.wz)
    speed = solve_crawler_speed(c, state.crawler_speed, ground, torque, dt)
    applied, _ = motor_force(c, torque, speed)
    force, slip, _ = driving_forces(c, speed, ground)
    vx, vy, wz = state.vx, state.vy, state.wz
    accel, jac, (lateral0, d_lat_vy, d_lat_wz) = body_acceleration_and_jacobian(c, vx, vy, wz, force)
    h = -dt
    system = tuple(tuple((1.0 if i == j else 0.0) + h * jac[i][j] for j in range(3)) for i in range(3))
    # small_linalg.solve3_substituted is operator arithmetic only, so on (B,) NumPy arrays it runs in NumPy.
    dx, dy, dw = solve3_substituted(system, accel)
    new_vx, new_vy, new_wz = vx + dt * dx, vy + dt * dy, wz + dt * dw
    mid_heading = state.phi + 0.5 * dt * new_wz
    cos_h, sin_h = np.cos(mid_heading), np.sin(mid_heading)
    x = state.x + dt * (new_vx * cos_h - new_vy * sin_h)
    y = state.y + dt * (new_vx * sin_h + new_vy * cos_h)
    phi = state.phi + dt * new_wz
    angle = state.sprocket_angle + dt * speed / c.sprocket_radius_2
    specific_force = np.stack(
        [(new_vx - vx) / dt - new_vy * new_wz, (new_vy - vy) / dt + new_vx * new_wz], axis=-1
    )
    # The lateral force the linearly implicit update applied (tracked.TrackedOutput.lateral_force).
    lateral = lateral0 + d_lat_vy * (new_vy - vy) + d_lat_wz * (new_wz - wz)
    new_state = PlantState(x, y, phi, new_vx, new_vy, new_wz, speed, angle)
    return new_state, PlantOutput(specific_force, force, applied, slip, lateral)


def zero_output(c: PlantConstants, state: PlantState) -> PlantOutput:
    """Output before the first step (``jaxtrack.plants.tracked.zero_output``)."""
    zeros2 = np.zeros_like(state.crawler_speed)
    ground = ground_speed(c, state.vx, state.wz)
    denominator = np.maximum(np.maximum(np.abs(state.crawler_speed), np.abs(ground)), c.floor_2)
    slip = np.clip((state.crawler_speed - ground) / denominator, -1.0, 1.0)
    return PlantOutput(zeros2, zeros2, zeros2.copy(), slip, np.zeros_like(state.x))


def plant_state_from_tracked(state, batch: int, dtype) -> PlantState:
    """A :class:`PlantState` from a (possibly unbatched) :class:`jaxtrack.plants.tracked.TrackedState`."""
    pose = np.broadcast_to(np.asarray(state.pose, dtype), (batch, 3))
    velocity = np.broadcast_to(np.asarray(state.body_velocity, dtype), (batch, 3))
    speed = np.array(np.broadcast_to(np.asarray(state.crawler_speed, dtype), (batch, 2)))
    angle = np.array(np.broadcast_to(np.asarray(state.sprocket_angle, dtype), (batch, 2)))
    return PlantState(*(np.array(pose[:, i]) for i in range(3)), *(np.array(velocity[:, i]) for i in range(3)), speed, angle)


# --------------------------------------------------------------------------------------------------------------
# Sensors and controller


def _param(params, name, dtype):
    return np.asarray(getattr(params, name), dtype)


def sensors_init(p, state: PlantState, rng: np.random.Generator, dtype) -> SensorState:
    """Per-rollout biases and the first camera frame (``jaxtrack.sensors.init``; NumPy random numbers)."""
    batch = state.x.shape[0]
    gyro_bias = _param(p, "gyro_bias_std", dtype) * rng.standard_normal(batch, dtype)
    accel_bias = _pair(_param(p, "accel_bias_std", dtype)) * rng.standard_normal((batch, 2), dtype)
    camera = np.stack([state.x, state.y], axis=-1) + _pair(_param(p, "camera_noise_std", dtype)) * rng.standard_normal(
        (batch, 2), dtype
    )
    calibration_std = _param(p, "gyro_noise_std", dtype) / np.sqrt(_param(p, "gyro_calibration_samples", dtype))
    gyro_offset = gyro_bias + calibration_std * rng.standard_normal(batch, dtype)
    return SensorState(gyro_bias, accel_bias, camera, np.zeros(batch, np.int32), gyro_offset)


def encoder(p, angle, dtype):
    """Floor-quantised encoder angles [rad] (``jaxtrack.sensors.quantise_angle``)."""
    resolution = 2.0 * np.pi / _pair(_param(p, "counts_per_rev", dtype))
    return np.floor(angle / resolution) * resolution


def sensors_step(p, s: SensorState, state: PlantState, output: PlantOutput, time, rng, dtype):
    """Sample every sensor at ``time`` (``jaxtrack.sensors.step``); returns (state, :class:`Measurement`)."""
    batch = state.x.shape[0]
    noise = rng.standard_normal((batch, 5), dtype)  # gyro, accel x/y, camera x/y: one draw, as the JAX step
    encoder_angle = encoder(p, state.sprocket_angle, dtype)
    gyro = state.wz + s.gyro_bias + _param(p, "gyro_noise_std", dtype) * noise[:, 0]
    accel = output.specific_force + s.accel_bias + _pair(_param(p, "accel_noise_std", dtype)) * noise[:, 1:3]
    frame = np.floor(time * _param(p, "camera_rate", dtype) + 1e-6).astype(np.int32)
    fresh = frame > s.camera_frame
    new_position = np.stack([state.x, state.y], axis=-1) + _pair(_param(p, "camera_noise_std", dtype)) * noise[:, 3:5]
    camera = np.where(fresh[:, None], new_position, s.camera_position)
    new_state = s._replace(camera_position=camera, camera_frame=np.maximum(frame, s.camera_frame))
    return new_state, Measurement(encoder_angle, gyro, accel, camera, fresh.astype(dtype), s.gyro_offset)


class ControllerConstants:
    """Crawler-velocity controller parameters as NumPy arrays (each () or (B,)), pair-shaped where needed."""

    def __init__(self, params, dtype):
        get = lambda name: np.asarray(getattr(params, name), dtype)  # noqa: E731
        self.kp = _pair(get("kp"))
        self.ki = _pair(get("ki"))
        self.torque_limit = _pair(get("torque_limit"))
        self.speed = get("speed")
        self.ramp_time = get("ramp_time")
        self.yaw_rate = get("yaw_rate")
        self.turn_start = get("turn_start")
        self.turn_end = get("turn_end")
        self.half_tread = 0.5 * get("tread")
        self.sprocket_radius = _pair(get("sprocket_radius"))
        self.control_period = _pair(get("control_period"))
        self.filter_gain = _pair(get("speed_filter_cutoff") * get("control_period"))


def controller_step(c: ControllerConstants, state: ControllerState, measurement: Measurement, time):
    """One control period (``jaxtrack.controllers.crawler_velocity.step``): returns (state, torque (B, 2))."""
    ramp = np.clip(time / np.maximum(c.ramp_time, 1e-9), 0.0, 1.0)
    turning = (time >= c.turn_start) & (time < c.turn_end)
    speed_reference = c.speed * ramp
    yaw_reference = np.where(turning, c.yaw_rate, 0.0)
    half = c.half_tread
    reference = np.stack(
        np.broadcast_arrays(speed_reference + half * yaw_reference, speed_reference - half * yaw_reference), axis=-1
    )
    angle = measurement.encoder_angle
    raw_speed = c.sprocket_radius * (angle - state.previous_angle) / c.control_period
    measured = (state.filtered_speed + c.filter_gain * raw_speed) / (1.0 + c.filter_gain)
    error = reference - measured
    unsaturated = c.kp * error + c.ki * state.integral
    torque = np.clip(unsaturated, -c.torque_limit, c.torque_limit)
    winding_up = (np.abs(unsaturated) > c.torque_limit) & (np.sign(error) == np.sign(unsaturated))
    integral = state.integral + np.where(winding_up, 0.0, error * c.control_period)
    return ControllerState(angle, integral, measured), torque


# --------------------------------------------------------------------------------------------------------------
# The loop


def rollout(
    params: Any,
    initial_state,
    batch: int,
    num_steps: int,
    *,
    control_period: float,
    substeps: int,
    seed: int = 0,
    dtype=np.float32,
    record: bool = False,
):
    """Run ``batch`` closed loops for ``num_steps`` control periods in vectorised NumPy.

    Args:
      params: a :class:`jaxtrack.engine.LoopParams` (JAX or NumPy leaves; each leaf () or (batch,)).
      initial_state: :class:`jaxtrack.plants.tracked.TrackedState`, unbatched or (batch, ...).
      control_period, substeps: as :class:`jaxtrack.engine.ClosedLoop`.
      seed: seed of the NumPy generator that draws the sensor noise and biases.
      record: also return the plant pose (num_steps + 1, batch, 3) at every tick (for tests; off when timing).

    Returns:
      (final :class:`LoopState`, poses or None).
    """
    dtype = np.dtype(dtype)
    rng = np.random.default_rng(seed)
    plant_c = PlantConstants(params.plant, dtype)
    controller_c = ControllerConstants(params.controller, dtype)
    sensor_p = params.sensors
    plant = plant_state_from_tracked(initial_state, batch, dtype)
    sensor_state = sensors_init(sensor_p, plant, rng, dtype)
    output = zero_output(plant_c, plant)
    # The engine initialises the controller from the tick-0 measurement; it reads only the encoders.
    angle0 = encoder(sensor_p, plant.sprocket_angle, dtype)
    controller = ControllerState(angle0, np.zeros_like(angle0), np.zeros_like(angle0))
    period = dtype.type(control_period)
    dt = dtype.type(control_period / substeps)
    poses = [plant.pose] if record else None
    for tick in range(num_steps):
        time = dtype.type(tick) * period
        sensor_state, measurement = sensors_step(sensor_p, sensor_state, plant, output, time, rng, dtype)
        controller, torque = controller_step(controller_c, controller, measurement, time)
        total = None
        for _ in range(substeps):
            plant, out = plant_step(plant_c, plant, torque, dt)
            total = out if total is None else PlantOutput(*(a + b for a, b in zip(total, out)))
        output = PlantOutput(*(value / substeps for value in total))
        if record:
            poses.append(plant.pose)
    final = LoopState(plant, sensor_state, controller, output, num_steps)
    return final, (np.stack(poses) if record else None)
