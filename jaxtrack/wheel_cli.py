"""``jaxtrack wheel``: single-wheel testbed of the rigid wheel on soil (:mod:`jaxtrack.terramechanics`).

Sweeps the slip at a fixed vertical load and prints, for each slip, the steady-state drawbar pull [N], driving torque
[N m], sinkage and entry angle, as a table or (``--json``) as exactly
``{"slip": [...], "drawbar_pull": [...], "torque": [...], "sinkage": [...], "entry_angle": [...]}`` in SI units
(-, N, N m, m, rad); a figure of the four curves goes to ``--plot`` (matplotlib, Agg).

Defaults: soil ``hit_lss1``; radius 0.14 m (paper 2, r = 140 mm); width 0.11 m and load 80 N (not in the paper:
the narrow wheel and middle load of Ding et al.'s test matrix, J. Terramech. 48 (2011) 27–45).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from jaxtrack.errors import ConfigError, ParameterError

DEFAULT_SOIL = "hit_lss1"
DEFAULT_RADIUS = 0.14  # [m] paper 2
DEFAULT_WIDTH = 0.11  # [m] not in the paper
DEFAULT_LOAD = 80.0  # [N] not in the paper
DEFAULT_SLIPS = tuple(round(-0.4 + 0.1 * k, 1) for k in range(13))  # −0.4 ... 0.8
MAX_SLIPS = 10_000
REQUIRED_INLINE = ("n", "k_c", "k_phi", "c", "phi", "K")  # without --soil; c1, c2 default to Wong–Reece sand
PARAM_UNITS = {
    "n": "-",
    "k_c": "N/m^(n+1)",
    "k_phi": "N/m^(n+2)",
    "c": "Pa",
    "phi": "deg",
    "K": "m",
    "c1": "-",
    "c2": "-",
    "n1": "-",
    "rear_ratio": "-",
    "K_y": "m",
}
PHI_RANGE_DEG = (0.0, 70.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the wheel-testbed options to ``parser`` (the ``jaxtrack wheel`` sub-command or a stand-alone parser)."""
    from jaxtrack.terramechanics import SOILS

    parser.add_argument(
        "--soil",
        metavar="NAME",
        help=f"soil preset (default {DEFAULT_SOIL} unless every --param of {', '.join(REQUIRED_INLINE)} is given): "
        + ", ".join(sorted(SOILS)),
    )
    parser.add_argument(
        "--param",
        metavar="NAME=VALUE",
        action="append",
        default=[],
        help="set a soil parameter, overriding the preset (repeatable): "
        + ", ".join(f"{name} [{unit}]" for name, unit in PARAM_UNITS.items()),
    )
    parser.add_argument(
        "--radius", metavar="M", default=str(DEFAULT_RADIUS), help=f"wheel radius [m] (default {DEFAULT_RADIUS})"
    )
    parser.add_argument(
        "--width", metavar="M", default=str(DEFAULT_WIDTH), help=f"wheel width [m] (default {DEFAULT_WIDTH})"
    )
    parser.add_argument(
        "--load", metavar="N", default=str(DEFAULT_LOAD), help=f"vertical load [N] (default {DEFAULT_LOAD})"
    )
    parser.add_argument(
        "--slips",
        metavar="S1,S2,...",
        help="comma-separated slip ratios in [-0.9, 1] (default -0.4 to 0.8 in steps of 0.1); write --slips=-0.2,0.1 "
        "when the first is negative",
    )
    parser.add_argument("--plot", metavar="PATH", default="wheel.png", help="figure path (default wheel.png)")
    parser.add_argument("--no-plot", action="store_true", help="skip the figure")
    parser.add_argument("--json", action="store_true", help="print the sweep as JSON (SI units) instead of a table")
    parser.add_argument(
        "--dtype", choices=("float32", "float64"), default="float64", help="floating-point type (default float64)"
    )


def _parse_float(text, option: str) -> float:
    try:
        value = float(str(text).strip())
    except ValueError:
        raise ConfigError(f"{option}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise ConfigError(f"{option}: expected a finite number, got {text!r}")
    return value


def _check_range(value: float, option: str, low: float, high: float, unit: str) -> float:
    if not low <= value <= high:
        raise ParameterError(f"{option}: {value:g} is outside the allowed range [{low:g}, {high:g}] {unit}")
    return value


def _parse_slips(text) -> list[float]:
    from jaxtrack.terramechanics import SLIP_RANGE

    if text is None:
        return list(DEFAULT_SLIPS)
    items = str(text).split(",")
    if not str(text).strip() or any(not item.strip() for item in items) or len(items) > MAX_SLIPS:
        raise ConfigError(f"--slips: expected up to {MAX_SLIPS} comma-separated numbers, got {text!r}")
    return [_check_range(_parse_float(item, "--slips"), "--slips", *SLIP_RANGE, "") for item in items]


def soil_from_args(soil_name, param_items) -> dict:
    """SI soil parameters {field: float} from ``--soil`` and ``--param NAME=VALUE`` items (φ given in degrees)."""
    from jaxtrack.terramechanics import SOILS, SoilParams, soil

    values: dict[str, float] = {}
    for item in param_items:
        name, sep, text = str(item).partition("=")
        name = name.strip()
        if not sep or not name:
            raise ConfigError(f"--param: expected NAME=VALUE, got {item!r}")
        if name not in SoilParams._fields:
            raise ConfigError(f"--param: unknown soil parameter {name!r}; allowed: {', '.join(SoilParams._fields)}")
        value = _parse_float(text, f"--param {name}")
        if name == "phi":
            value = math.radians(_check_range(value, "--param phi", *PHI_RANGE_DEG, "deg"))
        values[name] = value
    if soil_name is None and values and not set(REQUIRED_INLINE) <= set(values):
        missing = [name for name in REQUIRED_INLINE if name not in values]
        raise ConfigError(
            f"--param: without --soil give all of {', '.join(REQUIRED_INLINE)} (missing: {', '.join(missing)})"
        )
    if soil_name is None and values:
        base = SoilParams(**{name: values[name] for name in REQUIRED_INLINE}, c1=0.43, c2=0.32)
    else:
        soil(soil_name if soil_name is not None else DEFAULT_SOIL)  # raises ParameterError for an unknown name
        base = SOILS[soil_name if soil_name is not None else DEFAULT_SOIL]
    return {**base._asdict(), **values}


def _sweep(soil_values: dict, radius: float, width: float, load: float, slips: list[float], dtype_name: str) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxtrack import terramechanics as tm

    dtype = jnp.dtype(dtype_name)
    soil_params = tm.SoilParams(**{name: jnp.asarray(value, dtype) for name, value in soil_values.items()})
    wheel_params = tm.WheelParams(jnp.asarray(radius, dtype), jnp.asarray(width, dtype))
    slip_array = np.asarray(slips, np.float64)
    tm.validate_operating_point(soil_params, wheel_params, load, slip_array)
    solve = jax.jit(jax.vmap(lambda s: tm.wheel_forces(soil_params, wheel_params, jnp.asarray(load, dtype), s)))
    out = solve(jnp.asarray(slip_array, dtype))
    return {
        "slip": [float(s) for s in slip_array],
        "drawbar_pull": np.asarray(out.drawbar_pull, np.float64).tolist(),
        "torque": np.asarray(out.torque, np.float64).tolist(),
        "sinkage": np.asarray(out.sinkage, np.float64).tolist(),
        "entry_angle": np.asarray(out.entry_angle, np.float64).tolist(),
    }


def _table(result: dict, title: str) -> str:
    lines = [title, f"{'slip':>7} {'F_DP [N]':>10} {'T [N m]':>9} {'z [mm]':>8} {'theta1 [deg]':>13}"]
    for s, pull, torque, sinkage, angle in zip(
        result["slip"], result["drawbar_pull"], result["torque"], result["sinkage"], result["entry_angle"]
    ):
        lines.append(f"{s:7.3f} {pull:10.3f} {torque:9.4f} {1e3 * sinkage:8.3f} {math.degrees(angle):13.3f}")
    return "\n".join(lines)


def _plot(result: dict, path: Path, title: str) -> Path:
    from jaxtrack import plotting  # noqa: F401  (selects the Agg backend)
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 2, figsize=(9, 6.5), sharex=True)
    panels = [
        ("drawbar_pull", 1.0, "drawbar pull F_DP [N]"),
        ("torque", 1.0, "driving torque T [N m]"),
        ("sinkage", 1e3, "sinkage z [mm]"),
        ("entry_angle", 180.0 / math.pi, "entry angle θ₁ [deg]"),
    ]
    for ax, (key, scale, label) in zip(axes.ravel(), panels):
        ax.plot(result["slip"], [scale * v for v in result[key]], "o-", markersize=3)
        ax.axhline(0.0, color="0.6", linewidth=0.8)
        ax.set(ylabel=label)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set(xlabel="slip ratio s [-]")
    fig.suptitle(title, fontsize=9)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def run(args: argparse.Namespace) -> int:
    """Run the sweep of ``args`` (from :func:`add_arguments`); bad input raises a one-line
    :class:`jaxtrack.errors.JaxtrackError`. Returns the exit code 0."""
    import jax

    from jaxtrack.terramechanics import LOAD_RANGE, WHEEL_RANGES

    radius = _check_range(_parse_float(args.radius, "--radius"), "--radius", *WHEEL_RANGES["radius"], "m")
    width = _check_range(_parse_float(args.width, "--width"), "--width", *WHEEL_RANGES["width"], "m")
    load = _check_range(_parse_float(args.load, "--load"), "--load", *LOAD_RANGE, "N")
    slips = _parse_slips(args.slips)
    soil_values = soil_from_args(args.soil, args.param)
    dtype_name = getattr(args, "dtype", "float64") or "float64"
    if dtype_name not in ("float32", "float64"):
        raise ConfigError(f"--dtype: expected float32 or float64, got {dtype_name!r}")

    previous_x64 = bool(jax.config.jax_enable_x64)
    if dtype_name == "float64" and not previous_x64:
        jax.config.update("jax_enable_x64", True)
    try:
        result = _sweep(soil_values, radius, width, load, slips, dtype_name)
    finally:
        if dtype_name == "float64" and not previous_x64:
            jax.config.update("jax_enable_x64", False)

    name = args.soil or ("inline parameters" if args.param else DEFAULT_SOIL)
    if args.soil and args.param:
        name += " with --param overrides"
    title = f"soil {name}, r = {radius:g} m, b = {width:g} m, W = {load:g} N (Wong–Reece rigid wheel)"
    if args.json:
        print(json.dumps(result))
    else:
        print(_table(result, title))
    if not args.no_plot:
        written = _plot(result, Path(args.plot), title)
        if not args.json:
            print(f"figure: {written}")
    return 0
