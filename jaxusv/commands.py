"""The table of the subcommands beyond simulate/convergence (Monte Carlo, tuning, plots, ...).

:data:`TABLE` lists every subcommand in ``jaxusv --help`` order as
``(name, help, module, add_arguments, handler)``: the module that implements it and the
names of its two functions, ``add_arguments(parser, common)`` and ``handler(args) -> int``.
The modules do not register themselves; :func:`register` imports each one while it builds
the parser.
"""
from __future__ import annotations

import importlib

TABLE = (
    ("montecarlo", "batched Monte Carlo over wave seeds, perturbations and gain sets",
     "jaxusv.montecarlo.cli", "_montecarlo_args", "cmd_montecarlo"),
    ("tune", "tune a law's params (RC, NTTC: beta, eps, K_s) by gradients of the closed-loop cost ([tuning] section)",
     "jaxusv.tuning.cli", "_args", "cmd_tune"),
    ("sweeps", "list the example run definitions shipped with jaxusv (usable by bare name)",
     "jaxusv.examples", "_arguments", "cmd_sweeps"),
    ("reproduce", "rerun the paper's Section 4: Figures 4-18, Table 2 with Monte Carlo, claims, "
     "sensitivity to the paper's gaps", "jaxusv.paper.cli", "_arguments", "cmd_reproduce"),
    ("bench", "benchmark the batched JAX rollout against Numba / NumPy peers (Table 2 scenario; "
     "harness in the repository's benchmarks/)", "jaxusv.bench", "add_arguments", "cmd_bench"),
    ("plot", "figures of a run directory: simulate, montecarlo or tune (PNG, PDF or SVG)",
     "jaxusv.plot_cli", "_args", "cmd_plot"),
)


def register(sub, common) -> None:
    """Add every subcommand of :data:`TABLE` to the argparse ``sub`` parsers."""
    for name, help_, module, add_arguments, _ in TABLE:
        p = sub.add_parser(name, help=help_)
        getattr(importlib.import_module(module), add_arguments)(p, common)


def handler(name: str):
    """The handler function of subcommand ``name`` of :data:`TABLE`."""
    for entry, _, module, _, function in TABLE:
        if entry == name:
            return getattr(importlib.import_module(module), function)
    raise KeyError(name)
