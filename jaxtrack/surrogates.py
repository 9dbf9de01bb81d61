"""Gradient treatments for the non-smooth points of a closed loop: exact, surrogate derivative, or smoothed.

Three treatments of each non-smooth primitive (clip/saturation, sign, abs, floor, straight-through replacement):

* ``"exact"``: the primitive itself; JAX's derivative (0 outside a clip's bounds, 0 for sign and floor, ±1 for
  abs, 1/2 at ties of clip/abs per ``jnp``);
* ``"surrogate"``: the forward value is kept **bitwise exact**, only the derivative is replaced
  (``jax.custom_jvp``): clip by the derivative of a softplus-smoothed clip of width w, sign by that of tanh(x/w), abs
  by that of sqrt(x² + w²), floor by the identity's (straight-through, derivative 1);
* ``"smooth"``: the smooth function replaces the primitive both ways (forward value changes by O(w)).

Derivatives of the surrogates (w = ``width`` > 0, σ the logistic function):

    clip(x, lo, hi):  ∂/∂x = σ((x − lo)/w) − σ((x − hi)/w),  ∂/∂lo = 1 − σ((x − lo)/w),  ∂/∂hi = σ((x − hi)/w)
    sign(x):          ∂/∂x = (1 − tanh²(x/w)) / w
    abs(x):           ∂/∂x = x / sqrt(x² + w²)
    floor(x):         ∂/∂x = 1                                             (straight-through estimator)

The smoothed clip is lo + w softplus((x − lo)/w) − w softplus((x − hi)/w) (→ clip as w → 0, needs hi − lo ≫ w).

:class:`Gradients` bundles a treatment and a width so that a component can take it as one static field. The
position controller (:mod:`jaxtrack.controllers.position`) does not take one yet: wiring it in (its clips, sign
tests and the traction budget's max/min) is the next step of issue 5 (see ``training/tune.py`` for the list of the
loop's non-smooth points). :func:`straight_through` is already used by the tuner for the encoder floor, through a
sensor wrapper, without touching the sensor model.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

TREATMENTS = ("exact", "surrogate", "smooth")


@jax.custom_jvp
def straight_through(exact, smooth):
    """``exact`` in the forward pass, the derivative of ``smooth`` in the tangent (same shapes).

    Use it to keep a non-differentiable computation's value while passing a chosen derivative through: e.g.
    ``straight_through(quantise(angle), angle)`` is the quantised reading whose derivative is that of the true
    angle (no rounding error from ``a + stop_gradient(q − a)``).
    """
    del smooth
    return exact


@straight_through.defjvp
def _straight_through_jvp(primals, tangents):
    exact, _ = primals
    _, smooth_tangent = tangents
    return exact, smooth_tangent


def _softplus_clip(x, low, high, width):
    return low + width * jax.nn.softplus((x - low) / width) - width * jax.nn.softplus((x - high) / width)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def clip_surrogate(x, low, high, width):
    """``jnp.clip(x, low, high)`` exactly, with the derivative of the softplus-smoothed clip of width ``width``."""
    return jnp.clip(x, low, high)


@clip_surrogate.defjvp
def _clip_surrogate_jvp(width, primals, tangents):
    x, low, high = primals
    dx, dlow, dhigh = tangents
    lower_gate = jax.nn.sigmoid((x - low) / width)
    upper_gate = jax.nn.sigmoid((x - high) / width)
    tangent = (lower_gate - upper_gate) * dx + (1.0 - lower_gate) * dlow + upper_gate * dhigh
    return jnp.clip(x, low, high), tangent


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def sign_surrogate(x, width):
    """``jnp.sign(x)`` exactly, with the derivative of tanh(x / width)."""
    return jnp.sign(x)


@sign_surrogate.defjvp
def _sign_surrogate_jvp(width, primals, tangents):
    (x,), (dx,) = primals, tangents
    return jnp.sign(x), (1.0 - jnp.tanh(x / width) ** 2) / width * dx


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def abs_surrogate(x, width):
    """``jnp.abs(x)`` exactly, with the derivative of sqrt(x² + width²) (0 at x = 0, → sign(x) away from it)."""
    return jnp.abs(x)


@abs_surrogate.defjvp
def _abs_surrogate_jvp(width, primals, tangents):
    (x,), (dx,) = primals, tangents
    return jnp.abs(x), x / jnp.sqrt(x**2 + width**2) * dx


@jax.custom_jvp
def floor_straight_through(x):
    """``jnp.floor(x)`` exactly, with derivative 1 (straight-through: the derivative of the unquantised value)."""
    return jnp.floor(x)


@floor_straight_through.defjvp
def _floor_straight_through_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return jnp.floor(x), dx


@dataclasses.dataclass(frozen=True)
class Gradients:
    """A gradient treatment for the non-smooth primitives (static, hashable: a component field or jit static arg).

    Attributes:
      treatment: "exact", "surrogate" (exact forward, surrogate derivative) or "smooth" (smooth both ways).
      width: w > 0 of the surrogates, in the units of the argument (a clip's, sign's or abs's input).
    """

    treatment: str = "exact"
    width: float = 1e-2

    def __post_init__(self):
        if self.treatment not in TREATMENTS:
            raise ValueError(f"gradient treatment {self.treatment!r}: allowed {', '.join(TREATMENTS)}")
        if not self.width > 0:
            raise ValueError(f"gradient width {self.width!r}: must be > 0")

    def clip(self, x, low, high):
        """Saturation of ``x`` to [low, high] under this treatment."""
        x, low, high = jnp.asarray(x), jnp.asarray(low, jnp.result_type(x)), jnp.asarray(high, jnp.result_type(x))
        low, high = jnp.broadcast_to(low, x.shape), jnp.broadcast_to(high, x.shape)
        if self.treatment == "exact":
            return jnp.clip(x, low, high)
        if self.treatment == "surrogate":
            return clip_surrogate(x, low, high, self.width)
        return _softplus_clip(x, low, high, self.width)

    def sign(self, x):
        """sign(x) under this treatment (smooth: tanh(x / w))."""
        if self.treatment == "exact":
            return jnp.sign(x)
        if self.treatment == "surrogate":
            return sign_surrogate(x, self.width)
        return jnp.tanh(x / self.width)

    def abs(self, x):
        """|x| under this treatment (smooth: sqrt(x² + w²) − w, so that it is 0 at 0)."""
        if self.treatment == "exact":
            return jnp.abs(x)
        if self.treatment == "surrogate":
            return abs_surrogate(x, self.width)
        return jnp.sqrt(x**2 + self.width**2) - self.width

    def floor(self, x):
        """floor(x) under this treatment (surrogate and smooth: straight-through, the forward value kept; a smooth
        floor has no useful derivative either, so "smooth" keeps the value too)."""
        if self.treatment == "exact":
            return jnp.floor(x)
        return floor_straight_through(x)
