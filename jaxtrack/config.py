"""Experiment configs: a typed schema with units and ranges, TOML loading, ``--set`` overrides and variants.

A config is one TOML file with the sections of :func:`schema` for its ``controller.kind`` (the common sections
experiment, vehicle, terrain, sensors, initial, output plus the controller's own: [controller] and [reference] for
``crawler_velocity``, [controller] and [trajectory] for ``position``). Every value has a type, a unit and an allowed range
(or set of choices); unknown keys and out-of-range values raise :class:`~jaxtrack.errors.ConfigError` with a one-line
message naming the key and the allowed range. Missing keys take their defaults; a default of ``None`` means "taken
from elsewhere" (the terrain coefficients default to the chosen surface preset).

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
        unit = f" {self.unit}" if self.unit else ""
        return f"[{self.low:g}, {self.high:g}]{unit}"


def _f(default, unit, low, high, help=""):
    return Field("float", default, unit, low, high, None, help)


def _floats(default, unit, low, high, help=""):
    return Field("floats", tuple(default), unit, low, high, None, help, len(default))


def _bool(default, help=""):
    return Field("bool", default, help=help)


def _choice(default, choices, help=""):
    return Field("str", default, choices=tuple(choices), help=help)


COMMON_SCHEMA: dict[str, dict[str, Field]] = {
    "experiment": {
        "name": Field("str", "experiment", help="name recorded in metrics.json"),
        "description": Field("str", "", help="free text"),
        "duration": _f(10.0, "s", 1e-3, 3600.0, "simulated time"),
        "control_period": _f(0.003, "s", 1e-5, 1.0, "controller sample time T (paper 1: 3 ms)"),
        "substeps": Field("int", 6, "", 1, 1000, None, "plant sub-steps per control period"),
        "dtype": Field("str", "float32", choices=("float32", "float64"), help="floating-point precision"),
        "seed": Field("int", 0, "", 0, 2**31 - 1, None, "PRNG seed of the rollout key"),
    },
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

CONTROLLER_KINDS = ("crawler_velocity", "position")

KIND_SCHEMAS: dict[str, dict[str, dict[str, Field]]] = {}
KIND_SCHEMAS["crawler_velocity"] = {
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
                                     "(not in the paper; large = raw TVNN)"),
        "traction_limit": _f(10.0, "N", 1e-3, 1e5, "largest driving force per crawler asked of the ground "
                             "(not in the paper; large = torque limit only)"),
        "wob_compensation": _bool(True, "feed back the WOB's translational disturbance (eq. 34)"),
        "wob_yaw_compensation": _bool(False, "also compensate the WOB's yaw disturbance (not in the paper)"),
        "dob_compensation": _bool(False, "add the motor DOB estimate to the motor torque"),
        "distribution": _choice("itc", ("itc", "matrix_d"), "driving-force distribution"),
        "observer_method": _choice("tustin", ("tustin", "backward_euler", "zoh"), "discretisation of DOB/DFOB/WOB"),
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


def schema(kind: str) -> dict[str, dict[str, Field]]:
    """The full schema of configs whose ``controller.kind`` is ``kind``."""
    if kind not in KIND_SCHEMAS:
        raise ConfigError(f"controller.kind = {kind!r}: allowed values are {', '.join(CONTROLLER_KINDS)}")
    return {**COMMON_SCHEMA, **KIND_SCHEMAS[kind]}


SCHEMA = schema("crawler_velocity")

STATIC_SECTIONS = ("experiment", "output")
STATIC_KEYS = ("controller.kind", "controller.observer_method", "trajectory.start_at_command", "trajectory.name")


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


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``section.key=value`` (value as TOML, else as a plain string)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    path, raw = text.split("=", 1)
    path, raw = path.strip(), raw.strip()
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
    for name, resolved in variants.items():
        ref = resolved.get("reference")
        if ref is not None and ref["turn_end"] < ref["turn_start"]:
            where = "reference.turn_end" if name == "base" else f"variants.{name}.reference.turn_end"
            raise ConfigError(f"{where} = {ref['turn_end']!r}: must be >= reference.turn_start ({ref['turn_start']!r})")
    return Config(base, variants, source)


def load(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load, validate and resolve a TOML config file with ``--set`` overrides."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} not found") from None
    except OSError as error:
        raise ConfigError(f"config file {str(path)!r}: {error.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: malformed TOML: {error}") from None
    return resolve(data, overrides, source=str(path))


def to_toml(data: dict) -> str:
    """Write plain config data (sections of scalars, ``variants`` of dotted overrides) as TOML."""

    def scalar(value):
        if isinstance(value, bool):
            return "true" if value else "false"
        if isinstance(value, str):
            return json.dumps(value)
        if isinstance(value, float):
            return repr(value)
        if isinstance(value, (list, tuple)):
            return "[" + ", ".join(scalar(v) for v in value) + "]"
        return str(value)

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
