"""``jaxusv reproduce --out DIR [--quick]``: the paper's Section 4 rerun and compared.

Writes into DIR:

- ``figures/figNN_*.png``: analogues of the paper's Figures 4-18 (one figure per file)
  plus a few extra figures (``figures/extra_*.png``, ``figures/mc_*/``);
- ``table2.md`` / ``table2.json``: Table 2 (RMS inputs, waves) of the paper next to
  this project's single-seed values and the Monte Carlo mean +- 95 % CI over wave
  seeds, RC and NTTC, in three integration modes named explicitly (:data:`MODES`): the
  continuous law converged (error-controlled), the same law with fixed 5 ms RK4
  steps (not converged), and the law sampled at 200 Hz; every entry with its
  convergence status, and the step-size studies (:func:`jaxusv.sim.convergence.study`);
- ``claims.md`` / ``claims.json``: every claim of the paper (docs/MODEL.md §8) with the
  measured evidence and a verdict;
- ``sensitivity.md`` / ``sensitivity.json``: how the Table 2 values (waves) and the
  calm-scenario metrics move under each alternative resolution of the paper's gaps;
- ``runs/``: the single runs (``summary.json`` + ``trajectories.npz``) and the Monte
  Carlo run directories; ``README.md``: an index; ``reproduce.json``: sizes, timings,
  provenance.

The scenarios are docs/MODEL.md §3 (calm: line then sinusoid, 2000 s) and §6 (waves:
line, 200 s), identical to ``sweeps/paper_calm.toml`` and ``sweeps/paper_waves.toml``
except for a finer recording interval.  ``--quick`` shortens horizons and uses few
seeds and two step sizes, for CI; its numbers are not the paper comparison.

Modules, by role: :mod:`~jaxusv.paper.scenarios` (scenarios, sizes, alternatives),
:mod:`~jaxusv.paper.tasks` (the computations), :mod:`~jaxusv.paper.segments` (region
statistics of recorded samples), :mod:`~jaxusv.paper.table2`,
:mod:`~jaxusv.paper.sensitivity`, :mod:`~jaxusv.paper.claims` and
:mod:`~jaxusv.paper.mechanisms` (the reports), :mod:`~jaxusv.paper.series` and
:mod:`~jaxusv.paper.figures` (one function per paper figure),
:mod:`~jaxusv.paper.catalogue` (the figure set), :mod:`~jaxusv.paper.report`
(run and write everything); the subcommand is :mod:`jaxusv.cli.reproduce`.
"""
from . import figures
from .catalogue import FIGURES, GALLERY, make_figures
from .claims import build_claims
from .fmt import mean_ci
from .mechanisms import switching_equilibrium
from .report import rewrite, run, write_reports
from .scenarios import (DOF, FIGURE_MODES, FULL, LAWS, MODE_LABEL, MODES, PAPER_TABLE2, QUICK, SCENARIOS, SEGMENTS,
                        SENSITIVITY_MODES, STUDY_MODES, Alternative, Size, alternatives, scenario)
from .segments import BAND, segment_stats
from .tasks import run_status

__all__ = ["figures", "FIGURES", "GALLERY", "make_figures", "build_claims", "mean_ci", "switching_equilibrium",
           "rewrite", "run", "write_reports", "DOF", "FIGURE_MODES", "FULL", "LAWS", "MODE_LABEL", "MODES",
           "PAPER_TABLE2", "QUICK", "SCENARIOS", "SEGMENTS", "SENSITIVITY_MODES", "STUDY_MODES", "Alternative", "Size",
           "alternatives", "scenario", "BAND", "segment_stats", "run_status"]
