"""The closed-loop engine: plant ∘ sensors ∘ controller as one pure ``init``/``step`` component, rolled out with
``lax.scan`` and batched with ``vmap`` outside.

Components (each written for one vehicle; parameters and state are separate pytrees passed explicitly)::

    plant.step(params, state, control, dt)                 -> (state, output)
    plant.zero_output(params, state)                       -> output          (before the first step)
    sensors.init(params, plant_state, key)                 -> state
    sensors.step(params, state, plant_state, output, t, key) -> (state, measurement)
    controller.init(params, measurement)                   -> state
    controller.step(params, state, measurement, t)         -> (state, control, info)

Evaluation order of one loop step k (time t_k = k T, T = ``control_period``):

1. ``key_k = fold_in(tick_key, k)`` with ``(init_key, tick_key) = split(rollout_key)``: every random draw of
   tick k comes from it (the sensors' per-rollout biases come from ``init_key``);
2. sensors sample the plant state at t_k and the plant output averaged over [t_{k−1}, t_k)
   (so the accelerometer has a one-period delay; at k = 0 the output is ``zero_output``);
3. the controller computes the control u_k from that measurement, with no further delay;
4. the plant takes ``substeps`` fixed sub-steps of T / substeps with u_k held (zero-order hold); its outputs are
   averaged over the sub-steps;
5. the record of tick k holds t_k, the plant state at t_k, the measurement, u_k, the averaged output and the
   controller's diagnostic ``info``.

Multi-rate sensors (the 60 fps camera in a 3 ms loop) keep their own frame counters in the sensor state inside the
scan. The step is wrapped in ``jax.checkpoint`` (``remat=True``) so that reverse-mode memory grows with the number
of control steps times the loop state, not with every intermediate of the sub-steps. Its policy
(:data:`REMAT_POLICY`) saves the values a plant tags ``IMPLICIT_ROOT`` (:mod:`jaxtrack.engine_names`): the roots
of its sub-steps' implicit solves, a few numbers per sub-step whose recomputation would be Newton iterations (the
backward pass differentiates the residual at the root, ``custom_root``, and needs the root only). Measured
2026-12-24 on the 2-core AMD EPYC VM, float32: the circle's 20 s gradient at batch 64 took 3.2–3.6 s against
4.1–4.5 s recomputing everything; the rover loop's gradient at batch 1024 over 10 control steps 3.1 s against 4.6 s.
A plant can ask for its sub-steps to be checkpointed as well (:func:`checkpoint_substeps`; the tracked vehicle
does): the control step's recompute in the backward pass then keeps each sub-step's carry and roots only, and the
sub-step scan's transpose linearises each sub-step again from them.

Compilation: :data:`rollout_jit`, :data:`batch_rollout_jit` (:class:`LoopJit`) and :func:`jit_for_loop` compile
with the XLA options of the loop they run (:func:`compiler_options`): on a CPU with AVX-512 the plant's preferred
vector width (512 bits for the tracked vehicle, XLA's default for the rover: :func:`cpu_vector_width`), overridable
with ``JAXTRACK_CPU_VECTOR_WIDTH``, and for a program split over host devices that occupy every CPU no intra-op
kernel splitting (:func:`split_compile_options`). Every jaxtrack entry point that runs a loop compiles through them.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxtrack import threefry
from jaxtrack.engine_names import CPU_VECTOR_WIDTHS, IMPLICIT_ROOT
from jaxtrack.errors import ParameterError

# What reverse mode keeps of a checkpointed control step: the sub-steps' implicit roots (module docstring).
REMAT_POLICY = jax.checkpoint_policies.save_only_these_names(IMPLICIT_ROOT)


class LoopParams(NamedTuple):
    """Parameters of a closed loop: one pytree per component."""

    plant: Any
    sensors: Any
    controller: Any


class LoopState(NamedTuple):
    """State of a closed loop between ticks.

    Fields: plant, sensors, controller (component states); plant_output (output averaged over the last period);
    tick () int32 index of the next control step; key: the rollout's tick key base (never split in place: tick
    keys are ``fold_in(key, tick)``).
    """

    plant: Any
    sensors: Any
    controller: Any
    plant_output: Any
    tick: jax.Array
    key: jax.Array


class Record(NamedTuple):
    """What one control tick records (stacked along a leading time axis by :func:`rollout`)."""

    time: jax.Array
    plant: Any
    measurement: Any
    control: Any
    output: Any
    info: Any


@dataclasses.dataclass(frozen=True)
class ClosedLoop:
    """Plant, sensors and controller composed into one component with ``init`` and ``step``.

    Attributes (static, hashable):
      plant, sensors, controller: component objects (see the module docstring).
      control_period: T [s], the controller's sample time (paper 1: 3 ms).
      substeps: plant sub-steps per control period (>= 1).
    """

    plant: Any
    sensors: Any
    controller: Any
    control_period: float
    substeps: int

    def __post_init__(self):
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ParameterError(f"substeps: must be an integer >= 1, got {self.substeps!r}")
        if not (np.isfinite(self.control_period) and self.control_period > 0):
            raise ParameterError(f"control_period: must be > 0 s, got {self.control_period!r}")

    def init(self, params: LoopParams, plant_state, key) -> LoopState:
        """Initial loop state from the initial plant state and the rollout key."""
        init_key, tick_key_base = jax.random.split(key)
        sensor_state = self.sensors.init(params.sensors, plant_state, init_key)
        zero_output = self.plant.zero_output(params.plant, plant_state)
        # The controller is initialised from the tick-0 measurement; the same key is used again at tick 0, so the
        # controller's first measurement equals the one it was initialised with.
        _, measurement = self.sensors.step(
            params.sensors, sensor_state, plant_state, zero_output, jnp.zeros((), plant_state_dtype(plant_state)),
            jax.random.fold_in(tick_key_base, 0),
        )
        controller_state = self.controller.init(params.controller, measurement)
        return LoopState(
            plant_state, sensor_state, controller_state, zero_output, jnp.zeros((), jnp.int32), tick_key_base
        )

    def step(self, params: LoopParams, state: LoopState) -> tuple[LoopState, Record]:
        """One control period (evaluation order in the module docstring)."""
        dtype = plant_state_dtype(state.plant)
        time = state.tick.astype(dtype) * jnp.asarray(self.control_period, dtype)
        tick_key = threefry.fold_in(state.key, state.tick)  # jax.random.fold_in's bits, without its CPU loop
        sensor_state, measurement = self.sensors.step(
            params.sensors, state.sensors, state.plant, state.plant_output, time, tick_key
        )
        controller_state, control, info = self.controller.step(params.controller, state.controller, measurement, time)
        dt = jnp.asarray(self.control_period / self.substeps, dtype)

        # The plant outputs are averaged over the sub-steps as a running sum carried through them. Stacking them
        # (scan outputs) and taking their mean cost a dynamic-update-slice per output leaf and sub-step and a
        # reduction per leaf (library calls on XLA:CPU); the circle loop ran ~3 % faster with the sum (nine
        # in-process alternating rounds, batch 4096, 2026-12-24; the sums round differently from the mean's).
        #
        # The sub-steps carry the plant state as scalars (split_short_leaves): a (3,) leaf under vmap is a (B, 3)
        # array, and its cotangent in the backward pass is assembled from the step's per-component terms into one
        # XLA:CPU kernel that runs along the 3-long minor axis in scalar code (466 operations per element for the
        # tracked body velocity, a third of the circle gradient's time at batch 2048 on one device). Carried as
        # (B,) scalars, every cotangent is a kernel along the batch. Measured in-process on the 2-core VM,
        # 2026-12-25: the circle's gradient at batch 4096 (100 control steps) 0.42-0.50 s against 0.87-1.04 s, its
        # forward unchanged at 4096 (bitwise the same states) and ~4 % slower at batch 64, where the carry's extra
        # buffers cost thunks; the gradient's sums round differently. The output sums are cheap to differentiate
        # and stay arrays (splitting them too, as in the gradient figures above, gave the same gradient and cost
        # the batch-64 forward another ~3 %). README, Performance, "the sub-steps carry the plant state as scalars".
        #
        # Each sub-step is checkpointed too where the plant asks for it (checkpoint_substeps, which says why).
        def substep(carry, _):
            plant_parts, total = carry
            plant_state, output = self.plant.step(params.plant, join_short_leaves(plant_parts, plant_def), control, dt)
            total = jax.tree.map(lambda t, o: t + o.astype(t.dtype), total, output)
            return (split_short_leaves(plant_state)[0], total), None

        # The sums start from zeros shaped like the output before the first step (the loop state's plant output has
        # that structure, so the averaged output must have it too).
        zeros = jax.tree.map(jnp.zeros_like, self.plant.zero_output(params.plant, state.plant))
        plant_parts, plant_def = split_short_leaves(state.plant)
        if checkpoint_substeps(self):
            substep = jax.checkpoint(substep, policy=REMAT_POLICY, prevent_cse=False)
        (plant_parts, total), _ = jax.lax.scan(substep, (plant_parts, zeros), None, length=self.substeps)
        plant_state = join_short_leaves(plant_parts, plant_def)
        output = jax.tree.map(lambda x: x / self.substeps, total)
        record = Record(time, state.plant, measurement, control, output, info)
        new_state = LoopState(plant_state, sensor_state, controller_state, output, state.tick + 1, state.key)
        return new_state, record


def checkpoint_substeps(loop: ClosedLoop) -> bool:
    """Whether :meth:`ClosedLoop.step` checkpoints each plant sub-step (``jax.checkpoint`` under
    :data:`REMAT_POLICY`) as well as :func:`rollout` checkpoints the control step: the plant's
    ``checkpoint_substeps`` class attribute, False where it has none. When the backward pass re-runs a
    checkpointed control step, the sub-step scan then keeps each sub-step's carry and implicit roots and linearises
    every sub-step again from them in its transpose, instead of stacking all of the sub-steps' linearisation points
    (one dynamic-update-slice per stacked array and sub-step, read back). It changes what reverse mode keeps and
    recomputes, not the values: forward passes are bitwise the same, derivatives the same to rounding. The plant
    docstrings give the measurements that chose it. No CSE barrier (``prevent_cse=False``): the checkpoint sits
    in the sub-step scan, which already keeps XLA from merging the recomputation with the forward pass's
    (``jax.checkpoint``'s documentation)."""
    return bool(getattr(loop.plant, "checkpoint_substeps", False))


SHORT_LEAF_LENGTH = 8  # 1-D leaves up to this length are carried through the sub-steps as scalars


def split_short_leaves(tree):
    """(parts, treedef) of ``tree``: its leaves, each 1-D leaf of at most :data:`SHORT_LEAF_LENGTH` entries as a
    tuple of its scalars (the sub-step carry of :meth:`ClosedLoop.step`); :func:`join_short_leaves` inverts it."""
    leaves, treedef = jax.tree.flatten(tree)
    parts = [tuple(x[i] for i in range(x.shape[0])) if x.ndim == 1 and 0 < x.shape[0] <= SHORT_LEAF_LENGTH else x
             for x in leaves]
    return parts, treedef


def join_short_leaves(parts, treedef):
    """The tree of :func:`split_short_leaves`'s ``(parts, treedef)``, each tuple of scalars stacked back."""
    return jax.tree.unflatten(treedef, [jnp.stack(part) if isinstance(part, tuple) else part for part in parts])


def plant_state_dtype(plant_state):
    """Floating dtype of a plant state (of its first leaf)."""
    return jax.tree.leaves(plant_state)[0].dtype


def rollout(loop: ClosedLoop, params: LoopParams, plant_state, key, num_steps: int, remat: bool = True):
    """Run one vehicle's closed loop for ``num_steps`` control periods.

    Args:
      loop: the :class:`ClosedLoop` (static).
      params: :class:`LoopParams` for one vehicle.
      plant_state: initial plant state.
      key: the rollout's PRNG key; the rollout is a pure function of (params, plant_state, key).
      num_steps: number of control steps (static).
      remat: wrap the step in ``jax.checkpoint`` under :data:`REMAT_POLICY` (reverse-mode memory per step = the
        loop state and the sub-steps' implicit roots).

    Returns:
      (final :class:`LoopState`, :class:`Record` with a leading time axis of length ``num_steps``).
    """
    step = loop.step
    if remat:
        step = jax.checkpoint(step, policy=REMAT_POLICY)
    initial = loop.init(params, plant_state, key)
    # The tick key base never changes (tick keys are fold_in(key, tick)), so the scan closes over it instead of
    # carrying it: as a carry, reverse mode saved it at every checkpointed step (a (T, B, 2) stack) and the
    # backward pass's noise draws read it back through a dynamic slice, a kernel ~4x slower than the forward
    # pass's same draws (circle gradient profile, batch 2048, 2026-12-25). Values are bitwise the same.
    tick_key_base = initial.key

    def body(carry, _):
        state, record = step(params, carry._replace(key=tick_key_base))
        return state._replace(key=None), record

    final, records = jax.lax.scan(body, initial._replace(key=None), None, length=num_steps)
    return final._replace(key=tick_key_base), records


# --------------------------------------------------------------------------------------------------------------
# XLA:CPU vector width, per loop

CPU_VECTOR_WIDTH_ENV = "JAXTRACK_CPU_VECTOR_WIDTH"

# XLA:CPU compile options of every loop's programs (:func:`plant_compile_options`). Copy insertion with region
# analysis: XLA's more precise interference test for the buffers of loop-carried values, which spares the
# closed loops' while bodies some of their copies (the circle loop's control step 34 -> 15 copies, its crawler
# Newton trip 2 -> 1). Results bitwise the same; measured 2026-12-25 on the project's Zen 5 VM (two host devices,
# in-process rounds alternating with XLA's default): the circle loop x1.04-1.05 at batch 4096 (three runs of
# 12-25 rounds, quartiles 0.96-1.14), the rover x1.025 (batch 4096, 8 rounds), the circle's gradient x1.01.
CPU_COMPILE_OPTIONS = (("xla_cpu_copy_insertion_use_region_analysis", True),)


@functools.cache
def host_has_avx512() -> bool:
    """Whether this host's CPU has AVX-512F (Linux ``/proc/cpuinfo``; False where it cannot be read)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as info:
            return any(line.startswith("flags") and " avx512f" in line for line in info)
    except OSError:
        return False


def cpu_vector_width(loop) -> int:
    """The XLA:CPU vector width [bits] the programs of ``loop`` are compiled with; 0 is XLA's default (256 bits
    on x86).

    ``JAXTRACK_CPU_VECTOR_WIDTH`` (``auto``, the default, or 0, 256, 512) chooses; ``auto`` takes the plant's
    ``preferred_cpu_vector_width`` on a CPU with AVX-512 and XLA's default elsewhere. Off the CPU backend (GPU) it
    is always 0. The width is an XLA compile option of each executable (:func:`compiler_options`), not a process
    flag, so loops of different plants in one process each get their own, and the user's other JAX programs are
    left alone. Results are deterministic for one width on one machine, but not bitwise the same across widths
    (the compiler contracts and orders some float operations differently; a float32 loose-sand circle amplifies
    such ulps, so a sweep's rows move at that level: the plant docstrings give the measured speeds)."""
    setting = os.environ.get(CPU_VECTOR_WIDTH_ENV, "auto").strip().lower() or "auto"
    allowed = ("auto",) + tuple(str(w) for w in CPU_VECTOR_WIDTHS)
    if setting not in allowed:
        raise ParameterError(f"{CPU_VECTOR_WIDTH_ENV}={setting!r}: allowed values are {', '.join(allowed)}")
    if jax.default_backend() != "cpu":
        return 0
    if setting != "auto":
        return int(setting)
    if not host_has_avx512():
        return 0
    return int(getattr(loop.plant, "preferred_cpu_vector_width", 0))


def width_options(width: int) -> dict | None:
    """XLA compile options for an XLA:CPU vector width [bits]: ``xla_cpu_prefer_vector_width``, or None for 0
    (XLA's default)."""
    return {"xla_cpu_prefer_vector_width": int(width)} if width else None


def plant_compile_options(loop) -> dict:
    """The XLA:CPU compile options of the programs of ``loop`` besides its vector width: :data:`CPU_COMPILE_OPTIONS`
    (every loop's) and its plant's class attribute ``cpu_compile_options``, pairs (option, value) of
    ``DebugOptions`` fields (the plant's win where both name one); {} off the CPU backend. Like the width, they are
    options of each executable, not process flags (``XLA_FLAGS``): the user's other JAX programs keep XLA's
    defaults. The rover's is ``xla_cpu_experimental_ynn_fusion_type = ""`` (no YNNPACK fusions;
    :class:`jaxtrack.plants.rover.RoverVehicle` says why)."""
    if jax.default_backend() != "cpu":
        return {}
    return {**dict(CPU_COMPILE_OPTIONS), **dict(getattr(loop.plant, "cpu_compile_options", ()))}


# XLA:CPU's parallel task assignment (its HLO pass "cpu-parallel-task-assigner") splits every kernel it estimates
# large enough into one task per core for the CPU client's intra-op thread pool (on the circle loop from ~256 rollouts
# per device: 32 kernels of the forward program at 2048, the crawler Newton's residual among them). In a program split
# over the host devices (:func:`split_over_devices`, :func:`sharded_batch_rollout`) each device's slice already keeps
# one core busy, and the split tasks queue behind the other devices' kernels. Measured on the project's 2-core Zen 5
# VM (two host devices, float32, 2026-12-25, in-process rounds alternating with the pass on): the circle's forward at
# batch 4096 x1.10 (quartiles 1.06-1.17, 14 rounds; x1.10, 1.07-1.13 in a second run of 14), at 16384 x1.055; in
# separate processes 4.6-7.0 M against 3.8-5.0 M control steps/s (faster in five of six alternating pairs), as fast as
# two processes pinned to one core each (3.5 M each, side by side). The circle's 100-step gradient at 4096 (x0.99) and
# the rover's forward at 4096 (x0.98, bitwise the same states) are within noise. On one device (batch 4096) the split
# is what puts the second core to work: x0.83 without it. The states differ at float32 rounding level (the split
# kernels are outlined and compiled separately), which the loose-sand circle amplifies (3e-7 to 4e-5 after 50 control
# steps).
SPLIT_CPU_COMPILE_OPTIONS = (("xla_disable_hlo_passes", "cpu-parallel-task-assigner"),)


def usable_cpu_count() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one, else ``os.cpu_count()``)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def split_compile_options() -> dict:
    """XLA options of a program split over all local devices: :data:`SPLIT_CPU_COMPILE_OPTIONS` (no intra-op
    kernel splitting) on the CPU backend when there are two or more local devices and at least one per usable CPU
    (:func:`usable_cpu_count`; jaxtrack exposes one host device per CPU by default), else {} (with fewer devices
    than CPUs the split tasks run on otherwise idle cores)."""
    if jax.default_backend() != "cpu":
        return {}
    devices = jax.local_device_count()
    if devices < 2 or devices < usable_cpu_count():
        return {}
    return dict(SPLIT_CPU_COMPILE_OPTIONS)


def compiler_options(loop, width: int | None = None, *, split: bool = False) -> dict | None:
    """XLA compile options of the programs of ``loop``: :func:`plant_compile_options` and :func:`width_options`
    of ``width`` [bits] (default :func:`cpu_vector_width` of ``loop``; 0: XLA's default width), and with ``split``
    (a program split over the local devices, :func:`split_over_devices`) :func:`split_compile_options`; None where
    all are empty (XLA's defaults)."""
    width = cpu_vector_width(loop) if width is None else width
    options = {**plant_compile_options(loop), **(width_options(width) or {}), **(split_compile_options() if split else {})}
    return options or None


def jit_for_loop(fun, loop, *, split: bool = False, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)`` with the compile options of ``loop`` (:func:`compiler_options`; ``split``:
    ``fun`` splits its batch over the local devices)."""
    return jax.jit(fun, compiler_options=compiler_options(loop, split=split), **jit_kwargs)


class LoopJit:
    """A jitted function whose compile options follow the closed loop among its arguments (:func:`compiler_options`):
    one ``jax.jit`` per set of options, chosen at each call by ``loop_of(*args, **kwargs)`` (and ``split_of``, if
    given: whether that call splits its batch over the local devices). Supports calling, ``lower`` and
    ``_cache_size`` (the sum over the options seen) like a ``jax.jit`` object."""

    def __init__(self, fun, loop_of, split_of=None, **jit_kwargs):
        self._fun, self._loop_of, self._split_of, self._jit_kwargs = fun, loop_of, split_of, jit_kwargs
        self._jitted: dict = {}
        functools.update_wrapper(self, fun)

    def _for(self, args, kwargs):
        split = bool(self._split_of(*args, **kwargs)) if self._split_of is not None else False
        options = compiler_options(self._loop_of(*args, **kwargs), split=split)
        key = tuple(sorted(options.items())) if options else ()
        if key not in self._jitted:
            self._jitted[key] = jax.jit(self._fun, compiler_options=options, **self._jit_kwargs)
        return self._jitted[key]

    def __call__(self, *args, **kwargs):
        return self._for(args, kwargs)(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._for(args, kwargs).lower(*args, **kwargs)

    def _cache_size(self) -> int:
        return sum(jitted._cache_size() for jitted in self._jitted.values())


def _loop_argument(loop=None, *args, **kwargs):
    return loop


rollout_jit = LoopJit(rollout, _loop_argument, static_argnames=("loop", "num_steps", "remat"))


def batch_rollout(
    loop: ClosedLoop,
    params: LoopParams,
    plant_state,
    keys,
    num_steps: int,
    *,
    params_axes: Any = 0,
    state_axes: Any = 0,
    remat: bool = True,
):
    """``vmap`` of :func:`rollout` over a batch: ``keys`` (B, ...) always; any leaf of ``params`` / ``plant_state``
    batched according to ``params_axes`` / ``state_axes`` (``in_axes`` pytrees: 0 for batched, None for shared).
    Jit it from outside (see :func:`batch_rollout_jit`)."""
    fn = functools.partial(rollout, loop, num_steps=num_steps, remat=remat)
    return jax.vmap(fn, in_axes=(params_axes, state_axes, 0))(params, plant_state, keys)


batch_rollout_jit = LoopJit(
    batch_rollout, _loop_argument, static_argnames=("loop", "num_steps", "params_axes", "state_axes", "remat")
)


def sharded_batch_rollout(
    loop: ClosedLoop,
    params: LoopParams,
    plant_state,
    keys,
    num_steps: int,
    *,
    params_axes: Any = 0,
    state_axes: Any = 0,
    remat: bool = True,
    mesh: Mesh | None = None,
):
    """:func:`batch_rollout` with the batch split over the ``"batch"`` axis of ``mesh`` (default
    :func:`batch_mesh`, all local devices) by ``jax.shard_map``: each device runs the vmapped rollout on its own
    slice of B / devices rollouts as a program of its own, with no communication. Jit it from outside; B must be a
    multiple of the device count (else a :class:`~jaxtrack.errors.ParameterError`). Leaves batched in
    ``params_axes`` / ``state_axes`` (axis 0; other axes are refused) and ``keys`` are split, shared ones
    replicated. Returns what :func:`batch_rollout` returns, batch-major.

    Each device's results are bitwise those of :func:`batch_rollout` jitted alone on its slice with the same
    arguments and compile options (tested with jax 0.10.2 and 0.11.2; with 0.12.1 every entry above one float32 ulp of its leaf's scale
    still is, while the rounding residue of exact cancellations below it, e.g. a straight drive's 1e-20 m/s lateral
    velocity, may differ); against one program over the whole batch they agree to float rounding (XLA compiles other
    shapes differently). Gradients through it are those of :func:`batch_rollout`: a replicated input's cotangent
    is summed over the devices (tested against the unsharded gradient in float64).

    Why not :func:`shard_batch` and a plain ``jit``: XLA's SPMD partitioner then compiles one program over all
    devices, and a ``while`` loop whose condition reduces over the batch (the crawler Newton solve runs while any
    element of the batch still moves, :func:`jaxtrack.plants.tracked._newton`) gets an all-reduce in its
    condition: the devices meet at every loop trip, several times per plant sub-step, and each runs as many trips
    as the slowest element on any device. Measured on the project's 2-core VM (two host devices, float32, batch
    4096, 100 control steps, best of 7, 2026-12-17): the bench's crawler loop ran 1.09–1.21 M control steps/s with
    ``shard_batch`` + ``jit`` and 1.65–1.88 M with this function; the full circle loop 0.78–0.79 M and 1.14–1.27 M.
    Two processes on one core each ran 1.01 M each, 2.02 M together: with this function the two host devices
    scale close to two separate processes.

    jaxtrack's own entry points (the bench, the tuner with ``devices = "all"``) compile such programs with
    :func:`split_compile_options` (``compiler_options(..., split=True)``): no XLA:CPU intra-op splitting of their
    kernels when the devices occupy every CPU; from ~256 rollouts per device, where XLA splits kernels, their
    float32 results then differ at rounding level from a slice compiled with XLA's default.

    ``check_vma=False`` (:func:`split_over_devices`): the components create constant loop carries (counters, flags)
    that shard_map's replication check would require to be cast per device, and nothing inside communicates.
    """
    fn = functools.partial(batch_rollout, loop, num_steps=num_steps, params_axes=params_axes, state_axes=state_axes,
                           remat=remat)
    return split_over_devices(fn, (params_axes, state_axes, 0), mesh)(params, plant_state, keys)


def split_over_devices(batched_fn, in_axes, mesh: Mesh | None = None):
    """``batched_fn`` (a function of batched arguments, batch-major in and out, such as a ``vmap``) run with its
    batch split over the ``"batch"`` axis of ``mesh`` (default :func:`batch_mesh`) by ``jax.shard_map``, each
    device on its own slice with no communication (:func:`sharded_batch_rollout`, which is this applied to
    :func:`batch_rollout`).

    ``in_axes``: per positional argument an ``in_axes`` prefix tree of 0 (split along the leading axis) and None
    (replicated); every output leaf must be batch-major. The returned function raises
    :class:`~jaxtrack.errors.ParameterError` when the batch is not a multiple of the device count.
    """
    mesh = mesh or batch_mesh()
    count = mesh.devices.size

    def specs(axes, tree):
        def spec(axis, subtree):
            if axis not in (0, None):
                raise ParameterError(f"split over devices along axis 0 only, got in_axes {axis}")
            return jax.tree.map(lambda _: PartitionSpec("batch") if axis == 0 else PartitionSpec(), subtree)

        return jax.tree.map(spec, axes, tree, is_leaf=lambda x: x is None)

    def split(*args):
        arg_specs = tuple(specs(axes, arg) for axes, arg in zip(in_axes, args))
        batched = [leaf for arg, arg_spec in zip(args, arg_specs)
                   for leaf, leaf_spec in zip(jax.tree.leaves(arg), jax.tree.leaves(arg_spec, is_leaf=_is_spec))
                   if leaf_spec == PartitionSpec("batch")]
        if not batched:
            raise ParameterError("split over devices: no argument is batched (every in_axes is None)")
        batch = jnp.shape(batched[0])[0]
        if batch % count:
            raise ParameterError(f"batch of {batch} rollouts cannot be split over {count} devices")
        return jax.shard_map(batched_fn, mesh=mesh, in_specs=arg_specs, out_specs=PartitionSpec("batch"),
                             check_vma=False)(*args)

    return split


def _is_spec(x) -> bool:
    return isinstance(x, PartitionSpec)


def batch_mesh() -> Mesh:
    """A 1-D mesh named ``"batch"`` over all local devices (CPU cores exposed as host devices, or GPUs)."""
    return Mesh(np.asarray(jax.local_devices()), ("batch",))


def shard_batch(tree, mesh: Mesh | None = None):
    """Place every leaf of ``tree`` with its leading (batch) axis split over the mesh's ``"batch"`` axis.

    The batch size must be a multiple of the device count. Under ``jit`` XLA's SPMD partitioner then splits the
    vmapped rollout over the devices, but puts an all-reduce into every ``while`` condition that reduces over the
    batch (the crawler Newton solve's), so the devices meet at every loop trip: for rollouts use
    :func:`sharded_batch_rollout` (1.5x the control steps per second on two host devices), which takes inputs
    placed by this function or not. Leaves without a leading batch axis must not be passed.
    """
    mesh = mesh or batch_mesh()
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    count = mesh.devices.size

    def place(leaf):
        leaf = jnp.asarray(leaf)
        if leaf.ndim == 0 or leaf.shape[0] % count:
            raise ParameterError(f"batch of {leaf.shape[:1]} cannot be split over {count} devices")
        return jax.device_put(leaf, sharding)

    return jax.tree.map(place, tree)
