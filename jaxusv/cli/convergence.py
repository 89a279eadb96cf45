"""``jaxusv convergence CONFIG``: rerun a config at dt, dt/2, dt/4, ... and show how results move."""
from __future__ import annotations

from .. import io
from ..config import ConfigError
from ..io import write_json
from ..sim.convergence import FINE_STEP_DTS, format_study, study
from .common import add_config_arguments, load

#: dt / 2^(levels - 1) multiplies the step count by 2^(levels - 1): 2048x at 12.
MAX_LEVELS = 12


def add_arguments(p) -> None:
    add_config_arguments(p, out=False)
    p.add_argument("--levels", type=int, default=4, help=f"number of dt halvings + 1, 2 to {MAX_LEVELS} (default 4)")
    p.add_argument("--dt", type=float, nargs="+", default=None, metavar="DT",
                   help="fixed steps to compare instead of the halvings, each dividing simulation.dt")
    p.add_argument("--fine-steps", action="store_true",
                   help="fixed steps from 5e-3 down to 2.5e-6 s against the adaptive integrator, the study of the "
                        "continuous law's fast mode (slow: minutes)")
    p.add_argument("--adaptive", action="store_true", help="add the adaptive (error-controlled) run as the reference")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="Monte Carlo over wave seeds 0..N-1 at every level: means with 95 %% CIs and paired changes")
    p.add_argument("--json", metavar="FILE", help="also write the study as JSON (a regular file, replaced atomically; "
                   "through a symbolic link, the file it points to)")


def cmd_convergence(args) -> int:
    if not 2 <= args.levels <= MAX_LEVELS:
        raise ConfigError(f"--levels: must lie in [2, {MAX_LEVELS}], got {args.levels}", key="--levels")
    for dt in args.dt or ():
        if not (dt > 0 and dt == dt and dt != float("inf")):
            raise ConfigError(f"--dt: must be a finite step > 0 s, got {dt!r}", key="--dt")
    if args.fine_steps and args.dt:
        raise ConfigError("--dt: --fine-steps sets the steps itself; give one of --fine-steps or --dt", key="--dt")
    if args.json is not None:
        io.write_target(args.json)  # a FIFO, a device, a directory or "" is refused before the study runs
    cfg = load(args)
    dts = FINE_STEP_DTS if args.fine_steps else args.dt
    result = study(cfg, levels=args.levels, progress=not args.quiet, dts=dts,
                   adaptive=True if (args.fine_steps or args.adaptive) else None, seeds=args.seeds)
    print(format_study(result))
    if args.json is not None:
        write_json(args.json, result)
    return 0
