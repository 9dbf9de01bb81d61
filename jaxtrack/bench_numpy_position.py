"""The full position-control closed loop of the circle experiment in plain vectorised NumPy: the reference that
``jaxtrack bench --loop circle`` compares with.

It is the loop that :func:`jaxtrack.experiment.build_variant` builds for ``experiments/circle.toml`` — the tracked
vehicle and its sensors (the NumPy versions of :mod:`jaxtrack.bench_numpy`) closed by
:class:`jaxtrack.controllers.position.PositionController` (Tustin observers) — re-written operation for operation
over a batch axis, in the engine's order (sample at t_k, control, ``substeps`` plant sub-steps with the torque held,
outputs averaged). Per tick, as ``jaxtrack.controllers.position`` numbers its steps: (1) motor velocities from the
encoder difference, low-passed; (2) motor DOBs on the previous torque; (3) the TVNN (5 → 15 tanh → 1) and its
complementary fusion with the accelerometer; (4) the heading Kalman filter (predict, gyro update, lateral
accelerometer update, Joseph form, on the covariance's entries as (B,) arrays); (5) crawler velocities and DFOBs; (6) dead
reckoning; (7) the WOB and its decomposition; (8) the PD on the commanded circle; (9) VTVC; (10) the acceleration
reference; (11) the proposed (ITC) or matrix-D distribution and the traction budget; (12) the PI force control
with conditional integration and the torque saturation.

Every controller parameter is shared by the batch (a scalar); the plant parameters may be () or (B,) as in
:mod:`jaxtrack.bench_numpy`. Only the random numbers differ from the JAX loop (NumPy's generator instead of JAX's
keys); with every sensor noise and bias at zero the two compute the same trajectory up to rounding
(``tests/test_bench.py``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from jaxtrack import bench_numpy as bn


class PositionState(NamedTuple):
    """Controller memory (see :class:`jaxtrack.controllers.position.PositionState`), batched: (B, 2) pairs, (B, 3)
    WOB and acceleration reference, heading mean (B, 3) and covariance (B, 3, 3)."""

    previous_angle: np.ndarray
    motor_velocity: np.ndarray
    dob_output: np.ndarray
    dob_input: np.ndarray
    dfob_output: np.ndarray
    dfob_input: np.ndarray
    wob_output: np.ndarray
    wob_input: np.ndarray
    heading_mean: np.ndarray
    heading_covariance: np.ndarray
    position_response: np.ndarray
    velocity_estimate: np.ndarray
    accel_bias_estimate: np.ndarray
    previous_torque: np.ndarray
    previous_accel_ref: np.ndarray
    force_integral: np.ndarray


class LoopState(NamedTuple):
    """State of the NumPy loop between ticks."""

    plant: bn.PlantState
    sensors: bn.SensorState
    controller: PositionState
    plant_output: bn.PlantOutput
    tick: int


class Constants:
    """The position controller's parameters as NumPy scalars / small arrays of ``dtype``."""

    def __init__(self, params, dtype):
        get = lambda value: np.asarray(value, dtype)  # noqa: E731
        for name in params._fields:
            if name not in ("heading", "network", "trajectory"):
                setattr(self, name, get(getattr(params, name)))
        self.heading = type(params.heading)(*(get(v) for v in params.heading))
        self.trajectory = type(params.trajectory)(*(get(v) for v in params.trajectory))
        net = params.network
        layers = net.network["params"]
        self.hidden_kernel = get(layers["hidden"]["kernel"])  # (5, 15)
        self.hidden_bias = get(layers["hidden"]["bias"])
        self.output_kernel = get(layers["output"]["kernel"])[:, 0]  # (15,)
        self.output_bias = get(layers["output"]["bias"])[0]
        self.input_mean, self.input_scale = get(net.input_mean), get(net.input_scale)
        self.output_mean, self.output_scale = get(net.output_mean), get(net.output_scale)
        scaled = self.hidden_kernel / self.input_scale[:, None]
        offset = self.hidden_bias - (self.input_mean / self.input_scale) @ self.hidden_kernel
        mirrored = scaled[[1, 0, 2, 4, 3]]
        self.symmetric_kernel = np.concatenate([scaled, mirrored, -scaled, -mirrored], axis=1)  # (5, 60)
        self.symmetric_bias = np.tile(offset, 4)
        output = 0.25 * self.output_scale * self.output_kernel
        self.symmetric_output = np.concatenate([output, output, -output, -output])
        self.dtype = np.dtype(dtype)


def _tustin(previous_output, previous_input, signal, cutoff, period):
    """Tustin Q(s) = g/(s + g) (``first_order.lowpass_step`` "tustin")."""
    alpha = 0.5 * (cutoff * period)
    return ((1.0 - alpha) * previous_output + alpha * (signal + previous_input)) / (1.0 + alpha)


def _disturbance(previous_output, previous_input, force, velocity, nominal_mass, cutoff, period):
    """Pseudo-differentiation DOB (``first_order.disturbance_step``): (new output, new input, estimate)."""
    feedback = cutoff * nominal_mass * velocity
    signal = force + feedback
    output = _tustin(previous_output, previous_input, signal, cutoff, period)
    return output, signal, output - feedback


def command(p, time):
    """(position (3,), velocity (3,)) of the trajectory at scalar ``time`` (``trajectories.command``)."""
    s, c = np.sin(p.omega * time), np.cos(p.omega * time)
    x = p.c0 + p.c1 * time + p.c2 * time**2 + p.a * s
    y = p.d0 + p.d1 * time + p.d2 * time**2 - p.b * c
    dx = p.c1 + 2 * p.c2 * time + p.a * p.omega * c
    dy = p.d1 + 2 * p.d2 * time + p.b * p.omega * s
    ddx = 2 * p.c2 - p.a * p.omega**2 * s
    ddy = 2 * p.d2 + p.b * p.omega**2 * c
    use_path = p.heading_from_path > 0.5
    path_rate = (dx * ddy - dy * ddx) / np.maximum(dx**2 + dy**2, 1e-12)
    heading = np.arctan2(dy, dx) if use_path else p.e0 + p.e1 * time
    heading_rate = path_rate if use_path else p.e1
    return np.stack([x, y, heading]), np.stack([dx, dy, heading_rate])


def _joseph(mean, covariance, row, measurement, noise):
    """One scalar-measurement update in Joseph form (``heading._update``), on the entries: mean, a list of 3 (B,)
    arrays; covariance, a 3×3 nested list of (B,) arrays; row h, 3 entries ((B,) arrays or floats)."""
    innovation = measurement - sum(h * m for h, m in zip(row, mean))
    ph = [sum(covariance[i][k] * row[k] for k in range(3)) for i in range(3)]
    gain = [x / (sum(h * y for h, y in zip(row, ph)) + noise) for x in ph]
    mean = [m + k * innovation for m, k in zip(mean, gain)]
    joseph = [[(1.0 if i == j else 0.0) - gain[i] * row[j] for j in range(3)] for i in range(3)]
    left = [[sum(joseph[i][k] * covariance[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    covariance = [
        [sum(left[i][k] * joseph[j][k] for k in range(3)) + noise * (gain[i] * gain[j]) for j in range(3)]
        for i in range(3)
    ]
    return mean, covariance


def heading_step(h, mean, covariance, gyro, lateral_accel, forward_speed):
    """Predict and update the heading filter (``observers.heading.step``), entry by entry on (B,) arrays (the JAX
    filter's form; as (B, 3, 3) ``matmul``/``einsum`` products it took 2.5 ms per call at batch 4096 in float32,
    written so 0.68 ms)."""
    period = h.period
    # Predict: F = [[1, T, 0], [0, 1, 0], [0, 0, 1]], Q = diag(0, q_ω T, q_b T).
    m = [mean[:, 0] + period * mean[:, 1], mean[:, 1], mean[:, 2]]
    c = [[covariance[:, i, j] for j in range(3)] for i in range(3)]
    fc = [[c[0][j] + period * c[1][j] for j in range(3)], c[1], c[2]]  # F P
    p = [[fc[i][0] + period * fc[i][1], fc[i][1], fc[i][2]] for i in range(3)]  # (F P) Fᵀ
    p[1][1] = p[1][1] + h.yaw_rate_walk * period
    p[2][2] = p[2][2] + h.bias_walk * period
    m, p = _joseph(m, p, [0.0, 1.0, 1.0], gyro, h.gyro_noise)
    m, p = _joseph(m, p, [0.0, forward_speed, 0.0], lateral_accel, h.accel_noise)
    symmetric = [[0.5 * (p[i][j] + p[j][i]) for j in range(3)] for i in range(3)]
    return np.stack(m, axis=-1), np.stack([np.stack(row, axis=-1) for row in symmetric], axis=-2)


def tvnn(c: Constants, features):
    """v_x^NN (B,) from features (B, 5) (``observers.tvnn.apply``)."""
    standardised = (features - c.input_mean) / c.input_scale
    hidden = np.tanh(standardised @ c.hidden_kernel + c.hidden_bias)
    return c.output_mean + c.output_scale * (hidden @ c.output_kernel + c.output_bias)


def tvnn_symmetric(c: Constants, features):
    """v_x^NN (B,) averaged over the mirror and reversal, as one 5 → 60 → 1 network on raw features
    (``observers.tvnn.apply_symmetric`` and ``symmetric_layers``)."""
    return np.tanh(features @ c.symmetric_kernel + c.symmetric_bias) @ c.symmetric_output


def controller_init(c: Constants, measurement: bn.Measurement, initial_pose) -> PositionState:
    """``PositionController.init`` from the tick-0 measurement."""
    batch = measurement.gyro.shape[0]
    dtype = c.dtype
    zeros2 = np.zeros((batch, 2), dtype)
    pose = np.asarray(initial_pose, dtype)
    mean = np.stack([np.full(batch, pose[2], dtype), np.zeros(batch, dtype), measurement.gyro_offset], axis=-1)
    covariance = np.zeros((batch, 3, 3), dtype)
    covariance[:, 0, 0], covariance[:, 1, 1], covariance[:, 2, 2] = dtype.type(1e-8), dtype.type(1e-4), c.heading.initial_bias_var
    return PositionState(
        measurement.encoder_angle, zeros2, zeros2, zeros2.copy(), zeros2.copy(), zeros2.copy(),
        np.zeros((batch, 3), dtype), np.zeros((batch, 3), dtype), mean, covariance,
        np.broadcast_to(pose[:2], (batch, 2)).copy(), np.zeros(batch, dtype), np.zeros(batch, dtype),
        zeros2.copy(), np.zeros((batch, 3), dtype), zeros2.copy(),
    )


def controller_step(c: Constants, s: PositionState, m: bn.Measurement, time, use_matrix_d: bool):
    """One tick of ``PositionController.step`` (Tustin observers): returns (state, torque (B, 2))."""
    period = c.period
    filter_gain = c.velocity_filter_cutoff * period
    motor_velocity = (s.motor_velocity + filter_gain * ((m.encoder_angle - s.previous_angle) / period)) / (1.0 + filter_gain)
    dob_output, dob_input, dob = _disturbance(
        s.dob_output, s.dob_input, s.previous_torque, motor_velocity, c.motor_inertia, c.dob_cutoff, period
    )
    accel_x = m.accel[:, 0]
    network = tvnn_symmetric if c.tvnn_symmetry == "mirror_odd" else tvnn
    network_velocity = network(c, np.concatenate([motor_velocity, accel_x[:, None], dob], axis=-1))
    naive_velocity = 0.5 * c.sprocket_radius * (motor_velocity[:, 0] + motor_velocity[:, 1])
    source = naive_velocity if c.velocity_source > 0.5 else network_velocity
    predicted = s.velocity_estimate + period * (accel_x - s.accel_bias_estimate)
    innovation = source - predicted
    velocity = predicted + period * 2.0 * c.velocity_fusion_cutoff * innovation
    accel_bias = s.accel_bias_estimate - period * c.velocity_fusion_cutoff**2 * innovation
    mean, covariance = heading_step(c.heading, s.heading_mean, s.heading_covariance, m.gyro, m.accel[:, 1], velocity)
    phi, yaw_rate = mean[:, 0], mean[:, 1]
    cos_phi, sin_phi = np.cos(phi), np.sin(phi)
    half_tread = 0.5 * c.tread
    crawler_velocity = np.stack([velocity + half_tread * yaw_rate, velocity - half_tread * yaw_rate], axis=-1)
    dfob_output, dfob_input, force_estimate = _disturbance(
        s.dfob_output, s.dfob_input, s.previous_torque / c.sprocket_radius, crawler_velocity,
        c.motor_inertia / c.sprocket_radius**2, c.dfob_cutoff, period,
    )
    response_velocity = np.stack([velocity * cos_phi, velocity * sin_phi], axis=-1)
    position_response = s.position_response + period * response_velocity
    world_velocity = np.concatenate([response_velocity, yaw_rate[:, None]], axis=-1)
    wob_output, wob_input, world_disturbance = _disturbance(
        s.wob_output, s.wob_input, s.previous_accel_ref, world_velocity, 1.0, c.wob_cutoff, period
    )
    translational = cos_phi * world_disturbance[:, 0] + sin_phi * world_disturbance[:, 1]
    lateral = -sin_phi * world_disturbance[:, 0] + cos_phi * world_disturbance[:, 1]
    command_position, command_velocity = command(c.trajectory, time)
    error_x = command_position[0] - position_response[:, 0]
    error_y = command_position[1] - position_response[:, 1]
    heading_error = command_position[2] - phi
    error_phi = np.arctan2(np.sin(heading_error), np.cos(heading_error))
    accel_p = [
        c.position_p[i] * e + c.position_d[i] * (command_velocity[i] - world_velocity[:, i])
        for i, e in enumerate((error_x, error_y, error_phi))
    ]
    inverse_speed = velocity / (velocity**2 + c.vtvc_speed_floor**2)
    virtual_rate = np.clip(c.vtvc_gain * lateral * inverse_speed, -c.vtvc_limit, c.vtvc_limit)
    yaw_accel_v = c.vtvc_enabled * c.velocity_p * (virtual_rate - yaw_rate)
    world_accel_x = accel_p[0] + c.wob_compensation * translational * cos_phi
    world_accel_y = accel_p[1] + c.wob_compensation * translational * sin_phi
    yaw_accel_ref = accel_p[2] + yaw_accel_v + c.wob_yaw_compensation * world_disturbance[:, 2]
    forward_accel_ref = cos_phi * world_accel_x + sin_phi * world_accel_y
    if use_matrix_d:
        r, w = c.sprocket_radius, c.tread
        jacobian = np.asarray([[r / 2, r / 2], [r / w, -r / w]], c.dtype)
        diagonal = c.mass / 4 + c.yaw_inertia / w**2 + c.motor_inertia / r**2
        off_diagonal = c.mass / 4 - c.yaw_inertia / w**2
        inertia = r**2 * np.asarray([[diagonal, off_diagonal], [off_diagonal, diagonal]], c.dtype)
        inverse = np.linalg.inv(jacobian)
        d = (inertia @ inverse if c.matrix_d_consistent > 0.5 else inverse @ inertia) / r  # distribution.matrix_d
        force_reference = np.stack([forward_accel_ref, yaw_accel_ref], axis=-1) @ d.T
    else:
        inverse_rate = yaw_rate / (yaw_rate**2 + c.turning_rate_floor**2)
        y_ic = (velocity - naive_velocity) * inverse_rate
        weight_r = c.mass * np.clip(0.5 - y_ic / c.tread, 0.0, 1.0)
        weight_l = c.mass * np.clip(0.5 + y_ic / c.tread, 0.0, 1.0)
        moment_term = c.yaw_inertia / c.tread * yaw_accel_ref
        force_reference = np.stack([weight_r * forward_accel_ref + moment_term, weight_l * forward_accel_ref - moment_term], axis=-1)
    largest = np.max(np.abs(force_reference), axis=-1)
    realisable = np.minimum(1.0, c.traction_limit / np.maximum(largest, 1e-9))
    force_reference = realisable[:, None] * force_reference
    force_error = force_reference - force_estimate
    candidate = s.force_integral + period * force_error
    unsaturated = c.force_p * force_error + c.force_i * candidate
    force_limit = np.minimum(c.torque_limit / c.sprocket_radius, c.traction_limit)
    motor_force = np.clip(unsaturated, -force_limit, force_limit)
    winding_up = (np.abs(unsaturated) > force_limit) & (np.sign(force_error) == np.sign(unsaturated))
    force_integral = np.where(winding_up, s.force_integral, candidate)
    torque = np.clip(motor_force * c.sprocket_radius + c.dob_compensation * dob, -c.torque_limit, c.torque_limit)
    accel_ref = realisable[:, None] * np.stack([world_accel_x, world_accel_y, yaw_accel_ref], axis=-1)
    new_state = PositionState(
        m.encoder_angle, motor_velocity, dob_output, dob_input, dfob_output, dfob_input, wob_output, wob_input, mean,
        covariance, position_response, velocity, accel_bias, torque, accel_ref, force_integral,
    )
    return new_state, torque


def rollout(
    params: Any,
    initial_state,
    batch: int,
    num_steps: int,
    *,
    control_period: float,
    substeps: int,
    initial_pose,
    tvnn_symmetry: str = "mirror_odd",
    seed: int = 0,
    dtype=np.float32,
    record: bool = False,
):
    """Run ``batch`` position-control closed loops for ``num_steps`` control periods in vectorised NumPy.

    Args:
      params: :class:`jaxtrack.engine.LoopParams` of the position loop (plant leaves () or (batch,), sensor and
        controller leaves shared).
      initial_state: :class:`jaxtrack.plants.tracked.TrackedState`, unbatched or (batch, ...).
      control_period, substeps: as :class:`jaxtrack.engine.ClosedLoop`; initial_pose, tvnn_symmetry: the
        controller's ``initial_pose`` (3,) and ``tvnn_symmetry``.
      record: also return the plant pose (num_steps + 1, batch, 3) at every tick.

    Returns:
      (final :class:`LoopState`, poses or None).
    """
    dtype = np.dtype(dtype)
    rng = np.random.default_rng(seed)
    plant_c = bn.PlantConstants(params.plant, dtype)
    controller_c = Constants(params.controller, dtype)
    controller_c.tvnn_symmetry = tvnn_symmetry
    use_matrix_d = bool(controller_c.use_matrix_d > 0.5)
    sensor_p = params.sensors
    plant = bn.plant_state_from_tracked(initial_state, batch, dtype)
    sensor_state = bn.sensors_init(sensor_p, plant, rng, dtype)
    output = bn.zero_output(plant_c, plant)
    _, first = bn.sensors_step(sensor_p, sensor_state, plant, output, dtype.type(0.0), np.random.default_rng(seed), dtype)
    controller = controller_init(controller_c, first, initial_pose)
    period = dtype.type(control_period)
    dt = dtype.type(control_period / substeps)
    poses = [plant.pose] if record else None
    for tick in range(num_steps):
        time = dtype.type(tick) * period
        sensor_state, measurement = bn.sensors_step(sensor_p, sensor_state, plant, output, time, rng, dtype)
        controller, torque = controller_step(controller_c, controller, measurement, time, use_matrix_d)
        total = None
        for _ in range(substeps):
            plant, out = bn.plant_step(plant_c, plant, torque, dt)
            total = out if total is None else bn.PlantOutput(*(a + b for a, b in zip(total, out)))
        output = bn.PlantOutput(*(value / substeps for value in total))
        if record:
            poses.append(plant.pose)
    return LoopState(plant, sensor_state, controller, output, num_steps), (np.stack(poses) if record else None)
