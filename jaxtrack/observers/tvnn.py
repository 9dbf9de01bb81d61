"""Translational velocity estimation neural network, TVNN (paper 1, Section III-A, Fig. 2).

Two-layer feed-forward network: inputs the two motor velocities θ̇_r, θ̇_l [rad/s], the measured translational
acceleration a_x [m/s²] and the two DOB disturbance estimates τ̂_r^dis, τ̂_l^dis [N m]; 15 tanh hidden units; a linear
output, the estimated translational velocity v̂_x [m/s]. Inputs and output are standardised with fixed statistics of
the training data (MATLAB's ``mapminmax`` plays this role in the paper's toolchain), stored with the weights.

The network is a ``flax.linen`` module; :class:`TVNNParams` carries its parameter pytree and the standardisation,
and :func:`apply` is a pure function of (params, features), so the network can be batched, differentiated and
trained end to end through the closed loop.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack import fastmath

FEATURES = ("motor_velocity_right", "motor_velocity_left", "accel_x", "dob_right", "dob_left")
HIDDEN_UNITS = 15


class TVNN(nn.Module):
    """5 → 15 tanh → 1 linear (Fig. 2), on standardised inputs."""

    hidden_units: int = HIDDEN_UNITS

    @nn.compact
    def __call__(self, features):
        hidden = jnp.tanh(nn.Dense(self.hidden_units, name="hidden")(features))
        return nn.Dense(1, name="output")(hidden)[..., 0]


class TVNNParams(NamedTuple):
    """network: the flax parameter pytree; input_mean, input_scale: (5,); output_mean, output_scale: ()."""

    network: dict
    input_mean: jax.Array
    input_scale: jax.Array
    output_mean: jax.Array
    output_scale: jax.Array


def init(key, input_mean=None, input_scale=None, output_mean=0.0, output_scale=1.0, dtype=jnp.float32) -> TVNNParams:
    """Randomly initialised network with the given standardisation (defaults: identity)."""
    network = TVNN().init(key, jnp.zeros(len(FEATURES), dtype))
    network = jax.tree.map(lambda x: x.astype(dtype), network)
    input_mean = jnp.zeros(len(FEATURES), dtype) if input_mean is None else jnp.asarray(input_mean, dtype)
    input_scale = jnp.ones(len(FEATURES), dtype) if input_scale is None else jnp.asarray(input_scale, dtype)
    return TVNNParams(network, input_mean, input_scale, jnp.asarray(output_mean, dtype), jnp.asarray(output_scale, dtype))


def apply(params: TVNNParams, features):
    """v̂_x [m/s] from features (..., 5) ordered as :data:`FEATURES`."""
    standardised = (features - params.input_mean) / params.input_scale
    return params.output_mean + params.output_scale * TVNN().apply(params.network, standardised)


SYMMETRIES = ("none", "mirror_odd")
_MIRROR = (1, 0, 2, 4, 3)  # FEATURES with right and left swapped


def symmetric_layers(params: TVNNParams):
    """(kernel (5, 60), bias (60,), output (60,)) of the 5 → 60 tanh → 1 network that computes
    :func:`apply_symmetric` on *raw* features in one pass: the standardisation folded into the hidden layer
    (A = W/σ, d = c − (μ/σ) W for hidden weights W (5, 15), biases c), the four evaluations as four blocks of hidden
    units with the mirrored and negated kernels [A, PA, −A, −PA] and the bias d in each (P permutes the rows: feature
    i of Px is feature P(i) of x), and the output weights ¼ s [o, o, −o, −o] (s: output scale, o: output weights).
    The output bias and the output mean cancel in the signed sum, exactly."""
    scaled, offset, output = _folded_layers(params)
    mirrored = scaled[np.asarray(_MIRROR)]  # a NumPy index: the leaves may be NumPy constants (jaxtrack sweep)
    kernel = jnp.concatenate([scaled, mirrored, -scaled, -mirrored], axis=1)
    return kernel, jnp.tile(offset, 4), jnp.concatenate([output, output, -output, -output])


def _folded_layers(params: TVNNParams):
    """(A (5, 15), d (15,), ¼ s o (15,)): the hidden layer with the standardisation folded in and the output
    weights of one of the four evaluations (:func:`symmetric_layers`)."""
    layers = params.network["params"]
    weights, biases = layers["hidden"]["kernel"], layers["hidden"]["bias"]
    scaled = weights / params.input_scale[:, None]
    offset = biases - (params.input_mean / params.input_scale) @ weights
    return scaled, offset, 0.25 * params.output_scale * layers["output"]["kernel"][:, 0]


@jax.custom_jvp
def apply_symmetric(params: TVNNParams, features):
    """v̂_x [m/s] of :func:`apply` made mirror-invariant and odd by averaging over the plant's symmetries:
    ¼ [f(x) + f(Px) − f(−x) − f(−Px)], P swapping right and left (θ̇_r ↔ θ̇_l, τ̂_r ↔ τ̂_l; a_x unchanged).

    Why: the tracked plant is exactly symmetric under the left–right mirror (v_x unchanged) and under reversal
    (every input and v_x negate), but a network trained on finite data is not: the shipped checkpoints give
    1–2 mm/s at zero input and different speeds for mirrored turns, which a position loop integrates into
    direction-dependent drift. The average is the projection of f onto the functions with both symmetries, exact
    by construction for any weights. For a target with both symmetries and an input distribution invariant under
    them it is an orthogonal projection, so its mean-square error is never larger than the network's own.

    Evaluated (:func:`_symmetric_elementwise`) on raw features with the standardisation folded into the hidden
    layer (:func:`symmetric_layers`' A and d): for each hidden unit k, u = (A x)_k and w = (A P x)_k once, and
    ¼ s o_k [(tanh(d_k + u) − tanh(d_k − u)) + (tanh(d_k + w) − tanh(d_k − w))], summed over k (the output bias
    and mean cancel). So written the value is exactly odd (x → −x negates u and w) and exactly mirror-invariant
    (P swaps u and w), not only to rounding, and every operation is elementwise in the batch: XLA:CPU computes the
    60 tanh and their sum in one kernel, where the wider network's (…, 5) × (5, 60) product wrote a (B, 60) array
    that a tanh kernel read back (1.7 cycles per hidden unit on the project's Zen 5 VM at batch 2048 against
    0.3 for a tanh alone; the circle loop ran ×1.20–1.23 faster at batch 4096, in-process alternation,
    2026-12-25).

    Derivatives (a custom JVP) are those of :func:`_symmetric_matmul`, the same function as that wider network:
    differentiated, the elementwise form's 60 tanh are read by the sum and by their derivatives, two kernels, and
    XLA:CPU writes each to memory on its own (the 20 s circle rollout's gradient at batch 64 took 1.62 s against
    1.39 s). Under ``jax.grad`` or ``jax.jvp`` the value is therefore the matmul form's, which differs from the
    plain evaluation's by rounding (summation order) only."""
    return _symmetric_elementwise(params, features)


def _symmetric_elementwise(params: TVNNParams, features):
    """:func:`apply_symmetric`'s value, unit by unit (its docstring); features (..., 5) -> (...)."""
    scaled, offset, output = _folded_layers(params)
    inputs = [features[..., i] for i in range(scaled.shape[0])]
    mirrored = [inputs[i] for i in _MIRROR]
    total = None
    for k in range(scaled.shape[1]):
        u = functools.reduce(jnp.add, [scaled[i, k] * inputs[i] for i in range(len(inputs))])
        w = functools.reduce(jnp.add, [scaled[i, k] * mirrored[i] for i in range(len(inputs))])
        d = offset[k]
        term = output[k] * ((jnp.tanh(d + u) - jnp.tanh(d - u)) + (jnp.tanh(d + w) - jnp.tanh(d - w)))
        total = term if total is None else total + term
    # One kernel computes the sum (and its 60 tanh) for all its readers: a sum read by two kernels would be computed
    # in each, and XLA:CPU then writes every tanh to memory rather than compute it twice.
    return fastmath.computed_once(total, fastmath.exact_one(1.0 + jnp.abs(total)))


def _symmetric_matmul(params: TVNNParams, features):
    """:func:`apply_symmetric` as one 5 → 60 tanh → 1 network (:func:`symmetric_layers`); features (..., 5)."""
    kernel, bias, output = symmetric_layers(params)
    return jnp.tanh(features @ kernel + bias) @ output


def _is_symbolic_zero(tangent) -> bool:
    return isinstance(tangent, jax.custom_derivatives.SymbolicZero)


def _apply_symmetric_jvp(primals, tangents):
    # Symbolic zeros: a loop differentiated with respect to its gains (jaxtrack tune) passes zero tangents for
    # every network parameter, which instantiated would cost a (B, 5) x (5, 60) product of zeros per call.
    params, features = primals
    d_params, d_features = tangents
    if all(_is_symbolic_zero(t) for t in jax.tree.leaves(d_params, is_leaf=_is_symbolic_zero)):
        if _is_symbolic_zero(d_features):
            value = _symmetric_matmul(params, features)
            return value, jnp.zeros_like(value)
        return jax.jvp(lambda x: _symmetric_matmul(params, x), (features,), (d_features,))
    d_params = jax.tree.map(lambda t, p: jnp.zeros_like(p) if _is_symbolic_zero(t) else t, d_params, params,
                            is_leaf=_is_symbolic_zero)
    if _is_symbolic_zero(d_features):
        return jax.jvp(lambda p: _symmetric_matmul(p, features), (params,), (d_params,))
    return jax.jvp(_symmetric_matmul, (params, features), (d_params, d_features))


apply_symmetric.defjvp(_apply_symmetric_jvp, symbolic_zeros=True)


def astype(params: TVNNParams, dtype) -> TVNNParams:
    """Cast every leaf to ``dtype``."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype), params)


def load(directory, dtype=jnp.float32) -> TVNNParams:
    """Load a TVNN checkpoint written by ``jaxtrack train-tvnn`` (orbax item ``network`` in ``directory``).

    Raises :class:`~jaxtrack.errors.ParameterError` naming the path when it is missing or unreadable.
    """
    from pathlib import Path

    import orbax.checkpoint as ocp

    from jaxtrack.errors import ParameterError

    path = Path(directory).resolve() / "network"
    if not path.is_dir():
        raise ParameterError(f"controller.tvnn_checkpoint: no TVNN checkpoint at {str(path.parent)!r} "
                             "(train one with: jaxtrack train-tvnn experiments/tvnn_training.toml)")
    try:
        restored = ocp.StandardCheckpointer().restore(path)
    except Exception as error:  # orbax raises many types; any of them means an unusable checkpoint
        raise ParameterError(f"controller.tvnn_checkpoint: cannot read {str(path)!r}: {type(error).__name__}") from None
    return astype(TVNNParams(**restored), dtype)
