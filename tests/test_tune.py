"""Gradient tuning through the closed loop (jaxtrack.tuning, training/tune.py, ``jaxtrack tune``).

* the objective's gradient with respect to each tuned gain matches central finite differences (float64);
* reverse and forward mode agree;
* gradients over a randomised batch are finite;
* a run killed with SIGKILL and resumed (from a checkpoint whose newest file was truncated) ends with the same
  parameters, bitwise, as an uninterrupted run, with the same losses step by step;
* bad input gives exit code 2 and one line naming it.

The gradient tests use the tracked position loop on the circle in float64 with a 0.5 s horizon, where the loop's
saturations (torque and force-PI clips, traction budget, VTVC limit, ITC weight clipping) are inactive on every
rollout (asserted below), so the objective is smooth in the gains except for the encoder floor; its exact
derivative is 0 and it is piecewise constant, so a central difference of relative step 1e-8 stays inside one
piece (a step of 1e-5 already crosses encoder levels and disagrees: ``jaxtrack.tuning`` module docstring).

Finite gradients are checked on 16 batches of 16 randomised rollouts (the resume test's runs, straight-through
encoder, surrogate derivatives, per-rollout dropping with none dropped). The issue's batch of 256 is a measured run,
not a test (slow): ``python3 -m training.tune_memory experiments/tune_circle.toml --batch 256 --horizon 20
--set gradients.nonsmooth=surrogate --per-rollout`` gave a finite gradient, and a finite gradient of every one of
the 256 randomised 20 s circle rollouts on its own (largest component 3.6), float32, 2-core CPU, 42 s run; the
same for the rover, ``experiments/tune_pdw.toml --batch 256 --horizon 4`` (training/tune_memory.py).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack import cli, engine, tuning
from jaxtrack import config as config_lib
from training import tune

ROOT = Path(__file__).resolve().parent.parent
CIRCLE = ROOT / "experiments" / "circle.toml"
GAINS = ["controller.position_p[0,1]", "controller.position_d[0,1]", "controller.force_p", "controller.force_i"]
EXPERIMENT_SET = ["experiment.dtype=float64", "terrain.surface=firm_sand", "controller.tvnn_checkpoint=tvnn_firm_ground"]


def _write_config(path: Path, *, batch=16, horizon=0.5, steps=30, encoder="exact", extra="") -> Path:
    path.write_text(f"""
[tune]
experiment = {json.dumps(str(CIRCLE))}
variant = "proposed"
experiment_set = {json.dumps(EXPERIMENT_SET)}
params = {json.dumps(GAINS)}
start_scale = 0.3
seed = 3
[optimiser]
learning_rate = 0.05
steps = {steps}
batch = {batch}
horizon = {horizon}
[distribution]
friction = [0.5, 0.7]
shear_modulus = [0.010, 0.017]
lateral_friction = [0.45, 0.6]
rolling_resistance = [0.04, 0.08]
initial_speed = [0.0, 0.05]
noise_scale = [0.5, 1.5]
[held_out]
count = 0
[checkpoint]
every = 4
keep = 2
[gradients]
encoder_floor = "{encoder}"
{extra}
""")
    return path


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    path = _write_config(tmp_path_factory.mktemp("tune") / "tune.toml", batch=4)
    return tune.prepare(tune.load_config(path))


def test_gradient_matches_central_finite_differences_and_saturations_are_inactive(setup):
    """Every gain here is log-parametrised (no constraints), g = exp(z): a central difference in z with step h is
    one in g with relative step h, and dJ/dg = (dJ/dz) / g, so the relative error of dJ/dz is that of dJ/dg."""
    problem, built = setup.problem, setup.built
    key = jax.random.key(11)
    raw = problem.parameterisation.initial_raw(built.params, jnp.float64)
    _, gradient = tuning.objective_value_and_gradient(problem, raw, built.params, built.initial_state, key)
    step = 1e-8
    # A central difference carries the objective's rounding noise σ over step (its own error ~0.7 σ/step). σ is
    # measured here, as the scatter of J about a line through five points 1e-9 apart along the first gain (measured
    # 2026-12-24: 4e-17, ~20 ulps of J = 0.0096): 4 σ/step is then 1.6e-8, negligible against 1e-4 |dJ/dz| for all
    # but the smallest component (dJ/dz = -5.5e-6 for K_pp's y-x entry: 5.5e-10), which passed or failed with the
    # rounding of the crawler solve's stopping points. A larger step is no way out: at 1e-6 the loop's quantised
    # encoders already switch (a central difference of the opposite sign for K_pp's x-x entry).
    first = next(iter(raw))
    offsets = np.arange(-2, 3) * 1e-9
    along = [float(tuning.objective_value_and_gradient(
        problem, {**raw, first: raw[first] + jnp.zeros_like(raw[first]).at[(0,) * np.ndim(raw[first])].set(o)},
        built.params, built.initial_state, key)[0]) for o in offsets]
    noise = float(np.std(np.asarray(along) - np.polyval(np.polyfit(offsets, along, 1), offsets), ddof=2))
    assert noise < 1e-14 * abs(along[2])  # rounding, not a kink
    for name, value in raw.items():
        for index in np.ndindex(np.shape(value)):
            shift = jnp.zeros_like(value).at[index].set(step)
            plus, _ = tuning.objective_value_and_gradient(problem, {**raw, name: value + shift}, built.params,
                                                          built.initial_state, key)
            minus, _ = tuning.objective_value_and_gradient(problem, {**raw, name: value - shift}, built.params,
                                                           built.initial_state, key)
            central = float((plus - minus) / (2 * step))
            exact = float(np.asarray(gradient[name])[index])
            assert abs(exact - central) <= 1e-4 * abs(exact) + 4 * noise / step, (name, index, exact, central, noise)
            assert abs(exact) > 1e-6

    # the setting is smooth: no saturation or clipping acts on any rollout of the batch over the horizon
    params = problem.parameterisation.apply(built.params, raw)
    params, states, keys = problem.distribution.draw(problem.kind, key, problem.batch, params, built.initial_state)
    axes = problem.distribution.axes(problem.kind, params)
    _, record = engine.batch_rollout_jit(problem.loop, params, states, keys, problem.num_steps, params_axes=axes[0],
                                         state_axes=axes[1], remat=False)
    controller = params.controller
    force_limit = min(float(controller.torque_limit / controller.sprocket_radius), float(controller.traction_limit))
    assert float(jnp.max(jnp.abs(record.info.force_reference))) < 0.9 * float(controller.traction_limit)
    assert float(jnp.max(jnp.abs(record.control))) < 0.9 * float(controller.torque_limit)
    assert float(jnp.max(jnp.abs(record.control))) / float(controller.sprocket_radius) < 0.9 * force_limit
    assert float(jnp.max(jnp.abs(record.info.virtual_turning_rate))) < 0.9 * float(controller.vtvc_limit)
    weights = record.info.weights / controller.mass
    assert float(jnp.min(weights)) > 0.05 and float(jnp.max(weights)) < 0.95


def test_reverse_and_forward_mode_agree(setup):
    import dataclasses

    key = jax.random.key(5)
    raw = setup.problem.parameterisation.initial_raw(setup.built.params, jnp.float64)
    args = (raw, setup.built.params, setup.built.initial_state, key)
    value_r, reverse = tuning.objective_value_and_gradient(setup.problem, *args)
    value_f, forward = tuning.objective_value_and_gradient(dataclasses.replace(setup.problem, mode="forward"), *args)
    assert float(value_r) == pytest.approx(float(value_f), rel=1e-12)
    for name in reverse:
        np.testing.assert_allclose(forward[name], reverse[name], rtol=1e-9, atol=0)


def test_batches_split_over_the_devices_give_the_same_objective_and_gradient(setup):
    # optimiser.devices = "all": each device runs its share of the batch; float64 value and gradient agree with
    # the one-device batch in reverse mode, forward mode and per-rollout (drop_rollouts) mode (the gains are shared
    # by the devices: their cotangent must be summed over them). Every rollout here is finite, so per-rollout mode
    # is held to the one-device reverse-mode batch gradient (the two agree then: the dropping test below), which
    # this module has compiled already.
    import dataclasses

    assert setup.problem.batch % jax.local_device_count() == 0
    key = jax.random.key(5)
    raw = setup.problem.parameterisation.initial_raw(setup.built.params, jnp.float64)
    args = (raw, setup.built.params, setup.built.initial_state, key)
    for changes in ({}, {"mode": "forward"}, {"nonfinite": "drop_rollouts"}):
        one = dataclasses.replace(setup.problem, **{k: v for k, v in changes.items() if k != "nonfinite"})
        split = dataclasses.replace(setup.problem, **changes, devices="all")
        value, gradient = tuning.objective_value_and_gradient(one, *args)
        value_split, gradient_split = tuning.objective_value_and_gradient(split, *args)
        assert float(value_split) == pytest.approx(float(value), rel=1e-12), changes
        for name in gradient:
            assert np.all(np.abs(np.asarray(gradient[name])) > 0), (changes, name)
            np.testing.assert_allclose(gradient_split[name], gradient[name], rtol=1e-9, atol=0, err_msg=str(changes))


def test_a_run_split_over_the_devices_compiles_its_step_once(tmp_path, capsys, caplog):
    # The step's outputs come back replicated over the devices; the driver places its inputs that way from the
    # start, so that XLA does not compile the step a second time at step 2 (it did: 17.7 s).
    import logging

    config = _write_config(tmp_path / "tune.toml", batch=4, steps=3)
    argv = ["tune", str(config), "--out", str(tmp_path / "out"), "--set", "optimiser.devices=all"]
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        assert cli.main(argv) == 0, capsys.readouterr().err
    compiles = [r.getMessage() for r in caplog.records if "XLA compilation of jit(train_step)" in r.getMessage()]
    assert len(compiles) == 1, compiles
    rows = [json.loads(line) for line in (tmp_path / "out" / "log.jsonl").read_text().splitlines()]
    assert [row["step"] for row in rows] == [1, 2, 3] and all(row["finite"] for row in rows)


def test_draws_beyond_the_tvnns_training_ground_are_noted(setup, tmp_path):
    """The module's draws (friction U(0.5, 0.7), K U(0.010, 0.017) m, rolling resistance U(0.04, 0.08)) reach past
    the firm-ground network's training ranges (experiments/tvnn_firm_ground.toml: [0.55, 0.65], [0.011, 0.016],
    [0.04, 0.07]; lateral friction [0.45, 0.6] is inside): one line names each; the network fitted over all presets
    needs none."""
    note = tune.tvnn_ground_note(setup)
    assert "'tvnn_firm_ground'" in note and "\n" not in note
    for part in ("terrain.friction drawn in [0.5, 0.7], trained on [0.55, 0.65]",
                 "terrain.shear_modulus drawn in [0.01, 0.017], trained on [0.011, 0.016]",
                 "terrain.rolling_resistance drawn in [0.04, 0.08], trained on [0.04, 0.07]"):
        assert part in note, part
    assert "lateral_friction" not in note
    generic = _write_config(tmp_path / "generic.toml", batch=4).read_text().replace(
        "controller.tvnn_checkpoint=tvnn_firm_ground", "controller.tvnn_checkpoint=tvnn")
    (tmp_path / "generic.toml").write_text(generic)
    assert tune.tvnn_ground_note(tune.prepare(tune.load_config(tmp_path / "generic.toml"))) is None


@jax.custom_jvp
def _poisoned_tangent(value, flag):
    """``value``, with a NaN tangent where ``flag`` (a rollout whose gradient overflowed, on purpose)."""
    del flag
    return value


@_poisoned_tangent.defjvp
def _poisoned_tangent_jvp(primals, tangents):
    value, flag = primals
    return value, tangents[0] * jnp.where(flag, jnp.nan, 1.0)  # linear in the tangent: reverse mode sees it too


def test_dropping_nonfinite_rollouts_keeps_the_finite_ones_and_counts_the_rest(setup):
    """``gradients.nonfinite = "drop_rollouts"``: with every rollout finite its gradient is the batch gradient
    (forward mode here); a rollout whose gradient is NaN is left out of J and of dJ/draw and counted, and the rest
    are untouched (reverse mode here, against each rollout's own gradient)."""
    import dataclasses

    key = jax.random.key(5)
    raw = setup.problem.parameterisation.initial_raw(setup.built.params, jnp.float64)
    args = (raw, setup.built.params, setup.built.initial_state, key)
    drop = jax.jit(tuning.objective_dropping_nonfinite, static_argnums=0)
    forward = dataclasses.replace(setup.problem, mode="forward")
    value, gradient = tuning.objective_value_and_gradient(forward, *args)
    (value_d, aux), gradient_d = drop(dataclasses.replace(forward, nonfinite="drop_rollouts"), *args)
    assert int(aux["dropped"]) == 0
    assert float(value_d) == pytest.approx(float(value), rel=1e-12)
    for name in gradient:
        np.testing.assert_allclose(gradient_d[name], gradient[name], rtol=1e-9, atol=0)

    # poison the rollouts that start faster than 25 mm/s (initial_speed ~ U(0, 0.05)): their tangent is NaN
    def poisoned_terms(record):
        terms = tuning.POSITION.rollout_terms(record)
        return terms._replace(tracking=_poisoned_tangent(terms.tracking, record.plant.body_velocity[0, 0] > 0.025))

    poisoned = dataclasses.replace(setup.problem, nonfinite="drop_rollouts",
                                   kind=dataclasses.replace(setup.problem.kind, rollout_terms=poisoned_terms))
    # The dropping objective and the per-rollout rows it is checked against, in one program: XLA computes the rows
    # once for both outputs (its CSE merges the two identical batched rollouts; 28 while loops, as either function
    # alone has), one compile instead of two (measured: 35 s against 48 s of trace and compile).
    def dropped_and_rows(problem, *a):
        return tuning.objective_dropping_nonfinite(problem, *a), tuning.per_rollout_gradients(problem, *a)

    ((value_p, aux_p), gradient_p), (losses, _, rows) = jax.jit(dropped_and_rows, static_argnums=0)(poisoned, *args)
    bad = ~np.all(np.isfinite(np.asarray(rows["controller.force_i"]).reshape(poisoned.batch, -1)), axis=1)
    assert 0 < bad.sum() < poisoned.batch, "the draw should poison some rollouts, not all"
    assert int(aux_p["dropped"]) == int(bad.sum())
    kept = ~bad
    assert float(value_p) == pytest.approx(float(np.mean(np.asarray(losses)[kept])), rel=1e-12)
    for name in gradient:
        expected = np.mean(np.asarray(rows[name])[kept], axis=0)  # J = mean over the kept: dJ/draw = mean of rows
        np.testing.assert_allclose(gradient_p[name], expected, rtol=1e-9, atol=0)


def test_surrogate_treatments_keep_every_forward_value_and_give_finite_gradients(setup):
    """The controller's non-smooth points under "surrogate" (jaxtrack.surrogates.POINTS): the objective's value is
    bitwise the exact loop's, the gradient finite. (The smoothed functions themselves: tests/test_surrogates.py.)"""
    import dataclasses

    from jaxtrack.surrogates import Gradients, Treatments

    key = jax.random.key(5)
    raw = setup.problem.parameterisation.initial_raw(setup.built.params, jnp.float64)
    args = (raw, setup.built.params, setup.built.initial_state, key)
    value, _ = tuning.objective_value_and_gradient(setup.problem, *args)
    loop = tuning.with_controller_treatments(setup.problem.loop, Treatments(Gradients("surrogate", 0.05)))
    assert loop.controller.gradients.at("torque_clip").treatment == "surrogate"
    treated_value, treated_gradient = tuning.objective_value_and_gradient(dataclasses.replace(setup.problem, loop=loop),
                                                                          *args)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in treated_gradient.values())
    assert float(treated_value) == float(value)


def _run(args, env, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "jaxtrack", *map(str, args)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, **kwargs)


def _log(path: Path) -> list[dict]:
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except ValueError:
            break
    return records


def test_sigkill_and_resume_reach_the_same_parameters_with_finite_gradients(tmp_path):
    """Uninterrupted run vs one killed with SIGKILL after step 9 (checkpoints every 4 steps), whose newest
    checkpoint is then truncated, and resumed: same losses and final parameters, bitwise. The runs use the
    straight-through encoder gradient and surrogate derivatives at the controller's non-smooth points, on batches of
    16 randomised rollouts with per-rollout dropping of non-finite gradients: every step's loss and gradient must be
    finite with no rollout dropped. A persistent compilation cache shared by the three processes keeps the test
    fast; results do not depend on it."""
    config = _write_config(tmp_path / "tune.toml", horizon=0.3, steps=16, encoder="straight_through",
                           extra='nonsmooth = "surrogate"\nnonfinite = "drop_rollouts"')
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax_cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
           "JAX_PLATFORMS": "cpu"}
    whole, broken = tmp_path / "whole", tmp_path / "broken"
    done = _run(["tune", config, "--out", whole], env)
    out, err = done.communicate(timeout=600)
    assert done.returncode == 0, err
    reference = _log(whole / "log.jsonl")
    assert len(reference) == 16 and all(r["finite"] and r["dropped"] == 0 for r in reference)
    assert reference[-1]["loss"] < reference[0]["loss"]

    victim = _run(["tune", config, "--out", broken], env)
    deadline = time.monotonic() + 300
    while len(_log(broken / "log.jsonl")) < 10 and victim.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    os.kill(victim.pid, signal.SIGKILL)
    victim.communicate()
    assert victim.returncode == -signal.SIGKILL
    checkpoint_dirs = sorted((broken / "checkpoints").glob("step_*"))
    assert [p.name for p in checkpoint_dirs][-2:] == ["step_00000004", "step_00000008"], "killed too late"
    newest = max((p for p in (checkpoint_dirs[-1] / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    newest.write_bytes(newest.read_bytes()[:-7])

    resumed = _run(["tune", config, "--out", broken, "--resume"], env)
    out, err = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, err
    assert "step_00000008 is damaged" in err and "truncated" in err and "resuming from step_00000004" in err
    again = _log(broken / "log.jsonl")
    assert [r["step"] for r in again] == list(range(1, 17))
    assert [r["loss"] for r in again] == [r["loss"] for r in reference]
    assert [r["grad_norm"] for r in again] == [r["grad_norm"] for r in reference]
    final_whole = json.loads((whole / "tune.json").read_text())["tuned"]
    final_resumed = json.loads((broken / "tune.json").read_text())["tuned"]
    assert final_resumed == final_whole
    assert (broken / "tuned.toml").read_text() == (whole / "tuned.toml").read_text()
    # the printed --set line reproduces the tuned gains in the experiment config
    document = json.loads((whole / "tune.json").read_text())
    overrides = document["set"].replace("--set ", "").split()
    tuned = config_lib.load(CIRCLE, overrides).variants["proposed"]["controller"]
    assert list(tuned["position_p"][:2]) == final_whole["controller.position_p[0,1]"]
    assert tuned["force_i"] == final_whole["controller.force_i"]

    # resuming with another config is refused, naming the differing key
    code = subprocess.run([sys.executable, "-m", "jaxtrack", "tune", str(config), "--out", str(broken), "--resume",
                           "--set", "optimiser.learning_rate=0.01"], env=env, capture_output=True, text=True, cwd=ROOT)
    assert code.returncode == 2 and len(code.stderr.strip().splitlines()) == 1
    assert "optimiser.learning_rate" in code.stderr


@pytest.mark.parametrize(
    "change, named",
    [
        ({"set": "tune.params=[\"controller.kp\"]"}, "controller.kp"),
        ({"set": "tune.params=[\"controller.position_p[3]\"]"}, "controller.position_p[3]"),
        ({"extra": "[constraints.\"controller.force_i\"]\nlow = 200.0\nhigh = 2000.0"}, "controller.force_i"),
        ({"extra": "[constraints.\"controller.force_p\"]\nhigh = 0.01"}, "controller.force_p"),
        ({"set": "optimiser.learning_rate=0"}, "optimiser.learning_rate"),
        ({"set": "optimiser.learning_rate=-0.1"}, "optimiser.learning_rate"),
        ({"set": "distribution.ground_stiffness=[1.0, 2.0]"}, "distribution.ground_stiffness"),
        ({"set": "distribution.friction=[0.7, 0.5]"}, "distribution.friction"),
        ({"set": "tune.variant=nonexistent"}, "tune.variant"),
        ({"set": "optimiser.schedule=linear"}, "optimiser.schedule"),
        ({"set": "gradients.nonsmooth=fancy"}, "gradients.nonsmooth"),
        ({"set": "gradients.points=[\"torque=surrogate\"]"}, "gradients.points"),
        ({"set": "gradients.points=[\"torque_clip=fancy\"]"}, "gradients.points"),
        ({"set": "gradients.nonfinite=ignore"}, "gradients.nonfinite"),
        ({"set": "optimiser.devices=some"}, "optimiser.devices"),
        ({"set": ["optimiser.devices=all", "optimiser.batch=3"]}, "optimiser.batch = 3"),
    ],
)
def test_bad_input_is_a_one_line_error_naming_it(tmp_path, capsys, change, named):
    config = _write_config(tmp_path / "tune.toml", extra=change.get("extra", ""))
    argv = ["tune", str(config), "--out", str(tmp_path / "out")]
    for override in [change["set"]] if isinstance(change.get("set"), str) else change.get("set", []):
        argv += ["--set", override]
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and named in err and "Traceback" not in err


def test_end_to_end_tvnn_refuses_to_overwrite_its_start_checkpoint(tmp_path, capsys):
    path = tmp_path / "e2e.toml"
    path.write_text(f"""
[tune]
experiment = {json.dumps(str(CIRCLE))}
[network]
start = {json.dumps(str(ROOT / "experiments" / "tvnn_firm_ground"))}
output = {json.dumps(str(ROOT / "experiments" / "tvnn_firm_ground"))}
""")
    code = cli.main(["train-tvnn", str(path), "--end-to-end", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "network.output" in err
    code = cli.main(["train-tvnn", str(path), "--out", str(tmp_path / "out")])
    assert code == 2 and "--end-to-end" in capsys.readouterr().err


def test_an_update_that_would_make_a_gain_infinite_is_rejected():
    """A finite Adam step of a huge learning rate moves a log-parametrised gain's raw value to ~1e9, whose gain is
    inf: ``train_step``'s guard keeps the parameters and the optimiser state before the step (and says so), while an
    ordinary step is taken bitwise. (Before the guard, ``--set optimiser.learning_rate=1e9`` ended a run with
    ``position_p = [inf, inf]`` in its tuned.toml.)"""
    import optax

    gains = tuning.Gains((
        tuning.GainSpec("controller.force_p", "controller.force_p", ("controller", "force_p"), None, "log", None,
                        None, (2.0,)),
        tuning.GainSpec("controller.force_i", "controller.force_i", ("controller", "force_i"), None, "box", 1.0,
                        3.0, (2.0,)),
    ))
    raw = {"controller.force_p": jnp.log(jnp.float32(2.0)), "controller.force_i": jnp.float32(0.0)}
    gradient = {"controller.force_p": jnp.float32(-1.0), "controller.force_i": jnp.float32(0.5)}
    for learning_rate, accept in ((0.05, True), (1e9, False)):
        optimiser = tuning.OptimiserSpec(learning_rate, steps=10).build()
        opt_state = optimiser.init(raw)
        updates, new_opt_state = optimiser.update(gradient, opt_state, raw)
        stepped = optax.apply_updates(raw, updates)
        assert all(np.isfinite(float(v)) for v in stepped.values())  # the update itself is finite
        kept_raw, kept_state, accepted = tuning.keep_finite_update(gains, (raw, opt_state), (stepped, new_opt_state))
        assert bool(accepted) == accept and bool(gains.finite(stepped)) == accept
        want_raw, want_state = (stepped, new_opt_state) if accept else (raw, opt_state)
        for got, want in zip(jax.tree.leaves((kept_raw, kept_state)), jax.tree.leaves((want_raw, want_state))):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        assert all(np.isfinite(v) for v in np.ravel(list(gains.values(kept_raw).values())))


def test_constraints_are_reparametrised_and_cvar_takes_the_worst_rollouts():
    specs = [
        tuning.GainSpec("a", "controller.force_p", ("controller", "force_p"), None, "log", None, None, (0.2,)),
        tuning.GainSpec("b", "controller.force_i", ("controller", "force_i"), None, "box", 10.0, 2000.0, (150.0,)),
        tuning.GainSpec("c", "controller.vtvc_gain", ("controller", "vtvc_gain"), None, "lower", 0.05, None, (0.1,)),
        tuning.GainSpec("d", "controller.velocity_p", ("controller", "velocity_p"), None, "upper", None, 3.0, (1.0,)),
    ]
    for spec in specs:
        value = float(spec.start[0])
        np.testing.assert_allclose(tuning.constrain(spec, jnp.asarray(tuning.unconstrain(spec, value))), value,
                                   rtol=1e-12)
        extremes = tuning.constrain(spec, jnp.array([-60.0, 0.0, 60.0]))
        low = spec.low if spec.low is not None else 0.0
        assert jnp.all(extremes >= low)
        if spec.high is not None:
            assert jnp.all(extremes <= spec.high)
    losses = jnp.array([1.0, 5.0, 2.0, 4.0])
    assert float(tuning.Objective(cvar_alpha=0.5, cvar_weight=2.0).batch_loss(losses)) == 3.0 + 2.0 * 4.5
    assert float(tuning.Objective().batch_loss(losses)) == 3.0
    gradient = jax.grad(tuning.Objective(cvar_alpha=0.25).batch_loss)(losses)
    np.testing.assert_allclose(gradient, [0.25, 1.25, 0.25, 0.25])


# ----------------------------------------------------------------------------------------------------------------
# End-to-end TVNN fine-tuning (jaxtrack train-tvnn --end-to-end, training/tvnn_end_to_end.py)


def _write_end_to_end_config(path: Path, output: Path) -> Path:
    """A tiny fine-tuning problem: the generic network (experiments/tvnn, biased low on firm ground) on 2 s of the
    circle, 2 rollouts a batch, 6 steps of Adam at a constant 3e-4 (measured on the fixed batch below: loss 1.71,
    then 1.59, 1.51, 1.48, 1.48, 1.50), 2 held-out rollouts of 1.5 s (the force metrics skip the first second)."""
    path.write_text(f"""
[tune]
experiment = {json.dumps(str(CIRCLE))}
experiment_set = ["terrain.surface=firm_sand"]
seed = 0
[network]
start = {json.dumps(str(ROOT / "experiments" / "tvnn"))}
output = {json.dumps(str(output))}
[optimiser]
learning_rate = 3e-4
steps = 6
batch = 2
horizon = 2.0
schedule = "constant"
[objective]
tracking = 100.0
velocity = 1e4
[distribution]
friction = [0.5, 0.7]
shear_modulus = [0.010, 0.017]
[held_out]
count = 2
seed = 1000
duration = 1.5
[checkpoint]
every = 6
""")
    return path


def test_end_to_end_fine_tuning_descends_and_the_after_metrics_use_the_written_network(tmp_path):
    """(1) Adam steps through the closed loop on one fixed batch lower that batch's loss (the gradient reaches the
    weights, with the right sign); (2) the driver's "after" metrics are those of the checkpoint it wrote, loaded the
    way an experiment loads it (controller.tvnn_checkpoint), and differ from the "before" ones."""
    from training import tvnn_end_to_end

    output = tmp_path / "tvnn_e2e"
    config = _write_end_to_end_config(tmp_path / "e2e.toml", output)
    cfg = tune.load_config(config, purpose="network")
    start = json.dumps(str(ROOT / "experiments" / "tvnn"))
    setup = tune.prepare(cfg, parameterisation=tuning.NetworkWeights(),
                         experiment_overrides=[f"controller.tvnn_checkpoint={start}"])
    problem, built = setup.problem, setup.built
    fixed = jax.random.key(42)
    state = tuning.init_state(problem, setup.optimiser, built.params, fixed)
    # The driver's own step (base parameters and initial state as constants): the run below compiles the same
    # program, which it then loads from the suite's compilation cache (tests/conftest.py).
    train_step = tune._train_step_with_constants(problem, setup.optimiser, built.params, built.initial_state)
    losses = []
    for _ in range(setup.optimiser.steps):
        state, info = train_step(state._replace(key=fixed))
        losses.append(float(info["loss"]))
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.92 * losses[0], losses

    document = tvnn_end_to_end.run(str(config), out=str(tmp_path / "out"), log=lambda *_: None,
                                   progress=lambda *_: None)
    assert document["steps"] == 6 and document["seeds"] == {"training": 0, "held_out": 1000}
    assert document["after"]["tvnn_velocity_rmse"] != document["before"]["tvnn_velocity_rmse"]
    reloaded = tune.prepare(cfg, parameterisation=tuning.NetworkWeights(),
                            experiment_overrides=[f"controller.tvnn_checkpoint={json.dumps(str(output))}"])
    raw = reloaded.problem.parameterisation.initial_raw(reloaded.built.params, jnp.float32)
    metrics, _ = tune.evaluate(reloaded, raw)
    for key in ("tvnn_velocity_rmse", "velocity_estimate_rmse"):
        assert metrics[key] == document["after"][key], key
    assert metrics["positioning_error"] == document["after"]["positioning_error"]
    # the checkpoint records which function was fitted: the loop's (the default symmetric projection)
    assert json.loads((output / "tvnn.json").read_text())["report"]["symmetry"] == "mirror_odd"


def test_end_to_end_held_out_seed_must_differ_from_the_training_seed(tmp_path, capsys):
    config = _write_end_to_end_config(tmp_path / "e2e.toml", tmp_path / "tvnn_e2e")
    code = cli.main(["train-tvnn", str(config), "--end-to-end", "--out", str(tmp_path / "out"),
                     "--set", "held_out.seed=0"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "held_out.seed" in err
