"""Paper 2's experiments (``controller.kind = "pdw"``): the three-wheeled rover with a pseudo-driven wheel under IKC
or VFC, built from a resolved config, and the metrics of eqs. (19)–(22).

**One batch for both controllers.** ``controller.method`` (``"ikc"`` or ``"vfc"``) is a numeric switch of
:class:`jaxtrack.controllers.pdw_switch.SwitchedPDWController`, so variants ``ikc`` and ``vfc`` (and any soil,
slope, gain or speed) run side by side in one ``vmap`` batch of :func:`jaxtrack.experiment.run_variants`, with the
same PRNG key (common random numbers: both controllers see the same force-sensor noise draws).

**Build** (:func:`build_variant`): the plant is :func:`jaxtrack.plants.rover.default_params` on the ``terrain.soil``
preset with the [terrain] soil-parameter overrides (SI units, φ in degrees), ``terrain.slope_deg`` and the
[vehicle] values; ``vehicle.yaw_inertia`` defaults to m (L² + (2d)²)/12 of the config's values. The controllers'
nominal geometry (r, d, L, l₁, l₂ of eqs. 2–4) is the vehicle's. The VFC's two ADRC loops run at
``experiment.control_period`` (h; paper 0.01 s) with the ``controller.adrc`` preset: ``"tuned"`` is
:func:`jaxtrack.controllers.pdw.vfc_default_params` (linear bandwidth ESO at 40 rad/s, ``"pid"`` NLSEF, order 1),
``"paper"`` Section III-C literally (paper ESO gains, eq. 18 as printed, order 2, the paper's k_P, k_I, k_D; with
this plant's b0, which the paper does not give — an unstable loop, see :mod:`jaxtrack.controllers.adrc`); each
setting can be overridden on its own. The rover starts at rest at [initial] (heading ``initial.phi``, so
``phi = 0`` drives straight up a positive slope) with the PDW at its commanded zero (δ = ``vehicle.steer_offset``).
Parameter errors are reported under their config keys (``vehicle.mass``, ``terrain.slope_deg``, ...).

``initial.speed`` > 0 starts the rover rolling straight at that speed with every wheel at zero slip
(:func:`jaxtrack.plants.rover.rolling_state`); the bundled tasks do so, with no speed ramp, so that the paper's
constant-speed runs start at their speed. (They once had to: the plant's earlier linearly implicit step made the
wheel forces chatter by ±50 N when starting from rest on a slope, and blew up in Task 3 at 55 mm/s where the inner
front wheel's centre ran backwards; the backward-Euler step and the travel-direction contact of
:mod:`jaxtrack.plants.rover` removed both, and Task 3 now runs at Tasks 1–2's 55 mm/s. :func:`diverged` still flags
any blow-up.)

The ``*_whole_run`` maxima include the first ticks after the rolling start (Task 1: IKC 2.3 N, VFC 3.6 N; until
the zero-ramp command was fixed, a zero speed command at t = 0 braked every wheel for one tick, f_in ≈ 26 N).

**Metrics** (:func:`variant_metrics`), over the evaluation window t ∈ [``evaluation.settle_time``, duration) unless
named ``*_whole_run``; forces in N, torques in N m, speeds in m/s, rates in rad/s:

* ``f_in``, ``T_in``: {"max", "mean"} of |f_in|, |T_in|, eq. (21) with the objective 0, of the internal force and
  torque of eq. (4) between the PDW and the body, from the plant's true PDW forces (each tick's value averaged over
  its plant sub-steps). ``f_in_whole_run``, ``T_in_whole_run``: the same over the whole run (start-up and turn-in
  transients included). ``f_in_measured``, ``T_in_measured``: eq. (4) from the force sensor's readings (noise
  included), as the paper computes it; with 0.5 N sensor noise their floor is ≈ 0.4 N and ≈ 0.16 N m.
* ``drawbar_pull``, ``lateral_force``: {"max", "mean"} of the PDW's |F_DP| and |F_L| (true).
* ``slip``: mean slip ratio of the two front wheels as the plant computes it (:mod:`jaxtrack.plants.rover`):
  s = (rω − V)/max(|rω|, |V|, ε) with the wheels' actual ω and their centres' speed V along the travel, i.e. the
  driving form (rω − V)/(rω) of eq. (19) while rω ≥ V and the skidding form rω/V − 1 when the wheel is pushed (a
  steep descent); ``body_slip``: eq. (19) with the body, (v_d − v_r)/v_d, v_d the mean commanded body speed and v_r
  the mean forward speed of the body (the paper's measured v_r); ``mean_speed``: v_r.
* ``angular_velocity_error``: RMS of the body yaw rate minus the commanded ω_b (Task 3's e_ω; on straight tasks the
  yaw drift); ``yaw_rate_mean``: the mean yaw rate.
* ``unconverged_substeps``: the fraction of the run's plant sub-steps whose backward-Euler Newton solve stopped at
  its trip limit without converging (:attr:`jaxtrack.plants.rover.RoverOutput.unconverged`; the step is then the
  solve's best point, not the implicit step). Should be 0; where it is not, the other metrics carry that error.
* ``diverged``: non-finite or runaway state (:func:`diverged`, with speed and yaw-rate limits scaled to this rover);
  all other metrics are then null.

**Reductions** (:func:`reductions`, eq. 22 in percent, δ = 100 (ē_IKC − ē_VFC)/ē_IKC of the ``mean`` values): each
VFC variant is paired with the IKC variant of the same name with "vfc" replaced by "ikc" (else the only IKC
variant). ``metrics.json`` holds ``reductions`` {VFC_VARIANT: {"ikc": IKC_VARIANT, "f_in": δ, "T_in": δ}} and, at
its top level beside ``runs``, ``reduction_f_in`` and ``reduction_T_in`` of the variant named ``vfc`` (else the first
pair); null where a rollout diverged or there is no pair.
"""

from __future__ import annotations

import math
import re
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxtrack import engine
from jaxtrack import terramechanics as tm
from jaxtrack.errors import ConfigError, JaxtrackError, ParameterError

SOIL_KEYS = ("n", "k_c", "k_phi", "c", "K", "c1", "c2", "n1", "rear_ratio", "K_y")  # plus phi_deg
COMMAND_KEYS = ("speed", "ramp_time", "yaw_rate", "turn_start", "turn_end")
GEOMETRY_KEYS = ("wheel_radius", "half_track", "wheelbase", "caster_offset", "steer_axis_offset")
ADRC_PRESETS = {
    "tuned": dict(eso_gains="bandwidth", eso_bandwidth=None, nlsef_form="pid", order=1, nlsef_gains="tuned"),
    "paper": dict(eso_gains="paper", eso_bandwidth=None, nlsef_form="as_printed", order=2, nlsef_gains="paper"),
}
METRICS = ("f_in", "T_in", "f_in_whole_run", "T_in_whole_run", "f_in_measured", "T_in_measured", "drawbar_pull",
           "lateral_force", "slip", "body_slip", "mean_speed", "angular_velocity_error", "yaw_rate_mean",
           "unconverged_substeps")
SUMMARY_METRICS = ("f_in", "T_in", "f_in_whole_run", "T_in_whole_run", "slip", "body_slip", "mean_speed",
                   "angular_velocity_error", "unconverged_substeps", "diverged")

# Parameter-error prefixes of the library (rover, ikc, vfc validators) → config keys.
_RENAMES = (
    (r"^rover\.soil\.phi\b", "terrain.phi_deg (in rad here)"),
    (r"^rover\.soil\.", "terrain."),
    (r"^rover\.slope\b", "terrain.slope_deg"),
    (r"^rover_sensors\.", "sensors."),
    (r"^rover\.", "vehicle."),
    (r"^(?:ikc|vfc\.command)\.(" + "|".join(COMMAND_KEYS) + r")\b", r"reference.\1"),
    (r"^(?:ikc|vfc\.command)\.", "vehicle."),
    (r"^vfc\.", "controller: vfc."),
)


def _config_error(error: JaxtrackError, variant: str | None) -> ConfigError:
    message = str(error)
    for pattern, replacement in _RENAMES:
        message, count = re.subn(pattern, replacement, message)
        if count:
            break
    return ConfigError(message if variant in (None, "base") else f"variants.{variant}: {message}")


def soil_params(terrain: dict, dtype) -> tm.SoilParams:
    """The ``terrain.soil`` preset with the [terrain] overrides (SI, ``phi_deg`` in degrees)."""
    preset = tm.soil(terrain["soil"], dtype)
    overrides = {key: terrain[key] for key in SOIL_KEYS if terrain.get(key) is not None}
    if terrain.get("phi_deg") is not None:
        overrides["phi"] = math.radians(terrain["phi_deg"])
    return preset._replace(**{key: jnp.asarray(value, dtype) for key, value in overrides.items()})


def vfc_params(resolved: dict, dtype):
    """:class:`jaxtrack.controllers.pdw.VFCParams` of a resolved pdw config (module docstring)."""
    from jaxtrack.controllers import pdw

    exp, ctrl, vehicle, reference = resolved["experiment"], resolved["controller"], resolved["vehicle"], \
        resolved["reference"]
    settings = {key: ctrl[key] if ctrl[key] is not None else value for key, value in ADRC_PRESETS[ctrl["adrc"]].items()}
    if settings["eso_gains"] != "bandwidth" and int(settings["order"]) == 1:
        raise ConfigError(f"controller.eso_gains = {settings['eso_gains']!r}: defined for controller.order = 2 only "
                          "(order is 1); use 'bandwidth' for order 1")
    if settings["eso_gains"] == "bandwidth" and settings["eso_bandwidth"] is None:
        settings["eso_bandwidth"] = pdw.ESO_BANDWIDTH
    loops = {}
    for loop in ("drawbar_pull", "lateral_force"):
        values = dict(period=exp["control_period"], td_speed=ctrl["td_speed"], alpha1=ctrl["alpha1"],
                      alpha2=ctrl["alpha2"], control_limit=ctrl[f"{loop}_limit"])
        for gain in ("b0", "kp", "ki", "kd"):
            if ctrl[f"{loop}_{gain}"] is not None:
                values[gain] = ctrl[f"{loop}_{gain}"]
        loops[loop] = values
    return pdw.vfc_default_params(
        dtype,
        eso_gains_kind=settings["eso_gains"],
        eso_bandwidth=settings["eso_bandwidth"],
        nlsef_form=settings["nlsef_form"],
        order=int(settings["order"]),
        nlsef_gains=settings["nlsef_gains"],
        drawbar_pull=loops["drawbar_pull"],
        lateral_force=loops["lateral_force"],
        command={**{key: reference[key] for key in COMMAND_KEYS}, **{key: vehicle[key] for key in GEOMETRY_KEYS}},
        speed_feedforward=ctrl["speed_feedforward"],
        steer_feedforward=ctrl["steer_feedforward"],
        drawbar_pull_reference=ctrl["drawbar_pull_reference"],
        lateral_force_reference=ctrl["lateral_force_reference"],
    )


def build_variant(resolved: dict, num_steps: int, variant: str | None = None):
    """Closed loop, parameters and initial state of one resolved pdw variant (module docstring).

    Returns:
      :class:`jaxtrack.experiment.Built`.
    """
    from jaxtrack.controllers import pdw_switch
    from jaxtrack.experiment import Built
    from jaxtrack.plants import rover

    exp = resolved["experiment"]
    if resolved["evaluation"]["settle_time"] >= exp["duration"]:
        raise ConfigError(f"evaluation.settle_time = {resolved['evaluation']['settle_time']!r}: must be below "
                          f"experiment.duration ({exp['duration']!r} s)")
    dtype = jnp.float64 if exp["dtype"] == "float64" else jnp.float32
    vehicle = {key: value for key, value in resolved["vehicle"].items() if value is not None}
    if vehicle.get("yaw_inertia") is None:
        length, track = vehicle["wheelbase"], 2.0 * vehicle["half_track"]
        vehicle["yaw_inertia"] = vehicle["mass"] * (length**2 + track**2) / 12.0
    try:
        plant_params = rover.default_params(
            soil_params(resolved["terrain"], dtype), resolved["terrain"]["slope_deg"], dtype, **vehicle
        )
        sensor_params = rover.sensor_default_params(dtype, **resolved["sensors"])
        controller_params = pdw_switch.make_params(resolved["controller"]["method"], vfc_params(resolved, dtype))
    except ParameterError as error:
        raise _config_error(error, variant) from None
    loop = engine.ClosedLoop(
        rover.RoverVehicle(), rover.RoverSensors(), pdw_switch.SwitchedPDWController(),
        control_period=float(exp["control_period"]), substeps=int(exp["substeps"]),
    )
    init = resolved["initial"]
    pose = (init["x"], init["y"], init["phi"])
    start = rover.rolling_state(plant_params, init["speed"], pose, dtype) if init["speed"] > 0 else \
        rover.rest_state(pose, dtype)
    initial_state = start._replace(steer_angle=jnp.asarray(resolved["vehicle"]["steer_offset"], dtype))
    return Built(loop, engine.LoopParams(plant_params, sensor_params, controller_params), initial_state, num_steps)


SPEED_FLOOR, YAW_RATE_FLOOR = 1.0, 5.0  # [m/s], [rad/s]: the smallest runaway limits of diverged()


def diverged(records, variants: list[dict]) -> np.ndarray:
    """(V,) bool: :func:`jaxtrack.experiment.diverged`, or a body speed above max(1 m/s, 10 |reference.speed|) or a
    yaw rate above max(5 rad/s, 10 |reference.yaw_rate|): an order of magnitude beyond anything this rover can
    drive on soil, i.e. a numerical blow-up of the plant step (such as the one the earlier linearly implicit step
    had in Task 3 at 55 mm/s, with a wheel held near standstill in a tight turn)."""
    speed_limit = np.array([max(SPEED_FLOOR, 10.0 * abs(v["reference"]["speed"])) for v in variants])
    yaw_limit = np.array([max(YAW_RATE_FLOOR, 10.0 * abs(v["reference"]["yaw_rate"])) for v in variants])
    return runaway(records.plant, speed_limit, yaw_limit)


def runaway(plant_records, speed_limit, yaw_limit) -> np.ndarray:
    """(B,) bool: :func:`jaxtrack.experiment.diverged` of the plant records (B, N, ...), or a body speed above
    ``speed_limit`` [m/s] or a yaw rate above ``yaw_limit`` [rad/s] (scalars or (B,)) anywhere in the rollout."""
    from jaxtrack.experiment import diverged as generic

    flags = np.asarray(generic(plant_records))
    velocity = np.asarray(plant_records.body_velocity, np.float64)
    with np.errstate(invalid="ignore"):
        speed = np.nanmax(np.abs(velocity[..., :2]), axis=(-1, -2))
        yaw_rate = np.nanmax(np.abs(velocity[..., 2]), axis=-1)
    return flags | (speed > speed_limit) | (yaw_rate > yaw_limit)


def _abs_stats(values) -> dict:
    magnitude = np.abs(np.asarray(values, np.float64))
    return {"max": float(np.max(magnitude)), "mean": float(np.mean(magnitude))}


def variant_metrics(records, index: int, resolved: dict, is_diverged: bool) -> dict:
    """Metrics of one pdw variant (module docstring); ``None`` values where the rollout diverged."""
    if is_diverged:
        return {**{key: None for key in METRICS}, "diverged": True}
    start = int(round(resolved["evaluation"]["settle_time"] / resolved["experiment"]["control_period"]))
    window = slice(start, None)
    output, info = records.output, records.info
    internal_force = np.asarray(output.internal_force[index], np.float64)
    internal_torque = np.asarray(output.internal_torque[index], np.float64)
    velocity = np.asarray(records.plant.body_velocity[index], np.float64)[window]
    reference = np.asarray(info.body_reference[index], np.float64)[window]
    commanded_speed = float(np.mean(reference[:, 0]))
    mean_speed = float(np.mean(velocity[:, 0]))
    return {
        "f_in": _abs_stats(internal_force[window]),
        "T_in": _abs_stats(internal_torque[window]),
        "f_in_whole_run": _abs_stats(internal_force),
        "T_in_whole_run": _abs_stats(internal_torque),
        "f_in_measured": _abs_stats(np.asarray(info.internal_force[index])[window]),
        "T_in_measured": _abs_stats(np.asarray(info.internal_torque[index])[window]),
        "drawbar_pull": _abs_stats(np.asarray(output.drawbar_pull[index, :, 2])[window]),
        "lateral_force": _abs_stats(np.asarray(output.lateral_force[index, :, 2])[window]),
        "slip": float(np.mean(np.asarray(output.slip[index], np.float64)[window, :2])),
        "body_slip": (commanded_speed - mean_speed) / commanded_speed if commanded_speed != 0.0 else None,
        "mean_speed": mean_speed,
        "angular_velocity_error": float(np.sqrt(np.mean((velocity[:, 2] - reference[:, 1]) ** 2))),
        "yaw_rate_mean": float(np.mean(velocity[:, 2])),
        "unconverged_substeps": float(np.mean(np.asarray(output.unconverged[index], np.float64))),
        "diverged": False,
    }


def _reduction(ikc: dict, vfc: dict, metric: str) -> float | None:
    """Eq. (22) in percent of the mean absolute values; None when diverged or IKC's mean is 0."""
    if ikc["diverged"] or vfc["diverged"] or ikc[metric]["mean"] == 0.0:
        return None
    return 100.0 * (ikc[metric]["mean"] - vfc[metric]["mean"]) / ikc[metric]["mean"]


def reductions(runs: dict, variants: dict) -> dict[str, Any]:
    """``reductions``, ``reduction_f_in`` and ``reduction_T_in`` of a pdw run (module docstring)."""
    methods = {name: variants[name]["controller"]["method"] for name in runs}
    ikc_names = [name for name, method in methods.items() if method == "ikc"]
    pairs = {}
    for name, method in methods.items():
        if method != "vfc":
            continue
        partner = name.replace("vfc", "ikc")
        if partner not in ikc_names:
            partner = ikc_names[0] if len(ikc_names) == 1 else None
        if partner is None:
            continue
        pairs[name] = {
            "ikc": partner,
            "f_in": _reduction(runs[partner], runs[name], "f_in"),
            "T_in": _reduction(runs[partner], runs[name], "T_in"),
        }
    headline = pairs.get("vfc") or next(iter(pairs.values()), None)
    return {
        "reduction_f_in": headline["f_in"] if headline else None,
        "reduction_T_in": headline["T_in"] if headline else None,
        "reductions": pairs,
    }


def arrays(records, index: int, name: str) -> dict[str, np.ndarray]:
    """The trajectories of variant ``index`` for ``trajectories.npz`` (keys ``NAME/...``; SI units, body/wheel
    frames of :mod:`jaxtrack.plants.rover`; ``*_measured`` from the force sensor)."""
    plant, output, info, control = records.plant, records.output, records.info, records.control
    fields = {
        "pose": plant.pose, "body_velocity": plant.body_velocity, "wheel_speed": plant.wheel_speed,
        "steer_angle": plant.steer_angle, "wheel_speed_command": control.wheel_speed,
        "steer_command": control.steer_angle, "drawbar_pull": output.drawbar_pull,
        "lateral_force": output.lateral_force, "slip": output.slip, "sinkage": output.sinkage, "load": output.load,
        "internal_force": output.internal_force, "internal_torque": output.internal_torque,
        "drawbar_pull_measured": info.drawbar_pull, "lateral_force_measured": info.lateral_force,
        "internal_force_measured": info.internal_force, "internal_torque_measured": info.internal_torque,
        "body_reference": info.body_reference,
    }
    return {f"{name}/{key}": np.asarray(value[index]) for key, value in fields.items()}
