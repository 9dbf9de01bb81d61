"""Discrete observers and controller blocks of paper 1 against independent references (python-control, closed forms)."""

from __future__ import annotations

import math

import control as ct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack.controllers import distribution
from jaxtrack.observers import first_order, heading

PERIOD = 0.003
CUTOFF = 188.4  # rad/s, DOB and DFOB of Tables 3-4; g T = 0.565


def _reference_filter(method):
    continuous = ct.tf([CUTOFF], [1.0, CUTOFF])
    if method == "tustin":
        return ct.sample_system(continuous, PERIOD, "tustin")
    if method == "tustin_prewarp":
        return ct.sample_system(continuous, PERIOD, "tustin", prewarp_frequency=CUTOFF)
    if method == "backward_euler":
        return ct.sample_system(continuous, PERIOD, "backward_diff")
    return ct.sample_system(continuous, PERIOD, "zoh")


def _run_lowpass(method, signal):
    def step(state, u):
        return first_order.lowpass_step(state, u, CUTOFF, PERIOD, method)

    _, outputs = jax.lax.scan(step, first_order.lowpass_init(jnp.zeros(())), jnp.asarray(signal))
    return np.asarray(outputs)


@pytest.mark.parametrize("method", first_order.METHODS)
def test_lowpass_matches_python_control_discretisation(method):
    rng = np.random.default_rng(0)
    signal = np.concatenate([np.zeros(3), np.ones(40), rng.normal(size=200)])
    reference = ct.forced_response(_reference_filter(method), U=signal).outputs
    np.testing.assert_allclose(_run_lowpass(method, signal), reference, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("method", first_order.METHODS)
def test_disturbance_observer_matches_python_control(method):
    """d̂ = Q (F + g M v) − g M v as a two-input discrete system, against python-control's response."""
    mass = 3.1e-6
    rng = np.random.default_rng(1)
    force = rng.normal(size=300)
    velocity = np.cumsum(rng.normal(size=300)) * 0.01
    q = _reference_filter(method)
    reference = (
        ct.forced_response(q, U=force + CUTOFF * mass * velocity).outputs - CUTOFF * mass * velocity
    )

    def step(state, inputs):
        f, v = inputs
        return first_order.disturbance_step(state, f, v, mass, CUTOFF, PERIOD, method)

    _, estimate = jax.lax.scan(step, first_order.lowpass_init(jnp.zeros(())), (jnp.asarray(force), jnp.asarray(velocity)))
    np.testing.assert_allclose(np.asarray(estimate), reference, rtol=1e-9, atol=1e-12)


def test_dob_recovers_a_constant_disturbance_and_the_zoh_bias():
    """Plant M v̇ = F − d under constant acceleration: Tustin and backward Euler read d exactly in steady state;
    the ZOH pseudo-derivative over-reads the inertial term by g T / (1 − e^(−gT)) (REFERENCE §3) and prewarped
    Tustin under-reads it by its shorter ramp lag, T / (2 tan(gT/2)) instead of 1/g."""
    mass, disturbance, accel = 2.0, 0.7, 1.5
    time = np.arange(400) * PERIOD
    velocity = accel * time
    force = np.full_like(time, mass * accel + disturbance)
    for method in first_order.METHODS:
        def step(state, inputs, method=method):
            f, v = inputs
            return first_order.disturbance_step(state, f, v, mass, CUTOFF, PERIOD, method)

        _, estimate = jax.lax.scan(
            step, first_order.disturbance_init(force[0], 0.0, mass, CUTOFF), (jnp.asarray(force), jnp.asarray(velocity))
        )
        final = float(estimate[-1])
        if method == "zoh":
            bias = CUTOFF * PERIOD / (1 - math.exp(-CUTOFF * PERIOD))
            expected = disturbance - mass * accel * (bias - 1.0)
            assert abs(bias - 1.31) < 0.01
            assert final == pytest.approx(expected, rel=1e-6)
        elif method == "tustin_prewarp":
            lag_ratio = PERIOD * CUTOFF / (2 * math.tan(CUTOFF * PERIOD / 2))
            assert final == pytest.approx(disturbance + mass * accel * (1 - lag_ratio), rel=1e-6)
            assert 1 - lag_ratio == pytest.approx(0.027, abs=0.001)
        else:
            assert final == pytest.approx(disturbance, rel=1e-9)


def test_tustin_has_the_closest_phase_at_the_cutoff():
    phase = {}
    for method in first_order.METHODS:
        response = _reference_filter(method)(np.exp(1j * CUTOFF * PERIOD))
        phase[method] = math.degrees(np.angle(response))
    assert abs(phase["tustin"] + 45.0) < abs(phase["backward_euler"] + 45.0)
    assert abs(phase["tustin"] + 45.0) < abs(phase["zoh"] + 45.0)
    assert phase["tustin"] == pytest.approx(-46.0, abs=1.0) and phase["tustin_prewarp"] == pytest.approx(-45.0, abs=0.01)
    assert phase["zoh"] == pytest.approx(-63.0, abs=1.5)
    assert phase["backward_euler"] == pytest.approx(-37.0, abs=1.5)


def test_force_loop_poles_with_dfob_delay():
    """The PI force loop C(z) z⁻¹ Q(z) at Table 3's gains: backward-Euler integral stable (|z| ≈ 0.91), the
    forward-Euler integral unstable (|z| ≈ 1.13): the reason for the controller's integral form."""
    q = _reference_filter("tustin")
    z = ct.tf([1, 0], [1], PERIOD)
    kp, ki = 0.2, 500.0
    backward = ct.feedback((kp + ki * PERIOD * z / (z - 1)) * q / z, 1)
    forward = ct.feedback((kp + ki * PERIOD / (z - 1)) * q / z, 1)
    assert np.abs(ct.poles(backward)).max() == pytest.approx(0.909, abs=0.01)
    assert np.abs(ct.poles(forward)).max() > 1.1


def test_force_loop_of_the_controller_matches_the_linear_model():
    """The controller's force PI (position.force_pi_step) on the DFOB, fed a constant reference with J_c ≈ 0,
    against python-control; and its anti-windup: with a limit the loop reaches, the integral stops while the
    output is saturated in the error's direction."""
    from jaxtrack.controllers import position

    q = _reference_filter("tustin")
    z = ct.tf([1, 0], [1], PERIOD)
    kp, ki = 0.2, 500.0
    closed = ct.feedback((kp + ki * PERIOD * z / (z - 1)) * q / z, 1)
    reference = np.ones(200)
    expected = ct.forced_response(closed, U=reference).outputs
    # Same loop written as the controller computes it (integral includes the current error; DFOB input is the
    # previous tick's motor force; the inertial term vanishes with v̂ = 0).
    def run(limit):
        state = first_order.lowpass_init(jnp.zeros(()))
        integral, previous_force, estimates, integrals = 0.0, 0.0, [], []
        for r in reference:
            state, estimate = first_order.disturbance_step(state, previous_force, 0.0, 0.0, CUTOFF, PERIOD, "tustin")
            previous_force, integral = position.force_pi_step(integral, r - estimate, kp, ki, limit, PERIOD)
            estimates.append(float(estimate))
            integrals.append(float(integral))
        return np.asarray(estimates), np.asarray(integrals)

    estimates, _ = run(1e9)
    np.testing.assert_allclose(estimates, expected, atol=1e-9)
    # Limit 0.5 of a unit reference: the output saturates at 0.5 and the estimate settles there; the integral is
    # held (it would grow by T e = 1.5e-3 per tick without the anti-windup) while the candidate output
    # K_fp e + K_fi (I + T e) stays beyond the limit.
    estimates, integrals = run(0.5)
    assert estimates[-1] == pytest.approx(0.5, abs=1e-6)
    assert np.ptp(integrals[100:]) == 0.0
    error = 1.0 - estimates[-1]
    assert kp * error + ki * (integrals[-1] + PERIOD * error) >= 0.5  # the candidate output is beyond the limit


def test_distribution_splits_equally_without_turning_centre_offset():
    mass, tread, inertia = 5.3, 0.24, 0.0529
    forces, weights = distribution.turning_centre_forces(
        jnp.asarray(0.8), jnp.asarray(0.0), jnp.asarray(0.2), jnp.asarray(0.2), jnp.asarray(0.5), mass, tread,
        inertia, 0.05,
    )
    np.testing.assert_allclose(np.asarray(weights), [mass / 2, mass / 2], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(forces), [mass / 2 * 0.8, mass / 2 * 0.8], rtol=1e-12)
    forces, _ = distribution.turning_centre_forces(
        jnp.asarray(0.0), jnp.asarray(2.0), jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.5), mass, tread,
        inertia, 0.05,
    )
    assert float(forces[0]) == pytest.approx(inertia / tread * 2.0) and float(forces[1]) == pytest.approx(-inertia / tread * 2.0)


def test_turning_centre_weights_are_limited():
    weights = distribution.turning_centre_weights(jnp.asarray([-1.0, 0.06, 1.0]), 5.3, 0.24)
    np.testing.assert_allclose(np.asarray(weights)[0], [5.3, 5.3 * 0.25, 0.0], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(weights)[1], [0.0, 5.3 * 0.75, 5.3], rtol=1e-12)


def test_matrix_d_against_hand_computation():
    m, w, jv, jm, r = 5.3, 0.24, 0.0529, 3.1e-6, 0.05
    a = m / 4 + jv / w**2 + jm / r**2
    b = m / 4 - jv / w**2
    jacobian_inverse = np.array([[1 / r, w / (2 * r)], [1 / r, -w / (2 * r)]])
    inertia = r**2 * np.array([[a, b], [b, a]])
    np.testing.assert_allclose(np.asarray(distribution.matrix_d(m, w, jv, jm, r)), jacobian_inverse @ inertia / r, rtol=1e-12)
    # by hand, entry by entry: D = [[a + b W/2, b + a W/2], [a − b W/2, b − a W/2]]
    by_hand = np.array([[a + b * w / 2, b + a * w / 2], [a - b * w / 2, b - a * w / 2]])
    np.testing.assert_allclose(np.asarray(distribution.matrix_d(m, w, jv, jm, r)), by_hand, rtol=1e-12)
    consistent = np.asarray(distribution.matrix_d(m, w, jv, jm, r, order="consistent"))
    np.testing.assert_allclose(consistent @ [1.0, 0.0], [m / 2 + jm / r**2] * 2, rtol=1e-12)
    # As printed, a yaw acceleration asks both crawlers for forces of the same sign (the interference of Fig. 8).
    yaw_column = np.asarray(distribution.matrix_d(m, w, jv, jm, r))[:, 1]
    assert np.all(yaw_column > 0)
    # Consistent order, a pure yaw acceleration: opposite forces ±(J_v/W + J_m W/(2R²)) φ̈ (rigid-body inverse
    # dynamics with the crawler inertia), and matrix_d_forces selects either form by its numeric switch.
    np.testing.assert_allclose(consistent @ [0.0, 1.0], np.array([1.0, -1.0]) * (jv / w + jm * w / (2 * r**2)),
                               rtol=1e-12)
    for switch, expected in ((0.0, by_hand), (1.0, consistent)):
        forces = distribution.matrix_d_forces(0.3, -2.0, m, w, jv, jm, r, consistent=switch)
        np.testing.assert_allclose(np.asarray(forces), expected @ [0.3, -2.0], rtol=1e-12)


def test_heading_filter_estimates_gyro_bias_while_moving():
    # the filter's noise model matched to the simulated noise (the default assumes a 10× noisier accelerometer row),
    # and an uncalibrated gyro (bias prior 0.01 rad/s instead of the start-up calibration's σ_g/√N)
    params = heading.default_params(period=PERIOD, accel_noise_std=0.02, dtype=jnp.float64)
    params = params._replace(initial_bias_var=jnp.asarray(0.01**2, jnp.float64))
    rng = np.random.default_rng(3)
    bias, speed, rate = 0.01, 0.2, 0.3
    n = 4000
    true_rate = rate * np.sin(np.arange(n) * PERIOD)
    gyro = true_rate + bias + 0.005 * rng.normal(size=n)
    accel = speed * true_rate + 0.02 * rng.normal(size=n)

    def step(state, inputs):
        g, a = inputs
        state = heading.step(params, state, g, a, jnp.asarray(speed))
        return state, state.mean

    _, means = jax.lax.scan(step, heading.init(params, jnp.asarray(0.0)), (jnp.asarray(gyro), jnp.asarray(accel)))
    true_heading = np.cumsum(true_rate) * PERIOD
    assert abs(float(means[-1, 2]) - bias) < 0.003
    assert np.max(np.abs(np.asarray(means[:, 0]) - true_heading)) < 0.02


def _textbook_heading_filter(params, mean, covariance, gyro, accel, speed):
    """The filter of :mod:`jaxtrack.observers.heading` as matrices (NumPy float64): predict, then the gyro and the
    accelerometer rows, each in Joseph form."""
    period = float(params.period)
    transition = np.array([[1.0, period, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    process = np.diag([0.0, float(params.yaw_rate_walk) * period, float(params.bias_walk) * period])
    mean, covariance = transition @ mean, transition @ covariance @ transition.T + process
    for row, z, r in (([0.0, 1.0, 1.0], gyro, float(params.gyro_noise)), ([0.0, speed, 0.0], accel,
                                                                          float(params.accel_noise))):
        row = np.asarray(row)
        gain = covariance @ row / (row @ covariance @ row + r)
        mean = mean + gain * (z - row @ mean)
        joseph = np.eye(3) - np.outer(gain, row)
        covariance = joseph @ covariance @ joseph.T + r * np.outer(gain, gain)
    return mean, 0.5 * (covariance + covariance.T)


def test_heading_filter_is_the_textbook_matrix_filter():
    # The filter is written entry by entry (no batched 3x3 dots); it must be the matrix filter to float64 rounding,
    # over random readings and speeds (either sign, and zero, where the accelerometer row carries no information),
    # one vehicle and a vmapped batch alike.
    params = heading.default_params(dtype=jnp.float64)
    rng = np.random.default_rng(11)
    steps, batch = 60, 4
    gyro, accel = rng.normal(0.0, 0.5, (steps, batch)), rng.normal(0.0, 1.0, (steps, batch))
    speed = rng.uniform(-0.6, 0.6, (steps, batch))
    speed[::7] = 0.0
    start = jnp.asarray(rng.uniform(-3.0, 3.0, batch))

    def run(initial, g, a, v):
        return jax.lax.scan(lambda s, x: (heading.step(params, s, *x), None), initial, (g, a, v))[0]

    initial = jax.vmap(lambda h: heading.init(params, h, 0.002))(start)
    final = jax.jit(jax.vmap(run, in_axes=(0, 1, 1, 1)))(initial, gyro, accel, speed)
    for b in range(batch):
        mean, covariance = np.asarray(heading.init(params, start[b], 0.002).mean), np.diag(
            [1e-8, 1e-4, float(params.initial_bias_var)])
        for k in range(steps):
            mean, covariance = _textbook_heading_filter(params, mean, covariance, gyro[k, b], accel[k, b], speed[k, b])
        np.testing.assert_allclose(np.asarray(final.mean[b]), mean, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(np.asarray(final.covariance[b]), covariance, rtol=1e-10,
                                   atol=1e-12 * np.abs(covariance).max())
        assert np.all(np.linalg.eigvalsh(np.asarray(final.covariance[b])) > 0)
    single = jax.jit(run)(heading.init(params, start[0], 0.002), gyro[:, 0], accel[:, 0], speed[:, 0])
    np.testing.assert_allclose(np.asarray(single.covariance), np.asarray(final.covariance[0]), rtol=1e-14, atol=0)


def test_vtvc_reference_is_limited_as_eq_31():
    from jaxtrack.controllers.position import virtual_turning_rate

    lateral = jnp.asarray([-50.0, -0.02, 0.0, 0.02, 50.0])
    rate = np.asarray(virtual_turning_rate(lateral, jnp.asarray(0.1), 0.1, 10.0, 0.02))
    assert np.all(np.abs(rate) <= 10.0) and rate[0] == -10.0 and rate[-1] == 10.0
    # inside the limit it is K_vt ÿ / v_x (eq. 30) up to the regularisation ε² / v_x² = 4 %
    np.testing.assert_allclose(rate[1:4], 0.1 * np.asarray(lateral[1:4]) * 0.1 / (0.01 + 0.0004), rtol=1e-6)
    # finite and odd through v_x = 0
    through_zero = np.asarray(virtual_turning_rate(jnp.asarray(1.0), jnp.asarray([-1e-9, 0.0, 1e-9]), 0.1, 10.0, 0.02))
    assert np.all(np.isfinite(through_zero)) and through_zero[1] == 0.0 and through_zero[0] == -through_zero[2]


def test_velocity_fusion_removes_accelerometer_bias_and_has_the_designed_poles():
    """The TVNN–accelerometer complementary filter (position controller, step 3): a constant accelerometer offset
    leaves no velocity error in steady state (it is estimated), and the discrete error dynamics have a double pole
    at ≈ exp(−g T) (python-control on the filter's own state-space form, built from one-step responses)."""
    from jaxtrack.controllers.position import fuse_velocity

    cutoff, period, offset, speed = 20.0, 0.003, 0.05, 0.3

    def step(carry, _):
        velocity, bias = fuse_velocity(carry[0], carry[1], jnp.asarray(speed), jnp.asarray(offset), cutoff, period)
        return (velocity, bias), None

    (velocity, bias), _ = jax.lax.scan(step, (jnp.asarray(0.0), jnp.asarray(0.0)), None, length=3000)
    assert abs(float(velocity) - speed) < 1e-9 and abs(float(bias) - offset) < 1e-9

    # State-space matrices from unit responses of the (linear) update: x = (v, b), u = (v_source, a_x).
    def update(x, u):
        return jnp.stack(fuse_velocity(x[0], x[1], u[0], u[1], cutoff, period))

    zero2 = jnp.zeros(2)
    a_matrix = np.stack([np.asarray(update(e, zero2)) for e in np.eye(2)], axis=1)
    b_matrix = np.stack([np.asarray(update(zero2, e)) for e in np.eye(2)], axis=1)
    system = ct.ss(a_matrix, b_matrix, np.eye(2), np.zeros((2, 2)), period)
    poles = np.sort(system.poles().real)
    assert np.all(np.abs(system.poles()) < 1.0)
    gt = cutoff * period
    expected = np.sort(np.roots([1.0, -(2.0 - 2.0 * gt - gt**2), 1.0 - 2.0 * gt]).real)
    np.testing.assert_allclose(poles, expected, atol=1e-6)
    assert abs(0.5 * (poles[1] - poles[0]) - gt**1.5) < gt**2
    # DC gain: v̂ follows v_source with gain 1 and ignores a constant a_x (which goes to the bias state).
    dc = np.asarray(system.dcgain())
    np.testing.assert_allclose(dc[0], [1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(dc[1], [0.0, 1.0], atol=1e-9)
