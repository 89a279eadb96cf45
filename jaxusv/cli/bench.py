"""``jaxusv bench``: the options of the benchmark, and a thin entry to its harness.

The harness (machine info, HLO census, roofline, NumPy and Numba peers) is not part of
the installed package: it is the ``benchmarks/`` folder of the repository, run from
the repository root as ``python -m benchmarks [options]`` (the same as
``python -m jaxusv bench [options]`` there).  Elsewhere this command says so in one
line (exit 2).  Options and outputs: benchmarks/README.md.
"""
from __future__ import annotations

import argparse
import importlib

from ..config import ConfigError

#: Batch sizes measured by default.
DEFAULT_BATCHES = (256, 1024, 4096)
#: Horizon (s) of the timed NumPy run by default.
NUMPY_T_FINAL = 1.0
#: Where the harness lives, for the message when it cannot be imported.
WHERE = ("the benchmark harness is not part of the installed package: it is the benchmarks/ folder of the "
         "jaxusv repository; run `python -m benchmarks` (or `python -m jaxusv bench`) from a clone's root")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``jaxusv bench`` / ``python -m benchmarks``."""
    p.add_argument("config", nargs="?", default=None,
                   help="TOML scenario (default: the Table 2 scenario, sweeps/paper_waves.toml)")
    p.add_argument("--set", dest="changes", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config key (repeatable)")
    p.add_argument("--batch", type=int, nargs="+", default=list(DEFAULT_BATCHES),
                   help="batch sizes (default " + " ".join(map(str, DEFAULT_BATCHES)) + ")")
    p.add_argument("--t-final", type=float, default=None,
                   help="timed horizon in s (default: the scenario's 200 s); full-horizon walls are extrapolated")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per measurement; the median is reported")
    p.add_argument("--precision", choices=("float64", "float32"), default=None, help="JAX precision (peers: float64)")
    p.add_argument("--json", metavar="FILE", help="write the full results as JSON")
    p.add_argument("--plots", metavar="DIR", help="write throughput_vs_batch.png and wall_vs_horizon.png")
    p.add_argument("--horizons", type=float, nargs="+", default=None,
                   help="horizons (s) for the wall-vs-horizon sweep (default with --plots: t_final x 1/4, 1/2, 1)")
    p.add_argument("--quick", action="store_true",
                   help="reduced CI form: one small batch, a short horizon, both peers, everything else small")
    p.add_argument("--numpy-t-final", type=float, default=NUMPY_T_FINAL,
                   help=f"horizon (s) of the timed NumPy run (default {NUMPY_T_FINAL:g})")
    p.add_argument("--grad-batch", type=int, default=None, help="batch of the gradient benchmark (default: smallest --batch)")
    p.add_argument("--grad-t-final", type=float, default=None, help="horizon (s) of the gradient benchmark (default: --t-final)")
    p.add_argument("--numba-threads", type=int, default=None, help="Numba threads (default: all cores)")
    p.add_argument("--grad", action="store_true", default=None, help="include the gradient benchmark with --quick")
    for flag, what in (("numba", "the Numba peer"), ("numpy", "the NumPy peer"), ("grad", "the gradient benchmark"),
                       ("roofline", "the roofline (3 extra compiles)"), ("recompile", "the recompilation check")):
        p.add_argument(f"--no-{flag}", action="store_true", help=f"skip {what}")
    p.add_argument("--lane-sweep", type=int, nargs="+", default=None, metavar="WIDTH",
                   help="instead of the benchmark: steps/s of RK4 and the adaptive integrator at these lane "
                        "widths (vmapped trajectories on one device; e.g. 1 32 256 1024 4096 on a GPU)")
    p.add_argument("--lane-sweep-t-final", type=float, default=1.0,
                   help="horizon (s) of each lane-sweep point (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def cmd_bench(args) -> int:
    try:
        harness = importlib.import_module("benchmarks.cli")
    except ModuleNotFoundError as e:
        if e.name not in ("benchmarks", "benchmarks.cli"):
            raise
        raise ConfigError(f"bench: {WHERE}", key="bench") from None
    return harness.run(args)
