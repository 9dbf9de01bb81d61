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
