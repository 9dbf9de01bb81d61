"""Pseudo-driven-wheel control (paper 2): inverse kinematics control (IKC) and velocity following control (VFC).

Both controllers drive the rover of :mod:`jaxtrack.plants.rover` and return a
:class:`jaxtrack.plants.rover.RoverControl` (speed commands of the three drive motors, position command of the PDW
steering motor). Frames as in the plant: body x forward, y left, angles counter-clockwise; the paper's φ and F_L are
clockwise/to the right, φ = −δ.

Body command (:func:`body_reference`): forward speed v_b ramped linearly from 0 over ``ramp_time`` to ``speed``
(paper: 55 mm/s), yaw rate ω_b = ``yaw_rate`` for ``turn_start ≤ t < turn_end`` and 0 otherwise (paper, Task 3:
0.2 rad/s).

**Front wheels** (both controllers): eq. (2) inverted with the paper's s₁ = s₂ = 0 (Section IV-A),
ω_1 = (v_b − ω_b d)/r (left, the paper's wheel 1), ω_2 = (v_b + ω_b d)/r (right, wheel 2). Eq. (2) as printed has
r/(2d₁) in both columns of its last row, which would make the yaw rate depend on ω₁ + ω₂; the differential form
φ̇ = r(ω₂ − ω₁)/(2d₁) is used (a misprint).

**IKC** (:func:`inverse_kinematics`, eqs. 1–3): the PDW follows the kinematic constraint of rigid, non-slipping
wheels. With the instantaneous centre on the front axle line, eq. (1) v₁/R₁ = v₃/R₂ gives the PDW speed
v₃ = ω_b R₂ = √(v_b² + (ω_b L)²) (R₂ = √(R_m² + L²), R_m = v_b/ω_b the axle midpoint's radius), ω₃ = v₃/r, and
eq. (3) its steering angle φ = arctan(L(ω₂ − ω₁)/(d(ω₂ + ω₁))) = arctan(L ω_b/v_b), i.e. δ = −φ here. Eq. (3)
ignores the caster offset l₁ (the exact condition for the trailing wheel is R_m sin δ + (L − l₁) cos δ + l₁ = 0 with
δ < 0 for a left turn) and both ignore slip: that is what IKC gets wrong on soft soil.

**VFC** (:func:`vfc_step`, Section III-B/C): two ADRC loops of :mod:`jaxtrack.controllers.adrc` drive the measured
F_DP and F_L of the PDW force sensor to their references (0: the wheel follows the body without pushing or pulling
it):

    ω₃,c = k_v ω₃,IKC + u_DP,   u_DP = ADRC_DP(F_DP,ref, F_DP)        (drawbar pull → PDW wheel speed)
    δ_c  = k_δ δ_IKC + σ u_L,   u_L = ADRC_L(F_L,ref, F_L)            (lateral force → steering angle)

k_v = ``speed_feedforward`` and k_δ = ``steer_feedforward`` weight the IKC values as feedforward (1 by default; the
paper does not say whether its ADRC outputs are the whole command or a correction: with 0 the loops make the whole
command, which works too but starts slower). Both loops see the feedforward as part of the total disturbance.
Signs: F_DP rises with the PDW wheel speed (more slip), and F_L rises with δ (a wheel turned left of its travel
slides to its right, and the soil pushes it left), so both input gains b0 are positive. The second holds for
forward travel: running backwards (``speed`` < 0) the same steering angle turns the wheel the other way relative to
its travel, and F_L *falls* with δ (measured on the plant's contact model, HIT-LSS1 at 38.7 N: δ = ±0.05 rad gives
F_L = ±2.94 N forwards, ∓2.94 N backwards). The lateral loop's correction is therefore applied as σ u_L with
σ = sign(``speed``) (+1 at 0), the commanded cruise's direction, so that the ADRC always sees the positive input
gain it models; without σ the loop is positive feedback in reverse and δ runs away to its limit.

Default ADRC configuration (:func:`vfc_default_params`), chosen for this plant and **not** the paper's set: the
paper's ESO gains are locally unstable at h = 0.01 s (spectral radius 1.85, see :mod:`jaxtrack.controllers.adrc`)
and its eq. (18) NLSEF is unstable behind the ESO compensation. Here: h = 0.01 s, the TD of the paper (r0 = 50,
h0 = h; with a constant reference it stays at the reference), ``order = 1`` (the force follows the actuated speed
or angle through one dominant lag: the speed loop's ≈ 25 ms on soil, the steering servo's 50 ms; the paper's
second-order model, eq. 12, comes from a wheel-angle state that the speed-controlled motor removes), a linear ESO
with Gao's bandwidth gains (2ω0, ω0²) at ω0 = 40 rad/s (ω0 h = 0.4 < 2: stable), the ``"pid"`` NLSEF with the
paper's fal shape (α1 = 0.75, ε1 = 2h) and k_P = 10, k_I = 1 (k_D unused at order 1), control limits ±3 rad/s and
±0.8 rad on the corrections, and input gains b0 from the wheel model at the operating point (module constants
below; the gains were then chosen by a small closed-loop scan on HIT-LSS1 flat and LETE sand 10° up). The paper's set is selectable: ``eso_gains_kind="paper", nlsef_form="as_printed",
order=2, nlsef_gains="paper"`` (with this module's b0, which the paper does not give; expect the limit cycle and
the instability that :mod:`jaxtrack.controllers.adrc` documents). Those b0 are the order-1 input gains [N/s per
rad/s, N/s per rad]; the order-2 model ÿ = f + b0 u would need N/s² per unit, which nothing in the paper fixes, so
the preset reuses the order-1 values as they are.

Evaluation order in :func:`vfc_step` (tick k): body reference and IKC feedforward at t_k; both ADRC loops on the
measurement of tick k (the sensor's force averaged over the previous period); commands applied over
[t_k, t_k + h). Internal force and torque in the info come from eq. (4) with the *measured* forces and steering
angle, as the paper computes them.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack.controllers import adrc
from jaxtrack.errors import ParameterError, check_ranges, fill_defaults
from jaxtrack.plants import rover
from jaxtrack.plants.rover import RoverControl
from jaxtrack.surrogates import ALL_EXACT, Treatments

CONTROL_PERIOD = 0.01  # [s], paper 2 Section IV-A: h = 0.01


class IKCParams(NamedTuple):
    """Body command and the controller's nominal geometry (SI units; any leaf may be batched).

    Fields:
      speed: v_b [m/s] cruise body speed (paper: 0.055); ramp_time: [s] time to reach it.
      yaw_rate: ω_b [rad/s] during the turn; turn_start, turn_end: [s].
      wheel_radius: r [m] (0.14); half_track: d [m] (0.25); wheelbase: L [m] (0.446).
      caster_offset: l₁ [m] (0.03116); steer_axis_offset: l₂ [m] (0.36461) — for eq. (4) in the info.
    """

    speed: jax.Array
    ramp_time: jax.Array
    yaw_rate: jax.Array
    turn_start: jax.Array
    turn_end: jax.Array
    wheel_radius: jax.Array
    half_track: jax.Array
    wheelbase: jax.Array
    caster_offset: jax.Array
    steer_axis_offset: jax.Array


class IKCState(NamedTuple):
    """IKC is static: no state."""


class VFCParams(NamedTuple):
    """VFC: the body command, two ADRC loops and the feedforward weights.

    Fields:
      command: :class:`IKCParams` (body command, geometry).
      drawbar_pull: :class:`jaxtrack.controllers.adrc.ADRCParams` of the F_DP loop ([Y] = N, [U] = rad/s).
      lateral_force: ADRCParams of the F_L loop ([Y] = N, [U] = rad).
      speed_feedforward: k_v [-]; steer_feedforward: k_δ [-] (module docstring).
      drawbar_pull_reference, lateral_force_reference: [N] the force references (paper: 0).
    """

    command: IKCParams
    drawbar_pull: adrc.ADRCParams
    lateral_force: adrc.ADRCParams
    speed_feedforward: jax.Array
    steer_feedforward: jax.Array
    drawbar_pull_reference: jax.Array
    lateral_force_reference: jax.Array


class VFCState(NamedTuple):
    """drawbar_pull, lateral_force: the :class:`jaxtrack.controllers.adrc.ADRCState` of each loop."""

    drawbar_pull: adrc.ADRCState
    lateral_force: adrc.ADRCState


class PDWInfo(NamedTuple):
    """Per-tick diagnostics of both controllers.

    Fields:
      body_reference: (2,) [m/s, rad/s] (v_b, ω_b).
      drawbar_pull, lateral_force: () [N] the measured F_DP, F_L of the PDW.
      wheel_speed_command: (3,) [rad/s]; steer_command: () [rad] (what was sent to the motors).
      feedforward_speed: () [rad/s] and feedforward_steer: () [rad], the IKC values of the PDW.
      internal_force: () [N] f_in and internal_torque: () [N m] T_in, eq. (4) from the measurement.
    """

    body_reference: jax.Array
    drawbar_pull: jax.Array
    lateral_force: jax.Array
    wheel_speed_command: jax.Array
    steer_command: jax.Array
    feedforward_speed: jax.Array
    feedforward_steer: jax.Array
    internal_force: jax.Array
    internal_torque: jax.Array


IKC_RANGES = {
    "speed": (-5.0, 5.0),
    "ramp_time": (0.0, 1e4),
    "yaw_rate": (-5.0, 5.0),
    "turn_start": (0.0, 1e6),
    "turn_end": (0.0, 1e6),
    "wheel_radius": (1e-3, 2.0),
    "half_track": (1e-3, 10.0),
    "wheelbase": (1e-3, 20.0),
    "caster_offset": (0.0, 5.0),
    "steer_axis_offset": (0.0, 20.0),
}
VFC_RANGES = {
    "speed_feedforward": (0.0, 10.0),
    "steer_feedforward": (0.0, 10.0),
    "drawbar_pull_reference": (-1e4, 1e4),
    "lateral_force_reference": (-1e4, 1e4),
}

# Input gains b0 of the order-1 ADRC loops, from the wheel model at the VFC operating point (rover defaults, PDW at
# F_DP = 0; computed with jaxtrack.terramechanics for HIT-LSS1 and LETE sand, flat at ≈ 50 mm/s and 10° up at
# ≈ 17 mm/s):
# * drawbar pull: ∂F_DP/∂ω₃ = 40–200 N per rad/s behind the speed loop's ≈ 25 ms lag, so K/τ = 1500–8000 N/s per
#   rad/s. b0 sits at the top of that range: a b0 above the plant's makes the loop slower, one below it more
#   aggressive (b0 = 2000 oscillates on HIT-LSS1; 32000 is too slow to settle on the slope within a few seconds).
# * lateral force: the trailing wheel swings through the soil when it steers (lateral velocity −l₁ δ̇), so F_L has a
#   direct, fast response C_β l₁/(V τ_δ) u to a steering command that is 10–40x the static C_β = 17–56 N/rad: the
#   plant is a lead C_β (a τ_δ s + 1)/(τ_δ s + 1), a = l₁/(V τ_δ). Per sample that is ≈ 230–1250 N/rad, i.e.
#   b0 ≈ (that)/h = 2e4–1.3e5 N/s per rad; b0 = 1e4 or 3e3 (sized on the static gain) ends in a limit cycle.
DRAWBAR_PULL_B0 = 8000.0  # [N/s per rad/s]
LATERAL_FORCE_B0 = 50000.0  # [N/s per rad]
ESO_BANDWIDTH = 40.0  # [rad/s], ω0 h = 0.4
_LOOP_DEFAULTS = {
    "drawbar_pull": dict(b0=DRAWBAR_PULL_B0, kp=10.0, ki=1.0, kd=0.0, control_limit=3.0),
    "lateral_force": dict(b0=LATERAL_FORCE_B0, kp=10.0, ki=1.0, kd=0.0, control_limit=0.8),
}


def ikc_default_params(dtype=jnp.float32, **overrides) -> IKCParams:
    """Paper 2 geometry (Section IV-A) and Task 1's straight command: 55 mm/s after a 1 s ramp, no turn
    (``yaw_rate`` applies between ``turn_start`` and ``turn_end``, default 0 s and 1e6 s)."""
    values = dict(
        speed=0.055,
        ramp_time=1.0,
        yaw_rate=0.0,
        turn_start=0.0,
        turn_end=1e6,
        wheel_radius=0.14,
        half_track=0.25,
        wheelbase=0.446,
        caster_offset=0.03116,
        steer_axis_offset=0.36461,
    )
    values = fill_defaults(values, overrides, "ikc")
    params = IKCParams(**{k: jnp.asarray(v, dtype) for k, v in values.items()})
    return validate_ikc_params(params)


def validate_ikc_params(params: IKCParams, prefix: str = "ikc") -> IKCParams:
    """:data:`IKC_RANGES` and turn_start ≤ turn_end; one-line :class:`ParameterError` naming the field."""
    check_ranges(params, IKC_RANGES, prefix)
    if np.any(np.asarray(params.turn_end) < np.asarray(params.turn_start)):
        raise ParameterError(f"{prefix}.turn_end: must be >= turn_start")
    return params


def vfc_default_params(
    dtype=jnp.float32,
    *,
    eso_gains_kind: str = "bandwidth",
    eso_bandwidth: float | None = ESO_BANDWIDTH,
    nlsef_form: str = "pid",
    order: int = 1,
    nlsef_gains: str = "tuned",
    drawbar_pull: dict | None = None,
    lateral_force: dict | None = None,
    command: dict | None = None,
    **overrides,
) -> VFCParams:
    """The default VFC of the module docstring.

    Args:
      dtype: float dtype of the leaves.
      eso_gains_kind, eso_bandwidth, nlsef_form, order: passed to :func:`jaxtrack.controllers.adrc.default_params`
        for both loops (the paper's set: ``"paper"``, ``None``, ``"as_printed"``, ``2``; ``eso_bandwidth`` is used by
        ``"bandwidth"`` only).
      nlsef_gains: ``"tuned"`` (k_P, k_I, k_D = 10, 1, 0 for both loops, chosen for this plant) or ``"paper"``
        (Section III-C's per-loop k_P, k_I, k_D as assigned in :mod:`jaxtrack.controllers.adrc`). b0 and the control
        limits are this module's in both cases (the paper gives none).
      drawbar_pull, lateral_force: overrides of each loop's :class:`ADRCParams` fields (e.g. ``{"b0": 2000.0}``).
      command: overrides of :func:`ikc_default_params`.
      overrides: ``speed_feedforward``, ``steer_feedforward``, ``drawbar_pull_reference``,
        ``lateral_force_reference``.

    Returns:
      validated :class:`VFCParams`.
    """
    if nlsef_gains not in ("tuned", "paper"):
        raise ParameterError(f"vfc.nlsef_gains: {nlsef_gains!r} is not 'tuned' or 'paper'")
    loops = {}
    for loop, extra in (("drawbar_pull", drawbar_pull), ("lateral_force", lateral_force)):
        own = dict(_LOOP_DEFAULTS[loop])
        if nlsef_gains == "paper":
            own = {k: v for k, v in own.items() if k not in ("kp", "ki", "kd")}
        values = {"period": CONTROL_PERIOD, **own, **(extra or {})}
        try:
            loops[loop] = adrc.default_params(
                loop,
                eso_gains_kind=eso_gains_kind,
                eso_bandwidth=eso_bandwidth if eso_gains_kind == "bandwidth" else None,
                nlsef_form=nlsef_form,
                order=order,
                dtype=dtype,
                **values,
            )
        except ParameterError as error:
            raise ParameterError(f"vfc.{loop}: {error}") from None
    values = fill_defaults(
        dict(speed_feedforward=1.0, steer_feedforward=1.0, drawbar_pull_reference=0.0, lateral_force_reference=0.0),
        overrides,
        "vfc",
    )
    params = VFCParams(
        command=ikc_default_params(dtype, **(command or {})),
        **loops,
        **{k: jnp.asarray(v, dtype) for k, v in values.items()},
    )
    return validate_vfc_params(params)


def validate_vfc_params(params: VFCParams, prefix: str = "vfc") -> VFCParams:
    """Command, both ADRC loops and :data:`VFC_RANGES`; one-line :class:`ParameterError` naming the field."""
    validate_ikc_params(params.command, f"{prefix}.command")
    adrc.validate_params(params.drawbar_pull, f"{prefix}.drawbar_pull")
    adrc.validate_params(params.lateral_force, f"{prefix}.lateral_force")
    check_ranges(params, VFC_RANGES, prefix)
    return params


def body_reference(params: IKCParams, time):
    """(2,) [m/s, rad/s] (v_b, ω_b) at ``time`` [s] (module docstring). With ``ramp_time`` = 0 the speed is
    commanded from t = 0 on (a rolling start), not 0 at the first tick."""
    ramp = jnp.where(params.ramp_time > 0, jnp.clip(time / jnp.maximum(params.ramp_time, 1e-9), 0.0, 1.0), 1.0)
    turning = (time >= params.turn_start) & (time < params.turn_end)
    return jnp.stack([params.speed * ramp, jnp.where(turning, params.yaw_rate, 0.0)])


def inverse_kinematics(params: IKCParams, speed, yaw_rate):
    """Wheel speeds and PDW steering angle of rigid, non-slipping wheels, paper 2 eqs. (1)–(3).

    Args:
      params: :class:`IKCParams` (r, d, L). speed: v_b [m/s]; yaw_rate: ω_b [rad/s] (counter-clockwise), scalars.

    Returns:
      (wheel speeds (3,) [rad/s] (left, right, PDW), steering angle δ [rad] counter-clockwise). For v_b = 0 and
      ω_b ≠ 0 (a pivot) δ = ∓π/2; for v_b < 0 the PDW runs backwards.
    """
    r, d, length = params.wheel_radius, params.half_track, params.wheelbase
    left = (speed - yaw_rate * d) / r
    right = (speed + yaw_rate * d) / r
    # At rest (v_b = ω_b = 0, the ramp's first tick) √· and arctan2 have no derivative; the guarded forms give the
    # same values with finite ones there: dω₃/dv_b = 1/r (that of the straight drive, ω₃ = v_b/r) and dδ = 0.
    squared = speed**2 + (yaw_rate * length) ** 2
    at_rest = squared == 0
    magnitude = jnp.where(at_rest, speed, jnp.where(speed >= 0, 1.0, -1.0) * jnp.sqrt(jnp.where(at_rest, 1.0, squared)))
    pdw = magnitude / r  # eq. (1)
    numerator, denominator = length * (right - left), d * (right + left)  # eq. (3), clockwise φ
    side = jnp.where(denominator >= 0, 1.0, -1.0)
    degenerate = (numerator == 0) & (denominator == 0)
    steer = -jnp.arctan2(jnp.where(degenerate, 0.0, side * numerator), jnp.where(degenerate, 1.0, side * denominator))
    return jnp.stack([left, right, pdw]), steer


def _info(command: IKCParams, reference, measurement, wheel_speed, steer, feedforward_speed, feedforward_steer):
    internal_force, internal_torque = rover.internal_force_torque(
        command, measurement.drawbar_pull, measurement.lateral_force, measurement.steer_angle
    )
    return PDWInfo(
        reference, measurement.drawbar_pull, measurement.lateral_force, wheel_speed, steer, feedforward_speed,
        feedforward_steer, internal_force, internal_torque,
    )


def ikc_init(params: IKCParams, measurement) -> IKCState:
    """IKC has no state."""
    return IKCState()


def ikc_step(params: IKCParams, state: IKCState, measurement, time):
    """One IKC tick: eqs. (1)–(3) on the body command. Returns (state, :class:`RoverControl`, :class:`PDWInfo`)."""
    reference = body_reference(params, time)
    wheel_speed, steer = inverse_kinematics(params, reference[0], reference[1])
    info = _info(params, reference, measurement, wheel_speed, steer, wheel_speed[2], steer)
    return state, RoverControl(wheel_speed, steer), info


def vfc_init(params: VFCParams, measurement) -> VFCState:
    """Both ADRC loops at rest at the first measurement, with zero control."""
    return VFCState(
        adrc.init(params.drawbar_pull, measurement.drawbar_pull),
        adrc.init(params.lateral_force, measurement.lateral_force),
    )


def vfc_step(params: VFCParams, state: VFCState, measurement, time, gradients: Treatments = ALL_EXACT):
    """One VFC tick (module docstring). Returns (state, :class:`RoverControl`, :class:`PDWInfo`). ``gradients``: the
    treatment of both ADRC loops' non-smooth points (:func:`jaxtrack.controllers.adrc.step`)."""
    reference = body_reference(params.command, time)
    feedforward, feedforward_steer = inverse_kinematics(params.command, reference[0], reference[1])
    dp_state, speed_correction = adrc.step(
        params.drawbar_pull, state.drawbar_pull, params.drawbar_pull_reference, measurement.drawbar_pull, gradients
    )
    lateral_state, steer_correction = adrc.step(
        params.lateral_force, state.lateral_force, params.lateral_force_reference, measurement.lateral_force,
        gradients,
    )
    pdw_speed = params.speed_feedforward * feedforward[2] + speed_correction
    travel_direction = jnp.where(params.command.speed >= 0, 1.0, -1.0)  # σ: F_L falls with δ in reverse
    steer = params.steer_feedforward * feedforward_steer + travel_direction * steer_correction
    wheel_speed = jnp.stack([feedforward[0], feedforward[1], pdw_speed])
    info = _info(params.command, reference, measurement, wheel_speed, steer, feedforward[2], feedforward_steer)
    return VFCState(dp_state, lateral_state), RoverControl(wheel_speed, steer), info


@dataclasses.dataclass(frozen=True)
class IKCController:
    """Inverse kinematics control (eqs. 1–3) as an engine controller component."""

    def init(self, params: IKCParams, measurement) -> IKCState:
        """:func:`ikc_init`."""
        return ikc_init(params, measurement)

    def step(self, params: IKCParams, state: IKCState, measurement, time):
        """:func:`ikc_step`."""
        return ikc_step(params, state, measurement, time)


@dataclasses.dataclass(frozen=True)
class VFCController:
    """Velocity following control (two ADRC loops) as an engine controller component.

    Attributes (static): gradients: the treatment of the ADRC loops' non-smooth points (exact by default).
    """

    gradients: Treatments = ALL_EXACT

    def init(self, params: VFCParams, measurement) -> VFCState:
        """:func:`vfc_init`."""
        return vfc_init(params, measurement)

    def step(self, params: VFCParams, state: VFCState, measurement, time):
        """:func:`vfc_step`."""
        return vfc_step(params, state, measurement, time, self.gradients)

