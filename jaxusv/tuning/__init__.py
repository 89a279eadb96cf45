"""Gain tuning by gradients of the closed-loop cost (``jaxusv tune``, ``[tuning]``; docs/TUNING.md).

Modules, by role:

- :mod:`.keys`: the ``[tuning]`` keys, ``TUNABLE``; :mod:`.section`: the section checked against its config, ``SECTIONS``;
- :mod:`.space`: the free gains as a ``Gains`` pytree of log-coordinates, their box (the K_s bound, the RK4 and sampled-loop stability bounds);
- :mod:`.barrier`: the reference-speed barrier on eps, derived from the model;
- :mod:`.samples`: wave keys and perturbed vessels (Monte Carlo conventions, disjoint streams);
- :mod:`.objective`: the cost and the ``Problem``;
- :mod:`.estimators`: reverse / forward / fd / es gradients, ``auto`` with the explosion test;
- :mod:`.loop`: the projected optax loop, region keeping; :mod:`.checkpoint`: checkpoint and resume;
- :mod:`.evaluation`: random search and the held-out comparison; :mod:`.heldout`: held-out through the Monte Carlo engine;
- :mod:`.rollouts`: the settings of a tuning rollout, the pathwise mode; :mod:`.work`: the size of a run, estimated and bounded before anything compiles;
- :mod:`.pipeline`: :func:`run`, the whole pipeline as a library call (files only with ``out``);
- :mod:`.outputs`: tuned gains as TOML; :mod:`.plots` (``jaxusv tune``, :mod:`jaxusv.cli.tune`, is a thin wrapper of :func:`run`).
"""
from __future__ import annotations

from . import estimators, heldout, work
from .barrier import Barrier, eps_barrier
from .checkpoint import load_checkpoint, save_checkpoint
from .estimators import check, evaluate_gradient
from .evaluation import batch_metrics, held_out, paired, random_search
from .loop import EXIT_NONFINITE, TuneResult, TuningStopped, optimise, optimizer
from .keys import TuningKeys
from .objective import Problem, Terms, Weights, per_trajectory, problem, training_samples
from .rollouts import FORWARD_MAX, pathwise_mode, sqrt_block, tuning_settings
from .pipeline import TuningResult, run
from .outputs import gains_fragment, toml_text, tuned_config, write_text
from .samples import HELD_OUT_OFFSET, SEARCH_OFFSET, Samples, perturbed_vessels, samples
from .section import FALLBACKS, MODES, OPTIMIZERS, SCHEDULES, SECTIONS, TUNABLE, Tuning, section
from .space import (AXES, GAIN_SPAN, KS_MAX_FACTOR, Linear, Space, as_lists, beta_bound, coordinates, coordinates_like,
                    flat, free_names, law_space,
                    gains_dict, initial_gains, labels, project, space, stack, to_host, unflat, with_gains)

__all__ = ["run", "TuningResult", "Tuning", "TuningKeys", "SECTIONS", "TUNABLE", "Space", "Problem", "TuneResult", "TuningStopped", "space", "problem",
           "evaluate_gradient", "optimise", "random_search", "held_out", "gains_fragment", "tuned_config",
           "coordinates", "flat", "unflat", "labels", "eps_barrier"]
