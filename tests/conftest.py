"""Strict numerical test environment: float64 available, warnings are errors (pyproject), CPU only."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jaxtrack  # noqa: E402,F401  (first: exposes the host devices before JAX initialises)
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
