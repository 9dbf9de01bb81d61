"""Planar tracked vehicle with crawler slip (paper 1, Section II, eqs. 1–9).

Frames and signs
----------------
World frame Σ_w (X_w, Y_w), vehicle frame Σ_v with X_v forward and Y_v to the left, yaw φ counter-clockwise.
Body velocities (v_x, v_y, φ̇) are expressed in Σ_v. The paper's eq. (2) defines the lateral slip velocity with the
opposite sign (positive to the right); we keep the right-handed convention, v_y = −ẋ sin φ + ẏ cos φ.
Index 0 is the right crawler (i = r), index 1 the left (i = l).

Dynamics (continuous, :func:`state_derivative`)
-----------------------------------------------
    ẋ = v_x cos φ − v_y sin φ,  ẏ = v_x sin φ + v_y cos φ                    (eqs. 1–2)
    v_g,i = v_x ± (W/2) φ̇                  ground speed of crawler i         (eqs. 3–4)
    λ_i  = (v_i − v_g,i) / max(|v_i|, |v_g,i|, ε), clipped to [−1, 1]        (slip ratio, regularised)
    F_i  = N_i μ f(λ_i L / K)              driving force                      (eq. 8, :func:`track_traction`)
    m (v̇_x − v_y φ̇) = Σ_i (F_i − R_i)                                       (eq. 5)
    m (v̇_y + v_x φ̇) = F_y                                                   (eq. 6)
    J_v φ̈ = (W/2)[(F_r − R_r) − (F_l − R_l)] + M_z                           (eq. 7)
    (J_m / R²) v̇_i = τ_i / R − F_i                                           (eq. 9)
    θ̇_i = v_i / R                           sprocket angle (for the encoders)

Eqs. (5)–(7) of the paper omit the velocity-product (Coriolis) terms m v_y φ̇ and m v_x φ̇ of Newton's law in a
rotating frame; they are kept here, because without them a vehicle cannot drive a circle (eq. 28 of the paper uses
exactly that centripetal term).

Slip ratio. λ = (v − v_g)/v is singular at v = 0 and changes meaning on reversal. The denominator max(|v|, |v_g|, ε)
(Wong's driving/skidding definitions joined, with the floor ε = ``slip_velocity_floor``) keeps |λ| ≤ 1 when both
speeds have the same sign; when they have opposite signs the track slides fully and λ is clipped to ±1. With this
choice λ is C¹ across λ = 0 and non-decreasing in the crawler speed, so the implicit crawler residual below is
strictly increasing and its root unique. What it gives up: the kinematic shear displacement of a track point,
j = x (v − v_g)/v (the time x/v it has spent in contact times the sliding speed; the paper's eq. 4 writes
λ = 1 − v_g/v), is read as λ x with λ = (v − v_g)/v_g while the track skids (|v_g| > |v|), i.e. smaller by the
factor |v|/|v_g| = 1 + λ: at the circle experiment's inner-crawler skid of λ ≈ −0.24 the traction argument is
24 % low (the force less so, as f saturates). The kinematic form is unbounded as v → 0 (a locked track slides
fully) and decreasing in v across v = 0, which this solver's bracket and monotone Newton start rely on not being;
the joined form is the one kept here (and by its tests), the difference documented rather than changed.

Skid steering (lateral force F_y and turning-resistance moment M_z). Wong's simple kinetic model
(Theory of Ground Vehicles, ch. 7): the lateral resistance is distributed uniformly along both contact patches,
q = μ_t m g / L per unit length, and acts against the local lateral sliding velocity v_y + φ̇ ξ at the longitudinal
position ξ ∈ [−L/2, L/2]; the Coulomb sign is regularised as tanh(·/v_s) with v_s = ``sliding_velocity_scale`` so
that gradients exist:

    F_y = −q ∫ tanh((v_y + φ̇ ξ)/v_s) dξ,   M_z = −q ∫ ξ tanh((v_y + φ̇ ξ)/v_s) dξ,

evaluated by Gauss–Legendre quadrature (``LATERAL_QUADRATURE_NODES`` nodes). Its accuracy depends on how steep the
integrand's sign change is across the patch, |φ̇| L / v_s: measured against SciPy's adaptive ``quad`` over
v_y ∈ [0, 0.05] m/s (L = 0.25 m, v_s = 0.01 m/s; error relative to ∫|integrand|), 8 nodes give 2.5e-3 at
|φ̇| = 0.314 rad/s (the bundled experiments' turn rate), 6.4e-2 at 1 rad/s and 1.3e-1 at 3 rad/s; 16 nodes
4.9e-6, 8.5e-3 and 4.8e-2; 32 nodes 1.3e-11, 1.4e-4 and 1.1e-2. For fast pivot turns raise the node count
(``vehicle.lateral_quadrature_nodes``, :class:`TrackedVehicle`; each 8 nodes cost about 9 % of the circle loop's
time) or v_s. In closed loop the position controller absorbs most of the error: ``turning.toml``'s ITC variant at
1 rad/s instead of π/10 has heading RMSE 0.2215 rad with 8 nodes against 0.2193 rad with 32 (0.2090 / 0.2088 at
π/10; 2026-12-24). As v_s → 0 and v_y = 0 this gives
M_z = −μ_t m g L/4 sign(φ̇), Wong's turning-resistance moment. Motion resistance R_i = f_r N_i tanh(v_g,i / v_s).
Normal loads N_i = m g / 2 (flat ground, centre of gravity on the centreline). Motor torques are limited by
the current limit ± ``torque_limit`` and by the DC motor's voltage-limited torque–speed lines (back-EMF), so that a
crawler that loses traction spins up to at most the no-load speed instead of without bound.

Integrator (:func:`step`)
-------------------------
The crawler mode is very stiff: the equivalent mass J_m/R² ≈ 1.24 g meets a traction stiffness of order
N μ L/(2K) per unit slip, i.e. up to N μ L/(2Kε) ≈ 10⁴ N s/m at rest. Explicit schemes chatter unless h ≲ 1e-6 s.
One step of length h is

1. crawler speeds, backward Euler with the ground speeds frozen at the start of the step:
   J_c (v⁺ − v)/h = τ/R − F(v⁺, v_g). The residual is strictly increasing in v⁺ and |F| ≤ N μ, so its unique
   root lies in v + h(τ/R ∓ N μ)/J_c; it is found by a bracketed, safeguarded Newton iteration started from the
   previous speed v (else on the side of the root from which it converges monotonically: the residual's traction
   part is concave above v_g, convex below), and
   differentiated by the implicit-function theorem (``jax.lax.custom_root``), not through the iterations;
2. body velocities (v_x, v_y, φ̇), linearly implicit (Rosenbrock–)Euler under the driving forces F(v⁺, v_g) of
   step 1, so that the body receives exactly the reaction the crawler solve balanced:
   ν⁺ = ν + h (I − h ∂a/∂ν)⁻¹ a(ν), which is stable for the stiff lateral-friction and turning modes (the stiff
   traction mode is absorbed by the implicit crawler solve);
3. pose with the new velocities at the mid-step heading; sprocket angles with the new crawler speeds.

The scheme is first order; ``tests/test_tracked_plant.py`` shows its convergence against SciPy's Radau on
:func:`state_derivative` and that halving the sub-step changes a closed-loop trajectory by far less than 1 mm.

Values the paper does not give (Table 2 gives m, W, J_m, R): J_v = m (L² + W²)/12 for a uniform plate of the
contact footprint; L = 0.25 m (REFERENCE §1: 0.2–0.3 m for a ~5 kg robot); torque limit 1.0 N m at the sprocket
(F_mt ≤ 20 N per crawler: above the traction limit N μ of carpet and firm sand, 15.6 N, and loose sand, 13.0 N,
so traction limits there; on concrete, 20.8 N, the motor binds first, just); stall torque 3 N m and no-load crawler
speed 1.5 m/s for the voltage-limited torque–speed line (a 12 V gear motor with K_t = 0.0134 N m/A, Table 2:
no-load 895 rad/s at the motor, so geared about 1:30 for 30 rad/s at the 0.05 m sprocket), so the line only binds
above 1 m/s, five times the experiments' cruise speed;
surface coefficients μ, K, μ_t, f_r from :data:`jaxtrack.terrain.SURFACES`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

from jaxtrack import fastmath, small_linalg
from jaxtrack.engine_names import IMPLICIT_ROOT
from jaxtrack.errors import ParameterError, check_ranges, fill_defaults
from jaxtrack.terrain import shear_fraction_and_slope_positive, track_traction

LATERAL_QUADRATURE_NODES = 8
CRAWLER_SOLVER_ITERATIONS = 16
NEWTON_UNROLL = 1  # Newton iterations per loop trip (fewer loop-carried copies; the early exit is tested per trip)
NEWTON_TOLERANCE_ULPS = 4  # an element stops after a Newton step of at most this many ulps of max(|v⁺|, ε)
NEWTON_BAND_ULPS = 1  # ... or once its bracket is within this many ulps of the residual's rounding band (see _newton)


@functools.lru_cache(maxsize=None)
def _gauss_legendre(nodes: int):
    """(nodes, weights) of the ``nodes``-point Gauss–Legendre rule on [−1, 1] (NumPy float64, cached)."""
    return np.polynomial.legendre.leggauss(nodes)


class TrackedParams(NamedTuple):
    """Physical parameters of one tracked vehicle (SI units). Any leaf may carry a batch axis under ``vmap``.

    Fields (defaults in :func:`default_params`):
      mass: m [kg], Table 2: 5.3.
      tread: W [m], distance between crawler centrelines, Table 2: 0.24.
      sprocket_radius: R [m], Table 2: 0.05.
      motor_inertia: J_m [kg m²], motor-shaft conversion inertia, Table 2: 3.1e-6.
      yaw_inertia: J_v [kg m²], not in the paper: m (L² + W²)/12.
      contact_length: L [m], not in the paper: 0.25.
      friction: μ [-], eq. (8).
      shear_modulus: K [m], eq. (8).
      lateral_friction: μ_t [-], skid-steering lateral resistance coefficient.
      rolling_resistance: f_r [-], motion resistance / normal load.
      torque_limit: [N m], current limit of each sprocket torque.
      stall_torque: [N m], voltage-limited stall torque of the DC motor at the sprocket (torque–speed line).
      no_load_speed: [m/s], crawler speed R ω at which the voltage-limited torque falls to zero.
      gravity: g [m/s²].
      slip_velocity_floor: ε [m/s], floor of the slip-ratio denominator.
      sliding_velocity_scale: v_s [m/s], tanh regularisation of Coulomb signs.
    """

    mass: jax.Array
    tread: jax.Array
    sprocket_radius: jax.Array
    motor_inertia: jax.Array
    yaw_inertia: jax.Array
    contact_length: jax.Array
    friction: jax.Array
    shear_modulus: jax.Array
    lateral_friction: jax.Array
    rolling_resistance: jax.Array
    torque_limit: jax.Array
    stall_torque: jax.Array
    no_load_speed: jax.Array
    gravity: jax.Array
    slip_velocity_floor: jax.Array
    sliding_velocity_scale: jax.Array


class TrackedState(NamedTuple):
    """State of one tracked vehicle.

    Fields:
      pose: (3,) [m, m, rad] (x, y, φ) in the world frame.
      body_velocity: (3,) [m/s, m/s, rad/s] (v_x, v_y, φ̇) in the vehicle frame (v_y positive to the left).
      crawler_speed: (2,) [m/s] (v_r, v_l), crawler belt speeds R θ̇_i.
      sprocket_angle: (2,) [rad] (θ_r, θ_l).
    """

    pose: jax.Array
    body_velocity: jax.Array
    crawler_speed: jax.Array
    sprocket_angle: jax.Array


class TrackedOutput(NamedTuple):
    """Per-step quantities the sensors and metrics read (vehicle frame).

    Fields:
      specific_force: (2,) [m/s²] (a_x, a_y) = (v̇_x − v_y φ̇, v̇_y + v_x φ̇), what an accelerometer at the centre reads.
      driving_force: (2,) [N] F_dr,i of eq. (8).
      motor_force: (2,) [N] F_mt,i = τ_i / R after saturation.
      slip_ratio: (2,) [-] λ_i.
      lateral_force: () [N] F_y, the skid resistance the body update applied over the sub-step: linearly
        implicit, F_y(ν) + ∂F_y/∂v_y Δv_y + ∂F_y/∂φ̇ Δφ̇, the linearisation the update integrated (:func:`step`).
        Until 2026-12-24 it was F_y re-evaluated at the new velocity ν⁺, which differs by O(h²) and cost
        another eight-node quadrature per sub-step (the circle loop ran ~2 % faster without it).
    """

    specific_force: jax.Array
    driving_force: jax.Array
    motor_force: jax.Array
    slip_ratio: jax.Array
    lateral_force: jax.Array


def default_params(surface_name: str = "concrete", dtype=jnp.float32, **overrides) -> TrackedParams:
    """Table 2 values plus the documented choices, on the named surface preset; ``overrides`` replace fields."""
    from jaxtrack.terrain import surface

    ground = surface(surface_name)
    mass, tread, contact_length = 5.3, 0.24, 0.25
    values = dict(
        mass=mass,
        tread=tread,
        sprocket_radius=0.05,
        motor_inertia=3.1e-6,
        yaw_inertia=mass * (contact_length**2 + tread**2) / 12.0,
        contact_length=contact_length,
        friction=ground.friction,
        shear_modulus=ground.shear_modulus,
        lateral_friction=ground.lateral_friction,
        rolling_resistance=ground.rolling_resistance,
        torque_limit=1.0,
        stall_torque=3.0,
        no_load_speed=1.5,
        gravity=9.81,
        slip_velocity_floor=0.01,
        sliding_velocity_scale=0.01,
    )
    values = fill_defaults(values, overrides, "tracked-vehicle")
    return TrackedParams(**{k: jnp.asarray(v, dtype) for k, v in values.items()})


# (lower, upper, inclusive-lower) physical ranges, checked by validate_params on concrete values.
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "mass": (1e-3, 1e5),
    "tread": (1e-3, 10.0),
    "sprocket_radius": (1e-4, 2.0),
    "motor_inertia": (1e-12, 10.0),
    "yaw_inertia": (1e-9, 1e6),
    "contact_length": (1e-3, 10.0),
    "friction": (0.0, 3.0),
    "shear_modulus": (1e-5, 1.0),
    "lateral_friction": (0.0, 3.0),
    "rolling_resistance": (0.0, 1.0),
    "torque_limit": (1e-6, 1e5),
    "stall_torque": (1e-6, 1e6),
    "no_load_speed": (1e-3, 1e3),
    "gravity": (0.0, 100.0),
    "slip_velocity_floor": (1e-6, 1.0),
    "sliding_velocity_scale": (1e-6, 1.0),
}


def validate_params(params: TrackedParams, prefix: str = "vehicle") -> TrackedParams:
    """Check every field is finite and inside :data:`PARAM_RANGES`; raise a one-line :class:`ParameterError`.

    Works on concrete values (call it outside ``jit``); batched leaves are checked elementwise.
    """
    if not isinstance(params, TrackedParams):
        raise ParameterError(f"{prefix}: expected TrackedParams, got {type(params).__name__}")
    check_ranges(params, PARAM_RANGES, prefix)
    return params


def validate_state(state: TrackedState, prefix: str = "initial") -> TrackedState:
    """Check the shapes (3, 3, 2, 2 trailing) and finiteness of a state; raise a one-line :class:`ParameterError`."""
    expected = {"pose": 3, "body_velocity": 3, "crawler_speed": 2, "sprocket_angle": 2}
    for name, size in expected.items():
        value = np.asarray(getattr(state, name))
        if value.ndim < 1 or value.shape[-1] != size:
            raise ParameterError(f"{prefix}.{name}: expected shape (..., {size}), got {value.shape}")
        if not np.all(np.isfinite(value)):
            raise ParameterError(f"{prefix}.{name}: must be finite")
    return state


def rest_state(pose=(0.0, 0.0, 0.0), dtype=jnp.float32) -> TrackedState:
    """Vehicle at rest at ``pose`` (3,) [m, m, rad]."""
    zeros2 = jnp.zeros(2, dtype)
    return TrackedState(jnp.asarray(pose, dtype), jnp.zeros(3, dtype), zeros2, zeros2)


# --------------------------------------------------------------------------------------------------------------
# Forces


def crawler_ground_speed(params: TrackedParams, body_velocity):
    """(2,) [m/s] ground speeds v_x ± (W/2) φ̇ of the right and left crawler (eqs. 3–4)."""
    half = 0.5 * params.tread
    return jnp.stack([body_velocity[0] + half * body_velocity[2], body_velocity[0] - half * body_velocity[2]])


def slip_ratio(params: TrackedParams, crawler_speed, ground_speed):
    """Regularised slip ratio λ ∈ [−1, 1] (module docstring), any broadcastable shapes."""
    denominator = jnp.maximum(jnp.maximum(jnp.abs(crawler_speed), jnp.abs(ground_speed)), params.slip_velocity_floor)
    return jnp.clip((crawler_speed - ground_speed) / denominator, -1.0, 1.0)


def crawler_normal_force(params: TrackedParams):
    """[N] normal load N_i = m g / 2 of each crawler on flat ground (the same for both)."""
    return 0.5 * params.mass * params.gravity


def driving_forces(params: TrackedParams, crawler_speed, ground_speed):
    """[N] F_dr,i = N_i μ f(λ_i L/K) (eq. 8) and the slip ratios, for speeds of any broadcastable shapes: (2,) for
    both crawlers, or one crawler's scalars."""
    slip = slip_ratio(params, crawler_speed, ground_speed)
    force = track_traction(
        slip, crawler_normal_force(params), params.friction, params.shear_modulus, params.contact_length
    )
    return force, slip


def skid_resistance(params: TrackedParams, body_velocity, nodes: int = LATERAL_QUADRATURE_NODES):
    """Lateral force F_y [N] and turning-resistance moment M_z [N m] of the simple kinetic skid model, by
    ``nodes``-point Gauss–Legendre quadrature (static; its accuracy against the turn rate: module docstring)."""
    lateral_force, moment, _ = _skid_quadrature(params, body_velocity[1], body_velocity[2], nodes)
    return lateral_force, moment


def _skid_quadrature(params: TrackedParams, lateral_speed, yaw_rate, nodes: int):
    """(F_y [N], M_z [N m], (∂F_y/∂v_y, ∂F_y/∂φ̇ = ∂M_z/∂v_y, ∂M_z/∂φ̇)) of the skid model for scalars v_y, φ̇.

    With u_k = (v_y + φ̇ ξ_k)/v_s at the nodes ξ_k and s_k = 1 − tanh²(u_k), taken as (1 − t)(1 + t) (exact where
    t → ±1, the form of JAX's own tanh derivative), the derivatives are the sums q Σ w_k ξ_k^n s_k / v_s, n = 0, 1, 2,
    with the quadrature's scale and sign; under ``jit`` a caller that reads only the forces leaves them out. The
    quadrature is unrolled over its (static) nodes: scalar terms vectorise along the batch under vmap, while a
    (nodes,)-shaped reduction becomes a small library call per vehicle on XLA:CPU (measured 1.4x slower)."""
    half_length = 0.5 * params.contact_length
    load = -params.lateral_friction * params.mass * params.gravity / params.contact_length * half_length
    lateral_sum = moment_sum = zero = jnp.zeros_like(lateral_speed)
    slope_sums = [zero, zero, zero]  # Σ w ξ^n s_k, n = 0, 1, 2
    for node, weight in zip(*_gauss_legendre(int(nodes))):
        position = half_length * float(node)
        sliding = jnp.tanh((lateral_speed + yaw_rate * position) / params.sliding_velocity_scale)
        lateral_sum = lateral_sum + float(weight) * sliding
        moment_sum = moment_sum + float(weight) * position * sliding
        slope = (1.0 - sliding) * (1.0 + sliding)
        for n in range(3):
            slope_sums[n] = slope_sums[n] + (float(weight) * position**n) * slope
    inverse_scale = 1.0 / params.sliding_velocity_scale
    slopes = tuple(load * inverse_scale * total for total in slope_sums)
    return load * lateral_sum, load * moment_sum, slopes


def motor_force(params: TrackedParams, torque, crawler_speed):
    """(2,) [N] F_mt,i = τ_i/R of the motors: the commanded torque limited by the current limit ± torque_limit and
    by the voltage-limited DC-motor lines τ ≤ τ_s (1 − v/v_0), τ ≥ −τ_s (1 + v/v_0) (back-EMF; τ_s = stall_torque,
    v_0 = no_load_speed, v the crawler speed), both lines themselves within the current limit (above the no-load
    speed the motor brakes, with at most the limited current)."""
    limit = params.torque_limit
    upper = jnp.clip(params.stall_torque * (1.0 - crawler_speed / params.no_load_speed), -limit, limit)
    lower = jnp.clip(-params.stall_torque * (1.0 + crawler_speed / params.no_load_speed), -limit, limit)
    return jnp.minimum(jnp.maximum(torque, lower), upper) / params.sprocket_radius


def body_acceleration(params: TrackedParams, body_velocity, crawler_speed, nodes: int = LATERAL_QUADRATURE_NODES):
    """(3,) [m/s², m/s², rad/s²] (v̇_x, v̇_y, φ̈) of eqs. (5)–(7) with the rotating-frame terms."""
    ground_speed = crawler_ground_speed(params, body_velocity)
    force, _ = driving_forces(params, crawler_speed, ground_speed)
    return _body_acceleration_under_force(params, body_velocity, force, nodes)


def _body_acceleration_under_force(params: TrackedParams, body_velocity, force, nodes: int = LATERAL_QUADRATURE_NODES):
    """(3,) body accelerations of eqs. (5)–(7) under given driving forces (2,) [N] (the stepper's reaction force);
    :func:`_body_acceleration_and_jacobian`'s, stacked (under ``jit`` its Jacobian is left out)."""
    accel, _, _ = _body_acceleration_and_jacobian(
        params, (body_velocity[0], body_velocity[1], body_velocity[2]), force, nodes)
    return jnp.stack(accel)


def _body_acceleration_and_jacobian(params: TrackedParams, velocity, force, nodes: int = LATERAL_QUADRATURE_NODES):
    """The body accelerations of :func:`_body_acceleration_under_force` (three scalars), their Jacobian with
    respect to (v_x, v_y, φ̇), a nested list ``jacobian[row][column]`` of scalars [1/s, m/s per rad, ...], and
    (F_y [N], ∂F_y/∂v_y [N s/m], ∂F_y/∂φ̇ [N s/rad]) of the skid model, written out: what ``jax.jacfwd`` gives
    (``tests/test_tracked_plant.py``, float64, to rounding), for the linearly implicit body update of :func:`step`.

    The skid terms and their derivatives come from :func:`_skid_quadrature`; the rolling resistances' derivatives
    are −f_r N (1 − tanh²(v_g,i/v_s))/v_s per crawler (∂v_g/∂v_x = 1, ∂v_g/∂φ̇ = ±W/2). Three ``jax.jvp`` columns of
    the accelerations compute the same with every skid tangent of the v_x column a product with zero, and XLA:CPU
    recomputes the whole Jacobian inside each of the three solution components' kernels (374 operations each in the
    optimised program, 216 written out): the circle loop ran ~3 % faster written out (nine in-process alternating rounds, batch 4096, 2026-12-24).
    """
    v_x, v_y, yaw_rate = velocity
    half_tread = 0.5 * params.tread
    resistance_scale = params.rolling_resistance * crawler_normal_force(params)  # f_r N_i
    inverse_scale = 1.0 / params.sliding_velocity_scale
    net, d_net = [], []
    for i, sign in enumerate((1.0, -1.0)):
        resistance = jnp.tanh((v_x + sign * half_tread * yaw_rate) / params.sliding_velocity_scale)
        net.append(force[i] - resistance_scale * resistance)
        # ∂net_i/∂v_g,i; 1 − tanh² as (1 − t)(1 + t), exact where t → ±1 (JAX's own tanh derivative's form)
        d_net.append(-resistance_scale * inverse_scale * ((1.0 - resistance) * (1.0 + resistance)))
    lateral_force, moment, (d_lateral_vy, d_lateral_wz, d_moment_wz) = _skid_quadrature(params, v_y, yaw_rate, nodes)
    mass, inertia = params.mass, params.yaw_inertia
    accel = [
        (net[0] + net[1]) / mass + v_y * yaw_rate,
        lateral_force / mass - v_x * yaw_rate,
        (half_tread * (net[0] - net[1]) + moment) / inertia,
    ]
    d_sum, d_difference = d_net[0] + d_net[1], d_net[0] - d_net[1]
    jacobian = [
        [d_sum / mass, yaw_rate, half_tread * d_difference / mass + v_y],
        [-yaw_rate, d_lateral_vy / mass, d_lateral_wz / mass - v_x],
        [half_tread * d_difference / inertia, d_lateral_wz / inertia,
         (half_tread * half_tread * d_sum + d_moment_wz) / inertia],
    ]
    return accel, jacobian, (lateral_force, d_lateral_vy, d_lateral_wz)


def crawler_mass(params: TrackedParams):
    """Equivalent crawler mass J_m / R² [kg] of eq. (9)."""
    return params.motor_inertia / params.sprocket_radius**2


def state_derivative(params: TrackedParams, state: TrackedState, torque,
                     nodes: int = LATERAL_QUADRATURE_NODES) -> TrackedState:
    """Continuous-time dynamics dstate/dt = f(params, state, τ) of eqs. (1)–(9) (module docstring).

    Args:
      params: :class:`TrackedParams`.
      state: :class:`TrackedState`.
      torque: (2,) [N m] commanded sprocket torques (τ_r, τ_l), limited as :func:`motor_force` says.
      nodes: Gauss–Legendre nodes of the skid-resistance quadrature (static).

    Returns:
      :class:`TrackedState` of time derivatives (same structure and units per second).
    """
    phi = state.pose[2]
    v_x, v_y, yaw_rate = state.body_velocity[0], state.body_velocity[1], state.body_velocity[2]
    sin_phi, cos_phi = fastmath.sincos(phi)
    pose_rate = jnp.stack([v_x * cos_phi - v_y * sin_phi, v_x * sin_phi + v_y * cos_phi, yaw_rate])
    ground_speed = crawler_ground_speed(params, state.body_velocity)
    force, _ = driving_forces(params, state.crawler_speed, ground_speed)
    crawler_acceleration = (motor_force(params, torque, state.crawler_speed) - force) / crawler_mass(params)
    return TrackedState(
        pose=pose_rate,
        body_velocity=body_acceleration(params, state.body_velocity, state.crawler_speed, nodes),
        crawler_speed=crawler_acceleration,
        sprocket_angle=state.crawler_speed / params.sprocket_radius,
    )


# --------------------------------------------------------------------------------------------------------------
# Discrete stepper


def _solve_crawler_speed(params: TrackedParams, crawler_speed, ground_speed, torque, dt):
    """Backward-Euler crawler speeds (v_r⁺, v_l⁺), a pair of scalars [m/s], with frozen ground speeds; implicit gradient
    (custom_root).

    The two crawlers are two independent scalar problems, solved side by side in one loop (one ``custom_root``
    whose unknown is the pair (v_r⁺, v_l⁺); its Jacobian is diagonal). The residuals the implicit gradient
    differentiates are kept as two scalars (under ``vmap`` every array is then (B,) and vectorises along the batch;
    a (B, 2) layout vectorises along the 2-long axis on XLA:CPU, 2.3x slower); the Newton solve itself
    (:func:`_crawler_newton`) runs both crawlers in one (2, B) array, batch minor: one kernel per operation for
    the pair, half the thunks of two (B,) problems (circle loop at batch 4096: 1.45x the control steps per second).
    """
    problems = [_crawler_problem(params, crawler_speed[i], ground_speed[i], torque[i], dt) for i in range(2)]

    def residual(speeds):
        return tuple(problem.residual(speed) for problem, speed in zip(problems, speeds))

    # The Newton roots, computed outside ``custom_root`` (not differentiated) and tagged for the engine's checkpoint
    # policy: reverse mode then keeps them instead of re-running the iterations when it recomputes the step.
    roots = _crawler_newton(*jax.lax.stop_gradient((params, crawler_speed, ground_speed, torque)), dt)
    roots = checkpoint_name(roots, IMPLICIT_ROOT)

    def solve(residual_fn, _initial_guess):
        del residual_fn  # the roots above
        return roots[0], roots[1]

    def tangent_solve(linear_fn, rhs):
        # The residual of crawler i depends on v_i⁺ only: the Jacobian is diagonal, read off with a ones tangent.
        diagonal = linear_fn(tuple(jnp.ones_like(r) for r in rhs))
        return tuple(r / d for r, d in zip(rhs, diagonal))

    return jax.lax.custom_root(residual, (crawler_speed[0], crawler_speed[1]), solve, tangent_solve)


class _CrawlerProblem(NamedTuple):
    residual: Any
    value_and_slope: Any
    bracket: Any


def _crawler_problem(params: TrackedParams, crawler_speed, ground_speed, torque, dt):
    """The scalar backward-Euler residual of one crawler and its Newton start (see :func:`_solve_crawler_speed`).

    The motor force is implicit too (its back-EMF line is as stiff as the traction: τ_s/(R² v_0) ≈ 800 N s/m
    against J_c/h ≈ 2.5 N s/m); it is non-increasing in v⁺, so the residual stays increasing.

    ``residual`` is the one ``custom_root`` differentiates, written with the module's force laws. The bracket and
    the Newton iterations use ``value_and_slope``: the same residual and its derivative in v⁺ written out, with the
    step's constants (J_c/h, L/K, N μ, 1/v_0, 1/R, max(|v_g|, ε)) formed once outside the loop and each reciprocal
    taken once. They agree with ``residual`` and its ``jax.jvp`` to rounding wherever the residual is smooth
    (``tests/test_tracked_plant.py``); at a kink the slope is one side's, which the safeguarded iteration does not
    need to be more than. Measured on the circle loop's optimised program: a Newton iteration through ``jax.jvp``
    was 170 elementwise operations with 17 divides in its largest kernel.
    """
    mass = crawler_mass(params)
    traction_bound = crawler_normal_force(params) * params.friction
    force_bound = params.torque_limit / params.sprocket_radius

    def residual(speed):
        force, _ = driving_forces(params, speed, ground_speed)
        applied = motor_force(params, torque, speed)
        return mass * (speed - crawler_speed) / dt - applied + force

    mass_rate = mass / dt  # J_c/h [N s/m]
    slip_scale = params.contact_length / params.shear_modulus  # L/K
    inverse_no_load = 1.0 / params.no_load_speed
    inverse_radius = 1.0 / params.sprocket_radius
    line_slope = params.stall_torque * inverse_no_load * inverse_radius  # −dF_mt/dv⁺ on a back-EMF line [N s/m]
    limit = params.torque_limit
    ground_floor = jnp.maximum(jnp.abs(ground_speed), params.slip_velocity_floor)  # max(|v_g|, ε)

    # The commanded torque within the current limit, once per sub-step: clip(τ, clip(lower, ±τ_max),
    # clip(upper, ±τ_max)) of :func:`motor_force` is then min(max(τ_c, min(lower, τ_max)), max(upper, −τ_max)),
    # bitwise (min and max are exact and lower < upper), two operations per iteration instead of four; with the
    # on-line test below and |λ| clipped by a min, 124 -> 113 counted operations per iteration, the circle loop x1.03
    # (two pairs of 16 in-process rounds alternating with the code before, batch 4096, 2026-12-25; bitwise the same
    # states).
    limited_torque = jnp.clip(torque, -limit, limit)

    def motor_torque(speed):
        """(τ, on_line): the motor torque at v⁺ [N m] and whether it lies on a back-EMF line (slope −line_slope R).

        On a line means the torque equals the line's value; where a line meets the current limit exactly (a kink)
        that counts as on the line, one side's slope, as at every kink (the docstring above)."""
        upper_line = params.stall_torque * (1.0 - speed * inverse_no_load)
        lower_line = -params.stall_torque * (1.0 + speed * inverse_no_load)
        bounded = jnp.minimum(jnp.maximum(limited_torque, jnp.minimum(lower_line, limit)),
                              jnp.maximum(upper_line, -limit))
        return bounded, (bounded == upper_line) | (bounded == lower_line)

    def traction(speed, inverse):
        """(F_dr [N], λ before its clip, f'(|a|)) at v⁺ [m/s], given inverse = 1/max(|v⁺|, m) [s/m]."""
        ratio = (speed - ground_speed) * inverse
        # |clip(λ, ±1) L/K| = min(|λ|, 1) L/K bitwise (L/K > 0), and λ's sign is a's
        fraction, fraction_slope = shear_fraction_and_slope_positive(jnp.minimum(jnp.abs(ratio), 1.0) * slip_scale)
        return traction_bound * jnp.where(ratio >= 0, fraction, -fraction), ratio, fraction_slope

    def value_without_traction(speed):
        """r(v⁺) − F_dr(v⁺) [N]: the residual where the slip, and so the traction, is zero (v⁺ = v_g)."""
        bounded, _ = motor_torque(speed)
        return mass_rate * (speed - crawler_speed) - bounded * inverse_radius

    def value_with(speed, inverse):
        """r(v⁺) given inverse = 1/max(|v⁺|, m), a reciprocal the caller may know (the bracket's kinks)."""
        return value_without_traction(speed) + traction(speed, inverse)[0]

    def value_and_slope(speed):
        """(r(v⁺), dr/dv⁺) of ``residual``, written out (above)."""
        speed_abs = jnp.abs(speed)
        denominator = jnp.maximum(speed_abs, ground_floor)
        inverse = 1.0 / denominator
        force, ratio, fraction_slope = traction(speed, inverse)
        # dλ/dv⁺ inside the clip: (1 − λ dD/dv⁺)/D, dD/dv⁺ = sign(v⁺) where the denominator D is |v⁺|.
        d_denominator = jnp.where(speed_abs >= ground_floor, jnp.sign(speed), 0.0)
        d_slip = jnp.where(jnp.abs(ratio) < 1.0, (1.0 - ratio * d_denominator) * inverse, 0.0)
        d_force = (traction_bound * slip_scale) * fraction_slope * d_slip
        bounded, on_line = motor_torque(speed)
        value = mass_rate * (speed - crawler_speed) - bounded * inverse_radius + force
        return value, mass_rate + d_force + jnp.where(on_line, line_slope, 0.0)

    def bracket():
        """(guess, low, high, band): the Newton start, the bracket narrowed at v_g ± m and at v_g, and the
        residual's rounding scale as a speed, band = M h/J_c [m/s].

        M = 2 (J_c |v|/h + τ_max/R + N μ) bounds the sum of the residual's terms' magnitudes
        |J_c v⁺/h| + |J_c v/h| + |F_mt| + |F_dr| for any v⁺ in the initial bracket (so ulps of M bound its rounding
        error), and J_c/h is its smallest slope (:func:`_newton`)."""
        reach_of_forces = dt * (force_bound + traction_bound) / mass  # |v⁺ − v| ≤ h (τ_max/R + N μ)/J_c
        low, high = crawler_speed - reach_of_forces, crawler_speed + reach_of_forces

        def narrowed(kink, value, low, high):
            # the residual is increasing: r(kink) <= 0 puts the root above the kink, r(kink) >= 0 below it
            return jnp.where((value <= 0) & (kink > low), kink, low), jnp.where((value >= 0) & (kink < high), kink, high)

        # λ(v⁺) is non-decreasing, concave for v⁺ ≥ v_g and convex for v⁺ ≤ v_g (its kinks, |v⁺| = m and the clip
        # at v⁺ = v_g ± m with m = max(|v_g|, ε), all bend that way), and f is concave for λ ≥ 0 and odd, so the
        # traction part of the residual is concave above v_g and convex below; the motor's torque–speed lines add
        # convex kinks (where a back-EMF line meets the commanded or the current-limited torque). Newton from a
        # point with r ≤ 0 on the concave side (r ≥ 0 on the convex side) does not overshoot the root within a
        # kink-free piece; started on the other side, it can jump across the steep traction sigmoid from one flat
        # end to the other (the bracket and :func:`_newton`'s bisection catch that). The residual is increasing, so
        # its sign at v_g and at the slip clip's kinks v_g ± m tells on which side of each the root lies and narrows
        # the bracket.
        #
        # The slip at these kinks is known: at the kink of g ± m nearer to 0 the denominator max(|v⁺|, m) is m, so
        # λ = ∓1 (the clip's kink) and the traction is ∓N μ f(L/K), one shear fraction per vehicle and sub-step for
        # both crawlers instead of one per crawler (measured 2026-12-25, circle loop, batch 4096, two host devices,
        # 14 in-process rounds alternating with the residual evaluated there: x1.055, bitwise the same states:
        # the traction was already clipped to that value); at the farther one the denominator is |v_g| + m
        # (|g ± m| = |g| + m there, in floating point too); at v_g the slip and hence the traction are zero.
        #
        # The kinks at |v⁺| = m (where the denominator leaves the floor) are not evaluated (they were, until
        # 2026-12-24): with the warm start, the circle loop ran 7 % faster without them (nine
        # in-process alternating rounds at batch 4096, every one faster), and the test suite's random problems took
        # as many iterations (float32, 0.5 ms steps on concrete: 5.98 against 5.95 on average, as many reaching the
        # limit).
        #
        # The motor kinks are not evaluated (they were, until 2026-12-24). With Newton started from the previous
        # speed (below), narrowing there left the circle loop's iteration counts as they were (batch 1024, 100
        # control steps: 3.03 iterations per solve, the batch's worst 4.89 per sub-step, with or without), and their
        # four residual evaluations per crawler and sub-step were 10-15 % of the loop's time (4.23-4.45 M against
        # 3.81-3.86 M control steps/s at batch 4096). Where the previous speed is no guide, as in the test suite's
        # random problems (float32, 3 ms steps on loose sand), solves take more iterations without them: 5.6
        # against 4.0 on average, the same 99th percentile (9 against 8) and no more reaching the limit.
        reach = ground_floor
        inverse_far = 1.0 / (jnp.abs(ground_speed) + reach)
        ahead = ground_speed >= 0
        near_kink = jnp.where(ahead, ground_speed - reach, ground_speed + reach)
        far_kink = jnp.where(ahead, ground_speed + reach, ground_speed - reach)
        full_slip_traction = traction_bound * shear_fraction_and_slope_positive(slip_scale)[0]  # N μ f(L/K)
        near_value = value_without_traction(near_kink) + jnp.where(ahead, -full_slip_traction, full_slip_traction)
        # Both bracket ends read all three residuals below; computed once (fastmath.computed_once), not once in each
        # end's kernel (185 operations each in the optimised program before, 2026-12-24).
        one = fastmath.exact_one(reach)
        low, high = narrowed(near_kink, fastmath.computed_once(near_value, one), low, high)
        low, high = narrowed(far_kink, fastmath.computed_once(value_with(far_kink, inverse_far), one), low, high)
        value_at_ground = fastmath.computed_once(value_without_traction(ground_speed), one)
        low, high = narrowed(ground_speed, value_at_ground, low, high)
        band = 2.0 * (jnp.abs(crawler_speed) + reach_of_forces)
        # Warm start: the previous speed v (the previous sub-step's root, which moves by h times the crawler's
        # acceleration) is usually far nearer the root than either end; where the bracket excludes it, the end from
        # which Newton converges monotonically (the root lies on the concave side, above v_g, when r(v_g) <= 0).
        monotone_end = jnp.where(value_at_ground <= 0, low, high)
        guess = jnp.where((crawler_speed > low) & (crawler_speed < high), crawler_speed, monotone_end)
        return guess, low, high, band

    return _CrawlerProblem(residual, value_and_slope, bracket)


@jax.custom_batching.custom_vmap
def _crawler_newton(params: TrackedParams, crawler_speed, ground_speed, torque, dt):
    """Newton roots v⁺ (2,) [m/s] of both crawlers' backward-Euler residuals (:func:`_crawler_problem`), each from
    its bracket, by :func:`_newton`; not differentiated (``custom_root`` differentiates the residual).

    Under ``vmap`` (:func:`_crawler_newton_batched`) the pair is laid out as (2, B), batch minor, so that one
    elementwise kernel serves both crawlers and vectorises along the batch (vmap alone would give (B, 2), which
    XLA:CPU vectorises along the 2-long axis, or two (B,) kernels per operation, twice the thunks).
    """
    return _pair_newton(params, crawler_speed, ground_speed, torque, dt)


def _pair_newton(params: TrackedParams, crawler_speed, ground_speed, torque, dt):
    """:func:`_newton` on both crawlers: as two scalar problems for one vehicle (as XLA compiles a single vehicle's
    scalars), as one problem on (2, B) arrays from the batching rule; params () or (B,) broadcast elementwise."""
    if jnp.ndim(crawler_speed) == 1:
        problems = [_crawler_problem(params, crawler_speed[i], ground_speed[i], torque[i], dt) for i in range(2)]
        return jnp.stack(_newton(problems, [problem.bracket() for problem in problems], params.slip_velocity_floor))
    problem = _crawler_problem(params, crawler_speed, ground_speed, torque, dt)
    return _newton([problem], [problem.bracket()], params.slip_velocity_floor)[0]


@_crawler_newton.def_vmap
def _crawler_newton_batched(axis_size, in_batched, params, crawler_speed, ground_speed, torque, dt):
    """``vmap`` rule of :func:`_crawler_newton`: (B, 2) pairs transposed to (2, B); batched parameter leaves (B,)
    broadcast against them as they are, shared ones are scalars. Returns (B, 2)."""
    _, speed_batched, ground_batched, torque_batched, _ = in_batched

    def pair(x, batched):
        return jnp.transpose(x) if batched else x[:, None]

    speeds = _pair_newton(
        params, pair(crawler_speed, speed_batched), pair(ground_speed, ground_batched), pair(torque, torque_batched), dt
    )
    return jnp.transpose(jnp.broadcast_to(speeds, (2, axis_size))), True


def newton_iteration(value_and_slope, resolution, tolerance_factor, scale, carry):
    """One safeguarded Newton iteration of :func:`_newton` on ``carry`` = (speed, low, high, done), elementwise;
    returns the next carry (a stopped element keeps its speed).

    ``value_and_slope(v)`` gives the residual and its slope, ``resolution`` the bracket width below which a Newton
    step stops (ulps of the residual's band), ``tolerance_factor`` the step tolerance in ulps of
    max(|v⁺|, ``scale``)."""
    speed, low, high, done = carry
    value, slope = value_and_slope(speed)
    step = value / slope
    new_low = jnp.where(step <= 0, speed, low)
    new_high = jnp.where(step >= 0, speed, high)
    candidate = speed - step
    width = new_high - new_low
    # A step spanning the whole bracket lands on the other end, already evaluated: a 2-cycle; bisect.
    inside = (candidate >= new_low) & (candidate <= new_high) & (jnp.abs(step) < width)
    new_speed = jnp.where(inside, candidate, 0.5 * (new_low + new_high))
    tolerance = tolerance_factor * jnp.maximum(jnp.abs(new_speed), scale)
    # The band test stops a Newton point only: a bisection midpoint may lie anywhere in the band.
    converged = (inside & ((jnp.abs(step) <= tolerance) | (width <= resolution))) | (width <= tolerance)
    # Only the speed is frozen: a stopped element's bracket is not read again for its result (``done`` stays set),
    # and without its selects XLA:CPU no longer re-derives the frozen brackets in every later iteration's fusions
    # (measured: crawler loop +13-24 % at batch 2048 on one device).
    return jnp.where(done, speed, new_speed), new_low, new_high, done | converged


def _newton(problems, starts, scale):
    """Safeguarded Newton iterations on each problem from its (guess, low, high, band), elementwise; returns the
    speeds.

    One iteration (:func:`newton_iteration`): r, r' = the residual and its slope (``value_and_slope``,
    :func:`_crawler_problem`); step = r/r'; the bracket end on the side of r's sign moves to the iterate
    (r' ≥ J_c/h > 0, so sign(step) = sign(r), and the step's sign is tested); the Newton point is taken when it lies
    inside the bracket and the step is shorter than the bracket, else the bracket's midpoint.

    The start is the previous speed v, the root of the previous sub-step's residual (:func:`_crawler_problem`),
    where the bracket holds it. Measured on the circle loop (float32, batch 1024, 100 control steps, 2026-12-24):
    3.0 iterations per solve against 4.9 from the monotone bracket end, the batch's worst per sub-step 4.9 against
    7.7; the slowest solves follow the control period's torque steps (the first of its six sub-steps). Over the
    bundled sweep's ground range (below) 2.8 against 4.7 per solve. The start does not change where an element
    stops beyond the float32 rounding band (the stop-accuracy tests). Measured and not kept with it: an iterate
    thrown beyond the bracket on the side of monotone convergence moved to that side's end instead of the midpoint
    (the motor kinks, no longer evaluated, bend the residual convex there: bisection-like 40-iteration cycles on
    the test suite's random problems).

    Each element stops on its own (it is frozen: later iterations leave its speed unchanged) after the first
    iteration whose Newton step was taken and no longer than :data:`NEWTON_TOLERANCE_ULPS` units in the last place
    of ``max(|v⁺|, scale)`` (``scale`` = the slip-velocity floor ε), or whose bracket has shrunk to that width or to
    :data:`NEWTON_BAND_ULPS` ulps of ``band``. ``band`` = M h/J_c is the residual's scale M (a bound on the sum of
    its terms' magnitudes, the scale of its rounding error; :func:`_crawler_problem`) over its smallest slope
    J_c/h: a bracket that narrow holds the residual's rounding band, and no point in it is a better root in this
    precision than another. Newton converges quadratically here, so the step before the last is already at
    rounding level; without these tests float32 iterates dither by a few ulps until the iteration limit.

    The band test is for the flat pieces of the residual. On the sliding plateau of the traction law its slope is
    barely J_c/h; the rounding of r (an ulp of the ~10 N forces, 1e-6 N) divided by it is a Newton "step" of
    3e-7 m/s, above 4 ulps of a 0.4 m/s speed (2e-7 m/s), and the iterates cycle across the root with the bracket
    closing on them. Measured at batch 4096 on the circle loop: the NumPy twin had some element run all 16
    iterations in 331 of 600 sub-steps (none with the band test, 52 sub-steps needing a 9th iteration); the JAX
    loop ran 2.56 trips of 4 iterations per sub-step on average, 2.17 with the band test (2026-12-16, slopes by
    jvp; 4.06 trips of 2 since 2026-12-24, 5.4 trips of 1 since the warm start below). Monotone Newton steps
    approach the root from one side and leave the bracket wide, so the band test does not cut them short; it
    stops Newton points only, not the midpoints of bisections (which may lie anywhere in the band: with the warm
    start one stood 1e-5 m/s off a root the iteration reaches to 5e-10; the float64-root tests
    in ``tests/test_tracked_plant.py``). What it does not catch: an iterate that creeps towards the root by steps
    inside the band without crossing it (8 of the 65,536 spinning-up problems of the test, in JAX's rounding); it
    stops at the iteration limit, within the band. Measured over the bundled circle sweep's ground range (an 8 × 8
    grid of μ ∈ [0.3, 0.9] and K ∈ [0.005, 0.03] m, 20 s circle rollouts in float32, 2026-12-18): 20 of 5.1 M
    crawler solves reached the limit, all at μ = 0.386 on the crawler running backwards (roots −0.06 to −0.01 m/s,
    negative torque) while the other one alternately grips and spins (the circle asks for more force than that
    ground gives), every one within 2.7e-7 m/s of the float64 root of its float32 inputs (Newton in float64 from
    the returned speed). The same grid with the warm start (2026-12-24, before the band stop was restricted to
    Newton points): 2.84 iterations per solve against 4.73, 11 solves of 5.1 M at the limit against 9 (not re-checked
    against float64). That is why this solve reports no ``unconverged`` flag like the rover's
    (:func:`jaxtrack.plants.rover._newton`): it would flag rounding. Tests that catch creep were measured and not
    kept: |r| ≤ ulps·M per iteration, or the step tolerance raised to ulps·M/r' (2.0 trips on the circle loop), make
    XLA:CPU re-evaluate the residual in the fusions that carry the stop flag (the crawler loop 13–24 % slower); a
    stall test (a step inside the band that did not halve) saved 0.05 trips but cost a carried step and up to 8 % of
    the crawler loop's speed.

    An element's result depends on its own iterates only, so it is the same in any batch (chunk size and device
    count change nothing); the loop runs in trips of :data:`NEWTON_UNROLL` iterations while any element of the
    batch (under ``vmap``: any crawler of any rollout) is still moving, at most :data:`CRAWLER_SOLVER_ITERATIONS`
    iterations. An element that does not converge within the limit keeps its last iterate, which the bracket keeps
    within the root's sign change.
    """
    dtype = jnp.result_type(starts[0][0])
    tolerance_factor = NEWTON_TOLERANCE_ULPS * jnp.finfo(dtype).eps
    band_factor = NEWTON_BAND_ULPS * jnp.finfo(dtype).eps

    def block(carries):
        for _ in range(NEWTON_UNROLL):
            carries = tuple(
                newton_iteration(problem.value_and_slope, resolution, tolerance_factor, scale, carry)
                for problem, resolution, carry in zip(problems, resolutions, carries)
            )
        return carries

    def cond(state):
        count, carries = state
        # A float max over the stop flags rather than ``any``: XLA:CPU splits a boolean ``any`` of the (2, B) flags
        # into a negation and two reduce-windows, four kernels per trip, a float max into one reduction (three in
        # all; measured 2026-12-25, circle loop, batch 4096, 14 in-process rounds: x1.016, bitwise the same).
        moving = functools.reduce(jnp.logical_or, [jnp.max(jnp.where(carry[3], 0.0, 1.0)) > 0 for carry in carries])
        return (count < CRAWLER_SOLVER_ITERATIONS) & moving

    def body(state):
        count, carries = state
        return count + NEWTON_UNROLL, block(carries)

    if CRAWLER_SOLVER_ITERATIONS % NEWTON_UNROLL:
        raise ValueError("CRAWLER_SOLVER_ITERATIONS must be a multiple of NEWTON_UNROLL")
    initial = (
        jnp.zeros((), jnp.int32),
        tuple((*start[:3], jnp.zeros(jnp.shape(start[0]), bool)) for start in starts),
    )
    resolutions = [band_factor * start[3] for start in starts]
    _, carries = jax.lax.while_loop(cond, body, initial)
    return tuple(carry[0] for carry in carries)


def step(params: TrackedParams, state: TrackedState, torque, dt,
         nodes: int = LATERAL_QUADRATURE_NODES) -> tuple[TrackedState, TrackedOutput]:
    """Advance one vehicle by one plant sub-step of ``dt`` [s] under zero-order-hold torques (2,) [N m].

    The scheme (module docstring): implicit crawler speeds, linearly implicit body velocities, pose at the
    mid-step heading. Returns the new :class:`TrackedState` and the step's :class:`TrackedOutput`.

    The body update is written on the three velocity components as separate scalars, stacked only into the new
    state: under ``vmap`` every intermediate is then a (B,) array that XLA:CPU vectorises along the batch, where
    (B, 3) arithmetic is vectorised along the 3-long axis (measured: the fused update took 78 µs per sub-step at
    batch 2048, ~1/8 of a sub-step).
    """
    ground_speed = crawler_ground_speed(params, state.body_velocity)
    speeds = _solve_crawler_speed(params, state.crawler_speed, ground_speed, torque, dt)
    crawler_speed = jnp.stack(speeds)
    # The forces per crawler in scalars, stacked into (2,) only for the output (see the body update below).
    forces, slips = zip(*(driving_forces(params, speeds[i], ground_speed[i]) for i in range(2)))
    # The body update and the outputs both read the forces: computed once (fastmath.computed_once) rather than once in
    # each kernel that reads them.
    one = fastmath.exact_one(1.0 + jnp.abs(speeds[0]))
    forces = tuple(fastmath.computed_once(force, one) for force in forces)
    applied_force = jnp.stack([motor_force(params, torque[i], speeds[i]) for i in range(2)])
    driving_force, slip = jnp.stack(forces), jnp.stack(slips)

    # The body receives exactly the driving force the crawler solve balanced (action = reaction within the step);
    # re-evaluating F_dr at the new body velocity instead would create a momentum error of (∂F/∂v_g) a h per step.
    # The Jacobian is written out (:func:`_body_acceleration_and_jacobian`), entry by entry as scalars: ``jacfwd``
    # would batch the tangents into a 3-long trailing axis, which XLA:CPU vectorises along instead of the batch.
    # The system I − h J is solved for φ̇ by Cramer's rule and for v_y, v_x by substitution
    # (small_linalg.solve3_substituted; its pivots are ≥ 1 here: 1 − h J_00 ≥ 1 and the leading 2×2 minor
    # (1 − h J_00)(1 − h J_11) + h² φ̇² ≥ 1, the rolling resistances' and the skid force's slopes J_00, J_11 being
    # ≤ 0): each later component's kernel reads the earlier ones and fewer matrix entries, where Cramer's rule
    # recomputed all nine entries in each of three kernels.
    velocity = tuple(state.body_velocity[i] for i in range(3))
    accel, jacobian, lateral = _body_acceleration_and_jacobian(params, velocity, forces, nodes)
    system = [[(1.0 if r == c else 0.0) - dt * jacobian[r][c] for c in range(3)] for r in range(3)]
    v_x, v_y, yaw_rate = (v + dt * dv for v, dv in zip(velocity, small_linalg.solve3_substituted(system, accel)))
    new_velocity = jnp.stack([v_x, v_y, yaw_rate])

    mid_heading = state.pose[2] + 0.5 * dt * yaw_rate
    sin_h, cos_h = fastmath.sincos(mid_heading)
    pose = jnp.stack(
        [
            state.pose[0] + dt * (v_x * cos_h - v_y * sin_h),
            state.pose[1] + dt * (v_x * sin_h + v_y * cos_h),
            state.pose[2] + dt * yaw_rate,
        ]
    )
    sprocket_angle = jnp.stack([state.sprocket_angle[i] + dt * speeds[i] / params.sprocket_radius for i in range(2)])
    specific_force = jnp.stack(
        [(v_x - velocity[0]) / dt - v_y * yaw_rate, (v_y - velocity[1]) / dt + v_x * yaw_rate]
    )
    # The lateral force the linearly implicit update applied (TrackedOutput.lateral_force).
    lateral_force = lateral[0] + lateral[1] * (v_y - velocity[1]) + lateral[2] * (yaw_rate - velocity[2])
    output = TrackedOutput(specific_force, driving_force, applied_force, slip, lateral_force)
    return TrackedState(pose, new_velocity, crawler_speed, sprocket_angle), output


def zero_output(params: TrackedParams, state: TrackedState) -> TrackedOutput:
    """Output before the first step: zero forces and acceleration, the slip ratio of the initial state."""
    dtype = state.pose.dtype
    ground_speed = crawler_ground_speed(params, state.body_velocity)
    zeros2 = jnp.zeros(2, dtype)
    return TrackedOutput(zeros2, zeros2, zeros2, slip_ratio(params, state.crawler_speed, ground_speed), jnp.zeros((), dtype))


@dataclasses.dataclass(frozen=True)
class TrackedVehicle:
    """The tracked-vehicle plant as an engine component (no numeric state: parameters are passed to each call).

    Attributes (static): lateral_quadrature_nodes: Gauss–Legendre nodes of the skid resistance (module docstring:
    8 are accurate to 0.25 % at 0.3 rad/s turns, 32 to 1e-4 at 1 rad/s; config ``vehicle.lateral_quadrature_nodes``).

    ``preferred_cpu_vector_width`` (class attribute, bits): what :func:`jaxtrack.engine.cpu_vector_width` compiles
    loops of this plant with on CPUs with AVX-512. Measured 2026-12-24 on the project's 2-core AMD EPYC VM (Zen 5,
    AVX-512), float32, batch 4096, two host devices, 100 control steps, ``jaxtrack bench --batches 4096 --no-long
    --no-grad --cpu-vector-width 512|0``: the circle loop 3.17–3.27 M against 2.16–2.21 M control steps/s, the
    crawler loop 4.82 M against 3.01 M; the circle's gradient 356k against 331k steps/s.

    ``checkpoint_substeps`` (class attribute; :func:`jaxtrack.engine.checkpoint_substeps`): True, each sub-step
    is checkpointed inside the checkpointed control step, so that the backward pass does not stack every
    linearisation point of the six sub-steps (the crawler solves, the skid quadrature, the body update) but
    keeps each sub-step's carry and crawler roots and linearises it again. Reverse mode through one step of the
    crawler-velocity loop keeps 89 numbers instead of 1,254 (``tests/test_engine.py``). Measured 2026-12-25 on
    the project's Zen 5 VM (float32, two host devices, in-process rounds alternating with the plant without it,
    in a slow phase of the VM): the circle's gradient at batch 4096 over 100 control steps ×1.20–1.28 (medians of
    8 rounds; quartiles 1.19–1.22 in one run), the crawler loop's ×1.30 (1.21–1.38), the circle's 20 s-style
    gradient row (``bench.kept_value_and_grad``) at batch 4096 over 1,000 steps ×1.11 (1.01–1.22, 5 rounds) and at
    batch 64 over 6,667 steps ×1.055 (0.99–1.08); the forward pass bitwise the same, XLA's temporaries 7 % smaller.
    """

    lateral_quadrature_nodes: int = LATERAL_QUADRATURE_NODES
    preferred_cpu_vector_width: ClassVar[int] = 512
    checkpoint_substeps: ClassVar[bool] = True

    def step(self, params: TrackedParams, state: TrackedState, control, dt):
        """:func:`step`; ``control`` is (2,) [N m] sprocket torques."""
        return step(params, state, control, dt, self.lateral_quadrature_nodes)

    def zero_output(self, params: TrackedParams, state: TrackedState) -> TrackedOutput:
        """:func:`zero_output`."""
        return zero_output(params, state)


def state_to_vector(state: TrackedState):
    """Flatten a :class:`TrackedState` to (10,) [x, y, φ, v_x, v_y, φ̇, v_r, v_l, θ_r, θ_l]."""
    return jnp.concatenate([state.pose, state.body_velocity, state.crawler_speed, state.sprocket_angle])


def vector_to_state(vector) -> TrackedState:
    """Inverse of :func:`state_to_vector`."""
    return TrackedState(vector[0:3], vector[3:6], vector[6:8], vector[8:10])


