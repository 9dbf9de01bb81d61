"""Position commands x^cmd(t) = (x, y, φ) for the tracked vehicle (paper 1, Section V and Table 5).

One parametrised family covers every trajectory of the paper, so that trajectories are numeric pytrees (batchable,
differentiable) rather than string switches:

    x(t) = c0 + c1 t + c2 t² + a sin(ω t)
    y(t) = d0 + d1 t + d2 t² − b cos(ω t)
    φ(t) = e0 + e1 t                       (or the path tangent, see ``heading_from_path``)

* turning in place (Figs. 8–9): e1 = π/10;
* linear (Section V-C): c0 = 0.05, c1 = 0.05, d0 = −0.025, d1 = 0.025;
* quadratic (Table 5): c1 = 0.04, d2 = 0.008;
* circle (Table 5): a = b = 0.4, ω = 0.1π.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtrack import fastmath


class TrajectoryParams(NamedTuple):
    """Coefficients of the family above [m, m/s, m/s², rad/s, rad, rad/s]; ``heading_from_path`` 1.0 makes
    φ^cmd the direction of the commanded velocity atan2(ẏ, ẋ) instead of e0 + e1 t."""

    c0: jax.Array
    c1: jax.Array
    c2: jax.Array
    d0: jax.Array
    d1: jax.Array
    d2: jax.Array
    a: jax.Array
    b: jax.Array
    omega: jax.Array
    e0: jax.Array
    e1: jax.Array
    heading_from_path: jax.Array


PRESETS = {
    "turning": dict(e1=math.pi / 10),
    "linear": dict(c0=0.05, c1=0.05, d0=-0.025, d1=0.025),
    "quadratic": dict(c1=0.04, d2=0.008),
    "circle": dict(a=0.4, b=0.4, omega=0.1 * math.pi),
}


def preset(name: str, dtype=jnp.float32, **overrides) -> TrajectoryParams:
    """The named trajectory of the paper (see module docstring) with optional coefficient overrides."""
    values = {field: 0.0 for field in TrajectoryParams._fields}
    values.update(PRESETS[name])
    values.update(overrides)
    return TrajectoryParams(**{k: jnp.asarray(v, dtype) for k, v in values.items()})


def command(params: TrajectoryParams, time):
    """(position (3,), velocity (3,), acceleration (3,)) of x^cmd at ``time`` [s], world frame."""
    p = params
    s, c = fastmath.sincos(p.omega * time)
    x = p.c0 + p.c1 * time + p.c2 * time**2 + p.a * s
    y = p.d0 + p.d1 * time + p.d2 * time**2 - p.b * c
    dx = p.c1 + 2 * p.c2 * time + p.a * p.omega * c
    dy = p.d1 + 2 * p.d2 * time + p.b * p.omega * s
    ddx = 2 * p.c2 - p.a * p.omega**2 * s
    ddy = 2 * p.d2 + p.b * p.omega**2 * c
    path_heading = jnp.arctan2(dy, dx)
    speed_sq = dx**2 + dy**2
    path_rate = (dx * ddy - dy * ddx) / jnp.maximum(speed_sq, 1e-12)
    use_path = p.heading_from_path > 0.5
    heading = jnp.where(use_path, path_heading, p.e0 + p.e1 * time)
    heading_rate = jnp.where(use_path, path_rate, p.e1)
    position = jnp.stack([x, y, heading])
    velocity = jnp.stack([dx, dy, heading_rate])
    acceleration = jnp.stack([ddx, ddy, jnp.zeros_like(ddx)])
    return position, velocity, acceleration


def initial_pose(params: TrajectoryParams):
    """(3,) the command at t = 0 with the path-tangent heading: where Table 5 runs start (x^ini = x^cmd(0))."""
    position, velocity, _ = command(params, jnp.zeros((), params.c0.dtype))
    return jnp.stack([position[0], position[1], jnp.arctan2(velocity[1], velocity[0])])
