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


def test_training_round_trip_and_beats_a_constant(tmp_path):
    config = tmp_path / "train.toml"
    config.write_text(
        "[data]\nrollouts = 12\nduration = 2.0\nstride = 8\n[fit]\nsteps = 300\nbatch_size = 512\n"
        "validation_fraction = 0.25\n[output]\ncheckpoint = \"net\"\n"
    )
    report = train_tvnn.run(str(config), log=lambda *_: None)
    # Better than predicting the mean speed (RMSE = std of the target) on held-out rollouts.
    assert report["validation_rmse"] < 0.5 * report["validation_mean_abs_speed"] + 1e-9
    loaded = tvnn.load(tmp_path / "net", dtype=jnp.float32)
    assert (tmp_path / "net" / "tvnn.json").exists()
    x = jnp.ones(5, jnp.float32)
    again = tvnn.load(tmp_path / "net", dtype=jnp.float32)
    assert float(tvnn.apply(loaded, x)) == float(tvnn.apply(again, x))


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


@pytest.mark.parametrize(
    "text, named",
    [
        ("[data]\nrollouts = 0\n", "data.rollouts"),
        ("[data]\nfriction = [0.9, 0.3]\n", "data.friction"),
        ("[fit]\nlearning_rate = -1.0\n", "fit.learning_rate"),
        ("[fit]\nbogus = 1\n", "fit.bogus"),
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
