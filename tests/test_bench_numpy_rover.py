"""The NumPy rover loop (``jaxtrack.bench_numpy_rover``, the reference of ``jaxtrack bench --loop rover``) is the JAX
loop of ``experiments/pdw_task1.toml``: the same trajectory to rounding with the sensor noise off, and the same
backward-Euler linearisation (residual, Jacobian, linearised contact) as ``jaxtrack.plants.rover._linearise_step``.

Float64 (conftest). Tolerances come from measurement (jax 0.10.2, NumPy 2.4, this 2-core VM), see the comments.
"""

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack import bench, bench_numpy_rover, engine, experiment
from jaxtrack import config as config_lib
from jaxtrack import terramechanics as tm
from jaxtrack.plants import rover

F64 = jnp.float64
NO_NOISE = ("sensors.force_noise_std=0", "sensors.force_bias_std=0", "experiment.dtype=float64")


def _built(variant, *sets):
    path = experiment.SHIPPED_EXPERIMENTS / bench.ROVER_CONFIG
    cfg = config_lib.load(path, [*NO_NOISE, *sets])
    return experiment.build_variant(cfg.variants[variant], path.parent, variant)


def _stack(*trees):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def _over_time(record_leaf, final_leaf):
    """(N + 1, B, ...) from the record's (B, N, ...) states at t_0 … t_{N−1} and the final (B, ...) state."""
    return np.concatenate([np.swapaxes(np.asarray(record_leaf), 0, 1), np.asarray(final_leaf)[None]])


def _close(actual, desired, relative, floor=0.0):
    """|actual − desired| ≤ relative × max(max|desired|, floor) elementwise: a tolerance relative to the quantity's
    scale (``floor``: the smallest scale, in the quantity's unit, for quantities that are near zero)."""
    desired = np.asarray(desired)
    np.testing.assert_allclose(actual, desired, rtol=0, atol=relative * max(np.max(np.abs(desired)), floor))


def test_numpy_rover_loop_is_the_jax_loop():
    """Noise off, float64: 150 control steps (1.5 s, 300 plant sub-steps of 5 ms) of five rollouts with their own
    plant and controller parameters — pdw_task1's IKC and VFC on HIT-LSS1 (the bench's loop), VFC on Ishigami's
    regolith (rear sinkage λ = 0.9, its own K_y, c₁, c₂), IKC on LETE sand with a slip-dependent sinkage exponent
    (n₁ = 0.3), VFC with the lateral slip relaxing over σ = 0.03 m — in NumPy reproduce the engine's batched rollout
    tick by tick.

    Tolerances. Measured differences: poses ≤ 3e-17 m (a few ulps of the 0.08 m driven), body velocities ≤ 6e-17
    m/s, wheel speeds ≤ 1.4e-16 rad/s, the ticks' wheel forces ≤ 4.3e-14 N (5e-16 of the 83 N peak), the ADRC states
    ≤ 4e-15 of their scales. The loop is insensitive to where the step's Newton solve exits: with every exit
    tolerance 100× looser in the NumPy loop the poses moved by ≤ 2.3e-15 m and the lateral forces by ≤ 6.4e-12 N, so
    a converged correction accepted on one side and not on the other (rounding at the exit test) stays far below the
    bounds used here: 1e-12 m (and m/s, rad/s, rad, and for slips) on the states, 1e-11 of each quantity's peak on
    forces and torques, and of max(peak, 1) on the controller states. A discrepancy in the model shows well above
    them: a 1e-9 relative change of the mass moved the poses by 1.4e-12 m and the forces by 4.9e-9 N, a 1e-6 change
    of K_y 2.9e-9 m, a 10 % error in the step's Jacobian 6e-6 m.
    """
    cases = [
        _built("ikc"),
        _built("vfc"),
        _built("vfc", "terrain.soil=ishigami_regolith"),
        _built("ikc", "terrain.soil=lete_sand", "terrain.n1=0.3"),
        _built("vfc", "vehicle.lateral_relaxation_length=0.03"),
    ]
    batch, steps = len(cases), 150
    loop = cases[0].loop
    params, start = _stack(*(b.params for b in cases)), _stack(*(b.initial_state for b in cases))
    keys = jax.random.split(jax.random.PRNGKey(3), batch)
    final, record = jax.jit(
        lambda p, s, k: engine.batch_rollout(loop, p, s, k, steps, params_axes=0, state_axes=0)
    )(params, start, keys)
    np_final, trace = bench_numpy_rover.rollout(
        params, start, batch, steps, control_period=loop.control_period, substeps=loop.substeps, dtype=np.float64,
        record=True,
    )
    poses = _over_time(record.plant.pose, final.plant.pose)
    steer = _over_time(record.plant.steer_angle, final.plant.steer_angle)
    lateral = np.swapaxes(np.asarray(record.output.lateral_force), 0, 1)
    assert np.min(poses[-1, :, 0]) > 0.07  # every rover drove
    assert np.min(np.abs(steer[-1, [1, 2]] - 0.05)) > 5e-3  # VFC steered the PDW out of its 0.05 rad offset
    assert np.max(np.abs(lateral[:, :, 2])) > 1.0  # with lateral forces on the PDW
    np.testing.assert_allclose(trace.pose, poses, rtol=0, atol=1e-12)
    np.testing.assert_allclose(trace.steer_angle, steer, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        trace.body_velocity, _over_time(record.plant.body_velocity, final.plant.body_velocity), rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(
        trace.wheel_speed, _over_time(record.plant.wheel_speed, final.plant.wheel_speed), rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(trace.wheel_speed_command, np.swapaxes(np.asarray(record.control.wheel_speed), 0, 1),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(trace.steer_command, np.swapaxes(np.asarray(record.control.steer_angle), 0, 1),
                               rtol=0, atol=1e-12)
    _close(trace.drawbar_pull, np.swapaxes(np.asarray(record.output.drawbar_pull), 0, 1), 1e-11)
    _close(trace.lateral_force, lateral, 1e-11)
    np.testing.assert_allclose(np_final.plant.motor_integral, final.plant.motor_integral, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np_final.plant.wheel_angle, final.plant.wheel_angle, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np_final.plant.lateral_slip, final.plant.lateral_slip, rtol=0, atol=1e-12)
    assert np.max(np.abs(np.asarray(final.plant.lateral_slip[4]))) > 1e-3  # the relaxing rollout's slips moved
    output, np_output = final.plant_output, np_final.plant_output
    for name in ("drawbar_pull", "lateral_force", "soil_torque", "motor_torque", "load", "internal_force",
                 "internal_torque"):
        _close(getattr(np_output, name), getattr(output, name), 1e-11)
    for name in ("slip", "slip_angle", "sinkage"):
        np.testing.assert_allclose(getattr(np_output, name), getattr(output, name), rtol=0, atol=1e-12)
    # A difference quotient of the velocities over one sub-step: their bound over h.
    h = loop.control_period / loop.substeps
    np.testing.assert_allclose(np_output.specific_force, output.specific_force, rtol=0, atol=1e-12 / h)
    np.testing.assert_array_equal(np_output.unconverged, output.unconverged)
    for loop_name in ("drawbar_pull", "lateral_force"):
        # TD, ESO, fal sum and NLSEF output in units of N (and N/s); the TD has settled at the zero reference.
        for got, want in zip(getattr(np_final.controller, loop_name), getattr(final.controller, loop_name)):
            _close(got, want, 1e-11, floor=1.0)


def test_linearisation_is_the_jax_linearisation():
    """One backward-Euler linearisation (residual, its 9×9 Jacobian, the contact and its Jacobian) of the NumPy loop
    against ``rover._linearise_step`` (``jax.jacfwd`` through the wheel model and the implicit entry angle), on two
    soils and on rollouts that the loop test does not reach: reversing, a wheel spinning against its travel (slips
    beyond ±1, in the soft clip's tails), near rest (speeds below ε), steering fast, 8° slope; four of the six rows
    with the lateral slip relaxing (σ = 0.02 m) from random slips at the step's start.

    Tolerance: measured, every part agrees to ≤ 1.5e-15 of its largest entry (the slip's Jacobian; the residual and
    the 9×9 Jacobian ≤ 4e-16). Entry by entry the largest relative differences, up to ~5e-10, are the V_x-derivatives
    of wheels in the soft clip's tails, where ∂F/∂s and ∂F/∂θ₁ dθ₁/ds nearly cancel (the wheel model's values are
    themselves noisy at ~1e-13 N there: finite differences cannot tell which side is closer), but they are small
    entries. Bound: 1e-13 of each part's largest entry, ~70× the measured; a 1 % error in one derivative term is
    orders of magnitude above it.
    """
    rng = np.random.default_rng(7)
    rows, dt = 6, 0.005
    soils = [tm.soil("hit_lss1", F64), tm.soil("ishigami_regolith", F64)]
    params = _stack(*(rover.default_params(soils[i % 2], 8.0 * (i % 3 == 2), F64, steer_offset=0.05,
                                           lateral_relaxation_length=0.02 * (i % 3 != 0))  # 4 rows relaxing
                      for i in range(rows)))
    velocity = np.array([[0.05, 0.002, 0.01], [-0.03, 0.004, -0.05], [0.002, -0.001, 0.02],
                         [0.05, -0.01, 0.2], [0.001, 0.0005, -0.004], [0.06, 0.0, 0.0]])
    wheel_speed = velocity[:, :1] / 0.14 + rng.normal(0.0, 0.05, (rows, 3))
    wheel_speed[1] = [0.3, -0.3, 0.1]  # reversing body, wheels against their travel
    wheel_speed[3, 0] = -0.2
    integral = rng.normal(0.0, 1e-3, (rows, 3))
    fast = np.concatenate([velocity, wheel_speed, integral], axis=-1)
    point = fast + rng.normal(0.0, 1e-3, fast.shape) * np.array([1, 1, 1, 10, 10, 10, 0.1, 0.1, 0.1])
    heading, steer = rng.uniform(-2.0, 2.0, rows), rng.uniform(-0.6, 0.6, rows)
    steer_rate = np.array([0.0, 0.3, -0.5, 0.1, 0.0, 0.02])
    command = rng.normal(0.39, 0.1, (rows, 3))
    loads = jax.vmap(rover.wheel_loads)(params, jnp.asarray(heading), jnp.asarray(steer))
    previous_slip = rng.normal(0.0, 0.05, (rows, 3))
    frozen = rover._Frozen(loads, *(jnp.asarray(x) for x in (steer, steer_rate, heading, command, previous_slip)),
                           jnp.full(rows, dt))
    want = jax.jit(jax.vmap(lambda p, f, z, x: rover._linearise_step(p, f, z, dt, x)))(params, frozen, fast, point)

    constants = bench_numpy_rover.PlantConstants(params, np.float64, rows)
    np_frozen = bench_numpy_rover._frozen(constants, np.asarray(loads), steer, steer_rate, heading, command,
                                          previous_slip, np.float64(dt))
    got = bench_numpy_rover._linearise(constants, np_frozen, fast, np.float64(dt), point)
    for got_part, want_part in zip(got[:2] + got[2] + got[3], want[:2] + tuple(want[2]) + tuple(want[3])):
        _close(got_part, want_part, 1e-13)

