"""Names the engine's ``jax.checkpoint`` policy saves (kept apart so that plants can tag values without importing
the engine)."""

IMPLICIT_ROOT = "implicit_root"  # the root of a plant sub-step's implicit solve (saved: recomputing it is iterations)
