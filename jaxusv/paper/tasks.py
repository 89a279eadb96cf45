"""The computations of a reproduction, as independent tasks run on worker threads:
the calm and waves figure runs (with the single-run alternatives), the step-size
studies, and the Monte Carlo of Table 2 with the waves rows of the sensitivity table.
Every run carries its convergence status (:func:`jaxusv.sim.convergence.status`)."""
from __future__ import annotations

import concurrent.futures as cf
import copy
import time
from pathlib import Path
from typing import Callable

from .. import montecarlo
from ..config import Config
from ..sim.convergence import status, study
from ..sim.scenario import settings
from ..sim.simulate import Result, simulate
from .scenarios import FIGURE_MODES, LAWS, SENSITIVITY_MODES, Size, alternatives, scenario
from .segments import first_metrics, segments
from .series import series

#: The engine recorded in table2.json for the Monte Carlo.
ENGINE = "jaxusv.montecarlo.run"


def run_status(res: Result) -> dict:
    """The convergence status of a single run's input metrics."""
    return status(settings(res.config, record=False), res.metrics)


def calm_task(law: str, size: Size, seed: int) -> dict:
    """The calm figure run, then every calm alternative (same compiled program but the printed-heading one's)."""
    base = scenario("calm", law, size=size, seed=seed)
    res = simulate(base)
    out = {"result": res, "status": run_status(res), "mode": FIGURE_MODES["calm"], "alternatives": {}}
    for alt in alternatives(base):
        if alt.key == "baseline" or "calm" not in alt.scenarios or law not in alt.laws:
            continue
        r = simulate(base, changes=alt.changes)
        s = series(r)
        out["alternatives"][alt.key] = {"metrics": first_metrics(r), "segments": segments(s, "calm")}
    return out


def waves_task(law: str, size: Size, seed: int) -> dict:
    """The waves figure run, and for NTTC the alternative with twice the K_s bound."""
    base = scenario("waves", law, size=size, seed=seed)
    res = simulate(base)
    out = {"result": res, "status": run_status(res), "mode": FIGURE_MODES["waves"]}
    if law == "nttc":  # twice the K_s bound: the switching term's box inside the circle
        alt = next(a for a in alternatives(base) if a.key == "ks_2x")
        out["ks2x"] = simulate(base, changes=alt.changes)
        out["ks2x_status"] = run_status(out["ks2x"])
    return out


def study_task(law: str, mode: str, size: Size, seed: int) -> dict:
    """The step-size study of the waves scenario (:func:`jaxusv.sim.convergence.study`): fixed
    steps dt / 2^j, and in continuous mode (where ``size.study_adaptive``) the adaptive run as
    the reference."""
    cfg = scenario("waves", law, mode, size=size, seed=seed)
    return study(cfg, levels=size.levels, adaptive=size.study_adaptive and cfg.controller.sampling == "continuous")


def _montecarlo(base: Config, laws, n_seeds: int, seed: int, lane: int, out_dir: Path) -> tuple:
    """({law: {metric: (n_seeds, ...)}}, timing, {law: convergence status}) over wave seeds 0..n_seeds-1, by
    :func:`jaxusv.montecarlo.run` (its compiled kernel is shared by every config that differs
    in numbers only)."""
    raw = {**copy.deepcopy(dict(base.raw)),
           "montecarlo": {"seeds": n_seeds, "seed": seed, "laws": list(laws), "lane": lane,
                          "chunk_size": max(lane, 1024)}}
    res = montecarlo.run(Config.from_dict(raw), out_dir, force=True, quiet=True)
    metrics = {law: {k: v.reshape(-1, *v.shape[4:]) for k, v in res.metrics[law].items()} for law in laws}
    return metrics, res.summary.get("timing", {}), res.summary["convergence"]


def mc_task(mode: str, size: Size, seed: int, runs: Path) -> dict:
    """Table 2's Monte Carlo for one integration mode (both laws; ``size.converged_seeds`` seeds
    in the converged mode, ``size.mc_seeds`` otherwise), then, in :data:`SENSITIVITY_MODES`, every
    waves alternative of the sensitivity table over the first ``size.sensitivity_seeds`` seas."""
    base = scenario("waves", "nttc", mode, size=size, seed=seed)
    n, lane = (size.converged_seeds, size.converged_lane) if mode == "converged" else (size.mc_seeds, size.lane)
    metrics, timing, conv = _montecarlo(base, LAWS, n, seed, lane, runs / f"mc_{mode}")
    sens = {law: {} for law in LAWS}
    for alt in alternatives(base) if mode in SENSITIVITY_MODES else ():
        if "waves" not in alt.scenarios:
            continue
        if alt.key == "baseline" and size.sensitivity_seeds <= n:
            m = {law: {k: v[:size.sensitivity_seeds] for k, v in metrics[law].items()} for law in LAWS}
        else:
            cfg = base.updated(alt.changes) if alt.changes else base
            m, _, _ = _montecarlo(cfg, alt.laws, size.sensitivity_seeds, seed, size.lane,
                                  runs / "sensitivity" / f"{mode}_{alt.key}")
        for law in alt.laws:
            sens[law][alt.key] = m[law]
    return {"engine": ENGINE, "dir": str(runs / f"mc_{mode}"), "metrics": metrics, "timing": timing,
            "convergence": conv, "sensitivity": sens}


def run_tasks(tasks: dict, jobs: int, log: Callable) -> dict:
    """Run {name: thunk} on ``jobs`` threads (XLA compiles and runs release the GIL)."""
    results, t0 = {}, time.perf_counter()
    with cf.ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = {pool.submit(_timed, f): name for name, f in tasks.items()}
        for fut in cf.as_completed(futures):
            name = futures[fut]
            results[name], wall = fut.result()
            log(f"  {name} done in {wall:.1f} s ({time.perf_counter() - t0:.0f} s elapsed)")
    return results


def _timed(f):
    t = time.perf_counter()
    out = f()
    return out, time.perf_counter() - t
