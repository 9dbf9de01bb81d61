"""First-order low-pass Q(s) = g/(s + g) and the pseudo-differentiation disturbance observer built on it.

Disturbance observer (Ohishi, Ohnishi & Miyachi 1983; Murakami, Yu & Ohnishi, IEEE TIE 40(2) 1993): for a plant
M v̇ = F − d with nominal mass M_n, the estimate d̂ = Q(s)(F − M_n s v) is computed without an explicit derivative as

    d̂ = Q(s) (F + g M_n v) − g M_n v,

(paper 1: the motor DOB of Fig. 2 with J_mn, the DFOB of eq. 11 with J_mn/R² on the estimated crawler velocity,
the WOB of Fig. 6 at acceleration level with M_n = 1).

Discretisation at sample time T. At the paper's g = 188.4 rad/s and T = 3 ms, g T = 0.565: the choice matters.
At ω = g the continuous filter has −45° of phase; ZOH gives ≈ −63°, Tustin ≈ −46°, backward Euler ≈ −37°
(../shared/REFERENCE.md §3). Worse, the pseudo-derivative built with a ZOH filter implies a derivative gain
g/(1 − e^(−gT)) instead of 1/T, so under constant acceleration it over-reads the inertial term by
gT/(1 − e^(−gT)) ≈ 1.31. Plain Tustin and backward Euler have exactly the continuous ramp lag 1/g, so the DOB is
unbiased under constant acceleration. Tustin prewarped at ω = g puts the −3 dB point exactly at g but shortens the
ramp lag to T/(2 tan(gT/2)) = 0.973/g, a 2.7 % under-read of the inertial term (``tests/test_observers.py``
measures both). The default is therefore **plain Tustin** (unbiased, phase closest to the continuous design, cutoff
warped by 2.5 %); ``"tustin_prewarp"``, ``"backward_euler"`` and ``"zoh"`` are selectable.
Difference equations (u: filter input, y: output):

* ``"tustin"``:  α = gT/2; y_k = ((1 − α) y_{k−1} + α (u_k + u_{k−1})) / (1 + α)
* ``"tustin_prewarp"``:  the same with α = tan(gT/2)
* ``"backward_euler"``: y_k = (y_{k−1} + gT u_k) / (1 + gT)
* ``"zoh"``: y_k = e^(−gT) y_{k−1} + (1 − e^(−gT)) u_{k−1}    (one-sample delay, as python-control's c2d 'zoh')

All are checked against python-control's ``sample_system`` in ``tests/test_observers.py``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

METHODS = ("tustin", "tustin_prewarp", "backward_euler", "zoh")


class LowPassState(NamedTuple):
    """output: y_{k−1}; previous_input: u_{k−1} (same shape as the filtered signal)."""

    output: jax.Array
    previous_input: jax.Array


def lowpass_init(initial_input, initial_output=None) -> LowPassState:
    """Filter at rest at the given input (y = u unless ``initial_output`` is given)."""
    initial_input = jnp.asarray(initial_input)
    output = initial_input if initial_output is None else jnp.asarray(initial_output)
    return LowPassState(output, initial_input)


def lowpass_step(state: LowPassState, signal, cutoff, period, method: str = "tustin"):
    """One sample of Q(s) = g/(s+g) discretised by ``method`` (module docstring).

    Args:
      state: :class:`LowPassState`.
      signal: u_k, any shape matching the state.
      cutoff: g [rad/s]; period: T [s].
      method: one of :data:`METHODS` (static).

    Returns:
      (new state, y_k).
    """
    gain = cutoff * period
    if method in ("tustin", "tustin_prewarp"):
        alpha = 0.5 * gain if method == "tustin" else jnp.tan(0.5 * gain)
        output = ((1.0 - alpha) * state.output + alpha * (signal + state.previous_input)) / (1.0 + alpha)
    elif method == "backward_euler":
        output = (state.output + gain * signal) / (1.0 + gain)
    elif method == "zoh":
        decay = jnp.exp(-gain)
        output = decay * state.output + (1.0 - decay) * state.previous_input
    else:
        raise ValueError(f"discretisation method {method!r}: allowed {', '.join(METHODS)}")
    return LowPassState(output, signal), output


def disturbance_init(force, velocity, nominal_mass, cutoff) -> LowPassState:
    """DOB state in steady state with zero disturbance estimate at the given force and velocity."""
    filter_input = force + cutoff * nominal_mass * velocity
    return lowpass_init(filter_input)


def disturbance_step(state: LowPassState, force, velocity, nominal_mass, cutoff, period, method: str = "tustin"):
    """One sample of the pseudo-differentiation DOB, d̂ = Q (F + g M_n v) − g M_n v.

    Args:
      force: F_k, the applied (reference) force or torque, any shape.
      velocity: v_k, the measured (or estimated) velocity, same shape.
      nominal_mass: M_n (mass, inertia, or 1 for an acceleration-level observer).
      cutoff: g [rad/s]; period: T [s]; method: discretisation (static).

    Returns:
      (new state, d̂_k) in the units of ``force``.
    """
    feedback = cutoff * nominal_mass * velocity
    state, filtered = lowpass_step(state, force + feedback, cutoff, period, method)
    return state, filtered - feedback
