"""Sensors (paper 1, Table 2): 3072-count encoders, IMU with per-rollout biases, 60 fps camera in the 3 ms loop,
and the reproducibility of every random draw from the rollout key. Float64 (conftest)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack import engine, sensors
from jaxtrack.controllers import crawler_velocity
from jaxtrack.errors import ParameterError
from jaxtrack.plants import tracked

F64 = jnp.float64
PERIOD = 0.003  # [s] control period of paper 1
RESOLUTION = 2 * np.pi / 3072  # [rad] one encoder count

LOOP = engine.ClosedLoop(
    tracked.TrackedVehicle(), sensors.TrackedSensors(), crawler_velocity.CrawlerVelocityController(), PERIOD, 6
)


def loop_params(**sensor_overrides):
    return engine.LoopParams(
        tracked.default_params("carpet", F64),
        sensors.default_params(F64, **sensor_overrides),
        crawler_velocity.default_params(F64, turn_start=0.2, turn_end=2.0),
    )


def run(params, key, num_steps):
    return engine.rollout_jit(LOOP, params, tracked.rest_state(dtype=F64), key, num_steps)


# --------------------------------------------------------------------------------------------------------------
# Encoders


def test_encoder_quantises_to_3072_counts_per_revolution():
    counts = np.arange(-5000, 5000, 7)
    # Angles inside each count (not on its edges, where floor(x/res) is decided by rounding of x/res).
    for offset in (0.01, 0.5, 0.99):
        angles = jnp.asarray((counts + offset) * RESOLUTION, F64)
        readings = np.asarray(sensors.quantise_angle(angles, 3072.0))
        np.testing.assert_allclose(readings, counts * RESOLUTION, rtol=1e-14, atol=1e-15)
    # One sensor step: the reading is the angle floored to the count below, within [angle − res, angle].
    angles = jnp.asarray(np.random.default_rng(0).uniform(-50, 50, 10000), F64)
    readings = np.asarray(sensors.quantise_angle(angles, 3072.0))
    counts = readings / RESOLUTION
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-7)
    gap = np.asarray(angles) - readings
    assert np.all(gap >= -1e-12) and np.all(gap < RESOLUTION + 1e-12)
    assert np.unique(np.round(counts)).size > 9000  # not collapsed to a coarser grid


def test_encoder_readings_in_a_rollout_are_the_quantised_sprocket_angles():
    _, record = run(loop_params(), jax.random.PRNGKey(0), 400)
    angle = np.asarray(record.plant.sprocket_angle)
    reading = np.asarray(record.measurement.encoder_angle)
    assert angle.max() > 1.0  # the sprockets turned [rad]
    np.testing.assert_array_equal(reading, np.floor(angle / RESOLUTION) * RESOLUTION)
    # Encoders carry no noise: the same plant trajectory reads the same counts under another key.
    _, other = run(loop_params(), jax.random.PRNGKey(1), 400)
    np.testing.assert_array_equal(np.asarray(other.measurement.encoder_angle), reading)


# --------------------------------------------------------------------------------------------------------------
# Camera


def test_camera_delivers_60_fps_inside_the_3_ms_loop_and_holds_in_between():
    seconds = 3
    ticks = round(seconds / PERIOD)  # 1000 ticks, t = 0 … 2.997 s
    _, record = run(loop_params(camera_noise_std=0.0), jax.random.PRNGKey(3), ticks)
    fresh = np.asarray(record.measurement.camera_fresh)
    camera = np.asarray(record.measurement.camera_position)
    pose = np.asarray(record.plant.pose[:, :2])
    fresh_ticks = np.flatnonzero(fresh == 1.0)
    assert set(np.unique(fresh)) <= {0.0, 1.0}
    # Frame 0 is taken at init (t = 0); frames 1 … 179 arrive inside [0, 3 s): 60 per second, 59 + 60 + 60.
    assert fresh_ticks.size == 60 * seconds - 1
    for second in range(seconds):
        in_second = (fresh_ticks * PERIOD >= second) & (fresh_ticks * PERIOD < second + 1 - 1e-9)
        assert in_second.sum() == (59 if second == 0 else 60)
    # Frame n arrives at the first tick at or after n/60 s: tick ceil(50 n / 9) exactly (jitter < one period).
    frames = np.arange(1, 60 * seconds)
    np.testing.assert_array_equal(fresh_ticks, -(-50 * frames // 9))
    jitter = fresh_ticks * PERIOD - frames / 60.0
    assert np.all(jitter > -1e-12) and np.all(jitter < PERIOD)
    # Noise-free: a fresh frame is the true position at that tick; in between, the last frame is held.
    np.testing.assert_array_equal(camera[fresh_ticks], pose[fresh_ticks])
    held = np.flatnonzero(fresh == 0.0)[1:]
    np.testing.assert_array_equal(camera[held], camera[held - 1])
    assert np.all(camera[0] == pose[0])  # the init frame
    assert np.max(np.abs(np.diff(camera[fresh_ticks], axis=0))) > 0  # it is moving, so holding is visible


def test_camera_noise_has_its_std_and_changes_only_with_fresh_frames():
    _, record = run(loop_params(camera_noise_std=0.002), jax.random.PRNGKey(5), 1000)
    fresh = np.asarray(record.measurement.camera_fresh) == 1.0
    error = np.asarray(record.measurement.camera_position - record.plant.pose[:, :2])[fresh]
    # 179 frames × 2 axes: the sample std of N(0, 2 mm²) lies within ±25 % at > 4 sigma (std error 5.3 %).
    assert 0.0015 < error.std() < 0.0025 and abs(error.mean()) < 0.0007


# --------------------------------------------------------------------------------------------------------------
# Keys


def test_same_key_gives_bitwise_identical_measurements_and_different_keys_different_noise():
    params = loop_params()
    _, first = run(params, jax.random.PRNGKey(11), 300)
    _, again = run(params, jax.random.PRNGKey(11), 300)
    _, other = run(params, jax.random.PRNGKey(12), 300)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    measured, changed = first.measurement, other.measurement
    # Every tick's gyro and accelerometer sample differs; so do the camera frames.
    assert np.all(np.asarray(measured.gyro) != np.asarray(changed.gyro))
    assert np.all(np.asarray(measured.accel) != np.asarray(changed.accel))
    assert np.all(np.asarray(measured.camera_position) != np.asarray(changed.camera_position))
    # The noise streams of neighbouring ticks are independent (fold_in per tick): lag-1 correlation near 0.
    noise = np.asarray(measured.gyro - first.plant.body_velocity[:, 2])
    noise = noise - noise.mean()
    assert abs(np.corrcoef(noise[1:], noise[:-1])[0, 1]) < 0.25  # 299 pairs: std error 0.058


def test_sensor_step_is_a_pure_function_of_its_key():
    params = sensors.default_params(F64)
    plant = tracked.rest_state(dtype=F64)._replace(body_velocity=jnp.asarray([0.1, 0.0, 0.3], F64))
    output = tracked.zero_output(tracked.default_params("carpet", F64), plant)
    state = sensors.init(params, plant, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(99)
    _, first = sensors.step(params, state, plant, output, jnp.asarray(0.5, F64), key)
    _, again = sensors.step(params, state, plant, output, jnp.asarray(0.5, F64), key)
    _, other = sensors.step(params, state, plant, output, jnp.asarray(0.5, F64), jax.random.PRNGKey(100))
    for a, b in zip(first, again):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(first.gyro) != float(other.gyro)


# --------------------------------------------------------------------------------------------------------------
# IMU


def test_imu_bias_is_constant_within_a_rollout_and_differs_between_rollouts():
    params = loop_params(gyro_noise_std=0.0, accel_noise_std=0.0, gyro_bias_std=0.01, accel_bias_std=0.05)
    biases = []
    for seed in (21, 22):
        final, record = run(params, jax.random.PRNGKey(seed), 400)
        gyro_error = np.asarray(record.measurement.gyro - record.plant.body_velocity[:, 2])
        np.testing.assert_allclose(gyro_error, gyro_error[0], rtol=0, atol=1e-15)
        assert float(final.sensors.gyro_bias) == pytest.approx(gyro_error[0], abs=1e-15)
        # The accelerometer at tick k reads the plant output averaged over the previous period (tick k − 1),
        # and zero_output at k = 0: the difference is the constant bias.
        previous = np.concatenate([np.zeros((1, 2)), np.asarray(record.output.specific_force[:-1])])
        accel_error = np.asarray(record.measurement.accel) - previous
        np.testing.assert_allclose(accel_error, np.broadcast_to(accel_error[0], accel_error.shape), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(final.sensors.accel_bias), accel_error[0], atol=1e-12)
        assert np.max(np.abs(previous)) > 0.05  # the specific force did vary [m/s²]
        biases.append((gyro_error[0], *accel_error[0]))
    assert all(b != 0.0 for b in biases[0]) and all(a != b for a, b in zip(*biases))


def test_imu_bias_and_noise_have_their_stds():
    params = sensors.default_params(F64, gyro_bias_std=0.002, accel_bias_std=0.02)
    plant = tracked.rest_state(dtype=F64)
    keys = jax.random.split(jax.random.PRNGKey(7), 4000)
    states = jax.vmap(sensors.init, in_axes=(None, None, 0))(params, plant, keys)
    # 4000 draws: the sample std is within ±6 % at > 4 sigma (std error 1.1 %); the mean within 4 sigma.
    for samples, std in ((np.asarray(states.gyro_bias), 0.002), (np.asarray(states.accel_bias).ravel(), 0.02)):
        assert abs(samples.std() / std - 1) < 0.06
        assert abs(samples.mean()) < 4 * std / np.sqrt(samples.size)
    output = tracked.zero_output(tracked.default_params("carpet", F64), plant)
    one_state = jax.tree.map(lambda x: x[0], states)
    step = jax.vmap(sensors.step, in_axes=(None, None, None, None, None, 0))
    _, measurement = step(params, one_state, plant, output, jnp.asarray(0.0, F64), keys)
    gyro_noise = np.asarray(measurement.gyro) - float(one_state.gyro_bias)
    assert abs(gyro_noise.std() / 0.005 - 1) < 0.06
    # The start-up calibration: the mean of N gyro samples at standstill misses the bias by σ_g/√N.
    calibration_error = np.asarray(states.gyro_offset - states.gyro_bias)
    assert abs(calibration_error.std() / (0.005 / np.sqrt(500.0)) - 1) < 0.06
    np.testing.assert_array_equal(np.asarray(measurement.gyro_offset), float(one_state.gyro_offset))


def test_validate_sensor_params_names_the_field():
    sensors.validate_params(sensors.default_params(F64))
    for override, field in (
        ({"counts_per_rev": 0.0}, "counts_per_rev"),
        ({"gyro_noise_std": -1.0}, "gyro_noise_std"),
        ({"camera_rate": float("nan")}, "camera_rate"),
    ):
        with pytest.raises(ParameterError, match=rf"^sensors\.{field}: "):
            sensors.validate_params(sensors.default_params(F64, **override))
