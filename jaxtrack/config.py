"""Experiment configs: a typed schema with units and ranges, TOML loading, ``--set`` overrides and variants.

A config is one TOML file with the sections of :func:`schema` for its ``controller.kind``. Every kind has
[experiment] (horizon, sample time, dtype, seed), [initial] and [output], plus its own vehicle, ground, sensor and
controller sections:

* ``crawler_velocity`` and ``position`` (the tracked vehicle of paper 1, :data:`TRACKED_SCHEMA`): [vehicle],
  [terrain] (``surface`` preset and traction coefficients), [sensors] (encoders, IMU, camera), [controller] and
  [reference] (crawler_velocity) or [trajectory] (position);
* ``pdw`` (the three-wheeled rover with a pseudo-driven wheel of paper 2, :data:`ROVER_SCHEMA`): [vehicle] (rover
  geometry, mass, motors, steering servo), [terrain] (``soil`` preset of :data:`jaxtrack.terramechanics.SOILS`,
  ``slope_deg`` and optional soil-parameter overrides), [sensors] (PDW force sensor), [controller] (``method`` =
  ikc or vfc, the ADRC preset and gains), [reference] (body speed and yaw rate) and [evaluation] (the metrics
  window); its [experiment] defaults to the paper's h = 0.01 s.

Every value has a type, a unit and an allowed range (or set of choices); unknown keys and out-of-range values raise
:class:`~jaxtrack.errors.ConfigError` with a one-line message naming the key and the allowed range. Missing keys
take their defaults; a default of ``None`` means "taken from elsewhere" (the tracked terrain coefficients default to
the chosen surface preset, the rover's soil parameters to the chosen soil preset, the VFC's ADRC settings to the
``controller.adrc`` preset).

Variants: ``[variants.NAME]`` tables hold overrides (nested tables or dotted keys, e.g.
``[variants.concrete.terrain] surface = "concrete"``) applied on top of the base config; all variants of a run share
the ``experiment`` section (horizon, sample time, dtype, seed) so that they can run side by side as one batch.
Without a ``[variants]`` table the run has one variant, ``base``.

``--set section.key=value`` overrides any value of the base config (``variants.NAME.section.key=value`` one of a
variant); the value is parsed as a TOML value, and taken as a plain string if it does not parse (so
``--set terrain.surface=loose_sand`` needs no quotes).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from jaxtrack.errors import ConfigError
from jaxtrack.terrain import SURFACES
from jaxtrack.terramechanics import SOIL_RANGES, SOILS


@dataclass(frozen=True)
class Field:
    """One config value: ``kind`` in {"float", "int", "str", "bool"}, default, unit, range or choices, help."""

    kind: str
    default: Any
    unit: str = ""
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    help: str = ""
    length: int | None = None  # for kind "floats": the required number of elements

    def describe_range(self) -> str:
        if self.kind == "floats":
            unit = f" {self.unit}" if self.unit else ""
            return f"{self.length} numbers, each in [{self.low:g}, {self.high:g}]{unit}"
        if self.choices is not None:
            return "one of " + ", ".join(self.choices)
        if self.kind == "bool":
            return "true or false"
        if self.kind == "str":
            return "any string"
        unit = f" {self.unit}" if self.unit else ""
        return f"[{self.low:g}, {self.high:g}]{unit}"


# The position controller's velocity fusion (:func:`jaxtrack.controllers.position.fuse_velocity`) has the
# characteristic polynomial z² − (2 − 2x − x²) z + (1 − 2x), x = g_v T: stable (Jury) for 0 < x < 2(√2 − 1).
FUSION_STABILITY_LIMIT = 2.0 * (2.0**0.5 - 1.0)


def _f(default, unit, low, high, help=""):
    return Field("float", default, unit, low, high, None, help)


def _floats(default, unit, low, high, help=""):
    return Field("floats", tuple(default), unit, low, high, None, help, len(default))


def _bool(default, help=""):
    return Field("bool", default, help=help)


def _choice(default, choices, help=""):
    return Field("str", default, choices=tuple(choices), help=help)


def _experiment_section(control_period: float, substeps: int, period_help: str, substeps_help: str) -> dict:
    return {
        "name": Field("str", "experiment", help="name recorded in metrics.json"),
        "description": Field("str", "", help="free text"),
        "duration": _f(10.0, "s", 1e-3, 3600.0, "simulated time"),
        "control_period": _f(control_period, "s", 1e-5, 1.0, period_help),
        "substeps": Field("int", substeps, "", 1, 1000, None, substeps_help),
        "dtype": Field("str", "float32", choices=("float32", "float64"), help="floating-point precision"),
        "seed": Field("int", 0, "", 0, 2**31 - 1, None, "PRNG seed of the rollout key"),
    }


CONTROLLER_KINDS = ("crawler_velocity", "position", "pdw")

# The sections every kind has unless it replaces them (the pdw kind has its own [experiment] defaults).
COMMON_SCHEMA: dict[str, dict[str, Field]] = {
    "experiment": _experiment_section(0.003, 6, "controller sample time T (paper 1: 3 ms)",
                                      "plant sub-steps per control period"),
}

# The tracked vehicle of paper 1 (kinds crawler_velocity and position).
TRACKED_SCHEMA: dict[str, dict[str, Field]] = {
    "vehicle": {
        "mass": _f(5.3, "kg", 1e-3, 1e5, "m (Table 2)"),
        "tread": _f(0.24, "m", 1e-3, 10.0, "W, crawler centreline distance (Table 2)"),
        "sprocket_radius": _f(0.05, "m", 1e-4, 2.0, "R (Table 2)"),
        "motor_inertia": _f(3.1e-6, "kg m^2", 1e-12, 10.0, "J_m, motor-shaft conversion inertia (Table 2)"),
        "yaw_inertia": _f(None, "kg m^2", 1e-9, 1e6, "J_v; default m (L^2 + W^2)/12"),
        "contact_length": _f(0.25, "m", 1e-3, 10.0, "L, track contact length"),
        "torque_limit": _f(1.0, "N m", 1e-6, 1e5, "current limit of the sprocket torque"),
        "stall_torque": _f(3.0, "N m", 1e-6, 1e6, "voltage-limited stall torque (DC-motor torque-speed line)"),
        "no_load_speed": _f(1.5, "m/s", 1e-3, 1e3, "crawler speed at which the motor torque falls to zero"),
        "gravity": _f(9.81, "m/s^2", 0.0, 100.0, "g"),
        "slip_velocity_floor": _f(0.01, "m/s", 1e-6, 1.0, "floor of the slip-ratio denominator"),
        "sliding_velocity_scale": _f(0.01, "m/s", 1e-6, 1.0, "tanh regularisation of Coulomb signs"),
        "lateral_quadrature_nodes": Field("int", 8, "", 2, 256, None, "Gauss-Legendre nodes of the skid resistance "
                                          "(8: 0.25 % at 0.3 rad/s turns, 6 % at 1 rad/s; 32: 1e-4 at 1 rad/s)"),
    },
    "terrain": {
        "surface": Field("str", "loose_sand", choices=tuple(sorted(SURFACES)), help="ground preset"),
        "friction": _f(None, "", 0.0, 3.0, "mu; default from the surface preset"),
        "shear_modulus": _f(None, "m", 1e-5, 1.0, "K; default from the surface preset"),
        "lateral_friction": _f(None, "", 0.0, 3.0, "mu_t; default from the surface preset"),
        "rolling_resistance": _f(None, "", 0.0, 1.0, "f_r; default from the surface preset"),
    },
    "sensors": {
        "counts_per_rev": _f(3072.0, "counts/rev", 1.0, 1e9, "encoder resolution (Table 2)"),
        "gyro_noise_std": _f(0.005, "rad/s", 0.0, 10.0),
        "gyro_bias_std": _f(0.002, "rad/s", 0.0, 10.0),
        "accel_noise_std": _f(0.02, "m/s^2", 0.0, 100.0),
        "accel_bias_std": _f(0.02, "m/s^2", 0.0, 100.0),
        "camera_rate": _f(60.0, "Hz", 1e-3, 1e4, "camera frame rate (Table 2)"),
        "camera_noise_std": _f(0.002, "m", 0.0, 10.0),
        "gyro_calibration_samples": _f(500.0, "samples", 1.0, 1e9, "gyro samples averaged at standstill before the run"),
    },
}

# The three-wheeled rover of paper 2 (kind pdw). Defaults are those of jaxtrack.plants.rover.default_params and
# jaxtrack.controllers.pdw (tests/test_pdw_tasks.py pins the equality); ranges those of their validators, so that a
# value out of range is named here by its config key. Soil parameters default to the terrain.soil preset.
_SOIL_LIMITS = {name: (float(low), float(high)) for name, (low, high) in SOIL_RANGES.items()}
ROVER_SCHEMA: dict[str, dict[str, Field]] = {
    "experiment": _experiment_section(0.01, 2, "controller and ADRC sample time h (paper 2: 0.01 s)",
                                      "plant sub-steps per control period (2: 5 ms, the stepper is L-stable)"),
    "vehicle": {
        "mass": _f(35.0, "kg", 1e-2, 1e5, "m (not in the paper; jaxtrack.plants.rover); sets the wheel loads"),
        "wheel_radius": _f(0.14, "m", 1e-3, 2.0, "r of every wheel (paper: 140 mm)"),
        "wheel_width": _f(0.165, "m", 1e-3, 2.0, "b (not in the paper: the wider HIT test wheel)"),
        "half_track": _f(0.25, "m", 1e-3, 10.0, "d, centre to each front wheel (paper: 250 mm)"),
        "wheelbase": _f(0.446, "m", 1e-3, 20.0, "L, front axle to PDW centre (paper: 446 mm)"),
        "caster_offset": _f(0.03116, "m", 0.0, 5.0, "l1, steering axis to PDW centre (paper: 31.16 mm)"),
        "steer_axis_offset": _f(0.36461, "m", 0.0, 20.0, "l2, centre of mass to steering axis (paper: 364.61 mm)"),
        "yaw_inertia": _f(None, "kg m^2", 1e-6, 1e6, "I_z; default m (L^2 + (2d)^2)/12"),
        "cg_height": _f(0.20, "m", 0.0, 10.0, "centre-of-mass height above the ground (static load transfer)"),
        "wheel_inertia": _f(0.05, "kg m^2", 1e-6, 1e3, "I_w, wheel spin inertia with gear train"),
        "motor_kp": _f(50.0, "N m s/rad", 0.0, 1e6, "K_p of each wheel's speed loop"),
        "motor_ki": _f(2500.0, "N m/rad", 0.0, 1e8, "K_i of each wheel's speed loop"),
        "motor_torque_limit": _f(30.0, "N m", 1e-6, 1e5, "motor torque saturation"),
        "steer_time_constant": _f(0.05, "s", 1e-4, 10.0, "tau_delta of the PDW steering servo"),
        "steer_rate_limit": _f(0.5, "rad/s", 1e-4, 100.0, "steering servo rate limit"),
        "steer_limit": _f(1.4, "rad", 0.0, 1.5707963267948966, "|steering command| limit"),
        "steer_offset": _f(0.0, "rad", -0.5, 0.5, "zero error of the steering (the servo holds command + offset)"),
        "gravity": _f(9.81, "m/s^2", 0.1, 100.0, "g"),
        "slip_velocity_floor": _f(5e-3, "m/s", 1e-7, 1.0, "epsilon of the slip and slip-angle denominators"),
        "rest_velocity_scale": _f(2e-3, "m/s", 1e-7, 1.0, "v_s, the travel-direction blend width tanh(V_x/v_s) of the wheel model"),
        "lateral_relaxation_length": _f(0.0, "m", 0.0, 1.0, "sigma, rim travel over which each wheel's lateral slip "
                                        "follows its steady value (0: the paper's steady-state wheel; about half "
                                        "the contact arc, 0.01-0.045 m here, for transient lateral shear)"),
    },
    "terrain": {
        "soil": _choice("hit_lss1", sorted(SOILS), "soil preset (jaxtrack.terramechanics.SOILS) under all wheels"),
        "slope_deg": _f(0.0, "deg", -35.0, 35.0, "ground inclination; > 0: heading initial.phi = 0 climbs, "
                        "< 0: it descends"),
        "n": _f(None, "", *_SOIL_LIMITS["n"], "sinkage exponent n0; default from the soil preset"),
        "k_c": _f(None, "N/m^(n+1)", *_SOIL_LIMITS["k_c"], "cohesive modulus; default from the soil preset"),
        "k_phi": _f(None, "N/m^(n+2)", *_SOIL_LIMITS["k_phi"], "frictional modulus; default from the soil preset"),
        "c": _f(None, "Pa", *_SOIL_LIMITS["c"], "cohesion; default from the soil preset"),
        "phi_deg": _f(None, "deg", 0.0, 70.0, "internal friction angle; default from the soil preset"),
        "K": _f(None, "m", *_SOIL_LIMITS["K"], "shear deformation modulus; default from the soil preset"),
        "c1": _f(None, "", *_SOIL_LIMITS["c1"], "theta_m = (c1 + c2 s) theta_1; default from the soil preset"),
        "c2": _f(None, "", *_SOIL_LIMITS["c2"], "default from the soil preset"),
        "n1": _f(None, "", *_SOIL_LIMITS["n1"], "slip dependence n = n0 + n1 |s|; default from the soil preset"),
        "rear_ratio": _f(None, "", *_SOIL_LIMITS["rear_ratio"], "exit angle by rear-sinkage ratio (0: theta_2 = 0)"),
        "K_y": _f(None, "m", *_SOIL_LIMITS["K_y"], "lateral shear modulus (0: equal to K)"),
    },
    "sensors": {
        "force_noise_std": _f(0.5, "N", 0.0, 1e4, "white noise per sample on the PDW's F_DP and F_L"),
        "force_bias_std": _f(0.0, "N", 0.0, 1e4, "std of a constant per-rollout bias per axis"),
    },
    "controller": {
        "kind": _choice("pdw", CONTROLLER_KINDS, "controller family"),
        "method": _choice("vfc", ("ikc", "vfc"), "PDW control: inverse kinematics (eqs. 1-3) or velocity "
                          "following (two ADRC loops); variants may differ"),
        "adrc": _choice("tuned", ("tuned", "paper"), "ADRC preset of the VFC loops: 'tuned' (jaxtrack.controllers."
                        "pdw defaults) or 'paper' (Section III-C: paper ESO gains, eq. 18 as printed, order 2, "
                        "paper NLSEF gains)"),
        "eso_gains": Field("str", None, choices=("bandwidth", "paper", "han"), help="ESO gain set; default from "
                           "the preset (tuned: bandwidth, paper: paper)"),
        "eso_bandwidth": _f(None, "rad/s", 1e-3, 1e5, "omega_0 of the bandwidth gains; default 40 (tuned)"),
        "nlsef_form": Field("str", None, choices=("pid", "as_printed", "fal_pd"), help="NLSEF form; default from "
                            "the preset (tuned: pid, paper: as_printed)"),
        "order": Field("int", None, "", 1, 2, None, "ADRC plant order; default from the preset (tuned 1, paper 2)"),
        "nlsef_gains": Field("str", None, choices=("tuned", "paper"), help="NLSEF gain set; default from the "
                             "preset"),
        "td_speed": _f(50.0, "N/s^2", 1e-6, 1e9, "r0 of the tracking differentiators (paper: 50)"),
        "alpha1": _f(0.75, "", 0.0, 2.0, "NLSEF fal exponent on e1 (paper: 0.75)"),
        "alpha2": _f(0.67, "", 0.0, 2.0, "NLSEF fal exponent on e2 (paper: 0.67)"),
        "drawbar_pull_b0": _f(None, "N/s per rad/s", 1e-6, 1e12, "input gain of the F_DP loop; default "
                              "jaxtrack.controllers.pdw.DRAWBAR_PULL_B0"),
        "drawbar_pull_kp": _f(None, "", 0.0, 1e9, "k_P of the F_DP loop; default from nlsef_gains"),
        "drawbar_pull_ki": _f(None, "", 0.0, 1e9, "k_I of the F_DP loop; default from nlsef_gains"),
        "drawbar_pull_kd": _f(None, "", 0.0, 1e9, "k_D of the F_DP loop; default from nlsef_gains"),
        "drawbar_pull_limit": _f(3.0, "rad/s", 1e-9, 1e6, "limit of the PDW wheel-speed correction"),
        "lateral_force_b0": _f(None, "N/s per rad", 1e-6, 1e12, "input gain of the F_L loop; default "
                               "jaxtrack.controllers.pdw.LATERAL_FORCE_B0"),
        "lateral_force_kp": _f(None, "", 0.0, 1e9, "k_P of the F_L loop; default from nlsef_gains"),
        "lateral_force_ki": _f(None, "", 0.0, 1e9, "k_I of the F_L loop; default from nlsef_gains"),
        "lateral_force_kd": _f(None, "", 0.0, 1e9, "k_D of the F_L loop; default from nlsef_gains"),
        "lateral_force_limit": _f(0.8, "rad", 1e-9, 1e6, "limit of the steering-angle correction"),
        "speed_feedforward": _f(1.0, "", 0.0, 10.0, "k_v, weight of the IKC wheel speed in the VFC command"),
        "steer_feedforward": _f(1.0, "", 0.0, 10.0, "k_delta, weight of the IKC steering angle in the VFC command"),
        "drawbar_pull_reference": _f(0.0, "N", -1e4, 1e4, "F_DP reference (paper: 0)"),
        "lateral_force_reference": _f(0.0, "N", -1e4, 1e4, "F_L reference (paper: 0)"),
    },
    "reference": {
        "speed": _f(0.055, "m/s", -5.0, 5.0, "body speed v_b (paper: 55 mm/s)"),
        "ramp_time": _f(1.0, "s", 0.0, 1e4, "time to reach the speed from rest"),
        "yaw_rate": _f(0.0, "rad/s", -5.0, 5.0, "body yaw rate omega_b during the turn (paper Task 3: 0.2)"),
        "turn_start": _f(0.0, "s", 0.0, 1e6),
        "turn_end": _f(1e6, "s", 0.0, 1e6),
    },
    "evaluation": {
        "settle_time": _f(4.0, "s", 0.0, 3600.0, "metrics f_in, T_in, slip, ... are taken over [settle_time, "
                          "duration) (after the start-up transient); *_whole_run over the whole run"),
    },
}

KIND_SCHEMAS: dict[str, dict[str, dict[str, Field]]] = {}
KIND_SCHEMAS["crawler_velocity"] = {
    **copy.deepcopy(TRACKED_SCHEMA),
    "controller": {
        "kind": _choice("crawler_velocity", CONTROLLER_KINDS, "controller family"),
        "kp": _f(2.0, "N m s/m", 0.0, 1e4, "crawler speed P gain"),
        "ki": _f(20.0, "N m/m", 0.0, 1e6, "crawler speed I gain"),
        "torque_limit": _f(1.0, "N m", 1e-6, 1e5, "controller output saturation"),
        "speed_filter_cutoff": _f(50.0, "rad/s", 1e-3, 1e6, "low-pass cutoff of the encoder speed"),
    },
    "reference": {
        "speed": _f(0.2, "m/s", -10.0, 10.0, "cruise body speed"),
        "ramp_time": _f(1.0, "s", 0.0, 1e4, "time to reach the cruise speed"),
        "yaw_rate": _f(0.5, "rad/s", -10.0, 10.0, "yaw rate during the turn"),
        "turn_start": _f(4.0, "s", 0.0, 1e5),
        "turn_end": _f(7.0, "s", 0.0, 1e5),
    },
}
KIND_SCHEMAS["position"] = {
    **copy.deepcopy(TRACKED_SCHEMA),
    "controller": {
        "kind": _choice("position", CONTROLLER_KINDS, "controller family"),
        "position_p": _floats((100.0, 100.0, 0.0), "1/s^2", 0.0, 1e5, "K_pp for (x, y, phi), Table 4"),
        "position_d": _floats((20.0, 20.0, 0.0), "1/s", 0.0, 1e4, "K_pd for (x, y, phi), Table 4"),
        "force_p": _f(0.2, "", 0.0, 100.0, "K_fp, force P gain"),
        "force_i": _f(500.0, "1/s", 0.0, 1e5, "K_fi, force I gain"),
        "dob_cutoff": _f(188.4, "rad/s", 1e-2, 1e5, "motor DOB cutoff"),
        "dfob_cutoff": _f(188.4, "rad/s", 1e-2, 1e5, "DFOB cutoff g_DF"),
        "wob_cutoff": _f(31.4, "rad/s", 1e-2, 1e5, "WOB cutoff g_W"),
        "velocity_filter_cutoff": _f(188.4, "rad/s", 1e-2, 1e5, "low-pass of the encoder motor velocity"),
        "vtvc": _bool(True, "virtual-turning velocity control on"),
        "vtvc_gain": _f(0.1, "", 0.0, 1e3, "K_vt"),
        "velocity_p": _f(1.0, "1/s", 0.0, 1e4, "K_vp"),
        "vtvc_limit": _f(10.0, "rad/s", 0.0, 1e3, "limit of the virtual-turning velocity"),
        "vtvc_speed_floor": _f(0.02, "m/s", 1e-6, 10.0, "regularisation of 1/v_x in eq. 30"),
        "turning_rate_floor": _f(0.3, "rad/s", 1e-6, 10.0, "regularisation of 1/phi_dot in eqs. 16-17"),
        "velocity_fusion_cutoff": _f(20.0, "rad/s", 1e-3, 1e5, "g_v of the TVNN-accelerometer complementary filter "
                                     "(not in the paper; 1/(2 T) = raw TVNN; stable only below 2(sqrt 2 - 1)/T, "
                                     "276 rad/s at T = 3 ms)"),
        "traction_limit": _f(10.0, "N", 1e-3, 1e5, "largest driving force per crawler asked of the ground "
                             "(not in the paper; large = torque limit only)"),
        "wob_compensation": _bool(True, "feed back the WOB's translational disturbance (eq. 34)"),
        "wob_yaw_compensation": _bool(False, "also compensate the WOB's yaw disturbance (not in the paper)"),
        "dob_compensation": _bool(False, "add the motor DOB estimate to the motor torque (off: with this force loop "
                                   "it is positive feedback, controllers/position.py step 12)"),
        "distribution": _choice("itc", ("itc", "matrix_d"), "driving-force distribution"),
        "matrix_d_form": _choice("as_printed", ("as_printed", "consistent"), "matrix D of eq. 38 as printed "
                                 "(J^-1 M_n / R, the paper's baseline) or in the consistent order M_n J^-1 / R"),
        "observer_method": _choice("tustin", ("tustin", "backward_euler", "zoh"), "discretisation of DOB/DFOB/WOB"),
        "tvnn_symmetry": _choice("mirror_odd", ("none", "mirror_odd"), "TVNN as trained, or averaged over the plant's "
                                 "left-right mirror and reversal (observers/tvnn.py apply_symmetric)"),
        "velocity_source": _choice("tvnn", ("tvnn", "encoder"), "translational velocity estimate"),
        "tvnn_checkpoint": Field("str", "auto", help="TVNN checkpoint directory (relative to the config file's folder "
                                 "or absolute; 'auto': the shipped network of the terrain.surface preset's ground "
                                 "class; 'tvnn': the network fitted over all presets)"),
        "torque_limit": _f(1.0, "N m", 1e-6, 1e5, "sprocket torque saturation"),
        "yaw_inertia": _f(2.0, "kg m^2", 1e-9, 1e6, "nominal (virtual) J_v of the distribution, eq. 20; the paper "
                          "gives none (the physical value is 0.053)"),
    },
    "trajectory": {
        "name": _choice("circle", ("turning", "linear", "quadratic", "circle"), "position command (Table 5, Sec. V)"),
        "heading_from_path": _bool(False, "command the path tangent as heading"),
        "start_at_command": _bool(True, "start at x^cmd(0) with the path heading (else at [initial])"),
    },
}

KIND_SCHEMAS["pdw"] = copy.deepcopy(ROVER_SCHEMA)

for _kind_schema in KIND_SCHEMAS.values():
    _kind_schema.update(
        {
            "initial": {
                "x": _f(0.0, "m", -1e4, 1e4),
                "y": _f(0.0, "m", -1e4, 1e4),
                "phi": _f(0.0, "rad", -100.0, 100.0),
            },
            "output": {
                "figures": _bool(True, "write matplotlib figures"),
            },
        }
    )


KIND_SCHEMAS["pdw"]["initial"]["phi"] = _f(0.0, "rad", -100.0, 100.0, "heading; 0 drives straight up a positive "
                                            "terrain.slope_deg")
KIND_SCHEMAS["pdw"]["initial"]["speed"] = _f(0.0, "m/s", 0.0, 5.0, "start rolling straight at this speed with every "
                                              "wheel at zero slip (0: at rest)")


def schema(kind: str) -> dict[str, dict[str, Field]]:
    """The full schema of configs whose ``controller.kind`` is ``kind``."""
    if kind not in KIND_SCHEMAS:
        raise ConfigError(f"controller.kind = {kind!r}: allowed values are {', '.join(CONTROLLER_KINDS)}")
    return {**COMMON_SCHEMA, **KIND_SCHEMAS[kind]}


SCHEMA = schema("crawler_velocity")

STATIC_SECTIONS = ("experiment", "output")
STATIC_KEYS = ("controller.kind", "controller.observer_method", "controller.tvnn_symmetry", "trajectory.start_at_command",
               "trajectory.name", "vehicle.lateral_quadrature_nodes")


def _schema_field(section: str, key: str, table: dict) -> Field:
    if section not in table:
        raise ConfigError(f"unknown section {section!r}; allowed: {', '.join(table)}, variants")
    fields = table[section]
    if key not in fields:
        raise ConfigError(f"unknown key '{section}.{key}'; allowed in [{section}]: {', '.join(fields)}")
    return fields[key]


def _check_value(path: str, field: Field, value: Any) -> Any:
    if field.kind == "floats":
        if not isinstance(value, (list, tuple)) or len(value) != field.length:
            raise ConfigError(f"{path} = {value!r}: expected {field.describe_range()}")
        items = []
        for item in value:
            if isinstance(item, bool) or not isinstance(item, (int, float)) or not math.isfinite(item):
                raise ConfigError(f"{path} = {value!r}: expected {field.describe_range()}")
            if item < field.low or item > field.high:
                raise ConfigError(f"{path} = {value!r}: element {item!r} outside {field.describe_range()}")
            items.append(float(item))
        return tuple(items)
    if field.kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{path} = {value!r}: expected true or false")
        return value
    if field.kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{path} = {value!r}: expected a string ({field.describe_range()})")
        if field.choices is not None and value not in field.choices:
            raise ConfigError(f"{path} = {value!r}: allowed values are {', '.join(field.choices)}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{path} = {value!r}: expected a number in {field.describe_range()}")
    if field.kind == "int":
        if isinstance(value, float):
            if not value.is_integer():
                raise ConfigError(f"{path} = {value!r}: expected an integer in {field.describe_range()}")
            value = int(value)
    else:
        value = float(value)
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{path} = {value!r}: must be finite, allowed range {field.describe_range()}")
    if value < field.low or value > field.high:
        raise ConfigError(f"{path} = {value!r}: outside the allowed range {field.describe_range()}")
    return value


def _flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    flat = {}
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, path + "."))
        else:
            flat[path] = value
    return flat


def _apply(resolved: dict, path: str, value: Any, table: dict) -> None:
    parts = path.split(".")
    if len(parts) != 2:
        raise ConfigError(f"key {path!r}: expected 'section.key'")
    section, key = parts
    field = _schema_field(section, key, table)
    resolved[section][key] = _check_value(path, field, value)


def defaults(kind: str = "crawler_velocity") -> dict[str, dict[str, Any]]:
    """The schema's default values, section by section, for controller ``kind``."""
    return {section: {key: f.default for key, f in fields.items()} for section, fields in schema(kind).items()}


def _unquoted_key(path: str) -> str:
    """A TOML dotted key with its quoted parts unquoted: ``variants."concrete".terrain.surface`` ->
    ``variants.concrete.terrain.surface``, ``parameters."terrain.friction".high`` -> ``parameters.terrain.friction.high``
    (the keys as a config file may spell them); a path TOML does not read as a key is returned as it is."""
    try:
        table = tomllib.loads(f"{path} = 0")
    except tomllib.TOMLDecodeError:
        return path
    parts = []
    while isinstance(table, dict) and len(table) == 1:
        (key, table), = table.items()
        parts.append(key)
    return ".".join(parts)


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``section.key=value`` (value as TOML, else as a plain string; the key may quote its parts as TOML
    does, ``"section".key``)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    path, raw = text.split("=", 1)
    path, raw = _unquoted_key(path.strip()), raw.strip()
    if not path:
        raise ConfigError(f"--set {text!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return path, value


@dataclass(frozen=True)
class Config:
    """A resolved config: the base sections and one resolved section dict per variant (ordered)."""

    base: dict
    variants: dict[str, dict]
    source: str

    @property
    def experiment(self) -> dict:
        return self.base["experiment"]

    def as_dict(self) -> dict:
        """Plain-data form: the base sections plus ``variants`` as their (flattened) overrides."""
        data = copy.deepcopy(self.base)
        data["variants"] = {
            name: {k: v for k, v in _flatten(resolved).items() if _flatten(self.base).get(k) != v}
            for name, resolved in self.variants.items()
        }
        return data

    def sha256(self) -> str:
        """SHA-256 of the canonical JSON of the resolved config (all variants), the config's identity."""
        canonical = json.dumps({"base": self.base, "variants": self.variants}, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()


def resolve(data: dict, overrides: list[str] | tuple[str, ...] = (), source: str = "<dict>") -> Config:
    """Validate raw config data (as parsed from TOML) plus ``--set`` overrides into a :class:`Config`."""
    if not isinstance(data, dict):
        raise ConfigError("config: expected a table of sections")
    data = copy.deepcopy(data)
    variant_tables = data.pop("variants", {})
    if not isinstance(variant_tables, dict):
        raise ConfigError("variants: expected a table of named variant tables")
    controller_table = data.get("controller", {})
    kind = controller_table.get("kind", "crawler_velocity") if isinstance(controller_table, dict) else None
    parsed_overrides = [parse_override(text) for text in overrides]
    for path, value in parsed_overrides:
        if path == "controller.kind":
            kind = value
    if not isinstance(kind, str):
        raise ConfigError(f"controller.kind = {kind!r}: allowed values are {', '.join(CONTROLLER_KINDS)}")
    table_schema = schema(kind)
    base = defaults(kind)
    for section, table in data.items():
        if section not in table_schema:
            raise ConfigError(f"unknown section {section!r}; allowed: {', '.join(table_schema)}, variants")
        if not isinstance(table, dict):
            raise ConfigError(f"[{section}]: expected a table, got {table!r}")
        for path, value in _flatten(table, section + ".").items():
            _apply(base, path, value, table_schema)
    variant_overrides: dict[str, dict[str, Any]] = {}
    for name, table in variant_tables.items():
        if not isinstance(table, dict):
            raise ConfigError(f"variants.{name}: expected a table of overrides")
        variant_overrides[name] = _flatten(table)
    for path, value in parsed_overrides:
        if path.startswith("variants."):
            parts = path.split(".", 2)
            if len(parts) != 3:
                raise ConfigError(f"--set {path}: expected variants.NAME.section.key")
            if parts[1] not in variant_overrides:
                raise ConfigError(f"--set {path}: unknown variant {parts[1]!r}; have: {', '.join(variant_overrides)}")
            variant_overrides[parts[1]][parts[2]] = value
        else:
            _apply(base, path, value, table_schema)
    variants: dict[str, dict] = {}
    for name, flat in (variant_overrides or {"base": {}}).items():
        resolved = copy.deepcopy(base)
        for path, value in flat.items():
            section = path.split(".", 1)[0]
            if section in STATIC_SECTIONS or path in STATIC_KEYS:
                raise ConfigError(f"variants.{name}.{path}: variants may not change {path} (shared by the batch)")
            try:
                _apply(resolved, path, value, table_schema)
            except ConfigError as error:
                raise ConfigError(f"variants.{name}: {error}") from None
        variants[name] = resolved
    for name, resolved in {"base": base, **variants}.items():
        ref = resolved.get("reference")
        if ref is not None and ref["turn_end"] < ref["turn_start"]:
            where = "reference.turn_end" if name == "base" else f"variants.{name}.reference.turn_end"
            raise ConfigError(f"{where} = {ref['turn_end']!r}: must be >= reference.turn_start ({ref['turn_start']!r})")
        cutoff = resolved.get("controller", {}).get("velocity_fusion_cutoff")
        if cutoff is not None:
            period = resolved["experiment"]["control_period"]
            stable_below = FUSION_STABILITY_LIMIT / period
            if not cutoff < stable_below:
                where = "controller" if name == "base" else f"variants.{name}.controller"
                raise ConfigError(
                    f"{where}.velocity_fusion_cutoff = {cutoff!r}: the discrete fusion filter is unstable for g_v T >= "
                    f"2(sqrt 2 - 1); allowed range [1e-3, {stable_below:.6g}) rad/s at experiment.control_period = "
                    f"{period!r} s")
    return Config(base, variants, source)


def read_toml(path: str | Path, what: str = "config file") -> dict:
    """The parsed TOML file at ``path``; a missing, unreadable or malformed file is a one-line :class:`ConfigError`
    naming it (``what`` says which file it was meant to be)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{what} {str(path)!r} not found") from None
    except OSError as error:
        raise ConfigError(f"{what} {str(path)!r}: {error.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: malformed TOML: {error}") from None


def load(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load, validate and resolve a TOML config file with ``--set`` overrides."""
    return resolve(read_toml(path), overrides, source=str(Path(path)))


def toml_value(value) -> str:
    """One TOML value (bool, string, float, int, or a list of them; NumPy scalars as their Python value)."""
    if hasattr(value, "item") and not isinstance(value, (list, tuple, str)):
        value = value.item()
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return str(value)


def to_toml(data: dict) -> str:
    """Write plain config data (sections of scalars, ``variants`` of dotted overrides) as TOML."""

    scalar = toml_value

    lines = []
    for section, table in data.items():
        if section == "variants":
            continue
        lines.append(f"[{section}]")
        lines.extend(f"{key} = {scalar(value)}" for key, value in table.items() if value is not None)
        lines.append("")
    for name, overrides in data.get("variants", {}).items():
        lines.append(f"[variants.{name}]")
        lines.extend(f"{json.dumps(key)} = {scalar(value)}" for key, value in overrides.items() if value is not None)
        lines.append("")
    return "\n".join(lines)


def describe_schema(kind: str | None = None) -> str:
    """Human-readable listing of every key with its default, unit and range (for ``jaxtrack config --schema``)."""
    if kind is None:
        return "\n\n".join(f"# controller.kind = {k!r}\n" + describe_schema(k) for k in CONTROLLER_KINDS)
    lines = []
    for section, fields in schema(kind).items():
        lines.append(f"[{section}]")
        for key, field in fields.items():
            default = "(preset/derived)" if field.default is None else repr(field.default)
            doc = f"  # {field.help}" if field.help else ""
            lines.append(f"  {key} = {default}    {field.describe_range()}{doc}")
    return "\n".join(lines)
