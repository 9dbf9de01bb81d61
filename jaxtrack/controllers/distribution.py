"""Driving-force distribution of the tracked vehicle (paper 1, Section III-C and eqs. 37–38).

Proposed distribution from the instantaneous turning centre (ITC). The ITC in vehicle coordinates (eqs. 16–17) is
^v x_ic = −v_y/φ̇ and ^v y_ic = v_x/φ̇ − (v_r + v_l)/(2φ̇); the controller knows v_x as the TVNN estimate and
(v_r + v_l)/2 as the encoder crawler speed, so y_ic measures the longitudinal slip during a turn. 1/φ̇ is
regularised as φ̇/(φ̇² + ε²) (y_ic → 0 when not turning). Eq. (17) is singular at φ̇ = 0, and the regularised
gain from the slip speed v_x − (v_r + v_l)/2 to y_ic peaks at 1/(2ε): with ε = 0.05 rad/s a 1 cm/s slip speed
moves y_ic by 0.1 m (0.4 W) on gyro noise alone in straight driving, and the forward force jumps between the
crawlers; the controller default ε = 0.3 rad/s (``turning_rate_floor``) keeps the weights still there. It also
scales y_ic in a turn by φ̇²/(φ̇² + ε²): 0.52 at the π/10 rad/s of the bundled turning and circle experiments, 0.74
at 0.5 rad/s, 0.92 at 1 rad/s, so at those rates the distribution acts on about half the measured slip (a
trade-off against the straight-line chatter; smaller ε moves the weights further). The forces of eq. (20) without its second, disturbance
term (which the paper leaves to the WOB) are

    F_r = w_r v̇ + (J_v/W) φ̈,   F_l = w_l v̇ − (J_v/W) φ̈,
    w_r = m · sat_[0,1](1/2 − y_ic/W),   w_l = m · sat_[0,1](1/2 + y_ic/W)     (eqs. 21–22)

Eq. (15) writes the distribution as F = (1/R) w J⁻¹ [v̇, φ̈]ᵀ; taken literally, with the J of eq. (13)
(J⁻¹ = [[1/R, W/(2R)], [1/R, −W/(2R)]]), it gives F_r = w_r (v̇ + (W/2) φ̈)/R², whose terms are in kg/(m s²), not
newtons, and it has no J_v/W term. We implement eq. (20), which follows from eqs. (5), (18) and (19) (m v̇ = F_r +
F_l and eq. 18 solved for F_r and F_l give exactly its two terms), and read eq. (15) as the statement that the
weights w_i act as the crawlers' virtual inertias. Eq. (17) is used as printed, with the estimates the controller
has (above).

Eqs. (21–22) print the limits as 0 ≤ w_i ≤ 1 on the weights themselves, which have units of mass (m/2 = 2.65 kg at
y_ic = 0, so the printed bound would clip even the equal split); we read them as bounds on the dimensionless
fraction, which keeps the equal split at y_ic = 0 (the paper's own statement under eq. 20) and prevents a crawler
from being asked to push against the turn's translational acceleration.

Baseline matrix D (eqs. 37–38, method of the paper's ref. [30]): F = D [v̇, φ̈]ᵀ with D = J⁻¹ M_n / R,
J = [[R/2, R/2], [R/W, −R/W]] (eq. 13), M_n = R² [[m/4 + J_v/W² + J_m/R², m/4 − J_v/W²], [m/4 − J_v/W², m/4 + J_v/W² +
J_m/R²]]. As printed (J⁻¹ before M_n) the product mixes the rows of translational and rotational acceleration,
so that a yaw acceleration demands forces of the *same* sign on both crawlers — the interference the paper shows
in Fig. 8. ``matrix_d(..., order="consistent")`` gives the dimensionally consistent M_n J⁻¹ / R (rigid-body inverse
dynamics), selected by ``controller.matrix_d_form = "consistent"``; the bundled experiments use the printed form,
which is what the paper compared against. With the consistent D the turning run's heading error is ITC's (measured
2026-12-24 on ``experiments/turning.toml``, README): in simulation the ITC distribution's advantage over matrix D
(Figs. 8–9) comes from the printed D's row mixing, not from the weighting.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxtrack import small_linalg
from jaxtrack.surrogates import EXACT, Gradients


def turning_centre(velocity_estimate, encoder_speed, yaw_rate, turning_rate_floor):
    """^v y_ic [m] of eq. (17) with the regularised 1/φ̇ (module docstring)."""
    inverse_rate = yaw_rate / (yaw_rate**2 + turning_rate_floor**2)
    return (velocity_estimate - encoder_speed) * inverse_rate


def turning_centre_weights(y_ic, mass, tread, gradients: Gradients = EXACT):
    """(2,) [kg] the weights w_r, w_l of eqs. (21–22); the clip to [0, 1] under ``gradients`` (point
    ``weight_clip`` of :data:`jaxtrack.surrogates.POINTS`, scale 1)."""
    return mass * jnp.stack([gradients.clip(0.5 - y_ic / tread, 0.0, 1.0), gradients.clip(0.5 + y_ic / tread, 0.0, 1.0)])


def turning_centre_forces(forward_accel, yaw_accel, velocity_estimate, encoder_speed, yaw_rate, mass, tread,
                          yaw_inertia, turning_rate_floor, gradients: Gradients = EXACT):
    """(forces (2,) [N], weights (2,) [kg]) of the proposed distribution (eq. 20, first term, with eqs. 21–22)."""
    y_ic = turning_centre(velocity_estimate, encoder_speed, yaw_rate, turning_rate_floor)
    weights = turning_centre_weights(y_ic, mass, tread, gradients)
    moment_term = yaw_inertia / tread * yaw_accel
    return jnp.stack([weights[0] * forward_accel + moment_term, weights[1] * forward_accel - moment_term]), weights


def matrix_d(mass, tread, yaw_inertia, motor_inertia, sprocket_radius, order: str = "as_printed"):
    """(2, 2) distribution matrix D of eq. (38); ``order`` "as_printed" (J⁻¹ M_n / R) or "consistent" (M_n J⁻¹ / R)."""
    r, w = sprocket_radius, tread
    jacobian = jnp.stack([jnp.stack([r / 2, r / 2]), jnp.stack([r / w, -r / w])])
    diagonal = mass / 4 + yaw_inertia / w**2 + motor_inertia / r**2
    off_diagonal = mass / 4 - yaw_inertia / w**2
    inertia = r**2 * jnp.stack([jnp.stack([diagonal, off_diagonal]), jnp.stack([off_diagonal, diagonal])])
    inverse = small_linalg.inverse2(jacobian)
    if order == "as_printed":
        return inverse @ inertia / r
    if order == "consistent":
        return inertia @ inverse / r
    raise ValueError(f"matrix_d order {order!r}: allowed 'as_printed', 'consistent'")


def matrix_d_forces(forward_accel, yaw_accel, mass, tread, yaw_inertia, motor_inertia, sprocket_radius,
                    consistent=0.0):
    """(2,) [N] F = D [v̇, φ̈]ᵀ with the D of eq. (38): as printed, or the consistent order where ``consistent``
    > 0.5 (a numeric switch, so that variants with either form run in one batch)."""
    printed = matrix_d(mass, tread, yaw_inertia, motor_inertia, sprocket_radius)
    rigid = matrix_d(mass, tread, yaw_inertia, motor_inertia, sprocket_radius, order="consistent")
    d = jnp.where(consistent > 0.5, rigid, printed)
    return d @ jnp.stack([forward_accel, yaw_accel])
