"""jaxtrack: batched, jit-compiled, differentiable closed-loop simulation of slip-prone ground vehicles.

On import, when JAX has not been imported yet, jaxtrack exposes every CPU core as a JAX host device
(``--xla_force_host_platform_device_count``) so that batched rollouts can be sharded over the cores. Set
``JAXTRACK_HOST_DEVICES=1`` (or your own ``XLA_FLAGS``) to opt out or choose the count.
"""

from __future__ import annotations

import os as _os
import sys as _sys


def _expose_host_devices() -> None:
    if "jax" in _sys.modules:
        return
    flags = _os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return
    count = _os.environ.get("JAXTRACK_HOST_DEVICES") or str(len(_os.sched_getaffinity(0)) if hasattr(_os, "sched_getaffinity") else (_os.cpu_count() or 1))
    _os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={int(count)}".strip()


_expose_host_devices()

from jaxtrack import engine, sensors, surrogates, terramechanics, terrain, trajectories  # noqa: E402
from jaxtrack.controllers import adrc, crawler_velocity, distribution, pdw, position  # noqa: E402
from jaxtrack.observers import first_order, heading, tvnn  # noqa: E402
from jaxtrack.engine import (  # noqa: E402
    ClosedLoop, LoopParams, LoopState, Record, batch_rollout, rollout, shard_batch, sharded_batch_rollout,
)
from jaxtrack.errors import ConfigError, JaxtrackError, ParameterError  # noqa: E402
from jaxtrack.plants import rover, tracked  # noqa: E402
from jaxtrack.plants.tracked import TrackedParams, TrackedState, TrackedVehicle, state_derivative  # noqa: E402
from jaxtrack.terrain import SURFACES, track_traction  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "ClosedLoop",
    "ConfigError",
    "JaxtrackError",
    "LoopParams",
    "LoopState",
    "ParameterError",
    "Record",
    "SURFACES",
    "TrackedParams",
    "TrackedState",
    "TrackedVehicle",
    "__version__",
    "adrc",
    "batch_rollout",
    "crawler_velocity",
    "distribution",
    "engine",
    "first_order",
    "heading",
    "pdw",
    "position",
    "rollout",
    "rover",
    "sensors",
    "shard_batch",
    "sharded_batch_rollout",
    "state_derivative",
    "surrogates",
    "terrain",
    "terramechanics",
    "track_traction",
    "tracked",
    "trajectories",
    "tvnn",
]
