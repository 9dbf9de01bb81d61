"""Strict numerical test environment: float64 available, warnings are errors (pyproject), CPU only."""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# One persistent XLA compilation cache for the whole session, fresh each run (so a clean checkout tests a cold
# start) and removed at exit: modules that compile the same closed loop (same program, shapes and flags) load it
# instead of compiling it again (measured on the rover tuning objective: reverse-mode compile 38.6 s -> 17.6 s on a
# cache hit; what remains is tracing and lowering; the whole suite in one process: 18 min 39 s -> 18 min 0 s). JAX
# keys each entry on the program, the compile options and the jax/jaxlib versions, so a hit is the same executable.
_XLA_CACHE = tempfile.mkdtemp(prefix="jaxtrack-tests-xla-cache-")
atexit.register(shutil.rmtree, _XLA_CACHE, ignore_errors=True)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _XLA_CACHE)

import jaxtrack  # noqa: E402,F401  (first: exposes the host devices before JAX initialises)
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)


import gc  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Free each test module's compiled XLA programs when the module is done.

    Every XLA:CPU executable of a closed loop maps 1,000–2,000 memory regions (its JIT-compiled code); a whole
    suite in one process kept them all and crossed the kernel's vm.max_map_count (65,530), after which an XLA
    compile aborts the process ("Fatal Python error: Aborted", measured: 22,000 regions after tests/test_tune.py
    alone). Clearing JAX's caches after each module returns the regions (3,549 -> 743 after one circle forward and
    gradient)."""
    yield
    jax.clear_caches()
    gc.collect()
