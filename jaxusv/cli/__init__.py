"""Command line: ``jaxusv simulate | convergence | ...`` (also ``python -m jaxusv``).

:data:`jaxusv.cli.commands.TABLE` lists the subcommands, each implemented by one module of
this package (``add_arguments(parser)`` and its handler).  :func:`main` sets up JAX (64-bit
mode, the XLA CPU options, the compilation cache), parses, and runs the handler.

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

from .. import __version__, io, xla_flags
from ..config import ConfigError
from ..io import OutputError
from .commands import TABLE

EXIT_INPUT = 2


def parser() -> argparse.ArgumentParser:
    """The ``jaxusv`` argument parser: the global options and one subparser per row of :data:`TABLE`."""
    ap = argparse.ArgumentParser(
        prog="jaxusv", description="Simulate, Monte Carlo, tune and reproduce RC / NTTC region tracking of the "
                                   "CyberShip II model ship.")
    ap.add_argument("--version", action="version", version=f"jaxusv {__version__}")
    ap.add_argument("--traceback", action="store_true",
                    help="show Python tracebacks on errors (also accepted after the subcommand)")
    sub = ap.add_subparsers(dest="command", required=True)
    for command in TABLE:
        command.add_arguments(sub.add_parser(command.name, help=command.help))
    return ap


def handler(name: str):
    """The handler of subcommand ``name`` of :data:`TABLE`."""
    return next(c.handler for c in TABLE if c.name == name)


def main(argv=None) -> int:
    """``jaxusv [--traceback] SUBCOMMAND ...`` (``argv``: default ``sys.argv[1:]``): the exit status."""
    return run(parser, lambda args: handler(args.command), argv)


def run(build_parser, handler_of, argv=None) -> int:
    """Set up JAX for the command line, parse ``argv`` with ``build_parser()`` and run
    ``handler_of(args)(args)``; bad input (:class:`ConfigError`, :class:`OutputError`) ends in
    one line on stderr and :data:`EXIT_INPUT`.  ``python -m benchmarks`` runs through here too."""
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
        args = build_parser().parse_args(argv)
        command = handler_of(args)
        with warnings.catch_warnings():
            if not traceback:  # NumPy's empty-slice / NaN warnings are not the user's business
                warnings.filterwarnings("ignore", category=RuntimeWarning)
            return command(args)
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
    """An error message as one line, a value echoed in it cut to a readable length.  The cut is
    in the middle: the head names the culprit and the tail holds the remedy (e.g. "remove it: rm ...")."""
    message = " ".join(message.split())
    if len(message) <= limit:
        return message
    tail = limit * 2 // 5
    return f"{message[:limit - tail]} ... ({len(message)} characters) ... {message[-tail:]}"


__all__ = ["main", "run", "parser", "handler", "TABLE", "EXIT_INPUT", "CACHE_ENV", "cache_dir", "use_compilation_cache"]
