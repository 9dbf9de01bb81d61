"""Surrogate gradients (jaxtrack.surrogates): forward values bitwise exact, derivatives as documented, usable under
jit, vmap, grad and jacfwd, and the smoothed versions converging to the exact primitives."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack import surrogates
from jaxtrack.surrogates import Gradients

X = jnp.array([-3.0, -1.0, -0.5, -1e-3, 0.0, 1e-3, 0.5, 1.0, 2.0, 3.0])


def _derivative(fn, x):
    return jax.vmap(jax.grad(fn))(x)


@pytest.mark.parametrize("treatment", ["exact", "surrogate"])
def test_forward_values_are_the_exact_primitives_bitwise(treatment):
    g = Gradients(treatment, 0.1)
    assert jnp.array_equal(g.clip(X, -1.0, 2.0), jnp.clip(X, -1.0, 2.0))
    assert jnp.array_equal(g.sign(X), jnp.sign(X))
    assert jnp.array_equal(g.abs(X), jnp.abs(X))
    assert jnp.array_equal(g.floor(X * 1.7), jnp.floor(X * 1.7))


def test_clip_surrogate_derivative_is_the_softplus_clip_derivative():
    width, low, high = 0.1, -1.0, 2.0
    g = Gradients("surrogate", width)
    sigmoid = jax.nn.sigmoid
    expected = sigmoid((X - low) / width) - sigmoid((X - high) / width)
    np.testing.assert_allclose(_derivative(lambda x: g.clip(x, low, high), X), expected, rtol=1e-12)
    # far inside: 1 as the exact clip; far outside: small but non-zero (the point of the surrogate)
    inside = _derivative(lambda x: g.clip(x, low, high), jnp.array([0.5]))[0]
    outside = _derivative(lambda x: g.clip(x, low, high), jnp.array([2.3]))[0]
    assert abs(inside - 1.0) < 1e-6 and 0 < outside < 0.1
    # derivative with respect to the bounds
    d_low = jax.grad(lambda lo: g.clip(jnp.asarray(-1.2), lo, high))(low)
    d_high = jax.grad(lambda hi: g.clip(jnp.asarray(2.05), low, hi))(high)
    np.testing.assert_allclose(d_low, 1 - sigmoid((-1.2 - low) / width), rtol=1e-12)
    np.testing.assert_allclose(d_high, sigmoid((2.05 - high) / width), rtol=1e-12)


def test_sign_abs_floor_surrogate_derivatives():
    width = 0.2
    g = Gradients("surrogate", width)
    np.testing.assert_allclose(_derivative(g.sign, X), (1 - jnp.tanh(X / width) ** 2) / width, rtol=1e-12)
    np.testing.assert_allclose(_derivative(g.abs, X), X / jnp.sqrt(X**2 + width**2), rtol=1e-12)
    assert float(jax.grad(g.abs)(0.0)) == 0.0  # finite and symmetric at the kink
    np.testing.assert_array_equal(_derivative(g.floor, X), jnp.ones_like(X))
    # the exact primitives' derivatives for contrast: 0 for sign and floor
    np.testing.assert_array_equal(_derivative(Gradients("exact").sign, X[X != 0]), 0.0)
    np.testing.assert_array_equal(_derivative(Gradients("exact").floor, X + 0.25), 0.0)


def test_straight_through_keeps_the_value_and_passes_the_smooth_derivative():
    resolution = 2 * jnp.pi / 3072

    def reading(angle):
        quantised = jnp.floor(angle / resolution) * resolution
        return surrogates.straight_through(quantised, angle)

    angles = jnp.linspace(-1.0, 1.0, 17)
    np.testing.assert_array_equal(reading(angles), jnp.floor(angles / resolution) * resolution)
    np.testing.assert_array_equal(_derivative(reading, angles), 1.0)
    # reverse and forward mode agree through a composition
    fn = lambda a: jnp.sum(jnp.sin(reading(a)) * a)  # noqa: E731
    np.testing.assert_allclose(jax.grad(fn)(angles), jax.jacfwd(fn)(angles), rtol=1e-12)


@pytest.mark.parametrize("treatment", ["exact", "surrogate", "smooth"])
def test_jit_vmap_reverse_and_forward_agree(treatment):
    g = Gradients(treatment, 0.05)

    def fn(x):
        return jnp.sum(g.clip(x, -0.7, 0.9) * g.sign(x - 0.3) + g.abs(x) ** 2 + g.floor(3 * x))

    x = jnp.linspace(-1.3, 1.7, 23)
    reverse = jax.jit(jax.grad(fn))(x)
    forward = jax.jacfwd(fn)(x)
    np.testing.assert_allclose(reverse, forward, rtol=1e-12, atol=1e-12)
    assert jnp.all(jnp.isfinite(reverse))
    # fn is a sum of per-element terms, so the per-element derivatives under vmap are the gradient's entries
    batched = jax.vmap(jax.grad(lambda v: fn(v[None])))(x)
    np.testing.assert_allclose(batched, reverse, rtol=1e-12, atol=1e-12)


def test_smoothed_primitives_converge_to_the_exact_ones():
    x = jnp.linspace(-2.0, 3.0, 101)
    errors = []
    for width in (1e-1, 1e-2, 1e-3):
        g = Gradients("smooth", width)
        errors.append(max(float(jnp.max(jnp.abs(g.clip(x, -1.0, 2.0) - jnp.clip(x, -1.0, 2.0)))),
                          float(jnp.max(jnp.abs(g.abs(x) - jnp.abs(x))))))
    assert errors[0] > errors[1] > errors[2] and errors[2] < 1e-3
    # smoothed both ways: the value itself changes near the kink (unlike "surrogate")
    assert float(Gradients("smooth", 0.1).clip(jnp.asarray(2.0), -1.0, 2.0)) < 2.0


def test_bad_treatment_is_refused():
    with pytest.raises(ValueError, match="treatment"):
        Gradients("fancy")
    with pytest.raises(ValueError, match="width"):
        Gradients("surrogate", 0.0)


def test_maximum_and_fal_surrogates_keep_values_and_have_the_smooth_derivatives():
    from jaxtrack.controllers import adrc

    a, b = jnp.linspace(-1.0, 1.0, 21), jnp.full(21, 0.2)
    width = 0.1
    g = Gradients("surrogate", width)
    assert jnp.array_equal(g.maximum(a, b), jnp.maximum(a, b))
    share = 0.5 * (1 + (a - b) / jnp.sqrt((a - b) ** 2 + width**2))
    np.testing.assert_allclose(_derivative(lambda x: g.maximum(x, 0.2), a), share, rtol=1e-12)
    # the relative width: scale 10 widens the surrogate tenfold
    np.testing.assert_allclose(_derivative(lambda x: g.abs(x, 10.0), X), X / jnp.sqrt(X**2 + 1.0), rtol=1e-12)
    # fal: value exact, derivative that of e (e² + δ²)^((α−1)/2), which is fal's slope δ^(α−1) at 0
    alpha, delta = 0.5, 0.2
    e = jnp.linspace(-1.0, 1.0, 41)
    exact = adrc.fal(e, alpha, delta)
    assert jnp.array_equal(adrc.fal(e, alpha, delta, g), exact)
    smooth = lambda x: x * (x**2 + delta**2) ** ((alpha - 1) / 2)  # noqa: E731
    np.testing.assert_allclose(_derivative(lambda x: adrc.fal(x, alpha, delta, g), e), _derivative(smooth, e),
                               rtol=1e-12)
    assert float(jax.grad(lambda x: adrc.fal(x, alpha, delta, g))(0.0)) == pytest.approx(delta ** (alpha - 1))
    # fhan keeps its value under the surrogate treatment
    x1, x2 = jnp.linspace(-2.0, 2.0, 33), jnp.linspace(1.0, -1.0, 33)
    assert jnp.array_equal(adrc.fhan(x1, x2, 3.0, 0.05, g), adrc.fhan(x1, x2, 3.0, 0.05))


def test_treatments_name_their_points():
    from jaxtrack.surrogates import POINTS, Treatments

    treatments = Treatments(Gradients("surrogate"), (("torque_clip", Gradients("exact")),))
    assert treatments.at("torque_clip").treatment == "exact" and treatments.at("force_clip").treatment == "surrogate"
    assert not treatments.all_exact and Treatments().all_exact
    assert set(POINTS) >= {"vtvc_limit", "weight_clip", "traction_budget", "force_clip", "torque_clip", "fal", "fhan"}
    with pytest.raises(ValueError, match="torque"):
        Treatments(overrides=(("torque", Gradients("exact")),))
    with pytest.raises(KeyError):
        treatments.at("nowhere")
