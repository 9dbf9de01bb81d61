"""The closed-loop engine: sub-step convergence of a 5 s closed loop, batching (vmap over any leaf) against single
rollouts, jit vs eager, no retracing, gradients through the closed loop against finite differences and forward
mode, and the loop's evaluation order. Float64 (conftest) unless a test says float32."""

import dataclasses
import functools
import re
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.tree_util import keystr, tree_flatten_with_path

from jaxtrack import engine, sensors
from jaxtrack.controllers import crawler_velocity
from jaxtrack.errors import ParameterError
from jaxtrack.plants import tracked

F64 = jnp.float64
PERIOD = 0.003  # [s]


def make_loop(substeps=6, plant=None):
    return engine.ClosedLoop(
        plant or tracked.TrackedVehicle(),
        sensors.TrackedSensors(),
        crawler_velocity.CrawlerVelocityController(),
        PERIOD,
        substeps,
    )


def loop_params(dtype=F64, surface="carpet", **sensor_overrides):
    return engine.LoopParams(
        tracked.default_params(surface, dtype),
        sensors.default_params(dtype, **sensor_overrides),
        # The default reference (0.2 m/s after a 1 s ramp) with the turn moved into the first seconds.
        crawler_velocity.default_params(dtype, turn_start=0.5, turn_end=3.5),
    )


def unbatched_axes(params):
    """An in_axes pytree of None for every leaf of ``params``."""
    return jax.tree.map(lambda _: None, params)


# --------------------------------------------------------------------------------------------------------------
# Sub-step convergence


@pytest.mark.parametrize("surface", ["carpet", "concrete"])
def test_halving_the_plant_substep_changes_a_5_s_closed_loop_by_less_than_1_mm(surface):
    # Default sensors: noise on (same key for both runs) and the 3072-count encoder quantisation kept. The
    # crawler velocity PI reads only the encoders, so the noise cannot amplify; the quantisation can: a ~1e-5 m
    # difference in sprocket travel flips a count now and then (measured: 79 of 3334 readings differ between 6 and
    # 12 sub-steps on carpet, 87 on concrete), each flip a 0.034 m/s step in the measured speed. The loop absorbs
    # them: the pose differs by at most 5.1e-5 m (carpet) and 5.4e-5 m (concrete) over 5 s, the same as without
    # quantisation (next test), so the flips do not amplify here. Before the body update used the crawler solve's
    # own reaction force: 7.7e-4 m with 578 flips (carpet), 3.1e-3 m with 1339 flips (concrete).
    num_steps = round(5.0 / PERIOD)
    params = loop_params(surface=surface)
    key = jax.random.PRNGKey(2024)
    rest = tracked.rest_state(dtype=F64)
    _, coarse = engine.rollout_jit(make_loop(6), params, rest, key, num_steps)
    _, fine = engine.rollout_jit(make_loop(12), params, rest, key, num_steps)
    coarse_pose, fine_pose = np.asarray(coarse.plant.pose), np.asarray(fine.plant.pose)
    assert np.hypot(*coarse_pose[-1, :2]) > 0.5 and abs(coarse_pose[-1, 2]) > 0.5  # drove and turned
    difference = np.hypot(*(coarse_pose[:, :2] - fine_pose[:, :2]).T)
    assert difference.max() < 1e-3
    flips = np.sum(np.asarray(coarse.measurement.encoder_angle) != np.asarray(fine.measurement.encoder_angle))
    assert flips < 0.1 * 2 * num_steps  # quantisation flips stay occasional (measured 2.4–2.6 %)


def test_substep_halving_without_quantisation_is_first_order_and_far_below_1_mm():
    # Encoder resolution 2π/1e12 makes a flip a 1e-10 m/s speed step: the difference then measures the
    # integrator alone and halves with the sub-step (measured 5.0e-5 m for 6 → 12, ratio 2.000 to 12 → 24).
    num_steps = round(5.0 / PERIOD)
    params = loop_params(counts_per_rev=1e12)
    key, rest = jax.random.PRNGKey(0), tracked.rest_state(dtype=F64)
    poses = [
        np.asarray(engine.rollout_jit(make_loop(n), params, rest, key, num_steps)[1].plant.pose) for n in (6, 12, 24)
    ]
    first = np.max(np.hypot(*(poses[0][:, :2] - poses[1][:, :2]).T))
    second = np.max(np.hypot(*(poses[1][:, :2] - poses[2][:, :2]).T))
    assert first < 1e-4
    assert 1.7 < first / second < 2.3, (first, second)


# --------------------------------------------------------------------------------------------------------------
# Batching


def assert_trees_close(batched, single, index, rtol, context="", rtol_by_leaf=None):
    """Leaf ``index`` of every batched leaf equals the single-rollout leaf: floats to ``rtol`` of the leaf's largest
    magnitude, integers exactly. A leaf whose largest magnitude is below 1e-3 (SI units) is roundoff around an exact
    zero (e.g. the lateral force while driving straight, ~1e-24 N) and is compared against that 1e-3 scale."""
    for (path, b), s in zip(tree_flatten_with_path(batched)[0], jax.tree.leaves(single)):
        name = keystr(path)
        b, s = np.asarray(b[index]), np.asarray(s)
        assert b.shape == s.shape and b.dtype == s.dtype, name
        if b.dtype.kind != "f":
            np.testing.assert_array_equal(b, s, err_msg=f"{context}{name}")
            continue
        scale = max(float(np.max(np.abs(s), initial=0.0)), 1e-3)
        tolerance = next((t for suffix, t in (rtol_by_leaf or {}).items() if name.endswith(suffix)), rtol)
        error = float(np.max(np.abs(b - s), initial=0.0)) / scale
        assert error <= tolerance, f"{context}{name}: relative error {error:.3e} > {tolerance:g}"


FRICTIONS = [0.4, 0.5, 0.6, 0.7]


def friction_batch(dtype):
    base = loop_params(dtype)
    batched = base._replace(plant=base.plant._replace(friction=jnp.asarray(FRICTIONS, dtype)))
    axes = unbatched_axes(base)._replace(plant=unbatched_axes(base.plant)._replace(friction=0))
    return base, batched, axes


def single_friction_rollouts(dtype, keys):
    """Each friction of the batch run alone (``rollout_jit``), 200 steps, with its key."""
    base = loop_params(dtype)
    rest = tracked.rest_state(dtype=dtype)
    return [engine.rollout_jit(make_loop(), base._replace(plant=base.plant._replace(friction=jnp.asarray(f, dtype))),
                               rest, keys[i], 200) for i, f in enumerate(FRICTIONS)]


@functools.cache
def single_friction_rollouts_float64():
    return single_friction_rollouts(F64, jax.random.split(jax.random.PRNGKey(0), len(FRICTIONS)))


def test_batch_rollout_over_friction_and_keys_matches_single_rollouts_float64():
    base, batched, axes = friction_batch(F64)
    keys = jax.random.split(jax.random.PRNGKey(0), len(FRICTIONS))
    rest = tracked.rest_state(dtype=F64)
    final, record = engine.batch_rollout_jit(make_loop(), batched, rest, keys, 200, params_axes=axes, state_axes=None)
    assert record.plant.pose.shape == (len(FRICTIONS), 200, 3)
    for i, alone in enumerate(single_friction_rollouts_float64()):
        assert_trees_close((final, record), alone, i, 1e-12, context=f"rollout {i}: ")  # measured 1.6e-14
    # The rollouts really differ (friction and noise), so the comparison is not trivially satisfied.
    assert not np.allclose(np.asarray(record.measurement.gyro[0]), np.asarray(record.measurement.gyro[1]))
    assert not np.allclose(np.asarray(record.output.slip_ratio[0]), np.asarray(record.output.slip_ratio[3]))


# Float32. Under vmap XLA reassociates some float32 arithmetic, so batched and single rollouts differ by rounding,
# accumulated over the 1,200 implicit sub-steps. The yardstick is the loop's own float32 accuracy, measured here:
# the largest deviation of the single float32 rollouts' plant states from the float64 ones (relative to each leaf's
# largest value; the sensors' noise draws differ between the dtypes, the plant's trajectory does not depend on them
# over this horizon). Measured 4.8e-6 with jax 0.10.2 and 4.0e-6 with 0.12.1; the batched rollouts then agree with
# the single ones to 8e-8 (0.10.2: the plant states bitwise, the gyro's bias walk to 8e-8) and 1.7e-6 (0.12.1: the
# slip ratio and driving force, whose relative error is the speeds' amplified by (|v_c| + |v_g|)/|v_c − v_g| ≈ 2/λ;
# the states 1.5e-6). Until 2026-12-18 the tolerance was a bare 1e-6 set from one measurement with an earlier
# version of the loop, which 0.12.1's different reassociation exceeded. Three derived outputs are
# ill-conditioned by construction and get the tolerance their conditioning allows: the specific force (and the
# accelerometer reading it) is the difference quotient (ν⁺ − ν)/h over a 0.5 ms sub-step, which turns one rounding
# of |ν| ≈ 0.2 m/s into |ν| eps/h ≈ 5e-5 m/s², i.e. up to ~2e-4 of its 0.2 m/s² scale; the lateral force is
# μ_t m g · tanh(·/v_s) with v_s = 0.01 m/s, which amplifies velocity rounding by |ν|/v_s ≈ 20. Measured: ≤ 8e-8
# (0.10.2), 4.3e-5, 2.7e-5 and 9.6e-6 (0.12.1); allowed 1e-4.
FLOAT32_DERIVED = {"output.specific_force": 1e-4, ".measurement.accel": 1e-4, "output.lateral_force": 1e-4}


def test_batch_rollout_over_friction_and_keys_matches_single_rollouts_float32():
    base, batched, axes = friction_batch(jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), len(FRICTIONS))
    rest = tracked.rest_state(dtype=jnp.float32)
    final, record = engine.batch_rollout_jit(make_loop(), batched, rest, keys, 200, params_axes=axes, state_axes=None)
    assert record.plant.pose.dtype == jnp.float32
    singles = single_friction_rollouts(jnp.float32, keys)
    accuracy = 0.0
    for alone, exact in zip(singles, single_friction_rollouts_float64()):
        for got, want in zip(jax.tree.leaves(alone[1].plant), jax.tree.leaves(exact[1].plant)):
            scale = max(float(np.max(np.abs(want))), 1e-3)
            accuracy = max(accuracy, float(np.max(np.abs(np.asarray(got, np.float64) - np.asarray(want)))) / scale)
    assert accuracy < 1e-5, accuracy  # the yardstick is float32 rounding (a few dozen ulps), not another trajectory
    for i, alone in enumerate(singles):
        np.testing.assert_array_equal(
            np.asarray(record.measurement.encoder_angle[i]), np.asarray(alone[1].measurement.encoder_angle)
        )
        assert_trees_close((final, record), alone, i, accuracy, context=f"rollout {i}: ", rtol_by_leaf=FLOAT32_DERIVED)


def test_batch_over_initial_state_leaf_controller_leaf_and_key():
    # One batch over three kinds of leaf at once: the initial pose (a state leaf), the PI gain (a controller
    # parameter) and the key; everything else shared (in_axes None).
    base = loop_params()
    rest = tracked.rest_state(dtype=F64)
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    poses = jnp.asarray([[0.0, 0.0, 0.0], [1.0, -2.0, 0.5], [-3.0, 0.5, -1.0]], F64)
    gains = jnp.asarray([1.0, 2.0, 4.0], F64)
    batched = base._replace(controller=base.controller._replace(kp=gains))
    params_axes = unbatched_axes(base)._replace(controller=unbatched_axes(base.controller)._replace(kp=0))
    state_axes = tracked.TrackedState(0, None, None, None)
    final, record = engine.batch_rollout_jit(
        make_loop(), batched, rest._replace(pose=poses), keys, 120, params_axes=params_axes, state_axes=state_axes
    )
    for i in range(3):
        single = base._replace(controller=base.controller._replace(kp=gains[i]))
        alone = engine.rollout_jit(make_loop(), single, rest._replace(pose=poses[i]), keys[i], 120)
        assert_trees_close((final, record), alone, i, 1e-12, context=f"rollout {i}: ")
    # The batch members differ in each batched leaf's effect: start pose, control effort, noise.
    assert np.all(np.asarray(record.plant.pose[:, 0, 0]) == np.asarray(poses[:, 0]))
    assert not np.allclose(np.asarray(record.control[0]), np.asarray(record.control[2]))
    assert np.all(np.asarray(record.measurement.gyro[0]) != np.asarray(record.measurement.gyro[1]))


def test_jit_and_eager_rollouts_agree():
    params = loop_params()
    rest, key = tracked.rest_state(dtype=F64), jax.random.PRNGKey(8)
    eager = engine.rollout(make_loop(), params, rest, key, 60)
    jitted = engine.rollout_jit(make_loop(), params, rest, key, 60)
    without_remat = engine.rollout_jit(make_loop(), params, rest, key, 60, remat=False)
    batch = jax.tree.map(lambda x: x[None], params)
    axes = jax.tree.map(lambda _: 0, params)
    eager_batch = engine.batch_rollout(
        make_loop(), batch, jax.tree.map(lambda x: x[None], rest), key[None], 60, params_axes=axes
    )
    jitted_batch = engine.batch_rollout_jit(
        make_loop(), batch, jax.tree.map(lambda x: x[None], rest), key[None], 60, params_axes=axes
    )
    for other in (jitted, without_remat):
        assert_trees_close(jax.tree.map(lambda x: x[None], other), eager, 0, 1e-12)
    assert_trees_close(eager_batch, eager, 0, 1e-12)
    assert_trees_close(jitted_batch, eager, 0, 1e-12)


@dataclasses.dataclass(frozen=True)
class TraceCountingVehicle(tracked.TrackedVehicle):
    """The tracked plant, counting how often its step is traced (a Python side effect runs at trace time only)."""

    def step(self, params, state, control, dt):
        TRACES.append(1)
        return super().step(params, state, control, dt)


TRACES = []


def test_second_call_with_same_shapes_does_not_retrace():
    loop = make_loop(plant=TraceCountingVehicle())
    _, batched, axes = friction_batch(F64)
    rest = tracked.rest_state(dtype=F64)
    keys = jax.random.split(jax.random.PRNGKey(0), len(FRICTIONS))
    engine.batch_rollout_jit(loop, batched, rest, keys, 20, params_axes=axes, state_axes=None)
    traces, cache = len(TRACES), engine.batch_rollout_jit._cache_size()
    assert traces >= 1
    # New values (frictions, keys, initial pose) with the same shapes and dtypes: no retrace, no new executable.
    other = batched._replace(plant=batched.plant._replace(friction=batched.plant.friction + 0.1))
    moved = rest._replace(pose=jnp.asarray([1.0, 2.0, 0.3], F64))
    final, _ = engine.batch_rollout_jit(
        loop, other, moved, jax.random.split(jax.random.PRNGKey(1), 4), 20, params_axes=axes, state_axes=None
    )
    jax.block_until_ready(final)
    assert len(TRACES) == traces
    assert engine.batch_rollout_jit._cache_size() == cache
    # A different horizon is a different static argument and must retrace (the counter works).
    engine.batch_rollout_jit(loop, other, moved, keys, 21, params_axes=axes, state_axes=None)
    assert len(TRACES) > traces


# --------------------------------------------------------------------------------------------------------------
# Gradients through the closed loop

GRAD_STEPS = 100  # 0.3 s
GRAD_PARAMS = engine.LoopParams(
    tracked.default_params("carpet", F64),
    sensors.default_params(F64),
    crawler_velocity.default_params(F64, turn_start=0.1, turn_end=1.0),
)


GRAD_KEY = jax.random.PRNGKey(7)


def closed_loop_cost(plant_params, params=GRAD_PARAMS, key=GRAD_KEY):
    """Final position error to (0.05, 0.01) m squared, crawler travel R θ̄ − 0.1 m squared, and the mean x over
    the rollout; also returns the encoder readings (to check that a perturbation flips no count)."""
    final, record = engine.rollout(
        make_loop(), params._replace(plant=plant_params), tracked.rest_state(dtype=F64), key, GRAD_STEPS
    )
    state = final.plant
    travel = plant_params.sprocket_radius * jnp.mean(state.sprocket_angle)
    cost = (
        (state.pose[0] - 0.05) ** 2
        + (state.pose[1] - 0.01) ** 2
        + (travel - 0.1) ** 2
        + jnp.mean(record.plant.pose[:, 0])
    )
    return cost, record.measurement.encoder_angle


closed_loop_cost_jit = jax.jit(closed_loop_cost)
closed_loop_gradient = jax.jit(jax.grad(lambda p: closed_loop_cost(p)[0]))


@jax.jit
def closed_loop_directional_derivative(plant_params, tangent):
    return jax.jvp(lambda p: closed_loop_cost(p)[0], (plant_params,), (tangent,))[1]


def test_reverse_mode_keeps_the_implicit_roots_instead_of_rerunning_the_newton_solve(monkeypatch):
    """``engine.REMAT_POLICY`` saves the values tagged ``IMPLICIT_ROOT`` (the crawler Newton's roots) at every
    checkpointed control step and sub-step: the reverse-mode program then holds two while loops fewer (the
    Newton's recomputes in the backward pass are gone: the control step's, and the checkpointed sub-step's in the
    sub-step scan's transpose), and its float64 gradient is the one that recomputes everything, to 1e-12."""
    assert engine.checkpoint_substeps(make_loop())
    saved = closed_loop_gradient.lower(GRAD_PARAMS.plant)
    monkeypatch.setattr(engine, "REMAT_POLICY", None)  # jax.checkpoint's default: save nothing, recompute all
    recompute_all = jax.jit(jax.grad(lambda p: closed_loop_cost(p)[0])).lower(GRAD_PARAMS.plant)
    loops = [lowered.as_text().count("stablehlo.while") for lowered in (saved, recompute_all)]
    assert loops[0] == loops[1] - 2, loops
    gradients = [lowered.compile()(GRAD_PARAMS.plant) for lowered in (saved, recompute_all)]
    for field in ("mass", "friction", "shear_modulus", "contact_length"):
        expected = float(getattr(gradients[1], field))
        assert expected != 0.0, field
        assert float(getattr(gradients[0], field)) == pytest.approx(expected, rel=1e-12), field


@dataclasses.dataclass(frozen=True)
class UncheckpointedSubsteps(tracked.TrackedVehicle):
    """The tracked plant with its sub-steps not checkpointed (the engine's behaviour before 2026-12-25 14:30)."""

    checkpoint_substeps: ClassVar[bool] = False


def test_checkpointed_substeps_keep_fewer_residuals_same_forward_bitwise_same_gradient():
    """``TrackedVehicle.checkpoint_substeps``: reverse mode through one control step keeps each sub-step's carry
    and implicit roots instead of every linearisation point of the sub-steps (89 numbers against 1,254 for this
    loop, measured), the forward pass is bitwise the same (the sub-step checkpoint changes what reverse mode keeps,
    not what is computed), and the float64 closed-loop gradient is the same to 1e-12."""
    assert engine.checkpoint_substeps(make_loop()) and not engine.checkpoint_substeps(
        make_loop(plant=UncheckpointedSubsteps()))
    params = GRAD_PARAMS
    kept = []
    for plant in (tracked.TrackedVehicle(), UncheckpointedSubsteps()):
        loop = make_loop(plant=plant)
        state = loop.init(params, tracked.rest_state(dtype=F64), GRAD_KEY)
        state = jax.lax.scan(lambda s, _, loop=loop: (loop.step(params, s)[0], None), state, None, length=50)[0]
        _, step_vjp = jax.vjp(lambda s, loop=loop: loop.step(params, s)[0], state)
        kept.append(sum(leaf.size for leaf in jax.tree.leaves(step_vjp)))
    assert kept[0] * 5 < kept[1], kept
    plain_loop = make_loop(plant=UncheckpointedSubsteps())
    for remat in (True, False):
        checkpointed = engine.rollout_jit(make_loop(), params, tracked.rest_state(dtype=F64), GRAD_KEY, 60, remat=remat)
        plain = engine.rollout_jit(plain_loop, params, tracked.rest_state(dtype=F64), GRAD_KEY, 60, remat=remat)
        for a, b in zip(jax.tree.leaves(checkpointed), jax.tree.leaves(plain)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    def final_cost(loop, plant_params):
        final, _ = engine.rollout(loop, params._replace(plant=plant_params), tracked.rest_state(dtype=F64),
                                  GRAD_KEY, GRAD_STEPS)
        return jnp.sum(final.plant.pose[:2] ** 2) + jnp.sum(final.plant.crawler_speed ** 2)

    expected = jax.jit(jax.grad(functools.partial(final_cost, plain_loop)))(params.plant)
    got = jax.jit(jax.grad(functools.partial(final_cost, make_loop())))(params.plant)
    for field in ("mass", "friction", "shear_modulus", "contact_length"):
        assert float(getattr(expected, field)) != 0.0, field
        assert float(getattr(got, field)) == pytest.approx(float(getattr(expected, field)), rel=1e-12), field


def test_closed_loop_gradient_matches_central_differences():
    # Honest scope: the controller reads only the encoders, whose floor has zero derivative, so the gradient is the
    # derivative with the encoder counts held — the plant's response to the parameter under the torques the
    # counts produce. Central differences measure the same thing exactly when no count flips under the
    # perturbation, which is asserted: the cost is piecewise smooth in the parameters (a flip is a jump).
    plant = GRAD_PARAMS.plant
    gradient = closed_loop_gradient(plant)
    _, counts = closed_loop_cost_jit(plant)
    for field in ("mass", "friction", "shear_modulus"):
        value = float(getattr(plant, field))
        step = 1e-5 * value
        plus, plus_counts = closed_loop_cost_jit(plant._replace(**{field: jnp.asarray(value + step, F64)}))
        minus, minus_counts = closed_loop_cost_jit(plant._replace(**{field: jnp.asarray(value - step, F64)}))
        np.testing.assert_array_equal(np.asarray(plus_counts), np.asarray(counts), err_msg=f"{field}: a count flipped")
        np.testing.assert_array_equal(np.asarray(minus_counts), np.asarray(counts), err_msg=f"{field}: a count flipped")
        numeric = (float(plus) - float(minus)) / (2 * step)
        analytic = float(getattr(gradient, field))
        assert np.isfinite(analytic) and analytic != 0.0
        assert abs(analytic - numeric) <= 1e-5 * abs(numeric), (field, analytic, numeric)  # measured ≤ 3e-9


def test_closed_loop_forward_mode_agrees_with_reverse_mode():
    plant = GRAD_PARAMS.plant
    reverse = closed_loop_gradient(plant)
    zero = jax.tree.map(jnp.zeros_like, plant)
    for field in ("mass", "friction", "shear_modulus", "lateral_friction"):
        forward = float(closed_loop_directional_derivative(plant, zero._replace(**{field: jnp.asarray(1.0, F64)})))
        backward = float(getattr(reverse, field))
        assert abs(forward - backward) <= 1e-10 * abs(forward), (field, forward, backward)  # measured ≤ 4e-15


REVERSING_PARAMS = GRAD_PARAMS._replace(
    controller=GRAD_PARAMS.controller._replace(speed=jnp.asarray(-0.2, F64), ramp_time=jnp.asarray(0.05, F64))
)
MOVING_FORWARD = tracked.TrackedState(
    jnp.zeros(3, F64), jnp.asarray([0.3, 0.0, 0.0], F64), jnp.asarray([0.305, 0.305], F64), jnp.zeros(2, F64)
)


def reversing_cost(plant_params, controller_params, initial=MOVING_FORWARD):
    params = REVERSING_PARAMS._replace(plant=plant_params, controller=controller_params)
    final, record = engine.rollout(make_loop(), params, initial, jax.random.PRNGKey(3), GRAD_STEPS)
    cost = jnp.mean(record.plant.pose[:, 0]) + jnp.sum(final.plant.crawler_speed**2) + final.plant.pose[1] ** 2
    return cost, record


reversing_cost_jit = jax.jit(reversing_cost)
reversing_value_and_gradient = jax.jit(jax.value_and_grad(reversing_cost, argnums=(0, 1), has_aux=True))


@pytest.mark.parametrize("start", ["rest", "moving forward, reference reversed"])
def test_closed_loop_value_and_gradient_finite_from_rest_and_through_reversal(start):
    # From rest (the first ticks sit exactly at zero speed and zero slip) the vehicle backs up to the −0.2 m/s
    # reference; from 0.3 m/s forward the PI reverses the torques and the crawlers pass through zero speed.
    initial = tracked.rest_state(dtype=F64) if start == "rest" else MOVING_FORWARD
    (value, record), (plant_grad, controller_grad) = reversing_value_and_gradient(
        REVERSING_PARAMS.plant, REVERSING_PARAMS.controller, initial
    )
    crawler = np.asarray(record.plant.crawler_speed)
    if start == "rest":
        assert np.all(crawler[0] == 0.0) and np.all(np.asarray(record.output.slip_ratio[0]) == 0.0)
    else:
        assert crawler[0].min() > 0.3
    assert crawler[-1].max() < -0.1 and np.asarray(record.control).min() < -0.1
    assert np.isfinite(float(value))
    leaves = jax.tree.leaves((plant_grad, controller_grad))
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in leaves)
    assert float(plant_grad.mass) != 0.0 and float(controller_grad.kp) != 0.0
    # The mass derivative still matches central differences (counts checked unchanged). The relative step is
    # 1e-7 here: at 1e-6 one encoder count flips in the reversing run and the difference quotient jumps to +4.86
    # against the smooth −0.102 — the piecewise smoothness the quantisation floor creates (measured agreement
    # at 1e-7: 2e-9 reversing, 6e-9 from rest).
    plant = REVERSING_PARAMS.plant
    step = 1e-7 * float(plant.mass)
    costs = []
    for sign in (1, -1):
        c, r = reversing_cost_jit(plant._replace(mass=plant.mass + sign * step), REVERSING_PARAMS.controller, initial)
        np.testing.assert_array_equal(
            np.asarray(r.measurement.encoder_angle), np.asarray(record.measurement.encoder_angle)
        )
        costs.append(float(c))
    numeric = (costs[0] - costs[1]) / (2 * step)
    assert abs(float(plant_grad.mass) - numeric) <= 1e-5 * abs(numeric)


# --------------------------------------------------------------------------------------------------------------
# Evaluation order and validation


@jax.jit
def replay(plant_params, state, torques):
    def body(current, torque):
        current, output = tracked.step(plant_params, current, torque, PERIOD / 6)
        return current, (current, output)

    return jax.lax.scan(body, state, torques)


def test_record_evaluation_order_and_zero_order_hold():
    params = loop_params()
    rest = tracked.rest_state(dtype=F64)
    final, record = engine.rollout_jit(make_loop(), params, rest, jax.random.PRNGKey(0), 50)
    np.testing.assert_allclose(np.asarray(record.time), np.arange(50) * PERIOD, rtol=0, atol=1e-15)
    for leaf, initial in zip(record.plant, rest):  # tick 0 records the initial state
        np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(initial))
    # Replaying the recorded controls through the plant (6 sub-steps each, held) reproduces the recorded states,
    # and the recorded output is the mean of the sub-step outputs.
    final_state, (states, outputs) = replay(params.plant, rest, jnp.repeat(record.control, 6, axis=0))
    np.testing.assert_allclose(
        np.asarray(states.pose[5::6][:-1]), np.asarray(record.plant.pose[1:]), rtol=0, atol=1e-14
    )
    np.testing.assert_allclose(np.asarray(final_state.pose), np.asarray(final.plant.pose), rtol=0, atol=1e-14)
    mean_slip = np.asarray(outputs.slip_ratio).reshape(50, 6, 2).mean(axis=1)
    np.testing.assert_allclose(np.asarray(record.output.slip_ratio), mean_slip, rtol=0, atol=1e-14)
    assert int(final.tick) == 50
    assert float(np.abs(np.asarray(record.control)).max()) > 0.05  # the controller acted


@jax.jit
def replay_slip_velocity(plant_params, state, controls, substeps_array):
    """Slip velocity v_c − v_g (ticks, substeps, 2) [m/s] after each sub-step, replaying held controls."""
    substeps = substeps_array.shape[0]

    def body(current, torque):
        current, _ = tracked.step(plant_params, current, torque, PERIOD / substeps)
        return current, current.crawler_speed - tracked.crawler_ground_speed(plant_params, current.body_velocity)

    _, slip = jax.lax.scan(body, state, jnp.repeat(controls, substeps, axis=0))
    return slip.reshape(controls.shape[0], substeps, 2)


def reversal_amplitudes(slip):
    """Per control period (torque held): the largest min(|Δs_k|, |Δs_{k+1}|) over single sign reversals
    Δs_k Δs_{k+1} < 0, and over sustained ones (two reversals in a row, an oscillation) [m/s]."""
    delta = np.diff(slip, axis=1)
    single = delta[:, 1:] * delta[:, :-1] < 0
    single_amplitude = np.where(single, np.minimum(np.abs(delta[:, 1:]), np.abs(delta[:, :-1])), 0.0)
    sustained = single[:, 1:] & single[:, :-1]
    sustained_amplitude = np.where(sustained, np.minimum(single_amplitude[:, 1:], single_amplitude[:, :-1]), 0.0)
    return float(single_amplitude.max()), float(sustained_amplitude.max())


@pytest.mark.parametrize("surface", ["concrete", "loose_sand"])
def test_no_chatter_in_closed_loop_crawler_slip(surface):
    # The closed loop replayed at sub-step level (the replay reproduces the engine, test above). The PI changes the
    # torque every 3 ms, by up to 0.12 N m when an encoder count flips, so the slip velocity s = v_c − v_g kinks at
    # the ticks; chatter would be s alternating from sub-step to sub-step while the torque is held. Threshold
    # 1e-5 m/s as in test_tracked_plant.py (explicit Euler chatters at ~5 m/s here; one encoder count is
    # 0.034 m/s). Measured: no sustained alternation at all (0.0). A single reversal does occur right after a
    # torque step: the crawler solve sees the ground speed of the previous sub-step, so the body's response lags
    # the crawler's by one sub-step and s dips once, by ~Δa·dt — 2.7e-5 m/s on loose sand (K = 25 mm, the
    # largest slip), 2.5e-7 on concrete. It is a first-order transient of the split step, not an oscillation:
    # it halves with the sub-step (checked below: 2.7e-5 → 1.4e-5 m/s at 12 sub-steps).
    params = loop_params(surface=surface)
    rest = tracked.rest_state(dtype=F64)
    ticks = 667  # 2 s
    _, record = engine.rollout_jit(make_loop(), params, rest, jax.random.PRNGKey(4), ticks)
    controls = record.control
    assert np.ptp(np.asarray(controls)) > 0.1  # the loop did work
    single, sustained = reversal_amplitudes(
        np.asarray(replay_slip_velocity(params.plant, rest, controls, jnp.zeros(6)))
    )
    assert sustained < 1e-5
    assert single < 1e-4  # ≤ 0.3 % of one encoder count step
    if surface == "loose_sand":
        finer, finer_sustained = reversal_amplitudes(
            np.asarray(replay_slip_velocity(params.plant, rest, controls, jnp.zeros(12)))
        )
        assert finer_sustained < 1e-5
        assert 1.6 < single / finer < 2.5, (single, finer)  # measured 2.01


def test_closed_loop_rejects_bad_substeps_and_period():
    with pytest.raises(ParameterError, match="substeps"):
        make_loop(substeps=0)
    with pytest.raises(ParameterError, match="control_period"):
        engine.ClosedLoop(
            tracked.TrackedVehicle(), sensors.TrackedSensors(), crawler_velocity.CrawlerVelocityController(), 0.0, 6
        )


# --------------------------------------------------------------------------------------------------------------
# sharded_batch_rollout: the batch split over the local devices with shard_map


def _sharded_and_sliced(dtype, num_steps):
    """(sharded result, per-device results concatenated) of the friction batch: the sharded rollout, and
    batch_rollout jitted alone on each device's slice with the same arguments (parameters passed, not closed over:
    XLA folds closed-over constants differently)."""
    _, batched, axes = friction_batch(dtype)
    keys = jax.random.split(jax.random.PRNGKey(3), len(FRICTIONS))
    rest = tracked.rest_state(dtype=dtype)
    count = jax.local_device_count()
    assert len(FRICTIONS) % count == 0, "the friction batch must split over this machine's host devices"

    def run(rollout):
        return jax.jit(lambda p, k: rollout(make_loop(), p, rest, k, num_steps, params_axes=axes, state_axes=None))

    sharded = run(engine.sharded_batch_rollout)(batched, keys)
    size = len(FRICTIONS) // count
    parts = []
    for index, device in enumerate(jax.local_devices()):
        piece = slice(index * size, (index + 1) * size)
        local = batched._replace(plant=batched.plant._replace(friction=batched.plant.friction[piece]))
        parts.append(run(engine.batch_rollout)(jax.device_put(local, device), jax.device_put(keys[piece], device)))
    return sharded, jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *parts)


def test_sharded_batch_rollout_is_each_devices_slice_run_alone_bitwise_float32():
    # Float32, where any change of the compiled arithmetic shows in the last bits: each device runs the program
    # batch_rollout compiles for its slice. Bitwise for every entry of at least one float32 ulp of its leaf's scale
    # (the largest magnitude, at least 1e-3 in SI units). Below that are quantities that are exactly 0 in exact
    # arithmetic (the lateral velocity, yaw rate and lateral force of this straight drive: 1e-24 to 4e-13) and hold
    # rounding residue, whose bits depend on how XLA contracts and orders the operations that cancel: with jax 0.10.2
    # and 0.11.2 they are bitwise equal too; with 0.12.1, 3 to 420 entries per leaf of such residue differ (the
    # largest 4.1e-13 m/s of a 0.056 m/s velocity leaf) while every entry above the ulp stays bitwise equal.
    sharded, sliced = _sharded_and_sliced(jnp.float32, 100)
    leaves, expected = tree_flatten_with_path(sharded)[0], jax.tree.leaves(sliced)
    assert len(leaves) == len(expected)
    for (path, got), want in zip(leaves, expected):
        got = np.asarray(got)
        if got.dtype.kind != "f":
            np.testing.assert_array_equal(got, want, err_msg=keystr(path))
            continue
        ulp = np.finfo(np.float32).eps * max(float(np.max(np.abs(want), initial=0.0)), 1e-3)
        residue = (np.abs(got) < ulp) & (np.abs(want) < ulp)
        np.testing.assert_array_equal(np.where(residue, 0.0, got), np.where(residue, 0.0, want), err_msg=keystr(path))
        assert np.all(np.abs(got - want) < ulp), keystr(path)
    # Not trivially equal: the rollouts differ from each other.
    assert not np.allclose(np.asarray(sharded[0].plant.pose[0]), np.asarray(sharded[0].plant.pose[-1]))


def test_sharded_batch_rollout_gradient_equals_the_unsharded_one_float64():
    # The shared gains are replicated over the devices; their cotangent must be the sum over every device's
    # rollouts (a missing sum would give 1/devices of the gradient).
    base, batched, axes = friction_batch(F64)
    keys = jax.random.split(jax.random.PRNGKey(4), len(FRICTIONS))
    rest = tracked.rest_state(dtype=F64)

    def loss(rollout, gains):
        params = batched._replace(controller=batched.controller._replace(kp=gains[0], ki=gains[1]))
        final, _ = rollout(make_loop(), params, rest, keys, 60, params_axes=axes, state_axes=None)
        return jnp.mean(jnp.sum(final.plant.pose[:, :2] ** 2, axis=-1))

    gains = jnp.stack([base.controller.kp, base.controller.ki])
    value, grad = jax.jit(jax.value_and_grad(lambda g: loss(engine.batch_rollout, g)))(gains)
    value_sharded, grad_sharded = jax.jit(jax.value_and_grad(lambda g: loss(engine.sharded_batch_rollout, g)))(gains)
    assert np.all(np.abs(np.asarray(grad)) > 0)
    np.testing.assert_allclose(float(value_sharded), float(value), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(grad_sharded), np.asarray(grad), rtol=1e-10)  # measured: equal to 1e-15


def test_sharded_batch_rollout_has_no_cross_device_communication():
    # The reason it exists: shard_batch + jit makes XLA's SPMD partitioner put an all-reduce into the condition of
    # the crawler Newton loop (it stops when the whole batch has converged), a meeting of the devices at every trip.
    _, batched, axes = friction_batch(jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), len(FRICTIONS))
    rest = tracked.rest_state(dtype=jnp.float32)

    def compiled(rollout, *args):
        fn = jax.jit(lambda p, k: rollout(make_loop(), p, rest, k, 2, params_axes=axes, state_axes=None)[0])
        return fn.lower(*args).compile().as_text()

    collectives = ("all-reduce(", "all-gather(", "collective-permute(", "all-to-all(", "reduce-scatter(")
    text = compiled(engine.sharded_batch_rollout, batched, keys)
    assert not [c for c in collectives if c in text]
    if jax.local_device_count() > 1:
        friction, sharded_keys = engine.shard_batch((batched.plant.friction, keys))
        spmd_text = compiled(engine.batch_rollout, batched._replace(plant=batched.plant._replace(friction=friction)),
                             sharded_keys)
        assert "all-reduce(" in spmd_text


def test_sharded_batch_rollout_rejects_a_batch_that_does_not_split():
    base = friction_batch(F64)[0]
    count = jax.local_device_count()
    assert count > 1, "needs two host devices (jaxtrack exposes one per CPU core; the project's machines have two)"
    keys = jax.random.split(jax.random.PRNGKey(0), count + 1)
    with pytest.raises(ParameterError, match=f"batch of {count + 1} rollouts cannot be split over {count} devices"):
        engine.sharded_batch_rollout(make_loop(), base, tracked.rest_state(dtype=F64), keys, 2, params_axes=None,
                                     state_axes=None)


def test_cpu_vector_width_follows_the_plant_the_host_and_the_environment(monkeypatch):
    from jaxtrack.plants import rover

    tracked_loop = engine.ClosedLoop(tracked.TrackedVehicle(), None, None, 0.003, 1)
    rover_loop = engine.ClosedLoop(rover.RoverVehicle(), None, None, 0.01, 1)
    monkeypatch.delenv(engine.CPU_VECTOR_WIDTH_ENV, raising=False)
    monkeypatch.setattr(engine, "host_has_avx512", lambda: True)
    # auto on an AVX-512 CPU: each plant's measured preference (512 for the tracked loops, XLA's default for the rover)
    assert engine.cpu_vector_width(tracked_loop) == 512 and engine.cpu_vector_width(rover_loop) == 0
    # every loop's options (engine.CPU_COMPILE_OPTIONS: copy insertion with region analysis) and the width
    region = {"xla_cpu_copy_insertion_use_region_analysis": True}
    assert engine.compiler_options(tracked_loop) == {**region, "xla_cpu_prefer_vector_width": 512}
    # the rover's own option (no YNNPACK fusions) and no width; XLA accepts the option names and values
    assert engine.compiler_options(rover_loop) == {**region, "xla_cpu_experimental_ynn_fusion_type": ""}
    x = jnp.ones((8, 48))
    compiled = jax.jit(lambda x: jnp.sum(jnp.exp(x) * x, axis=-1)).lower(x).compile(
        compiler_options=engine.compiler_options(rover_loop))
    assert jnp.allclose(compiled(x), 48 * jnp.e)
    monkeypatch.setattr(engine, "host_has_avx512", lambda: False)
    assert engine.cpu_vector_width(tracked_loop) == 0
    monkeypatch.setenv(engine.CPU_VECTOR_WIDTH_ENV, "256")
    assert engine.cpu_vector_width(tracked_loop) == engine.cpu_vector_width(rover_loop) == 256
    monkeypatch.setenv(engine.CPU_VECTOR_WIDTH_ENV, "128")
    with pytest.raises(ParameterError, match=r"JAXTRACK_CPU_VECTOR_WIDTH='128': allowed values are auto, 0, 256, 512"):
        engine.cpu_vector_width(tracked_loop)
    # never a CPU option on another backend (XLA:GPU refuses unknown options)
    monkeypatch.setenv(engine.CPU_VECTOR_WIDTH_ENV, "512")
    monkeypatch.setattr(engine.jax, "default_backend", lambda: "gpu")
    assert engine.compiler_options(tracked_loop) is None and engine.compiler_options(rover_loop) is None


def _split_kernels(compiled) -> int:
    """How many kernels of ``compiled`` XLA:CPU splits into intra-op tasks (backend_config partitions)."""
    return len(re.findall(r'"outer_dimension_partitions":\["[0-9]', compiled.as_text()))


def test_programs_split_over_every_core_compile_without_xla_intra_op_kernel_splitting(monkeypatch):
    # A program split over the host devices keeps one core per device busy; XLA:CPU's splitting of its large kernels
    # into one task per core for the shared thread pool is then switched off (engine.SPLIT_CPU_COMPILE_OPTIONS).
    tracked_loop = engine.ClosedLoop(tracked.TrackedVehicle(), None, None, 0.003, 1)
    region = dict(engine.CPU_COMPILE_OPTIONS)
    no_split = dict(engine.SPLIT_CPU_COMPILE_OPTIONS)
    monkeypatch.setenv(engine.CPU_VECTOR_WIDTH_ENV, "0")
    devices = jax.local_device_count()
    assert devices >= 2, "the suite runs with jaxtrack's host devices (one per CPU)"
    monkeypatch.setattr(engine, "usable_cpu_count", lambda: devices)
    assert engine.compiler_options(tracked_loop, split=True) == {**region, **no_split}
    assert engine.compiler_options(tracked_loop) == region  # a program on one device keeps XLA's splitting
    lowered = engine.jit_for_loop(lambda x: 2 * x, tracked_loop, split=True).lower(jnp.ones(3))
    assert dict(lowered._lowering._compiler_options_kvs) == {**region, **no_split}
    # fewer devices than CPUs: the split tasks run on idle cores, so XLA keeps splitting
    monkeypatch.setattr(engine, "usable_cpu_count", lambda: devices + 1)
    assert engine.split_compile_options() == {} and engine.compiler_options(tracked_loop, split=True) == region
    monkeypatch.setattr(engine, "usable_cpu_count", lambda: devices)
    monkeypatch.setattr(engine.jax, "local_device_count", lambda: 1)
    assert engine.split_compile_options() == {}
    monkeypatch.setattr(engine.jax, "local_device_count", lambda: devices)
    monkeypatch.setattr(engine.jax, "default_backend", lambda: "gpu")  # never a CPU option on another backend
    assert engine.split_compile_options() == {}
    monkeypatch.undo()
    # XLA takes the option and it does what it says: a kernel large enough to be split on this machine's cores is
    # split without it and not with it (an unknown pass name would be ignored silently, so the effect is checked).
    x = jnp.linspace(-3.0, 3.0, 1 << 20, dtype=jnp.float32)
    lowered = jax.jit(lambda x: jnp.tanh(x) * x + jnp.exp(-x * x)).lower(x)
    assert engine.usable_cpu_count() >= 2, "the check needs a machine with two or more CPUs"
    assert _split_kernels(lowered.compile()) > 0
    assert _split_kernels(lowered.compile(compiler_options=no_split)) == 0


def test_loop_jit_compiles_with_the_options_of_the_loop_it_is_called_with(monkeypatch):
    tracked_loop = engine.ClosedLoop(tracked.TrackedVehicle(), None, None, 0.003, 1)
    seen = []
    jit = jax.jit

    def spy(fun, **kwargs):
        seen.append(kwargs.get("compiler_options"))
        return jit(fun, **kwargs)

    monkeypatch.setattr(engine.jax, "jit", spy)
    doubled = engine.LoopJit(lambda loop, x: 2 * x, engine._loop_argument, static_argnames=("loop",))
    monkeypatch.setenv(engine.CPU_VECTOR_WIDTH_ENV, "512")
    np.testing.assert_array_equal(doubled(tracked_loop, jnp.ones(3)), 2.0)
    region = dict(engine.CPU_COMPILE_OPTIONS)  # every loop's options besides the width
    assert seen == [{**region, "xla_cpu_prefer_vector_width": 512}]
    # the lowering hands them to XLA's compile (jax keeps them on the lowering)
    lowered = doubled.lower(tracked_loop, jnp.ones(3))
    assert dict(lowered._lowering._compiler_options_kvs) == {**region, "xla_cpu_prefer_vector_width": 512}
    monkeypatch.setenv(engine.CPU_VECTOR_WIDTH_ENV, "0")
    doubled(loop=tracked_loop, x=jnp.ones(3))
    assert seen == [{**region, "xla_cpu_prefer_vector_width": 512}, region] and doubled._cache_size() == 2
    doubled(tracked_loop, jnp.ones(3))  # the same options again: the same jitted function, no new one
    assert len(seen) == 2
    # with split_of, each call's split decides as well (engine.split_compile_options, one device per CPU here)
    monkeypatch.setattr(engine, "usable_cpu_count", lambda: jax.local_device_count())
    split = engine.LoopJit(lambda loop, split, x: 2 * x, engine._loop_argument, lambda loop, split, x: split,
                           static_argnames=("loop", "split"))
    split(tracked_loop, True, jnp.ones(3))
    split(tracked_loop, False, jnp.ones(3))
    assert seen[2:] == [{**region, **dict(engine.SPLIT_CPU_COMPILE_OPTIONS)}, region]
