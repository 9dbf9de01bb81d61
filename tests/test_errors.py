"""Range checks accept values at their own bounds in every precision and name what is out of range."""

import jax.numpy as jnp
import pytest

from jaxtrack.errors import ParameterError
from jaxtrack.plants import tracked


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_value_at_the_lower_bound_is_accepted_in_each_precision(dtype):
    # 1e-12 rounds to 9.99999998e-13 in float32: still the bound it was set to.
    tracked.validate_params(tracked.default_params("carpet", dtype, motor_inertia=1e-12))
    with pytest.raises(ParameterError, match=r"vehicle\.motor_inertia: 1e-13 is outside the allowed range \[1e-12, 10\]"):
        tracked.validate_params(tracked.default_params("carpet", dtype, motor_inertia=1e-13))
