"""Active disturbance rejection control after Han: tracking differentiator, extended state observer, NLSEF.

One ADRC loop (one scalar output y, one scalar control u) as a pure ``init``/``step`` pair; batch with ``vmap``
outside. Paper 2 (pseudo-driven wheel, Section III-C) runs two of these loops at h = 0.01 s, one on the drawbar pull
F_DP and one on the lateral force F_L. Sources: J. Han, "From PID to active disturbance rejection control",
IEEE TIE 56(3) 2009 900–906; Z. Gao, "Scaling and bandwidth-parameterization based controller tuning", ACC 2003;
``../shared/REFERENCE.md`` §4. Units below: [Y] the output's unit (N for the paper's force loops), [U] the control's
unit (the wheel speed command, rad/s, in the paper).

**Plant model.** ``order = 2`` (the paper's): ÿ = f + b0 u with f the total disturbance; third-order ESO
z = (z1, z2, z3) → (y, ẏ, f). ``order = 1`` (not in the paper; for first-order plants): ẏ = f + b0 u; second-order
ESO z = (z1, z2) → (y, f), stored as (z1, z2, 0). The order is an int code in :class:`ADRCParams` so that the state
shape is fixed and batches may mix orders.

**Tracking differentiator**, eq. (13), forward Euler at the sample time h, both updates from the *old* values::

    fh = fhan(v1 − r, v2, r0, h0);   v1 ← v1 + h v2;   v2 ← v2 + h fh

It brings v1 to a step of height Δ in the minimum time √(4|Δ|/r0) of the acceleration bound r0 (to within a few
samples) and then lands exactly, with no overshoot beyond the last sample's quantum (< r0 h0²/4); updating v1 with
the new v2 instead never lands (both checked in ``tests/test_adrc.py``). h0 < h chatters; the paper uses h0 = h.

**fhan**, eq. (14) as in Han (2009), in the fsg switching form: d = r h0², a0 = h0 x2, y = x1 + a0,
a1 = √(d (d + 8|y|)), a2 = a0 + sign(y)(a1 − d)/2, s_y = fsg(y, d), a = (a0 + y − a2) s_y + a2, s_a = fsg(a, d),
fhan = −r (a/d − sign(a)) s_a − r sign(a), fsg(x, d) = (sign(x + d) − sign(x − d))/2. Two misprints of the paper's
eq. (14) are *not* followed: it prints a0 = h0² x2 (units: Han's a0 = h0 x2 is a displacement like x1) and
fhan = … + r0 sign(a)(1 − fsg(a, d)) (a plus sign: positive feedback outside the linear zone; Han has minus).

**ESO**, eq. (16), forward Euler at h, with e = z1 − y and the *applied* (saturated) control u::

    order 2:  z1 ← z1 + h (z2 − β1 e)
              z2 ← z2 + h (z3 − β2 fal(e, α_o2, δ_o) + b0 u)
              z3 ← z3 − h β3 fal(e, α_o3, δ_o)
    order 1:  z1 ← z1 + h (z2 − β1 e + b0 u);   z2 ← z2 − h β2 fal(e, α_o2, δ_o)

The paper prints eq. (16) without the b0 u term; without it z3 would estimate f + b0 u and the compensation
u = (u0 − z3)/b0 would cancel the control itself, so the input term of Han (2009) is included. The paper's
exponents are α_o2 = 1/2, α_o3 = 1/4 with δ_o = h (the first row is linear). The ESO must run exactly at its h:
never inside an adaptive ODE solver.

**ESO stability at the paper's gains** (:func:`eso_error_eigenvalues`, :func:`eso_linearisation`). Near e = 0, fal is
linear with slope δ^(α − 1), so the ESO is the discrete linear system z⁺ = A z + B (y, u) with, for order 2,
A = [[1 − hβ1, h, 0], [−hβ2 k2, 1, h], [−hβ3 k3, 0, 1]], k_i = δ_o^(α_oi − 1); A is also the matrix of the
estimation-error dynamics. The paper's β1 = 1/h, β2 = 1/(3h²), β3 = 1/(32h³) are Gao's bandwidth rule
(3ω0, 3ω0², ω0³) at ω0 = 1/(3h) except β3 = (27/32)ω0³, a *linear*-ESO design; with the paper's fal exponents and
δ_o = h = 0.01 the linear zone multiplies β2 by 10 and β3 by 31.6, and the eigenvalues are 0.683 and
0.659 ± 1.732j: **spectral radius 1.853, unstable** (1.559 with δ_o = 2h). The nonlinear ESO does not diverge —
outside |e| ≤ δ the fal gains fall — but from any tiny error it grows into a self-sustained limit cycle of
|z1 − y| ≈ 0.15 [Y], |z3| ≈ 270 [Y/s²] even when y ≡ 0 (``tests/test_adrc.py``); the amplitude is fixed in absolute
units by δ_o, not by the signal. The same gains in a linear ESO (α = 1) give spectral radius 0.846, and Han's
nonlinear-ESO set β1 = 1/h, β2 = 1/(1.6 h^1.5), β3 = 1/(8.6 h^2.2) gives 0.815 (0.809 with δ_o = 2h).
:func:`default_params` keeps the paper's set (``eso_gains_kind="paper"``) for reproduction; ``"han"`` and
``"bandwidth"`` (linear ESO, β = (3ω0, 3ω0², ω0³), stable iff ω0 h < 2; (2ω0, ω0²) for order 1) are the stable
choices.

**NLSEF**, with e1 = v1 − z1, e2 = v2 − z2 (e2 ≡ 0 for order 1), f1 = fal(e1, α1, δ1), f2 = fal(e2, α2, δ2) and the
running sum S_k = Σ_{i ≤ k} f1_i (no factor h, as printed), selected by ``nlsef_form``:

* ``"as_printed"`` (code 0), eq. (18) literally: u0_k = u0_{k−1} + kp f1 + kI S_k + kD f2. The accumulation makes kp
  an integral gain, kI a *double*-integral gain and kD a proportional gain on e2 — not what the names say. Behind
  near-ideal ESO compensation the plant looks like an integrator chain (ẏ ≈ u0 or ÿ ≈ u0), and the loop's
  characteristic polynomial, h s³ + kp s + kI/h (order 1) or h s⁴ + kD s² + kp s + kI/h (order 2), lacks a
  coefficient: unstable for every positive gain set (the discrete loop with ideal compensation too). A slow ESO's lag
  can happen to stabilise it for some gains, which is how such a law can appear to work. It makes sense as written
  only if the control enters the plant differentiated (the paper's eq. (12) writes B u̇), i.e. as an incremental law.
* ``"pid"`` (code 1), the positional nonlinear PID that the text describes (integrates once):
  u0 = kp f1 + kI S_k + kD f2.
* ``"fal_pd"`` (code 2), Han (2009): u0 = kp f1 + kD f2 (the ESO removes steady-state error).

Compensation (Han 2009): u = sat((u0 − ẑ)/b0, ±``control_limit``) with ẑ = z3 (order 2) or z2 (order 1). The
integrating states (S, and u0 for ``"as_printed"``) hold while u is saturated and this sample's update would drive
it further (conditional integration).

Which form reproduces the paper? ``"as_printed"`` reproduces eq. (18) to the letter, and is the default of
:func:`default_params` for that reason, but no form can be shown to reproduce the paper's *results*: the paper gives
neither b0 nor a usable plant model (eqs. (10)–(12) swap the roles of the force and the wheel angle), and
the literal form is unstable in the ADRC structure above. The corrected reading we recommend is ``"pid"`` when the
integral term is wanted and ``"fal_pd"`` otherwise; both have zero steady-state error at every fixed point of the
loop (the fixed point needs f1 = 0 and a settled ESO, so z1 = y = v1 = r whatever b0 and the plant are). Even so, the
paper's NLSEF gains are not a stable positional PID on a normalised double integrator (kD kp = 0.034 < kI/h = 67),
even with the fal slopes of the linear zones, and on a normalised integrator (order 1) they give a PI with damping
ratio ≈ 0.01–0.02; so the paper's *gains* do not carry over to a simulated plant either: tune them for it.

**Evaluation order in** :func:`step` (sample k): (1) e1, e2 from the TD state v_k and the ESO state z_k;
(2) NLSEF → u0_k; (3) u_k = sat((u0_k − ẑ_k)/b0); (4) ESO update z_{k+1} from z_k, y_k and the applied u_k;
(5) TD update v_{k+1} from v_k and r_k. So y_k reaches the control at k + 1 (through z_{k+1}, a one-step
prediction), and r_k reaches v2 at k + 1 and v1 at k + 2 (forward Euler). This is Han's discrete ESO (a predictor:
z_{k+1} from z_k, y_k, u_k; Han 2009, Section IV); the "current estimator" discretisation of Miklosovic, Radke and
Gao (2006), which corrects z with y_k before the control of sample k is computed, would remove that sample of
delay. With the PDW's force sensor averaging over the previous period, the measured force reaches VFC's control two
periods after it acted; the default gains are sized with that delay in the loop (``jaxtrack.controllers.pdw``).

**Non-smooth points** (gradients are those of ``jnp.where``/``sign``/``clip``): fal at |e| = δ (slope jumps from
δ^(α−1) to α δ^(α−1)); fal is linear through e = 0 and uses the double-``where`` trick, so its gradient is finite
everywhere; fhan at |y| = d and |a| = d (value continuous, slope switches) and sign(y), sign(a) (zero derivative);
the saturation at ± ``control_limit`` (zero gradient outside); the conditional-integration switch (comparisons:
no derivative, the gradient follows the branch taken). The first three take a selectable treatment (``gradients``
of :func:`step`: points ``fal``, ``fhan``, ``adrc_control_clip`` of :data:`jaxtrack.surrogates.POINTS`), exact by
default; for gradient-based tuning through many switchings ``eso_gains_kind="bandwidth"`` (a linear ESO) is the
other remedy.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack.errors import ParameterError, check_ranges, fill_defaults
from jaxtrack.surrogates import ALL_EXACT, EXACT, Gradients, Treatments

NLSEF_FORMS = ("as_printed", "pid", "fal_pd")
"""NLSEF forms; the int code in :attr:`ADRCParams.nlsef_form` is the index here."""

ESO_GAIN_SETS = ("paper", "han", "bandwidth")
"""Gain sets of :func:`eso_gains`."""

LOOPS = ("drawbar_pull", "lateral_force")
"""The two loops of paper 2, Section III-C."""


class ADRCParams(NamedTuple):
    """Gains, sample time and configuration of one ADRC loop ([Y]: output unit, [U]: control unit).

    Fields (scalars; a leading batch axis under ``vmap``):
      period: h [s], the sample time of the TD and ESO (paper: 0.01 s).
      td_speed: r0 [Y/s²], the TD acceleration bound ("speed factor"; paper: 50).
      td_filter: h0 [s], the TD filter factor (paper: h0 = h).
      beta1: β1 [1/s]; beta2: β2 [Y^(1−α_o2)/s²]; beta3: β3 [Y^(1−α_o3)/s³] ESO gains (eq. 16; beta3 unused for order 1).
      eso_alpha2, eso_alpha3: fal exponents of the second and third ESO rows (paper: 1/2, 1/4).
      eso_delta: δ_o [Y], the ESO fal linear zone (paper: h, numerically).
      b0: [Y/(s² U)] (order 2) or [Y/(s U)] (order 1), the nominal input gain (> 0; not given in the paper).
      kp, ki, kd: NLSEF gains of eq. (18) (paper: k_P, k_I, k_D). u0 has the units of ÿ [Y/s²] (order 2) or ẏ
        [Y/s] (order 1), so kp, ki are [u0 units / Y^α1] and kd [u0 units / (Y/s)^α2].
      alpha1, alpha2: NLSEF fal exponents on e1 and e2 (paper: 0.75, 0.67).
      delta1, delta2: ε1, ε2 [Y], [Y/s] NLSEF fal linear zones (paper: 2h).
      control_limit: [U] saturation of u (> 0; ``inf`` for none).
      nlsef_form: int code, index into :data:`NLSEF_FORMS`.
      order: int code, plant order 1 or 2 (module docstring).
    """

    period: jax.Array
    td_speed: jax.Array
    td_filter: jax.Array
    beta1: jax.Array
    beta2: jax.Array
    beta3: jax.Array
    eso_alpha2: jax.Array
    eso_alpha3: jax.Array
    eso_delta: jax.Array
    b0: jax.Array
    kp: jax.Array
    ki: jax.Array
    kd: jax.Array
    alpha1: jax.Array
    alpha2: jax.Array
    delta1: jax.Array
    delta2: jax.Array
    control_limit: jax.Array
    nlsef_form: jax.Array
    order: jax.Array


class ADRCState(NamedTuple):
    """td: (2,) [Y, Y/s] (v1, v2); eso: (3,) (z1, z2, z3) [Y, Y/s, Y/s²] for order 2, (z1, z2, 0) [Y, Y/s] for
    order 1; error_sum: () S = Σ fal(e1) [Y^α1]; nlsef_output: () u0 of the last sample [Y/s² or Y/s]."""

    td: jax.Array
    eso: jax.Array
    error_sum: jax.Array
    nlsef_output: jax.Array


PARAM_RANGES = {
    "period": (1e-9, 10.0),
    "td_speed": (1e-12, 1e15),
    "td_filter": (1e-9, 10.0),
    "beta1": (0.0, 1e12),
    "beta2": (0.0, 1e15),
    "beta3": (0.0, 1e18),
    "eso_alpha2": (0.0, 2.0),
    "eso_alpha3": (0.0, 2.0),
    "eso_delta": (1e-15, 1e9),
    "b0": (1e-12, 1e12),
    "kp": (0.0, 1e12),
    "ki": (0.0, 1e12),
    "kd": (0.0, 1e12),
    "alpha1": (0.0, 2.0),
    "alpha2": (0.0, 2.0),
    "delta1": (1e-15, 1e9),
    "delta2": (1e-15, 1e9),
}


def validate_params(params: ADRCParams, prefix: str = "adrc") -> ADRCParams:
    """:data:`PARAM_RANGES`, control_limit > 0 (``inf`` allowed), nlsef_form ∈ {0, 1, 2}, order ∈ {1, 2}; a one-line
    :class:`ParameterError` naming the field and its allowed range. Call on concrete values, outside ``jit``."""
    check_ranges(params, PARAM_RANGES, prefix)
    limit = np.asarray(params.control_limit, dtype=np.float64)
    if np.any(np.isnan(limit)) or np.any(limit <= 0.0):
        raise ParameterError(f"{prefix}.control_limit: must be > 0 (inf for no limit), got {limit.ravel()[:4].tolist()}")
    form = np.asarray(params.nlsef_form)
    if not np.all(np.isin(form, np.arange(len(NLSEF_FORMS)))):
        raise ParameterError(
            f"{prefix}.nlsef_form: {form.ravel()[:4].tolist()} is not a code in 0..{len(NLSEF_FORMS) - 1} "
            f"({', '.join(NLSEF_FORMS)})"
        )
    order = np.asarray(params.order)
    if not np.all(np.isin(order, (1, 2))):
        raise ParameterError(f"{prefix}.order: {order.ravel()[:4].tolist()} is not 1 or 2")
    return params


def fsg(x, d, gradients: Gradients = EXACT):
    """Han's switching function (sign(x + d) − sign(x − d))/2: 1 inside |x| < d, 1/2 at |x| = d, 0 outside; the
    signs under ``gradients`` (width relative to d)."""
    return 0.5 * (gradients.sign(x + d, d) - gradients.sign(x - d, d))


def fhan(x1, x2, r, h0, gradients: Gradients = EXACT):
    """Han's discrete time-optimal synthesis function fhan(x1, x2, r, h0), eq. (14) (Han 2009).

    The acceleration, bounded by r, that brings the Euler double integrator (x1, x2) to the origin in minimum time
    at step h0 (fsg form of the module docstring; odd in (x1, x2), |fhan| ≤ r).

    Args:
      x1: [Y] position error (TD: v1 − r); x2: [Y/s] velocity; any broadcastable shapes.
      r: [Y/s²] acceleration bound (> 0); h0: [s] filter factor (> 0).
      gradients: treatment of its signs and of fsg (point ``fhan`` of :data:`jaxtrack.surrogates.POINTS`; width
      relative to d = r h0²); exact by default.

    Returns:
      [Y/s²] the acceleration, broadcast shape of the inputs.
    """
    d = r * h0 * h0
    a0 = h0 * x2
    y = x1 + a0
    a1 = jnp.sqrt(d * (d + 8.0 * gradients.abs(y, d)))
    a2 = a0 + gradients.sign(y, d) * (a1 - d) / 2.0
    s_y = fsg(y, d, gradients)
    a = (a0 + y - a2) * s_y + a2
    s_a = fsg(a, d, gradients)
    sign_a = gradients.sign(a, d)
    return -r * (a / d - sign_a) * s_a - r * sign_a


def fal(error, alpha, delta, gradients: Gradients = EXACT):
    """Han's fal(e, α, δ), eq. (17): e δ^(α−1) for |e| ≤ δ, |e|^α sign(e) outside.

    Continuous at |e| = δ, where the slope jumps from δ^(α−1) to α δ^(α−1). The eq. (17) as printed mixes the
    symbols x, ε and δ; we read them all as (e, δ). The power is taken of max(|e|, δ) (double ``where``) so the
    gradient is finite at e = 0.

    Args:
      error: e, any shape; alpha: α ≥ 0; delta: δ > 0 (same units as e), broadcastable.
      gradients: point ``fal`` of :data:`jaxtrack.surrogates.POINTS`: "exact" (default), "surrogate" (this value,
      the derivative of the smooth fal e (e² + δ²)^((α−1)/2), which has fal's slope at 0 and its asymptote) or
      "smooth" (the smooth fal both ways).

    Returns:
      fal(e, α, δ), the broadcast shape.
    """
    magnitude = jnp.abs(error)
    linear = magnitude <= delta
    safe_magnitude = jnp.where(linear, delta, magnitude)
    exact = jnp.where(linear, error * delta ** (alpha - 1.0), jnp.sign(error) * safe_magnitude**alpha)
    return gradients.fal(exact, error, alpha, delta)


def td_step(params: ADRCParams, td, reference, gradients: Treatments = ALL_EXACT):
    """One sample of the tracking differentiator, eq. (13), with Han's update order (old values on the right).

    Args:
      td: (2,) [Y, Y/s] (v1, v2) at sample k; reference: r_k [Y], scalar.

    Returns:
      (2,) (v1, v2) at sample k + 1.
    """
    tracked, rate = td[0], td[1]
    acceleration = fhan(tracked - reference, rate, params.td_speed, params.td_filter, gradients.at("fhan"))
    return jnp.stack([tracked + params.period * rate, rate + params.period * acceleration])


def eso_step(params: ADRCParams, eso, measurement, control, gradients: Treatments = ALL_EXACT):
    """One forward-Euler sample of the nonlinear ESO, eq. (16) with Han's b0 u input term (module docstring).

    Args:
      eso: (3,) z_k (order 2: (z1, z2, z3) [Y, Y/s, Y/s²]; order 1: (z1, z2, 0) [Y, Y/s]).
      measurement: y_k [Y]; control: the applied u_k [U] (after saturation), scalars.

    Returns:
      (3,) z_{k+1}.
    """
    h = params.period
    second_order = params.order == 2
    error = eso[0] - measurement
    drive = params.b0 * control
    z1 = eso[0] + h * (eso[1] - params.beta1 * error + jnp.where(second_order, 0.0, drive))
    z2 = eso[1] + h * (
        jnp.where(second_order, eso[2] + drive, 0.0) - params.beta2 * fal(error, params.eso_alpha2, params.eso_delta, gradients.at("fal"))
    )
    z3 = jnp.where(second_order, eso[2] - h * params.beta3 * fal(error, params.eso_alpha3, params.eso_delta, gradients.at("fal")), 0.0)
    return jnp.stack([z1, z2, z3])


def total_disturbance(params: ADRCParams, eso):
    """The ESO's estimate of the total disturbance f [Y/s²] (order 2: z3) or [Y/s] (order 1: z2)."""
    return jnp.where(params.order == 2, eso[2], eso[1])


def nlsef_step(params: ADRCParams, error_sum, previous_output, tracking_error, rate_error,
               gradients: Treatments = ALL_EXACT):
    """The nonlinear state error feedback u0_k in the form ``params.nlsef_form`` (module docstring, eq. 18).

    Args:
      error_sum: S_{k−1} = Σ_{i<k} fal(e1_i, α1, δ1), scalar.
      previous_output: u0_{k−1} (used by ``"as_printed"`` only), scalar.
      tracking_error: e1 = v1 − z1 [Y]; rate_error: e2 = v2 − z2 [Y/s] (pass 0 for order 1).

    Returns:
      (S_k, u0_k): the updated sum and the feedback.
    """
    f1 = fal(tracking_error, params.alpha1, params.delta1, gradients.at("fal"))
    f2 = fal(rate_error, params.alpha2, params.delta2, gradients.at("fal"))
    error_sum = error_sum + f1
    positional = params.kp * f1 + params.ki * error_sum + params.kd * f2
    output = jnp.select(
        [params.nlsef_form == 0, params.nlsef_form == 1],
        [previous_output + positional, positional],
        params.kp * f1 + params.kd * f2,
    )
    return error_sum, output


def init(params: ADRCParams, measurement, control=0.0) -> ADRCState:
    """ADRC at rest at the measured output: TD at (y0, 0), ESO at (y0, 0, 0), empty sum, and u0 = b0 u_init so that
    the ``"as_printed"`` accumulator starts at the given control ([U], scalar) without a bump."""
    dtype = jnp.result_type(params.period)
    measurement = jnp.asarray(measurement, dtype)
    zero = jnp.zeros((), dtype)
    return ADRCState(
        td=jnp.stack([measurement, zero]),
        eso=jnp.stack([measurement, zero, zero]),
        error_sum=zero,
        nlsef_output=jnp.asarray(params.b0 * control, dtype),
    )


def step(params: ADRCParams, state: ADRCState, reference, measurement, gradients: Treatments = ALL_EXACT):
    """One ADRC sample (evaluation order in the module docstring).

    Args:
      params: :class:`ADRCParams`; state: :class:`ADRCState` at sample k.
      reference: r_k [Y], scalar; measurement: y_k [Y], scalar.
      gradients: treatment of the points ``adrc_control_clip``, ``fal`` and ``fhan``
      (:data:`jaxtrack.surrogates.POINTS`); all exact by default.

    Returns:
      (state at k + 1, u_k [U] the saturated control to apply over [t_k, t_k + h)).
    """
    second_order = params.order == 2
    tracking_error = state.td[0] - state.eso[0]
    rate_error = jnp.where(second_order, state.td[1] - state.eso[1], 0.0)
    error_sum, output = nlsef_step(params, state.error_sum, state.nlsef_output, tracking_error, rate_error, gradients)
    unsaturated = (output - total_disturbance(params, state.eso)) / params.b0
    control = gradients.at("adrc_control_clip").clip(
        unsaturated, -params.control_limit, params.control_limit, params.control_limit)
    # Conditional integration: the change this sample's integration brings to u0 (sum, and accumulator).
    held_output = jnp.where(params.nlsef_form == 0, state.nlsef_output, output - params.ki * (error_sum - state.error_sum))
    integration = jnp.where(params.nlsef_form == 2, 0.0, output - held_output)
    winding_up = (jnp.abs(unsaturated) > params.control_limit) & (jnp.sign(integration) == jnp.sign(unsaturated))
    error_sum = jnp.where(winding_up | (params.nlsef_form == 2), state.error_sum, error_sum)
    output = jnp.where(winding_up & (params.nlsef_form == 0), state.nlsef_output, output)
    eso = eso_step(params, state.eso, measurement, control, gradients)
    td = td_step(params, state.td, reference, gradients)
    return ADRCState(td, eso, error_sum, output), control


def eso_gains(kind: str, period: float, bandwidth: float | None = None, order: int = 2) -> dict:
    """ESO gains and fal settings of a named set (module docstring), as a dict of :class:`ADRCParams` fields.

    Args:
      kind: ``"paper"`` (Section III-C: 1/h, 1/(3h²), 1/(32h³), fal ½, ¼, δ_o = h), ``"han"`` (Han's nonlinear-ESO
        set 1/h, 1/(1.6 h^1.5), 1/(8.6 h^2.2), same fal) or ``"bandwidth"`` (Gao 2003, linear ESO: (3ω0, 3ω0², ω0³),
        order 1: (2ω0, ω0²)); ``"paper"`` and ``"han"`` exist for order 2 only.
      period: h [s]. bandwidth: ω0 [rad/s] for ``"bandwidth"`` (default 1/(3h), the ω0 behind the paper's β1, β2).
      order: 1 or 2.

    Returns:
      dict with beta1, beta2, beta3, eso_alpha2, eso_alpha3, eso_delta.
    """
    h = float(period)
    low, high = PARAM_RANGES["period"]
    if not (np.isfinite(h) and low <= h <= high):
        raise ParameterError(f"adrc.period: {h:g} is outside the allowed range [{low:g}, {high:g}]")
    if kind not in ESO_GAIN_SETS:
        raise ParameterError(f"eso_gains: {kind!r} is not one of {', '.join(ESO_GAIN_SETS)}")
    if order not in (1, 2):
        raise ParameterError(f"order: {order!r} is not 1 or 2")
    if kind == "bandwidth":
        omega = 1.0 / (3.0 * h) if bandwidth is None else float(bandwidth)
        if not (np.isfinite(omega) and omega > 0):
            raise ParameterError(f"eso_bandwidth: must be > 0 rad/s, got {bandwidth!r}")
        betas = (3 * omega, 3 * omega**2, omega**3) if order == 2 else (2 * omega, omega**2, 0.0)
        return dict(beta1=betas[0], beta2=betas[1], beta3=betas[2], eso_alpha2=1.0, eso_alpha3=1.0, eso_delta=h)
    if order != 2:
        raise ParameterError(f"eso_gains: {kind!r} is defined for order 2 only; use 'bandwidth' for order 1")
    if kind == "paper":
        betas = (1.0 / h, 1.0 / (3.0 * h**2), 1.0 / (32.0 * h**3))
    else:
        betas = (1.0 / h, 1.0 / (1.6 * h**1.5), 1.0 / (8.6 * h**2.2))
    return dict(beta1=betas[0], beta2=betas[1], beta3=betas[2], eso_alpha2=0.5, eso_alpha3=0.25, eso_delta=h)


def eso_linearisation(params: ADRCParams):
    """The ESO in its linear zone (|e| ≤ δ_o) as the discrete system z_{k+1} = A z_k + B (y_k, u_k).

    fal(e, α, δ) = e δ^(α−1) there, so with k_i = δ_o^(α_oi − 1):
    order 2: A = [[1 − hβ1, h, 0], [−hβ2 k2, 1, h], [−hβ3 k3, 0, 1]], B = [[hβ1, 0], [hβ2 k2, h b0], [hβ3 k3, 0]];
    order 1: A = [[1 − hβ1, h], [−hβ2 k2, 1]], B = [[hβ1, h b0], [hβ2 k2, 0]].
    A is also the estimation-error matrix (e_{k+1} = A e_k for a plant that matches the Euler model).
    Concrete, unbatched params (NumPy float64).

    Returns:
      (A, B): ((n, n), (n, 2)) with n = order + 1.
    """
    p = {name: float(np.asarray(value)) for name, value in params._asdict().items()}
    h = p["period"]
    k2 = p["eso_delta"] ** (p["eso_alpha2"] - 1.0)
    if int(p["order"]) == 1:
        a = np.array([[1.0 - h * p["beta1"], h], [-h * p["beta2"] * k2, 1.0]])
        b = np.array([[h * p["beta1"], h * p["b0"]], [h * p["beta2"] * k2, 0.0]])
        return a, b
    k3 = p["eso_delta"] ** (p["eso_alpha3"] - 1.0)
    a = np.array([[1.0 - h * p["beta1"], h, 0.0], [-h * p["beta2"] * k2, 1.0, h], [-h * p["beta3"] * k3, 0.0, 1.0]])
    b = np.array([[h * p["beta1"], 0.0], [h * p["beta2"] * k2, h * p["b0"]], [h * p["beta3"] * k3, 0.0]])
    return a, b


def eso_error_eigenvalues(params: ADRCParams):
    """Eigenvalues of the linearised ESO error dynamics (:func:`eso_linearisation`'s A); stable iff all |λ| < 1.

    Paper's Section III-C gains at h = 0.01, δ_o = h: 0.683, 0.659 ± 1.732j (spectral radius 1.853, unstable);
    Han's set 0.802, 0.599 ± 0.553j (0.815); bandwidth set 1 − ω0 h (triple). Concrete, unbatched params.

    Returns:
      (order + 1,) complex NumPy array.
    """
    return np.linalg.eigvals(eso_linearisation(params)[0])


_LOOP_GAINS = {
    # Section III-C lists (k_P1, k_I1, k_D1) and (k_P2, k_I2, k_D2) without saying which loop is which; Section III-C-2
    # names "the first one to control the lateral force F_L, and the other ... F_DP", so 1 = F_L, 2 = F_DP (the
    # closing sentence lists the loops in the other order: a doubt, flagged here).
    "lateral_force": dict(kp=0.17, ki=0.67, kd=0.20),
    "drawbar_pull": dict(kp=0.30, ki=0.70, kd=0.40),
}


def default_params(
    loop: str = "drawbar_pull",
    *,
    eso_gains_kind: str = "paper",
    eso_bandwidth: float | None = None,
    nlsef_form: str = "as_printed",
    order: int = 2,
    dtype=jnp.float32,
    **overrides,
) -> ADRCParams:
    """Paper 2, Section III-C: h = 0.01 s, r0 = 50, h0 = h, ESO gains of :func:`eso_gains`, α1 = 0.75, α2 = 0.67,
    ε1 = ε2 = 2h, and the NLSEF gains of ``loop`` (``"lateral_force"``: k_P1, k_I1, k_D1 = 0.17, 0.67, 0.20;
    ``"drawbar_pull"``: k_P2, k_I2, k_D2 = 0.30, 0.70, 0.40 — the paper does not say which set is which, see the
    source). Not in the paper, chosen here: b0 = 1, no control limit.

    The defaults reproduce the paper literally and are **not** a working loop: the ESO gains are locally unstable at
    h = 0.01 (limit cycle) and the ``"as_printed"`` NLSEF is unstable behind the ESO compensation (module docstring).
    For a stable loop pass e.g. ``eso_gains_kind="han"`` or ``"bandwidth"``, ``nlsef_form="pid"`` or ``"fal_pd"``,
    and gains and b0 tuned for the plant.

    Args:
      loop: one of :data:`LOOPS`. eso_gains_kind, eso_bandwidth, order: passed to :func:`eso_gains`.
      nlsef_form: one of :data:`NLSEF_FORMS`. dtype: float dtype of the leaves (codes are int32).
      overrides: any :class:`ADRCParams` field (numbers; ``nlsef_form``/``order`` via the keywords above).

    Returns:
      validated :class:`ADRCParams`.
    """
    if loop not in LOOPS:
        raise ParameterError(f"loop: {loop!r} is not one of {', '.join(LOOPS)}")
    if nlsef_form not in NLSEF_FORMS:
        raise ParameterError(f"nlsef_form: {nlsef_form!r} is not one of {', '.join(NLSEF_FORMS)}")
    period = float(overrides.get("period", 0.01))
    values = dict(
        period=period,
        td_speed=50.0,
        td_filter=period,
        **eso_gains(eso_gains_kind, period, eso_bandwidth, order),
        b0=1.0,
        **_LOOP_GAINS[loop],
        alpha1=0.75,
        alpha2=0.67,
        delta1=2.0 * period,
        delta2=2.0 * period,
        control_limit=np.inf,
    )
    values = fill_defaults(values, overrides, "adrc")
    params = ADRCParams(
        **{name: jnp.asarray(value, dtype) for name, value in values.items()},
        nlsef_form=jnp.asarray(NLSEF_FORMS.index(nlsef_form), jnp.int32),
        order=jnp.asarray(order, jnp.int32),
    )
    return validate_params(params)
