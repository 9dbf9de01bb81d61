"""Position control of the tracked vehicle with driving-force control, driving-force distribution and VTVC
(paper 1, Sections III–IV, Fig. 5) — the whole control system of one vehicle as one ``init``/``step`` component.

Evaluation order of one tick k (measurement y_k; every one-sample delay is named):

1. motor velocities θ̇_i: backward difference of the encoder angles, low-passed at ``velocity_filter_cutoff``
   (backward Euler);
2. motor DOBs (Fig. 2, cutoff g_DOB): τ̂_i^dis = Q(τ_{i,k−1} + g J_mn θ̇_i) − g J_mn θ̇_i, with the torque *applied
   during the last period* τ_{k−1} (one-sample delay, the only causal choice);
3. TVNN (Fig. 2): v_x^NN from (θ̇_r, θ̇_l, a_x, τ̂_r^dis, τ̂_l^dis); ``velocity_source = 1`` replaces it by the
   slip-blind encoder estimate R(θ̇_r + θ̇_l)/2 (the naive baseline). By default the network is evaluated
   averaged over the plant's left–right mirror and reversal (``tvnn_symmetry = "mirror_odd"``,
   :func:`jaxtrack.observers.tvnn.apply_symmetric`; not in the paper): the shipped networks as trained gave a
   clockwise circle 0.031 m mean positioning error against 0.018 m counter-clockwise (loose sand, 20 s), and a
   pivot turn drifting 0.068 m one way and 0.003 m the other; averaged, 0.010 m both ways and 0.003 m both ways.
   The loop uses v̂_x, the TVNN fused with the
   accelerometer by a complementary filter that also estimates the accelerometer bias b̂_a (a steady-state Kalman
   filter of v̇ = a_x − b_a, ḃ_a = 0 with v^NN as the measurement, gains k_1 = 2 g_v, k_2 = g_v², critically damped
   at g_v = ``velocity_fusion_cutoff``): with v⁻ = v̂_{k−1} + T (a_x,k − b̂_{k−1}) and e = v^NN_k − v⁻,
   v̂_k = v⁻ + T k_1 e and b̂_k = b̂_{k−1} − T k_2 e. Why (not in the paper): the TVNN is a static map whose DOB
   inputs follow the applied torque within a few milliseconds, so its output moves with the torque far faster than
   the 5.3 kg body can; fed raw into the WOB's pseudo-derivative (g_W = 31.4 rad/s) and the PD, that closes a torque
   → DOB → TVNN → force-reference loop with gain above one near the force loop's ringing frequency (measured: a
   70 Hz limit cycle with ±13 N forces once v_x > 0.2 m/s on firm sand, noise-free). The accelerometer carries the
   fast part of v̇_x (the true body acceleration) and the TVNN the slow part; the bias state keeps a 0.02 m/s²
   accelerometer bias from becoming a b_a/g_v velocity offset (4 % of 0.17 m/s at g_v = 3 rad/s without it).
   The discrete filter's characteristic polynomial is z² − (2 − 2x − x²) z + (1 − 2x), x = g_v T: stable only for
   x < 2(√2 − 1) ≈ 0.828 (g_v < 276 rad/s at T = 3 ms; the config refuses larger values), and x = 1/2 (g_v =
   1/(2T), 166.7 rad/s) makes v̂_k = v^NN_k, the raw TVNN;
4. heading Kalman filter on gyro and lateral accelerometer (:mod:`jaxtrack.observers.heading`) → φ̂, φ̇̂;
5. estimated crawler velocities v̂_i = v̂_x ± (W/2) φ̇̂ (eq. 10) and DFOBs (eq. 11, cutoff g_DF) on
   F_mt,i = τ_{i,k−1}/R with nominal mass J_mn/R²;
6. response position x^res: dead reckoning x^res_k = x^res_{k−1} + T v̂_x (cos φ̂, sin φ̂), φ^res = φ̂;
7. WOB in world coordinates (Fig. 6, cutoff g_W, unit nominal mass): ẍ^dis = Q(ẍ^ref_{k−1} + g_W ẋ^res) − g_W ẋ^res
   with the previous tick's acceleration reference; decomposed (eqs. 25–27) into the translational ^vẍ^dis and the
   equivalent lateral disturbance ^vÿ^dis by the rotation to vehicle coordinates and S = diag(0, 1, 0);
8. PD position control (eqs. 23–24) in world coordinates, ẍ^ref_p = K_pp (x^cmd − x^res) + K_pd (ẋ^cmd − ẋ^res)
   (the heading error wrapped to (−π, π]);
9. VTVC (eqs. 29–33): φ̇_vt^ref = sat_{±lim}(K_vt ^vÿ^dis / v̂_x), φ̈^ref_v = K_vp (φ̇_vt^ref − φ̇̂), switched by
   ``vtvc_enabled``; the division is regularised as v̂_x/(v̂_x² + ε²), ε = ``vtvc_speed_floor``;
10. acceleration reference (eq. 34): ẍ^ref = ẍ^ref_p + ẍ^ref_v + ^vR_w ^vẍ_tr^dis (``wob_compensation`` switches the
    last term), converted to vehicle coordinates by T: v̇^ref = cos φ̂ ẍ^ref + sin φ̂ ÿ^ref, φ̈^ref;
11. driving-force distribution: proposed (eqs. 16–22) or the baseline matrix D (eqs. 37–38), selected by
    ``use_matrix_d`` (see :mod:`jaxtrack.controllers.distribution`); then a traction budget (not in the paper):
    the acceleration reference is scaled, direction kept, so that no crawler is asked for more than
    ``traction_limit``, and the WOB is fed the scaled reference (back-calculation, so that the WOB does not
    integrate a demand the ground cannot meet). Without it, on ground where μ m g/2 is below the motor's force
    (20 N), the force PI's first overshoot spins a crawler (its equivalent mass J_m/R² is 1.2 g), the spinning
    corrupts every velocity estimate, and the WOB winds up (measured on firm sand: mean |slip| 0.52);
12. PI force control on the DFOB estimate (eqs. 35–36), F_mt^ref = K_fp e + K_fi ∫e, e = F^ref − F̂_dr, with
    conditional-integration anti-windup; F_mt^ref is limited to the traction budget as well; τ = sat(R F_mt^ref). The integral is discretised by backward Euler
    (I_k = I_{k−1} + T e_k, used at tick k): with the DFOB's one-sample input delay the loop
    C(z) z⁻¹ Q(z) then has its largest closed-loop pole at |z| = 0.91 for Table 3's K_fp = 0.2, K_fi = 500, whereas
    the forward-Euler integral I_{k−1} gives |z| = 1.13, an unstable force loop (``tests/test_observers.py``).
    The motor DOB's estimate is *not* added to τ by default (``dob_compensation = 0``; Section IV-C says the DOB
    compensates the crawler motors' disturbances, Fig. 5 does not show where): the force PI already outputs the
    motor force against the ground, and with the small nominal inertia J_mn the estimate τ̂^dis is nearly the
    previous tick's torque (the ground's reaction is almost all of the motor's load), so adding it closes a
    unit-gain positive feedback on τ. Measured on ``experiments/circle.toml`` (loose sand, 2026-12-24): mean
    positioning error 0.017 m without, 0.236 m with it (mean |slip| 0.17 → 0.37). Compensation belongs to a
    design whose controller outputs a motor acceleration reference (τ = J_mn θ̈^ref + τ̂^dis), which the paper's
    force loop does not have.

Non-smooth points (for gradients): the VTVC saturation, the weight clipping, the traction budget, the force PI and
torque saturations take the treatment of :attr:`PositionController.gradients` (points ``vtvc_limit``,
``weight_clip``, ``traction_budget``, ``force_clip``, ``torque_clip`` of :data:`jaxtrack.surrogates.POINTS`; exact by
default: derivative 0 outside a clip); the heading wrap (derivative 1, a jump at ±π), the anti-windup switch
(comparisons: no derivative, the gradient follows the branch taken) and the encoder floor (in the sensors) are the
rest; ``training/tune.py`` lists them all.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtrack import fastmath
from jaxtrack.controllers import distribution
from jaxtrack.errors import ParameterError
from jaxtrack.observers import first_order, heading, tvnn
from jaxtrack.surrogates import ALL_EXACT, EXACT, Gradients, Treatments
from jaxtrack.trajectories import TrajectoryParams, command


class PositionParams(NamedTuple):
    """Gains (Tables 3–4), observer cutoffs, switches and the controller's nominal model; all numeric leaves.

    Fields:
      position_p, position_d: (3,) K_pp [1/s²], K_pd [1/s] for (x, y, φ).
      force_p: K_fp [-]; force_i: K_fi [1/s].
      dob_cutoff, dfob_cutoff, wob_cutoff: [rad/s]; velocity_filter_cutoff: [rad/s]; velocity_fusion_cutoff: g_v
      [rad/s] of the TVNN–accelerometer complementary filter (module docstring, step 3).
      vtvc_gain: K_vt [-]; velocity_p: K_vp [1/s]; vtvc_limit: [rad/s]; vtvc_speed_floor: ε [m/s].
      vtvc_enabled, wob_compensation, use_matrix_d: switches (0.0 or 1.0); matrix_d_consistent: 1.0 for the
      consistent order of matrix D (:func:`jaxtrack.controllers.distribution.matrix_d`), 0.0 as printed.
      velocity_source: 0.0 TVNN, 1.0 encoder average (naive).
      turning_rate_floor: [rad/s] regularisation of 1/φ̇ in the turning centre (eqs. 16–17).
      mass [kg], tread [m], sprocket_radius [m], motor_inertia [kg m²], yaw_inertia [kg m²]: nominal model.
      torque_limit: [N m]; traction_limit: [N] the largest driving force per crawler the controller asks of the
      ground (see step 11 of the module docstring); period: T [s].
      heading: :class:`~jaxtrack.observers.heading.HeadingParams`; network: :class:`~jaxtrack.observers.tvnn.TVNNParams`;
      trajectory: :class:`~jaxtrack.trajectories.TrajectoryParams`.
    """

    position_p: jax.Array
    position_d: jax.Array
    force_p: jax.Array
    force_i: jax.Array
    dob_cutoff: jax.Array
    dfob_cutoff: jax.Array
    wob_cutoff: jax.Array
    velocity_filter_cutoff: jax.Array
    velocity_fusion_cutoff: jax.Array
    vtvc_gain: jax.Array
    velocity_p: jax.Array
    vtvc_limit: jax.Array
    vtvc_speed_floor: jax.Array
    vtvc_enabled: jax.Array
    wob_compensation: jax.Array
    use_matrix_d: jax.Array
    matrix_d_consistent: jax.Array
    velocity_source: jax.Array
    dob_compensation: jax.Array
    wob_yaw_compensation: jax.Array
    turning_rate_floor: jax.Array
    mass: jax.Array
    tread: jax.Array
    sprocket_radius: jax.Array
    motor_inertia: jax.Array
    yaw_inertia: jax.Array
    torque_limit: jax.Array
    traction_limit: jax.Array
    period: jax.Array
    heading: heading.HeadingParams
    network: tvnn.TVNNParams
    trajectory: TrajectoryParams


class PositionState(NamedTuple):
    """Controller memory between ticks (see the evaluation order in the module docstring)."""

    previous_angle: jax.Array
    motor_velocity: jax.Array
    dob: first_order.LowPassState
    dfob: first_order.LowPassState
    wob: first_order.LowPassState
    heading: heading.HeadingState
    position_response: jax.Array
    velocity_estimate: jax.Array
    accel_bias_estimate: jax.Array
    previous_torque: jax.Array
    previous_accel_ref: jax.Array
    force_integral: jax.Array


class PositionInfo(NamedTuple):
    """Recorded per tick: command (3,), response x^res (3,), v̂_x (fused), the TVNN's own v_x^NN, naive v_x, DOB (2,),
    force reference and
    estimate (2,), weights (2,), translational and lateral disturbance, φ̇_vt^ref, acceleration reference
    (v̇, φ̈)."""

    command: jax.Array
    response: jax.Array
    velocity_estimate: jax.Array
    network_velocity: jax.Array
    naive_velocity: jax.Array
    dob_estimate: jax.Array
    force_reference: jax.Array
    force_estimate: jax.Array
    weights: jax.Array
    translational_disturbance: jax.Array
    lateral_disturbance: jax.Array
    virtual_turning_rate: jax.Array
    vehicle_accel_ref: jax.Array


def motor_velocity_step(previous_filtered, encoder_angle, previous_angle, cutoff, period):
    """(2,) [rad/s] backward difference of the encoder angles, low-passed at ``cutoff`` (backward Euler)."""
    raw_velocity = (encoder_angle - previous_angle) / period
    filter_gain = cutoff * period
    return (previous_filtered + filter_gain * raw_velocity) / (1.0 + filter_gain)


def fuse_velocity(previous_velocity, previous_bias, source_velocity, accel_x, cutoff, period):
    """(v̂_x [m/s], b̂_a [m/s²]) of the complementary filter of step 3 (module docstring): predict with the
    accelerometer less its estimated bias, correct towards ``source_velocity`` with gains 2g and g² (g = ``cutoff``
    [rad/s]). Steady state: v̂ = v_source and b̂_a = the accelerometer's constant offset."""
    predicted = previous_velocity + period * (accel_x - previous_bias)
    innovation = source_velocity - predicted
    return predicted + period * 2.0 * cutoff * innovation, previous_bias - period * cutoff**2 * innovation


def force_pi_step(integral, error, gain_p, gain_i, force_limit, period, clip: Gradients = EXACT):
    """(F_mt^ref, I_k) of the PI force control (eqs. 35–36, step 12 of the module docstring): the backward-Euler
    integral I_k = I_{k−1} + T e_k, F = sat_{±limit}(K_fp e_k + K_fi I_k), and conditional integration (the integral
    is held while the output saturates in the error's direction). ``clip``: the "force_clip" treatment."""
    candidate = integral + period * error
    unsaturated = gain_p * error + gain_i * candidate
    force = clip.clip(unsaturated, -force_limit, force_limit, force_limit)
    winding_up = (jnp.abs(unsaturated) > force_limit) & (jnp.sign(error) == jnp.sign(unsaturated))
    return force, jnp.where(winding_up, integral, candidate)


def tvnn_features(motor_velocity, accel_x, dob_estimate):
    """(5,) the TVNN input vector in the order of :data:`jaxtrack.observers.tvnn.FEATURES`."""
    return jnp.concatenate([motor_velocity, jnp.reshape(accel_x, (1,)), dob_estimate])


def virtual_turning_rate(lateral_disturbance, forward_speed, gain, limit, speed_floor, gradients: Gradients = EXACT):
    """φ̇_vt^ref [rad/s] of eqs. (30–31): sat_{±limit}(K_vt ^vÿ^dis / v̂_x), 1/v̂_x regularised as
    v̂_x / (v̂_x² + ε²) so that it is finite (and odd) through v̂_x = 0; the saturation under ``gradients``
    (width relative to ``limit``).

    Eq. (30) prints the numerator as the velocity ^vẏ^dis; we read it as the acceleration ^vÿ^dis of eq. (29), from
    which eq. (30) is derived by adding the gain K_vt and which the WOB estimates (Fig. 6, eq. 26): a velocity over a
    velocity would make φ̇_vt^ref dimensionless, not a turning rate, and the WOB has no velocity-dimension output."""
    inverse_speed = forward_speed / (forward_speed**2 + speed_floor**2)
    return gradients.clip(gain * lateral_disturbance * inverse_speed, -limit, limit, limit)


def _wrap(angle):
    """angle [rad] wrapped to [−π, π] as angle − 2π round(angle / 2π): exact for |angle| ≤ π, derivative 1, and no
    transcendental call (XLA:CPU calls libm's atan2, sin and cos one element at a time; arctan2(sin, cos), the form
    used until 2026-12-24, gave the same values to rounding)."""
    return angle - (2.0 * math.pi) * jnp.round(angle / (2.0 * math.pi))


@dataclasses.dataclass(frozen=True)
class PositionController:
    """The control system of Fig. 5 as an engine component.

    Attributes (static):
      observer_method: discretisation of the DOB, DFOB and WOB filters (:data:`first_order.METHODS`).
      initial_pose: (x, y, φ) the controller believes at t = 0 (the response position starts there).
      gradients: the gradient treatment of the non-smooth points (module docstring); forward values are bitwise
      those of the exact loop unless a point is "smooth".
      tvnn_symmetry: "mirror_odd" (default) evaluates the TVNN through
      :func:`jaxtrack.observers.tvnn.apply_symmetric`, "none" as trained (:func:`jaxtrack.observers.tvnn.apply`).
    """

    observer_method: str = "tustin"
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gradients: Treatments = ALL_EXACT
    tvnn_symmetry: str = "mirror_odd"

    def __post_init__(self):
        if self.tvnn_symmetry not in tvnn.SYMMETRIES:
            raise ParameterError(f"tvnn_symmetry {self.tvnn_symmetry!r}: allowed {', '.join(tvnn.SYMMETRIES)}")

    def init(self, params: PositionParams, measurement) -> PositionState:
        dtype = measurement.gyro.dtype
        zeros2 = jnp.zeros(2, dtype)
        pose = jnp.asarray(self.initial_pose, dtype)
        return PositionState(
            previous_angle=measurement.encoder_angle,
            motor_velocity=zeros2,
            dob=first_order.lowpass_init(zeros2),
            dfob=first_order.lowpass_init(zeros2),
            wob=first_order.lowpass_init(jnp.zeros(3, dtype)),
            heading=heading.init(params.heading, pose[2], measurement.gyro_offset),
            position_response=pose[:2],
            velocity_estimate=jnp.zeros((), dtype),
            accel_bias_estimate=jnp.zeros((), dtype),
            previous_torque=zeros2,
            previous_accel_ref=jnp.zeros(3, dtype),
            force_integral=zeros2,
        )

    def step(self, params: PositionParams, state: PositionState, measurement, time):
        p = params
        period = p.period
        method = self.observer_method
        # 1. motor velocities, each crawler's as a scalar, stacked: under vmap a (2,) result is a (B, 2) array, and
        # the backward pass summed the cotangents of its many readers (the TVNN features, the naive velocity, the
        # DOB and through them the heading filter) in one XLA:CPU kernel along the 2-long minor axis, in scalar code
        # (288 operations per element, ~3 % of the circle gradient's thunk time at batch 2048); from scalars the
        # sum is kernels along the batch. Measured in-process, batch 4096, 100 control steps (2026-12-25): gradient
        # best of 5-8 rounds ×0.97, ×0.81 and ×0.88, the forward's states bitwise the same. The same treatment of
        # the DOB, the DFOB and the force PI was no faster and moved the forward's states by rounding (3e-6).
        motor_velocity = jnp.stack([
            motor_velocity_step(state.motor_velocity[i], measurement.encoder_angle[i], state.previous_angle[i],
                                p.velocity_filter_cutoff, period)
            for i in range(2)
        ])
        # 2. motor DOBs on the torque applied during the last period
        dob_state, dob_estimate = first_order.disturbance_step(
            state.dob, state.previous_torque, motor_velocity, p.motor_inertia, p.dob_cutoff, period, method
        )
        # 3. translational velocity
        features = tvnn_features(motor_velocity, measurement.accel[0], dob_estimate)
        network_velocity = (tvnn.apply_symmetric if self.tvnn_symmetry == "mirror_odd" else tvnn.apply)(
            p.network, features)
        naive_velocity = 0.5 * p.sprocket_radius * (motor_velocity[0] + motor_velocity[1])
        source_velocity = jnp.where(p.velocity_source > 0.5, naive_velocity, network_velocity)
        velocity_estimate, accel_bias_estimate = fuse_velocity(
            state.velocity_estimate, state.accel_bias_estimate, source_velocity, measurement.accel[0],
            p.velocity_fusion_cutoff, period,
        )
        # 4. heading
        heading_state = heading.step(p.heading, state.heading, measurement.gyro, measurement.accel[1], velocity_estimate)
        phi, yaw_rate = heading_state.heading, heading_state.yaw_rate
        sin_phi, cos_phi = fastmath.sincos(phi)
        # 5. crawler velocities (eq. 10) and DFOB (eq. 11)
        half_tread = 0.5 * p.tread
        crawler_velocity = jnp.stack([velocity_estimate + half_tread * yaw_rate, velocity_estimate - half_tread * yaw_rate])
        crawler_mass = p.motor_inertia / p.sprocket_radius**2
        dfob_state, force_estimate = first_order.disturbance_step(
            state.dfob, state.previous_torque / p.sprocket_radius, crawler_velocity, crawler_mass, p.dfob_cutoff,
            period, method,
        )
        # 6. response position
        response_velocity = jnp.stack([velocity_estimate * cos_phi, velocity_estimate * sin_phi])
        position_response = state.position_response + period * response_velocity
        # 7. WOB and decomposition (eqs. 25–27)
        wob_state, world_disturbance = first_order.disturbance_step(
            state.wob, state.previous_accel_ref, jnp.concatenate([response_velocity, yaw_rate[None]]), 1.0,
            p.wob_cutoff, period, method,
        )
        translational = cos_phi * world_disturbance[0] + sin_phi * world_disturbance[1]
        lateral = -sin_phi * world_disturbance[0] + cos_phi * world_disturbance[1]
        # 8. PD position control (eqs. 23–24)
        command_position, command_velocity, _ = command(p.trajectory, time)
        response = jnp.concatenate([position_response, phi[None]])
        error = (command_position - response).at[2].set(_wrap(command_position[2] - phi))
        rate_error = command_velocity - jnp.concatenate([response_velocity, yaw_rate[None]])
        accel_p = p.position_p * error + p.position_d * rate_error
        # 9. VTVC (eqs. 29–33)
        treat = self.gradients.at
        virtual_rate = virtual_turning_rate(lateral, velocity_estimate, p.vtvc_gain, p.vtvc_limit, p.vtvc_speed_floor,
                                            treat("vtvc_limit"))
        yaw_accel_v = p.vtvc_enabled * p.velocity_p * (virtual_rate - yaw_rate)
        # 10. acceleration reference (eq. 34) and command conversion T
        world_accel_ref = accel_p[:2] + p.wob_compensation * translational * jnp.stack([cos_phi, sin_phi])
        yaw_accel_ref = accel_p[2] + yaw_accel_v + p.wob_yaw_compensation * world_disturbance[2]
        forward_accel_ref = cos_phi * world_accel_ref[0] + sin_phi * world_accel_ref[1]
        # 11. distribution
        encoder_speed = naive_velocity
        force_itc, weights = distribution.turning_centre_forces(
            forward_accel_ref, yaw_accel_ref, velocity_estimate, encoder_speed, yaw_rate,
            p.mass, p.tread, p.yaw_inertia, p.turning_rate_floor, treat("weight_clip"),
        )
        force_d = distribution.matrix_d_forces(
            forward_accel_ref, yaw_accel_ref, p.mass, p.tread, p.yaw_inertia, p.motor_inertia, p.sprocket_radius,
            p.matrix_d_consistent,
        )
        # Both distributions are evaluated (a few flops) so that the choice stays a numeric leaf: the variants
        # "itc" and "matrix_d" then run side by side in one vmapped batch.
        force_reference = jnp.where(p.use_matrix_d > 0.5, force_d, force_itc)
        # Traction budget: scale the whole acceleration reference (its direction kept) so that no crawler is asked
        # for more than traction_limit; the WOB is fed the scaled, realisable reference (back-calculation).
        # realisable = min(1, F_lim / max(|F_r|, |F_l|)), the min written as a clip to [0, 1] (the ratio is > 0)
        budget = treat("traction_budget")
        magnitudes = budget.abs(force_reference, p.traction_limit)
        largest = budget.maximum(magnitudes[0], magnitudes[1], p.traction_limit)
        realisable = budget.clip(p.traction_limit / jnp.maximum(largest, 1e-9), 0.0, 1.0)
        force_reference = realisable * force_reference
        # 12. PI force control (eqs. 35–36)
        force_limit = jnp.minimum(p.torque_limit / p.sprocket_radius, p.traction_limit)
        motor_force, force_integral = force_pi_step(
            state.force_integral, force_reference - force_estimate, p.force_p, p.force_i, force_limit, period,
            treat("force_clip"),
        )
        torque = treat("torque_clip").clip(
            motor_force * p.sprocket_radius + p.dob_compensation * dob_estimate, -p.torque_limit, p.torque_limit,
            p.torque_limit,
        )
        new_state = PositionState(
            measurement.encoder_angle, motor_velocity, dob_state, dfob_state, wob_state, heading_state,
            position_response, velocity_estimate, accel_bias_estimate, torque, realisable * jnp.concatenate([world_accel_ref, yaw_accel_ref[None]]),
            force_integral,
        )
        info = PositionInfo(
            command_position, response, velocity_estimate, network_velocity, naive_velocity, dob_estimate, force_reference,
            force_estimate, weights, translational, lateral, virtual_rate, jnp.stack([forward_accel_ref, yaw_accel_ref]),
        )
        return new_state, torque, info


TABLE_3 = dict(position_p=(100.0, 100.0, 9.0), position_d=(20.0, 20.0, 6.0))
TABLE_4 = dict(position_p=(100.0, 100.0, 0.0), position_d=(20.0, 20.0, 0.0))


def default_params(trajectory: TrajectoryParams, network: tvnn.TVNNParams, dtype=jnp.float32, gains: str = "table4",
                   **overrides) -> PositionParams:
    """Table 4 (or ``gains="table3"``) gains and cutoffs; VTVC on, WOB compensation on, proposed distribution.

    Values the paper does not give: motor-velocity filter 188.4 rad/s (the DOB cutoff), VTVC speed floor 0.02 m/s,
    turning-rate floor 0.3 rad/s, velocity fusion g_v = 20 rad/s, traction limit 10 N per crawler (77 % of
    μ m g / 2 on loose sand, μ = 0.5; the motor's 20 N would spin a crawler on any ground with μ < 0.77, and a
    budget at the full 13 N of loose sand still spins one in the quadratic's tight first turn), torque limit 1 N m, and a nominal
    (virtual) J_v = 2 kg m². The physical m (L² + W²)/12 = 0.053 kg m² makes the VTVC's P rate loop (K_vp = 1 1/s)
    ask J_v K_vp Δφ̇ of yaw moment against a skid-steering resistance μ_t m g L/4 ≈ 1.6 N m: it would need a rate
    error of 30 rad/s. The paper's eq. (7) has no turning resistance, so its J_v may be read as a design value;
    2 kg m² leaves a steady rate error of about 0.8 rad/s, which the VTVC's lateral-disturbance feedback absorbs.
    """
    mass, tread = 5.3, 0.24
    values = dict(
        **(TABLE_3 if gains == "table3" else TABLE_4),
        force_p=0.2,
        force_i=500.0,
        dob_cutoff=188.4,
        dfob_cutoff=188.4,
        wob_cutoff=31.4,
        velocity_filter_cutoff=188.4,
        velocity_fusion_cutoff=20.0,
        vtvc_gain=0.1,
        velocity_p=1.0,
        vtvc_limit=10.0,
        vtvc_speed_floor=0.02,
        vtvc_enabled=1.0,
        wob_compensation=1.0,
        use_matrix_d=0.0,
        matrix_d_consistent=0.0,
        velocity_source=0.0,
        dob_compensation=0.0,
        wob_yaw_compensation=0.0,
        turning_rate_floor=0.3,
        mass=mass,
        tread=tread,
        sprocket_radius=0.05,
        motor_inertia=3.1e-6,
        yaw_inertia=2.0,
        torque_limit=1.0,
        traction_limit=10.0,
        period=0.003,
    )
    heading_params = overrides.pop("heading", None)
    unknown = set(overrides) - set(values)
    if unknown:
        raise ValueError(f"unknown position-controller parameter(s): {', '.join(sorted(unknown))}")
    values.update(overrides)
    numeric = {k: jnp.asarray(v, dtype) for k, v in values.items()}
    if heading_params is None:
        heading_params = heading.default_params(period=values["period"], dtype=dtype)
    return PositionParams(**numeric, heading=heading_params, network=tvnn.astype(network, dtype),
                          trajectory=jax.tree.map(lambda x: jnp.asarray(x, dtype), trajectory))
