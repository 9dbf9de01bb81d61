"""Arithmetic work of a closed-loop step and the compute bound it sets on this machine (``jaxtrack bench``).

A throughput target in control steps per second is only reachable if the step's arithmetic fits into the machine's
time. This module counts that arithmetic and sets it against the CPU's peak:

* :func:`operation_counts` walks the jaxpr of one vehicle's step and counts elementwise operations by primitive,
  after value numbering (an equation with the same primitive, parameters and operands as an earlier one in the
  same scope is not counted again: the primal re-traced inside each ``jax.jvp``, which XLA's common-subexpression
  elimination removes too). Scans count their body times their length, while loops times a given trip count.
* :func:`vector_peak` is the CPU's peak elementwise rate (cores × clock × SIMD lanes × two vector ports), and
  :func:`required_rate` the rate a throughput target needs at one lane operation per counted operation: a lower
  bound on the work, since a divide or a transcendental costs many.

The count is of the work as traced (before XLA's algebraic simplification), and a dot or a random-bit draw counts
one operation per output element; it is an estimate of the work, good to tens of per cent, not a cycle count.
"""

from __future__ import annotations

import collections
import itertools
import math

TRANSCENDENTAL = frozenset(
    {"tanh", "exp", "exp2", "expm1", "log", "log1p", "sin", "cos", "tan", "atan2", "asin", "acos", "atan", "sqrt",
     "rsqrt", "cbrt", "pow", "erf", "erf_inv", "logistic", "sinh", "cosh", "asinh", "acosh", "atanh"}
)
# Primitives that move or relabel data without arithmetic (counted apart, not as work).
DATA_MOVEMENT = frozenset(
    {"broadcast_in_dim", "reshape", "squeeze", "expand_dims", "concatenate", "slice", "dynamic_slice",
     "dynamic_update_slice", "gather", "scatter", "transpose", "convert_element_type", "copy", "copy_p", "iota",
     "pad", "rev", "bitcast_convert_type", "device_put", "random_wrap", "random_unwrap", "random_seed",
     "stop_gradient"}
)
# Call-like primitives whose body runs once per call, inlined into the caller's scope for value numbering.
_INLINED = frozenset({"pjit", "jit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call",
                      "custom_vjp_call_jaxpr", "remat", "checkpoint", "custom_lin"})


def operation_counts(fn, *args, while_trips: float = 1.0) -> dict:
    """Elementwise operations of ``fn(*args)`` by primitive, counted on its jaxpr.

    Every equation counts the element count of its largest output. Scans multiply their body by their length,
    while loops their condition and body by ``while_trips`` (a data-dependent trip count, given by the caller),
    conditionals count their first branch; calls (jit, custom_jvp/vjp, remat) are inlined. Value numbering within
    a scope (the jaxpr, with calls inlined; each loop body is a scope of its own) drops repeated equations.

    Returns ``{"by_primitive": {name: n}, "arithmetic": n, "transcendental": n, "data": n}``, where arithmetic is
    everything neither transcendental nor data movement (comparisons and selects included).
    """
    import jax
    from jax.extend import core as jax_core

    counts: collections.Counter = collections.Counter()
    # Fresh value numbers: a jitted function's body is one Jaxpr object shared by all its calls, so the ids of its
    # variables would make the results of different calls look equal.
    numbers = itertools.count()

    def bodies(eqn):
        for value in eqn.params.values():
            for item in value if isinstance(value, (tuple, list)) else (value,):
                if isinstance(item, jax_core.ClosedJaxpr):
                    yield item.jaxpr
                elif isinstance(item, jax_core.Jaxpr):
                    yield item

    def elements(var) -> int:
        shape = getattr(getattr(var, "aval", None), "shape", ())
        return math.prod(shape) if shape else 1

    def params_key(eqn):
        return tuple(sorted((k, repr(v)) for k, v in eqn.params.items()
                            if not isinstance(v, (jax_core.ClosedJaxpr, jax_core.Jaxpr))))

    def walk(jaxpr, weight: float, env: dict, table: dict) -> list:
        def canon(atom):
            if isinstance(atom, jax_core.Literal):
                return ("literal", repr(atom.val), str(atom.aval))
            if atom not in env:
                env[atom] = ("value", next(numbers))
            return env[atom]

        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            operands = tuple(canon(v) for v in eqn.invars)
            inner = list(bodies(eqn))
            if name in _INLINED and inner:
                body = inner[0]
                scope = dict(zip(body.invars, operands[len(operands) - len(body.invars):]))
                results = walk(body, weight, scope, table)
                env.update(zip(eqn.outvars, results))
                continue
            if inner:
                multiplier = (while_trips if name == "while" else eqn.params["length"] if name == "scan" else 1.0)
                for body in inner[:1] if name == "cond" else inner:
                    walk(body, weight * multiplier, {}, {})
                continue
            key = (name, params_key(eqn), operands)
            if key in table:
                env.update(zip(eqn.outvars, table[key]))
                continue
            table[key] = tuple(("value", next(numbers)) for _ in eqn.outvars)
            env.update(zip(eqn.outvars, table[key]))
            counts[name] += weight * max((elements(v) for v in eqn.outvars), default=1)
        return [canon(v) for v in jaxpr.outvars]

    walk(jax.make_jaxpr(fn)(*args).jaxpr, 1.0, {}, {})
    by_primitive = dict(counts.most_common())
    kinds = collections.Counter()
    for name, n in by_primitive.items():
        kinds["transcendental" if name in TRANSCENDENTAL else "data" if name in DATA_MOVEMENT else "arithmetic"] += n
    return {"by_primitive": by_primitive, "arithmetic": kinds["arithmetic"], "transcendental": kinds["transcendental"],
            "data": kinds["data"]}


def vector_peak() -> dict:
    """This CPU's peak elementwise float32 rate [lane operations/s]: cores × clock × SIMD lanes × 2 vector ALU ports
    (AVX-512: 16 lanes, AVX2: 8, else 4; cores from the affinity mask, clock and ISA from /proc/cpuinfo), and the
    same at XLA:CPU's default preferred vector width of 256 bits. ``{}`` where /proc/cpuinfo is not readable."""
    import os

    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as handle:
            lines = handle.read().splitlines()
    except OSError:
        return {}
    mhz = [float(line.split(":")[1]) for line in lines if line.startswith("cpu MHz")]
    flags = next((line.split(":")[1].split() for line in lines if line.startswith("flags")), [])
    if not mhz:
        return {}
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    clock = max(mhz) * 1e6
    return {"cores": cores, "clock_hz": clock, "lanes": lanes, "ports": 2,
            "lane_ops_per_s": cores * clock * lanes * 2, "lane_ops_per_s_256bit": cores * clock * min(lanes, 8) * 2}


def required_rate(counts: dict, steps_per_s: float) -> dict:
    """The elementwise rate [lane operations/s] that ``steps_per_s`` closed-loop steps per second of ``counts``
    (per rollout, :func:`operation_counts`) need at the very least: every counted operation at one lane operation
    (a divide costs 10–20 multiplies' throughput on x86 and a tanh or expm1 polynomial some 20–30), and that rate
    over :func:`vector_peak` (above 1: out of this CPU's reach, whatever the implementation)."""
    needed = steps_per_s * (counts["arithmetic"] + counts["transcendental"])
    peak = vector_peak()
    out = {"steps_per_s": steps_per_s, "lane_ops_per_s": needed, "peak": peak}
    if peak:
        out["over_peak"] = needed / peak["lane_ops_per_s"]
        out["over_peak_256bit"] = needed / peak["lane_ops_per_s_256bit"]
    return out
