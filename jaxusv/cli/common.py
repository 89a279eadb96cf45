"""The arguments several subcommands share, and reading their config."""
from __future__ import annotations

import argparse

from ..config import parse_assignments
from ..sections import load_config


def add_config_arguments(p: argparse.ArgumentParser, out: bool = True) -> None:
    """CONFIG, ``--set``, ``--quiet`` and, with ``out``, ``--out`` / ``--force`` (simulate, convergence)."""
    p.add_argument("config", help="TOML run definition, or the name of a shipped example (jaxusv sweeps)")
    p.add_argument("--set", dest="changes", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config key, e.g. --set controller.law=rc (repeatable)")
    if out:
        p.add_argument("--out", required=True, help="output directory")
        p.add_argument("--force", action="store_true", help="overwrite a non-empty --out directory")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def add_run_arguments(p: argparse.ArgumentParser, section: str, set_example: str, resume_help: str,
                      quiet_help: str) -> None:
    """CONFIG (optional with ``--resume``), ``--set``, ``--out``, ``--resume``, ``--force`` and ``--quiet``
    of a command that writes a resumable run directory (montecarlo, tune)."""
    p.add_argument("config", nargs="?", help=f"TOML run definition with a [{section}] section "
                   "(optional with --resume: the run directory holds its config)")
    p.add_argument("--set", dest="changes", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help=f"override a config key, e.g. --set {set_example} (repeatable)")
    p.add_argument("--out", help="output directory of a new run")
    p.add_argument("--resume", metavar="DIR", help=resume_help)
    p.add_argument("--force", action="store_true", help="overwrite a non-empty --out directory")
    p.add_argument("--quiet", action="store_true", help=quiet_help)


def load(args):
    """The config of the parsed arguments: CONFIG with the ``--set`` changes, every section checked."""
    return load_config(args.config, parse_assignments(args.changes))
