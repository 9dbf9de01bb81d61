"""Running a config: build the closed loop of each variant, run all variants side by side as one batch, compute
metrics, write ``metrics.json``, the resolved config, trajectories and figures.

Kinds: ``crawler_velocity`` and ``position`` (the tracked vehicle of paper 1, built here) and ``pdw`` (the rover with
a pseudo-driven wheel of paper 2, built by :mod:`jaxtrack.experiment_pdw`, which also defines its metrics, its
divergence limits and the eq. (22) reductions that ``metrics.json`` holds beside ``runs``). A batch is one
:class:`~jaxtrack.engine.ClosedLoop` (the first variant's; static), so variants may differ only in numbers: for
``pdw`` the controller is :class:`jaxtrack.controllers.pdw_switch.SwitchedPDWController`, whose numeric switch lets
``ikc`` and ``vfc`` variants share one batch.

Every variant is rolled out with the same PRNG key (common random numbers: the variants see the same sensor noise
draws, so their differences come from what the variants change). Same config and seed give bitwise-identical
metrics on the same machine and JAX version.
"""

from __future__ import annotations

import json
import platform
import subprocess
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import jaxtrack
from jaxtrack import config as config_lib
from jaxtrack import engine, sensors, trajectories
from jaxtrack.controllers import crawler_velocity
from jaxtrack.errors import JaxtrackError, ParameterError
from jaxtrack.plants import tracked
from jaxtrack.terrain import surface

# A rollout whose speed or yaw rate exceeds these (or that is not finite) is flagged as diverged.
DIVERGENCE_SPEED = 50.0  # [m/s]
DIVERGENCE_YAW_RATE = 200.0  # [rad/s]


class Built(NamedTuple):
    """A variant turned into engine objects: the loop (static), its params and the initial plant state."""

    loop: engine.ClosedLoop
    params: engine.LoopParams
    initial_state: Any
    num_steps: int


def _dtype(resolved: dict):
    return jnp.float64 if resolved["experiment"]["dtype"] == "float64" else jnp.float32


def ground_coefficients(resolved: dict) -> dict:
    """The ground of a tracked-vehicle variant: its ``terrain.surface`` preset's coefficients with the ``terrain``
    overrides applied (friction μ [-], shear_modulus K [m], lateral_friction [-], rolling_resistance [-], ...)."""
    terrain = resolved["terrain"]
    ground = surface(terrain["surface"])._asdict()
    ground.update({k: v for k, v in terrain.items() if k != "surface" and v is not None})
    return ground


def _plant_and_sensors(resolved: dict):
    dtype = _dtype(resolved)
    static = ("lateral_quadrature_nodes",)  # the plant component's, not a parameter leaf (_tracked_loop)
    vehicle = {k: v for k, v in resolved["vehicle"].items() if v is not None and k not in static}
    plant_params = tracked.default_params(resolved["terrain"]["surface"], dtype, **vehicle,
                                          **ground_coefficients(resolved))
    if resolved["vehicle"]["yaw_inertia"] is None:
        m, length, width = vehicle["mass"], vehicle["contact_length"], vehicle["tread"]
        plant_params = plant_params._replace(yaw_inertia=jnp.asarray(m * (length**2 + width**2) / 12.0, dtype))
    tracked.validate_params(plant_params)
    sensor_params = sensors.validate_params(sensors.default_params(dtype, **resolved["sensors"]))
    return plant_params, sensor_params


def _tracked_loop(controller, exp: dict, vehicle: dict) -> engine.ClosedLoop:
    """The tracked vehicle and its sensors closed by ``controller`` at the experiment's rates."""
    return engine.ClosedLoop(
        tracked.TrackedVehicle(lateral_quadrature_nodes=int(vehicle["lateral_quadrature_nodes"])),
        sensors.TrackedSensors(),
        controller,
        control_period=float(exp["control_period"]),
        substeps=int(exp["substeps"]),
    )


def _num_steps(exp: dict) -> int:
    num_steps = int(round(exp["duration"] / exp["control_period"]))
    if num_steps < 1:
        raise ParameterError("experiment.duration: must cover at least one control period")
    return num_steps


def build_variant(resolved: dict, config_dir: Path | None = None, variant: str | None = None) -> Built:
    """Build the closed loop of one resolved variant (validated parameters), by ``controller.kind``.

    ``variant`` (the variant's name) only labels parameter errors of the pdw kind."""
    if resolved["controller"]["kind"] == "position":
        return _build_position(resolved, config_dir or Path.cwd())
    if resolved["controller"]["kind"] == "pdw":
        from jaxtrack import experiment_pdw

        return experiment_pdw.build_variant(resolved, _num_steps(resolved["experiment"]), variant)
    exp = resolved["experiment"]
    dtype = _dtype(resolved)
    plant_params, sensor_params = _plant_and_sensors(resolved)
    vehicle = resolved["vehicle"]
    ctrl = resolved["controller"]
    controller_params = crawler_velocity.default_params(
        dtype,
        kp=ctrl["kp"],
        ki=ctrl["ki"],
        torque_limit=ctrl["torque_limit"],
        speed_filter_cutoff=ctrl["speed_filter_cutoff"],
        tread=vehicle["tread"],
        sprocket_radius=vehicle["sprocket_radius"],
        control_period=exp["control_period"],
        **resolved["reference"],
    )
    crawler_velocity.validate_params(controller_params)
    loop = _tracked_loop(crawler_velocity.CrawlerVelocityController(), exp, vehicle)
    init = resolved["initial"]
    initial_state = tracked.rest_state((init["x"], init["y"], init["phi"]), dtype)
    return Built(loop, engine.LoopParams(plant_params, sensor_params, controller_params), initial_state, _num_steps(exp))


# The shipped TVNN of each surface preset's ground class (``controller.tvnn_checkpoint = "auto"``): the network's
# inputs carry the driving force but not the ground's K/μ, so it is valid on the ground it was trained on
# (experiments/tvnn_*.toml say how each was made).
TVNN_BY_SURFACE = {
    "concrete": "tvnn_concrete",
    "carpet": "tvnn_firm_ground",
    "firm_sand": "tvnn_firm_ground",
    "loose_sand": "tvnn_loose_ground",
}
SHIPPED_EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"


def tvnn_checkpoint_path(name: str, surface: str, config_dir: Path) -> Path:
    """The TVNN checkpoint directory of ``controller.tvnn_checkpoint``: an absolute path, a path relative to the
    config file's folder, or ``"auto"``: the shipped network for the ``terrain.surface`` preset
    (:data:`TVNN_BY_SURFACE`; it follows the preset name only, not ``terrain.friction`` or other overrides), looked
    up beside the config first, then among the repository's bundled experiments."""
    if name == "auto":
        shipped = TVNN_BY_SURFACE[surface]
        local = config_dir / shipped
        return local if local.exists() else SHIPPED_EXPERIMENTS / shipped
    checkpoint = Path(name)
    return checkpoint if checkpoint.is_absolute() else config_dir / checkpoint


TVNN_GROUND_COEFFICIENTS = ("friction", "shear_modulus", "lateral_friction", "rolling_resistance")


def tvnn_training_ground(checkpoint: Path) -> dict[str, tuple[float, float]]:
    """{coefficient: (low, high)} of the ground a TVNN checkpoint was trained on: the ``[data]`` ranges of the
    training config its ``tvnn.json`` records (``jaxtrack train-tvnn``); empty where it records none."""
    try:
        data = json.loads((Path(checkpoint) / "tvnn.json").read_text())["config"]["data"]
        return {k: (float(data[k][0]), float(data[k][1])) for k in TVNN_GROUND_COEFFICIENTS if k in data}
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        return {}


def tvnn_training_box(resolved: dict, config_dir: Path) -> tuple[str, dict[str, tuple[float, float]]] | None:
    """(checkpoint name, :func:`tvnn_training_ground`) of the TVNN a variant estimates v_x with; None where it uses
    none (another controller kind, or ``controller.velocity_source = "encoder"``)."""
    controller = resolved["controller"]
    if controller.get("kind") != "position" or controller.get("velocity_source") != "tvnn":
        return None
    checkpoint = tvnn_checkpoint_path(controller["tvnn_checkpoint"], resolved["terrain"]["surface"], config_dir)
    return checkpoint.name, tvnn_training_ground(checkpoint)


def tvnn_ground_note(resolved: dict, config_dir: Path) -> str | None:
    """One line where a variant estimates v_x with a TVNN trained on other ground than its own, else None.

    The network's inputs carry the driving force but not the ground's K/μ, so off its training ground it predicts the
    slip of the ground it knows (README, "three behaviours a sweep will show": the loose-ground network at μ = 0.8
    under-reads v_x by 13 % and the circle's positioning error is 5× that at μ = 0.5)."""
    box = tvnn_training_box(resolved, config_dir)
    if box is None:
        return None
    name, ranges = box
    ground = ground_coefficients(resolved)
    outside = [f"terrain.{k} = {ground[k]:g} outside [{low:g}, {high:g}]"
               for k, (low, high) in ranges.items() if not low <= ground[k] <= high]
    if not outside:
        return None
    return (f"the TVNN {name!r} was trained on other ground ({'; '.join(outside)}): its v_x estimate is "
            "extrapolated there (README, 'three behaviours a sweep will show')")


def tvnn_symmetry_note(resolved: dict, config_dir: Path) -> str | None:
    """One line where a variant evaluates its TVNN otherwise than it was fitted (the checkpoint's ``tvnn.json``
    report ``symmetry``, ``jaxtrack train-tvnn``'s ``fit.symmetry``: "none" where it records none) and the
    network was fitted as its symmetric projection: its raw outputs were never fitted then. None otherwise (a raw
    fit evaluated through the projection is the default, and the projection of a fit is never worse on symmetric
    data: :func:`jaxtrack.observers.tvnn.apply_symmetric`)."""
    box = tvnn_training_box(resolved, config_dir)
    if box is None:
        return None
    checkpoint = tvnn_checkpoint_path(resolved["controller"]["tvnn_checkpoint"], resolved["terrain"]["surface"],
                                      config_dir)
    try:
        fitted = json.loads((checkpoint / "tvnn.json").read_text())["report"].get("symmetry", "none")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    evaluated = resolved["controller"].get("tvnn_symmetry", "mirror_odd")
    if fitted == "mirror_odd" and evaluated != "mirror_odd":
        return (f"the TVNN {checkpoint.name!r} was fitted as its symmetric projection (fit.symmetry = 'mirror_odd') "
                f"but controller.tvnn_symmetry = {evaluated!r} evaluates the raw network, which was never fitted")
    return None


def _build_position(resolved: dict, config_dir: Path) -> Built:
    """The position-control system of paper 1 (:mod:`jaxtrack.controllers.position`) on the tracked vehicle."""
    from jaxtrack.controllers import position
    from jaxtrack.observers import heading, tvnn

    exp, ctrl, traj_cfg = resolved["experiment"], resolved["controller"], resolved["trajectory"]
    dtype = _dtype(resolved)
    plant_params, sensor_params = _plant_and_sensors(resolved)
    trajectory = trajectories.preset(
        traj_cfg["name"], dtype, heading_from_path=1.0 if traj_cfg["heading_from_path"] else 0.0
    )
    if traj_cfg["start_at_command"]:
        pose = tuple(float(v) for v in trajectories.initial_pose(trajectory))
    else:
        init = resolved["initial"]
        pose = (init["x"], init["y"], init["phi"])
    network = tvnn.load(tvnn_checkpoint_path(ctrl["tvnn_checkpoint"], resolved["terrain"]["surface"], config_dir), dtype)
    vehicle = resolved["vehicle"]
    yaw_inertia = ctrl["yaw_inertia"] if ctrl["yaw_inertia"] is not None else float(plant_params.yaw_inertia)
    sensors_cfg = resolved["sensors"]
    controller_params = position.default_params(
        trajectory,
        network,
        dtype,
        position_p=ctrl["position_p"],
        position_d=ctrl["position_d"],
        force_p=ctrl["force_p"],
        force_i=ctrl["force_i"],
        dob_cutoff=ctrl["dob_cutoff"],
        dfob_cutoff=ctrl["dfob_cutoff"],
        wob_cutoff=ctrl["wob_cutoff"],
        velocity_filter_cutoff=ctrl["velocity_filter_cutoff"],
        vtvc_gain=ctrl["vtvc_gain"],
        velocity_p=ctrl["velocity_p"],
        vtvc_limit=ctrl["vtvc_limit"],
        vtvc_speed_floor=ctrl["vtvc_speed_floor"],
        vtvc_enabled=1.0 if ctrl["vtvc"] else 0.0,
        wob_compensation=1.0 if ctrl["wob_compensation"] else 0.0,
        wob_yaw_compensation=1.0 if ctrl["wob_yaw_compensation"] else 0.0,
        dob_compensation=1.0 if ctrl["dob_compensation"] else 0.0,
        use_matrix_d=1.0 if ctrl["distribution"] == "matrix_d" else 0.0,
        matrix_d_consistent=1.0 if ctrl["matrix_d_form"] == "consistent" else 0.0,
        velocity_source=1.0 if ctrl["velocity_source"] == "encoder" else 0.0,
        turning_rate_floor=ctrl["turning_rate_floor"],
        velocity_fusion_cutoff=ctrl["velocity_fusion_cutoff"],
        traction_limit=ctrl["traction_limit"],
        mass=vehicle["mass"],
        tread=vehicle["tread"],
        sprocket_radius=vehicle["sprocket_radius"],
        motor_inertia=vehicle["motor_inertia"],
        yaw_inertia=yaw_inertia,
        torque_limit=ctrl["torque_limit"],
        period=exp["control_period"],
        heading=heading.default_params(exp["control_period"], sensors_cfg["gyro_noise_std"],
                                       calibration_samples=sensors_cfg["gyro_calibration_samples"], dtype=dtype),
    )
    loop = _tracked_loop(position.PositionController(observer_method=ctrl["observer_method"], initial_pose=pose,
                                                     tvnn_symmetry=ctrl["tvnn_symmetry"]), exp, resolved["vehicle"])
    initial_state = tracked.rest_state(pose, dtype)
    return Built(loop, engine.LoopParams(plant_params, sensor_params, controller_params), initial_state, _num_steps(exp))


def _stack(trees):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def config_directory(cfg: config_lib.Config) -> Path:
    """The folder relative paths of ``cfg`` (TVNN checkpoints) resolve against: its file's, else the working one."""
    return Path(cfg.source).resolve().parent if cfg.source != "<dict>" else Path.cwd()


def run_variants(cfg: config_lib.Config):
    """Roll out all variants as one ``vmap`` batch. Returns (variant names, built of the first, Record (V, N, ...))."""
    if cfg.experiment["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    names = list(cfg.variants)
    config_dir = config_directory(cfg)
    built = [build_variant(cfg.variants[name], config_dir, name) for name in names]
    first = built[0]
    params = _stack([b.params for b in built])
    initial = _stack([b.initial_state for b in built])
    key = jax.random.key(cfg.experiment["seed"])
    keys = jnp.stack([key] * len(names))
    _, records = engine.batch_rollout_jit(first.loop, params, initial, keys, first.num_steps, remat=False)
    records = jax.device_get(records)
    return names, first, records


def diverged(plant_states) -> np.ndarray:
    """(V,) bool: a rollout is diverged if any state is not finite or a speed/yaw rate runs away."""
    velocity = np.asarray(plant_states.body_velocity)
    finite = np.all(np.isfinite(velocity), axis=(-1, -2)) & np.all(np.isfinite(np.asarray(plant_states.pose)), axis=(-1, -2))
    with np.errstate(invalid="ignore"):
        runaway = (np.nanmax(np.abs(velocity[..., :2]), axis=(-1, -2)) > DIVERGENCE_SPEED) | (
            np.nanmax(np.abs(velocity[..., 2]), axis=-1) > DIVERGENCE_YAW_RATE
        )
    return ~finite | runaway


def json_safe(value):
    """``value`` (nested dicts, lists, numbers) with every non-finite float replaced by ``None``: a metric that is
    undefined for a rollout (NaN, e.g. a correlation of a constant signal) is ``null`` in JSON, which has no NaN."""
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    if isinstance(value, (float, np.floating)) and not np.isfinite(value):
        return None
    return value


def metrics_json(document: dict) -> str:
    """The text of a ``metrics.json`` (``jaxtrack run``, ``jaxtrack replay``) or a sweep's ``summary.json``:
    :func:`json_safe`, strict JSON."""
    return json.dumps(json_safe(document), indent=2, allow_nan=False) + "\n"


def records_diverged(records, variants: list[dict]) -> np.ndarray:
    """(V,) bool for the V rollouts of ``records`` (engine records with a leading rollout axis), ``variants`` their
    resolved configs (one per rollout, same order): the vehicle kind's state test (:func:`diverged` for the tracked
    vehicle, :func:`jaxtrack.experiment_pdw.diverged` for the rover), or a non-finite control command anywhere in
    the rollout. The second catches a controller or observer that blows up while the plant stays finite: the
    tracked plant's crawler Newton solve brackets the root between finite speeds, so a NaN torque leaves every
    comparison false and it returns a finite (meaningless) speed; the motor limits keep the speeds far below any
    runaway limit. ``jaxtrack run`` and ``jaxtrack sweep`` (and so ``replay``) flag rollouts with this function."""
    if variants and variants[0]["controller"]["kind"] == "pdw":
        from jaxtrack import experiment_pdw

        flags = np.asarray(experiment_pdw.diverged(records, variants))
    else:
        flags = np.asarray(diverged(records.plant))
    for leaf in jax.tree.leaves(records.control):
        values = np.asarray(leaf)
        flags = flags | ~np.all(np.isfinite(values.reshape(values.shape[0], -1)), axis=-1)
    return flags


def _odometry(records, index: int, tread: float, dt: float):
    """Encoder dead reckoning (no slip assumed) of variant ``index``: (N, 3) [m, m, rad]."""
    speed = np.asarray(records.info.measured_speed[index], np.float64)
    v = 0.5 * (speed[:, 0] + speed[:, 1])
    omega = (speed[:, 0] - speed[:, 1]) / tread
    pose0 = np.asarray(records.plant.pose[index, 0], np.float64)
    heading = pose0[2] + np.concatenate([[0.0], np.cumsum(omega[1:] * dt)])
    x = pose0[0] + np.concatenate([[0.0], np.cumsum(v[1:] * np.cos(heading[:-1]) * dt)])
    y = pose0[1] + np.concatenate([[0.0], np.cumsum(v[1:] * np.sin(heading[:-1]) * dt)])
    return np.stack([x, y, heading], axis=-1)


POSITION_METRICS = ("positioning_error", "self_position_error", "heading_rmse", "lateral_error_max",
                    "slip_ratio_mean_abs", "tvnn_velocity_rmse", "naive_velocity_rmse", "velocity_estimate_rmse",
                    "mean_speed",
                    "force_opposite_sign_fraction", "force_correlation")


def _stats(values) -> dict:
    return {"max": float(np.max(values)), "mean": float(np.mean(values)), "std": float(np.std(values))}


def position_metrics(records, index: int, resolved: dict, is_diverged: bool) -> dict:
    """Metrics of a position-control variant (issue contract; lengths in m, angles in rad).

    positioning_error: norm of true − command position over all samples; self_position_error: norm of true −
    response (dead-reckoned) position (Tables 6–7 definitions, with the simulation's truth for the camera);
    heading_rmse: against the commanded heading where the trajectory commands one (turning, or heading_from_path),
    else against the command path's tangent; lateral_error_max: largest |true − command| component across the
    command path's tangent (across the commanded heading when the command does not move); slip_ratio_mean_abs:
    mean |λ| of both crawlers; tvnn_velocity_rmse / naive_velocity_rmse: the TVNN's own output v_x^NN /
    R(θ̇_r + θ̇_l)/2 against the true v_x; velocity_estimate_rmse: the v̂_x the loop uses (the TVNN or encoder
    estimate fused with the accelerometer, :mod:`jaxtrack.controllers.position` step 3);
    force_opposite_sign_fraction: share of samples after the first second (all samples in runs not longer than
    1 s) in which the two crawler driving forces have opposite signs (the decoupling of Figs. 8–9);
    force_correlation: Pearson correlation of the two crawler driving forces over the same samples (near +1: they
    move together, the interference of Fig. 8).
    """
    if is_diverged:
        return {**{k: None for k in POSITION_METRICS}, "diverged": True}
    pose = np.asarray(records.plant.pose[index], np.float64)
    info = records.info
    command = np.asarray(info.command[index], np.float64)
    response = np.asarray(info.response[index], np.float64)
    dt = resolved["experiment"]["control_period"]
    error = pose[:, :2] - command[:, :2]
    command_velocity = np.gradient(command[:, :2], dt, axis=0)
    moving = np.linalg.norm(command_velocity, axis=1) > 1e-6
    commands_heading = resolved["trajectory"]["name"] == "turning" or resolved["trajectory"]["heading_from_path"]
    tangent = np.arctan2(command_velocity[:, 1], command_velocity[:, 0])
    heading_reference = command[:, 2] if commands_heading else np.where(moving, tangent, command[:, 2])
    heading_error = np.arctan2(np.sin(pose[:, 2] - heading_reference), np.cos(pose[:, 2] - heading_reference))
    across = np.where(moving, tangent, command[:, 2])
    lateral = -np.sin(across) * error[:, 0] + np.cos(across) * error[:, 1]
    true_speed = np.asarray(records.plant.body_velocity[index, :, 0], np.float64)
    force = np.asarray(records.output.driving_force[index], np.float64)
    start = int(round(1.0 / dt))
    after = slice(start if len(force) - start >= 2 else 0, None)  # runs of up to 1 s: all samples
    return {
        "positioning_error": _stats(np.linalg.norm(error, axis=1)),
        "self_position_error": _stats(np.linalg.norm(pose[:, :2] - response[:, :2], axis=1)),
        "heading_rmse": float(np.sqrt(np.mean(heading_error**2))),
        "lateral_error_max": float(np.max(np.abs(lateral))),
        "slip_ratio_mean_abs": float(np.mean(np.abs(np.asarray(records.output.slip_ratio[index])))),
        "tvnn_velocity_rmse": float(np.sqrt(np.mean((np.asarray(info.network_velocity[index]) - true_speed) ** 2))),
        "velocity_estimate_rmse": float(
            np.sqrt(np.mean((np.asarray(info.velocity_estimate[index]) - true_speed) ** 2))
        ),
        "naive_velocity_rmse": float(np.sqrt(np.mean((np.asarray(info.naive_velocity[index]) - true_speed) ** 2))),
        "mean_speed": float(np.mean(np.abs(true_speed))),
        "force_opposite_sign_fraction": float(np.mean(force[after, 0] * force[after, 1] < 0)),
        "force_correlation": float(np.corrcoef(force[after, 0], force[after, 1])[0, 1]),
        "diverged": False,
    }


def variant_metrics(records, index: int, resolved: dict, is_diverged: bool) -> dict:
    """Metrics of one variant (plain floats; ``None`` where a diverged rollout makes them meaningless)."""
    if resolved["controller"]["kind"] == "position":
        return position_metrics(records, index, resolved, is_diverged)
    if resolved["controller"]["kind"] == "pdw":
        from jaxtrack import experiment_pdw

        return experiment_pdw.variant_metrics(records, index, resolved, is_diverged)
    if is_diverged:
        keys = ("slip_ratio_mean_abs", "slip_ratio_max_abs", "distance_travelled", "odometry_error_final",
                "speed_rmse", "heading_error_final")
        return {**{k: None for k in keys}, "diverged": True}
    dt = resolved["experiment"]["control_period"]
    pose = np.asarray(records.plant.pose[index], np.float64)
    slip = np.asarray(records.output.slip_ratio[index], np.float64)
    velocity = np.asarray(records.plant.body_velocity[index], np.float64)
    body_reference = np.asarray(records.info.body_reference[index], np.float64)
    odometry = _odometry(records, index, resolved["vehicle"]["tread"], dt)
    commanded_heading = pose[0, 2] + np.cumsum(body_reference[:, 1]) * dt
    return {
        "slip_ratio_mean_abs": float(np.mean(np.abs(slip))),
        "slip_ratio_max_abs": float(np.max(np.abs(slip))),
        "distance_travelled": float(np.sum(np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=1))),
        "odometry_error_final": float(np.linalg.norm(odometry[-1, :2] - pose[-1, :2])),
        "speed_rmse": float(np.sqrt(np.mean((velocity[:, 0] - body_reference[:, 0]) ** 2))),
        "heading_error_final": float(pose[-1, 2] - commanded_heading[-1]),
        "diverged": False,
    }


def _git_revision() -> str | None:
    try:
        root = Path(__file__).resolve().parent.parent
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def provenance() -> dict:
    """Versions and machine recorded next to every result."""
    device = jax.devices()[0]
    return {
        "jaxtrack_version": jaxtrack.__version__,
        "git_revision": _git_revision(),
        "jax_version": jax.__version__,
        "device": f"{device.platform}:{getattr(device, 'device_kind', '')} x{jax.device_count()}",
        "python": platform.python_version(),
    }


def run(cfg: config_lib.Config, out_dir: str | Path, *, figures: bool | None = None, log=print) -> dict:
    """Run every variant of ``cfg``, write the outputs into ``out_dir`` and return the metrics document."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise JaxtrackError(f"--out {str(out)!r}: cannot create directory ({error.strerror})") from None
    exp = cfg.experiment
    log(f"jaxtrack run: {exp['name']} — {len(cfg.variants)} variant(s) × {exp['duration']:g} s at "
        f"{exp['control_period'] * 1e3:g} ms ({exp['dtype']}), compiling and running ...")
    config_dir = config_directory(cfg)
    for name, resolved in cfg.variants.items():
        for note in (tvnn_ground_note(resolved, config_dir), tvnn_symmetry_note(resolved, config_dir)):
            if note:
                log(f"  note: variant {name!r}: {note}")
    start = time.perf_counter()
    names, first, records = run_variants(cfg)
    wall = time.perf_counter() - start
    kind = cfg.base["controller"]["kind"]
    if kind == "pdw":
        from jaxtrack import experiment_pdw
    flags = records_diverged(records, [cfg.variants[name] for name in names])
    runs = {name: variant_metrics(records, i, cfg.variants[name], bool(flags[i])) for i, name in enumerate(names)}
    comparison = experiment_pdw.reductions(runs, cfg.variants) if kind == "pdw" else {}
    document = {
        "experiment": exp["name"],
        "config_sha256": cfg.sha256(),
        **provenance(),
        "wall_s": wall,
        **comparison,
        "runs": runs,
    }
    text = metrics_json(document)
    (out / "metrics.json").write_text(text)
    document = json.loads(text)  # what was written: non-finite values are null
    (out / "config.toml").write_text(config_lib.to_toml(cfg.as_dict()))
    arrays = {"time": np.asarray(records.time[0]), "variants": np.asarray(names)}
    for i, name in enumerate(names):
        if kind == "pdw":
            arrays.update(experiment_pdw.arrays(records, i, name))
            continue
        arrays[f"{name}/pose"] = np.asarray(records.plant.pose[i])
        arrays[f"{name}/body_velocity"] = np.asarray(records.plant.body_velocity[i])
        arrays[f"{name}/crawler_speed"] = np.asarray(records.plant.crawler_speed[i])
        arrays[f"{name}/torque"] = np.asarray(records.control[i])
        arrays[f"{name}/slip_ratio"] = np.asarray(records.output.slip_ratio[i])
        arrays[f"{name}/driving_force"] = np.asarray(records.output.driving_force[i])
        if kind == "position":
            for field in records.info._fields:
                arrays[f"{name}/{field}"] = np.asarray(getattr(records.info, field)[i])
        else:
            arrays[f"{name}/reference_speed"] = np.asarray(records.info.reference_speed[i])
            arrays[f"{name}/measured_speed"] = np.asarray(records.info.measured_speed[i])
            arrays[f"{name}/odometry"] = _odometry(
                records, i, cfg.variants[name]["vehicle"]["tread"], exp["control_period"]
            )
    np.savez_compressed(out / "trajectories.npz", **arrays)
    if figures if figures is not None else cfg.base["output"]["figures"]:
        from jaxtrack import plotting

        if kind == "position":
            plotting.position_figures(arrays, names, out)
        elif kind == "pdw":
            plotting.pdw_figures(arrays, names, out, settle_time=cfg.base["evaluation"]["settle_time"])
        else:
            plotting.crawler_velocity_figures(arrays, names, out)
    for name in names:
        if runs[name]["diverged"]:
            log(f"warning: variant {name!r} diverged (non-finite or runaway state, or a non-finite command); its "
                "metrics are null")
        elif (runs[name].get("unconverged_substeps") or 0.0) > 0.0:
            log(f"warning: variant {name!r}: {100.0 * runs[name]['unconverged_substeps']:.2g} % of the plant sub-steps "
                "did not converge (their states are the Newton solve's best points; metrics carry that error)")
    if kind == "pdw":
        log(summary_table({name: {k: m[k] for k in experiment_pdw.SUMMARY_METRICS} for name, m in runs.items()}))
        for vfc_name, pair in comparison["reductions"].items():
            cells = ", ".join("-" if pair[k] is None else f"{pair[k]:.1f} %" for k in ("f_in", "T_in"))
            log(f"eq. (22) reduction of mean f_in, T_in, {vfc_name} against {pair['ikc']}: {cells}")
    else:
        log(summary_table(runs))
    log(f"wrote {out / 'metrics.json'} ({wall:.1f} s)")
    return document


def summary_table(runs: dict) -> str:
    """Metrics as a fixed-width table, one row per variant."""
    metric_names = [k for k in next(iter(runs.values()))]
    width = max(len(n) for n in runs) + 2
    header = "variant".ljust(width) + "".join(m[:22].rjust(24) for m in metric_names)
    rows = [header]
    for name, metrics in runs.items():
        cells = []
        for m in metric_names:
            value = metrics[m]
            if isinstance(value, dict):
                value = value["mean"]
            cells.append(("-" if value is None else f"{value}" if isinstance(value, bool) else f"{value:.4g}").rjust(24))
        rows.append(name.ljust(width) + "".join(cells))
    return "\n".join(rows)
