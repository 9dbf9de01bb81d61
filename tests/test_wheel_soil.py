"""Rigid wheel on soil (jaxtrack.terramechanics, REFERENCE §2) and the ``jaxtrack wheel`` testbed.

Ground truth: an independent plain-Python transcription of the Wong–Reece stresses integrated by
``scipy.integrate.quad`` (adaptive, tolerance 1e-12); central finite differences for the implicit gradients;
``scipy.optimize.least_squares`` for the eq. (9) fit.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import least_squares

from jaxtrack import cli
from jaxtrack import terramechanics as tm
from jaxtrack.errors import ParameterError

RADIUS, WIDTH, LOAD = 0.14, 0.11, 80.0  # paper 2's radius; width and load of Ding et al.'s test matrix
WHEEL = tm.WheelParams(jnp.float64(RADIUS), jnp.float64(WIDTH))


def reference_forces(p: tm.SoilParams, radius, width, theta1, slip, slip_angle=0.0):
    """(F_z, F_DP, T, F_y) of the REFERENCE §2 formulas, written out independently and integrated by quad."""
    n = p.n + p.n1 * abs(slip)
    stiffness = (p.k_c / width + p.k_phi) * radius**n
    theta_m = (p.c1 + p.c2 * slip) * theta1
    theta2 = -math.acos(1.0 - p.rear_ratio * (1.0 - math.cos(theta1)))
    speed_ratio = 1.0 - slip if slip >= 0 else 1.0 / (1.0 + slip)

    def sigma(t):
        equivalent = t if t >= theta_m else theta1 - (t - theta2) * (theta1 - theta_m) / (theta_m - theta2)
        return stiffness * max(math.cos(equivalent) - math.cos(theta1), 0.0) ** n

    def tau(t, lateral=False):
        if lateral:
            j = radius * (theta1 - t) * math.tan(slip_angle) * speed_ratio
            modulus = p.K_y if p.K_y > 0 else p.K
        else:
            j = radius * ((theta1 - t) - speed_ratio * (math.sin(theta1) - math.sin(t)))
            modulus = p.K
        return (p.c + sigma(t) * math.tan(p.phi)) * math.copysign(1.0 - math.exp(-abs(j) / modulus), j)

    def integral(f):
        return sum(
            quad(f, a, b, epsabs=0.0, epsrel=1e-12, limit=200)[0] for a, b in ((theta2, theta_m), (theta_m, theta1))
        )

    area = radius * width
    return np.array(
        [
            area * integral(lambda t: sigma(t) * math.cos(t) + tau(t) * math.sin(t)),
            area * integral(lambda t: tau(t) * math.cos(t) - sigma(t) * math.sin(t)),
            area * radius * integral(tau),
            -area * integral(lambda t: tau(t, lateral=True)),
        ]
    )


def stack(soils):
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *soils)


FORCES = jax.jit(tm.wheel_forces)


@pytest.mark.parametrize("name", ["dry_sand", "heavy_clay", "lete_sand", "ishigami_regolith"])
@pytest.mark.parametrize("slip, rear_ratio, slip_angle", [(0.0, 0.0, 0.0), (0.3, 0.9, 0.2), (-0.3, 0.5, -0.1)])
def test_quadrature_matches_adaptive_quad(name, slip, rear_ratio, slip_angle):
    soil = tm.SOILS[name]._replace(rear_ratio=rear_ratio)
    theta1 = 0.35
    got = np.asarray(
        tm.contact_forces(tm.soil(name, jnp.float64)._replace(rear_ratio=rear_ratio), WHEEL, theta1, slip, slip_angle)
    )
    want = reference_forces(soil, RADIUS, WIDTH, theta1, slip, slip_angle)
    # 1e-8 relative to each integral (the graded 24-node rule reaches ~2e-10 even at n = 0.13, heavy clay).
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-12 * abs(want[0]))


@pytest.mark.parametrize("name", ["dry_sand", "hit_lss1", "lunar_nominal", "heavy_clay"])
def test_vertical_balance_and_sinkage_at_the_solved_entry_angle(name):
    soil = tm.soil(name, jnp.float64)
    slips = jnp.array([-0.5, -0.1, 0.0, 0.2, 0.6, 0.9])
    out = jax.vmap(lambda s: FORCES(soil, WHEEL, LOAD, s))(slips)
    assert np.all(np.abs(np.asarray(out.vertical_residual)) < 1e-9 * LOAD)
    theta1 = np.asarray(out.entry_angle)
    assert np.all((theta1 > 0) & (theta1 < tm.MAX_ENTRY_ANGLE))
    np.testing.assert_allclose(np.asarray(out.sinkage), RADIUS * (1.0 - np.cos(theta1)), rtol=1e-12)
    # The independent quad integrals carry the load at the solved angle, too.
    for s, angle in zip(np.asarray(slips)[[0, 3]], theta1[[0, 3]]):
        vertical = reference_forces(tm.SOILS[name], RADIUS, WIDTH, float(angle), float(s))[0]
        assert abs(vertical - LOAD) < 1e-8 * LOAD


@pytest.mark.parametrize("name", ["dry_sand", "hit_lss1", "lete_sand"])
def test_drawbar_pull_rises_with_slip_and_is_negative_when_skidding(name):
    soil = tm.soil(name, jnp.float64)
    slips = jnp.linspace(-0.6, 0.6, 25)
    out = jax.vmap(lambda s: FORCES(soil, WHEEL, LOAD, s))(slips)
    pull, torque = np.asarray(out.drawbar_pull), np.asarray(out.torque)
    assert np.all(np.diff(pull) > 0)
    assert pull[0] < -0.2 * LOAD  # strongly skidding: braking force
    assert pull[-1] > 0
    assert torque[0] < 0 < torque[-1]
    assert np.all(np.diff(np.asarray(out.sinkage))[12:] > 0)  # slip sinkage when driving


def test_lateral_force_is_odd_in_slip_angle_and_resists_sliding():
    soil = tm.soil("ishigami_regolith", jnp.float64)
    angles = jnp.array([-0.3, -0.1, 0.0, 0.1, 0.3])
    lateral = np.asarray(jax.vmap(lambda b: FORCES(soil, WHEEL, LOAD, 0.2, b).lateral_force)(angles))
    np.testing.assert_allclose(lateral, -lateral[::-1], atol=1e-12 * LOAD)
    assert lateral[2] == 0.0
    assert lateral[3] < 0 and lateral[4] < lateral[3]  # opposes the sliding, grows with β


def _outputs(load, slip, k_phi, soil):
    out = tm.wheel_forces(soil._replace(k_phi=k_phi), WHEEL, load, slip, 0.15)
    return jnp.stack([out.drawbar_pull, out.torque, out.sinkage, out.lateral_force])


OUTPUTS = jax.jit(_outputs)
OUTPUTS_JACFWD = jax.jit(jax.jacfwd(_outputs, argnums=(0, 1, 2)))
OUTPUTS_JACREV = jax.jit(jax.jacrev(_outputs, argnums=(0, 1, 2)))


@pytest.mark.parametrize(
    "name, overrides, slip",
    [("hit_lss1", {}, 0.2), ("lete_sand", {"n1": 0.3, "rear_ratio": 0.9}, 0.35), ("dry_sand", {}, -0.25)],
)
def test_implicit_gradients_match_central_differences(name, overrides, slip):
    soil = tm.soil(name, jnp.float64)._replace(**{k: jnp.float64(v) for k, v in overrides.items()})
    point = (jnp.float64(LOAD), jnp.float64(slip), soil.k_phi)
    forward = OUTPUTS_JACFWD(*point, soil)
    reverse = OUTPUTS_JACREV(*point, soil)
    values = OUTPUTS
    for index, step in enumerate((1e-4 * LOAD, 1e-5, 1e-5 * float(soil.k_phi))):
        plus, minus = list(point), list(point)
        plus[index] = point[index] + step
        minus[index] = point[index] - step
        central = (np.asarray(values(*plus, soil)) - np.asarray(values(*minus, soil))) / (2 * step)
        np.testing.assert_allclose(np.asarray(forward[index]), central, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(reverse[index]), np.asarray(forward[index]), rtol=1e-12)


def test_entry_angle_derivative_is_the_implicit_function_theorem():
    soil = tm.soil("hit_lss1", jnp.float64)
    theta1, d_theta_d_load = jax.jit(jax.value_and_grad(tm.entry_angle, argnums=2))(soil, WHEEL, LOAD, 0.2)
    d_force_d_theta = jax.jit(jax.grad(lambda t: tm.contact_forces(soil, WHEEL, t, 0.2).vertical_force))(theta1)
    np.testing.assert_allclose(float(d_theta_d_load), 1.0 / float(d_force_d_theta), rtol=1e-12)


def test_float32_runs_finite_and_close_to_float64():
    soil32, soil64 = tm.soil("lunar_nominal"), tm.soil("lunar_nominal", jnp.float64)
    wheel32 = tm.WheelParams(jnp.float32(RADIUS), jnp.float32(WIDTH))
    slips = np.linspace(-0.4, 0.8, 7)
    out32 = jax.vmap(lambda s: FORCES(soil32, wheel32, jnp.float32(LOAD), s))(jnp.asarray(slips, jnp.float32))
    out64 = jax.vmap(lambda s: FORCES(soil64, WHEEL, LOAD, s))(jnp.asarray(slips))
    for field in ("drawbar_pull", "torque", "sinkage", "entry_angle"):
        value32 = getattr(out32, field)
        assert value32.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(value32)))
        scale = np.max(np.abs(np.asarray(getattr(out64, field))))
        np.testing.assert_allclose(
            np.asarray(value32, np.float64), np.asarray(getattr(out64, field)), atol=1e-4 * scale
        )
    grad32 = jax.jit(jax.grad(lambda w: tm.wheel_forces(soil32, wheel32, w, jnp.float32(0.2)).drawbar_pull))(
        jnp.float32(LOAD)
    )
    assert grad32.dtype == jnp.float32 and np.isfinite(float(grad32))


def test_float32_entry_angle_is_the_float64_root_to_rounding():
    """Each element stops after a Newton step of at most ENTRY_TOLERANCE_ULPS ulps (or at the iteration's fixed
    point): in float32 the entry angle is still the float64 root to a few ulps for every soil preset over loads
    20–160 N and slips −0.6…0.9 (measured: at most 1.7 ulps here, heavy clay; 2.8 over 2048 points per preset with
    b = 0.165 m, as for the old stop at the fixed point alone), and an element's result is the same bitwise
    whatever else is in the batch."""
    rng = np.random.default_rng(7)
    names, per_soil = sorted(tm.SOILS), 256
    index = np.repeat(np.arange(len(names)), per_soil)
    load, slip = rng.uniform(20.0, 160.0, index.size), rng.uniform(-0.6, 0.9, index.size)
    roots = {}
    for dtype in (jnp.float32, jnp.float64):
        soils = jax.tree_util.tree_map(lambda leaf: leaf[index], stack([tm.soil(name, dtype) for name in names]))
        wheel = tm.WheelParams(jnp.asarray(RADIUS, dtype), jnp.asarray(WIDTH, dtype))
        solve = jax.jit(jax.vmap(lambda soil, w, s, wheel=wheel: tm.entry_angle(soil, wheel, w, s)))
        roots[dtype] = solve(soils, jnp.asarray(load, dtype), jnp.asarray(slip, dtype))
        if dtype == jnp.float32:
            # Every other element replaced by another operating point: the rest are unchanged, bitwise.
            odd = np.arange(index.size) % 2 == 1
            other = solve(soils, jnp.asarray(np.where(odd, 0.5 * load, load), dtype),
                          jnp.asarray(np.where(odd, -slip, slip), dtype))
            np.testing.assert_array_equal(np.asarray(other[::2]), np.asarray(roots[dtype][::2]))
    exact = np.asarray(roots[jnp.float64])
    carried = exact < 0.999 * tm.MAX_ENTRY_ANGLE  # loads the soil cannot carry return π/2 (validated elsewhere)
    # Snow carries a third of these loads on this wheel, the other presets all of them.
    assert all(carried[index == k].sum() >= per_soil // 4 for k in range(len(names)))
    error = np.abs(np.asarray(roots[jnp.float32], np.float64) - exact)[carried]
    assert np.all(error <= 4.0 * np.finfo(np.float32).eps * exact[carried])


def test_entry_angle_guess_moves_only_the_start():
    """A warm start (``guess``) reaches the same root and derivative as Bekker's start; a non-finite guess is
    Bekker's start, bitwise."""
    soil = tm.soil("hit_lss1", jnp.float64)
    value_and_grad = jax.jit(jax.value_and_grad(tm.entry_angle, argnums=2))
    cold, cold_grad = value_and_grad(soil, WHEEL, LOAD, 0.2)
    for offset in (1e-4, -3e-2, 0.4):
        warm, warm_grad = value_and_grad(soil, WHEEL, LOAD, 0.2, cold * (1 + offset))
        np.testing.assert_allclose(float(warm), float(cold), rtol=1e-14)
        np.testing.assert_allclose(float(warm_grad), float(cold_grad), rtol=1e-12)
    assert float(tm.entry_angle(soil, WHEEL, LOAD, 0.2, jnp.nan)) == float(cold)


def test_vmap_over_a_batch_of_soils_matches_one_at_a_time():
    names = ["dry_sand", "hit_lss1", "lete_sand", "heavy_clay"]
    soils = [tm.soil(name, jnp.float64) for name in names]
    batched = jax.jit(jax.vmap(lambda s: tm.wheel_forces(s, WHEEL, LOAD, 0.25)))(stack(soils))
    for index, soil in enumerate(soils):
        single = FORCES(soil, WHEEL, LOAD, 0.25)
        for field in ("drawbar_pull", "torque", "sinkage", "entry_angle"):
            np.testing.assert_allclose(float(getattr(batched, field)[index]), float(getattr(single, field)), rtol=1e-12)


def test_an_array_of_wheels_is_each_wheel_on_its_own():
    """wheel_forces on (3, 2) arrays of loads, slips, slip angles and entry-angle starts (how the rover calls it: three
    wheels in two contact geometries) gives each element's scalar result to rounding (float64, 1e-13 relative), and
    each element's derivatives depend on its own inputs only: the Jacobian with respect to the slips is diagonal,
    its off-diagonal entries exactly 0, its diagonal the scalar derivatives (1e-12 relative)."""
    soil = tm.soil("hit_lss1", jnp.float64)
    loads = jnp.array([[60.0], [80.0], [45.0]])  # broadcast along the geometries, as the rover's are
    slips = jnp.array([[0.2, -0.2], [0.05, -0.05], [0.6, -0.45]])
    slip_angles = jnp.array([[0.1], [-0.05], [0.3]])
    guesses = jnp.array([[0.3, jnp.nan], [0.0, 0.25], [0.5, 0.4]])  # warm, cold (NaN, 0) and mixed starts
    fields = ("drawbar_pull", "torque", "sinkage", "entry_angle", "lateral_force", "vertical_residual")

    @jax.jit
    def arrays(slips):
        forces = tm.wheel_forces(soil, WHEEL, loads, slips, slip_angles, guesses)
        return jnp.stack([getattr(forces, field) for field in fields[:5]])

    single = jax.jit(lambda w, s, b, g: tm.wheel_forces(soil, WHEEL, w, s, b, g))
    single_slope = jax.jit(jax.jacfwd(lambda w, s, b, g: jnp.stack(
        [getattr(tm.wheel_forces(soil, WHEEL, w, s, b, g), field) for field in fields[:5]]), argnums=1))
    together = tm.wheel_forces(soil, WHEEL, loads, slips, slip_angles, guesses)
    jacobian = np.asarray(jax.jit(jax.jacfwd(arrays))(slips))  # (5, 3, 2, 3, 2)
    for i in range(3):
        for j in range(2):
            args = (loads[i, 0], slips[i, j], slip_angles[i, 0], guesses[i, j])
            one = single(*args)
            for field in fields:
                assert getattr(together, field).shape == (3, 2)
                np.testing.assert_allclose(float(getattr(together, field)[i, j]), float(getattr(one, field)),
                                           rtol=1e-13, atol=1e-13 if field == "vertical_residual" else 0.0)
            np.testing.assert_allclose(jacobian[:, i, j, i, j], np.asarray(single_slope(*args)), rtol=1e-12)
            off = jacobian[:, i, j].copy()
            off[:, i, j] = 0.0
            assert np.all(off == 0.0), (i, j)
    assert np.all(np.abs(jacobian[0, np.arange(3)[:, None], np.arange(2), np.arange(3)[:, None], np.arange(2)]) > 1.0)


def test_wheel_forces_derivatives_are_those_of_the_entry_angle_and_the_stress_integrals_composed():
    """wheel_forces assembles its JVP from the stress integrals' partials along θ₁, s and β (the implicit function
    theorem written out, terramechanics._balanced_contact); it must equal the derivative of entry_angle (its own
    implicit rule) composed with contact_forces, for every input: load, slip, slip angle and soil and wheel
    parameters, forward and reverse mode (float64, 1e-11 relative of each output's largest derivative)."""
    soil = tm.soil("lete_sand", jnp.float64)._replace(n1=jnp.float64(0.3), rear_ratio=jnp.float64(0.8))
    loads = jnp.array([[60.0], [80.0], [45.0]])
    slips = jnp.array([[0.2, -0.2], [0.05, -0.05], [0.6, -0.45]])
    angles = jnp.array([[0.1], [-0.05], [0.3]])

    def outputs(function, soil, wheel, loads, slips, angles):
        return jnp.stack(function(soil, wheel, loads, slips, angles))

    def ours(soil, wheel, loads, slips, angles):
        forces = tm.wheel_forces(soil, wheel, loads, slips, angles)
        return forces.drawbar_pull, forces.torque, forces.lateral_force, forces.entry_angle

    def composed(soil, wheel, loads, slips, angles):
        theta1 = tm.entry_angle(soil, wheel, loads, slips)
        forces = tm.contact_forces(soil, wheel, theta1, slips, angles)
        return forces.drawbar_pull, forces.torque, forces.lateral_force, theta1

    args = (soil, WHEEL, loads, slips, angles)
    for transform in (jax.jacfwd, jax.jacrev):
        got = jax.jit(transform(lambda *a: outputs(ours, *a), argnums=(0, 1, 2, 3, 4)))(*args)
        expected = jax.jit(transform(lambda *a: outputs(composed, *a), argnums=(0, 1, 2, 3, 4)))(*args)
        got, expected = jax.tree.leaves(got), jax.tree.leaves(expected)
        assert len(got) == len(expected) == len(jax.tree.leaves(args))
        for g, e in zip(got, expected):
            g, e = np.asarray(g), np.asarray(e)
            scale = np.max(np.abs(e).reshape(4, -1), axis=1).reshape((4,) + (1,) * (e.ndim - 1))
            assert np.all(np.abs(g - e) <= 1e-11 * np.maximum(scale, 1e-300)), transform.__name__
        assert any(np.max(np.abs(np.asarray(e))) > 1.0 for e in expected)


def test_jit_does_not_retrace_on_new_values():
    traces = []

    @jax.jit
    def pull(soil, load, slip):
        traces.append(None)
        return tm.wheel_forces(soil, WHEEL, load, slip).drawbar_pull

    soil = tm.soil("dry_sand", jnp.float64)
    pull(soil, jnp.float64(60.0), jnp.float64(0.1))
    pull(soil._replace(c=jnp.float64(900.0)), jnp.float64(70.0), jnp.float64(0.3))
    assert len(traces) == 1


def test_resistance_torque_fit_is_the_least_squares_optimum():
    soil = tm.soil("hit_lss1", jnp.float64)
    fit = tm.fit_resistance_torque(soil, WHEEL, LOAD)
    slips = np.asarray(tm.DEFAULT_FIT_SLIPS)
    torque = np.asarray(jax.vmap(lambda s: FORCES(soil, WHEEL, LOAD, s).torque)(jnp.asarray(slips)))
    ratio = torque / (LOAD * RADIUS)
    best = least_squares(
        lambda q: q[0] ** (slips ** q[1]) + q[2] - ratio,
        [1.5, 1.0, -0.9],
        bounds=([1e-6, 1e-3, -5.0], [50.0, 10.0, 5.0]),
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    assert math.sqrt(np.mean(best.fun**2)) == pytest.approx(float(fit.rms_error), rel=1e-6)
    np.testing.assert_allclose([float(fit.a), float(fit.b), float(fit.c)], best.x, rtol=1e-5)
    modelled = np.asarray(tm.resistance_torque(fit, LOAD, RADIUS, jnp.asarray(slips)))
    np.testing.assert_allclose(modelled / (LOAD * RADIUS) - ratio, best.fun, atol=1e-6)
    assert float(fit.rms_error) < 0.05 * np.ptp(ratio)  # the printed family fits this model to a few per cent


def test_presets_and_bad_ranges_raise_one_line_parameter_errors():
    with pytest.raises(ParameterError, match=r"terrain\.soil: unknown soil 'mud'; allowed: .*lete_sand"):
        tm.soil("mud")
    for name in tm.SOILS:
        tm.validate_soil(tm.soil(name))
    with pytest.raises(ParameterError, match=r"soil\.K: -0\.01 is outside the allowed range \[1e-05, 1\]"):
        tm.validate_soil(tm.soil("dry_sand")._replace(K=-0.01))
    with pytest.raises(ParameterError, match=r"wheel\.slip: -1 is outside the allowed range \[-0\.9, 1\]"):
        tm.validate_operating_point(tm.soil("dry_sand"), WHEEL, LOAD, -1.0)
    with pytest.raises(ParameterError, match=r"wheel\.load: .* sinks the wheel past its axle"):
        tm.validate_operating_point(tm.soil("snow"), WHEEL, 500.0, 0.2)


def _main(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_wheel_cli_json_and_plot(capsys, tmp_path):
    figure = tmp_path / "wheel.png"
    code, out, err = _main(
        capsys, "wheel", "--soil", "lete_sand", "--load", "60", "--slips=-0.2,0,0.1,0.4", "--json", "--plot", figure
    )
    assert code == 0, err
    result = json.loads(out)
    assert list(result) == ["slip", "drawbar_pull", "torque", "sinkage", "entry_angle"]
    assert all(len(values) == 4 for values in result.values())
    assert result["slip"] == [-0.2, 0.0, 0.1, 0.4]
    expected = FORCES(tm.soil("lete_sand", jnp.float64), WHEEL, 60.0, 0.4)
    assert result["drawbar_pull"][3] == pytest.approx(float(expected.drawbar_pull), rel=1e-10)
    assert result["sinkage"][3] == pytest.approx(float(expected.sinkage), rel=1e-10)
    assert figure.stat().st_size > 0


def test_wheel_cli_inline_parameters_table(capsys):
    params = ["n=1.1", "k_c=990", "k_phi=1528430", "c=1040", "phi=28", "K=0.01"]
    argv = ["wheel", "--slips", "0.2", "--no-plot"] + [item for p in params for item in ("--param", p)]
    code, out, err = _main(capsys, *argv)
    assert code == 0, err
    expected = FORCES(tm.soil("dry_sand", jnp.float64), WHEEL, LOAD, 0.2)
    row = out.strip().splitlines()[-1].split()
    assert float(row[1]) == pytest.approx(float(expected.drawbar_pull), abs=1e-3)


@pytest.mark.parametrize(
    "argv, named",
    [
        (["--soil", "mud"], "terrain.soil"),
        (["--param", "k_phi"], "--param: expected NAME=VALUE"),
        (["--param", "kphi=3"], "--param: unknown soil parameter 'kphi'"),
        (["--soil", "dry_sand", "--param", "phi=abc"], "--param phi: expected a number"),
        (["--soil", "dry_sand", "--param", "phi=95"], "--param phi: 95 is outside the allowed range [0, 70] deg"),
        (["--soil", "dry_sand", "--param", "K=-1"], "soil.K"),
        (["--param", "n=1"], "without --soil give all of"),
        (["--slips", "0,2"], "--slips: 2 is outside"),
        (["--radius", "-1"], "--radius"),
    ],
)
def test_wheel_cli_bad_input_exits_2_with_one_line(capsys, argv, named):
    code, out, err = _main(capsys, "wheel", "--no-plot", *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxtrack: error: ") and named in lines[0], err
    assert out == ""
