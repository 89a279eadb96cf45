"""The table of the subcommands of ``jaxusv``, in ``jaxusv --help`` order.

Each row names the subcommand, its one-line help, and the two functions of the module of
this package that implements it: ``add_arguments(parser)`` and the handler
``(args) -> exit status``.  Nothing registers itself: a new subcommand is a module here and
a row of :data:`TABLE`.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

from . import convergence, montecarlo, plot, reproduce, simulate, sweeps, tune


class Command(NamedTuple):
    name: str
    help: str
    add_arguments: Callable
    handler: Callable


TABLE = (
    Command("simulate", "run one config; writes summary.json and trajectories.npz",
            simulate.add_arguments, simulate.cmd_simulate),
    Command("convergence", "rerun a config at dt, dt/2, dt/4, dt/8 and show how results move",
            convergence.add_arguments, convergence.cmd_convergence),
    Command("montecarlo", "batched Monte Carlo over wave seeds, perturbations and gain sets",
            montecarlo.add_arguments, montecarlo.cmd_montecarlo),
    Command("tune", "tune a law's params (RC, NTTC: beta, eps, K_s) by gradients of the closed-loop cost "
            "([tuning] section)", tune.add_arguments, tune.cmd_tune),
    Command("sweeps", "list the example run definitions shipped with jaxusv (usable by bare name)",
            sweeps.add_arguments, sweeps.cmd_sweeps),
    Command("reproduce", "rerun the paper's Section 4: Figures 4-18, Table 2 with Monte Carlo, claims, "
            "sensitivity to the paper's gaps", reproduce.add_arguments, reproduce.cmd_reproduce),
    Command("plot", "figures of a run directory: simulate, montecarlo or tune (PNG, PDF or SVG)",
            plot.add_arguments, plot.cmd_plot),
)
