"""Supervised data for the TVNN: closed-loop rollouts in simulation with ground-truth v_x.

Each rollout drives the tracked vehicle with the crawler-velocity controller on a randomly drawn surface (μ, K, μ_t
and f_r uniform in the configured ranges) with a randomly drawn reference (speed, ramp, turn). The TVNN features are
then computed from the *recorded measurements and torques* by exactly the filters the position controller runs
(:func:`jaxtrack.controllers.position.motor_velocity_step`, the Tustin motor DOB), so the network sees in training
what it sees in the loop. The target is the true v_x of the plant at the same tick.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtrack import engine, sensors
from jaxtrack.controllers import crawler_velocity
from jaxtrack.controllers.position import motor_velocity_step, tvnn_features
from jaxtrack.observers import first_order
from jaxtrack.plants import tracked


class DataSpec(NamedTuple):
    """Ranges of the random draws (static Python floats) and sizes."""

    rollouts: int = 512
    duration: float = 8.0
    stride: int = 4
    friction: tuple[float, float] = (0.3, 0.9)
    shear_modulus: tuple[float, float] = (0.005, 0.03)
    lateral_friction: tuple[float, float] = (0.3, 0.8)
    rolling_resistance: tuple[float, float] = (0.02, 0.12)
    speed: tuple[float, float] = (-0.35, 0.35)
    ramp_time: tuple[float, float] = (0.2, 3.0)
    yaw_rate: tuple[float, float] = (-1.0, 1.0)
    control_period: float = 0.003
    substeps: int = 6
    dob_cutoff: float = 188.4
    velocity_filter_cutoff: float = 188.4
    observer_method: str = "tustin"


def _uniform(key, bounds, shape=()):
    # float32 explicitly: the data are float32 whether or not jax_enable_x64 is set.
    return jax.random.uniform(key, shape, jnp.float32, minval=bounds[0], maxval=bounds[1])


def draw_params(spec: DataSpec, key):
    """(plant params, controller params) batched over ``spec.rollouts`` random draws."""
    n = spec.rollouts
    keys = jax.random.split(key, 8)
    base = tracked.default_params("concrete")
    plant = base._replace(
        friction=_uniform(keys[0], spec.friction, (n,)),
        shear_modulus=_uniform(keys[1], spec.shear_modulus, (n,)),
        lateral_friction=_uniform(keys[2], spec.lateral_friction, (n,)),
        rolling_resistance=_uniform(keys[3], spec.rolling_resistance, (n,)),
    )
    turn_start = _uniform(keys[6], (0.0, spec.duration), (n,))
    control = crawler_velocity.default_params(control_period=spec.control_period)._replace(
        speed=_uniform(keys[4], spec.speed, (n,)),
        ramp_time=_uniform(keys[5], spec.ramp_time, (n,)),
        yaw_rate=_uniform(keys[7], spec.yaw_rate, (n,)),
        turn_start=turn_start,
        turn_end=turn_start + _uniform(jax.random.fold_in(key, 99), (0.5, 4.0), (n,)),
    )
    return plant, control


def features_from_record(record, sensor_pose_dtype, spec: DataSpec, motor_inertia):
    """(N, 5) TVNN features of one rollout from its record, with the position controller's filters."""
    period = spec.control_period

    def step(carry, inputs):
        filtered, previous_angle, dob_state, previous_torque = carry
        angle, accel, torque = inputs
        velocity = motor_velocity_step(filtered, angle, previous_angle, spec.velocity_filter_cutoff, period)
        dob_state, dob = first_order.disturbance_step(
            dob_state, previous_torque, velocity, motor_inertia, spec.dob_cutoff, period, spec.observer_method
        )
        return (velocity, angle, dob_state, torque), tvnn_features(velocity, accel[0], dob)

    angles = record.measurement.encoder_angle
    zeros2 = jnp.zeros(2, sensor_pose_dtype)
    init = (zeros2, angles[0], first_order.lowpass_init(zeros2), zeros2)
    _, features = jax.lax.scan(step, init, (angles, record.measurement.accel, record.control))
    return features


def generate(spec: DataSpec, key):
    """(features (M, 5), targets (M,)) from ``spec.rollouts`` random closed-loop rollouts, every ``stride``-th tick
    after the first 0.1 s (the filters' start-up)."""
    loop = engine.ClosedLoop(
        tracked.TrackedVehicle(), sensors.TrackedSensors(), crawler_velocity.CrawlerVelocityController(),
        spec.control_period, spec.substeps,
    )
    plant, control = draw_params(spec, jax.random.fold_in(key, 0))
    params = engine.LoopParams(plant, sensors.default_params(), control)
    axes = engine.LoopParams(
        jax.tree.map(lambda x: 0 if x.ndim else None, plant), None, jax.tree.map(lambda x: 0 if x.ndim else None, control)
    )
    keys = jax.random.split(jax.random.fold_in(key, 1), spec.rollouts)
    steps = int(round(spec.duration / spec.control_period))

    def run(params, keys):
        _, record = engine.batch_rollout(
            loop, params, tracked.rest_state(), keys, steps, params_axes=axes, state_axes=None, remat=False
        )
        features = jax.vmap(lambda r: features_from_record(r, jnp.float32, spec, plant.motor_inertia))(record)
        skip = int(0.1 / spec.control_period)
        return features[:, skip::spec.stride], record.plant.body_velocity[:, skip::spec.stride, 0]

    features, targets = engine.jit_for_loop(run, loop)(params, keys)
    return features.reshape(-1, features.shape[-1]), targets.reshape(-1)
