"""``jaxusv bench`` / ``python -m benchmarks``: the arguments (defined by the thin entry
:mod:`jaxusv.bench`, which the installed package keeps) run through the harness."""
from __future__ import annotations

import math
import sys

from jaxusv.config import ConfigError, load_config, parse_assignments
from jaxusv.io import write_json

from . import DEFAULT_BATCHES, NUMPY_T_FINAL
from .report import format_table, write_plots
from .run import FIXED_STEP, run_bench, table2_config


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
    """Run the benchmark for the parsed ``jaxusv bench`` arguments; print the table."""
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
    if cfg.simulation.integrator == "auto":  # what "auto" would pick in continuous mode is not the peers' kernel
        cfg = cfg.updated(FIXED_STEP)
    if cfg.integrator().name != "rk4":
        raise ConfigError("simulation.integrator: jaxusv bench times the fixed-step RK4 kernel the peers share; "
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
                    numba_threads=args.numba_threads, progress=progress)
    if args.plots:
        res["plots"] = write_plots(res, args.plots)
    print(format_table(res))
    if args.json:
        write_json(args.json, res)
    return 0
