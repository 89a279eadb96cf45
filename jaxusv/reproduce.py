"""``jaxusv reproduce --out DIR [--quick]``: the paper's Section 4 rerun and compared.

Writes into DIR:

- ``figures/figNN_*.png``: analogues of the paper's Figures 4-18 (one figure per file)
  plus a few extra figures (``figures/extra_*.png``, ``figures/mc_*/``);
- ``table2.md`` / ``table2.json``: Table 2 (RMS inputs, waves) of the paper next to
  this project's single-seed values and the Monte Carlo mean +- 95 % CI over wave
  seeds, RC and NTTC, continuous controller and sampled at 200 Hz (R13), each with
  its step-size study (:func:`jaxusv.convergence.study`);
- ``claims.md`` / ``claims.json``: every claim of the paper (SPEC §8) with the measured
  evidence and a verdict;
- ``sensitivity.md`` / ``sensitivity.json``: how the Table 2 values (waves) and the
  calm-scenario metrics move under each alternative resolution of the paper's gaps;
- ``runs/``: the single runs (``summary.json`` + ``trajectories.npz``) and the Monte
  Carlo run directories; ``README.md``: an index; ``reproduce.json``: sizes, timings,
  provenance.

The scenarios are SPEC §3 (calm: line then sinusoid, 2000 s) and §6 (waves: line,
200 s), identical to ``sweeps/paper_calm.toml`` and ``sweeps/paper_waves.toml``
except for a finer recording interval.  ``--quick`` shortens horizons and uses few
seeds and two step sizes, for CI; its numbers are not the paper comparison.
"""
from __future__ import annotations

import concurrent.futures as cf
import copy
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import jax
import numpy as np

from . import commands, io, plots, stats
from .batch import keys_for, run_batch, stack
from .config import Config, ConfigError, load_config
from .convergence import study
from .scenario import params as scenario_params
from .scenario import settings as scenario_settings
from .simulate import Result, simulate

LAWS = ("rc", "nttc")
#: Table 2 of the paper: RMS of [tau_u N, tau_v N, tau_r N m] (waves, 200 s, straight line).
PAPER_TABLE2 = {"rc": (6.41, 3.71, 1.26), "nttc": (4.65, 3.45, 1.14)}
#: Controller modes of Table 2 (R13): the paper's continuous law and a 200 Hz sampled one.
MODES = {"continuous": {"controller.sampling": "continuous"},
         "sampled": {"controller.sampling": "sampled", "controller.period": 0.005}}
MODE_LABEL = {"continuous": "continuous (law at every RK4 stage)", "sampled": "sampled 200 Hz (ZOH)"}
DOF = ("τu [N]", "τv [N]", "τr [N m]")

#: SPEC §3 / §6 scenarios (the sweeps/paper_*.toml files with a finer record interval).
SCENARIOS = {
    "calm": {"simulation": {"t_final": 2000.0, "dt": 0.005, "record_every": 20, "precision": "float64", "seed": 0},
             "trajectory": {"kind": "paper", "phase_time": 80.0, "t_switch": 200.0, "curve_yaw": "tangent"},
             "controller": {"law": "nttc"}},
    "waves": {"simulation": {"t_final": 200.0, "dt": 0.005, "record_every": 4, "precision": "float64", "seed": 0},
              "trajectory": {"kind": "line"},
              "controller": {"law": "nttc"},
              "waves": {"enabled": True, "sigma": 0.5, "lambda": 0.1, "omega0": 0.8, "intensity": 1.0}},
}
#: Settled windows for the segment statistics (s): calm line part, calm curved part, waves.
SEGMENTS = {"calm_line": (50.0, 200.0), "calm_curve": (300.0, math.inf), "waves": (50.0, math.inf)}


@dataclass(frozen=True)
class Size:
    """How much to compute: horizons (s), seeds, step-size levels, Monte Carlo lane width."""

    name: str
    calm_t_final: float
    waves_t_final: float
    mc_seeds: int
    sensitivity_seeds: int
    levels: int
    lane: int


FULL = Size("full", 2000.0, 200.0, 1024, 64, 4, 64)
QUICK = Size("quick", 400.0, 100.0, 8, 4, 2, 8)


def scenario(name: str, law: str = "nttc", mode: str = "continuous", size: Size = FULL, seed: int = 0,
             changes: Optional[dict] = None) -> Config:
    """The validated config of scenario ``name`` ("calm" or "waves") for one law and mode."""
    raw = copy.deepcopy(SCENARIOS[name])
    raw["simulation"]["t_final"] = size.calm_t_final if name == "calm" else size.waves_t_final
    raw["simulation"]["seed"] = seed
    cfg = load_config(raw, {"controller.law": law, **MODES[mode]})
    return cfg.updated(changes) if changes else cfg


# -----------------------------------------------------------------------------
# Alternative resolutions of the paper's gaps (SPEC R-choices)
# -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Alternative:
    key: str
    rchoice: str
    label: str
    changes: dict
    scenarios: tuple = ("calm", "waves")
    laws: tuple = LAWS
    note: str = ""


def alternatives(base: Optional[Config] = None) -> list:
    """The alternatives measured in sensitivity.md (the first is the baseline)."""
    base = base or load_config(None)
    kb = base.controller.ks_bound(base.region)
    Ryaw = base.region.yaw_bound
    w = base.waves
    nttc_only = "RC has no switching term: identical to the baseline"
    return [
        Alternative("baseline", "—", "SPEC defaults (paper preset)", {}),
        Alternative("R3_phase200", "R3", "trajectory.phase_time = 200 (y0 continuous at t = 200 s)",
                    {"trajectory.phase_time": 200.0}, ("calm",), note="curved part only"),
        Alternative("R4_printed", "R4", "trajectory.curve_yaw = \"printed\" (ψ0 = w K_r cos(w(t-80)))",
                    {"trajectory.curve_yaw": "printed"}, ("calm",), note="curved part only"),
        Alternative("R7_ks2x", "R7", "controller.ks = 2 × bound = " + _vec(2 * k for k in kb),
                    {"controller.ks": [2 * k for k in kb]}, laws=("nttc",), note=nttc_only),
        Alternative("R7_ks_spec", "R7", "controller.ks = [0.3, 0.3, 8.0] (SPEC §9 example)",
                    {"controller.ks": [0.3, 0.3, 8.0]}, laws=("nttc",), note=nttc_only),
        Alternative("R8_sigma3_005R", "R8", f"σ3 = 0.05 R_yaw = {0.05 * Ryaw:.5f} rad (position's σ/R)",
                    {"controller.sigma": [0.1, 0.1, 0.05 * Ryaw]}, laws=("nttc",), note=nttc_only),
        Alternative("R8_sigma3_05R", "R8", f"σ3 = 0.5 R_yaw = {0.5 * Ryaw:.5f} rad",
                    {"controller.sigma": [0.1, 0.1, 0.5 * Ryaw]}, laws=("nttc",), note=nttc_only),
        Alternative("R9_theta_true", "R9", "initial.theta_hat = \"true\" (the vessel's values)",
                    {"initial.theta_hat": "true"}),
        Alternative("R11_q_dt", "R11", f"waves.intensity = dt = {base.simulation.dt:g} (MSS-style N(0,1) per step)",
                    {"waves.intensity": base.simulation.dt}, ("waves",)),
        Alternative("R11_q_force_std", "R11",
                    f"waves.intensity = 1/(λ w0) = {1 / (w.lambda_ * w.omega0):g} (wave-force std = σ_w)",
                    {"waves.intensity": 1.0 / (w.lambda_ * w.omega0)}, ("waves",)),
        Alternative("R1_skjetne2004", "R1", "vessel.preset = \"skjetne2004\"", {"vessel.preset": "skjetne2004"}),
    ]


def _vec(xs, fmt="{:.4g}") -> str:
    return "[" + ", ".join(fmt.format(x) for x in xs) + "]"


# -----------------------------------------------------------------------------
# Computations
# -----------------------------------------------------------------------------

def batch_metrics(cfgs: list, seeds, seed: int = 0, lane: int = 64) -> dict:
    """Metrics of every (config, seed index) pair: {name: (len(cfgs), len(seeds), ...)}.

    All configs must compile to the same Settings (they differ in numbers only); they
    run as one vmapped batch in blocks of ``lane`` (padded), wave keys
    ``fold_in(key(seed), s)`` -- the same seas as ``jaxusv.montecarlo`` and, for s = 0,
    ``jaxusv simulate``."""
    s = scenario_settings(cfgs[0], record=False)
    for c in cfgs[1:]:
        if scenario_settings(c, record=False) != s:
            raise ValueError("batch_metrics: the configs differ in static settings")
    seeds = np.asarray(list(seeds), np.int64)
    base = [scenario_params(c) for c in cfgs]
    P = stack([p for p in base for _ in seeds])
    idx = np.tile(seeds, len(cfgs))
    n = len(idx)
    pad = -n % lane
    if pad:
        P = jax.tree_util.tree_map(lambda x: np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]), P)
        idx = np.concatenate([idx, np.repeat(idx[-1:], pad)])
    axes = jax.tree_util.tree_map(lambda _: 0, P)
    outs = []
    for a in range(0, len(idx), lane):
        chunk = jax.tree_util.tree_map(lambda x: x[a:a + lane], P)
        outs.append(jax.device_get(run_batch(s, axes, chunk, keys_for(seed, idx[a:a + lane])).metrics))
    cat = {k: np.concatenate([getattr(o, k) for o in outs])[:n] for k in outs[0]._fields}
    return {k: v.reshape(len(cfgs), len(seeds), *v.shape[1:]) for k, v in cat.items()}


def segment_stats(s: plots.Series, t0: float, t1: float, band: float = 0.95) -> dict:
    """Region statistics of the recorded samples with t0 <= t <= t1 (SPEC §10 definitions,
    on the recording grid), position and yaw also separately."""
    m = (s.t >= t0) & (s.t <= t1)
    out = {"t0": t0, "t1": float(min(t1, s.t[-1])), "n": int(m.sum())}
    if m.sum() < 2:
        return out
    d = s.delta_eta[m]
    dp, dpsi = np.hypot(d[:, 0], d[:, 1]), np.abs(d[:, 2])
    R, Ry = s.radius, s.yaw_bound
    pos_in, yaw_in = dp <= R, dpsi <= Ry
    inside = pos_in & yaw_in
    pos_b, yaw_b = pos_in & (dp >= band * R), yaw_in & (dpsi >= band * Ry)
    frac = lambda a, b: float(a.sum() / b.sum()) if b.sum() else math.nan
    out.update(
        inside=float(inside.mean()), boundary=frac(inside & (pos_b | yaw_b), inside),
        position_inside=float(pos_in.mean()), position_boundary=frac(pos_b, pos_in),
        yaw_inside=float(yaw_in.mean()), yaw_boundary=frac(yaw_b, yaw_in),
        exits=int((inside[:-1] & ~inside[1:]).sum()),
        mean_dp_over_R=float(dp.mean() / R), mean_abs_dpsi_over_Ryaw=float(dpsi.mean() / Ry),
        mean_abs_delta=np.abs(d).mean(axis=0).tolist(), max_abs_delta=np.abs(d).max(axis=0).tolist(),
        nu_total_variation=(np.abs(np.diff(s.nu[m], axis=0)).sum(axis=0) / (s.t[m][-1] - s.t[m][0])).tolist(),
    )
    return out


def _metrics0(res: Result) -> dict:
    return {k: v[0] for k, v in res.metrics.items()}


def _calm_task(law: str, size: Size, seed: int) -> dict:
    """The calm figure run, then every calm alternative (same compiled program but R4's)."""
    base = scenario("calm", law, size=size, seed=seed)
    res = simulate(base)
    out = {"result": res, "alternatives": {}}
    for alt in alternatives(base):
        if alt.key == "baseline" or "calm" not in alt.scenarios or law not in alt.laws:
            continue
        r = simulate(base, changes=alt.changes)
        s = plots.series(r)
        out["alternatives"][alt.key] = {"metrics": _metrics0(r), "segments": _segments(s, "calm")}
    return out


def _waves_task(law: str, size: Size, seed: int) -> dict:
    base = scenario("waves", law, size=size, seed=seed)
    out = {"result": simulate(base)}
    if law == "nttc":  # the R7 alternative with the switching term's box inside the circle
        alt = next(a for a in alternatives(base) if a.key == "R7_ks2x")
        out["ks2x"] = simulate(base, changes=alt.changes)
    return out


def _study_task(law: str, mode: str, size: Size, seed: int) -> dict:
    return study(scenario("waves", law, mode, size=size, seed=seed), levels=size.levels)


def _mc_task(mode: str, size: Size, seed: int, out_dir: Path) -> dict:
    """Both laws over ``size.mc_seeds`` wave seeds: {law: {metric: (S, ...)}} plus the engine used."""
    base = scenario("waves", "nttc", mode, size=size, seed=seed)
    try:
        from . import montecarlo
    except ImportError:  # pragma: no cover - the Monte Carlo module is part of the package
        montecarlo = None
    if montecarlo is not None and hasattr(montecarlo, "run"):
        raw = {**copy.deepcopy(dict(base.raw)),
               "montecarlo": {"seeds": size.mc_seeds, "seed": seed, "laws": list(LAWS), "lane": size.lane,
                              "chunk_size": max(size.lane, 1024)}}
        res = montecarlo.run(Config.from_dict(raw), out_dir, force=True, quiet=True)
        metrics = {law: {k: v.reshape(-1, *v.shape[4:]) for k, v in res.metrics[law].items()} for law in LAWS}
        return {"engine": "jaxusv.montecarlo.run", "dir": str(out_dir), "metrics": metrics,
                "timing": res.summary.get("timing", {})}
    metrics = {}
    for law in LAWS:
        m = batch_metrics([base.updated({"controller.law": law})], range(size.mc_seeds), seed, size.lane)
        metrics[law] = {k: v[0] for k, v in m.items()}
    return {"engine": "jaxusv.batch.run_batch (keys_for(seed, range(n)))", "dir": None, "metrics": metrics}


def _sensitivity_task(law: str, mode: str, size: Size, seed: int) -> dict:
    base = scenario("waves", law, mode, size=size, seed=seed)
    alts = [a for a in alternatives(base) if "waves" in a.scenarios and law in a.laws]
    cfgs = [base.updated(a.changes) if a.changes else base for a in alts]
    m = batch_metrics(cfgs, range(size.sensitivity_seeds), seed, size.lane)
    return {a.key: {k: v[i] for k, v in m.items()} for i, a in enumerate(alts)}


def _segments(s: plots.Series, scen: str) -> dict:
    keys = ("calm_line", "calm_curve") if scen == "calm" else ("waves",)
    return {k: segment_stats(s, *SEGMENTS[k]) for k in keys}


def _run_tasks(tasks: dict, jobs: int, log: Callable) -> dict:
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


# -----------------------------------------------------------------------------
# Statistics helpers
# -----------------------------------------------------------------------------

def _valid(m: dict) -> np.ndarray:
    return ~np.asarray(m["diverged"], bool)


def mean_ci(x) -> dict:
    """{mean, low, high, half, n} per column of x (n,) or (n, k), NaN left out."""
    x = np.asarray(x, float)
    cols = x.reshape(len(x), -1).T
    rows = [stats.mean_ci(c) for c in cols]
    out = {"mean": [r[0] for r in rows], "low": [r[1] for r in rows], "high": [r[2] for r in rows],
           "half": [(r[2] - r[1]) / 2 for r in rows], "n": [int(np.isfinite(c).sum()) for c in cols]}
    return out if x.ndim > 1 else {k: v[0] for k, v in out.items()}


def _pm(mc: dict, i: Optional[int] = None, digits: int = 3) -> str:
    mean, half = (mc["mean"], mc["half"]) if i is None else (mc["mean"][i], mc["half"][i])
    if mean is None or not np.isfinite(mean):
        return "n/a"
    if half is None or not np.isfinite(half):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {half:.{digits}f}"


def _f(x, digits: int = 3) -> str:
    if x is None:
        return "n/a"
    x = float(x)
    return "n/a" if not np.isfinite(x) else f"{x:.{digits}f}"


# -----------------------------------------------------------------------------
# Table 2
# -----------------------------------------------------------------------------

def table2(studies: dict, mcs: dict, size: Size) -> dict:
    out = {"paper": {k: list(v) for k, v in PAPER_TABLE2.items()}, "size": size.name, "modes": {}}
    for mode in MODES:
        mc = mcs[mode]
        entry = {"engine": mc["engine"], "laws": {}}
        for law in LAWS:
            st = studies[(law, mode)]
            m = mc["metrics"][law]
            ok = _valid(m)
            entry["laws"][law] = {
                "single_seed": np.asarray(st["levels"][0]["rms_tau"]).tolist(),
                "single_seed_tv": np.asarray(st["levels"][0]["tau_total_variation"]).tolist(),
                "mc_rms_tau": mean_ci(m["rms_tau"][ok]),
                "mc_tv": mean_ci(m["tau_total_variation"][ok]),
                "mc_in_region_fraction": mean_ci(m["in_region_fraction"][ok]),
                "mc_boundary_fraction": mean_ci(m["boundary_fraction"][ok]),
                "n_seeds": int(len(ok)), "n_diverged": int((~ok).sum()),
                "study": [{"dt": r["dt"], "rms_tau": np.asarray(r["rms_tau"]).tolist(),
                           "tau_total_variation": np.asarray(r["tau_total_variation"]).tolist(),
                           "final_eta": np.asarray(r["final_eta"]).tolist()} for r in st["levels"]],
            }
        rc, nt = mc["metrics"]["rc"], mc["metrics"]["nttc"]
        ok = _valid(rc) & _valid(nt)
        entry["paired_nttc_minus_rc"] = {
            "rms_tau": mean_ci(nt["rms_tau"][ok] - rc["rms_tau"][ok]),
            "tau_total_variation": mean_ci(nt["tau_total_variation"][ok] - rc["tau_total_variation"][ok]),
            "n": int(ok.sum())}
        out["modes"][mode] = entry
    return out


def table2_md(t2: dict, cfg: Config) -> str:
    sim = cfg.simulation
    L = ["# Table 2: RMS of the control inputs under waves", "",
         f"Scenario (SPEC §6): straight-line region, waves σ_w = {cfg.waves.sigma:g}, λ = {cfg.waves.lambda_:g}, "
         f"w0 = {cfg.waves.omega0:g} rad/s, intensity q = {cfg.waves.intensity:g} (R11), t_final = {sim.t_final:g} s, "
         f"RK4 dt = {sim.dt * 1e3:g} ms, float64. RMS over every integration step of the saturated input.",
         "Single seed: wave key fold_in(key(0), 0), i.e. `jaxusv simulate sweeps/paper_waves.toml`. "
         "Monte Carlo: mean ± 95 % Student-t half-width over the wave seeds s = 0..n-1 "
         "(the same seas for both laws: paired).", ""]
    if t2["size"] != "full":
        L += ["**Quick run (`--quick`): shortened horizon and few seeds; not the paper comparison.**", ""]
    L += ["| method | source | " + " | ".join(DOF) + " |", "|---|---|---|---|---|"]
    for law in LAWS:
        L.append(f"| {law.upper()} | paper | " + " | ".join(f"{x:.2f}" for x in PAPER_TABLE2[law]) + " |")
        for mode, e in t2["modes"].items():
            d = e["laws"][law]
            L.append(f"| {law.upper()} | {MODE_LABEL[mode]}, seed 0 | " + " | ".join(_f(x) for x in d["single_seed"]) + " |")
            L.append(f"| {law.upper()} | {MODE_LABEL[mode]}, MC n = {d['n_seeds'] - d['n_diverged']}"
                     + (f" ({d['n_diverged']} diverged)" if d["n_diverged"] else "") + " | "
                     + " | ".join(_pm(d["mc_rms_tau"], i) for i in range(3)) + " |")
    L += ["", "## NTTC − RC (paired over the same seas)", "",
          "| mode | quantity | " + " | ".join(DOF) + " | NTTC lower in all three? |", "|---|---|---|---|---|---|"]
    for mode, e in t2["modes"].items():
        p = e["paired_nttc_minus_rc"]
        for q, name in (("rms_tau", "Δ RMS"), ("tau_total_variation", "Δ total variation [unit/s]")):
            lower = all(h < 0 for h in p[q]["high"])
            L.append(f"| {MODE_LABEL[mode]} | {name} | " + " | ".join(_pm(p[q], i) for i in range(3))
                     + f" | {'yes' if lower else 'no'} |")
    L += ["", "## Step-size study (single seed; dt halved, same wave path held on the base grid)", "",
          "Continuous mode: the saturated law switches almost every step while outside the region, so the input "
          "metrics depend on dt (R13); in sampled mode they converge.", ""]
    for mode, e in t2["modes"].items():
        L += [f"### {MODE_LABEL[mode]}", "", "| law | dt [ms] | RMS " + " | RMS ".join(DOF)
              + " | TV τu | TV τv | TV τr | |Δ final position| vs previous dt [m] |", "|---|---|---|---|---|---|---|---|---|"]
        for law in LAWS:
            prev = None
            for r in e["laws"][law]["study"]:
                fe = np.asarray(r["final_eta"])
                dpos = "—" if prev is None else f"{np.hypot(*(fe[:2] - prev[:2])):.2e}"
                L.append(f"| {law.upper()} | {r['dt'] * 1e3:g} | " + " | ".join(_f(x) for x in r["rms_tau"]) + " | "
                         + " | ".join(_f(x, 1) for x in r["tau_total_variation"]) + f" | {dpos} |")
                prev = fe
        L.append("")
    L += ["## Region metrics (Monte Carlo means)", "",
          "| mode | law | in-region fraction | boundary fraction (of in-region steps) | TV τu | TV τv | TV τr |",
          "|---|---|---|---|---|---|---|"]
    for mode, e in t2["modes"].items():
        for law in LAWS:
            d = e["laws"][law]
            L.append(f"| {MODE_LABEL[mode]} | {law.upper()} | {_pm(d['mc_in_region_fraction'])} | "
                     f"{_pm(d['mc_boundary_fraction'])} | " + " | ".join(_pm(d["mc_tv"], i, 1) for i in range(3)) + " |")
    L += ["", f"Monte Carlo engine: {', '.join(sorted({e['engine'] for e in t2['modes'].values()}))}.", ""]
    return "\n".join(L)
