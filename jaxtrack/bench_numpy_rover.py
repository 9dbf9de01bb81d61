"""The rover closed loop of ``experiments/pdw_task1.toml`` in plain vectorised NumPy: the reference that
``jaxtrack bench --loop rover`` compares with.

It is the loop that :func:`jaxtrack.experiment.build_variant` (:func:`jaxtrack.experiment_pdw.build_variant`) builds
for a ``controller.kind = "pdw"`` config — the three-wheeled rover of :mod:`jaxtrack.plants.rover` on Wong–Reece
wheels (:mod:`jaxtrack.terramechanics`), its PDW force sensor and encoders (:class:`jaxtrack.plants.rover.RoverSensors`)
and :class:`jaxtrack.controllers.pdw_switch.SwitchedPDWController` (IKC, eqs. 1–3, or VFC, two ADRC loops of
:mod:`jaxtrack.controllers.adrc`) — re-written operation for operation over a batch axis (B,), in the engine's order
(:mod:`jaxtrack.engine`): sample at t_k = k T (force sensor on the plant output averaged over the previous period,
encoders at t_k), control, ``substeps`` plant sub-steps of T / substeps with the command held, outputs averaged over
the sub-steps. The controller is initialised from the tick-0 measurement, as the engine does.

One plant sub-step of length h (:func:`plant_step`, :func:`jaxtrack.plants.rover.step`), in order:

1. steering servo: δ⁺ = δ + clip((sat(δ_c, ±δ_max) + δ_offset − δ)(1 − e^(−h/τ_δ)), ±δ̇_max h), δ̇ = (δ⁺ − δ)/h,
   geometry at δ_mid = (δ + δ⁺)/2; static wheel loads N_i at (ψ, δ_mid) (:func:`wheel_loads`), held over the step;
2. fast states z = (u, v, ω_z, ω_0..2, ξ_0..2): backward Euler z⁺ = z + h f(z⁺) by Newton's method from z⁺ = z
   (:func:`_newton`): each trip linearises at one trial point — the residual r = z − z₀ − h f(z), its exact
   Jacobian I − h ∂f/∂z and the step contact with its Jacobian (:func:`_linearise`) — and takes the correction
   −(I − h ∂f/∂z)⁻¹ r (here by LAPACK's batched ``np.linalg.solve``, NumPy's own way; the JAX plant eliminates
   the wheels' 2×2 blocks and then the body's 3×3 Schur complement, ``rover._solve_step_matrix``, the same solution
   to rounding; at batch 1024 one batched solve takes ~1 ms and one control step of the NumPy loop ~0.56 s);
   a trial is accepted when the merit Σ(r/tol)² fell by the Armijo factor (1 − 2e-4 λ) (the next trial then at length
   min(``STEP_LENGTH_GROWTH`` λ, 1)), otherwise λ shrinks to the minimiser of the interpolating
   quadratic, kept in [0.01 λ, 0.5 λ]; the solve stops once an
   accepted correction is within the tolerances (float32 scale × √(eps/eps_float32)) or after ``NEWTON_TRIPS``
   linearisations, and returns the last correction applied (converged), the linearly implicit Euler step (no trial
   but the first accepted) or the best point; the contact it reports is the one linearised to that point;
3. pose with the new velocities at the mid-step heading, wheel angles with the new wheel speeds; outputs (wheel
   forces, motor torques, slips, sinkages, loads, eq. (4)'s f_in and T_in, specific force, 1 where the Newton solve
   did not converge).

f(z): each wheel centre's velocity (V_x, V_y) in its wheel frame (plus −l₁ δ̇ along the PDW's y), the wheel–soil
contact (:func:`wheel_contact`), Newton–Euler for the body, I_w ω̇ = τ − T per wheel with the saturated PI speed
loops τ = sat(K_p (ω_c − ω) + K_i ξ, ±τ_max) and conditional integration of ξ̇ = ω_c − ω.

The wheel–soil contact of one wheel: s = (rω − V_x)/max(|rω|, |V_x|, ε), β = arctan(V_y/√(V_x² + ε²)); the
steady-state Wong–Reece wheel is evaluated for forward travel at S(s) and reverse travel at S(−s) (S the C¹ soft
clip into (−0.9, 1)) and blended by w = ½(1 + tanh(V_x/v_s)): F_DP = w F⁺ − (1 − w) F⁻, T likewise, F_L = w F⁺ +
(1 − w) F⁻. Each evaluation (:func:`_wheel_forces`) solves the entry angle θ₁ of F_z(θ₁) = N by the same bracketed,
safeguarded Newton iteration on [0, π/2] from Bekker's static sinkage, in pairs of trips, each lane stopping after
a Newton step of at most 4 ulps or a pair that changed nothing, at most ``SOLVER_ITERATIONS`` trips
(:func:`_entry_angle`), then integrates the Bekker normal stress, the
Janosi–Hanamoto shear and Ishigami's lateral shear over the front and rear regions with the same graded 24-node
Gauss–Legendre rules (:func:`_stress_integrals`).

Derivatives that JAX takes by automatic differentiation are written out by hand, with JAX's conventions at ties
(½/½ for max, min and clip, +1 for d|x|/dx at 0): ∂F_z/∂θ₁ for the entry-angle iteration (``jax.jvp`` there),
∂(F_z, F_DP, T, F_L)/∂(θ₁, s, β) of the integrals, dθ₁/ds = −(∂F_z/∂s)/(∂F_z/∂θ₁) of the implicit entry angle
(``jax.lax.custom_root``'s tangent), the chain through the soft clip, the slip, the slip angle and the blend
(``jax.jacfwd`` over each wheel's (ω, V_x, V_y)), the affine wheel kinematics and the rates (``jax.jacfwd`` of the
rates in z and in the wheel forces).

The controller (:func:`controller_step`): the body command (v_b ramped, ω_b in the turn window), eqs. (1)–(3) for
the wheel speeds and the PDW steering angle (IKC), and for VFC two ADRC loops (TD with fhan, order-1 or order-2
ESO with fal, NLSEF in its three forms, saturation with conditional integration) on the measured F_DP and F_L,
added to the weighted IKC feedforward; the switch ``use_vfc`` picks per rollout, as ``jnp.where`` does.

Every parameter (plant, sensor, controller) may be () or (B,), one value per rollout; the initial state unbatched
or (B, ...). While-loops with early exit are reproduced exactly: the entry-angle iteration runs pairs while any lane
still moves (a lane at its fixed point stays there, as under ``vmap``), the step's Newton solve runs while any
rollout is unfinished and updates only the unfinished ones (as ``vmap`` of ``lax.while_loop`` selects).

Only the random numbers differ from the JAX loop: NumPy's :class:`numpy.random.Generator` draws the per-rollout
force bias and the per-tick force noise instead of JAX's keys (the controller's initial measurement uses tick 0's
draw, as in the engine). With every sensor noise and bias at zero the two loops compute the same trajectory up to
floating-point rounding (``tests/test_bench_numpy_rover.py``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from jaxtrack.plants.rover import (
    _CORRECTION_TOLERANCE,
    FAST_STATES,
    NEWTON_TRIPS,
    SLIP_BOUNDS,
    SLIP_SOFT_BAND,
    STEP_LENGTH_GROWTH,
)
from jaxtrack.terramechanics import _GRADED_WEIGHTS, _GRADING, _MAX_STRESS_RATIO_BOUNDS, ENTRY_TOLERANCE_ULPS, \
    MAX_ENTRY_ANGLE, SOLVER_ITERATIONS

# --------------------------------------------------------------------------------------------------------------
# States


class RoverState(NamedTuple):
    """Batched :class:`jaxtrack.plants.rover.RoverState`: pose, body_velocity, wheel_speed, wheel_angle,
    motor_integral, lateral_slip (B, 3); steer_angle (B,); entry_angle (B, 3, 2), the entry-angle warm start."""

    pose: np.ndarray
    body_velocity: np.ndarray
    wheel_speed: np.ndarray
    wheel_angle: np.ndarray
    steer_angle: np.ndarray
    motor_integral: np.ndarray
    lateral_slip: np.ndarray
    entry_angle: np.ndarray


class RoverOutput(NamedTuple):
    """Batched :class:`jaxtrack.plants.rover.RoverOutput` ((B, 3) per wheel, (B,) f_in and T_in, (B, 2) specific
    force)."""

    drawbar_pull: np.ndarray
    lateral_force: np.ndarray
    soil_torque: np.ndarray
    motor_torque: np.ndarray
    slip: np.ndarray
    slip_angle: np.ndarray
    sinkage: np.ndarray
    load: np.ndarray
    internal_force: np.ndarray
    internal_torque: np.ndarray
    specific_force: np.ndarray
    unconverged: np.ndarray


class SensorState(NamedTuple):
    """force_bias: (B, 2) [N] per-rollout bias of (F_DP, F_L)."""

    force_bias: np.ndarray


class Measurement(NamedTuple):
    """Batched :class:`jaxtrack.plants.rover.RoverMeasurement`."""

    drawbar_pull: np.ndarray
    lateral_force: np.ndarray
    wheel_speed: np.ndarray
    steer_angle: np.ndarray


class ADRCState(NamedTuple):
    """Batched :class:`jaxtrack.controllers.adrc.ADRCState`: td (B, 2), eso (B, 3), error_sum, nlsef_output (B,)."""

    td: np.ndarray
    eso: np.ndarray
    error_sum: np.ndarray
    nlsef_output: np.ndarray


class VFCState(NamedTuple):
    """Batched :class:`jaxtrack.controllers.pdw.VFCState`."""

    drawbar_pull: ADRCState
    lateral_force: ADRCState


class Control(NamedTuple):
    """Batched :class:`jaxtrack.plants.rover.RoverControl`: wheel_speed (B, 3), steer_angle (B,)."""

    wheel_speed: np.ndarray
    steer_angle: np.ndarray


class LoopState(NamedTuple):
    """State of the NumPy loop between ticks."""

    plant: RoverState
    sensors: SensorState
    controller: VFCState
    plant_output: RoverOutput
    tick: int


class Trace(NamedTuple):
    """What ``rollout(record=True)`` returns: plant pose, body_velocity, wheel_speed (N + 1, B, 3) and steer_angle
    (N + 1, B) at t_0 ... t_N; the commands (N, B, 3), (N, B) and the averaged PDW forces (N, B, 3) of each tick."""

    pose: np.ndarray
    body_velocity: np.ndarray
    wheel_speed: np.ndarray
    steer_angle: np.ndarray
    wheel_speed_command: np.ndarray
    steer_command: np.ndarray
    drawbar_pull: np.ndarray
    lateral_force: np.ndarray


# --------------------------------------------------------------------------------------------------------------
# Parameters


def _up(value, dims: int):
    """``value`` () or (B,) with ``dims`` trailing unit axes, to broadcast against (B, ...) arrays."""
    return np.reshape(value, np.shape(value) + (1,) * dims)


def _leaf(value, dtype, batch):
    array = np.asarray(value)
    array = array.astype(dtype) if np.issubdtype(array.dtype, np.floating) else array
    if array.shape not in ((), (batch,)):
        raise ValueError(f"parameter of shape {array.shape}: expected () or ({batch},)")
    return array


class PlantConstants:
    """:class:`jaxtrack.plants.rover.RoverParams` as NumPy arrays of ``dtype``, each () or (B,); the soil's at the
    shape of the wheel model's lanes (B, wheel, direction) and of its quadrature nodes."""

    def __init__(self, params, dtype, batch: int):
        self.dtype = np.dtype(dtype)
        for name in params._fields:
            if name != "soil":
                setattr(self, name, _leaf(getattr(params, name), self.dtype, batch))
        soil = params.soil
        lane = {name: _up(_leaf(getattr(soil, name), self.dtype, batch), 2) for name in soil._fields}
        self.soil = type(soil)(**lane)  # (B|1, 1, 1): lanes (B, 3 wheels, 2 directions)
        self.radius_lane, self.width_lane = _up(self.wheel_radius, 2), _up(self.wheel_width, 2)
        ratio = self.soil.rear_ratio
        positive = ratio > 0
        self.exit_root = np.where(positive, np.sqrt(np.where(positive, ratio, 1.0)), 0.0).astype(self.dtype)
        self.lateral_modulus = np.where(self.soil.K_y > 0, self.soil.K_y, self.soil.K)
        self.tan_phi = np.tan(self.soil.phi)
        self.grading = _GRADING.astype(self.dtype)
        self.weights = _GRADED_WEIGHTS.astype(self.dtype)
        self.tiny = np.finfo(self.dtype).tiny
        self.scale = _CORRECTION_TOLERANCE.astype(self.dtype)
        eps_ratio = np.sqrt(np.finfo(self.dtype).eps / np.finfo(np.float32).eps).astype(self.dtype)
        self.tolerance = self.scale * eps_ratio


class ControllerConstants:
    """:class:`jaxtrack.controllers.pdw_switch.SwitchedParams` as NumPy arrays (floats in ``dtype``, the ADRC int codes
    as they are), each () or (B,)."""

    def __init__(self, params, dtype, batch: int):
        def convert(tree):
            return type(tree)(*(_leaf(value, dtype, batch) for value in tree))

        vfc = params.vfc
        self.command = convert(vfc.command)
        self.drawbar_pull = convert(vfc.drawbar_pull)
        self.lateral_force = convert(vfc.lateral_force)
        for name in ("speed_feedforward", "steer_feedforward", "drawbar_pull_reference", "lateral_force_reference"):
            setattr(self, name, _leaf(getattr(vfc, name), dtype, batch))
        self.use_vfc = _leaf(params.use_vfc, dtype, batch)


# --------------------------------------------------------------------------------------------------------------
# JAX's derivative conventions


def _max_gate(x, other, result):
    """d max(x, other)/dx as JAX takes it: 1 where x is the maximum alone, ½ at a tie, 0 otherwise."""
    kind = np.result_type(result).type
    return np.where(x == result, kind(1), kind(0)) / np.where(other == result, kind(2), kind(1))


def _clip_slope(x, low, high):
    """d clip(x, low, high)/dx of ``jnp.clip`` (maximum with low, then minimum with high; ties ½)."""
    raised = np.maximum(low, x)
    clipped = np.minimum(high, raised)
    return _max_gate(x, low, raised) * _max_gate(raised, high, clipped)


def _sign_of(x):
    """d|x|/dx of JAX: +1 for x ≥ 0, −1 otherwise (also the sign factors of ``pdw.inverse_kinematics``)."""
    kind = np.result_type(x).type
    return np.where(x >= 0, kind(1), kind(-1))


def _odd_janosi(displacement, modulus):
    """sign(j)(1 − e^(−|j|/K)) and its derivative in j, (e^(−|j|/K)) / K (``terramechanics._odd_janosi``)."""
    positive = displacement >= 0
    magnitude = np.where(positive, displacement, -displacement)
    decay = np.expm1(-magnitude / modulus)
    return np.where(positive, -decay, decay), (decay + 1.0) / modulus


# --------------------------------------------------------------------------------------------------------------
# The Wong–Reece wheel (jaxtrack.terramechanics), over lanes (B, 3 wheels, 2 directions) and nodes


class _SlipTerms(NamedTuple):
    """What depends on the slip only (lanes): n, K_s r^n, θ_m/θ₁, v_x/(rω), and their derivatives in s."""

    exponent: np.ndarray
    stiffness: np.ndarray
    ratio: np.ndarray
    speed_ratio: np.ndarray
    exponent_s: np.ndarray
    stiffness_s: np.ndarray
    ratio_s: np.ndarray
    speed_ratio_s: np.ndarray


def _slip_terms(c: PlantConstants, slip) -> _SlipTerms:
    soil = c.soil
    exponent = soil.n + soil.n1 * np.abs(slip)
    exponent_s = soil.n1 * _sign_of(slip)
    power = c.radius_lane**exponent
    modulus = soil.k_c / c.width_lane + soil.k_phi
    stiffness = modulus * power
    stiffness_s = modulus * (exponent_s * (np.log(c.radius_lane) * power))
    low, high = _MAX_STRESS_RATIO_BOUNDS
    raw = soil.c1 + soil.c2 * slip
    ratio = np.minimum(high, np.maximum(low, raw))
    ratio_s = soil.c2 * _clip_slope(raw, low, high)
    driving = slip >= 0
    skid = np.where(driving, 1.0, 1.0 + slip)
    speed_ratio = np.where(driving, 1.0 - slip, 1.0 / skid)
    speed_ratio_s = np.where(driving, -1.0, -1.0 / (skid * skid))
    return _SlipTerms(exponent, stiffness, ratio, speed_ratio, exponent_s, stiffness_s, ratio_s, speed_ratio_s)


def _bekker_entry_angle(c: PlantConstants, terms: _SlipTerms, load):
    """Bekker's static sinkage as the entry-angle guess (``terramechanics._bekker_entry_angle``)."""
    soil, radius, width = c.soil, c.radius_lane, c.width_lane
    exponent = terms.exponent
    stiffness = np.maximum(soil.k_c / width + soil.k_phi, 1e-12)
    base = 3.0 * load / ((3.0 - exponent) * width * stiffness * np.sqrt(2.0 * radius))
    sinkage = base ** (2.0 / (2.0 * exponent + 1.0))
    half = np.sqrt(np.clip(sinkage / (2.0 * radius), 0.0, 0.5))
    return np.clip(2.0 * np.arcsin(half), 1e-4, 0.95 * MAX_ENTRY_ANGLE)


class _Integrals(NamedTuple):
    """(F_z, F_DP, T, F_y) of the stress integrals and, where asked for, their derivatives in θ₁ (``_t``), in s
    (``_s``) and F_y's in β (``lateral_b``)."""

    vertical: np.ndarray
    drawbar_pull: Any = None
    torque: Any = None
    lateral: Any = None
    vertical_t: Any = None
    drawbar_pull_t: Any = None
    torque_t: Any = None
    lateral_t: Any = None
    vertical_s: Any = None
    drawbar_pull_s: Any = None
    torque_s: Any = None
    lateral_s: Any = None
    lateral_b: Any = None


def _sum(x):
    return np.sum(x, axis=-1)


def _stress_integrals(c: PlantConstants, terms: _SlipTerms, theta1, tan_beta=None, mode: str = "all"):
    """``terramechanics.contact_forces`` at entry angles ``theta1`` (lanes), node by node.

    mode ``"vertical"``: F_z and ∂F_z/∂θ₁ (the entry-angle iteration); ``"values"``: the four integrals at
    ``tan_beta``; ``"all"``: the four integrals with their derivatives in θ₁, s and β.
    """
    soil, radius, G, W = c.soil, c.radius_lane, c.grading, c.weights
    want_t = mode in ("vertical", "all")
    want_s = mode == "all"
    full = mode != "vertical"
    up = lambda x: x[..., None]  # noqa: E731  lanes → nodes
    cat = lambda a, b: np.concatenate([a, b], axis=-1)  # noqa: E731  front nodes, rear nodes

    ratio = terms.ratio
    theta_m = ratio * theta1
    half_entry = 0.5 * theta1
    arg = c.exit_root * np.sin(half_entry)
    theta2 = -2.0 * np.arcsin(arg)
    front_span = theta1 - theta_m
    rear_span = theta_m - theta2
    offset = up(front_span) * G
    theta_rear = up(theta2) + up(rear_span) * G
    theta = cat(up(theta1) - offset, theta_rear)
    weight = cat(up(front_span) * W, up(rear_span) * W)
    half = 0.5 * offset
    sin_a, sin_b = np.sin(up(theta1) - half), np.sin(half)
    raw_gap = 2.0 * sin_a * sin_b
    gap = np.maximum(raw_gap, c.tiny)
    exponent = up(terms.exponent)
    gap_power = gap**exponent
    normal_front = up(terms.stiffness) * gap_power
    normal = cat(normal_front, normal_front)
    cos_a = np.cos(up(theta1) - half)
    sin_rear = np.sin(theta_rear)
    travelled = cat(offset, up(theta1) - theta_rear)
    sine_gap = cat(2.0 * cos_a * sin_b, up(np.sin(theta1)) - sin_rear)
    speed_ratio = up(terms.speed_ratio)
    displacement = up(radius) * (travelled - speed_ratio * sine_gap)
    tan_phi = up(c.tan_phi)
    strength = up(soil.c) + normal * tan_phi
    janosi, janosi_slope = _odd_janosi(displacement, up(soil.K))
    shear = strength * janosi
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    area = c.radius_lane * c.width_lane
    vertical_terms = normal * cos_t + shear * sin_t
    result = dict(vertical=area * _sum(weight * vertical_terms))
    if full:
        tan_b = up(tan_beta)
        lateral_displacement = up(radius) * travelled * tan_b * speed_ratio
        lateral_janosi, lateral_slope = _odd_janosi(lateral_displacement, up(c.lateral_modulus))
        lateral_shear = strength * lateral_janosi
        drawbar_terms = shear * cos_t - normal * sin_t
        result.update(
            drawbar_pull=area * _sum(weight * drawbar_terms),
            torque=area * radius * _sum(weight * shear),
            lateral=-area * _sum(weight * lateral_shear),
        )
    gate = _max_gate(raw_gap, c.tiny, gap)
    power_slope = exponent * gap**(exponent - 1.0)
    cos_b = np.cos(half)
    cos_rear = np.cos(theta_rear)

    def derivative(theta1_d, theta_m_d, theta2_d, stiffness_d, exponent_d, speed_ratio_d, suffix):
        """Tangents of every integral along (dθ₁, dθ_m, dθ₂) and (dK_s r^n, dn, d v_x/(rω)) (lanes)."""
        front_span_d = theta1_d - theta_m_d
        rear_span_d = theta_m_d - theta2_d
        offset_d = up(front_span_d) * G
        theta_rear_d = up(theta2_d) + up(rear_span_d) * G
        theta_d = cat(up(theta1_d) - offset_d, theta_rear_d)
        weight_d = cat(up(front_span_d) * W, up(rear_span_d) * W)
        half_d = 0.5 * offset_d
        inner_d = up(theta1_d) - half_d  # d(θ₁ − δ/2)
        gap_d = gate * (2.0 * (cos_a * inner_d * sin_b + sin_a * cos_b * half_d))
        normal_front_d = up(terms.stiffness) * (power_slope * gap_d)
        if stiffness_d is not None:
            normal_front_d = normal_front_d + up(stiffness_d) * gap_power + up(terms.stiffness) * (
                np.log(gap) * gap_power * up(exponent_d)
            )
        normal_d = cat(normal_front_d, normal_front_d)
        travelled_d = cat(offset_d, up(theta1_d) - theta_rear_d)
        sine_gap_d = cat(
            2.0 * (-sin_a * inner_d * sin_b + cos_a * cos_b * half_d),
            up(np.cos(theta1) * theta1_d) - cos_rear * theta_rear_d,
        )
        rate_d = speed_ratio * sine_gap_d
        if speed_ratio_d is not None:
            rate_d = rate_d + up(speed_ratio_d) * sine_gap
        displacement_d = up(radius) * (travelled_d - rate_d)
        strength_d = normal_d * tan_phi
        shear_d = strength_d * janosi + strength * (janosi_slope * displacement_d)
        out = {
            "vertical_" + suffix: area * _sum(
                weight_d * vertical_terms
                + weight * (normal_d * cos_t - normal * sin_t * theta_d + shear_d * sin_t + shear * cos_t * theta_d)
            )
        }
        if full:
            out["drawbar_pull_" + suffix] = area * _sum(
                weight_d * drawbar_terms
                + weight * (shear_d * cos_t - shear * sin_t * theta_d - normal_d * sin_t - normal * cos_t * theta_d)
            )
            out["torque_" + suffix] = area * radius * _sum(weight_d * shear + weight * shear_d)
            lateral_displacement_d = up(radius) * travelled_d * tan_b * speed_ratio
            if speed_ratio_d is not None:
                lateral_displacement_d = lateral_displacement_d + up(radius) * travelled * tan_b * up(speed_ratio_d)
            lateral_shear_d = strength_d * lateral_janosi + strength * (lateral_slope * lateral_displacement_d)
            out["lateral_" + suffix] = -area * _sum(weight_d * lateral_shear + weight * lateral_shear_d)
        return out

    if want_t:
        # θ₁ direction: dθ_m = θ_m/θ₁ dθ₁, dθ₂ = −2 √λ cos(θ₁/2)/2 / √(1 − (√λ sin(θ₁/2))²) dθ₁.
        one = np.ones_like(theta1)
        theta2_t = -2.0 * (c.exit_root * (np.cos(half_entry) * 0.5)) / np.sqrt(1.0 - arg * arg)
        result.update(derivative(one, ratio * one, theta2_t, None, None, None, "t"))
    if want_s:
        zero = np.zeros_like(theta1)
        result.update(derivative(zero, terms.ratio_s * theta1, zero, terms.stiffness_s, terms.exponent_s,
                                 terms.speed_ratio_s, "s"))
        lateral_displacement_b = up(radius) * travelled * (up(1.0 + tan_beta * tan_beta)) * speed_ratio
        result["lateral_b"] = -area * _sum(weight * (strength * (lateral_slope * lateral_displacement_b)))
    return _Integrals(**result)


def _entry_angle(c: PlantConstants, terms: _SlipTerms, load, guess=None):
    """θ₁ with F_z(θ₁) = N (``terramechanics.entry_angle``): the safeguarded Newton iteration in pairs of trips, each
    lane frozen after a Newton step of at most ``ENTRY_TOLERANCE_ULPS`` ulps of θ₁ or a pair that left it unchanged;
    the pairs stop once every lane has stopped, at most ``SOLVER_ITERATIONS`` trips. Started from ``guess`` where it
    is finite and positive (a warm start), else from Bekker's static sinkage."""
    x = _bekker_entry_angle(c, terms, load)
    if guess is not None:
        x = np.where(np.isfinite(guess) & (guess > 0), np.minimum(guess, MAX_ENTRY_ANGLE), x).astype(x.dtype)
    lower, upper = np.zeros_like(x), np.full_like(x, MAX_ENTRY_ANGLE)
    done = np.zeros(x.shape, bool)
    tolerance_factor = ENTRY_TOLERANCE_ULPS * np.finfo(x.dtype).eps
    tiny = np.finfo(x.dtype).tiny

    def trip(x, lower, upper, done):
        integrals = _stress_integrals(c, terms, x, mode="vertical")
        value, slope = integrals.vertical - load, integrals.vertical_t
        below = value < 0
        lower = np.where(below, x, lower)
        upper = np.where(below, upper, x)
        newton = x - value / slope
        inside = (slope > 0) & (newton >= lower) & (newton <= upper)
        new = np.where(inside, newton, 0.5 * (lower + upper))
        converged = inside & (np.abs(newton - x) <= tolerance_factor * np.maximum(np.abs(newton), tiny))
        return np.where(done, x, new), lower, upper, done | converged

    count = 0
    while count < SOLVER_ITERATIONS:
        new = trip(*trip(x, lower, upper, done))
        unchanged = (new[0] == x) & (new[1] == lower) & (new[2] == upper)
        x, lower, upper, done = new[0], new[1], new[2], new[3] | unchanged
        count += 2
        if done.all():
            break
    return x


class _WheelForces(NamedTuple):
    """``terramechanics.wheel_forces`` on lanes: F_DP, T, F_L, sinkage and, with derivatives, their partials in the
    slip (entry angle implicit) and in β."""

    drawbar_pull: np.ndarray
    torque: np.ndarray
    lateral: np.ndarray
    sinkage: np.ndarray
    drawbar_pull_s: Any = None
    torque_s: Any = None
    lateral_s: Any = None
    sinkage_s: Any = None
    lateral_b: Any = None
    entry_angle: Any = None  # θ₁, where a warm-started solve at a nearby point may begin


def _wheel_forces(c: PlantConstants, load, slip, tan_beta, derivatives: bool, entry_guess=None) -> _WheelForces:
    terms = _slip_terms(c, slip)
    theta1 = _entry_angle(c, terms, load, entry_guess)
    integrals = _stress_integrals(c, terms, theta1, tan_beta, "all" if derivatives else "values")
    half = np.sin(0.5 * theta1)
    sinkage = 2.0 * c.radius_lane * half**2
    if not derivatives:
        return _WheelForces(integrals.drawbar_pull, integrals.torque, integrals.lateral, sinkage, entry_angle=theta1)
    theta1_s = -(integrals.vertical_s / integrals.vertical_t)  # the implicit function theorem on F_z(θ₁, s) = N
    return _WheelForces(
        integrals.drawbar_pull, integrals.torque, integrals.lateral, sinkage,
        integrals.drawbar_pull_s + integrals.drawbar_pull_t * theta1_s,
        integrals.torque_s + integrals.torque_t * theta1_s,
        integrals.lateral_s + integrals.lateral_t * theta1_s,
        2.0 * c.radius_lane * (2.0 * half * (np.cos(0.5 * theta1) * 0.5)) * theta1_s,
        integrals.lateral_b,
        theta1,
    )


def _soft_clip_slip(slip):
    """``rover._soft_clip_slip`` and its slope."""
    low, high = SLIP_BOUNDS
    band = SLIP_SOFT_BAND
    lower_join, upper_join = low + band, high - band
    below = slip < lower_join
    above = slip > upper_join
    lower = np.exp((np.where(below, slip, lower_join) - lower_join) / band)
    upper = np.exp((upper_join - np.where(above, slip, upper_join)) / band)
    value = np.where(below, low + band * lower, np.where(above, high - band * upper, slip))
    return value, np.where(below, lower, np.where(above, upper, 1.0))


def lateral_slip_in_effect(c: PlantConstants, wheel_speed, longitudinal, lateral, previous, interval,
                           derivatives: bool = False):
    """tan β in effect (B, 3) (``rover.lateral_slip_in_effect``): the steady V_y/√(V_x² + ε²) for σ = 0, else relaxed
    from ``previous`` (B, 3) over ``interval`` [s] by backward Euler at these velocities; with ``derivatives`` also
    its tangents (B, 3, 3) along (ω, V_x, V_y)."""
    floor = _up(c.slip_velocity_floor, 1)
    radius = _up(c.wheel_radius, 1)
    length = _up(c.lateral_relaxation_length, 1)
    rho = np.sqrt(longitudinal**2 + floor**2)
    steady = lateral / rho
    relaxing = length > 0
    rim = radius * wheel_speed
    rim_speed = np.sqrt(rim**2 + floor**2)
    travel = interval * rim_speed
    denominator = np.where(relaxing, length + travel, 1.0)
    slip = np.where(relaxing, (length * previous + travel * steady) / denominator, steady)
    if not derivatives:
        return slip
    zeros = np.zeros_like(rim)
    d_steady = np.stack([zeros, -(lateral * (longitudinal / rho)) / rho**2, 1.0 / rho + zeros], axis=-1)
    d_travel = np.stack([interval * radius * rim / rim_speed + zeros, zeros, zeros], axis=-1)
    weight = np.where(relaxing, travel / denominator, 1.0)[..., None]
    lag = np.where(relaxing, length * (steady - previous) / denominator**2, 0.0)[..., None]
    return slip, weight * d_steady + lag * d_travel


def wheel_contact(c: PlantConstants, load, wheel_speed, longitudinal, lateral, derivatives: bool = False,
                  entry_guess=None, previous_slip=None, interval=0.0):
    """The contacts of the three wheels (``rover.wheel_contact``): (B, 3, 6) = (F_DP, F_L, T, slip, β, sinkage) and,
    with ``derivatives``, their Jacobian (B, 3, 6, 3) in (ω, V_x, V_y) and the entry angles (B, 3, 2) of the
    forward and reverse geometries. Inputs (B, 3); ``entry_guess`` (B, 3, 2) starts the entry-angle solves (None:
    Bekker's guess); β = arctan of :func:`lateral_slip_in_effect` from ``previous_slip`` (B, 3) over ``interval``
    (None: zeros, for σ = 0 unused)."""
    floor = _up(c.slip_velocity_floor, 1)
    radius = _up(c.wheel_radius, 1)
    rim = radius * wheel_speed
    abs_rim, abs_vx = np.abs(rim), np.abs(longitudinal)
    larger = np.maximum(abs_rim, abs_vx)
    denominator = np.maximum(larger, floor)
    difference = rim - longitudinal
    slip = difference / denominator
    slips, clip_slope = _soft_clip_slip(np.stack([slip, -slip], axis=-1))
    if previous_slip is None:
        previous_slip = np.zeros_like(rim)
    ratio, d_ratio = lateral_slip_in_effect(c, wheel_speed, longitudinal, lateral, previous_slip, interval, True)
    slip_angle = np.arctan(ratio)
    tan_beta = np.tan(slip_angle)[..., None]
    forces = _wheel_forces(c, load[..., None], slips, tan_beta, derivatives, entry_guess)
    scale = _up(c.rest_velocity_scale, 1)
    blend = np.tanh(longitudinal / scale)
    forward = 0.5 * (1.0 + blend)
    backward = 1.0 - forward
    reverse = forward - 1.0

    def mix(values, second):
        return forward * values[..., 0] + second * values[..., 1]

    contact = np.stack(
        [mix(forces.drawbar_pull, reverse), mix(forces.lateral, backward), mix(forces.torque, reverse),
         mix(slips, backward), slip_angle, mix(forces.sinkage, backward)], axis=-1,
    )
    if not derivatives:
        return contact
    # Tangents along (ω, V_x, V_y) (last axis).
    zeros = np.zeros_like(rim)
    gate = _max_gate(larger, floor, denominator)
    d_larger_rim, d_larger_vx = _max_gate(abs_rim, abs_vx, larger), _max_gate(abs_vx, abs_rim, larger)
    d_den = np.stack([gate * d_larger_rim * _sign_of(rim) * radius, gate * d_larger_vx * _sign_of(longitudinal),
                      zeros], axis=-1)
    d_difference = np.stack([radius + zeros, -1.0 + zeros, zeros], axis=-1)
    d_slip = d_difference / denominator[..., None] - (difference / denominator**2)[..., None] * d_den
    d_slips = (clip_slope * np.array([1.0, -1.0], c.dtype))[..., None] * d_slip[..., None, :]  # (B, 3, 2, 3)
    d_angle = d_ratio / (1.0 + ratio * ratio)[..., None]  # (B, 3, 3)
    d_forward = np.stack([zeros, 0.5 * ((1.0 - blend * blend) / scale) + zeros, zeros], axis=-1)

    def tangent(values_s, values_b=None):
        out = values_s[..., None] * d_slips
        if values_b is not None:
            out = out + values_b[..., None] * d_angle[..., None, :]
        return out

    def mix_d(values, d_values, sign):
        """d(w a + (±(1 − w) or (w − 1)) b) with a, b the two directions' values."""
        return (d_forward * (values[..., 0] + sign * values[..., 1])[..., None] + forward[..., None] * d_values[..., 0, :]
                + (reverse if sign > 0 else backward)[..., None] * d_values[..., 1, :])

    jacobian = np.stack(
        [
            mix_d(forces.drawbar_pull, tangent(forces.drawbar_pull_s), 1.0),
            mix_d(forces.lateral, tangent(forces.lateral_s, forces.lateral_b), -1.0),
            mix_d(forces.torque, tangent(forces.torque_s), 1.0),
            mix_d(slips, d_slips, -1.0),
            d_angle,
            mix_d(forces.sinkage, tangent(forces.sinkage_s), -1.0),
        ],
        axis=-2,
    )
    return contact, jacobian, forces.entry_angle


# --------------------------------------------------------------------------------------------------------------
# The rover's geometry, rates and step (jaxtrack.plants.rover)


class _Frozen(NamedTuple):
    """What one step holds: loads (B, 3), steering angle, rate, heading (B,), commands (B, 3), the lateral slips at
    the step's start (B, 3) and the interval they relax over [s]; and the geometry at the steering angle: wheel
    positions x, y (B, 3) and the wheel headings' cos, sin (B, 3)."""

    loads: np.ndarray
    steer_angle: np.ndarray
    steer_rate: np.ndarray
    heading: np.ndarray
    command: np.ndarray
    lateral_slip: np.ndarray
    interval: Any
    x: np.ndarray
    y: np.ndarray
    cos_h: np.ndarray
    sin_h: np.ndarray


def wheel_positions(c: PlantConstants, steer_angle):
    """(x, y) (B, 3) each: wheel-centre positions in the body frame (``rover.wheel_positions``)."""
    ahead = c.wheelbase - c.caster_offset - c.steer_axis_offset
    rear_x = -c.steer_axis_offset - c.caster_offset * np.cos(steer_angle)
    rear_y = -c.caster_offset * np.sin(steer_angle)
    shape = np.shape(steer_angle)
    x = np.stack([np.broadcast_to(ahead, shape), np.broadcast_to(ahead, shape), rear_x], axis=-1)
    y = np.stack([np.broadcast_to(c.half_track, shape), np.broadcast_to(-c.half_track, shape), rear_y], axis=-1)
    return x, y


def in_plane_gravity(c: PlantConstants, heading):
    scale = -c.gravity * np.sin(c.slope)
    return scale * np.cos(heading), -scale * np.sin(heading)


def wheel_loads(c: PlantConstants, heading, steer_angle):
    """(B, 3) static loads (``rover.wheel_loads``)."""
    x, y = wheel_positions(c, steer_angle)
    ahead, rear_x, rear_y = x[:, 0], x[:, 2], y[:, 2]
    g_x, g_y = in_plane_gravity(c, heading)
    normal = c.mass * c.gravity * np.cos(c.slope)
    rear = (ahead * normal - c.cg_height * c.mass * g_x) / (ahead - rear_x)
    front = normal - rear
    difference = (c.cg_height * c.mass * g_y - rear_y * rear) / c.half_track
    return np.stack([0.5 * (front + difference), 0.5 * (front - difference), rear], axis=-1)


def _frozen(c: PlantConstants, loads, steer_angle, steer_rate, heading, command, lateral_slip, interval) -> _Frozen:
    x, y = wheel_positions(c, steer_angle)
    zero = np.zeros_like(steer_angle)
    headings = np.stack([zero, zero, steer_angle], axis=-1)
    return _Frozen(loads, steer_angle, steer_rate, heading, command, lateral_slip, interval, x, y, np.cos(headings),
                   np.sin(headings))


def _kinematics(c: PlantConstants, f: _Frozen, fast):
    """Each wheel's (ω, V_x, V_y) (B, 3) (``rover._wheel_kinematics``)."""
    u, v, yaw_rate = fast[:, 0:1], fast[:, 1:2], fast[:, 2:3]
    body_vx = u - yaw_rate * f.y
    body_vy = v + yaw_rate * f.x
    longitudinal = f.cos_h * body_vx + f.sin_h * body_vy
    swing = np.stack([np.zeros_like(f.steer_rate), np.zeros_like(f.steer_rate),
                      -c.caster_offset * f.steer_rate], axis=-1)
    lateral = -f.sin_h * body_vx + f.cos_h * body_vy + swing
    return fast[:, 3:6], longitudinal, lateral


def _kinematics_jacobian(f: _Frozen, dtype):
    """(B, 3, 3, 9): ∂(ω, V_x, V_y)/∂z of each wheel (affine kinematics)."""
    batch = f.x.shape[0]
    jac = np.zeros((batch, 3, 3, FAST_STATES), dtype)
    for i in range(3):
        jac[:, i, 0, 3 + i] = 1.0
    jac[:, :, 1, 0], jac[:, :, 1, 1] = f.cos_h, f.sin_h
    jac[:, :, 1, 2] = f.cos_h * -f.y + f.sin_h * f.x
    jac[:, :, 2, 0], jac[:, :, 2, 1] = -f.sin_h, f.cos_h
    jac[:, :, 2, 2] = -f.sin_h * -f.y + f.cos_h * f.x
    return jac


def _rates(c: PlantConstants, f: _Frozen, fast, forces):
    """d/dt of z (B, 9) given the wheel forces (B, 3, 3) (wheels; F_DP, F_L, T), and what the Jacobian needs:
    the motor torques, their clip slopes and the winding-up mask (B, 3) (``rover._fast_rates``)."""
    u, v, yaw_rate = fast[:, 0], fast[:, 1], fast[:, 2]
    wheel_speed, integral = fast[:, 3:6], fast[:, 6:9]
    drawbar_pull, lateral_force, soil_torque = forces[..., 0], forces[..., 1], forces[..., 2]
    force_x = drawbar_pull * f.cos_h - lateral_force * f.sin_h
    force_y = drawbar_pull * f.sin_h + lateral_force * f.cos_h
    g_x, g_y = in_plane_gravity(c, f.heading)
    moment = np.sum(f.x * force_y - f.y * force_x, axis=-1)
    acceleration = np.stack(
        [np.sum(force_x, axis=-1) / c.mass + g_x + v * yaw_rate,
         np.sum(force_y, axis=-1) / c.mass + g_y - u * yaw_rate,
         moment / c.yaw_inertia], axis=-1,
    )
    limit = _up(c.motor_torque_limit, 1)
    error = f.command - wheel_speed
    unsaturated = _up(c.motor_kp, 1) * error + _up(c.motor_ki, 1) * integral
    torque = np.minimum(limit, np.maximum(-limit, unsaturated))
    spin = (torque - soil_torque) / _up(c.wheel_inertia, 1)
    winding_up = (np.abs(unsaturated) > limit) & (np.sign(error) == np.sign(unsaturated))
    integral_rate = np.where(winding_up, 0.0, error)
    rates = np.concatenate([acceleration, spin, integral_rate], axis=-1)
    return rates, torque, _clip_slope(unsaturated, -limit, limit), winding_up


class _Contact(NamedTuple):
    """The contact a step reports (``rover._StepContact``), batched: forces (B, 9) = (F_DP, F_L, T) of the three
    wheels; slip, slip_angle, sinkage, motor_torque (B, 3)."""

    forces: np.ndarray
    slip: np.ndarray
    slip_angle: np.ndarray
    sinkage: np.ndarray
    motor_torque: np.ndarray


def _linearise(c: PlantConstants, f: _Frozen, fast, dt, point, entry_guess=None):
    """Residual r = z − z₀ − h f(z) (B, 9), its Jacobian (B, 9, 9), the contact, its Jacobian and the entry angles
    (B, 3, 2), the entry-angle solves started from ``entry_guess`` (``_linearise_step``)."""
    dtype = c.dtype
    omega, longitudinal, lateral = _kinematics(c, f, point)
    wheel, wheel_k, entry = wheel_contact(c, f.loads, omega, longitudinal, lateral, True, entry_guess, f.lateral_slip,
                                          f.interval)
    wheel_z = wheel_k @ _kinematics_jacobian(f, dtype)  # (B, 3, 6, 9)
    rates, torque, torque_slope, winding_up = _rates(c, f, point, wheel[..., :3])
    drawbar_z, lateral_z, torque_z = wheel_z[:, :, 0], wheel_z[:, :, 1], wheel_z[:, :, 2]
    cos_h, sin_h = f.cos_h[..., None], f.sin_h[..., None]
    force_x_z = drawbar_z * cos_h - lateral_z * sin_h
    force_y_z = drawbar_z * sin_h + lateral_z * cos_h
    u, v, yaw_rate = point[:, 0], point[:, 1], point[:, 2]
    rate_jacobian = np.zeros(point.shape + (FAST_STATES,), dtype)
    rate_jacobian[:, 0] = np.sum(force_x_z, axis=1) / _up(c.mass, 1)
    rate_jacobian[:, 0, 1] += yaw_rate
    rate_jacobian[:, 0, 2] += v
    rate_jacobian[:, 1] = np.sum(force_y_z, axis=1) / _up(c.mass, 1)
    rate_jacobian[:, 1, 0] -= yaw_rate
    rate_jacobian[:, 1, 2] -= u
    rate_jacobian[:, 2] = np.sum(f.x[..., None] * force_y_z - f.y[..., None] * force_x_z, axis=1) / _up(
        c.yaw_inertia, 1
    )
    motor_jacobian = np.zeros((point.shape[0], 3, FAST_STATES), dtype)
    for i in range(3):
        motor_jacobian[:, i, 3 + i] = torque_slope[:, i] * -c.motor_kp
        motor_jacobian[:, i, 6 + i] = torque_slope[:, i] * c.motor_ki
        rate_jacobian[:, 6 + i, 3 + i] = np.where(winding_up[:, i], 0.0, -1.0)
    rate_jacobian[:, 3:6] = (motor_jacobian - torque_z) / _up(c.wheel_inertia, 2)
    value = point - fast - dt * rates
    jacobian = np.eye(FAST_STATES, dtype=dtype) - dt * rate_jacobian
    forces = np.swapaxes(wheel[..., :3], 1, 2).reshape(-1, 9)
    contact = _Contact(forces, wheel[..., 3], wheel[..., 4], wheel[..., 5], torque)
    contact_jacobian = _Contact(
        np.swapaxes(wheel_z[:, :, :3], 1, 2).reshape(-1, 9, FAST_STATES), wheel_z[:, :, 3], wheel_z[:, :, 4],
        wheel_z[:, :, 5], motor_jacobian,
    )
    return value, jacobian, contact, contact_jacobian, entry


def _pick(mask, new, old):
    """``jnp.where`` of a (B,) mask over (B, ...) leaves."""
    return np.where(mask.reshape(mask.shape + (1,) * (np.ndim(new) - 1)), new, old)


def _pick_contact(mask, new: _Contact, old: _Contact) -> _Contact:
    return _Contact(*(_pick(mask, a, b) for a, b in zip(new, old)))


class _NewtonCarry(NamedTuple):
    point: np.ndarray
    merit: np.ndarray
    direction: np.ndarray
    contact: _Contact
    next_contact: _Contact
    first_step: np.ndarray
    first_contact: _Contact
    accepted: np.ndarray
    length: np.ndarray
    trips: np.ndarray
    converged: np.ndarray
    entry: np.ndarray  # (B, 3, 2) entry angles of the last linearisation (``rover._newton``'s warm start)


def _newton(c: PlantConstants, linearise, guess, entry_start):
    """Backward-Euler root by Newton's method with a backtracking line search (``rover._newton``, including its warm
    start of each linearisation's entry-angle solves at the last one's angles, the first at ``entry_start``, the
    previous step's): runs while any rollout is unfinished; the finished ones keep their values. Returns the point,
    the contact, the converged flags and the last linearisation's entry angles (B, 3, 2)."""
    scale, tolerance = c.scale, c.tolerance
    batch, dtype = guess.shape[0], guess.dtype

    def evaluate(point, entry_guess):
        value, jacobian, contact, contact_jacobian, entry = linearise(point, entry_guess)
        direction = -np.linalg.solve(jacobian, value[..., None])[..., 0]
        next_contact = _Contact(*(x + (j @ direction[:, :, None])[..., 0] for x, j in zip(contact, contact_jacobian)))
        return np.sum((value / scale) ** 2, axis=-1), direction, contact, next_contact, entry

    zeros = _Contact(np.zeros((batch, 9), dtype), *(np.zeros((batch, 3), dtype) for _ in range(4)))
    carry = _NewtonCarry(guess, np.full(batch, np.inf, dtype), np.zeros_like(guess), zeros, zeros, guess, zeros,
                         np.zeros(batch, np.int32), np.zeros(batch, dtype), np.zeros(batch, np.int32),
                         np.zeros(batch, bool), np.asarray(entry_start, dtype))
    while True:
        active = ~carry.converged & (carry.trips < NEWTON_TRIPS)
        if not active.any():
            break
        length = carry.length
        trial = carry.point + length[:, None] * carry.direction
        merit, direction, contact, next_contact, entry = evaluate(trial, carry.entry)
        accept = merit <= (1.0 - 2e-4 * length) * carry.merit  # False for NaN
        quadratic = carry.merit * length**2 / (merit - carry.merit + 2.0 * carry.merit * length)
        shorter = np.minimum(0.5 * length, np.maximum(0.01 * length, np.where(np.isfinite(quadratic), quadratic, 0.0)))
        first = carry.trips == 0
        new = _NewtonCarry(
            point=_pick(accept, trial, carry.point),
            merit=_pick(accept, merit, carry.merit),
            direction=_pick(accept, direction, carry.direction),
            contact=_pick_contact(accept, contact, carry.contact),
            next_contact=_pick_contact(accept, next_contact, carry.next_contact),
            first_step=_pick(first, trial + direction, carry.first_step),
            first_contact=_pick_contact(first, next_contact, carry.first_contact),
            accepted=carry.accepted + accept.astype(np.int32),
            length=np.where(accept, np.where(first, dtype.type(1.0), np.minimum(STEP_LENGTH_GROWTH * length, 1.0)),
                            shorter),
            trips=carry.trips + 1,
            converged=accept & np.all(np.abs(direction) <= tolerance, axis=-1),
            entry=entry,
        )
        carry = _NewtonCarry(
            *(_pick_contact(active, a, b) if isinstance(a, _Contact) else _pick(active, a, b) for a, b in zip(new, carry))
        )
    converged, stuck = carry.converged, carry.accepted <= 1
    point = _pick(converged, carry.point + carry.direction, _pick(stuck, carry.first_step, carry.point))
    contact = _pick_contact(converged, carry.next_contact, _pick_contact(stuck, carry.first_contact, carry.contact))
    return point, contact, converged, carry.entry


def internal_force_torque(c, drawbar_pull, lateral_force, steer_angle):
    """Eq. (4): f_in, T_in (``rover.internal_force_torque``); ``c`` any object with caster_offset and
    steer_axis_offset."""
    cos_s, sin_s = np.cos(steer_angle), np.sin(steer_angle)
    force = -drawbar_pull * cos_s + lateral_force * sin_s
    lever = c.caster_offset * cos_s + c.steer_axis_offset
    torque = -(drawbar_pull * sin_s + lateral_force * cos_s) * lever
    return force, torque


def _fast_vector(state: RoverState):
    return np.concatenate([state.body_velocity, state.wheel_speed, state.motor_integral], axis=-1)


def _steer_target(c: PlantConstants, command):
    return np.clip(command, -c.steer_limit, c.steer_limit) + c.steer_offset


def plant_step(c: PlantConstants, state: RoverState, control: Control, dt):
    """One sub-step of every rover (``rover.step``): (new state, output)."""
    target = _steer_target(c, control.steer_angle)
    decay = np.exp(-dt / c.steer_time_constant)
    reach = c.steer_rate_limit * dt
    steer = state.steer_angle + np.clip((target - state.steer_angle) * (1.0 - decay), -reach, reach)
    steer_rate = (steer - state.steer_angle) / dt
    steer_mid = 0.5 * (state.steer_angle + steer)
    heading = state.pose[:, 2]
    frozen = _frozen(c, wheel_loads(c, heading, steer_mid), steer_mid, steer_rate, heading, control.wheel_speed,
                     state.lateral_slip, dt)
    fast = _fast_vector(state)
    with np.errstate(all="ignore"):
        new_fast, end, converged, entry = _newton(
            c, lambda point, guess: _linearise(c, frozen, fast, dt, point, guess), fast, state.entry_angle)
    velocity, wheel_speed, integral = new_fast[:, 0:3], new_fast[:, 3:6], new_fast[:, 6:9]
    mid_heading = heading + 0.5 * dt * velocity[:, 2]
    cos_h, sin_h = np.cos(mid_heading), np.sin(mid_heading)
    pose = state.pose + dt * np.stack(
        [velocity[:, 0] * cos_h - velocity[:, 1] * sin_h, velocity[:, 0] * sin_h + velocity[:, 1] * cos_h,
         velocity[:, 2]], axis=-1,
    )
    with np.errstate(all="ignore"):
        lateral_slip = lateral_slip_in_effect(c, *_kinematics(c, frozen, new_fast), state.lateral_slip, dt)
    new_state = RoverState(pose, velocity, wheel_speed, state.wheel_angle + dt * wheel_speed, steer, integral,
                           lateral_slip, entry)
    drawbar_pull, lateral_force, soil_torque = end.forces[:, 0:3], end.forces[:, 3:6], end.forces[:, 6:9]
    internal_force, internal_torque = internal_force_torque(c, drawbar_pull[:, 2], lateral_force[:, 2], steer_mid)
    body_rate = (velocity - state.body_velocity) / dt
    specific_force = np.stack(
        [body_rate[:, 0] - velocity[:, 1] * velocity[:, 2], body_rate[:, 1] + velocity[:, 0] * velocity[:, 2]], axis=-1
    )
    output = RoverOutput(drawbar_pull, lateral_force, soil_torque, end.motor_torque, end.slip, end.slip_angle,
                         end.sinkage, frozen.loads, internal_force, internal_torque, specific_force,
                         np.where(converged, 0.0, 1.0).astype(new_fast.dtype))
    return new_state, output


def zero_output(c: PlantConstants, state: RoverState) -> RoverOutput:
    """The output before the first step (``rover.zero_output``: the contact at the state, zero speed commands, the
    steering held)."""
    steer = state.steer_angle
    lag = (_steer_target(c, steer - c.steer_offset) - steer) / c.steer_time_constant
    steer_rate = np.clip(lag, -c.steer_rate_limit, c.steer_rate_limit)
    heading = state.pose[:, 2]
    frozen = _frozen(c, wheel_loads(c, heading, steer), steer, steer_rate, heading, np.zeros_like(state.wheel_speed),
                     state.lateral_slip, 0.0)
    fast = _fast_vector(state)
    with np.errstate(all="ignore"):
        contact = wheel_contact(c, frozen.loads, *_kinematics(c, frozen, fast), previous_slip=state.lateral_slip)
    rates, torque, _, _ = _rates(c, frozen, fast, contact[..., :3])
    velocity = state.body_velocity
    internal_force, internal_torque = internal_force_torque(c, contact[:, 2, 0], contact[:, 2, 1], steer)
    specific_force = np.stack(
        [rates[:, 0] - velocity[:, 1] * velocity[:, 2], rates[:, 1] + velocity[:, 0] * velocity[:, 2]], axis=-1
    )
    return RoverOutput(contact[..., 0], contact[..., 1], contact[..., 2], torque, contact[..., 3], contact[..., 4],
                       contact[..., 5], frozen.loads, internal_force, internal_torque, specific_force,
                       np.zeros_like(internal_force))


def plant_state(initial_state, batch: int, dtype) -> RoverState:
    """A :class:`RoverState` of (B, ...) arrays from a :class:`jaxtrack.plants.rover.RoverState`, unbatched or
    batched."""
    shapes = ((3,), (3,), (3,), (3,), (), (3,), (3,), (3, 2))
    return RoverState(*(np.broadcast_to(np.asarray(getattr(initial_state, name), dtype), (batch,) + shape).copy()
                        for name, shape in zip(RoverState._fields, shapes)))


# --------------------------------------------------------------------------------------------------------------
# Sensors (jaxtrack.plants.rover.RoverSensors)


def sensors_init(sensor_p, batch: int, rng, dtype) -> SensorState:
    bias_std = _up(_leaf(sensor_p.force_bias_std, dtype, batch), 1)
    return SensorState(bias_std * rng.standard_normal((batch, 2), dtype=dtype))


def sensors_step(sensor_p, state: SensorState, plant: RoverState, output: RoverOutput, noise) -> Measurement:
    """The PDW force sensor on the averaged output plus bias and ``noise`` (B, 2) (standard normal draws), the
    encoders at the tick."""
    batch = plant.pose.shape[0]
    noise = _up(_leaf(sensor_p.force_noise_std, plant.pose.dtype, batch), 1) * noise
    force = np.stack([output.drawbar_pull[:, 2], output.lateral_force[:, 2]], axis=-1) + state.force_bias + noise
    return Measurement(force[:, 0], force[:, 1], plant.wheel_speed, plant.steer_angle)


# --------------------------------------------------------------------------------------------------------------
# Controller (jaxtrack.controllers.pdw_switch, pdw, adrc)


def body_reference(p, time):
    """(v_b, ω_b) at scalar ``time`` (``pdw.body_reference``), each () or (B,)."""
    ramp = np.where(p.ramp_time > 0, np.clip(time / np.maximum(p.ramp_time, 1e-9), 0.0, 1.0), 1.0)
    turning = (time >= p.turn_start) & (time < p.turn_end)
    return p.speed * ramp, np.where(turning, p.yaw_rate, 0.0)


def inverse_kinematics(p, speed, yaw_rate):
    """Eqs. (1)–(3) (``pdw.inverse_kinematics``): wheel speeds (left, right, PDW) and δ."""
    r, d, length = p.wheel_radius, p.half_track, p.wheelbase
    left = (speed - yaw_rate * d) / r
    right = (speed + yaw_rate * d) / r
    pdw = _sign_of(speed) * np.sqrt(speed**2 + (yaw_rate * length) ** 2) / r
    numerator, denominator = length * (right - left), d * (right + left)
    side = _sign_of(denominator)
    return (left, right, pdw), -np.arctan2(side * numerator, side * denominator)


def fsg(x, d):
    return 0.5 * (np.sign(x + d) - np.sign(x - d))


def fhan(x1, x2, r, h0):
    """Han's fhan (``adrc.fhan``)."""
    d = r * h0 * h0
    a0 = h0 * x2
    y = x1 + a0
    a1 = np.sqrt(d * (d + 8.0 * np.abs(y)))
    a2 = a0 + np.sign(y) * (a1 - d) / 2.0
    s_y = fsg(y, d)
    a = (a0 + y - a2) * s_y + a2
    s_a = fsg(a, d)
    return -r * (a / d - np.sign(a)) * s_a - r * np.sign(a)


def fal(error, alpha, delta):
    """Han's fal (``adrc.fal``)."""
    magnitude = np.abs(error)
    linear = magnitude <= delta
    safe_magnitude = np.where(linear, delta, magnitude)
    return np.where(linear, error * delta ** (alpha - 1.0), np.sign(error) * safe_magnitude**alpha)


def adrc_init(p, measurement) -> ADRCState:
    zero = np.zeros_like(measurement)
    return ADRCState(np.stack([measurement, zero], axis=-1), np.stack([measurement, zero, zero], axis=-1), zero.copy(),
                     p.b0 * 0.0 + zero)


def adrc_step(p, s: ADRCState, reference, measurement):
    """One ADRC sample (``adrc.step``): (state, saturated control)."""
    second_order = p.order == 2
    td, eso = s.td, s.eso
    tracking_error = td[:, 0] - eso[:, 0]
    rate_error = np.where(second_order, td[:, 1] - eso[:, 1], 0.0)
    f1 = fal(tracking_error, p.alpha1, p.delta1)
    f2 = fal(rate_error, p.alpha2, p.delta2)
    error_sum = s.error_sum + f1
    positional = p.kp * f1 + p.ki * error_sum + p.kd * f2
    output = np.where(p.nlsef_form == 0, s.nlsef_output + positional,
                      np.where(p.nlsef_form == 1, positional, p.kp * f1 + p.kd * f2))
    disturbance = np.where(second_order, eso[:, 2], eso[:, 1])
    unsaturated = (output - disturbance) / p.b0
    control = np.clip(unsaturated, -p.control_limit, p.control_limit)
    held_output = np.where(p.nlsef_form == 0, s.nlsef_output, output - p.ki * (error_sum - s.error_sum))
    integration = np.where(p.nlsef_form == 2, 0.0, output - held_output)
    winding_up = (np.abs(unsaturated) > p.control_limit) & (np.sign(integration) == np.sign(unsaturated))
    error_sum = np.where(winding_up | (p.nlsef_form == 2), s.error_sum, error_sum)
    output = np.where(winding_up & (p.nlsef_form == 0), s.nlsef_output, output)
    # ESO (eq. 16 with the b0 u term) and TD (eq. 13), from the old values.
    h = p.period
    error = eso[:, 0] - measurement
    drive = p.b0 * control
    z1 = eso[:, 0] + h * (eso[:, 1] - p.beta1 * error + np.where(second_order, 0.0, drive))
    z2 = eso[:, 1] + h * (np.where(second_order, eso[:, 2] + drive, 0.0) - p.beta2 * fal(error, p.eso_alpha2, p.eso_delta))
    z3 = np.where(second_order, eso[:, 2] - h * p.beta3 * fal(error, p.eso_alpha3, p.eso_delta), 0.0)
    acceleration = fhan(td[:, 0] - reference, td[:, 1], p.td_speed, p.td_filter)
    new_td = np.stack([td[:, 0] + h * td[:, 1], td[:, 1] + h * acceleration], axis=-1)
    return ADRCState(new_td, np.stack([z1, z2, z3], axis=-1), error_sum, output), control


def controller_init(c: ControllerConstants, m: Measurement) -> VFCState:
    """``SwitchedPDWController.init``: both ADRC loops at rest at the first measurement."""
    return VFCState(adrc_init(c.drawbar_pull, m.drawbar_pull), adrc_init(c.lateral_force, m.lateral_force))


def controller_step(c: ControllerConstants, s: VFCState, m: Measurement, time):
    """``SwitchedPDWController.step``: IKC and VFC on the same measurement, the selected commands."""
    speed, yaw_rate = body_reference(c.command, time)
    feedforward, feedforward_steer = inverse_kinematics(c.command, speed, yaw_rate)
    dp_state, speed_correction = adrc_step(c.drawbar_pull, s.drawbar_pull, c.drawbar_pull_reference, m.drawbar_pull)
    lateral_state, steer_correction = adrc_step(c.lateral_force, s.lateral_force, c.lateral_force_reference,
                                                m.lateral_force)
    pdw_speed = c.speed_feedforward * feedforward[2] + speed_correction
    travel_direction = np.where(c.command.speed >= 0, 1.0, -1.0)  # ``pdw.vfc_step``'s σ
    steer = c.steer_feedforward * feedforward_steer + travel_direction * steer_correction
    use_vfc = c.use_vfc > 0.5
    batch = m.drawbar_pull.shape[0]
    wheel_speed = np.stack([np.broadcast_to(feedforward[0], (batch,)), np.broadcast_to(feedforward[1], (batch,)),
                            np.where(use_vfc, pdw_speed, feedforward[2])], axis=-1)
    steer_angle = np.where(use_vfc, steer, feedforward_steer) + np.zeros(batch, m.drawbar_pull.dtype)
    return VFCState(dp_state, lateral_state), Control(wheel_speed, steer_angle)


# --------------------------------------------------------------------------------------------------------------
# The loop (jaxtrack.engine's order)


def rollout(
    params: Any,
    initial_state,
    batch: int,
    num_steps: int,
    *,
    control_period: float,
    substeps: int,
    seed: int = 0,
    dtype=np.float64,
    record: bool = False,
):
    """Run ``batch`` rover closed loops for ``num_steps`` control periods in vectorised NumPy.

    Args:
      params: :class:`jaxtrack.engine.LoopParams` of the pdw loop (every leaf () or (batch,)).
      initial_state: :class:`jaxtrack.plants.rover.RoverState`, unbatched or (batch, ...).
      control_period, substeps: as :class:`jaxtrack.engine.ClosedLoop`.
      seed: of NumPy's generator (force bias, then per-tick force noise).
      record: also return a :class:`Trace`.

    Returns:
      (final :class:`LoopState`, :class:`Trace` or None).
    """
    dtype = np.dtype(dtype)
    rng = np.random.default_rng(seed)
    plant_c = PlantConstants(params.plant, dtype, batch)
    controller_c = ControllerConstants(params.controller, dtype, batch)
    sensor_p = params.sensors
    plant = plant_state(initial_state, batch, dtype)
    sensor_state = sensors_init(sensor_p, batch, rng, dtype)
    output = zero_output(plant_c, plant)
    noise = rng.standard_normal((batch, 2), dtype=dtype)
    controller = controller_init(controller_c, sensors_step(sensor_p, sensor_state, plant, output, noise))
    period = dtype.type(control_period)
    dt = dtype.type(control_period / substeps)
    trace = [] if record else None
    for tick in range(num_steps):
        time = dtype.type(tick) * period
        if tick > 0:
            noise = rng.standard_normal((batch, 2), dtype=dtype)
        measurement = sensors_step(sensor_p, sensor_state, plant, output, noise)
        controller, control = controller_step(controller_c, controller, measurement, time)
        start, total = plant, None
        for _ in range(substeps):
            plant, out = plant_step(plant_c, plant, control, dt)
            total = out if total is None else RoverOutput(*(a + b for a, b in zip(total, out)))
        output = RoverOutput(*(value / substeps for value in total))
        if record:
            trace.append((start, control, output))
    final = LoopState(plant, sensor_state, controller, output, num_steps)
    if not record:
        return final, None
    states = [entry[0] for entry in trace] + [plant]
    return final, Trace(
        np.stack([s.pose for s in states]), np.stack([s.body_velocity for s in states]),
        np.stack([s.wheel_speed for s in states]), np.stack([s.steer_angle for s in states]),
        np.stack([entry[1].wheel_speed for entry in trace]).reshape(num_steps, batch, 3),
        np.stack([entry[1].steer_angle for entry in trace]).reshape(num_steps, batch),
        np.stack([entry[2].drawbar_pull for entry in trace]).reshape(num_steps, batch, 3),
        np.stack([entry[2].lateral_force for entry in trace]).reshape(num_steps, batch, 3),
    )
