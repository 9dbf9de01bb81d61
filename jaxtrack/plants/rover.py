"""Three-wheeled rover with a pseudo-driven rear wheel on deformable soil (paper 2, Section II and III-A).

Geometry (paper 2, Figs. 2–3 and Section IV-A)
----------------------------------------------
Two front driving wheels (index 0 = left, the paper's wheel 1; index 1 = right, wheel 2) on one axle, and a rear
pseudo-driven wheel (PDW, index 2, wheel 3) with a drive motor and a steering motor on a single support arm:

* r = 0.14 m, ``wheel_radius``: the radius of every wheel.
* d = 0.25 m, ``half_track``: the paper's d₁, the distance from the geometric centre (the midpoint of the front
  axle, the reference point of eq. 2) to each front wheel centre, so the front track is 2d.
* L = 0.446 m, ``wheelbase``: from the front axle to the PDW wheel centre (eq. 3).
* l₁ = 0.03116 m, ``caster_offset``: from the steering axis to the PDW wheel centre (the wheel trails the axis).
* l₂ = 0.36461 m, ``steer_axis_offset``: from the centre of mass C to the steering axis (Fig. 3, eq. 4).

So, along the body x axis, the PDW wheel centre lies l₂ + l₁ cos δ behind C (the lever of eq. 4) and, at δ = 0,
L behind the front axle: C is a = L − l₁ − l₂ = 50.2 mm behind the front axle and the PDW carries
a/L = 11.3 % of the weight on flat ground. The paper does not state this split; it follows from its four lengths.

Frames and signs
----------------
Slope-plane frame (X, Y): the ground plane, inclined by ``slope`` α about the Y axis, rising along +X (α > 0:
heading ψ = 0 drives straight uphill; α < 0: downhill). Body frame: origin at C, x forward, y left, yaw ψ and
yaw rate counter-clockwise, steering angle δ of the PDW counter-clockwise (wheel heading rotated towards +y).
Wheel frame: x along the wheel heading, y to its left. Wheel forces follow :mod:`jaxtrack.terramechanics`:
F_DP along the wheel x (positive pushes the body forward), F_L along the wheel y (opposes the lateral sliding).
The paper measures φ and F_L clockwise/to the right (its "clockwise rule"); with φ = −δ and F_L,paper = −F_L the
paper's eqs. (3)–(4) read as in :func:`internal_force_torque` and :mod:`jaxtrack.controllers.pdw`.

Dynamics (continuous, :func:`state_derivative`)
-----------------------------------------------
Body velocities (u, v, ω_z) in the body frame, g = (g_x, g_y) = −g sin α (cos ψ, −sin ψ) the in-plane gravity::

    m (u̇ − v ω_z) = Σ_i F_x,i + m g_x,   m (v̇ + u ω_z) = Σ_i F_y,i + m g_y,   I_z ω̇_z = Σ_i (x_i F_y,i − y_i F_x,i)
    F_x,i = F_DP,i cos δ_i − F_L,i sin δ_i,  F_y,i = F_DP,i sin δ_i + F_L,i cos δ_i   (δ_0 = δ_1 = 0, δ_2 = δ)
    I_w ω̇_i = τ_i − T_i                  wheel spin: motor torque against the soil's resistance torque
    τ_i = sat(K_p (ω_c,i − ω_i) + K_i ξ_i, ± τ_max),  ξ̇_i = ω_c,i − ω_i   velocity-mode motor (PI speed loop)
    δ̇ = sat((sat(δ_c, ± δ_max) + δ_offset − δ) / τ_δ, ± δ̇_max)   position-mode steering motor (rate-limited lag)

ξ holds while the torque is saturated and the error would drive it further (conditional integration). The wheel
masses are part of m; their spin inertia I_w is the wheel plus the gear train reflected to the wheel. The steering
servo is stiff: the aligning moment of the soil about the steering axis is not fed back to δ.

Wheel–soil contact (:func:`wheel_contact`). Each wheel centre moves with V = (u − ω_z y_i, v + ω_z x_i) in the body
frame, plus for the PDW the swing of the trailing wheel about the steering axis, −l₁ δ̇ along the wheel's y.
In the wheel frame (V_x, V_y)::

    s = (r ω − V_x) / D,  D = max(|r ω|, |V_x|, ε)     slip (Wong's driving and skidding forms joined)
    β = arctan(V_y / √(V_x² + ε²))                     slip angle (even in V_x)
    F⁺ = wheel_forces(W_i, S(s), β),  F⁻ = wheel_forces(W_i, S(−s), β)   forward and reverse travel geometry
    w = ½ (1 + tanh(V_x / v_s))                        weight of forward travel
    F_DP = w F⁺_DP − (1 − w) F⁻_DP,  T = w F⁺_T − (1 − w) F⁻_T,  F_L = w F⁺_L + (1 − w) F⁻_L

The steady-state Wong–Reece model is one of forward travel: the soil enters the contact ahead of the wheel (θ₁ on the
leading side), so the compaction resistance −F_DP(s = 0) > 0 opposes V_x. A wheel travelling backwards is the same
wheel turned about the vertical, (ω, V_x, V_y) → −(ω, V_x, V_y), whose forward slip is −s and whose F_DP, T and F_L
all change sign (F⁻ above; with V_y also mirrored, F_L keeps its sign). Which geometry applies is set by the travel
of the wheel centre, V_x, not by r ω + V_x; below the speed scale v_s (``rest_velocity_scale``) the direction is
undetermined and the two are blended by w. Consequences, each checked in ``tests/test_rover.py``:

* continuous in (ω, V_x, V_y) everywhere, through reversing travel and through a wheel spinning against its travel
  (the earlier mirror σ = sign(r ω + V_x) with s clipped jumped by > 100 N where r ω + V_x changed sign);
* odd under the turn about the vertical, so reverse driving is the mirror image of forward driving;
* at V_x = 0 the compaction resistances of the two geometries cancel: a wheel at rest with s = 0 feels no force,
  while the slip-dependent shear (the odd part, ½(F(S(s)) − F(S(−s)))) acts at rest and holds a rover parked on a
  slope (the earlier fade tanh((V_x² + (r ω)²)/v_s²) of the whole longitudinal force left it without a holding force
  and made F_DP chatter by ±130 N); beyond a few v_s it is the steady Wong–Reece wheel of forward (or reverse)
  travel (1 − w = 2.5e-3 at 3 v_s, 6e-6 at 6 v_s, ≈ 1e-24 at the 55 mm/s of the experiments);
* a wheel driven forward while its centre slides slowly backwards gives forward thrust (saturated shear plus the
  compaction resistance of backward travel); a wheel rolling freely backwards meets resistance against its motion.
  The first makes a rover whose front wheels spin at s ≈ 1 on a slope they cannot climb stall (V_x ≈ 0, within the
  blend band) instead of sliding back: to slide back it would have to push the soil behind its wheels.

ε (``slip_velocity_floor``) keeps s and β finite at rest: below ε both are linear in the velocities, i.e. the
friction is viscous-like (F ≈ F'(0) (r ω − V_x)/ε), so a parked rover creeps at |V| ≈ ε s_hold (0.4 mm/s on a 10°
slope of HIT-LSS1); the steady-state model has no shear-displacement memory that would stop it. S (:func:`_soft_clip_slip`)
maps the slip C¹ into the model's range (−0.9, 1): the identity on [−0.8, 0.9] and an exponential approach to the
bounds beyond (a hard clip's kink, next to the steep skidding branch near s = −0.9, stalls Newton's method).
Non-smooth points left: D's max (a kink where |V_x| = ε > |r ω| and where the larger of |r ω|, |V_x| changes; where
r ω and V_x share their sign this is Wong's C¹ join at s = 0), the joins of S (C¹), and terramechanics' own.

Lateral slip at low speed (``lateral_relaxation_length`` σ; 0 by default, the paper's steady-state wheel)
---------------------------------------------------------------------------------------------------------
The steady-state law makes F_L a function of tan β = V_y/√(V_x² + ε²) at every instant. Ishigami et al.'s lateral
shear displacement j_y(θ) = r (θ₁ − θ)(1 − s) tan β (J. Field Robotics 24 (2007) 233–250) is the lateral travel
V_y t of a rim element over its time in contact, t = (θ₁ − θ)/ω: the law holds once V_y has been steady for a
contact time, which is seconds for a wheel rolling at a few mm/s. Below that the steady law is a lateral damper whose
coefficient grows as 1/V_x. Measured (2026-12-18): VFC on a climb its rover cannot make (``pdw_task1``, lunar_nominal,
12.95°, body slip 0.95, V_x ≈ 3 mm/s) settles into a limit cycle of four control periods with mean |F_L| 24.7 N and
|T_in| 9.8 N m; six times the ε in β alone removes it (0.41 N), six times the ε in s alone does not (24.7 N).

With σ > 0 each wheel carries the tan β in effect, t (:attr:`RoverState.lateral_slip`), which follows the steady
value t_ss over the rim travel::

    ṫ = (ρ/σ)(t_ss − t),   ρ = √((r ω)² + ε²),   F = wheel model at β = arctan t

the single-contact-point transient model (Pacejka, Tire and Vehicle Dynamics, 3rd ed., 2012, ch. 7) with the rim
speed r ω in place of the travel speed, because in Wong–Reece kinematics contact elements are renewed at r ω (the
t above). In a steady state t = t_ss, the steady wheel. At low travel speed (V_x ≫ ε, slip s): (1 − s) ṫ ≈ V_y/σ
− (ρ/σ)(1 − s) t, so the lateral shear builds with the lateral travel, a spring of the soil's shear stiffness
instead of a damper ∝ 1/V_x; a spinning wheel (large r ω) relaxes fast. σ is about half the contact arc
r (θ₁ − θ₂)/2 (the mean contact time of a rim element): 0.01–0.045 m for these wheels on the soil presets at
39–150 N. The step eliminates t in closed form (backward Euler at the step's end velocities,
t⁺ = (σ t + ρ h t_ss)/(σ + ρ h), :func:`lateral_slip_in_effect`), inside the Newton solve and its Jacobian, so the
solve keeps its 9 unknowns. At σ = 0, t = t_ss and the results are bitwise those of the steady wheel. Measured with
σ = 0.03 m (float32): the stalled climb above has |F_L| 0.063 N and |T_in| 0.026 N m (σ = 0.01 m: 0.073 and 0.030);
on Tasks 1–3 IKC's mean |F_L|, f_in and T_in are unchanged to 1 %, and VFC's mean |F_L| goes 0.092 → 0.039,
0.114 → 0.050 and 0.077 → 0.152 N (the turn of Task 3 lags), against IKC's 1.68, 0.305 and 4.04 N.

Loads (:func:`wheel_loads`): static balance on the slope with the centre of mass at height h (``cg_height``)
above the ground plane, contacts under the wheel centres (front (a, ±d), PDW (−l₂ − l₁ cos δ, −l₁ sin δ)):
Σ N_i = m g cos α, Σ x_i N_i = h m g_x, Σ y_i N_i = h m g_y, so uphill the load moves to the PDW (38.7 N flat,
64.8 N at 10° up) and downhill off it: with C only a = 50 mm behind the front axle, heading downhill lifts the PDW
off beyond atan(a/h) ≈ 14° (:func:`validate_params` rejects such slopes). Dynamic load transfer (h m u̇) is
neglected: at 55 mm/s accelerations are ≪ g sin α. The tractive forces act in the ground plane, so they add no
moment about the ground-level axes of this balance.

Integrator (:func:`step`)
-------------------------
The wheel spin is stiff: the soil's torque–speed slope c = ∂T/∂ω ≈ 58 N m s (front wheel on HIT-LSS1 at
51 mm/s: ∂T/∂s ≈ 25 N m times ∂s/∂ω = (1 − s)²r/V; 14 N m s at the PDW) and the speed loop's K_p = 50 N m s
meet I_w = 0.05 kg m², a time constant I_w/(K_p + c) ≈ 0.5 ms; the body mode m/Σ ∂F_DP/∂V (≈ 3100 N s/m per front
wheel) is ≈ 5 ms. Near rest the laws get steeper still (∂F_DP/∂V ≈ F'(0)/ε ≈ 4e4 N s/m per wheel) and saturate, like
Coulomb friction. One step of length h is

1. steering: exact solution of the first-order lag over h, its change limited to ± δ̇_max h (δ⁺), average rate
   δ̇ = (δ⁺ − δ)/h, geometry at δ_mid = (δ + δ⁺)/2; loads from the static balance at (ψ, δ_mid), held over the step;
2. fast states z = (u, v, ω_z, ω_0..2, ξ_0..2): backward Euler, z⁺ = z + h f(z⁺), the root of
   r(z⁺) = z⁺ − z − h f(z⁺) found by Newton's method (:func:`_newton`) from z⁺ = z, whose first correction is the
   linearly implicit Euler step z + h (I − h ∂f/∂z)⁻¹ f(z) used before. The exact Jacobian comes from forward mode,
   3 tangents per wheel through the wheel model (its entry-angle solve differentiated implicitly) and the chain rule
   for the rest (:func:`_linearise_step`). A backtracking line search on ½‖r/tol‖² (Armijo, quadratic
   interpolation; Dennis & Schnabel 1983, §6.3; after a damped step the next trial length grows by 4 instead of
   returning to 1) globalises it; it stops when an accepted correction is below the tolerances
   (``_CORRECTION_TOLERANCE``, float32 scale; float64 × 4e-5), at most ``NEWTON_TRIPS`` = 32 linearisations (a
   ``lax.while_loop``; typically 2–3 in the experiments, up to ~12 where a stalled rover's wheels spin). Not
   converged, it returns its best point, or the linearly implicit step if no correction was accepted, and says so
   in ``RoverOutput.unconverged`` (the experiments' metric ``unconverged_substeps``). For a dissipative (monotone)
   friction law backward Euler has one solution, without the overshoot of a single linearisation on a saturating
   law (the chattering at rest); it is L-stable and first order;
3. pose with the new velocities at the mid-step heading, wheel angles with the new wheel speeds, lateral slips
   t⁺ at the new velocities (Lateral slip at low speed; the forces of item 2 already use them).

The step is differentiable: ``jax.lax.custom_root`` gives z⁺ the implicit-function derivative
dz⁺ = (I − h ∂f/∂z)⁻¹ (dz + h ∂f/∂p dp) at the root (the iterations are not differentiated), and the reported contact
(the forces of the implicit step, F(z⁺), taken from the last Newton linearisation) carries the derivatives of F at z⁺
(``_contact_at``, a ``custom_jvp``), forward and reverse mode (checked against finite differences). The scheme is
first order (``tests/test_rover.py`` compares it with SciPy's Radau on :func:`state_derivative`).

Values the paper does not give (chosen here, :func:`default_params`)
---------------------------------------------------------------------
* mass m = 35 kg: the front wheels carry ≈ 150 N each and the PDW ≈ 39 N on flat ground, inside the 30–150 N
  wheel loads of the HIT single-wheel tests (Ding et al., J. Terramech. 48 (2011) 27–45); our estimate for a test
  rover of this size with four FAULHABER 3257 gear motors and three 6-axis sensors is 30–40 kg (not published).
* wheel width b = 0.165 m: the wider HIT test wheel (Ding et al. 2011: b = 110/165 mm at r = 135/157 mm).
* yaw inertia I_z = m (L² + (2d)²)/12 = 1.31 kg m², a uniform plate over the wheel footprint.
* centre-of-mass height h = 0.20 m: axle height r = 0.14 m plus a chassis box above it.
* wheel spin inertia I_w = 0.05 kg m²: a 1.5 kg drum, m r² ≈ 0.03, plus the gear train reflected to the wheel.
* speed loop K_p = 50 N m s/rad, K_i = 2500 N m/rad, τ_max = 30 N m: closed-loop poles at no load −K_i/K_p =
  −50 rad/s (20 ms) and −K_p/I_w = −1000 rad/s; on soil the slow pole moves to ≈ −K_i/(K_p + c) ≈ −24 rad/s
  (42 ms). τ_max exceeds the full-slip soil torque (≈ 11 N m at 150 N), so traction, not the motor, limits.
* steering servo τ_δ = 0.05 s, rate limit 0.5 rad/s (a 3257 motor at ≈ 5000 rpm through a ≈ 1000:1 steering
  gear), |δ_c| ≤ 1.4 rad; ``steer_offset`` (0 by default) is a mounting/encoder zero error of the steering, a
  realistic asymmetry that makes IKC produce a lateral force on a straight path (the symmetric model has none).
* ε = 5e-3 m/s, v_s = 2e-3 m/s (≪ the 55 mm/s of the experiments; β is 0.4 % low at 55 mm/s); g = 9.81 m/s².
  Below ε the lateral force is viscous-like (F_L ∝ V_y/ε), which keeps a wheel swung sideways at standstill from
  kicking the body through the saturated, rate-independent lateral law. v_s is the width of the travel-direction
  blend: narrower makes the reversal of the compaction resistance steeper (≈ 2R/(4 v_s) ≈ 1.4e4 N s/m per front
  wheel on HIT-LSS1) for the step's Newton solve, wider lets a stalled rover creep faster.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

from jaxtrack import small_linalg, threefry
from jaxtrack import terramechanics as tm
from jaxtrack.engine_names import IMPLICIT_ROOT
from jaxtrack.errors import ParameterError, check_ranges, fill_defaults

NUM_WHEELS = 3
FAST_STATES = 9  # (u, v, ω_z, ω_0..2, ξ_0..2): the backward-Euler block of the stepper


class RoverParams(NamedTuple):
    """Physical parameters of one rover (SI). Any leaf may carry a batch axis under ``vmap``.

    Fields (defaults and sources in :func:`default_params` and the module docstring):
      soil: :class:`jaxtrack.terramechanics.SoilParams`, the soil under all three wheels.
      wheel_radius: r [m] (paper: 0.14). wheel_width: b [m] (not in the paper: 0.165).
      half_track: d [m], the paper's d₁ (0.25). wheelbase: L [m], front axle to PDW centre (0.446).
      caster_offset: l₁ [m], steering axis to PDW centre (0.03116).
      steer_axis_offset: l₂ [m], centre of mass to steering axis (0.36461).
      mass: m [kg]. yaw_inertia: I_z [kg m²] about C. cg_height: h [m] above the ground plane.
      wheel_inertia: I_w [kg m²], spin inertia of each wheel with its gear train.
      motor_kp: K_p [N m s/rad]; motor_ki: K_i [N m/rad]; motor_torque_limit: τ_max [N m] (speed loops).
      steer_time_constant: τ_δ [s]; steer_rate_limit: δ̇_max [rad/s]; steer_limit: δ_max [rad], |δ_c| ≤ δ_max;
      steer_offset: [rad], zero error of the steering (the servo holds δ = δ_c + offset).
      slope: α [rad], ground inclination, rising along +X.
      gravity: g [m/s²].
      slip_velocity_floor: ε [m/s], floor of the slip and slip-angle denominators; rest_velocity_scale: v_s [m/s],
        width of the contact's forward/reverse travel blend (module docstring).
      lateral_relaxation_length: σ [m], rim travel over which the lateral slip in effect follows its steady value
        (module docstring, Lateral slip at low speed); 0: the steady-state Wong–Reece wheel of the paper.
    """

    soil: tm.SoilParams
    wheel_radius: jax.Array
    wheel_width: jax.Array
    half_track: jax.Array
    wheelbase: jax.Array
    caster_offset: jax.Array
    steer_axis_offset: jax.Array
    mass: jax.Array
    yaw_inertia: jax.Array
    cg_height: jax.Array
    wheel_inertia: jax.Array
    motor_kp: jax.Array
    motor_ki: jax.Array
    motor_torque_limit: jax.Array
    steer_time_constant: jax.Array
    steer_rate_limit: jax.Array
    steer_limit: jax.Array
    steer_offset: jax.Array
    slope: jax.Array
    gravity: jax.Array
    slip_velocity_floor: jax.Array
    rest_velocity_scale: jax.Array
    lateral_relaxation_length: jax.Array


class RoverState(NamedTuple):
    """State of one rover.

    Fields:
      pose: (3,) [m, m, rad] (X, Y, ψ) in the slope-plane frame.
      body_velocity: (3,) [m/s, m/s, rad/s] (u, v, ω_z) in the body frame (v to the left).
      wheel_speed: (3,) [rad/s] (ω_0, ω_1, ω_2): front left, front right, PDW.
      wheel_angle: (3,) [rad] wheel rotation angles (encoders).
      steer_angle: () [rad] PDW steering angle δ (counter-clockwise).
      motor_integral: (3,) [rad] ξ_i, the integrated speed errors of the PI speed loops.
      lateral_slip: (3,) [-] t_i = tan β in effect at each wheel (module docstring, Lateral slip at low speed): the
        steady V_y/√(V_x² + ε²) of the last step's end when ``lateral_relaxation_length`` is 0, else the relaxed one.
      entry_angle: (3, 2) [rad] solver state, not physics: each wheel's entry angles θ₁ (forward, reverse travel
        geometry) at the last step's final Newton linearisation, where the next step's entry-angle iterations start
        (a warm start: it moves where they start, not their roots beyond float rounding; 0 = none, Bekker's guess).
        Not part of :func:`state_to_vector`; :func:`state_derivative` gives it rate 0.
    """

    pose: jax.Array
    body_velocity: jax.Array
    wheel_speed: jax.Array
    wheel_angle: jax.Array
    steer_angle: jax.Array
    motor_integral: jax.Array
    lateral_slip: jax.Array
    entry_angle: jax.Array


class RoverControl(NamedTuple):
    """Commands to the motors, held over a control period.

    Fields:
      wheel_speed: (3,) [rad/s] speed commands ω_c of the front left, front right and PDW drive motors.
      steer_angle: () [rad] position command δ_c of the PDW steering motor.
    """

    wheel_speed: jax.Array
    steer_angle: jax.Array


class RoverOutput(NamedTuple):
    """Per-step quantities for the sensors and metrics (wheel order: front left, front right, PDW).

    Fields:
      drawbar_pull: (3,) [N] F_DP,i along each wheel's heading.
      lateral_force: (3,) [N] F_L,i along each wheel's left (soil force; opposes lateral sliding).
      soil_torque: (3,) [N m] soil resistance torque T_i about each axle.
      motor_torque: (3,) [N m] τ_i after saturation.
      slip: (3,) [-] s_i along the travel (the two geometries' S(±s) blended, module docstring); slip_angle: (3,)
        [rad] β_i; sinkage: (3,) [m]; load: (3,) [N] W_i.
      internal_force: () [N] f_in of eq. (4) at the PDW; internal_torque: () [N m] T_in of eq. (4).
      specific_force: (2,) [m/s²] (u̇ − v ω_z, v̇ + u ω_z), body-frame acceleration of C.
      unconverged: () [-] 1 where the step's Newton solve stopped at ``NEWTON_TRIPS`` without converging (the step is
        then its best point, :func:`_newton`), else 0; the engine's per-tick mean over the sub-steps makes it the
        fraction of the tick's sub-steps. 0 in :func:`contact_output`.
    """

    drawbar_pull: jax.Array
    lateral_force: jax.Array
    soil_torque: jax.Array
    motor_torque: jax.Array
    slip: jax.Array
    slip_angle: jax.Array
    sinkage: jax.Array
    load: jax.Array
    internal_force: jax.Array
    internal_torque: jax.Array
    specific_force: jax.Array
    unconverged: jax.Array


# Ranges checked by validate_params (SI; concrete values, outside jit).
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "wheel_radius": (1e-3, 2.0),
    "wheel_width": (1e-3, 2.0),
    "half_track": (1e-3, 10.0),
    "wheelbase": (1e-3, 20.0),
    "caster_offset": (0.0, 5.0),
    "steer_axis_offset": (0.0, 20.0),
    "mass": (1e-2, 1e5),
    "yaw_inertia": (1e-6, 1e6),
    "cg_height": (0.0, 10.0),
    "wheel_inertia": (1e-6, 1e3),
    "motor_kp": (0.0, 1e6),
    "motor_ki": (0.0, 1e8),
    "motor_torque_limit": (1e-6, 1e5),
    "steer_time_constant": (1e-4, 10.0),
    "steer_rate_limit": (1e-4, 100.0),
    "steer_limit": (0.0, 0.5 * math.pi),
    "steer_offset": (-0.5, 0.5),
    "slope": (-math.radians(35.0), math.radians(35.0)),
    "gravity": (0.0, 100.0),
    "slip_velocity_floor": (1e-7, 1.0),
    "rest_velocity_scale": (1e-7, 1.0),
    "lateral_relaxation_length": (0.0, 1.0),
}


def default_params(soil="hit_lss1", slope_deg: float = 0.0, dtype=jnp.float32, **overrides) -> RoverParams:
    """The paper's geometry plus the documented choices (module docstring), on a soil and a slope.

    Args:
      soil: a preset name of :data:`jaxtrack.terramechanics.SOILS` or a :class:`SoilParams`.
      slope_deg: ground inclination [deg] (positive: heading ψ = 0 is uphill).
      dtype: float dtype of every leaf.
      overrides: any scalar :class:`RoverParams` field (SI units; ``slope`` in rad wins over ``slope_deg``).

    Returns:
      validated :class:`RoverParams`.
    """
    if isinstance(soil, str):
        soil_params = tm.soil(soil, dtype)
    elif isinstance(soil, tm.SoilParams):
        soil_params = tm.SoilParams(*(jnp.asarray(leaf, dtype) for leaf in soil))
    else:
        raise ParameterError(f"rover.soil: expected a preset name or SoilParams, got {type(soil).__name__}")
    mass, wheelbase, half_track = 35.0, 0.446, 0.25
    values = dict(
        wheel_radius=0.14,
        wheel_width=0.165,
        half_track=half_track,
        wheelbase=wheelbase,
        caster_offset=0.03116,
        steer_axis_offset=0.36461,
        mass=mass,
        yaw_inertia=mass * (wheelbase**2 + (2.0 * half_track) ** 2) / 12.0,
        cg_height=0.20,
        wheel_inertia=0.05,
        motor_kp=50.0,
        motor_ki=2500.0,
        motor_torque_limit=30.0,
        steer_time_constant=0.05,
        steer_rate_limit=0.5,
        steer_limit=1.4,
        steer_offset=0.0,
        slope=math.radians(float(slope_deg)),
        gravity=9.81,
        slip_velocity_floor=5e-3,
        rest_velocity_scale=2e-3,
        lateral_relaxation_length=0.0,
    )
    values = fill_defaults(values, overrides, "rover")
    params = RoverParams(soil=soil_params, **{k: jnp.asarray(v, dtype) for k, v in values.items()})
    return validate_params(params)


def validate_params(params: RoverParams, prefix: str = "rover") -> RoverParams:
    """Finiteness and :data:`PARAM_RANGES`, the soil's ranges, a positive front-axle position a = L − l₁ − l₂, and
    that every static wheel load is positive and carried by the soil at every heading and steering angle; raises a
    one-line :class:`ParameterError` naming the field. Concrete values (outside ``jit``); batches elementwise."""
    if not isinstance(params, RoverParams):
        raise ParameterError(f"{prefix}: expected RoverParams, got {type(params).__name__}")
    check_ranges(params, PARAM_RANGES, prefix)
    tm.validate_soil(params.soil, f"{prefix}.soil")
    p = {name: np.asarray(getattr(params, name), np.float64) for name in PARAM_RANGES}
    ahead = p["wheelbase"] - p["caster_offset"] - p["steer_axis_offset"]
    if np.any(ahead <= 0):
        raise ParameterError(
            f"{prefix}.wheelbase: must exceed caster_offset + steer_axis_offset (the centre of mass must lie behind "
            f"the front axle), got a = L - l1 - l2 = {float(np.min(ahead)):g} m"
        )
    # Static loads at the worst cases: heading up/down/across the slope, steering at 0 and the limits.
    loads = []
    for heading in (0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi):
        for steer in (-1.0, 0.0, 1.0):
            loads.append(_static_loads_np(p, heading, steer * (p["steer_limit"] + np.abs(p["steer_offset"]))))
    loads = np.stack(loads)
    if np.any(loads <= 0):
        raise ParameterError(
            f"{prefix}.slope: a wheel lifts off (static load {float(np.min(loads)):g} N) at slope "
            f"{math.degrees(float(np.max(np.abs(p['slope'])))):g} deg with cg_height {float(np.max(p['cg_height'])):g} m"
        )
    if np.ndim(params.soil.n) == 0 and np.ndim(params.wheel_radius) == 0:
        wheel = tm.WheelParams(params.wheel_radius, params.wheel_width)
        slips = np.array([-0.9, 0.0, 1.0])
        try:
            tm.validate_operating_point(params.soil, wheel, float(np.max(loads)), slips, 0.0, prefix=f"{prefix}.wheel")
        except ParameterError as error:
            raise ParameterError(f"{prefix}.mass: the soil cannot carry the wheel loads ({error})") from None
    return params


def _static_loads_np(p, heading, steer):
    """NumPy twin of :func:`wheel_loads` for validation: (N_0, N_1, N_2) (3, ...)."""
    weight = p["mass"] * p["gravity"]
    g_x = -np.sin(p["slope"]) * np.cos(heading)
    g_y = np.sin(p["slope"]) * np.sin(heading)
    ahead = p["wheelbase"] - p["caster_offset"] - p["steer_axis_offset"]
    behind = p["steer_axis_offset"] + p["caster_offset"] * np.cos(steer)
    side = -p["caster_offset"] * np.sin(steer)
    normal = weight * np.cos(p["slope"])
    rear = (ahead * normal - p["cg_height"] * weight * g_x) / (ahead + behind)
    front = normal - rear
    difference = (p["cg_height"] * weight * g_y - side * rear) / p["half_track"]
    return np.stack([0.5 * (front + difference), 0.5 * (front - difference), rear])


def rest_state(pose=(0.0, 0.0, 0.0), dtype=jnp.float32) -> RoverState:
    """Rover at rest at ``pose`` (3,) [m, m, rad], PDW straight, motor integrators empty, no entry-angle warm
    start."""
    zeros3 = jnp.zeros(3, dtype)
    return RoverState(jnp.asarray(pose, dtype), zeros3, zeros3, zeros3, jnp.zeros((), dtype), zeros3, zeros3,
                      jnp.zeros((NUM_WHEELS, 2), dtype))


def rolling_state(params: RoverParams, speed, pose=(0.0, 0.0, 0.0), dtype=jnp.float32) -> RoverState:
    """Rover driving straight at ``speed`` [m/s] with every wheel at zero slip (r ω = speed), PDW straight."""
    state = rest_state(pose, dtype)
    speed = jnp.asarray(speed, dtype)
    return state._replace(
        body_velocity=jnp.stack([speed, jnp.zeros((), dtype), jnp.zeros((), dtype)]),
        wheel_speed=jnp.full((3,), speed / params.wheel_radius, dtype),
    )


# --------------------------------------------------------------------------------------------------------------
# Geometry, loads and forces


def wheel_positions(params: RoverParams, steer_angle):
    """(3, 2) [m] wheel-centre positions (x, y) in the body frame, origin at the centre of mass."""
    ahead = params.wheelbase - params.caster_offset - params.steer_axis_offset
    rear_x = -params.steer_axis_offset - params.caster_offset * jnp.cos(steer_angle)
    rear_y = -params.caster_offset * jnp.sin(steer_angle)
    x = jnp.stack([ahead, ahead, rear_x])
    y = jnp.stack([params.half_track, -params.half_track, rear_y])
    return jnp.stack([x, y], axis=-1)


def in_plane_gravity(params: RoverParams, heading):
    """(2,) [m/s²] gravity's component in the ground plane, in the body frame: −g sin α (cos ψ, −sin ψ)."""
    scale = -params.gravity * jnp.sin(params.slope)
    return jnp.stack([scale * jnp.cos(heading), -scale * jnp.sin(heading)])


def wheel_loads(params: RoverParams, heading, steer_angle):
    """(3,) [N] static normal loads (N_0, N_1, N_2) on the slope (module docstring).

    Solves Σ N_i = m g cos α, Σ x_i N_i = h m g_x, Σ y_i N_i = h m g_y with the contacts under the wheel centres of
    :func:`wheel_positions`.
    """
    positions = wheel_positions(params, steer_angle)
    ahead, rear_x, rear_y = positions[0, 0], positions[2, 0], positions[2, 1]
    gravity = in_plane_gravity(params, heading)
    normal = params.mass * params.gravity * jnp.cos(params.slope)
    rear = (ahead * normal - params.cg_height * params.mass * gravity[0]) / (ahead - rear_x)
    front = normal - rear
    difference = (params.cg_height * params.mass * gravity[1] - rear_y * rear) / params.half_track
    return jnp.stack([0.5 * (front + difference), 0.5 * (front - difference), rear])


class WheelContact(NamedTuple):
    """One wheel's contact (wheel frame): drawbar_pull, lateral_force [N], soil_torque [N m], slip [-],
    slip_angle [rad], sinkage [m]."""

    drawbar_pull: jax.Array
    lateral_force: jax.Array
    soil_torque: jax.Array
    slip: jax.Array
    slip_angle: jax.Array
    sinkage: jax.Array


SLIP_BOUNDS = (-0.9, 1.0)  # the wheel model's slip range (terramechanics.SLIP_RANGE)
SLIP_SOFT_BAND = 0.1  # [-] width of the exponential approach to each bound


def _soft_clip_slip(slip):
    """Slip [-] mapped C¹ into the wheel model's range (−0.9, 1): the identity on [−0.8, 0.9], an exponential approach
    to each bound within ``SLIP_SOFT_BAND`` of it (a hard clip's kink stalls the step's Newton iteration where the
    skidding force is steep, near s = −0.9). Changes only slips beyond −0.8 and 0.9."""
    low, high = SLIP_BOUNDS
    band = SLIP_SOFT_BAND
    lower_join, upper_join = low + band, high - band
    below = slip < lower_join
    above = slip > upper_join
    lower = low + band * jnp.exp((jnp.where(below, slip, lower_join) - lower_join) / band)
    upper = high - band * jnp.exp((upper_join - jnp.where(above, slip, upper_join)) / band)
    return jnp.where(below, lower, jnp.where(above, upper, slip))


def wheel_contact(
    params: RoverParams, load, wheel_speed, longitudinal_velocity, lateral_velocity, lateral_slip=None
) -> WheelContact:
    """Forces of one wheel on the soil from its spin and its centre's velocity (module docstring, Wheel–soil contact).

    The steady-state Wong–Reece wheel of :func:`jaxtrack.terramechanics.wheel_forces` is evaluated twice, for the
    contact geometry of forward travel at the slip s and for that of reverse travel (the wheel turned about the
    vertical: slip −s, forces mirrored), and the two are blended by the travel direction,
    w = ½ (1 + tanh(V_x / v_s)). Continuous in (ω, V_x, V_y) everywhere, including rest, reversing travel and a
    wheel spinning against its travel.

    Args:
      params: :class:`RoverParams` (soil, wheel size, regularisation ε and v_s).
      load: W [N]. wheel_speed: ω [rad/s].
      longitudinal_velocity, lateral_velocity: V_x, V_y [m/s], the wheel centre's velocity in the wheel frame.
      lateral_slip: t = tan β [-] in effect (:func:`lateral_slip_in_effect`); None: the steady value
        V_y/√(V_x² + ε²) of the paper's model.
      Scalars for one wheel, or arrays of one shape for as many independent wheels (each field of the result then
      has that shape).

    Returns:
      :class:`WheelContact`; slip and sinkage are the blend of the two geometries' values (slip in the travel
      direction: positive drives the wheel along its travel); slip_angle is arctan t.
    """
    return _wheel_contact(params, load, wheel_speed, longitudinal_velocity, lateral_velocity, lateral_slip)[0]


def steady_lateral_slip(params: RoverParams, longitudinal_velocity, lateral_velocity):
    """tan β [-] of the steady-state model, V_y/√(V_x² + ε²) (module docstring, Wheel–soil contact)."""
    return lateral_velocity / jnp.sqrt(longitudinal_velocity**2 + params.slip_velocity_floor**2)


def lateral_slip_in_effect(params: RoverParams, wheel_speed, longitudinal_velocity, lateral_velocity, previous, dt):
    """tan β [-] in effect at one wheel at the end of an interval ``dt`` [s] that started at ``previous`` (module
    docstring, Lateral slip at low speed).

    With σ = ``lateral_relaxation_length`` > 0, t relaxes towards the steady value t_ss over the rim travel
    ρ = √((r ω)² + ε²): ṫ = (ρ/σ)(t_ss − t), integrated by backward Euler with (ω, V_x, V_y) at the interval's end,
    t = (σ t₀ + ρ dt t_ss)/(σ + ρ dt); dt = 0 gives t₀ (the continuous-time state). With σ = 0, t = t_ss.

    Args:
      params: :class:`RoverParams`. wheel_speed: ω [rad/s]; longitudinal_velocity, lateral_velocity: V_x, V_y [m/s]
        (wheel frame), scalars at the interval's end. previous: t₀ [-]. dt: [s], ≥ 0.
    """
    steady, rim_speed, length, relaxing = _relaxation_terms(params, wheel_speed, longitudinal_velocity,
                                                            lateral_velocity)
    travel = dt * rim_speed
    relaxed = (length * previous + travel * steady) / jnp.where(relaxing, length + travel, 1.0)
    return jnp.where(relaxing, relaxed, steady)


def lateral_slip_rate(params: RoverParams, wheel_speed, longitudinal_velocity, lateral_velocity, lateral_slip):
    """ṫ [1/s] of one wheel's lateral slip in effect (:func:`lateral_slip_in_effect`): (ρ/σ)(t_ss − t), 0 when σ = 0
    (t is then the algebraic t_ss)."""
    steady, rim_speed, length, relaxing = _relaxation_terms(params, wheel_speed, longitudinal_velocity,
                                                            lateral_velocity)
    return jnp.where(relaxing, rim_speed / jnp.where(relaxing, length, 1.0) * (steady - lateral_slip), 0.0)


def _relaxation_terms(params: RoverParams, wheel_speed, longitudinal_velocity, lateral_velocity):
    """t_ss, the rim speed ρ = √((r ω)² + ε²) [m/s], σ [m] and whether σ > 0, for one wheel."""
    steady = steady_lateral_slip(params, longitudinal_velocity, lateral_velocity)
    rim_speed = jnp.sqrt((params.wheel_radius * wheel_speed) ** 2 + params.slip_velocity_floor**2)
    length = params.lateral_relaxation_length
    return steady, rim_speed, length, length > 0


def _wheel_contact(params: RoverParams, load, wheel_speed, longitudinal_velocity, lateral_velocity, lateral_slip=None,
                   entry_guess=None):
    """:func:`wheel_contact` and the entry angles θ₁ (..., 2) [rad] of its forward and reverse geometries;
    ``entry_guess`` (..., 2) starts their iterations (:func:`jaxtrack.terramechanics.entry_angle`; None: Bekker's
    guess). The wheel inputs are scalars or arrays of one shape (...), one wheel per element: the rover's three
    wheels and their two geometries are one (3, 2) evaluation of the wheel model, not two ``vmap`` levels (each of
    which batches the entry-angle iteration once more at trace time; see :func:`_linearise_step`)."""
    floor = params.slip_velocity_floor
    rim_speed = params.wheel_radius * wheel_speed
    denominator = jnp.maximum(jnp.maximum(jnp.abs(rim_speed), jnp.abs(longitudinal_velocity)), floor)
    slip = (rim_speed - longitudinal_velocity) / denominator  # forward-travel slip; reverse travel sees −s
    slips = _soft_clip_slip(jnp.stack([slip, -slip], axis=-1))
    # No clip on β (arctan bounds it by π/2): a clipped plateau would hide the lateral stiffness from the step's
    # Jacobian. |β| > 1 rad extrapolates Ishigami's model (it is fitted for moderate slip angles). β is even in V_x,
    # so both geometries see the same β (F_L is unchanged by the turn about the vertical, see the docstring).
    if lateral_slip is None:
        lateral_slip = steady_lateral_slip(params, longitudinal_velocity, lateral_velocity)
    slip_angle = jnp.arctan(lateral_slip)
    wheel = tm.WheelParams(params.wheel_radius, params.wheel_width)
    forces = tm.wheel_forces(params.soil, wheel, jnp.expand_dims(load, -1), slips, slip_angle[..., None], entry_guess)
    forward = 0.5 * (1.0 + jnp.tanh(longitudinal_velocity / params.rest_velocity_scale))
    weights = jnp.stack([forward, 1.0 - forward], axis=-1)
    mirror = jnp.stack([forward, forward - 1.0], axis=-1)  # the reverse geometry's F_DP and T point the other way

    def blend(by, geometries):  # Σ over the two geometries
        return jnp.einsum("...g,...g->...", by, geometries)

    contact = WheelContact(
        drawbar_pull=blend(mirror, forces.drawbar_pull),
        lateral_force=blend(weights, forces.lateral_force),
        soil_torque=blend(mirror, forces.torque),
        slip=blend(weights, slips),
        slip_angle=slip_angle,
        sinkage=blend(weights, forces.sinkage),
    )
    return contact, forces.entry_angle


def motor_torque(params: RoverParams, command, wheel_speed, motor_integral):
    """(3,) [N m] PI speed-loop torques sat(K_p (ω_c − ω) + K_i ξ, ± τ_max) and the unsaturated values (3,)."""
    unsaturated = params.motor_kp * (command - wheel_speed) + params.motor_ki * motor_integral
    limit = params.motor_torque_limit
    return jnp.clip(unsaturated, -limit, limit), unsaturated


def internal_force_torque(params: RoverParams, drawbar_pull, lateral_force, steer_angle):
    """Internal force and torque between the PDW and the body, paper 2 eq. (4).

    In the paper's clockwise convention (φ, F_L to the right): f_in = −F_DP cos φ + F_L sin φ,
    T_in = (F_DP sin φ + F_L cos φ)(l₁ cos φ + l₂). With φ = −δ and F_L,paper = −F_L (this module's frames)::

        f_in = −F_DP cos δ + F_L sin δ,   T_in = −(F_DP sin δ + F_L cos δ)(l₁ cos δ + l₂)

    f_in is minus the PDW's force along the body x (positive: the PDW drags the body), T_in minus its yaw moment
    about C from the body-lateral component (positive clockwise seen from above); both are the paper's numbers.

    Args:
      drawbar_pull, lateral_force: [N] the PDW's F_DP and F_L (wheel frame); steer_angle: δ [rad]; any
      broadcastable shapes.

    Returns:
      (f_in [N], T_in [N m]).
    """
    cos_s, sin_s = jnp.cos(steer_angle), jnp.sin(steer_angle)
    force = -drawbar_pull * cos_s + lateral_force * sin_s
    lever = params.caster_offset * cos_s + params.steer_axis_offset
    torque = -(drawbar_pull * sin_s + lateral_force * cos_s) * lever
    return force, torque


# --------------------------------------------------------------------------------------------------------------
# Continuous dynamics


class _Frozen(NamedTuple):
    """What one step holds constant: loads (3,), steering angle and rate, heading, commands, the lateral slips (3,)
    at the step's start and the interval (the step length; 0 for the continuous-time state derivative) over which
    they relax (:func:`lateral_slip_in_effect`)."""

    loads: jax.Array
    steer_angle: jax.Array
    steer_rate: jax.Array
    heading: jax.Array
    command: jax.Array
    lateral_slip: jax.Array
    relaxation_interval: jax.Array


def _wheel_kinematics(params: RoverParams, frozen: _Frozen, fast):
    """(3, 3) [rad/s, m/s, m/s]: each wheel's (ω, V_x, V_y), its spin and its centre's velocity in its wheel frame;
    affine in the fast states z (9,)."""
    velocity, wheel_speed = fast[0:3], fast[3:6]
    u, v, yaw_rate = velocity[0], velocity[1], velocity[2]
    positions = wheel_positions(params, frozen.steer_angle)
    cos_h, sin_h = _wheel_headings(frozen)
    body_vx = u - yaw_rate * positions[:, 1]
    body_vy = v + yaw_rate * positions[:, 0]
    longitudinal = cos_h * body_vx + sin_h * body_vy
    swing = jnp.stack([0.0, 0.0, -params.caster_offset]).astype(fast.dtype) * frozen.steer_rate
    lateral = -sin_h * body_vx + cos_h * body_vy + swing
    return jnp.stack([wheel_speed, longitudinal, lateral], axis=-1)


def _wheel_headings(frozen: _Frozen):
    zero = jnp.zeros_like(frozen.steer_angle)
    headings = jnp.stack([zero, zero, frozen.steer_angle])
    return jnp.cos(headings), jnp.sin(headings)


def _contact_vector(params: RoverParams, load, kinematics, previous_slip, interval, entry_guess=None):
    """The wheels' (F_DP, F_L, T, slip, slip angle, sinkage) (3, 6) from their loads (3,), their (ω, V_x, V_y) (3, 3)
    (rows: wheels), their lateral slips relaxed from ``previous_slip`` (3,) over ``interval``
    (:func:`lateral_slip_in_effect`), and their entry angles (3, 2) (:func:`_wheel_contact`). Row i depends on
    wheel i's inputs only."""
    wheel_speed, longitudinal, lateral = kinematics[..., 0], kinematics[..., 1], kinematics[..., 2]
    lateral_slip = lateral_slip_in_effect(params, wheel_speed, longitudinal, lateral, previous_slip, interval)
    contact, entry = _wheel_contact(params, load, wheel_speed, longitudinal, lateral, lateral_slip, entry_guess)
    return jnp.stack(list(contact[:3]) + list(contact[3:]), axis=-1), entry


def _fast_rates(params: RoverParams, frozen: _Frozen, fast, wheel_forces):
    """d/dt of the fast states z (9,) given the wheel forces (3, 3) [N, N, N m] (rows: wheels; F_DP, F_L, T), and the
    motor torques (3,)."""
    velocity, wheel_speed, integral = fast[0:3], fast[3:6], fast[6:9]
    u, v, yaw_rate = velocity[0], velocity[1], velocity[2]
    drawbar_pull, lateral_force, soil_torque = wheel_forces[:, 0], wheel_forces[:, 1], wheel_forces[:, 2]
    positions = wheel_positions(params, frozen.steer_angle)
    cos_h, sin_h = _wheel_headings(frozen)
    force_x = drawbar_pull * cos_h - lateral_force * sin_h
    force_y = drawbar_pull * sin_h + lateral_force * cos_h
    gravity = in_plane_gravity(params, frozen.heading)
    moment = jnp.sum(positions[:, 0] * force_y - positions[:, 1] * force_x)
    acceleration = jnp.stack(
        [
            jnp.sum(force_x) / params.mass + gravity[0] + v * yaw_rate,
            jnp.sum(force_y) / params.mass + gravity[1] - u * yaw_rate,
            moment / params.yaw_inertia,
        ]
    )
    torque, unsaturated = motor_torque(params, frozen.command, wheel_speed, integral)
    spin = (torque - soil_torque) / params.wheel_inertia
    error = frozen.command - wheel_speed
    winding_up = (jnp.abs(unsaturated) > params.motor_torque_limit) & (jnp.sign(error) == jnp.sign(unsaturated))
    integral_rate = jnp.where(winding_up, 0.0, error)
    return jnp.concatenate([acceleration, spin, integral_rate]), torque


def _fast_rhs(params: RoverParams, frozen: _Frozen, fast):
    """d/dt of the fast states z (9,) and the wheel forces (9,) = (F_DP (3), F_L (3), T (3)) plus contacts."""
    contact, _ = _contact_vector(
        params, frozen.loads, _wheel_kinematics(params, frozen, fast), frozen.lateral_slip, frozen.relaxation_interval
    )
    rate, torque = _fast_rates(params, frozen, fast, contact[:, :3])
    record = WheelContact(*(contact[:, k] for k in range(6)))
    return rate, (contact[:, :3].T.reshape(-1), record, torque)


def _steer_target(params: RoverParams, control: RoverControl):
    return jnp.clip(control.steer_angle, -params.steer_limit, params.steer_limit) + params.steer_offset


def _steer_rate(params: RoverParams, steer_angle, control: RoverControl):
    """δ̇ [rad/s] of the rate-limited first-order steering servo."""
    lag = (_steer_target(params, control) - steer_angle) / params.steer_time_constant
    return jnp.clip(lag, -params.steer_rate_limit, params.steer_rate_limit)


def _fast_vector(state: RoverState):
    return jnp.concatenate([state.body_velocity, state.wheel_speed, state.motor_integral])


def state_derivative(params: RoverParams, state: RoverState, control: RoverControl) -> RoverState:
    """Continuous-time dynamics d(state)/dt (module docstring), loads from the static balance at (ψ, δ).

    Args:
      params: :class:`RoverParams`; state: :class:`RoverState`; control: :class:`RoverControl`.

    Returns:
      :class:`RoverState` of time derivatives (same structure, units per second).
    """
    steer_rate = _steer_rate(params, state.steer_angle, control)
    heading = state.pose[2]
    frozen = _continuous_frozen(params, state, steer_rate, control)
    fast = _fast_vector(state)
    rate, _ = _fast_rhs(params, frozen, fast)
    kinematics = _wheel_kinematics(params, frozen, fast)
    slip_rate = lateral_slip_rate(params, kinematics[:, 0], kinematics[:, 1], kinematics[:, 2], state.lateral_slip)
    u, v = state.body_velocity[0], state.body_velocity[1]
    pose_rate = jnp.stack(
        [u * jnp.cos(heading) - v * jnp.sin(heading), u * jnp.sin(heading) + v * jnp.cos(heading), state.body_velocity[2]]
    )
    return RoverState(pose_rate, rate[0:3], rate[3:6], state.wheel_speed, steer_rate, rate[6:9], slip_rate,
                      jnp.zeros_like(state.entry_angle))


def _continuous_frozen(params: RoverParams, state: RoverState, steer_rate, control: RoverControl) -> _Frozen:
    """:class:`_Frozen` of the continuous-time dynamics at ``state``: loads at (ψ, δ), lateral slips of the state
    (no relaxation interval)."""
    heading = state.pose[2]
    return _Frozen(
        wheel_loads(params, heading, state.steer_angle), state.steer_angle, steer_rate, heading, control.wheel_speed,
        state.lateral_slip, jnp.zeros_like(heading),
    )


# --------------------------------------------------------------------------------------------------------------
# Discrete stepper

# Tolerances on the Newton corrections of (u, v, ω_z, ω_0..2, ξ_0..2) [m/s, m/s, rad/s, rad/s, rad] in float32 (a few
# hundred ulps of the forces' rounding, far below the step's own error); float64 uses them times √(eps64/eps32)
# ≈ 4.3e-5. The line search weights the residual by the float32 values.
_CORRECTION_TOLERANCE = np.array([1e-6, 1e-6, 1e-5, 1e-5, 1e-5, 1e-5, 1e-7, 1e-7, 1e-7])
NEWTON_TRIPS = 32  # the most residual-and-Jacobian evaluations of one step's Newton solve
STEP_LENGTH_GROWTH = 4.0  # after an accepted trial of length λ < 1 the next trial has length min(4 λ, 1)


class _StepContact(NamedTuple):
    """The contact a step reports: forces (9,) = (F_DP, F_L, T) of the three wheels, slip, slip_angle, sinkage and
    motor_torque (3,) each."""

    forces: jax.Array
    slip: jax.Array
    slip_angle: jax.Array
    sinkage: jax.Array
    motor_torque: jax.Array


def _step_contact(params: RoverParams, frozen: _Frozen, fast) -> _StepContact:
    _, (forces, contact, torque) = _fast_rhs(params, frozen, fast)
    return _StepContact(forces, contact.slip, contact.slip_angle, contact.sinkage, torque)


class _NewtonCarry(NamedTuple):
    point: jax.Array  # the best accepted point
    merit: jax.Array  # ½‖r/tol‖² there
    direction: jax.Array  # the Newton correction from it
    contact: _StepContact  # its contact
    next_contact: _StepContact  # the contact linearised to point + direction
    first_step: jax.Array  # guess + the first correction: the linearly implicit Euler step
    first_contact: _StepContact  # the contact linearised there
    accepted: jax.Array  # how many trial points were accepted (the guess included)
    length: jax.Array  # the step length of the next trial
    trips: jax.Array
    converged: jax.Array
    entry: jax.Array  # (3, 2) entry angles of the last linearisation, where the next one's iterations start


def _newton(linearise, guess, entry_start) -> _NewtonCarry:
    """Backward-Euler root by Newton's method with a backtracking line search; ``linearise(z, entry_guess)`` returns
    the residual, its Jacobian, the contact, the contact's Jacobian and the entry angles at z (:func:`_linearise_step`).

    Each trip linearises at one trial point and takes the Newton correction there; trip 0 evaluates ``guess`` (the
    previous state), so the first correction is the linearly implicit Euler step. A trial is accepted if the weighted
    merit ½‖r/tol‖² fell by the Armijo factor (1 − 2·10⁻⁴ λ); the next trial is then the correction from it at length
    min(4 λ, 1) (``STEP_LENGTH_GROWTH``; the full correction after a full step), otherwise λ shrinks to the minimiser
    of the interpolating quadratic, kept in [0.01 λ, 0.5 λ]. The loop (a
    ``lax.while_loop``: ``custom_root`` differentiates the root, not the iterations) stops once an accepted point's
    correction is within the tolerances — the returned point and contact then include that last correction
    (linearised contact; the error is quadratic in the correction) — or after ``NEWTON_TRIPS`` trips, returning the
    best accepted point, or the linearly implicit step if no correction was accepted (rather than standing still),
    and ``converged`` False (reported per sub-step as :attr:`RoverOutput.unconverged`).

    Why the step length grows from the last accepted one instead of returning to 1 (2026-12-18): where the rover
    stalls within the travel-direction blend (V_x ≈ v_s, front wheels spinning, e.g. lunar_nominal at 10°), the
    full correction overshoots by an order of magnitude in the merit at every trip. Restarting each trip at λ = 1
    spent every other trip on a rejected full step: such sub-steps needed up to 32 linearisations (one batch of 24
    rollouts of ``pdw_task1``/VFC over the bundled sweep's six soils × slopes −5, 0, 5, 10°, 6 s, float32: 32 on
    lunar_nominal at 10°, 16 on dry_sand at 10°), and the limit of 8 then in force left 41 % of the lunar rollout's
    sub-steps unconverged (dry_sand 2.4 %), a best point off by ~10⁻⁴ m/s in u and ~3·10⁻³ rad/s in ω; over a
    20 s run of ``pdw_task1`` on lunar_nominal at 10° VFC's mean |f_in| came out 2.14 N instead of the converged
    0.67 N (the same at limits 32 and 128). With the growth by 4 the same rollouts need at most 12 and 11, and the
    batch 4.2 linearisations per sub-step (the batch's slowest lane) instead of 5.0 at a limit of 128 (growth by 2:
    at most 10, 4.4; by 3: 11, 4.2); a sub-step that converges with full steps is unchanged.

    Each linearisation after the first starts the wheels' entry-angle iterations from the entry angles of the one
    before (a warm start: the trial points of one step are close, so 2 trips instead of 6 from Bekker's guess); the
    roots, hence the results, are the same to float rounding, and each element's depend only on its own trials.
    The first starts them at ``entry_start`` (3, 2) [rad], the previous step's last angles
    (:attr:`RoverState.entry_angle`; where not > 0, Bekker's guess).
    """
    dtype = guess.dtype
    scale = jnp.asarray(_CORRECTION_TOLERANCE, dtype)
    tolerance = scale * jnp.sqrt(jnp.finfo(dtype).eps / jnp.finfo(jnp.float32).eps).astype(dtype)

    def evaluate(point, entry_guess):
        value, jacobian, contact, contact_jacobian, entry = linearise(point, entry_guess)
        direction = -_solve_step_matrix(jacobian, value)
        next_contact = jax.tree.map(lambda c, j: c + j @ direction, contact, contact_jacobian)
        return jnp.sum((value / scale) ** 2), direction, contact, next_contact, entry

    # The carry starts batched wherever ``guess`` is under ``vmap`` (its placeholders are +0 built from ``guess``, not
    # constants): a while carry that turns batched in the body makes JAX batch the body, here the whole linearisation,
    # a second time. The contact's shapes are written out rather than read by ``jax.eval_shape(evaluate, ...)``, which
    # traces the linearisation once more. Both together: the rover loop's forward trace 8.3 s -> 6.5 s, its gradient
    # 20.2 s -> 16.7 s (bench loop, batch 64, 2026-12-18); the compiled program computes the same bits.
    zero = jnp.where(jnp.isnan(guess[0]), 0.0, 0.0).astype(dtype)

    def zeros(*shape):
        return jnp.broadcast_to(zero, shape)

    contact_zeros = _StepContact(zeros(3 * NUM_WHEELS), zeros(NUM_WHEELS), zeros(NUM_WHEELS), zeros(NUM_WHEELS),
                                 zeros(NUM_WHEELS))
    start = _NewtonCarry(guess, zero + jnp.inf, zeros(*guess.shape), contact_zeros, contact_zeros, guess,
                         contact_zeros, zero.astype(jnp.int32), zero, jnp.zeros((), jnp.int32), zero != 0.0,
                         jax.lax.stop_gradient(entry_start).astype(dtype) + zero)

    def unfinished(carry):
        return (~carry.converged) & (carry.trips < NEWTON_TRIPS)

    def trip(carry):
        trial = carry.point + carry.length * carry.direction
        merit, direction, contact, next_contact, entry = evaluate(trial, carry.entry)
        accept = merit <= (1.0 - 2e-4 * carry.length) * carry.merit  # False for NaN
        # Rejected: the minimiser of the quadratic through g(0) = m, g'(0) = −2m (Newton direction) and g(λ), kept in
        # [0.01 λ, 0.5 λ] (Dennis & Schnabel, Numerical Methods for Unconstrained Optimization, §6.3.2).
        quadratic = carry.merit * carry.length**2 / (merit - carry.merit + 2.0 * carry.merit * carry.length)
        shorter = jnp.clip(jnp.where(jnp.isfinite(quadratic), quadratic, 0.0), 0.01 * carry.length, 0.5 * carry.length)

        def pick(new, old):
            return jax.tree.map(lambda a, b: jnp.where(accept, a, b), new, old)

        first = carry.trips == 0
        grown = jnp.where(first, 1.0, jnp.minimum(STEP_LENGTH_GROWTH * carry.length, 1.0))
        return _NewtonCarry(
            point=pick(trial, carry.point),
            merit=pick(merit, carry.merit),
            direction=pick(direction, carry.direction),
            contact=pick(contact, carry.contact),
            next_contact=pick(next_contact, carry.next_contact),
            first_step=jnp.where(first, trial + direction, carry.first_step),
            first_contact=jax.tree.map(lambda a, b: jnp.where(first, a, b), next_contact, carry.first_contact),
            accepted=carry.accepted + accept.astype(jnp.int32),
            length=jnp.where(accept, grown, shorter),
            trips=carry.trips + 1,
            converged=accept & jnp.all(jnp.abs(direction) <= tolerance),
            entry=entry,
        )

    final = jax.lax.while_loop(unfinished, trip, start)
    # Converged: the last correction applied. Not converged but some correction accepted: the best point. None
    # accepted (the guess is still the best): the linearly implicit Euler step rather than standing still.
    stuck = final.accepted <= 1
    point = jnp.where(final.converged, final.point + final.direction, jnp.where(stuck, final.first_step, final.point))

    def choose(converged, stuck_value, best):
        return jnp.where(final.converged, converged, jnp.where(stuck, stuck_value, best))

    contact = jax.tree.map(choose, final.next_contact, final.first_contact, final.contact)
    return final._replace(point=point, contact=contact)


# The step matrix I − h ∂f/∂z is bordered block-diagonal: wheel i's spin ω_i and motor integral ξ_i (the 2×2 block
# (3 + i, 6 + i)) depend on the body velocities (u, v, ω_z) and on each other, not on another wheel's (the motor PI
# reads its own wheel; the soil forces depend on the wheel's own (ω, V_x, V_y)), and the body velocities depend on
# every wheel's spin through its forces. So the (ω_i, ξ_i) are eliminated first, then the 3×3 Schur complement on
# (u, v, ω_z) (small_linalg.solve_bordered). The same holds for the transposed matrix of the reverse-mode solve.
_BODY_STATES = (0, 1, 2)
_WHEEL_BLOCKS = tuple((3 + wheel, 6 + wheel) for wheel in range(3))


def _solve_step_matrix(matrix, rhs):
    """x (9,) with the step matrix (9, 9) · x = rhs (9,), or its transpose, by the bordered block-diagonal
    elimination of :func:`jaxtrack.small_linalg.solve_bordered`: border (u, v, ω_z), one 2×2 block (ω_i, ξ_i) per
    wheel (the comment above says why the blocks do not couple; ``tests/test_rover.py`` checks the Jacobian's
    inter-wheel entries are exactly 0). Wheel i's block is [[1 + h (K_p + ∂T_i/∂ω_i)/I_w, −h K_i/I_w], [h, 1]]
    (K_p, K_i → 0 while the motor saturates; the second row's h → 0 while its integration is held), of determinant
    ≥ 1 wherever the soil torque does not fall as the wheel spins faster, so its elimination needs no pivoting
    across blocks. Until 2026-12-18 this was the dense 9×9 elimination with partial pivoting
    (:func:`jaxtrack.small_linalg.solve`: ~550 selects of row swaps and ~320 multiply-adds per solve, against ~60
    and ~160 here); the run time is the same (the wheel–soil model dominates), the compiles are shorter (bench
    rover forward at batch 1024: 21.4 → 16.0–16.4 s; the float64 gradient and forward-mode test of
    ``tests/test_tune_rover.py``: 120 → 94 s), and the states agree to rounding (Task 1's float32 metrics to
    1.1e-6 relative)."""
    return small_linalg.solve_bordered(matrix, rhs, _BODY_STATES, _WHEEL_BLOCKS)


def _dense_tangent_solve(linear, rhs):
    """Solve linear(x) = rhs for the 9 fast states with the matrix of ``linear`` (I − h ∂f/∂z at the root, or its
    transpose for reverse mode) by :func:`_solve_step_matrix` (written out in scalars: LAPACK's batched solve
    deadlocks over several host devices)."""
    return _solve_step_matrix(jax.jacfwd(linear)(jnp.zeros_like(rhs)), rhs)


@jax.custom_jvp
def _contact_at(params: RoverParams, frozen: _Frozen, fast, solved: _StepContact) -> _StepContact:
    """The contact at the step's end ``fast``: the value ``solved`` by the Newton solve (no extra evaluation), the
    derivatives of :func:`_step_contact` there (``solved``'s own tangent is ignored)."""
    del params, frozen, fast
    return solved


@_contact_at.defjvp
def _contact_at_jvp(primals, tangents):
    params, frozen, fast, solved = primals
    params_dot, frozen_dot, fast_dot, _ = tangents
    _, contact_dot = jax.jvp(_step_contact, (params, frozen, fast), (params_dot, frozen_dot, fast_dot))
    return solved, contact_dot


def _linearise_step(params: RoverParams, frozen: _Frozen, fast, dt, point, entry_guess=None):
    """Backward-Euler residual r = z − z₀ − h f(z) at ``point`` z, its Jacobian I − h ∂f/∂z, the step contact and its
    Jacobian (9 columns each), and the wheels' entry angles (3, 2) [rad] (forward and reverse geometry), which the
    next linearisation may pass back as ``entry_guess`` (3, 2) to start its entry-angle iterations there (None:
    Bekker's guess). Each wheel's contact depends on z only through that wheel's (ω, V_x, V_y), affine in z, so the
    wheel model is differentiated (forward mode) along 3 tangents and the chain rule assembles the rest: tangent k
    moves the k-th of (ω, V_x, V_y) of all three wheels at once, and since row i of the contact depends on wheel i's
    inputs only (:func:`_contact_vector`), its derivative along tangent k is ∂(row i)/∂(wheel i's k-th input). That
    is 3 tangents per wheel instead of a plain ``jacfwd``'s 9, the same Jacobian, and no ``vmap`` over the wheels:
    until 2026-12-23 each wheel's Jacobian was a ``jacfwd`` under a ``vmap`` over the wheels (and
    the two geometries under another), which made JAX batch the entry-angle iteration two levels more at trace time.
    Measured against that (AMD EPYC VM, alternating runs, the same programs to rounding: float64 states of
    ``pdw_task1`` within 1e-13 relative over 400 steps): ``pdw_task1``'s closed-loop step traces in 1.9–2.8 s instead
    of 3.5–5.0 s (under a batch ``vmap`` 2.8–3.4 s instead of 4.5–5.3 s); the float64 tuning gradient of ``tests/test_tune_rover.py`` traces in 21.5–22.2 s instead of
    25.4–27.4 s and lowers in 1.4–1.5 s instead of 2.0 s (its XLA compile, 33–39 s, unchanged); the bench's rover
    forward compiles in 15.1–17.8 s instead of 18.3–20.5 s at batch 1024 and 4096 (run time within the VM's noise);
    ``tests/test_rover.py`` with ``tests/test_pdw_tasks.py`` on one core took 366 and 314 s instead of 405 and
    360 s."""

    def kinematics_of(z):
        return _wheel_kinematics(params, frozen, z)

    def wheels_of(kinematics):
        return _contact_vector(params, frozen.loads, kinematics, frozen.lateral_slip, frozen.relaxation_interval,
                               entry_guess)

    def rates_of(z, wheel_forces):
        rates = _fast_rates(params, frozen, z, wheel_forces)
        return rates, rates

    kinematics = kinematics_of(point)
    kinematics_z = jax.jacfwd(kinematics_of)(point)  # (3, 3, 9)

    def along(direction):  # the contact (3, 6), its tangent along (ω, V_x, V_y) = direction for every wheel, entry
        tangent = jnp.broadcast_to(direction, kinematics.shape)
        contact, contact_dot, entry = jax.jvp(wheels_of, (kinematics,), (tangent,), has_aux=True)
        return (contact, entry), contact_dot

    (wheel, entry), wheel_k = jax.vmap(along, out_axes=((None, None), -1))(
        jnp.eye(3, dtype=point.dtype)
    )  # (3, 6, 3)
    wheel_z = jnp.einsum("wok,wkz->woz", wheel_k, kinematics_z)  # (3, 6, 9)
    ((rate_z, rate_f), (torque_z, torque_f)), (rate, torque) = jax.jacfwd(
        rates_of, argnums=(0, 1), has_aux=True
    )(point, wheel[:, :3])
    forces_z = wheel_z[:, :3]
    rate_jacobian = rate_z + jnp.einsum("iwk,wkz->iz", rate_f, forces_z)
    torque_jacobian = torque_z + jnp.einsum("iwk,wkz->iz", torque_f, forces_z)
    value = point - fast - dt * rate
    jacobian = jnp.eye(FAST_STATES, dtype=point.dtype) - dt * rate_jacobian
    contact = _StepContact(wheel[:, :3].T.reshape(-1), wheel[:, 3], wheel[:, 4], wheel[:, 5], torque)
    contact_jacobian = _StepContact(
        jnp.transpose(forces_z, (1, 0, 2)).reshape(3 * NUM_WHEELS, FAST_STATES),
        wheel_z[:, 3], wheel_z[:, 4], wheel_z[:, 5], torque_jacobian,
    )
    return value, jacobian, contact, contact_jacobian, entry


def _steering_and_frozen(params: RoverParams, state: RoverState, control: RoverControl, dt):
    """Step item 1 (module docstring, Integrator): the steering angle δ⁺ at the step's end and what the step holds
    constant (:class:`_Frozen`: loads and geometry at δ_mid, the average steering rate, the heading, the commands,
    the lateral slips at the step's start relaxing over dt)."""
    target = _steer_target(params, control)
    decay = jnp.exp(-dt / params.steer_time_constant)
    reach = params.steer_rate_limit * dt
    steer = state.steer_angle + jnp.clip((target - state.steer_angle) * (1.0 - decay), -reach, reach)
    steer_rate = (steer - state.steer_angle) / dt
    steer_mid = 0.5 * (state.steer_angle + steer)
    heading = state.pose[2]
    return steer, _Frozen(wheel_loads(params, heading, steer_mid), steer_mid, steer_rate, heading, control.wheel_speed,
                          state.lateral_slip, dt)


def step(params: RoverParams, state: RoverState, control: RoverControl, dt) -> tuple[RoverState, RoverOutput]:
    """Advance one rover by one sub-step ``dt`` [s] under zero-order-hold commands (module docstring, Integrator).

    Args:
      params: :class:`RoverParams`; state: :class:`RoverState`; control: :class:`RoverControl`; dt: [s].

    Returns:
      (new :class:`RoverState`, :class:`RoverOutput` of the step).
    """
    dtype = state.pose.dtype
    dt = jnp.asarray(dt, dtype)
    steer, frozen = _steering_and_frozen(params, state, control, dt)
    steer_mid, heading = frozen.steer_angle, frozen.heading
    fast = _fast_vector(state)

    def residual(new_fast):
        return new_fast - fast - dt * _fast_rhs(params, frozen, new_fast)[0]

    # The Newton solve, outside ``custom_root`` (which differentiates the residual, not the iterations) on
    # stop-gradient inputs, its result tagged for the engine's checkpoint policy: reverse mode keeps it instead of
    # re-running the iterations when it recomputes the step. ``custom_root`` starts from ``fast`` as its guess.
    final = _newton(functools.partial(_linearise_step, *jax.lax.stop_gradient((params, frozen, fast, dt))),
                    *jax.lax.stop_gradient((fast, state.entry_angle)))
    final = checkpoint_name(final, IMPLICIT_ROOT)

    def solve(_, guess):
        del guess  # the root above
        # The flag as a float: custom_root gives its aux a zero tangent of the aux's own dtype (bool breaks jvp).
        return final.point, (final.contact, jnp.where(final.converged, 0.0, 1.0).astype(dtype), final.entry)

    new_fast, (solved, unconverged, entry) = jax.lax.custom_root(residual, fast, solve, _dense_tangent_solve,
                                                                 has_aux=True)
    end = _contact_at(params, frozen, new_fast, solved)

    velocity, wheel_speed, integral = new_fast[0:3], new_fast[3:6], new_fast[6:9]
    mid_heading = heading + 0.5 * dt * velocity[2]
    cos_h, sin_h = jnp.cos(mid_heading), jnp.sin(mid_heading)
    pose = state.pose + dt * jnp.stack(
        [velocity[0] * cos_h - velocity[1] * sin_h, velocity[0] * sin_h + velocity[1] * cos_h, velocity[2]]
    )
    kinematics = _wheel_kinematics(params, frozen, new_fast)
    lateral_slip = lateral_slip_in_effect(params, kinematics[:, 0], kinematics[:, 1], kinematics[:, 2],
                                          frozen.lateral_slip, dt)
    new_state = RoverState(
        pose, velocity, wheel_speed, state.wheel_angle + dt * wheel_speed, steer, integral, lateral_slip,
        jax.lax.stop_gradient(entry),
    )

    drawbar_pull, lateral_force, soil_torque = end.forces[0:3], end.forces[3:6], end.forces[6:9]
    internal_force, internal_torque = internal_force_torque(params, drawbar_pull[2], lateral_force[2], steer_mid)
    body_rate = (velocity - state.body_velocity) / dt
    specific_force = jnp.stack(
        [body_rate[0] - velocity[1] * velocity[2], body_rate[1] + velocity[0] * velocity[2]]
    )
    output = RoverOutput(
        drawbar_pull=drawbar_pull,
        lateral_force=lateral_force,
        soil_torque=soil_torque,
        motor_torque=end.motor_torque,
        slip=end.slip,
        slip_angle=end.slip_angle,
        sinkage=end.sinkage,
        load=frozen.loads,
        internal_force=internal_force,
        internal_torque=internal_torque,
        specific_force=specific_force,
        unconverged=jax.lax.stop_gradient(unconverged),
    )
    return new_state, output


def contact_output(params: RoverParams, state: RoverState, control: RoverControl | None = None) -> RoverOutput:
    """Forces and contacts at ``state`` itself (no step; specific force from :func:`state_derivative`)."""
    dtype = state.pose.dtype
    if control is None:
        control = RoverControl(jnp.zeros(3, dtype), jnp.asarray(state.steer_angle - params.steer_offset, dtype))
    steer_rate = _steer_rate(params, state.steer_angle, control)
    frozen = _continuous_frozen(params, state, steer_rate, control)
    rate, (_, contact, torque) = _fast_rhs(params, frozen, _fast_vector(state))
    velocity = state.body_velocity
    internal_force, internal_torque = internal_force_torque(
        params, contact.drawbar_pull[2], contact.lateral_force[2], state.steer_angle
    )
    specific_force = jnp.stack([rate[0] - velocity[1] * velocity[2], rate[1] + velocity[0] * velocity[2]])
    return RoverOutput(
        contact.drawbar_pull, contact.lateral_force, contact.soil_torque, torque, contact.slip, contact.slip_angle,
        contact.sinkage, frozen.loads, internal_force, internal_torque, specific_force, jnp.zeros((), dtype),
    )


def zero_output(params: RoverParams, state: RoverState) -> RoverOutput:
    """Output before the first step: the contact at the initial state with zero speed commands and the steering
    held (so a rover started rolling reads its real forces at tick 0)."""
    return contact_output(params, state)


@dataclasses.dataclass(frozen=True)
class RoverVehicle:
    """The rover plant as an engine component (no numeric state: parameters are passed to each call).

    ``preferred_cpu_vector_width`` (class attribute, bits; :func:`jaxtrack.engine.cpu_vector_width`): 0, XLA's
    default, on every CPU. With 512-bit vectors the rover loop runs slower: 8,611 against 12,235 control steps/s
    (batch 4096, 10 steps, two host devices, 2026-12-24, the project's Zen 5 VM), as it did on the Intel Xeon VM
    (2026-12-18, README).

    ``cpu_compile_options`` (class attribute; :func:`jaxtrack.engine.plant_compile_options`): no YNNPACK fusions
    (``xla_cpu_experimental_ynn_fusion_type`` empty). XLA:CPU hands reductions to YNNPACK together with the
    elementwise operations that feed them, but only those: every other operand is first written to memory. The
    wheel model's node sums are of long expressions (a Jacobian's column of the vertical force reads 26 node arrays
    of the batch), so those fusions were memory-bound, ~7 % of the loop each; without them XLA fuses each node
    sum into the kernel that computes its integrand. Measured (2026-12-25, the project's Zen 5 VM, batch 1024,
    10 control steps, two host devices, 12 in-process rounds alternating): ×1.27 (quartiles 1.20–1.37) on the
    wheel model of that day; the states move by float rounding (sum order), ≤ 4e-7. The tracked loops keep
    YNNPACK's fusions (without them ×1.03, quartiles 0.97–1.06 on the circle at batch 4096: not worth a
    difference). Every loop, this one included, also compiles with :data:`jaxtrack.engine.CPU_COMPILE_OPTIONS`.

    ``checkpoint_substeps`` (class attribute; :func:`jaxtrack.engine.checkpoint_substeps`): False. Checkpointing
    the rover's sub-steps inside the checkpointed control step did not make its gradient faster, the wheel model
    being costly to linearise again (2026-12-25, the project's Zen 5 VM, two host devices, 10 control steps,
    in-process rounds alternating): at batch 1024 ×0.92 (quartiles 0.87–0.97, 5 rounds) and ×1.006 (0.93–1.11, 9
    rounds), at batch 4096 ×0.956 (0.93–0.98, 5 rounds); XLA's temporaries would be 23 % smaller (203 MB against
    264 at 4096) and the gradient's compile ~15 s shorter.
    """

    preferred_cpu_vector_width: ClassVar[int] = 0
    checkpoint_substeps: ClassVar[bool] = False
    cpu_compile_options: ClassVar[tuple] = (("xla_cpu_experimental_ynn_fusion_type", ""),)

    def step(self, params: RoverParams, state: RoverState, control: RoverControl, dt):
        """:func:`step`; ``control`` is a :class:`RoverControl`."""
        return step(params, state, control, dt)

    def zero_output(self, params: RoverParams, state: RoverState) -> RoverOutput:
        """:func:`zero_output`."""
        return zero_output(params, state)


def state_to_vector(state: RoverState):
    """Flatten a :class:`RoverState` to (19,) [X, Y, ψ, u, v, ω_z, ω_0..2, θ_0..2, δ, ξ_0..2, t_0..2] (the physical
    state: the solver's entry-angle warm start is left out)."""
    return jnp.concatenate(
        [state.pose, state.body_velocity, state.wheel_speed, state.wheel_angle, state.steer_angle[None],
         state.motor_integral, state.lateral_slip]
    )


def vector_to_state(vector) -> RoverState:
    """Inverse of :func:`state_to_vector` (no entry-angle warm start)."""
    return RoverState(vector[0:3], vector[3:6], vector[6:9], vector[9:12], vector[12], vector[13:16], vector[16:19],
                      jnp.zeros((NUM_WHEELS, 2), vector.dtype))


# --------------------------------------------------------------------------------------------------------------
# Sensors


class RoverSensorParams(NamedTuple):
    """Six-axis force sensor at the PDW axle (paper: SRI 3705C) and the encoders (HEDM 5540).

    Fields:
      force_noise_std: [N] white noise per sample on F_DP and F_L.
      force_bias_std: [N] std of a constant per-rollout bias per axis (drawn from the init key).
    """

    force_noise_std: jax.Array
    force_bias_std: jax.Array


class RoverSensorState(NamedTuple):
    """force_bias: (2,) [N] the per-rollout bias of (F_DP, F_L)."""

    force_bias: jax.Array


class RoverMeasurement(NamedTuple):
    """What a controller sees at one tick.

    Fields:
      drawbar_pull: () [N] F_DP at the PDW (wheel frame, averaged over the last control period, plus noise).
      lateral_force: () [N] F_L at the PDW (same).
      wheel_speed: (3,) [rad/s] encoder wheel speeds at the tick.
      steer_angle: () [rad] steering encoder at the tick.
    """

    drawbar_pull: jax.Array
    lateral_force: jax.Array
    wheel_speed: jax.Array
    steer_angle: jax.Array


SENSOR_RANGES = {"force_noise_std": (0.0, 1e4), "force_bias_std": (0.0, 1e4)}


def sensor_default_params(dtype=jnp.float32, **overrides) -> RoverSensorParams:
    """Force noise 0.5 N per sample (≈ 0.25 % of a 200 N full scale, the order of a strain-gauge 6-axis sensor's
    noise), no bias; validated."""
    values = fill_defaults(dict(force_noise_std=0.5, force_bias_std=0.0), overrides, "rover-sensor")
    params = RoverSensorParams(**{k: jnp.asarray(v, dtype) for k, v in values.items()})
    check_ranges(params, SENSOR_RANGES, "rover_sensors")
    return params


def sensors_init(params: RoverSensorParams, plant_state: RoverState, key) -> RoverSensorState:
    """Draw the per-rollout force bias from ``key``."""
    dtype = plant_state.pose.dtype
    return RoverSensorState(params.force_bias_std * jax.random.normal(key, (2,), dtype))


def sensors_step(params: RoverSensorParams, state: RoverSensorState, plant_state: RoverState, plant_output, time, key):
    """Sample the PDW force sensor (the plant output averaged over the last control period, an ideal anti-aliasing
    filter with a one-period delay) with N(0, σ²) noise from ``key``, and the encoders at the tick.

    Returns:
      (state, :class:`RoverMeasurement`).
    """
    dtype = plant_state.pose.dtype
    noise = params.force_noise_std * threefry.normal(key, 2, dtype)  # jax.random.normal's bits (jaxtrack.threefry)
    force = jnp.stack([plant_output.drawbar_pull[2], plant_output.lateral_force[2]]) + state.force_bias + noise
    measurement = RoverMeasurement(force[0], force[1], plant_state.wheel_speed, plant_state.steer_angle)
    return state, measurement


@dataclasses.dataclass(frozen=True)
class RoverSensors:
    """PDW six-axis force sensor and encoders as an engine sensor component."""

    def init(self, params: RoverSensorParams, plant_state: RoverState, key) -> RoverSensorState:
        """:func:`sensors_init`."""
        return sensors_init(params, plant_state, key)

    def step(self, params: RoverSensorParams, state: RoverSensorState, plant_state, plant_output, time, key):
        """:func:`sensors_step`."""
        return sensors_step(params, state, plant_state, plant_output, time, key)
