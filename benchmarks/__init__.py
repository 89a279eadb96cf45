"""The benchmark harness of jaxusv: throughput of the batched JAX rollout against
hand-written CPU peers.  It lives in the repository, not in the installed package; run
it from the repository root as ``python -m benchmarks [options]``; it imports jaxusv, and
jaxusv never imports it.  Options and outputs: benchmarks/README.md.

Workload: the Table 2 scenario (NTTC, waves, straight line, dt = 0.005 s, 200 s;
``sweeps/paper_waves.toml``), every trajectory with its own wave-noise key, all other
parameters shared.  For each batch size it reports vehicle-steps per second
(compilation excluded, median of ``--repeats`` runs), the compile time, the peak
resident memory of the measurement, the device, cores and precision; beside it, in the
same process and on the same workload:

* the Numba peer (:mod:`benchmarks.numba_peer`): ``prange`` over trajectories,
  float64, the same arithmetic per step -- optional, reported unavailable without numba;
* the plain NumPy peer (:mod:`benchmarks.numpy_peer`): one trajectory, one Python loop,
  timed on a short run and *extrapolated* linearly (said so in the output).

Then the cost of a gradient of a tuning-like cost (reverse and forward mode over the 7
gains) relative to the forward pass, the roofline (flops per step from XLA's cost
analysis, achieved GFLOP/s, fraction of an *estimated* peak), the HLO of the step loop,
whether changing numeric config values recompiles, and optionally plots.

Shorter horizons (``--t-final``) are timed as they are; the wall time of the full
horizon is extrapolated and flagged as such.  Timings on a shared machine are noisy:
the load average at the start and the end is recorded.

Modules, by role: :mod:`~benchmarks.machine` (CPU, peak estimate, memory),
:mod:`~benchmarks.forward` (the JAX kernel timed, recompilation check),
:mod:`~benchmarks.gradient`, :mod:`~benchmarks.hlo` (HLO census, roofline),
:mod:`~benchmarks.peers` (the peers timed), :mod:`~benchmarks.run` (the driver),
:mod:`~benchmarks.report` (table, plots), :mod:`~benchmarks.cli`.
"""

#: Batch sizes measured by default.
DEFAULT_BATCHES = (256, 1024, 4096)
#: Horizon (s) of the timed NumPy run by default.
NUMPY_T_FINAL = 1.0
