"""``jaxusv reproduce --out DIR [--quick]``: :func:`jaxusv.paper.run` (or :func:`jaxusv.paper.rewrite`) with checked sizes."""
from __future__ import annotations

import dataclasses
from pathlib import Path

from ..config import ConfigError
from ..montecarlo.section import PERTURBATION_STREAM
from ..paper.report import rewrite, run
from ..paper.scenarios import CACHE, FULL, QUICK
from ..validate import INT64_MAX
from .convergence import MAX_LEVELS


#: Wave seeds of one Monte Carlo (montecarlo.seeds' bound) and worker threads.
MC_SEEDS_MAX = PERTURBATION_STREAM - 1
MAX_JOBS = 256


def add_arguments(p) -> None:
    """The options of ``jaxusv reproduce``."""
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty --out directory")
    p.add_argument("--quick", action="store_true",
                   help=f"fast version for CI: calm {QUICK.calm_t_final:g} s, waves {QUICK.waves_t_final:g} s, "
                        f"{QUICK.mc_seeds} seeds ({QUICK.converged_seeds} converged), {QUICK.levels} step sizes")
    p.add_argument("--seeds", type=int, help=f"Monte Carlo wave seeds (default {FULL.mc_seeds}; quick {QUICK.mc_seeds})")
    p.add_argument("--converged-seeds", type=int,
                   help=f"Monte Carlo wave seeds of the converged continuous mode (adaptive, ~100x the cost of a 5 ms "
                        f"run; default {FULL.converged_seeds}; quick {QUICK.converged_seeds})")
    p.add_argument("--sensitivity-seeds", type=int,
                   help=f"wave seeds per sensitivity row (default {FULL.sensitivity_seeds}; quick {QUICK.sensitivity_seeds})")
    p.add_argument("--levels", type=int, help=f"step sizes of the study, dt/2^j (default {FULL.levels}; quick {QUICK.levels})")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0, as sweeps/paper_waves.toml)")
    p.add_argument("--jobs", type=int, help="worker threads (default min(2, CPUs))")
    p.add_argument("--gallery", metavar="DIR", help="also write the documentation's gallery figures, small, into DIR (e.g. docs)")
    p.add_argument("--rewrite", action="store_true",
                   help=f"only regenerate figures and reports of --out from its runs/{CACHE} (no simulation)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def cmd_reproduce(args) -> int:
    size = QUICK if args.quick else FULL
    changes = {}
    for name, attr, low, high in (("--seeds", "seeds", 2, MC_SEEDS_MAX), ("--converged-seeds", "converged_seeds", 2, MC_SEEDS_MAX),
                                  ("--sensitivity-seeds", "sensitivity_seeds", 2, MC_SEEDS_MAX),
                                  ("--levels", "levels", 1, MAX_LEVELS), ("--jobs", "jobs", 1, MAX_JOBS),
                                  ("--seed", "seed", 0, INT64_MAX)):
        v = getattr(args, attr)
        if v is not None and not low <= v <= high:
            raise ConfigError(f"{name}: must lie in [{low}, {high}], got {v}", key=name)
    if args.rewrite:
        given = [name for name, attr in (("--quick", "quick"), ("--seeds", "seeds"), ("--converged-seeds", "converged_seeds"),
                                         ("--sensitivity-seeds", "sensitivity_seeds"), ("--levels", "levels"),
                                         ("--jobs", "jobs")) if getattr(args, attr) not in (None, False)]
        if given or args.seed != 0 or args.force:
            flags = given + (["--seed"] if args.seed != 0 else []) + (["--force"] if args.force else [])
            raise ConfigError(f"--rewrite: redraws the reports of the runs already in --out with their own sizes and "
                              f"seed; {', '.join(flags)} would not apply (rerun without --rewrite to change them)",
                              key="--rewrite")
    if args.seeds is not None:
        changes["mc_seeds"] = args.seeds
    if args.converged_seeds is not None:
        changes["converged_seeds"] = args.converged_seeds
        changes["converged_lane"] = min(size.converged_lane, args.converged_seeds)
    if args.sensitivity_seeds is not None:
        changes["sensitivity_seeds"] = args.sensitivity_seeds
    if args.levels is not None:
        changes["levels"] = args.levels
    if changes:
        size = dataclasses.replace(size, name=size.name + "+custom" if size is QUICK else "custom", **changes)
        if size.name == "custom" and dataclasses.replace(size, name=FULL.name) == FULL:
            size = FULL
    log = (lambda *a, **k: None) if args.quiet else (lambda msg: print(msg, flush=True))
    if args.rewrite:
        rewrite(args.out, log=log, gallery=Path(args.gallery) if args.gallery else None)
        return 0
    run(args.out, size, seed=args.seed, jobs=args.jobs, force=args.force, log=log,
        gallery=Path(args.gallery) if args.gallery else None)
    return 0
