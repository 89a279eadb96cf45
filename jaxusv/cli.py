"""Command line: ``jaxusv simulate | convergence | ...`` (also ``python -m jaxusv``).

Errors in the input end in one line on stderr naming the culprit and a non-zero
exit status; ``--traceback`` shows the Python traceback instead.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import traceback as tb
import warnings
from pathlib import Path
from typing import Optional

import jax

from . import __version__, commands, io, xla_flags
from .config import ConfigError, load_config, parse_assignments
from .io import OutputError, prepare_dir, write_json, write_run
from .sim.convergence import R15_DTS, format_status, format_study, status, study
from .sim.scenario import settings
from .sim.simulate import simulate

EXIT_INPUT = 2
#: dt / 2^(levels - 1) multiplies the step count by 2^(levels - 1): 2048x at 12.
MAX_LEVELS = 12


def _common(p: argparse.ArgumentParser, out: bool = True) -> None:
    p.add_argument("config", help="TOML run definition, or the name of a shipped example (jaxusv sweeps)")
    p.add_argument("--set", dest="changes", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config key, e.g. --set controller.law=rc (repeatable)")
    if out:
        p.add_argument("--out", required=True, help="output directory")
        p.add_argument("--force", action="store_true", help="overwrite a non-empty --out directory")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="jaxusv", description="Simulate, Monte Carlo, tune and benchmark RC / NTTC region tracking of the "
                                   "CyberShip II model ship.")
    ap.add_argument("--version", action="version", version=f"jaxusv {__version__}")
    ap.add_argument("--traceback", action="store_true",
                    help="show Python tracebacks on errors (also accepted after the subcommand)")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="run one config; writes summary.json and trajectories.npz")
    _common(p)

    p = sub.add_parser("convergence", help="rerun a config at dt, dt/2, dt/4, dt/8 and show how results move")
    _common(p, out=False)
    p.add_argument("--levels", type=int, default=4, help=f"number of dt halvings + 1, 2 to {MAX_LEVELS} (default 4)")
    p.add_argument("--dt", type=float, nargs="+", default=None, metavar="DT",
                   help="fixed steps to compare instead of the halvings, each dividing simulation.dt")
    p.add_argument("--r15", action="store_true",
                   help="the R15 study: fixed steps 5e-3 ... 2.5e-6 s against the adaptive integrator (slow: minutes)")
    p.add_argument("--adaptive", action="store_true", help="add the adaptive (error-controlled) run as the reference")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="Monte Carlo over wave seeds 0..N-1 at every level: means with 95 %% CIs and paired changes")
    p.add_argument("--json", metavar="FILE", help="also write the study as JSON (a regular file, replaced atomically; "
                   "through a symbolic link, the file it points to)")

    commands.register(sub, _common)
    return ap


def _load(args):
    return load_config(args.config, parse_assignments(args.changes))


def cmd_simulate(args) -> int:
    cfg = _load(args)
    s = settings(cfg, record=False)  # the law and the integrator, resolved and checked before anything is written
    out = prepare_dir(args.out, args.force)
    res = simulate(cfg)
    conv = status(s, res.metrics)  # does this number belong to the model or to dt?
    write_run(out, res, {"convergence": conv})
    if not args.quiet:
        m = res.metrics
        fmt = lambda a: "[" + ", ".join(f"{x:.4g}" for x in a) + "]"
        print(f"{res.law} {cfg.controller.sampling} dt={cfg.simulation.dt:g}s "
              f"t_final={cfg.simulation.t_final:g}s: rms_tau={fmt(m['rms_tau'][0])} "
              f"in_region={m['in_region_fraction'][0]:.3f} wall={res.wall_time_s:.2f}s "
              f"(compile {res.compile_time_s:.2f}s) -> {out}")
        print(format_status(conv))
    return 0


def cmd_convergence(args) -> int:
    if not 2 <= args.levels <= MAX_LEVELS:
        raise ConfigError(f"--levels: must lie in [2, {MAX_LEVELS}], got {args.levels}", key="--levels")
    for dt in args.dt or ():
        if not (dt > 0 and dt == dt and dt != float("inf")):
            raise ConfigError(f"--dt: must be a finite step > 0 s, got {dt!r}", key="--dt")
    if args.r15 and args.dt:
        raise ConfigError("--dt: --r15 sets the steps itself; give one of --r15 or --dt", key="--dt")
    if args.json is not None:
        io.write_target(args.json)  # a FIFO, a device, a directory or "" is refused before the study runs
    cfg = _load(args)
    dts = R15_DTS if args.r15 else args.dt
    result = study(cfg, levels=args.levels, progress=not args.quiet, dts=dts,
                   adaptive=True if (args.r15 or args.adaptive) else None, seeds=args.seeds)
    print(format_study(result))
    if args.json is not None:
        write_json(args.json, result)
    return 0


COMMANDS = {"simulate": cmd_simulate, "convergence": cmd_convergence}


def main(argv=None) -> int:
    xla_flags.apply()  # the rollout's XLA CPU options, before JAX starts its backend
    xla_flags.use_all_cores()  # one CPU device per core, if JAX has not started yet
    jax.config.update("jax_enable_x64", True)  # float64 is the default precision
    argv = list(sys.argv[1:] if argv is None else argv)
    traceback = "--traceback" in argv  # before or after the subcommand
    argv = [a for a in argv if a != "--traceback"]
    formatwarning = warnings.formatwarning
    if not traceback:
        warnings.formatwarning = _warning_line
    try:
        use_compilation_cache()
        args = _parser().parse_args(argv)
        handler = COMMANDS.get(args.command) or commands.handler(args.command)
        with warnings.catch_warnings():
            if not traceback:  # NumPy's empty-slice / NaN warnings are not the user's business
                warnings.filterwarnings("ignore", category=RuntimeWarning)
            return handler(args)
    except (ConfigError, OutputError) as e:
        if traceback:  # the traceback instead of the one line; the exit status stays that of bad input
            tb.print_exc()
        else:
            print(f"jaxusv: error: {_one_line(str(e))}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("jaxusv: interrupted; results already written are kept", file=sys.stderr)
        return 130
    finally:
        io.release()
        warnings.formatwarning = formatwarning


#: Where the command line keeps compiled kernels between runs; "off" disables the cache.
CACHE_ENV = "JAXUSV_COMPILATION_CACHE"


def cache_dir() -> Optional[Path]:
    """The persistent compilation cache of the command line: ``$JAXUSV_COMPILATION_CACHE`` if
    set ("off" = none), else ``$XDG_CACHE_HOME/jaxusv/jax`` (``~/.cache/jaxusv/jax``)."""
    value = os.environ.get(CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in ("", "off", "0", "no", "false") else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxusv" / "jax"


def use_compilation_cache() -> None:
    """Turn on JAX's persistent compilation cache so a second run of the same shapes skips
    XLA compilation (seconds per kernel); a cache directory set through JAX's own
    configuration is left as it is."""
    if jax.config.jax_compilation_cache_dir:
        return
    path = cache_dir()
    if path is None:
        return
    try:  # a read-only home or cache: run uncached rather than fail, and say so in one line
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".jaxusv-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        why = (e.strerror or str(e)).lower()
        print(f"jaxusv: warning: compilation cache {path} is not writable ({why}); running without it "
              f"(set {CACHE_ENV}=off to silence this)", file=sys.stderr)
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def _warning_line(message, category, filename, lineno, line=None) -> str:
    """A warning printed by the command line: one line, without the source line that raised it."""
    return f"jaxusv: warning: {_one_line(str(message))}\n"


def _one_line(message: str, limit: int = 400) -> str:
    """An error message as one line, a value echoed in it cut to a readable length."""
    message = " ".join(message.split())
    return message if len(message) <= limit else message[:limit] + f"... ({len(message)} characters)"


if __name__ == "__main__":
    raise SystemExit(main())
