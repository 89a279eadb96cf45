"""Held-out evaluation at scale: the candidate gain sets as one ``[montecarlo]`` run, through the
Monte Carlo engine's fixed-lane kernel (``jaxusv.montecarlo.run``), then paired comparisons.

Its samples are disjoint from every training, random-search and held-out stream of the in-process
path: the Monte Carlo seed is ``HELD_OUT_SEED + seed`` (its own root key), seed index s draws its
waves from fold_in(key, s) and, with ``per_seed``, its own perturbed vessel (``tuning.perturbation``
on the hydrodynamic coefficients, uniform, as in training).  Seed index s is common to all gain sets:
the comparisons are paired.
"""
from __future__ import annotations

import copy
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np

from .. import montecarlo
from ..config import load_config
from .objective import Problem, per_trajectory
from .space import gains_dict

#: Offset of the Monte Carlo root seed of the held-out evaluation (not a seed any training stream uses).
HELD_OUT_SEED = 2**40
#: Trajectories per vmapped block of the evaluation kernel.
LANE = 64


def montecarlo_config(pb: Problem, zs, n: int, horizon: float) -> dict:
    """The raw config of the held-out Monte Carlo: the run's scenario without [tuning], one gain set per z."""
    raw = copy.deepcopy(pb.cfg.to_dict())
    raw.pop("tuning", None)
    raw["simulation"]["t_final"] = horizon
    raw["montecarlo"] = {"seeds": n, "seed": HELD_OUT_SEED + pb.seed, "perturbations": 1, "per_seed": True,
                         "spread": [pb.tc.perturbation], "laws": [pb.cfg.controller.law], "lane": LANE,
                         "gains": [gains_dict(pb.space, pb.base.gains, z) for z in zs]}
    return raw


def montecarlo_metrics(pb: Problem, zs, n: int, horizon: float, out) -> dict:
    """Per-trajectory results (G, n) of the coordinate pytrees ``zs`` (the keys of
    :func:`jaxusv.tuning.evaluation.batch_metrics`), computed by ``jaxusv.montecarlo.run`` into ``out``."""
    res = montecarlo.run(load_config(montecarlo_config(pb, zs, n, horizon)), out, force=True, quiet=True)
    m = {k: np.asarray(v)[:, 0, 0] for k, v in res.metrics[pb.cfg.controller.law].items()}  # (G, L, P, S)
    t = per_trajectory(SimpleNamespace(**{k: jnp.asarray(v) for k, v in m.items()}), pb.weights)
    keys = ("rms_tau", "in_region_fraction", "in_region_fraction_after_entry", "first_entry_time", "mean_potential",
            "left_after_entry", "diverged", "steps_accepted", "steps_rejected", "intervals_capped", "max_nu_re")
    out = {"input": np.asarray(t.input), "region": np.asarray(t.region), "ok": np.asarray(t.ok),
           **{k: m[k] for k in keys}}
    out["cost"] = out["input"] + out["region"]
    return out

