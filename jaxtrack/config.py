"""Experiment configs: a typed schema with units and ranges, TOML loading, ``--set`` overrides and variants.

A config is one TOML file with the sections of :data:`SCHEMA`. Every value has a type, a unit and an allowed range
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

    def describe_range(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(self.choices)
        if self.kind == "bool":
            return "true or false"
        unit = f" {self.unit}" if self.unit else ""
        return f"[{self.low:g}, {self.high:g}]{unit}"


def _f(default, unit, low, high, help=""):
    return Field("float", default, unit, low, high, None, help)


SCHEMA: dict[str, dict[str, Field]] = {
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
        "torque_limit": _f(1.0, "N m", 1e-6, 1e5, "sprocket torque saturation"),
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
    },
    "controller": {
        "kind": Field("str", "crawler_velocity", choices=("crawler_velocity",), help="controller family"),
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
    "initial": {
        "x": _f(0.0, "m", -1e4, 1e4),
        "y": _f(0.0, "m", -1e4, 1e4),
        "phi": _f(0.0, "rad", -100.0, 100.0),
    },
    "output": {
        "figures": Field("bool", True, help="write matplotlib figures"),
    },
}

STATIC_SECTIONS = ("experiment", "output")


def _schema_field(section: str, key: str) -> Field:
    if section not in SCHEMA:
        raise ConfigError(f"unknown section {section!r}; allowed: {', '.join(SCHEMA)}, variants")
    fields = SCHEMA[section]
    if key not in fields:
        raise ConfigError(f"unknown key '{section}.{key}'; allowed in [{section}]: {', '.join(fields)}")
    return fields[key]


def _check_value(path: str, field: Field, value: Any) -> Any:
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


def _apply(resolved: dict, path: str, value: Any) -> None:
    parts = path.split(".")
    if len(parts) != 2:
        raise ConfigError(f"key {path!r}: expected 'section.key'")
    section, key = parts
    field = _schema_field(section, key)
    resolved[section][key] = _check_value(path, field, value)


def defaults() -> dict[str, dict[str, Any]]:
    """The schema's default values, section by section."""
    return {section: {key: f.default for key, f in fields.items()} for section, fields in SCHEMA.items()}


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
    base = defaults()
    for section, table in data.items():
        if section not in SCHEMA:
            raise ConfigError(f"unknown section {section!r}; allowed: {', '.join(SCHEMA)}, variants")
        if not isinstance(table, dict):
            raise ConfigError(f"[{section}]: expected a table, got {table!r}")
        for path, value in _flatten(table, section + ".").items():
            _apply(base, path, value)
    variant_overrides: dict[str, dict[str, Any]] = {}
    for name, table in variant_tables.items():
        if not isinstance(table, dict):
            raise ConfigError(f"variants.{name}: expected a table of overrides")
        variant_overrides[name] = _flatten(table)
    for text in overrides:
        path, value = parse_override(text)
        if path.startswith("variants."):
            parts = path.split(".", 2)
            if len(parts) != 3:
                raise ConfigError(f"--set {path}: expected variants.NAME.section.key")
            if parts[1] not in variant_overrides:
                raise ConfigError(f"--set {path}: unknown variant {parts[1]!r}; have: {', '.join(variant_overrides)}")
            variant_overrides[parts[1]][parts[2]] = value
        else:
            _apply(base, path, value)
    variants: dict[str, dict] = {}
    for name, flat in (variant_overrides or {"base": {}}).items():
        resolved = copy.deepcopy(base)
        for path, value in flat.items():
            section = path.split(".", 1)[0]
            if section in STATIC_SECTIONS:
                raise ConfigError(f"variants.{name}.{path}: variants may not change [{section}] (shared by the batch)")
            try:
                _apply(resolved, path, value)
            except ConfigError as error:
                raise ConfigError(f"variants.{name}: {error}") from None
        variants[name] = resolved
    for name, resolved in variants.items():
        ref = resolved["reference"]
        if ref["turn_end"] < ref["turn_start"]:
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


def describe_schema() -> str:
    """Human-readable listing of every key with its default, unit and range (for ``jaxtrack config --schema``)."""
    lines = []
    for section, fields in SCHEMA.items():
        lines.append(f"[{section}]")
        for key, field in fields.items():
            default = "(preset/derived)" if field.default is None else repr(field.default)
            doc = f"  # {field.help}" if field.help else ""
            lines.append(f"  {key} = {default}    {field.describe_range()}{doc}")
    return "\n".join(lines)
