"""Evaluation: random search with the tuner's rollout budget, and the held-out comparison
of named gain sets (paired differences with 95 % CIs)."""
from __future__ import annotations

import functools
import math
import time
from typing import Mapping, Optional

import jax
import numpy as np

from ..model.control import Gains
from ..sim.convergence import status
from ..sim.rollout import Params, Settings
from ..stats import mean_ci, wilson
from .heldout import HELD_OUT_SEED, montecarlo_metrics
from .objective import Problem, Weights, grid_metrics, per_trajectory, tuning_settings
from .samples import HELD_OUT_OFFSET, SEARCH_OFFSET, Samples, samples
from .space import flat, gains_dict, project, stack, unflat


#: The metrics the convergence status of an evaluation reads (:func:`jaxusv.sim.convergence.status`).
CONVERGENCE_KEYS = ("steps_accepted", "steps_rejected", "intervals_capped", "max_nu_re")


@functools.partial(jax.jit, static_argnames=("settings",))
def _grid(settings: Settings, Z, anchor, base: Params, smp: Samples, wt: Weights):
    m = grid_metrics(settings, Z, anchor, base, smp)
    t = per_trajectory(m, wt)
    return m, t.input, t.region, t.ok


def batch_metrics(pb: Problem, settings: Settings, zs, smp: Samples, chunk: int = 64) -> dict:
    """Per-trajectory results (G, B) of the coordinate pytrees ``zs`` (a list) on samples ``smp``,
    computed in chunks of gain sets (common random numbers)."""
    zs = list(zs)
    B = int(smp.keys.shape[0])
    per = max(1, chunk // B)
    parts = []
    for a in range(0, len(zs), per):
        part = zs[a:a + per]
        g = len(part)
        if g < per and len(zs) > per:  # pad to one compiled shape
            part = part + [part[-1]] * (per - g)
        m, inp, reg, ok = _grid(settings, stack(part), pb.space.anchor, pb.base, smp, pb.weights)
        cut = lambda x: np.asarray(x)[:g]
        parts.append({"input": cut(inp), "region": cut(reg), "ok": cut(ok), "rms_tau": cut(m.rms_tau),
                      "in_region_fraction": cut(m.in_region_fraction),
                      "in_region_fraction_after_entry": cut(m.in_region_fraction_after_entry),
                      "first_entry_time": cut(m.first_entry_time), "mean_potential": cut(m.mean_potential),
                      "left_after_entry": cut(m.left_after_entry), "diverged": cut(m.diverged),
                      **{k: cut(getattr(m, k)) for k in CONVERGENCE_KEYS}})
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out["cost"] = out["input"] + out["region"]
    return out


def random_search(pb: Problem, n_rollouts: int, progress: bool = False) -> dict:
    """Best of ``n_rollouts // B`` candidates (candidate 0 = the initial gains; the others log-uniform within
    a factor ``random_search_range`` of it, projected), each on the same B search samples (common random numbers)."""
    tc, sp = pb.tc, pb.space
    B = tc.seeds_per_iteration
    n_cand = max(1, n_rollouts // B)
    rng = np.random.default_rng([pb.seed, 0x5EA5C4])
    r = math.log(tc.random_search_range)
    draws = flat(sp.z0) + rng.uniform(-r, r, size=(n_cand, sp.n))
    zs = [sp.z0] + [project(sp, unflat(sp.z0, d)) for d in draws[1:]]
    smp = samples(pb.base, pb.seed, SEARCH_OFFSET + np.arange(B), tc.perturbation)
    t0 = time.perf_counter()
    res = batch_metrics(pb, pb.settings, zs, smp)
    J = np.where(res["ok"], res["cost"], np.nan)
    mean = np.array([np.nanmean(j) if np.any(np.isfinite(j)) else np.inf for j in J])
    best = int(np.argmin(mean))
    return {"z": zs[best], "gains": gains_dict(sp, pb.base.gains, zs[best]), "candidates": n_cand,
            "rollouts": n_cand * B, "best_index": best, "best_training_cost": float(mean[best]),
            "initial_training_cost": float(mean[0]), "wall_s": time.perf_counter() - t0}


def paired(a, b, base_mean: Optional[float] = None) -> dict:
    """Paired difference b - a: mean with its 95 % Student-t CI, and the same as % of mean(a)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    keep = np.isfinite(a) & np.isfinite(b)
    d = b[keep] - a[keep]
    m, lo, hi = mean_ci(d)
    ref = float(np.mean(a[keep])) if base_mean is None else base_mean
    pct = lambda x: 100.0 * x / ref if ref else math.nan
    return {"n": int(keep.sum()), "mean_a": float(np.mean(a[keep])) if keep.any() else math.nan,
            "mean_b": float(np.mean(b[keep])) if keep.any() else math.nan,
            "diff": m, "ci95": [lo, hi], "pct": pct(m), "pct_ci95": [pct(lo), pct(hi)]}


def held_out(pb: Problem, candidates: Mapping[str, Gains], montecarlo_dir=None) -> dict:
    """Evaluate named coordinate pytrees on ``eval_trajectories`` held-out samples at ``eval_horizon``,
    each against ``initial`` (paired): cost and its terms, RMS inputs, region keeping (in-region
    fraction after first entry, never entered = 0), leave probability (left after entry, among the
    trajectories that entered) and first-entry time (both entered).

    With ``montecarlo_dir`` the trajectories run through the Monte Carlo engine into that directory
    (:mod:`.heldout`: its own seed stream); otherwise in process on the ``HELD_OUT_OFFSET`` stream."""
    tc, cfg = pb.tc, pb.cfg
    n = tc.eval_trajectories
    horizon = tc.eval_horizon if tc.eval_horizon is not None else cfg.simulation.t_final
    names = list(candidates)
    t0 = time.perf_counter()
    settings = tuning_settings(cfg, horizon, law=None if pb.builtin else pb.law)
    if montecarlo_dir is not None:
        res = montecarlo_metrics(pb, [candidates[k] for k in names], n, horizon, montecarlo_dir)
        where = {"engine": "montecarlo", "seed": HELD_OUT_SEED + pb.seed, "seeds": [0, n],
                 "dir": str(montecarlo_dir)}
    else:
        smp = samples(pb.base, pb.seed, HELD_OUT_OFFSET + np.arange(n), tc.perturbation)
        res = batch_metrics(pb, settings, [candidates[k] for k in names], smp)
        where = {"engine": "in-process", "indices": [HELD_OUT_OFFSET, HELD_OUT_OFFSET + n]}
    conv = {k: res.pop(k) for k in CONVERGENCE_KEYS if k in res}
    out = {"n": n, "horizon": horizon, **where, "wall_s": 0.0, "per_trajectory": {}, "summary": {}, "paired": {},
           "convergence": status(settings, conv) if len(conv) == len(CONVERGENCE_KEYS) else None}
    for g, name in enumerate(names):
        r = {k: v[g] for k, v in res.items()}
        entered = np.isfinite(r["first_entry_time"])
        irf = r["in_region_fraction_after_entry"]
        left = np.where(entered, r["left_after_entry"].astype(np.float64), np.nan)
        out["per_trajectory"][name] = {**{k: r[k] for k in ("cost", "input", "region", "rms_tau",
                                                             "in_region_fraction", "in_region_fraction_after_entry",
                                                             "first_entry_time", "diverged")}, "left": left}
        k_left = int(np.nansum(left))
        out["summary"][name] = {"cost": float(np.mean(r["cost"][r["ok"]])) if r["ok"].any() else math.nan,
                                "input": float(np.mean(r["input"][r["ok"]])) if r["ok"].any() else math.nan,
                                "region": float(np.mean(r["region"][r["ok"]])) if r["ok"].any() else math.nan,
                                "rms_tau": np.mean(r["rms_tau"][r["ok"]], 0).tolist() if r["ok"].any() else None,
                                "entered": int(entered.sum()), "n_diverged": int(r["diverged"].sum()),
                                "in_region_fraction": float(np.mean(r["in_region_fraction"])),
                                "in_region_fraction_after_entry": float(np.nanmean(irf)) if entered.any() else math.nan,
                                "keep": float(np.mean(np.where(entered, np.nan_to_num(irf), 0.0))),
                                "leave_probability": k_left / max(int(entered.sum()), 1) if entered.any() else math.nan,
                                "leave_probability_ci95": list(wilson(k_left, int(entered.sum()))[1:]) if entered.any()
                                else [math.nan, math.nan],
                                "first_entry_time": float(np.nanmean(r["first_entry_time"])) if entered.any()
                                else math.nan}
    ref = out["per_trajectory"]["initial"]
    for name in names:
        if name == "initial":
            continue
        cur = out["per_trajectory"][name]
        mask = lambda r, x: np.where(r["diverged"], np.nan, x)
        out["paired"][name] = {
            "cost": paired(mask(ref, ref["cost"]), mask(cur, cur["cost"])),
            "input": paired(mask(ref, ref["input"]), mask(cur, cur["input"])),
            "region": paired(mask(ref, ref["region"]), mask(cur, cur["region"])),
            "rms_tau": [paired(ref["rms_tau"][:, i], cur["rms_tau"][:, i]) for i in range(3)],
            "in_region_fraction": paired(ref["in_region_fraction"], cur["in_region_fraction"]),
            # never entered -> 0 (conservative); and among trajectories entering with both gain sets
            "in_region_fraction_after_entry": paired(np.nan_to_num(ref["in_region_fraction_after_entry"]),
                                                     np.nan_to_num(cur["in_region_fraction_after_entry"])),
            "in_region_fraction_after_entry_both_entered": paired(ref["in_region_fraction_after_entry"],
                                                                  cur["in_region_fraction_after_entry"]),
            "left_after_entry": paired(ref["left"], cur["left"]),           # both entered
            "first_entry_time": paired(ref["first_entry_time"], cur["first_entry_time"]),
        }
        if len(names) > 2 and name == "tuned" and "random_search" in names:
            rs = out["per_trajectory"]["random_search"]
            out["paired"]["tuned_vs_random_search"] = {
                "cost": paired(mask(rs, rs["cost"]), mask(cur, cur["cost"])),
                "input": paired(mask(rs, rs["input"]), mask(cur, cur["input"]))}
    out["wall_s"] = time.perf_counter() - t0
    return out
