"""Names and constants of the engine that modules without JAX need: the names its ``jax.checkpoint`` policy saves
(so that plants can tag values without importing the engine) and the XLA:CPU vector widths it compiles with (so that
the bench's command line can offer them without importing JAX)."""

IMPLICIT_ROOT = "implicit_root"  # the root of a plant sub-step's implicit solve (saved: recomputing it is iterations)
CPU_VECTOR_WIDTHS = (0, 256, 512)  # XLA:CPU preferred SIMD widths [bits] (jaxtrack.engine.cpu_vector_width; 0: XLA's default)
