"""ADRC after Han (paper 2, Section III) against independent references: a NumPy transcription of fhan, the
minimum-time property of the TD, python-control for the ESO in its linear zone, closed loops on known plants."""

from __future__ import annotations

import control as ct
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxtrack.controllers import adrc
from jaxtrack.errors import ParameterError

H = 0.01  # s, paper 2's ADRC sample time


def _params(**overrides):
    keywords = {k: overrides.pop(k) for k in ("loop", "eso_gains_kind", "eso_bandwidth", "nlsef_form", "order") if k in overrides}
    return adrc.default_params(dtype=jnp.float64, **keywords, **overrides)


# ---------------------------------------------------------------------------------------------------------------------
# fhan, fal


def _fhan_reference(x1, x2, r, h0):
    """Han (2009) fhan in its piecewise form, transcribed independently of the fsg form in the library."""
    d = r * h0**2
    a0 = h0 * x2
    y = x1 + a0
    a1 = np.sqrt(d * (d + 8.0 * np.abs(y)))
    a2 = a0 + np.sign(y) * (a1 - d) / 2.0
    a = np.where(np.abs(y) <= d, a0 + y, a2)
    return np.where(np.abs(a) <= d, -r * a / d, -r * np.sign(a))


@pytest.mark.parametrize("r, h0", [(50.0, 0.01), (0.5, 0.05), (300.0, 0.003)])
def test_fhan_matches_numpy_transcription_on_a_grid(r, h0):
    scale = r * h0**2  # d: the grid straddles both switching surfaces |y| = d and |a| = d
    x1, x2 = np.meshgrid(np.linspace(-30, 30, 241) * scale, np.linspace(-30, 30, 241) * scale / h0)
    x1, x2 = x1.ravel(), x2.ravel()
    got = np.asarray(jax.jit(adrc.fhan)(x1, x2, r, h0))
    np.testing.assert_allclose(got, _fhan_reference(x1, x2, r, h0), rtol=1e-12, atol=1e-12 * r)
    assert np.all(np.abs(got) <= r * (1 + 1e-12))
    np.testing.assert_allclose(np.asarray(adrc.fhan(-x1, -x2, r, h0)), -got, rtol=0, atol=1e-12 * r)  # odd
    assert np.any(np.abs(got) < 0.99 * r) and np.any(np.abs(got) == r)  # both zones were exercised


def test_fal_is_linear_inside_the_zone_continuous_at_delta_and_has_finite_gradients():
    alpha, delta = 0.5, 0.02
    e = np.linspace(-0.1, 0.1, 401)
    expected = np.where(np.abs(e) <= delta, e / delta ** (1 - alpha), np.abs(e) ** alpha * np.sign(e))
    np.testing.assert_allclose(np.asarray(adrc.fal(e, alpha, delta)), expected, rtol=1e-13, atol=1e-15)
    just_outside = delta * (1 + 1e-9)
    assert abs(float(adrc.fal(just_outside, alpha, delta)) - float(adrc.fal(delta, alpha, delta))) < 1e-9
    slope = jax.grad(adrc.fal)(0.0, alpha, delta)
    assert float(slope) == pytest.approx(delta ** (alpha - 1), rel=1e-14)
    assert np.all(np.isfinite(jax.vmap(jax.grad(adrc.fal), (0, None, None))(jnp.asarray(e), alpha, delta)))


# ---------------------------------------------------------------------------------------------------------------------
# Tracking differentiator


def _td_response(params, height, steps):
    def body(td, _):
        td = adrc.td_step(params, td, height)
        return td, td

    return np.asarray(jax.lax.scan(body, jnp.zeros(2), None, length=steps)[1])


@pytest.mark.parametrize("height", [1.0, -2.5, 0.3, 7.0])
def test_td_reaches_a_step_in_minimum_time_and_lands_exactly(height):
    """Bang-bang from rest with |acceleration| ≤ r0 takes √(4|Δ|/r0); Han's discrete synthesis lands exactly (to
    rounding) within a few samples of that, overshooting on its last step by less than d/4 = r0 h0²/4, the
    acceleration quantum of one sample."""
    params = _params()
    r0 = float(params.td_speed)
    response = _td_response(params, height, 300)
    landed = (np.abs(response[:, 0] - height) <= 1e-12 * abs(height)) & (np.abs(response[:, 1]) <= 1e-12)
    assert landed[-1]
    landing_step = len(landed) - int(np.argmin(landed[::-1]))  # first sample from which it stays landed
    assert abs(landing_step * H - np.sqrt(4 * abs(height) / r0)) <= 3 * H
    overshoot = np.max(np.sign(height) * (response[:, 0] - height))
    assert overshoot <= r0 * H**2 / 4
    assert np.all(np.abs(np.diff(response[:, 1])) <= r0 * H * (1 + 1e-12))  # |v̇2| ≤ r0


def test_td_update_order_matters():
    """Han's order (both updates from the old values) settles exactly; updating v1 with the *new* v2 never lands."""
    params = _params()
    v1 = v2 = 0.0
    for _ in range(300):
        v2 = v2 + H * float(adrc.fhan(v1 - 1.0, v2, params.td_speed, params.td_filter))
        v1 = v1 + H * v2
        late = abs(v1 - 1.0)
    assert late > 1e-4
    assert abs(_td_response(params, 1.0, 300)[-1, 0] - 1.0) <= 1e-12


# ---------------------------------------------------------------------------------------------------------------------
# ESO against python-control, eigenvalues, limit cycle, disturbance recovery


def _run_eso(params, measurements, controls, initial):
    def body(z, inputs):
        return adrc.eso_step(params, z, *inputs), z

    return np.asarray(jax.lax.scan(body, jnp.asarray(initial), (jnp.asarray(measurements), jnp.asarray(controls)))[1])


def _continuous_leso(params):
    """The ESO's continuous linear observer ż = A_c z + b0 B_c u + L (y − z1), L from the fal slopes δ^(α−1),
    built here from the paper's eq. (16) and Han's b0 u (independent of ``adrc.eso_linearisation``)."""
    p = {k: float(v) for k, v in params._asdict().items()}
    k2 = p["eso_delta"] ** (p["eso_alpha2"] - 1)
    k3 = p["eso_delta"] ** (p["eso_alpha3"] - 1)
    if int(p["order"]) == 2:
        shift = np.diag([1.0, 1.0], 1)
        gains = np.array([p["beta1"], p["beta2"] * k2, p["beta3"] * k3])
        input_column = np.array([0.0, p["b0"], 0.0])
    else:
        shift = np.diag([1.0], 1)
        gains = np.array([p["beta1"], p["beta2"] * k2])
        input_column = np.array([p["b0"], 0.0])
    n = len(gains)
    a = shift - np.outer(gains, np.eye(n)[0])
    b = np.column_stack([gains, input_column])
    return ct.ss(a, b, np.eye(n), np.zeros((n, 2)))


@pytest.mark.parametrize(
    "gains, amplitude",
    [("bandwidth", 5.0), ("han", 2e-4)],  # linear ESO: any amplitude; Han's nonlinear ESO: inside its linear zone
)
def test_eso_in_its_linear_zone_matches_python_control(gains, amplitude):
    """Forward Euler of the continuous linear observer (python-control ``sample_system(..., 'euler')``) driven by the
    same (y, u) sequence gives the same states as the library's ESO to 1e-12 (relative to the signal)."""
    params = _params(eso_gains_kind=gains, b0=2.5)
    rng = np.random.default_rng(3)
    steps = 400
    measurements = amplitude * np.cumsum(rng.normal(size=steps)) / 10
    controls = amplitude * rng.normal(size=steps)
    initial = np.array([0.3, -0.2, 0.1]) * amplitude
    states = _run_eso(params, measurements, controls, initial)
    errors = states[:, 0] - measurements
    assert np.max(np.abs(errors)) <= float(params.eso_delta) or gains == "bandwidth"
    discrete = ct.sample_system(_continuous_leso(params), H, method="euler")
    reference = ct.forced_response(discrete, U=np.vstack([measurements, controls]), X0=initial).outputs.T
    np.testing.assert_allclose(states, reference, rtol=0, atol=1e-12 * np.max(np.abs(reference)))
    a_matrix, _ = adrc.eso_linearisation(params)
    np.testing.assert_allclose(a_matrix, discrete.A, rtol=1e-13, atol=1e-13)


def test_order_one_eso_matches_python_control():
    params = _params(eso_gains_kind="bandwidth", eso_bandwidth=40.0, order=1, b0=1.7)
    rng = np.random.default_rng(4)
    measurements, controls = np.cumsum(rng.normal(size=300)) / 10, rng.normal(size=300)
    states = _run_eso(params, measurements, controls, np.zeros(3))
    assert np.all(states[:, 2] == 0.0)
    discrete = ct.sample_system(_continuous_leso(params), H, method="euler")
    reference = ct.forced_response(discrete, U=np.vstack([measurements, controls])).outputs.T
    np.testing.assert_allclose(states[:, :2], reference, rtol=0, atol=1e-12 * np.max(np.abs(reference)))


def test_eso_error_eigenvalues_paper_gains_are_unstable_at_h_001():
    """The paper's β = (1/h, 1/(3h²), 1/(32h³)) with fal(e, ½, h), fal(e, ¼, h): spectral radius 1.8531 (unstable);
    1.5592 with δ_o = 2h; the same β in a linear ESO 0.8462; Han's set 0.8150; Gao's bandwidth set a triple pole at
    1 − ω0 h. Poles cross-checked against python-control's discrete system."""
    paper = _params()
    eigenvalues = adrc.eso_error_eigenvalues(paper)
    discrete = ct.sample_system(_continuous_leso(paper), H, method="euler")
    np.testing.assert_allclose(np.sort_complex(eigenvalues), np.sort_complex(discrete.poles()), rtol=1e-10)
    assert np.max(np.abs(eigenvalues)) == pytest.approx(1.8530678, abs=1e-6)
    assert np.max(np.abs(adrc.eso_error_eigenvalues(paper._replace(eso_delta=jnp.asarray(2 * H))))) == pytest.approx(
        1.5591981, abs=1e-6
    )
    linear = paper._replace(eso_alpha2=jnp.asarray(1.0), eso_alpha3=jnp.asarray(1.0))
    assert np.max(np.abs(adrc.eso_error_eigenvalues(linear))) == pytest.approx(0.8462029, abs=1e-6)
    assert np.max(np.abs(adrc.eso_error_eigenvalues(_params(eso_gains_kind="han")))) == pytest.approx(0.8150259, abs=1e-6)
    for omega in (10.0, 1 / (3 * H), 150.0):
        a_matrix, _ = adrc.eso_linearisation(_params(eso_gains_kind="bandwidth", eso_bandwidth=omega))
        np.testing.assert_allclose(np.poly(a_matrix), np.poly([1 - omega * H] * 3), rtol=0, atol=1e-12)
    assert np.max(np.abs(adrc.eso_error_eigenvalues(_params(eso_gains_kind="bandwidth", eso_bandwidth=210.0)))) > 1


def test_paper_eso_falls_into_a_limit_cycle_han_eso_converges():
    """Nonlinear ESO, y ≡ 0, u ≡ 0, start 1e-6 off: with the paper's gains the error grows out of the linear zone
    and settles in a bounded oscillation of |z1| ≈ 0.15, |z3| ≈ 270 (units of y); Han's set decays to zero."""
    steps = 3000
    zeros = np.zeros(steps)
    paper = _run_eso(_params(), zeros, zeros, np.array([1e-6, 0.0, 0.0]))
    late = np.abs(paper[-500:])
    assert float(_params().eso_delta) < late[:, 0].max() < 0.3
    assert 100.0 < late[:, 2].max() < 500.0
    han = _run_eso(_params(eso_gains_kind="han"), zeros, zeros, np.array([1e-6, 0.0, 0.0]))
    assert np.max(np.abs(han[-500:])) < 1e-15


def _double_integrator_zoh(b, steps, control, disturbance):
    x = np.zeros(2)
    outputs = []
    for k in range(steps):
        outputs.append(x[0])
        acceleration = b * control[k] + disturbance
        x = np.array([x[0] + H * x[1] + 0.5 * H**2 * acceleration, x[1] + H * acceleration])
    return np.array(outputs)


@pytest.mark.parametrize("gains", ["han", "bandwidth"])
def test_eso_recovers_a_constant_disturbance_on_a_double_integrator(gains):
    """ÿ = d + b0 u sampled exactly (ZOH) with constant u: z3 → d, and z2 → (y_{k+1} − y_k)/h = ẏ(t_k + h/2), the
    forward-Euler model's velocity (at the fixed point e = 0, so z1 = y exactly)."""
    params = _params(eso_gains_kind=gains, b0=2.0)
    steps, disturbance = 600, -3.7
    control = np.full(steps, 0.4)
    outputs = _double_integrator_zoh(2.0, steps, control, disturbance)
    states = _run_eso(params, outputs, control, np.zeros(3))
    assert abs(states[-1, 2] - disturbance) < 1e-6
    midpoint_velocity = (2.0 * 0.4 + disturbance) * H * (np.arange(steps) + 0.5)
    assert abs(states[-1, 1] - midpoint_velocity[-1]) < 1e-6
    assert abs(states[-1, 0] - outputs[-1]) < 1e-9


def test_order_one_eso_recovers_a_constant_disturbance_on_an_integrator():
    params = _params(eso_gains_kind="bandwidth", eso_bandwidth=30.0, order=1, b0=1.5)
    steps, disturbance = 600, 2.2
    control = 0.3 * np.sin(np.arange(steps) * H)
    outputs = np.concatenate([[0.0], np.cumsum(H * (1.5 * control + disturbance))[:-1]])
    states = _run_eso(params, outputs, control, np.zeros(3))
    assert abs(states[-1, 1] - disturbance) < 1e-9


# ---------------------------------------------------------------------------------------------------------------------
# Closed loops


def _first_order_plant(a, b):
    decay = np.exp(-a * H)
    return np.array([[decay]]), np.array([[(1 - decay) / a * b, (1 - decay) / a]])


def _second_order_plant(a, b):
    """ÿ = −a ẏ + b u + d, ZOH-exact (u, d held over the sample) via the augmented matrix exponential."""
    augmented = np.zeros((4, 4))
    augmented[:2, :2] = [[0.0, 1.0], [0.0, -a]]
    augmented[:2, 2:] = [[0.0, 0.0], [b, 1.0]]
    transition = scipy.linalg.expm(augmented * H)
    return transition[:2, :2], transition[:2, 2:]


def _closed_loop(params, plant, reference, disturbance):
    """(outputs y_k, controls u_k) of the ADRC on a discrete plant x⁺ = A x + B (u, d), y = x[0]."""
    transition, inputs = (jnp.asarray(m) for m in plant)

    def body(carry, sample):
        state, x = carry
        r, d = sample
        state, u = adrc.step(params, state, r, x[0])
        x = transition @ x + inputs @ jnp.stack([u, d])
        return (state, x), (x[0], u)

    x0 = jnp.zeros(transition.shape[0])
    _, (outputs, controls) = jax.lax.scan(body, (adrc.init(params, x0[0]), x0), (reference, disturbance))
    return outputs, controls


_closed_loop_jit = jax.jit(_closed_loop)

# Order-1 loop of the first-order-plant tests: linear ESO at ω0 = 40 rad/s (ω0 h = 0.4), b0 = 4 against the plant's 3;
# in the fal linear zones kp, ki act as 2.66 kp and 2.66 ki/h, a double pole near −10 rad/s behind ideal compensation.
_FIRST_ORDER_LOOP = dict(eso_gains_kind="bandwidth", eso_bandwidth=40.0, b0=4.0, kp=7.5, ki=0.375)


def _step_inputs(steps, disturbance_time=4.0, disturbance=1.5):
    time = np.arange(steps) * H
    return jnp.ones(steps), jnp.asarray(np.where(time >= disturbance_time, disturbance, 0.0))


@pytest.mark.parametrize("form", ["pid", "fal_pd"])
def test_first_order_plant_tracks_a_step_with_zero_steady_state_error(form):
    """y' = −2y + 3u + d (exact ZOH), b0 = 4 ≠ 3, d steps to 1.5 at t = 4 s; order-1 ADRC with a linear ESO at
    ω0 = 40 rad/s: the output settles on the reference (to 1e-6) before and after the disturbance step."""
    params = _params(order=1, nlsef_form=form, **_FIRST_ORDER_LOOP)
    reference, disturbance = _step_inputs(1000)
    outputs, _ = _closed_loop_jit(params, _first_order_plant(2.0, 3.0), reference, disturbance)
    outputs = np.asarray(outputs)
    assert np.max(np.abs(outputs[350:400] - 1.0)) < 1e-6  # before the disturbance
    assert np.max(np.abs(outputs[950:] - 1.0)) < 1e-6  # after it
    assert np.max(outputs) < 1.3


@pytest.mark.parametrize("gains", ["han", "bandwidth"])
def test_second_order_plant_tracks_a_step_with_zero_steady_state_error(gains):
    """ÿ = −ẏ + 2u + d (exact ZOH), b0 = 3, paper's structure (order 2, third-order ESO), fal-PD with the paper's
    exponents: zero steady-state error (1e-6) before and after a disturbance step, with the nonlinear (Han) or the
    linear ESO. (The 30–40 % overshoot comes from the ESO lagging the (b − b0) u part of f during the TD's ±r0 ramp.)"""
    params = _params(eso_gains_kind=gains, nlsef_form="fal_pd", b0=3.0, kp=100.0, kd=20.0)
    reference, disturbance = _step_inputs(1000)
    outputs, _ = _closed_loop_jit(params, _second_order_plant(1.0, 2.0), reference, disturbance)
    outputs = np.asarray(outputs)
    assert np.max(np.abs(outputs[350:400] - 1.0)) < 1e-6
    assert np.max(np.abs(outputs[950:] - 1.0)) < 1e-6
    assert np.max(outputs) < 1.5


def test_as_printed_nlsef_double_integrates_the_i_term():
    """Eq. (18) literally, with constant e1, e2: u0_k = k (kp f1 + kD f2) + kI f1 k(k+1)/2 — quadratic in k (second
    difference kI f1), so kp acts as an integral gain and kI as a double-integral gain. The positional ``pid`` form
    gives kp f1 + kI k f1 + kD f2, linear in k."""
    e1, e2, steps = 0.3, -0.05, 50
    outputs = {}
    for form in ("as_printed", "pid"):
        params = _params(loop="lateral_force", nlsef_form=form)
        error_sum, output, history = 0.0, 0.0, []
        for _ in range(steps):
            error_sum, output = adrc.nlsef_step(params, error_sum, output, e1, e2)
            history.append(float(output))
        outputs[form] = np.array(history)
    f1 = float(adrc.fal(e1, 0.75, 2 * H))
    f2 = float(adrc.fal(e2, 0.67, 2 * H))
    k = np.arange(1, steps + 1)
    np.testing.assert_allclose(outputs["as_printed"], k * (0.17 * f1 + 0.20 * f2) + 0.67 * f1 * k * (k + 1) / 2, rtol=1e-12)
    np.testing.assert_allclose(np.diff(outputs["as_printed"], 2), 0.67 * f1, rtol=1e-10)
    np.testing.assert_allclose(outputs["pid"], 0.17 * f1 + 0.67 * k * f1 + 0.20 * f2, rtol=1e-12)


def test_as_printed_nlsef_destabilises_the_loop_that_pid_stabilises():
    """Same plant, ESO and gains as the zero-steady-state test: behind the ESO compensation the plant is ẏ ≈ u0, and
    the literal eq. (18) gives the characteristic polynomial h s³ + kp s + kI/h (no s² term): the loop oscillates
    with growing amplitude until it sits on the control limit, while the ``pid`` form settles. (With a slower ESO,
    ω0 = 20 rad/s, the ESO's lag happens to stabilise the literal form for these gains: the instability is that of
    near-ideal compensation.)"""
    reference, disturbance = _step_inputs(1000)
    plant = _first_order_plant(2.0, 3.0)
    printed, printed_controls = _closed_loop_jit(
        _params(order=1, nlsef_form="as_printed", control_limit=50.0, **_FIRST_ORDER_LOOP), plant, reference, disturbance
    )
    settled, _ = _closed_loop_jit(
        _params(order=1, nlsef_form="pid", control_limit=50.0, **_FIRST_ORDER_LOOP), plant, reference, disturbance
    )
    assert np.max(np.abs(np.asarray(settled)[950:] - 1.0)) < 1e-6
    assert np.max(np.abs(np.asarray(printed)[950:] - 1.0)) > 1.0
    assert np.max(np.abs(np.asarray(printed_controls))) == pytest.approx(50.0)


def test_saturation_and_conditional_integration():
    """With a control limit below what the disturbance needs, u sits at the limit and the I sum stops growing;
    when the disturbance goes away the loop recovers to the reference without a wind-up excursion."""
    params = _params(order=1, nlsef_form="pid", control_limit=1.0, **_FIRST_ORDER_LOOP)
    steps = 900
    time = np.arange(steps) * H
    disturbance = jnp.asarray(np.where((time >= 2.0) & (time < 5.0), -6.0, 0.0))
    outputs, controls = _closed_loop_jit(params, _first_order_plant(2.0, 3.0), jnp.ones(steps), disturbance)
    outputs, controls = np.asarray(outputs), np.asarray(controls)
    assert np.all(np.abs(controls) <= 1.0 + 1e-15)
    assert np.all(controls[300:500] == 1.0)  # saturated while the disturbance lasts
    assert np.max(np.abs(outputs[800:] - 1.0)) < 1e-6
    assert np.max(outputs[500:]) < 1.3


# ---------------------------------------------------------------------------------------------------------------------
# Transformations, dtypes, gradients, input checks


def test_vmap_over_a_batch_of_params_matches_single_runs_and_jit_does_not_retrace():
    forms = ["pid", "fal_pd", "pid", "fal_pd"]
    kps = [4.0, 8.0, 12.0, 6.0]
    loop = {**_FIRST_ORDER_LOOP}
    del loop["kp"]
    singles = [_params(order=1, nlsef_form=f, kp=kp, **loop) for f, kp in zip(forms, kps)]
    batch = jax.tree.map(lambda *leaves: jnp.stack(leaves), *singles)
    reference, disturbance = _step_inputs(400)
    plant = _first_order_plant(2.0, 3.0)
    batched = jax.jit(jax.vmap(_closed_loop, (0, None, None, None)))(batch, plant, reference, disturbance)[0]
    for index, single in enumerate(singles):
        np.testing.assert_allclose(np.asarray(batched[index]), np.asarray(_closed_loop_jit(single, plant, reference,
                                                                                            disturbance)[0]),
                                   rtol=0, atol=1e-12)
    adrc.validate_params(batch)  # range checks work on batched leaves

    traces = []

    @jax.jit
    def one_step(params, state, r, y):
        traces.append(1)
        return adrc.step(params, state, r, y)

    state = adrc.init(singles[0], 0.0)
    for k in range(3):
        new_state, control = one_step(singles[k % 2], state, 1.0, 0.1 * k)
        assert jax.tree.structure(new_state) == jax.tree.structure(state)
        assert all(a.dtype == b.dtype and a.shape == b.shape for a, b in zip(new_state, state))
        state = new_state
    assert len(traces) == 1


def test_float32_step_is_float32_and_finite():
    params = adrc.default_params("lateral_force", eso_gains_kind="han", nlsef_form="pid")
    state = adrc.init(params, jnp.float32(0.0))
    for k in range(50):
        state, control = jax.jit(adrc.step)(params, state, jnp.float32(1.0), jnp.float32(0.01 * k))
    assert control.dtype == jnp.float32 and all(leaf.dtype == jnp.float32 for leaf in state)
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in state)


def test_gradient_of_a_tracking_cost_matches_central_differences():
    reference, disturbance = _step_inputs(300, disturbance_time=1.5)
    plant = _first_order_plant(2.0, 3.0)
    base = _params(order=1, nlsef_form="pid", **_FIRST_ORDER_LOOP)

    def cost(gains):
        params = base._replace(kp=gains[0], b0=gains[1])
        outputs, _ = _closed_loop(params, plant, reference, disturbance)
        return jnp.sum((outputs - reference) ** 2) * H

    gains = jnp.asarray([7.5, 4.0])
    gradient = np.asarray(jax.jit(jax.grad(cost))(gains))
    step = 1e-6
    central = [(cost(gains + step * e) - cost(gains - step * e)) / (2 * step) for e in np.eye(2)]
    assert np.all(np.isfinite(gradient))
    np.testing.assert_allclose(gradient, np.asarray(central), rtol=1e-5)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(kp=-1.0), r"adrc\.kp: -1 is outside the allowed range \[0, "),
        (dict(beta2=-5.0), r"adrc\.beta2: -5 is outside"),
        (dict(period=0.0), r"adrc\.period: 0 is outside the allowed range \[1e-09, 10\]"),
        (dict(td_filter=-0.01), r"adrc\.td_filter"),
        (dict(b0=0.0), r"adrc\.b0"),
        (dict(eso_delta=float("nan")), r"adrc\.eso_delta: must be finite"),
        (dict(control_limit=0.0), r"adrc\.control_limit: must be > 0"),
    ],
)
def test_bad_values_raise_parameter_error_naming_the_field(overrides, message):
    with pytest.raises(ParameterError, match=message):
        _params(**overrides)


def test_bad_configuration_raises_parameter_error():
    with pytest.raises(ParameterError, match="loop"):
        adrc.default_params("rolling_resistance")
    with pytest.raises(ParameterError, match="nlsef_form"):
        adrc.default_params(nlsef_form="incremental")
    with pytest.raises(ParameterError, match="eso_gains"):
        adrc.default_params(order=1)  # the paper's ESO gains exist for order 2 only
    with pytest.raises(ParameterError, match="unknown adrc parameter"):
        adrc.default_params(gain=1.0)
    params = _params()
    with pytest.raises(ParameterError, match=r"adrc\.nlsef_form"):
        adrc.validate_params(params._replace(nlsef_form=jnp.asarray(3)))
    with pytest.raises(ParameterError, match=r"adrc\.order"):
        adrc.validate_params(params._replace(order=jnp.asarray(3)))
