"""XLA CPU compiler options the rollout needs to run fast, set before JAX starts.

``XLA_FLAGS`` is read once, when JAX creates its CPU backend (the first computation).
The command line calls :func:`apply` first thing; importing jaxusv does not (a library
leaves the process's settings alone), so a notebook that wants the fast CPU rollout
calls it before its first JAX computation.  A flag already named in ``XLA_FLAGS`` is
left as the user set it.  Without it results are the same, rollouts slower
(``python -m benchmarks`` reports whether the step loop compiled with multi-output fusions).

* ``--xla_backend_extra_options=xla_cpu_use_multi_output_fusion``: without it XLA's
  CPU fusion duplicates shared subexpressions into every consumer, and the rollout's
  element-wise step (each RK4 stage feeds 14 state derivatives) recomputes whole
  stages per output; with it, shared values are computed once and fused as
  multi-output loops.  Measured 2.5x on the Table 2 kernel (benchmarks/README.md).

* ``xla_cpu_small_while_loop_byte_threshold`` (:data:`SMALL_LOOP_BYTES`): XLA's CPU runtime
  runs a loop body as a sequence of kernels ("thunks"), ~50 ns of dispatch each; a scalar
  loop body of hundreds of small fusions (the adaptive integrator's attempt: ~400 kernels)
  spends most of its time there.  A ``while`` whose cost analysis accesses fewer bytes than
  the threshold is compiled into one kernel instead.  The default (1024 bytes) leaves the
  adaptive loop thunk by thunk; 10 MB takes it into one kernel up to a lane width of 256
  (5x less CPU per attempt for one trajectory, 1.8x at lane 64; benchmarks/converged.py)
  while the fixed-step RK4 scan of a wide batch (1024 lanes) stays as it is.  A loop
  compiled this way goes through XLA's other (elemental) emitter, whose transcendental
  functions may round differently in the last bit: results move at that level (in the
  chattering fast mode, where rounding differences grow, RMS inputs at ~1e-7 relative).

Neither changes the arithmetic beyond that (no fast-math).  Not set, on purpose:
``--xla_cpu_prefer_vector_width=512`` (20 % faster here) miscompiles float64
``jnp.arctan`` on AVX-512 CPUs with JAX 0.10.2 (errors of 1.5 rad on 64-element
arrays; ``tests/test_elementary.py`` would catch it).  The command line also spreads work
over every core (:func:`use_all_cores`).
"""
from __future__ import annotations

import os

#: Loops whose XLA cost analysis reads and writes fewer bytes than this run as one kernel.
SMALL_LOOP_BYTES = 10_000_000

FLAGS = {
    "--xla_backend_extra_options": "xla_cpu_use_multi_output_fusion,"
                                   f"xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}",
}
DEVICE_COUNT = "--xla_force_host_platform_device_count"


def _add(name: str, value: str) -> None:
    current = os.environ.get("XLA_FLAGS", "")
    if name not in current:
        os.environ["XLA_FLAGS"] = f"{current} {name}={value}".strip()


def apply() -> None:
    """Add :data:`FLAGS` to ``XLA_FLAGS`` (those not already there)."""
    for name, value in FLAGS.items():
        _add(name, value)


def cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def use_all_cores() -> None:
    """One XLA CPU device per core (unless ``XLA_FLAGS`` sets the count): the Monte
    Carlo engine and ``python -m benchmarks`` shard trajectories across devices.  Only takes
    effect before JAX's first computation; the command line calls it first thing."""
    _add(DEVICE_COUNT, str(cores()))
