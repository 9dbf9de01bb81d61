"""Paper 2's three tasks from the bundled configs (experiments/pdw_task{1,2,3}.toml): VFC against IKC, the claims of
Section IV on two soils, the metrics.json contract of the pdw kind, and bad input through the CLI.

Claims (paper 2, Tables I–III and Section V): VFC reduces the mean internal force f_in by at least 70 % and the mean
internal torque T_in by at least 80 % against IKC (eq. 22) on each task, and on the 10° slope the front wheels slip
more with VFC than with IKC (VFC adds no push). Checked on each task's default soil (HIT-LSS1 for Tasks 1 and 3,
LETE sand for Task 2) and on a second soil, ``ishigami_regolith`` (Ishigami et al.'s lunar regolith simulant), and
for Task 3 also with the paper's 5° downhill option (``terrain.slope_deg = -5``).

To keep the module near a minute on two cores all 16 rollouts (3 tasks + the downhill option, 2 soils, 2 methods)
run as one batch (one compilation): the variants of each bundled config, resolved with its overrides, are merged
into one config. Every rollout is a pure function of its own resolved variant and the common key, so each lane
equals what ``jaxtrack run`` of that task computes. The shared horizon is 16 s (bundled: 20, 20, 25 s), which keeps
Task 3's evaluation window (from 11 s) 5 s long; the claims hold with margin at both horizons (README table).
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack import cli, config, experiment, experiment_pdw
from jaxtrack.controllers import adrc, pdw, pdw_switch
from jaxtrack.plants import rover

ROOT = Path(__file__).resolve().parent.parent
TASKS = {
    "task1": ("pdw_task1.toml", ()),
    "task2": ("pdw_task2.toml", ()),
    "task3": ("pdw_task3.toml", ()),
    "task3_downhill": ("pdw_task3.toml", ("terrain.slope_deg=-5",)),
    # Not in the paper: Task 1 driven backwards from rest (the PDW's castor then leads; pdw module docstring).
    "task1_reverse": ("pdw_task1.toml", ("reference.speed=-0.055", "initial.speed=0", "reference.ramp_time=1")),
}
PAPER_TASKS = ("task1", "task2", "task3", "task3_downhill")
SECOND_SOIL = "ishigami_regolith"
HORIZON = 16.0  # [s]


def _main(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def merged_config() -> config.Config:
    """The TASKS configs on their own soil and on SECOND_SOIL, as one config of 4 variants per task named
    TASK_SOIL_METHOD (each resolved from its bundled TOML; the shared experiment section has HORIZON)."""
    variants, base = {}, None
    for task, (name, extra) in TASKS.items():
        for soil in (None, SECOND_SOIL):
            overrides = [f"experiment.duration={HORIZON}", *extra] + ([f"terrain.soil={soil}"] if soil else [])
            cfg = config.load(ROOT / "experiments" / name, overrides)
            base = base or cfg.base
            shared = {k: v for k, v in cfg.base["experiment"].items() if k not in ("name", "description")}
            assert shared == {k: base["experiment"][k] for k in shared}  # the batch's horizon, rates, dtype, seed
            for method, resolved in cfg.variants.items():
                resolved = copy.deepcopy(resolved)
                resolved["experiment"] = base["experiment"]
                variants[f"{task}_{resolved['terrain']['soil']}_{method}"] = resolved
    return config.Config(base, variants, str(ROOT / "experiments" / "pdw_task1.toml"))


@pytest.fixture(scope="module")
def tasks(tmp_path_factory):
    out = tmp_path_factory.mktemp("pdw_tasks")
    document = experiment.run(merged_config(), out, figures=True, log=lambda *args: None)
    assert json.loads((out / "metrics.json").read_text()) == json.loads(json.dumps(document))
    return document, out


def _task_of(label: str) -> str:
    """The TASKS key of a TASK_SOIL label (the longest key that prefixes it: task3_downhill, not task3)."""
    return max((task for task in TASKS if label.startswith(f"{task}_")), key=len)


def _pairs(document, tasks=PAPER_TASKS):
    for name, pair in document["reductions"].items():
        label = name[: -len("_vfc")]
        if _task_of(label) in tasks:
            yield label, document["runs"][pair["ikc"]], document["runs"][name], pair


def test_every_task_and_soil_runs_without_divergence(tasks):
    document, _ = tasks
    assert len(document["runs"]) == 4 * len(TASKS) and len(document["reductions"]) == 2 * len(TASKS)
    for metrics in document["runs"].values():
        assert metrics["diverged"] is False
        assert set(metrics) == {*experiment_pdw.METRICS, "diverged"}
        for key in ("f_in", "T_in", "f_in_whole_run", "T_in_whole_run"):
            assert set(metrics[key]) == {"max", "mean"} and 0.0 <= metrics[key]["mean"] <= metrics[key]["max"]


def test_vfc_reduces_internal_force_70_and_torque_80_percent_on_every_task(tasks):
    """The paper's claim (Section V), over the evaluation window. Measured at HORIZON = 16 s, mean |f_in| [N] and
    |T_in| [N m], IKC → VFC (eq. 22):
      task1 hit_lss1 0.685 → 0.103 (85.0 %), 0.652 → 0.036 (94.4 %); ishigami 0.818 → 0.110 (86.6 %), 1.136 → 0.054
      task2 lete_sand 10.65 → 0.165 (98.5 %), 0.312 → 0.047 (84.9 %); ishigami 9.97 → 0.191 (98.1 %), 1.139 → 0.067
      task3 (55 mm/s) hit_lss1 3.947 → 0.075 (98.1 %), 0.532 → 0.024 (95.4 %); ishigami 7.646 → 0.123, 1.401 → 0.033
      task3 5° downhill hit_lss1 6.106 → 0.095 (98.4 %), 0.263 → 0.038 (85.4 %); ishigami 98.5 %, 96.4 %
    """
    document, _ = tasks
    for label, ikc, vfc, pair in _pairs(document):
        assert pair["f_in"] >= 70.0, (label, pair)
        assert pair["T_in"] >= 80.0, (label, pair)
        expected_f = 100.0 * (ikc["f_in"]["mean"] - vfc["f_in"]["mean"]) / ikc["f_in"]["mean"]
        assert math.isclose(pair["f_in"], expected_f, rel_tol=1e-12)  # eq. (22) from the runs' means
    headline = document["reductions"]["task1_hit_lss1_vfc"]
    assert document["reduction_f_in"] == document["reductions"][next(iter(document["reductions"]))]["f_in"]
    assert document["reduction_f_in"] == headline["f_in"] and document["reduction_T_in"] == headline["T_in"]


def test_vfc_driving_backwards_steers_towards_zero_lateral_force(tasks):
    """Not a paper claim: Task 1 in reverse from rest (1 s ramp to −55 mm/s). Backwards F_L falls with δ, and VFC's
    lateral loop applies its correction with the travel direction's sign (pdw module docstring); without it the
    loop is positive feedback and δ runs to its limit (measured before: δ 0.06 → 0.68 rad and |F_L| 1.5 → 13.5 N
    over 6 s on HIT-LSS1, f_in 4.7× IKC's). Measured at HORIZON, mean |f_in|, |T_in|, |F_L| IKC → VFC: hit_lss1
    0.685 → 0.103 N (85.0 %), 0.652 → 0.062 N m (90.5 %), 1.68 → 0.16 N; ishigami_regolith 0.818 → 0.115 N
    (85.9 %), 1.136 → 0.713 N m (37.2 %), 2.91 → 1.80 N. The leading castor puts a right-half-plane zero at V/l₁
    (1.8 rad/s at 55 mm/s) into the lateral loop; on ishigami_regolith the forward-tuned gains leave a lightly
    damped 0.2 Hz oscillation there (its amplitude 3.7 N in 4–10 s, 1.7 N in 30–40 s of a 40 s run)."""
    document = tasks[0]
    for label, ikc, vfc, pair in _pairs(document, ("task1_reverse",)):
        assert ikc["diverged"] is False and vfc["diverged"] is False
        assert vfc["mean_speed"] < -0.045 and ikc["mean_speed"] < -0.045, label
        assert pair["f_in"] >= 70.0, (label, pair)
        assert vfc["lateral_force"]["mean"] < 0.7 * ikc["lateral_force"]["mean"], label
        if label.endswith("hit_lss1"):
            assert pair["T_in"] >= 80.0, (label, pair)
        else:
            assert pair["T_in"] > 20.0, (label, pair)


def test_on_the_slope_vfc_adds_no_push_so_the_front_wheels_slip_more(tasks):
    """Task 2: IKC's PDW pushes the body (|F_DP| ≈ 10 N), VFC's does not, and the front wheels slip more (measured
    0.546 → 0.690 on LETE sand, 0.171 → 0.212 on ishigami_regolith; paper: 0.14 → 0.79). Both still climb."""
    runs = tasks[0]["runs"]
    for soil in ("lete_sand", SECOND_SOIL):
        ikc, vfc = runs[f"task2_{soil}_ikc"], runs[f"task2_{soil}_vfc"]
        assert vfc["slip"] > ikc["slip"] + 0.03
        assert vfc["body_slip"] > ikc["body_slip"]
        assert ikc["drawbar_pull"]["mean"] > 8.0 and vfc["drawbar_pull"]["mean"] < 0.5
        assert 0.0 < vfc["mean_speed"] < ikc["mean_speed"] < 0.055


def test_task3_turns_at_about_the_commanded_rate_with_either_controller(tasks):
    """The body yaw rate follows ω_d = 0.2 rad/s within 0.05 rad/s RMS with both controllers (the front wheels make
    the turn). The paper's 75 % smaller e_ω with VFC is not reproduced: measured at 55 mm/s IKC → VFC
    0.0145 → 0.0150 rad/s (hit_lss1), 0.0005 → 0.0004 (ishigami_regolith)."""
    runs = tasks[0]["runs"]
    for name, metrics in runs.items():
        if name.startswith("task3"):
            assert metrics["angular_velocity_error"] < 0.05
            assert 0.15 < metrics["yaw_rate_mean"] < 0.21


def test_pdw_figures_and_trajectories_are_written(tasks):
    _, out = tasks
    for name in ("pdw_forces.png", "trajectory.png"):
        assert (out / name).stat().st_size > 10_000
    arrays = np.load(out / "trajectories.npz")
    assert arrays["task1_hit_lss1_vfc/internal_force"].shape == (round(HORIZON / 0.01),)
    assert arrays["task3_hit_lss1_ikc/drawbar_pull"].shape == (round(HORIZON / 0.01), 3)


def test_relaxed_lateral_slip_removes_the_stalled_climb_limit_cycle(tmp_path):
    """VFC where its rover stalls (Task 1's rover on lunar_nominal at 12.95°: the front wheels spin at body slip
    0.95, mean speed 1.5–3 mm/s). With the steady lateral law (σ = 0, the paper's wheel) the loop settles into a
    limit cycle of four control periods within the first second; with the lateral slip relaxing over σ = 0.03 m of
    rim travel (rover module docstring, Lateral slip at low speed) it does not. Measured over 0.3–0.6 s, float32,
    seed 0: mean |F_L| 24.8 N and |T_in| 9.8 N m against 0.093 N and 0.37 N m (12 s runs, settled from 4 s:
    24.7 N and 9.8 N m against 0.063 N and 0.026 N m; IKC 0.12 N and 0.33 N m). The horizon is the CLI test's
    below, so the two share one compiled loop (two float32 variants of Task 1, 60 steps)."""
    overrides = ["experiment.duration=0.6", "evaluation.settle_time=0.3", "terrain.soil=lunar_nominal",
                 "terrain.slope_deg=12.95"]
    cfg = config.load(ROOT / "experiments" / "pdw_task1.toml", overrides)
    steady = cfg.variants["vfc"]
    relaxed = copy.deepcopy(steady)
    relaxed["vehicle"]["lateral_relaxation_length"] = 0.03
    document = experiment.run(config.Config(cfg.base, {"steady": steady, "relaxed": relaxed}, cfg.source), tmp_path,
                              figures=False, log=lambda *args: None)
    runs = document["runs"]
    for metrics in runs.values():
        assert metrics["diverged"] is False and metrics["unconverged_substeps"] == 0.0
        assert metrics["body_slip"] > 0.9  # stalled either way
    assert runs["steady"]["lateral_force"]["mean"] > 10.0 and runs["steady"]["T_in"]["mean"] > 4.0
    assert runs["relaxed"]["lateral_force"]["mean"] < 0.5 and runs["relaxed"]["T_in"]["mean"] < 1.0


# --------------------------------------------------------------------------------------------------------------
# The CLI path and the metrics.json contract


def test_cli_run_of_a_bundled_task_writes_the_contract(tmp_path, capsys):
    code, out, err = _main(capsys, "run", ROOT / "experiments" / "pdw_task1.toml", "--out", tmp_path, "--no-figures",
                           "--set", "experiment.duration=0.6", "--set", "evaluation.settle_time=0.3")
    assert code == 0, err
    assert "eq. (22) reduction" in out
    document = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("experiment", "config_sha256", "jaxtrack_version", "git_revision", "jax_version", "device",
                "reduction_f_in", "reduction_T_in", "reductions", "runs"):
        assert key in document
    assert document["experiment"] == "pdw_task1" and set(document["runs"]) == {"ikc", "vfc"}
    assert document["reductions"]["vfc"]["ikc"] == "ikc"
    assert isinstance(document["reduction_f_in"], float) and isinstance(document["reduction_T_in"], float)
    for metrics in document["runs"].values():
        assert metrics["diverged"] is False and set(metrics["f_in"]) == {"max", "mean"}
    assert config.load(tmp_path / "config.toml").sha256() == document["config_sha256"]


def test_task3_at_55_mm_s_turns_in_without_blowing_up(tmp_path, capsys):
    """Task 3 at Tasks 1–2's 55 mm/s, through the turn-in (the turn starts at 1 s): the inner front wheel turns at
    5 mm/s, the slip-velocity floor, with its centre near standstill. The earlier linearly implicit plant step blew up
    here (11 kN lateral force, the body at 2.2 m/s sideways); the forces must stay within the soil's strength."""
    code, _, err = _main(capsys, "run", ROOT / "experiments" / "pdw_task3.toml", "--out", tmp_path, "--no-figures",
                         "--set", "reference.speed=0.055", "--set", "initial.speed=0.055",
                         "--set", "experiment.duration=3.0", "--set", "evaluation.settle_time=2.0")
    assert code == 0, err
    document = json.loads((tmp_path / "metrics.json").read_text())
    assert all(metrics["diverged"] is False for metrics in document["runs"].values())
    arrays = np.load(tmp_path / "trajectories.npz")
    for method in ("ikc", "vfc"):
        loads = arrays[f"{method}/load"].max(axis=0)
        assert np.all(np.abs(arrays[f"{method}/drawbar_pull"]).max(axis=0) < 1.2 * loads)
        assert np.all(np.abs(arrays[f"{method}/lateral_force"]).max(axis=0) < 1.2 * loads)
        assert np.abs(arrays[f"{method}/body_velocity"][:, :2]).max() < 0.1
        assert np.abs(arrays[f"{method}/body_velocity"][-50:, 2]).mean() > 0.1  # turning


def test_schema_describes_both_vehicles(capsys):
    code, out, _ = _main(capsys, "config", "--schema")
    assert code == 0
    assert "# controller.kind = 'pdw'" in out and "# controller.kind = 'crawler_velocity'" in out
    for key in ("soil = 'hit_lss1'", "slope_deg = 0.0", "phi_deg", "force_noise_std", "method = 'vfc'",
                "settle_time", "surface = 'loose_sand'", "sprocket_radius"):
        assert key in out


@pytest.mark.parametrize(
    "override, named",
    [
        ("vehicle.mass=0", "vehicle.mass"),  # the wheel loads come from m g: zero load
        ("vehicle.mass=-35", "vehicle.mass"),  # negative load
        ("vehicle.wheel_radius=0", "vehicle.wheel_radius"),
        ("vehicle.wheel_radius=-0.14", "vehicle.wheel_radius"),
        ("vehicle.lateral_relaxation_length=-0.01", "vehicle.lateral_relaxation_length"),
        ("terrain.soil=mud", "terrain.soil"),
        ("terrain.phi_deg=75", "terrain.phi_deg"),
        ("terrain.n=0", "terrain.n"),
        ("terrain.K=0", "terrain.K"),
        ("terrain.c=-1", "terrain.c"),
        ("terrain.k_phi=-5", "terrain.k_phi"),
        ("terrain.slope_deg=-20", "terrain.slope_deg"),  # the PDW lifts off heading downhill
        ("controller.method=pid", "controller.method"),
        ("evaluation.settle_time=30", "evaluation.settle_time"),
        ("variants.vfc.vehicle.mass=0", "variants.vfc: vehicle.mass"),
    ],
)
def test_bad_rover_input_is_one_line_error_with_exit_2(tmp_path, capsys, override, named):
    code, _, err = _main(capsys, "run", ROOT / "experiments" / "pdw_task1.toml", "--out", tmp_path, "--set", override)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxtrack: error: ") and named in lines[0], err
    assert "Traceback" not in err


def test_unknown_soil_error_lists_the_presets(tmp_path, capsys):
    _, _, err = _main(capsys, "run", ROOT / "experiments" / "pdw_task2.toml", "--out", tmp_path,
                      "--set", "terrain.soil=mud")
    for name in ("dry_sand", "lete_sand", "lunar_nominal", "hit_lss1"):
        assert name in err


def test_soil_errors_found_only_by_the_plant_are_named_by_config_key(tmp_path, capsys):
    code, _, err = _main(capsys, "run", ROOT / "experiments" / "pdw_task1.toml", "--out", tmp_path,
                         "--set", "terrain.n=2.0", "--set", "terrain.n1=1.0")
    assert code == 2 and "terrain.n1" in err and len(err.strip().splitlines()) == 1


# --------------------------------------------------------------------------------------------------------------
# The config against the library


def test_config_defaults_are_the_library_defaults():
    cfg = config.resolve({"controller": {"kind": "pdw"}})
    resolved = cfg.variants["base"]
    built = experiment.build_variant(resolved)
    plant, sensors, controller = built.params
    for got, want in ((plant, rover.default_params("hit_lss1", 0.0, jnp.float32)),
                      (sensors, rover.sensor_default_params(jnp.float32)),
                      (controller.vfc, pdw.vfc_default_params(jnp.float32))):
        assert jax.tree.structure(got) == jax.tree.structure(want)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            assert a.dtype == b.dtype
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    assert float(controller.use_vfc) == 1.0
    assert resolved["experiment"]["control_period"] == pdw.CONTROL_PERIOD


def test_paper_adrc_preset_is_section_iii_c():
    cfg = config.resolve({"controller": {"kind": "pdw", "adrc": "paper"}})
    loops = experiment.build_variant(cfg.variants["base"]).params.controller.vfc
    for loop in (loops.drawbar_pull, loops.lateral_force):
        assert int(loop.order) == 2 and adrc.NLSEF_FORMS[int(loop.nlsef_form)] == "as_printed"
        np.testing.assert_allclose([float(loop.beta1), float(loop.beta2), float(loop.beta3)],
                                   [1 / 0.01, 1 / (3 * 0.01**2), 1 / (32 * 0.01**3)], rtol=1e-6)
        np.testing.assert_allclose([float(loop.td_speed), float(loop.td_filter)], [50.0, 0.01], rtol=1e-6)
    np.testing.assert_allclose([float(loops.drawbar_pull.kp), float(loops.lateral_force.kp)], [0.30, 0.17], rtol=1e-6)


def test_soil_overrides_reach_the_plant():
    cfg = config.resolve({"controller": {"kind": "pdw"}, "terrain": {"soil": "lete_sand", "phi_deg": 30.0, "K": 0.02,
                                                                      "slope_deg": -5.0}})
    plant = experiment.build_variant(cfg.variants["base"]).params.plant
    np.testing.assert_allclose([float(plant.soil.phi), float(plant.soil.K), float(plant.slope)],
                               [math.radians(30.0), 0.02, math.radians(-5.0)], rtol=1e-6)
    np.testing.assert_allclose(float(plant.soil.k_phi), 5301e3, rtol=1e-6)  # the rest from the preset


def test_switched_controller_is_either_plain_controller():
    params = pdw.vfc_default_params(jnp.float64, command=dict(yaw_rate=0.2, turn_start=0.5))
    measurement = rover.RoverMeasurement(jnp.asarray(3.0), jnp.asarray(-1.5), jnp.array([0.3, 0.4, 0.35]),
                                         jnp.asarray(-0.2))
    switched = pdw_switch.SwitchedPDWController()
    for method, plain, plain_params in (("ikc", pdw.IKCController(), params.command), ("vfc", pdw.VFCController(), params)):
        selected = pdw_switch.make_params(method, params)
        state, plain_state = switched.init(selected, measurement), plain.init(plain_params, measurement)
        for time in (0.0, 0.6, 1.2):
            state, control, info = switched.step(selected, state, measurement, jnp.asarray(time))
            plain_state, plain_control, plain_info = plain.step(plain_params, plain_state, measurement, jnp.asarray(time))
            for a, b in zip((*control, *info), (*plain_control, *plain_info)):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(Exception, match="controller.method"):
        pdw_switch.make_params("pid", params)


def test_inverse_kinematics_has_finite_derivatives_at_rest_and_exact_ones_elsewhere():
    """At v_b = ω_b = 0 (the first tick of a ramp) √(v_b² + (ω_b L)²) and arctan2(0, 0) have no derivative; the
    guarded forms give dω₃/dv_b = 1/r (the straight drive's ω₃ = v_b/r) and dδ = 0 there, and elsewhere the
    derivatives of eqs. (1) and (3) themselves (float64 central differences, relative 1e-8)."""
    params = pdw.ikc_default_params(jnp.float64)
    r = params.wheel_radius

    def outputs(x):
        wheel_speed, steer = pdw.inverse_kinematics(params, x[0], x[1])
        return jnp.concatenate([wheel_speed, steer[None]])

    at_rest = np.asarray(jax.jacfwd(outputs)(jnp.zeros(2)))
    assert np.all(np.isfinite(at_rest)) and np.all(np.isfinite(np.asarray(jax.jacrev(outputs)(jnp.zeros(2)))))
    assert at_rest[2, 0] == pytest.approx(1.0 / float(r)) and at_rest[3].tolist() == [0.0, 0.0]
    for point in ([0.05, 0.2], [-0.05, 0.1], [0.04, 0.0], [0.01, -0.3]):  # (v_b = 0 with ω_b ≠ 0 is a jump)
        x = np.asarray(point)
        jacobian = np.asarray(jax.jacfwd(outputs)(jnp.asarray(x)))
        step = 1e-6
        central = np.stack([(np.asarray(outputs(jnp.asarray(x + step * e))) - np.asarray(outputs(jnp.asarray(x - step * e))))
                            / (2 * step) for e in np.eye(2)], axis=1)
        np.testing.assert_allclose(jacobian, central, rtol=1e-8, atol=1e-8 * np.max(np.abs(central)))
