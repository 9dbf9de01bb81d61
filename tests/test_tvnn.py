"""TVNN (paper 1, Fig. 2): the network, supervised training in simulation, orbax round trip, bad input."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack import trajectories
from jaxtrack.errors import ConfigError, ParameterError
from jaxtrack.observers import tvnn
from training import train_tvnn


def test_network_shape_is_5_15_1_with_tanh_hidden_and_linear_output():
    params = tvnn.init(jax.random.key(0), dtype=jnp.float64)
    shapes = jax.tree.map(jnp.shape, params.network)["params"]
    assert shapes["hidden"]["kernel"] == (5, 15) and shapes["output"]["kernel"] == (15, 1)
    x = jnp.linspace(-1.0, 1.0, 5)
    hidden = params.network["params"]["hidden"]
    output = params.network["params"]["output"]
    by_hand = jnp.tanh(x @ hidden["kernel"] + hidden["bias"]) @ output["kernel"][:, 0] + output["bias"][0]
    assert float(tvnn.apply(params, x)) == pytest.approx(float(by_hand), rel=1e-12)
    batch = tvnn.apply(params, jnp.stack([x, 2 * x]))
    assert batch.shape == (2,)


def test_symmetric_tvnn_is_mirror_invariant_odd_and_the_average_of_the_four_evaluations():
    """apply_symmetric = ¼ [f(x) + f(Px) − f(−x) − f(−Px)] (P: right ↔ left) for a random network with non-zero
    standardisation: it is invariant under P, odd, zero at zero, and it is the average of the four evaluations
    (float64, to 1e-14 of the values' scale), while the network itself is neither."""
    params = tvnn.init(jax.random.key(1), input_mean=[0.3, -0.2, 0.1, 0.05, -0.04], input_scale=[2.0, 3.0, 0.5, 0.2,
                       0.3], output_mean=0.02, output_scale=0.4, dtype=jnp.float64)
    x = jax.random.normal(jax.random.key(2), (64, 5), jnp.float64) * jnp.asarray([20.0, 20.0, 1.0, 0.3, 0.3])
    mirrored = x[:, [1, 0, 2, 4, 3]]
    value = tvnn.apply_symmetric(params, x)
    assert np.max(np.abs(np.asarray(tvnn.apply(params, x) - tvnn.apply(params, mirrored)))) > 1e-3  # f is not
    # exactly, not only to rounding: P swaps the units' u and w, −x negates both (tvnn.apply_symmetric)
    np.testing.assert_array_equal(tvnn.apply_symmetric(params, mirrored), value)
    np.testing.assert_array_equal(tvnn.apply_symmetric(params, -x), -value)
    assert float(tvnn.apply_symmetric(params, jnp.zeros(5, jnp.float64))) == 0.0
    by_hand = 0.25 * (tvnn.apply(params, x) + tvnn.apply(params, mirrored) - tvnn.apply(params, -x)
                      - tvnn.apply(params, -mirrored))
    # the standardisation folded into the hidden layer, unit by unit: the same sum, other rounding
    np.testing.assert_allclose(value, by_hand, rtol=0, atol=1e-14 * float(np.max(np.abs(by_hand))))
    # and the one wider network its derivatives come from (tvnn.symmetric_layers)
    np.testing.assert_allclose(tvnn._symmetric_matmul(params, x), value, rtol=0,
                               atol=1e-14 * float(np.max(np.abs(by_hand))))


def test_symmetric_tvnn_derivatives_are_exact():
    """apply_symmetric's custom JVP (the wider network's derivatives, with symbolic zeros for what is not
    differentiated) against central differences of its own value in float64: with respect to the features, to the
    network's weights, and both in forward mode; the value under jax.jvp is the wider network's."""
    params = tvnn.init(jax.random.key(3), input_mean=[0.3, -0.2, 0.1, 0.05, -0.04], input_scale=[2.0, 3.0, 0.5, 0.2,
                       0.3], output_mean=0.02, output_scale=0.4, dtype=jnp.float64)
    x = jax.random.normal(jax.random.key(4), (16, 5), jnp.float64) * jnp.asarray([20.0, 20.0, 1.0, 0.3, 0.3])
    direction = jax.random.normal(jax.random.key(5), x.shape, jnp.float64)
    step = 1e-6

    def along(f, point, tangent):
        return (f(point + step * tangent) - f(point - step * tangent)) / (2 * step)

    loss = lambda z: jnp.sum(jnp.sin(tvnn.apply_symmetric(params, z)))  # noqa: E731
    gradient = jax.grad(loss)(x)
    np.testing.assert_allclose(jnp.sum(gradient * direction), along(loss, x, direction), rtol=1e-8)
    weights = params.network
    tangent = jax.tree.map(lambda w: jax.random.normal(jax.random.key(6), w.shape, w.dtype), weights)
    by_weights = lambda n: jnp.sum(jnp.sin(tvnn.apply_symmetric(params._replace(network=n), x)))  # noqa: E731
    weight_gradient = jax.grad(by_weights)(weights)
    directional = sum(jnp.sum(g * t) for g, t in zip(jax.tree.leaves(weight_gradient), jax.tree.leaves(tangent)))
    shifted = lambda sign: by_weights(jax.tree.map(lambda w, t: w + sign * step * t, weights, tangent))  # noqa: E731
    np.testing.assert_allclose(directional, (shifted(1.0) - shifted(-1.0)) / (2 * step), rtol=1e-7)
    value, forward = jax.jvp(lambda n, z: tvnn.apply_symmetric(params._replace(network=n), z), (weights, x),
                             (tangent, direction))
    np.testing.assert_array_equal(value, tvnn._symmetric_matmul(params, x))
    both = along(lambda s: tvnn.apply_symmetric(
        params._replace(network=jax.tree.map(lambda w, t: w + (s - 1.0) * t, weights, tangent)), x + (s - 1.0) * direction),
        jnp.float64(1.0), jnp.float64(1.0))
    np.testing.assert_allclose(forward, both, rtol=1e-7, atol=1e-12)


def test_with_the_symmetric_tvnn_the_mirrored_circle_is_the_mirror_image():
    """The tracked plant, sensors and controller are symmetric under the left–right mirror (x, y, φ) → (x, −y, −φ);
    with ``tvnn_symmetry = "mirror_odd"`` so is the whole loop: the clockwise circle (b = −0.4) from the mirrored
    start is the mirror image of the bundled counter-clockwise one (noise off, float64, 2 s), to 1e-9 m. With the
    shipped network as trained (``"none"``) it is not: the same comparison differed by more than 1e-6 m (checked
    when this test was written; not repeated here, its two extra compiles cost 15 s of the suite), and 20 s on
    loose sand with noise gave 0.018 m mean positioning error counter-clockwise against 0.031 m clockwise (0.010 m
    both ways with the symmetric network)."""
    import dataclasses
    from pathlib import Path

    from jaxtrack import config, engine, experiment

    root = Path(__file__).resolve().parent.parent
    quiet = ["experiment.dtype=float64", "experiment.duration=2.0"] + [
        f"sensors.{key}=0" for key in ("gyro_noise_std", "accel_noise_std", "gyro_bias_std", "accel_bias_std",
                                       "camera_noise_std")]

    def poses(symmetry, clockwise):
        cfg = config.load(root / "experiments" / "circle.toml", quiet + [f"controller.tvnn_symmetry={symmetry}"])
        name = next(iter(cfg.variants))
        built = experiment.build_variant(cfg.variants[name], experiment.config_directory(cfg), name)
        params, loop, initial = built.params, built.loop, built.initial_state
        if clockwise:
            controller = params.controller
            trajectory = controller.trajectory._replace(b=-controller.trajectory.b)
            params = params._replace(controller=controller._replace(trajectory=trajectory))
            pose = np.asarray(initial.pose) * np.asarray([1.0, -1.0, -1.0])
            initial = initial._replace(pose=jnp.asarray(pose))
            loop = dataclasses.replace(loop, controller=dataclasses.replace(loop.controller,
                                                                            initial_pose=tuple(float(v) for v in pose)))
        _, records = engine.rollout_jit(loop, params, initial, jax.random.key(0), built.num_steps, remat=False)
        return np.asarray(records.plant.pose)

    counter = poses("mirror_odd", False)
    assert np.ptp(counter[:, 1]) > 0.01  # it drove a piece of the circle
    np.testing.assert_allclose(poses("mirror_odd", True), counter * np.asarray([1.0, -1.0, -1.0]), rtol=0, atol=1e-9)


@pytest.mark.parametrize("symmetry", ["none", "mirror_odd"])
def test_training_round_trip_and_beats_a_constant(tmp_path, symmetry):
    config = tmp_path / "train.toml"
    config.write_text(
        "[data]\nrollouts = 12\nduration = 2.0\nstride = 8\n[fit]\nsteps = 300\nbatch_size = 512\n"
        f"validation_fraction = 0.25\nsymmetry = \"{symmetry}\"\n[output]\ncheckpoint = \"net\"\n"
    )
    report = train_tvnn.run(str(config), log=lambda *_: None)
    # Better than the best constant (RMSE = std of the target) on held-out rollouts. (Not better than the encoder
    # estimate: 300 steps on these 12 low-slip rollouts give 0.034 against 0.005 m/s; the shipped networks'
    # comparison is in the README.)
    assert report["validation_rmse"] < 0.5 * report["validation_constant_rmse"]
    # The checkpoint holds the fitted network: its outputs on the report's probe inputs, bitwise.
    loaded = tvnn.load(tmp_path / "net", dtype=jnp.float32)
    assert (tmp_path / "net" / "tvnn.json").exists()
    assert report["symmetry"] == symmetry
    evaluate = tvnn.apply_symmetric if symmetry == "mirror_odd" else tvnn.apply
    outputs = evaluate(loaded, jnp.asarray(report["probe_features"], jnp.float32))
    assert [float(v) for v in np.asarray(outputs)] == report["probe_outputs"]


def test_missing_checkpoint_is_a_one_line_error(tmp_path):
    with pytest.raises(ParameterError, match="controller.tvnn_checkpoint: no TVNN checkpoint"):
        tvnn.load(tmp_path / "nothing")


def test_shipped_checkpoint_loads_and_estimates_speed():
    params = tvnn.load("experiments/tvnn")
    # At 4 rad/s on both motors with no acceleration and small load the vehicle moves at about R θ̇ = 0.2 m/s.
    estimate = float(tvnn.apply(params, jnp.asarray([4.0, 4.0, 0.0, 0.05, 0.05])))
    assert 0.15 < estimate < 0.21


def test_auto_networks_hold_their_presets_and_an_override_off_the_training_ground_is_named():
    """``tvnn_checkpoint = "auto"`` gives each surface preset a network whose training ground (tvnn.json) holds the
    preset's coefficients: no note. A friction the network was not trained on is named with its range, in one line;
    the encoder estimate and the network fitted over all presets (``tvnn``, μ ∈ [0.3, 0.9]) need none."""
    from jaxtrack import config as config_lib
    from jaxtrack import experiment

    circle = experiment.SHIPPED_EXPERIMENTS / "circle.toml"
    for surface in experiment.TVNN_BY_SURFACE:
        resolved = config_lib.load(circle, [f"terrain.surface={surface}"]).variants["proposed"]
        assert experiment.tvnn_ground_note(resolved, circle.parent) is None, surface
    off = config_lib.load(circle, ["terrain.friction=0.8"]).variants["proposed"]
    note = experiment.tvnn_ground_note(off, circle.parent)
    assert "'tvnn_loose_ground'" in note and "terrain.friction = 0.8 outside [0.45, 0.55]" in note
    assert "shear_modulus" not in note and "\n" not in note
    for remedy in ("controller.velocity_source=encoder", "controller.tvnn_checkpoint=tvnn"):
        resolved = config_lib.load(circle, ["terrain.friction=0.8", remedy]).variants["proposed"]
        assert experiment.tvnn_ground_note(resolved, circle.parent) is None, remedy
    assert experiment.tvnn_training_ground(circle.parent / "no_such_network") == {}


def test_a_network_fitted_symmetric_and_evaluated_raw_is_noted(tmp_path):
    import json
    import shutil

    from jaxtrack import config as config_lib
    from jaxtrack import experiment

    circle = experiment.SHIPPED_EXPERIMENTS / "circle.toml"
    shipped = config_lib.load(circle, ["controller.tvnn_symmetry=none"]).variants["proposed"]
    assert experiment.tvnn_symmetry_note(shipped, circle.parent) is None  # fitted raw: no note either way
    fitted = tmp_path / "symmetric_net"
    shutil.copytree(circle.parent / "tvnn_loose_ground", fitted)
    document = json.loads((fitted / "tvnn.json").read_text())
    document["report"]["symmetry"] = "mirror_odd"
    (fitted / "tvnn.json").write_text(json.dumps(document))
    for symmetry, noted in (("none", True), ("mirror_odd", False)):
        resolved = config_lib.load(circle, [f"controller.tvnn_checkpoint={fitted}",
                                            f"controller.tvnn_symmetry={symmetry}"]).variants["proposed"]
        note = experiment.tvnn_symmetry_note(resolved, circle.parent)
        assert (note is not None) == noted, symmetry
        if noted:
            assert "'symmetric_net'" in note and "controller.tvnn_symmetry = 'none'" in note and "\n" not in note


@pytest.mark.parametrize(
    "text, named",
    [
        ("[data]\nrollouts = 0\n", "data.rollouts"),
        ("[data]\nfriction = [0.9, 0.3]\n", "data.friction"),
        ("[fit]\nlearning_rate = -1.0\n", "fit.learning_rate"),
        ("[fit]\nbogus = 1\n", "fit.bogus"),
        ("[fit]\nsymmetry = \"odd\"\n", "fit.symmetry"),
    ],
)
def test_bad_training_config(tmp_path, text, named):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
        train_tvnn.load_config(path)


def test_trajectory_presets_are_the_papers():
    circle = trajectories.preset("circle", jnp.float64)
    position, velocity, _ = trajectories.command(circle, jnp.asarray(5.0))
    assert float(position[0]) == pytest.approx(0.4 * math.sin(0.5 * math.pi))
    assert float(position[1]) == pytest.approx(-0.4 * math.cos(0.5 * math.pi))
    assert float(jnp.hypot(velocity[0], velocity[1])) == pytest.approx(0.04 * math.pi)
    quadratic = trajectories.preset("quadratic", jnp.float64)
    position, _, acceleration = trajectories.command(quadratic, jnp.asarray(10.0))
    np.testing.assert_allclose(np.asarray(position[:2]), [0.4, 0.8])
    assert float(acceleration[1]) == pytest.approx(0.016)
    turning = trajectories.preset("turning", jnp.float64)
    assert float(trajectories.command(turning, jnp.asarray(10.0))[0][2]) == pytest.approx(math.pi)
    linear = trajectories.preset("linear", jnp.float64)
    np.testing.assert_allclose(np.asarray(trajectories.command(linear, jnp.asarray(0.0))[0][:2]), [0.05, -0.025])
    np.testing.assert_allclose(np.asarray(trajectories.initial_pose(circle)), [0.0, -0.4, 0.0], atol=1e-15)
