"""Gradient tuning through the rover loop of paper 2 (kind ``pdw``, :data:`jaxtrack.tuning.ROVER`).

On Task 2 (10° slope, VFC) in float64 over a 0.3 s horizon, with the soil's cohesion and friction angle, the
slope, the initial speed and the force-sensor noise drawn per rollout (batch 2):

* the gradient of the tuning objective (mean |f_in| + mean |T_in| of eq. 21) with respect to each tuned VFC
  gain matches central finite differences of relative step 1e-6 within 1e-4 relative;
* forward mode (``jacfwd``) agrees with reverse mode to 1e-9 relative;
* a bad key in [distribution] is a one-line error naming it.

Each gain is log-parametrised, so a step h in the raw value is a relative step h in the gain. The ADRC blocks'
non-smooth points (fal's linear zone, fhan's regions, the control limit) are points of measure zero; a step of
1e-6 over 30 control steps crosses none of them on these draws (the agreement below would show it if it did).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtrack import tuning
from jaxtrack.errors import ConfigError
from training import tune

ROOT = Path(__file__).resolve().parent.parent
TASK2 = ROOT / "experiments" / "pdw_task2.toml"
GAINS = ["controller.drawbar_pull_kp", "controller.lateral_force_kp", "controller.lateral_force_b0",
         "controller.speed_feedforward"]


def _write_config(path: Path, distribution: str) -> Path:
    path.write_text(f"""
[tune]
experiment = {json.dumps(str(TASK2))}
variant = "vfc"
experiment_set = ["experiment.dtype=float64"]
params = {json.dumps(GAINS)}
start_scale = 1.0
seed = 3
[optimiser]
learning_rate = 0.05
steps = 2
batch = 2
horizon = 0.3
[distribution]
{distribution}
[held_out]
count = 0
""")
    return path


DISTRIBUTION = """soil_c = [200.0, 1500.0]
soil_phi = [0.5, 0.6]
slope = [0.1, 0.2]
initial_speed = [0.05, 0.06]
noise_scale = [0.5, 1.5]"""


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    path = _write_config(tmp_path_factory.mktemp("tune_rover") / "tune.toml", DISTRIBUTION)
    return tune.prepare(tune.load_config(path))


def test_rover_gradient_matches_central_differences_and_forward_mode(setup):
    problem, built = setup.problem, setup.built
    assert problem.kind.name == "pdw" and problem.batch == 2
    key = jax.random.key(11)
    raw = problem.parameterisation.initial_raw(built.params, jnp.float64)
    args = (built.params, built.initial_state, key)
    value, gradient = tuning.objective_value_and_gradient(problem, raw, *args)
    assert np.isfinite(float(value)) and float(value) > 0
    step = 1e-6
    for name, raw_value in raw.items():
        plus, _ = tuning.objective_value_and_gradient(problem, {**raw, name: raw_value + step}, *args)
        minus, _ = tuning.objective_value_and_gradient(problem, {**raw, name: raw_value - step}, *args)
        central = float((plus - minus) / (2 * step))
        exact = float(gradient[name])
        assert abs(exact) > 1e-6, (name, exact)
        assert abs(exact - central) <= 1e-4 * abs(exact), (name, exact, central)

    value_f, forward = tuning.objective_value_and_gradient(dataclasses.replace(problem, mode="forward"), raw, *args)
    assert float(value_f) == pytest.approx(float(value), rel=1e-12)
    for name in gradient:
        np.testing.assert_allclose(forward[name], gradient[name], rtol=1e-9, atol=0)

    # the draws really vary the soil and the slope across the batch
    params = problem.parameterisation.apply(built.params, raw)
    drawn, _, _ = problem.distribution.draw(problem.kind, key, problem.batch, params, built.initial_state)
    assert np.ptp(np.asarray(drawn.plant.soil.c)) > 0 and np.ptp(np.asarray(drawn.plant.slope)) > 0
    assert np.all((np.asarray(drawn.plant.slope) >= 0.1) & (np.asarray(drawn.plant.slope) <= 0.2))


@pytest.mark.parametrize("line, named", [
    ("friction = [0.4, 0.6]", "distribution.friction"),       # a tracked-vehicle key on the rover
    ("soil_phi = [0.5, 1.5]", "distribution.soil_phi"),       # outside the allowed range
])
def test_rover_distribution_errors_name_the_key(tmp_path, line, named):
    path = _write_config(tmp_path / "bad.toml", line)
    with pytest.raises(ConfigError) as error:
        tune.prepare(tune.load_config(path))
    message = str(error.value)
    assert named in message and "\n" not in message
