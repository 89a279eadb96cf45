"""Batched Monte Carlo: wave seeds x parameter perturbations x gain sets, both laws,
chunked, sharded over devices and processes, resumable (``jaxusv montecarlo``).

Layout of a run (per law; ``controller.law`` is static, so each law is its own
compiled kernel):

    trajectory (g, l, p, s)  g gain set, l spread level, p perturbation, s seed
    global index             ravel_multi_index((g, l, p, s), (G, L, P, S))  (C order)
    wave key                 fold_in(key(seed), s)           -- common random numbers:
                             the same sea for a seed index across gain sets, levels,
                             perturbations and laws (paired comparisons); s = 0 is the
                             sea of ``jaxusv simulate`` with the same simulation.seed
    perturbation key         fold_in(fold_in(key(seed), 2**31 - 1), p)
                             (then fold_in(., s) with ``per_seed = true``)
    vessel                   c_j (1 + spread_l,j u_j),  u ~ U[-1, 1] or N(0, 1) from that key;
                             the same u at every level (levels only scale it)
    initial eta              eta0 + initial_spread * u_eta (same key, independent draw)

Every trajectory's inputs are a function of its global index only, and every
trajectory runs in a block of exactly ``lane`` vmapped trajectories through one
compiled executable, so results are bitwise identical whatever the chunk size,
the number of devices or processes (see docs/development/architecture.md, "lane width").
"""
from __future__ import annotations

from .engine import Engine, Tables, compiled, compute, kernel, tables, trajectory_inputs
from .keys import ADAPTIVE_LANE, FIXED_STEP_LANE, GAIN_KEYS, PERTURBATION_STREAM, MonteCarloKeys, level_label
from .plan import (MAX_TRAJECTORIES, NORMAL_CHECK_SIGMAS, GainSet, Job, LawPlan, Plan, fingerprint, gain_sets,
                   make_plan)
from .result import AXES, FLAGS, MonteCarloResult, load, summarise
from .runner import run
from .section import SECTIONS, MonteCarlo
from .store import CHUNKS, MANIFEST, config_from_manifest, merge, missing, prepare, read_manifest

__all__ = ["run", "load", "make_plan", "MonteCarlo", "MonteCarloKeys", "SECTIONS", "MonteCarloResult", "Plan", "LawPlan",
           "GainSet", "Job",
           "Engine", "Tables", "tables", "trajectory_inputs", "kernel", "compiled", "compute", "gain_sets",
           "fingerprint", "prepare", "missing", "merge", "summarise", "read_manifest", "config_from_manifest",
           "level_label", "AXES", "FLAGS", "GAIN_KEYS", "PERTURBATION_STREAM", "ADAPTIVE_LANE", "FIXED_STEP_LANE",
           "MAX_TRAJECTORIES",
           "NORMAL_CHECK_SIGMAS", "MANIFEST", "CHUNKS"]
