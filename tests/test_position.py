"""The position-control experiments of paper 1 through ``jaxtrack run``: bad input, the paper's claims (turning, VTVC,
Tables 6–7, TVNN accuracy) on the default surface and others, and the traction budget."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from jaxtrack import cli

ROOT = Path(__file__).resolve().parent.parent
TURNING = ROOT / "experiments" / "turning.toml"


def _main(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize(
    "override, named",
    [
        ("controller.position_p=[-100.0, 100.0, 9.0]", "controller.position_p"),
        ("controller.position_d=[20.0, 20.0]", "controller.position_d"),
        ("controller.force_i=-500", "controller.force_i"),
        ("controller.distribution=weights", "controller.distribution"),
        ("terrain.surface=ice", "terrain.surface"),
        ("controller.tvnn_checkpoint=/nonexistent/tvnn", "controller.tvnn_checkpoint"),
        ("controller.velocity_fusion_cutoff=300", "controller.velocity_fusion_cutoff"),  # unstable at T = 3 ms
        ("vehicle.lateral_quadrature_nodes=1", "vehicle.lateral_quadrature_nodes"),
        ("variants.itc.vehicle.lateral_quadrature_nodes=16", "vehicle.lateral_quadrature_nodes"),  # static
    ],
)
def test_bad_position_input_is_one_line_error(tmp_path, capsys, override, named):
    code, _, err = _main(capsys, "run", TURNING, "--out", tmp_path, "--set", override, "--no-figures")
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and named in err and "Traceback" not in err


def test_turning_proposed_distribution_decouples_the_crawlers(tmp_path, capsys):
    """Figs. 8–9: with the ITC distribution the heading RMS error is at most a third of matrix D's and the two
    crawler forces take opposite signs during the turn; with D they move together (positively correlated: D as
    printed also maps forward-acceleration demands to opposite-sign forces, so its forces change sign often while
    still rising and falling together)."""
    code, _, err = _main(capsys, "run", TURNING, "--out", tmp_path, "--no-figures")
    assert code == 0, err
    runs = json.loads((tmp_path / "metrics.json").read_text())["runs"]
    itc, matrix_d = runs["itc"], runs["matrix_d"]
    assert not itc["diverged"] and not matrix_d["diverged"]
    assert itc["heading_rmse"] <= matrix_d["heading_rmse"] / 3
    assert itc["force_opposite_sign_fraction"] > 0.5
    assert matrix_d["force_correlation"] > 0.5
    assert matrix_d["force_correlation"] > itc["force_correlation"] + 0.3
    assert itc["slip_ratio_mean_abs"] >= 0.05


def _run_metrics(tmp_path, capsys, config, *overrides):
    sets = [item for override in overrides for item in ("--set", override)]
    code, _, err = _main(capsys, "run", ROOT / "experiments" / config, "--out", tmp_path, "--no-figures", *sets)
    assert code == 0, err
    return json.loads((tmp_path / "metrics.json").read_text())["runs"]


@pytest.mark.parametrize("surface", ["loose_sand", "carpet", "firm_sand"])
def test_circle_meets_tables_6_and_7_with_slip(tmp_path, capsys, surface):
    """Table 6–7 circle (20 s, Table 4 gains): mean positioning error ≤ 0.028 m and mean self-position error
    ≤ 0.017 m while the crawlers slip (mean |λ| ≥ 0.05); the TVNN's own v_x has an RMS error below 10 % of the mean
    speed and beats the slip-blind encoder estimate. On the default surface (loose_sand) and two others, each with
    its ground class's shipped TVNN (``tvnn_checkpoint = "auto"``)."""
    run = _run_metrics(tmp_path, capsys, "circle.toml", f"terrain.surface={surface}")["proposed"]
    assert not run["diverged"]
    assert run["slip_ratio_mean_abs"] >= 0.05
    assert run["positioning_error"]["mean"] <= 0.028
    assert run["self_position_error"]["mean"] <= 0.017
    assert run["tvnn_velocity_rmse"] < 0.1 * run["mean_speed"]
    assert run["tvnn_velocity_rmse"] < run["naive_velocity_rmse"]


@pytest.mark.parametrize("surface, slips", [("loose_sand", True), ("carpet", False)])
def test_quadratic_meets_tables_6_and_7(tmp_path, capsys, surface, slips):
    """Table 6–7 quadratic curve: mean positioning error ≤ 0.023 m, mean self-position error ≤ 0.017 m, on the
    default loose_sand with mean slip ≥ 0.05; on carpet too, where the mostly straight curve slips only ≈ 0.03."""
    run = _run_metrics(tmp_path, capsys, "quadratic.toml", f"terrain.surface={surface}")["proposed"]
    assert not run["diverged"]
    if slips:
        assert run["slip_ratio_mean_abs"] >= 0.05
    assert run["positioning_error"]["mean"] <= 0.023
    assert run["self_position_error"]["mean"] <= 0.017
    assert run["tvnn_velocity_rmse"] < 0.1 * run["mean_speed"]


@pytest.mark.parametrize("surface", ["loose_sand", "carpet"])
def test_vtvc_lowers_the_lateral_error_of_the_linear_run(tmp_path, capsys, surface):
    """Figs. 10–11: started away from the command, VTVC lowers the maximum lateral error by at least 30 %."""
    runs = _run_metrics(tmp_path, capsys, "linear_vtvc.toml", f"terrain.surface={surface}")
    assert not runs["vtvc"]["diverged"] and not runs["no_vtvc"]["diverged"]
    assert runs["vtvc"]["lateral_error_max"] <= 0.7 * runs["no_vtvc"]["lateral_error_max"]


def test_traction_budget_scales_the_force_reference_keeping_its_direction():
    """Step 11 of the position controller: a demand above ``traction_limit`` is scaled as a whole (the ratio of the
    two crawler forces kept), no crawler reference exceeds the limit, and the WOB receives the scaled reference."""
    import jax.numpy as jnp

    from jaxtrack import sensors, trajectories
    from jaxtrack.controllers import position
    from jaxtrack.observers import tvnn

    network = tvnn.load(ROOT / "experiments" / "tvnn_firm_ground", jnp.float64)
    trajectory = trajectories.preset("circle", jnp.float64)
    controller = position.PositionController(initial_pose=(0.5, -0.4, 0.0))  # 0.5 m off the command: a big demand
    measurement = sensors.Measurement(
        encoder_angle=jnp.zeros(2), gyro=jnp.asarray(0.0), accel=jnp.zeros(2), camera_position=jnp.zeros(2),
        camera_fresh=jnp.asarray(0.0), gyro_offset=jnp.asarray(0.0),
    )

    def first_tick(limit):
        params = position.default_params(trajectory, network, jnp.float64, traction_limit=limit)
        state = controller.init(params, measurement)
        new_state, _, info = controller.step(params, state, measurement, jnp.asarray(0.0))
        return new_state, info

    free_state, free = first_tick(1e6)
    limited_state, limited = first_tick(10.0)
    free_force, limited_force = np.asarray(free.force_reference), np.asarray(limited.force_reference)
    scale = 10.0 / np.max(np.abs(free_force))
    assert scale < 0.5  # the demand really exceeds the budget
    np.testing.assert_allclose(limited_force, scale * free_force, rtol=1e-12)
    assert np.max(np.abs(limited_force)) == pytest.approx(10.0, rel=1e-12)
    np.testing.assert_allclose(
        np.asarray(limited_state.previous_accel_ref), scale * np.asarray(free_state.previous_accel_ref), rtol=1e-12
    )


def test_velocity_fusion_stability_limit_is_where_the_filter_loses_stability():
    """The config's bound on g_v (config.FUSION_STABILITY_LIMIT / T) against the spectral radius of the filter's own
    update (jaxtrack.controllers.position.fuse_velocity, its Jacobian in (v̂, b̂) in float64): below 1 just inside
    the bound, above 1 just outside; and at g_v T = 1/2 the filter returns the raw source velocity."""
    import jax
    import jax.numpy as jnp

    from jaxtrack import config
    from jaxtrack.controllers import position

    period = 0.003

    def radius(cutoff):
        def update(state):
            return jnp.stack(position.fuse_velocity(state[0], state[1], 0.3, 0.1, cutoff, period))

        jacobian = np.asarray(jax.jacfwd(update)(jnp.zeros(2, jnp.float64)))  # float64: tests/conftest.py
        return np.max(np.abs(np.linalg.eigvals(jacobian)))

    limit = config.FUSION_STABILITY_LIMIT / period
    assert radius(0.999 * limit) < 1.0 < radius(1.001 * limit)
    assert radius(20.0) < 1.0  # the default
    velocity, _ = position.fuse_velocity(1.0, 0.05, 0.3, 0.1, 0.5 / period, period)
    assert abs(float(velocity) - 0.3) < 1e-6


def test_a_controller_blow_up_with_finite_plant_states_is_flagged_diverged():
    """experiment.records_diverged flags a rollout whose commands turn non-finite even when the plant's states stay
    finite (the tracked plant's bracketed Newton solve returns finite speeds for a NaN torque), and only that one."""
    from jaxtrack import engine, experiment
    from jaxtrack.plants import tracked

    steps = 5
    plant = tracked.TrackedState(
        pose=np.zeros((2, steps, 3)), body_velocity=np.zeros((2, steps, 3)), crawler_speed=np.zeros((2, steps, 2)),
        sprocket_angle=np.zeros((2, steps, 2)),
    )
    torque = np.zeros((2, steps, 2))
    torque[1, 3, 0] = np.nan
    records = engine.Record(time=np.zeros((2, steps)), plant=plant, measurement=None, control=torque, output=None,
                            info=None)
    variant = {"controller": {"kind": "position"}}
    assert experiment.diverged(plant).tolist() == [False, False]
    assert experiment.records_diverged(records, [variant, variant]).tolist() == [False, True]


def test_heading_wrap_is_the_arctan2_form_without_transcendentals():
    # _wrap(a) = a − 2π round(a / 2π) against arctan2(sin a, cos a) (the form used until 2026-12-24), float64, away
    # from the jump at ±π where the two may pick different ends; derivative exactly 1.
    import jax
    import jax.numpy as jnp

    from jaxtrack.controllers import position

    angles = np.linspace(-60.0, 60.0, 200_001)
    angles = angles[np.abs(np.abs(np.mod(angles + np.pi, 2 * np.pi) - np.pi) - np.pi) > 1e-9]
    wrapped = np.asarray(position._wrap(jnp.asarray(angles)))
    np.testing.assert_allclose(wrapped, np.arctan2(np.sin(angles), np.cos(angles)), rtol=0, atol=1e-13)
    assert np.all(np.abs(wrapped) <= np.pi)
    assert np.all(np.asarray(jax.vmap(jax.grad(position._wrap))(jnp.asarray(angles[:1000]))) == 1.0)
    assert float(position._wrap(jnp.asarray(0.3))) == 0.3  # inside (−π, π]: unchanged, bitwise
