"""``python -m benchmarks [options]`` (from the repository root): the options of the harness,
checked, and the benchmark run with them.

:func:`main` runs through :func:`jaxusv.cli.run`, so the harness gets the command line's set-up
(JAX's 64-bit mode, the XLA CPU options, one CPU device per core, the compilation cache) and
its errors (one line naming the option, exit status 2; ``--traceback`` for the traceback)."""
from __future__ import annotations

import argparse
import math
import sys

from jaxusv import cli
from jaxusv.config import ConfigError, load_config, parse_assignments
from jaxusv.io import write_json
from jaxusv.sim import batch

from . import DEFAULT_BATCHES, NUMPY_T_FINAL
from .report import format_table, write_plots
from .run import FIXED_STEP, run_bench, table2_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``python -m benchmarks``."""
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
    p.add_argument("--lane", type=_lane, default=batch.LANE, metavar="WIDTH|none",
                   help=f"run_batch's block width: trajectories a device runs side by side (default "
                        f"{batch.LANE}; none: one vmap of each device's share)")
    p.add_argument("--block-sweep", type=_lane, nargs="+", default=None, metavar="WIDTH|none",
                   help="instead of the benchmark: steps/s of run_batch at these block widths for each --batch, "
                        "split over every device, against one vmap of each device's share and the Numba peer")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def _lane(text: str):
    """A block width: an integer, or "none" (None)."""
    if text.strip().lower() == "none":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"an integer or none, got {text!r}") from None


def parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m benchmarks``."""
    p = argparse.ArgumentParser(prog="python -m benchmarks", description="Benchmark the batched JAX rollout against "
                                "Numba / NumPy peers (Table 2 scenario); outputs: benchmarks/README.md.")
    p.add_argument("--traceback", action="store_true", help="show Python tracebacks on errors")
    add_arguments(p)
    return p


def main(argv=None) -> int:
    """``python -m benchmarks [options]``: the exit status."""
    return cli.run(parser, lambda args: run, argv)


def check(args) -> None:
    """Refuse, in one line naming the option, values the benchmark cannot honour, before any
    work: non-finite or non-positive horizons, counts below 1, and options ``--quick`` would
    silently replace."""
    for flag, v in (("--t-final", args.t_final), ("--numpy-t-final", args.numpy_t_final),
                    ("--grad-t-final", args.grad_t_final), *(("--horizons", h) for h in args.horizons or ())):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{flag}: must be a finite number of seconds > 0, got {v!r}", key=flag)
    sweep_t = getattr(args, "lane_sweep_t_final", None)
    if sweep_t is not None and not (math.isfinite(sweep_t) and sweep_t > 0):
        raise ConfigError(f"--lane-sweep-t-final: must be a finite number of seconds > 0, got {sweep_t!r}",
                          key="--lane-sweep-t-final")
    for flag, v in (("--repeats", args.repeats), ("--grad-batch", args.grad_batch),
                    *(("--lane-sweep", w) for w in getattr(args, "lane_sweep", None) or ()),
                    *(("--block-sweep", w) for w in getattr(args, "block_sweep", None) or () if w is not None),
                    ("--lane", getattr(args, "lane", None)),
                    ("--numba-threads", args.numba_threads), *(("--batch", b) for b in args.batch)):
        if v is not None and v < 1:
            raise ConfigError(f"{flag}: must be >= 1, got {v!r}", key=flag)
    if args.quick:
        replaced = [flag for flag, given in (("--batch", list(args.batch) != list(DEFAULT_BATCHES)),
                                              ("--t-final", args.t_final is not None),
                                              ("--numpy-t-final", args.numpy_t_final != NUMPY_T_FINAL)) if given]
        if replaced:
            raise ConfigError(f"{replaced[0]}: --quick sets {', '.join(replaced)} itself; drop --quick or the option",
                              key=replaced[0])


def run(args) -> int:
    """Run the benchmark for the parsed options; print the table."""
    check(args)
    changes = parse_assignments(args.changes)
    cfg = load_config(args.config, changes) if args.config else table2_config(changes)
    progress = None if args.quiet else (lambda msg: print(f"[bench] {msg}", file=sys.stderr, flush=True))
    if args.lane_sweep:
        from .lanes import format_sweep, sweep

        res = sweep(cfg, args.lane_sweep, args.lane_sweep_t_final, repeats=args.repeats, progress=progress)
        print(format_sweep(res))
        if args.json:
            write_json(args.json, res)
        return 0
    if args.block_sweep:
        from .blocks import format_sweep as format_blocks
        from .blocks import sweep as block_sweep

        c = cfg.updated(FIXED_STEP) if cfg.simulation.integrator == "auto" else cfg
        if args.precision:
            c = c.updated({"simulation.precision": args.precision})
        res = block_sweep(c, args.batch, args.block_sweep, args.t_final or 2.0, repeats=args.repeats,
                          numba=not args.no_numba, threads=args.numba_threads, progress=progress)
        print(format_blocks(res))
        if args.json:
            write_json(args.json, res)
        return 0
    if cfg.simulation.integrator == "auto":  # what "auto" would pick in continuous mode is not the peers' kernel
        cfg = cfg.updated(FIXED_STEP)
    if cfg.integrator().name != "rk4":
        raise ConfigError("simulation.integrator: the benchmark times the fixed-step RK4 kernel the peers share; "
                          "time the adaptive integrator with python -m benchmarks.converged", key="simulation.integrator")
    horizons = args.horizons
    t_final = args.t_final
    if args.plots and horizons is None and not args.quick:
        T = t_final or cfg.simulation.t_final
        horizons = [T / 4, T / 2, T]
    res = run_bench(cfg, batches=args.batch, t_final=t_final, repeats=args.repeats, precision=args.precision,
                    quick=args.quick, numpy=not args.no_numpy, numba=not args.no_numba,
                    grad=False if args.no_grad else args.grad,
                    roof=not args.no_roofline, recompile=not args.no_recompile, numpy_t_final=args.numpy_t_final,
                    grad_batch=args.grad_batch, grad_t_final=args.grad_t_final, horizons=horizons,
                    numba_threads=args.numba_threads, lane=args.lane, progress=progress)
    if args.plots:
        res["plots"] = write_plots(res, args.plots)
    print(format_table(res))
    if args.json:
        write_json(args.json, res)
    return 0
