"""Errors that jaxtrack raises on bad input.

Every check on user input raises a subclass of :class:`JaxtrackError` with a one-line message that names the
offending key or parameter and its allowed range. The CLI turns these into a one-line message on stderr and exit
code 2, never a traceback.
"""

from __future__ import annotations


class JaxtrackError(ValueError):
    """Base class of the errors jaxtrack raises for bad input (one-line message)."""


class ConfigError(JaxtrackError):
    """A config file or a ``--set`` override is malformed, names an unknown key or holds an out-of-range value."""


class ParameterError(JaxtrackError):
    """A physical or controller parameter is out of its allowed range, NaN, or of the wrong shape."""


def check_ranges(params, ranges: dict, prefix: str) -> None:
    """Raise a one-line :class:`ParameterError` unless every field ``name`` of the NamedTuple ``params`` named in
    ``ranges`` ({name: (low, high)}) is finite and inside [low, high] (elementwise for batched leaves; call it on
    concrete values, outside ``jit``)."""
    import numpy as np

    for name, (low, high) in ranges.items():
        leaf = np.asarray(getattr(params, name))
        value = leaf.astype(np.float64)
        if not np.all(np.isfinite(value)):
            raise ParameterError(f"{prefix}.{name}: must be finite, got {value.ravel()[:4].tolist()}")
        # The bounds are rounded to the leaf's own precision first: a float32 leaf holding a bound (1e-12 becomes
        # 9.99999998e-13) is inside the range it was set to.
        if np.issubdtype(leaf.dtype, np.floating):
            low, high = float(leaf.dtype.type(low)), float(leaf.dtype.type(high))
        if np.any(value < low) or np.any(value > high):
            bad = value[(value < low) | (value > high)].ravel()[0]
            raise ParameterError(f"{prefix}.{name}: {bad:g} is outside the allowed range [{low:g}, {high:g}]")


def fill_defaults(defaults: dict, overrides: dict, what: str) -> dict:
    """``defaults`` updated by ``overrides``; an override that names no default raises :class:`ParameterError`."""
    unknown = set(overrides) - set(defaults)
    if unknown:
        raise ParameterError(f"unknown {what} parameter(s): {', '.join(sorted(unknown))}")
    return {**defaults, **overrides}
