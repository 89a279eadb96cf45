"""Convergence of the input metrics: the status every report carries, and the
step-size study behind ``jaxusv convergence`` (docs/MODEL.md §7).

The study reruns a config with fixed-step RK4 at dt, dt/2, dt/4, ... (or at given
steps) and, in continuous mode, with the adaptive integrator, and reports how the
final state and every input metric move.  The wave force is the same path at every
level: it is generated on the base ``dt`` grid and held over the finer steps, so the
study isolates the integration error from the noise realisation.

With ``seeds > 1`` every level runs wave seeds 0..seeds-1 as one vmapped batch and
reports Monte Carlo means with 95 % CIs; the change between levels is the paired
per-seed difference (same sea at every level), mean +- CI.  This is the check of the
physical modes (sampled law, actuator lag): how the means move as dt halves at a
fixed control period or time constant.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping, Optional, Sequence

import numpy as np

from .. import stats
from ..config import Config, ConfigError
from ..model import stability
from .batch import keys_for, run_batch, shared_axes
from ..validate import INT32_MAX, check_count
from .rollout import Settings, carry_bytes, integration
from .scenario import MEMORY_FRACTION, params, physical_memory, settings
from .simulate import run_one, trajectory_key

QUANTITIES = ("final_eta", "final_delta_eta", "rms_tau", "max_abs_tau", "tau_total_variation",
              "in_region_fraction", "boundary_fraction")

CONVERGED, NOT_CHECKED, NOT_CONVERGED = "converged", "not checked", "not converged"


def status(s: Settings, metrics: Mapping, estimated_error: Optional[float] = None) -> dict:
    """Convergence status of a run's input metrics, for ``summary.json`` and the printed line.

    ``metrics``: :class:`~jaxusv.sim.metrics.Metrics` fields (a mapping or the NamedTuple),
    per trajectory or with leading batch axes.  ``estimated_error``: a relative error on
    the RMS inputs measured elsewhere (a step-size study), if any.

    * adaptive, every hold interval finished: ``converged`` (within rtol / atol);
    * adaptive with intervals left at ``max_substeps``: ``not converged``;
    * fixed-step continuous mode: ``not converged`` when dt 3.7 max|nu_re| exceeds RK4's
      imaginary-axis bound (:func:`jaxusv.model.stability.fast_mode_ratio`), else
      ``not checked``;
    * sampled mode: ``not checked`` (RK4 of the held law, whose fixed steps converge).
    """
    m = metrics._asdict() if hasattr(metrics, "_asdict") else metrics
    out = {"integrator": s.integrator.name, "dt": s.dt, "estimated_error": estimated_error}
    if s.adaptive:
        capped = int(np.sum(m["intervals_capped"]))
        out.update(pair=s.integrator.pair, rtol=s.integrator.rtol, atol=s.integrator.atol,
                   steps_accepted=int(np.sum(m["steps_accepted"])), steps_rejected=int(np.sum(m["steps_rejected"])),
                   intervals_capped=capped)
        if capped:
            out.update(status=NOT_CONVERGED, reason=f"{capped} hold interval(s) stopped at simulation.max_substeps "
                                                   f"= {s.integrator.max_substeps} before reaching the hold point")
        else:
            out.update(status=CONVERGED, reason=f"error-controlled {s.integrator.pair}, rtol = {s.integrator.rtol:g}, atol = {s.integrator.atol:g}")
    elif s.sampling == "continuous":
        nu_re = float(np.nanmax(m["max_nu_re"]))
        ratio = stability.fast_mode_ratio(s.dt, nu_re)
        out.update(max_nu_re=nu_re, fast_mode_ratio=ratio, max_dt_fast_mode=stability.max_dt_fast_mode(nu_re))
        if ratio > 1:
            out.update(status=NOT_CONVERGED,
                       reason=f"fixed-step RK4 cannot follow the fast mode: dt 3.7 max|nu_re| = "
                              f"{ratio * stability.RK4_IMAGINARY_BOUND:.3g} > {stability.RK4_IMAGINARY_BOUND:.3g} "
                              f"(needs dt < {out['max_dt_fast_mode']:.2g} s; use simulation.integrator = \"adaptive\")")
        else:
            out.update(status=NOT_CHECKED, reason="fixed-step RK4 within the fast-mode bound; error not estimated")
    else:
        out.update(status=NOT_CHECKED, reason="sampled mode: fixed-step RK4 of the law held between samples")
    if estimated_error is not None and out["status"] != CONVERGED:
        out["reason"] += f"; estimated error {estimated_error:.2g}"
    return out


def format_status(st: Mapping) -> str:
    """One line: ``input metrics: converged (error-controlled dopri5, rtol = 1e-09, ...)``."""
    return f"input metrics: {st['status']} ({st['reason']})"


#: Monte Carlo quantities of a multi-seed study (means over seeds; per dof where a vector).
MC_QUANTITIES = ("rms_tau", "tau_total_variation", "in_region_fraction", "boundary_fraction", "final_delta_eta")


def _row(s: Settings, cfg: Config, label: str, seeds: int = 1) -> dict:
    base = {"label": label, "dt": s.dt, "integrator": s.integrator.name}
    if seeds == 1:
        out = run_one(s, params(cfg), trajectory_key(cfg.simulation.seed, 0))
        m = {k: np.asarray(getattr(out.metrics, k)) for k in QUANTITIES}
        return {**base, "status": status(s, out.metrics)["status"], **m}
    p = params(cfg)
    out = run_batch(s, shared_axes(p), p, keys_for(cfg.simulation.seed, np.arange(seeds)))
    per_seed = {k: np.asarray(getattr(out.metrics, k), np.float64) for k in MC_QUANTITIES}
    diverged = np.asarray(out.metrics.diverged)
    return {**base, "status": status(s, out.metrics)["status"], "seeds": seeds,
            "n_diverged": int(diverged.sum()), "diverged": diverged, "per_seed": per_seed,
            **{k: _mean_ci(v[~diverged]) for k, v in per_seed.items()}}


def _mean_ci(x) -> dict:
    """{'mean', 'half_width'} per column of (n, ...) samples (95 % Student t)."""
    x = x.reshape(x.shape[0], -1)
    cols = [stats.mean_ci(x[:, j]) for j in range(x.shape[1])]
    return {"mean": np.array([c[0] for c in cols]), "half_width": np.array([0.5 * (c[2] - c[1]) for c in cols])}


def _paired_change(a: dict, b: dict) -> dict:
    """Mean +- CI of the per-seed change b - a (both levels, same seas), and relative to a's mean."""
    ok = ~(a["diverged"] | b["diverged"])
    out = {"from_dt": a["dt"], "to_dt": b["dt"], "to": b["label"]}
    for k in MC_QUANTITIES:
        d = _mean_ci((b["per_seed"][k] - a["per_seed"][k])[ok])
        ref = np.maximum(np.abs(a[k]["mean"]), 1e-300)
        out[k] = {**d, "relative": d["mean"] / ref, "relative_half_width": d["half_width"] / ref}
    return out


#: The ladder of the fast-mode study: the default step down to where RK4 follows the fast mode.
FINE_STEP_DTS = (5e-3, 1e-3, 1e-4, 1e-5, 5e-6, 2.5e-6)


#: Bytes a vmapped batch holds per trajectory, in units of its scan carry: the carry in and
#: out of the loop and the step's temporaries.
CARRY_COPIES = 3


def check_batch_size(s: Settings, seeds: int, where: str = "--seeds") -> int:
    """Bytes one level of a ``seeds``-trajectory study holds at once (its scan carries and per-seed
    metrics); refuse, before anything compiles, a study that cannot fit in memory."""
    n = seeds * (CARRY_COPIES * carry_bytes(s) + 64 * 8)
    ram = physical_memory()
    if ram and n > MEMORY_FRACTION * ram:
        raise ConfigError(f"{where}: {seeds:,} trajectories in one batch need ~{n / 2**30:.3g} GiB, more than half "
                          f"of this machine's {ram / 2**30:.3g} GiB; use fewer seeds "
                          f"(at most ~{int(MEMORY_FRACTION * ram / (n / seeds)):,})", key=where)
    return n


def study(cfg: Config, levels: int = 4, progress: bool = False, dts: Optional[Sequence[float]] = None,
          adaptive: Optional[bool] = None, seeds: int = 1) -> dict:
    """{'levels': [{label, dt, integrator, status, metrics...}], 'changes': [...], 'adaptive': row or None}.

    Fixed steps dt / 2^j (j < levels), or ``dts`` (each dividing ``simulation.dt``, which is
    the wave-hold interval; e.g. :data:`FINE_STEP_DTS`).  ``adaptive`` (continuous mode only;
    default: when the config's ``simulation.integrator`` is ``"adaptive"``) adds the
    error-controlled run with the config's tolerances; each fixed level then carries its
    relative difference from it (``rel_to_adaptive``).  ``seeds`` > 1: Monte Carlo means over
    wave seeds 0..seeds-1 with 95 % CIs, and paired changes between levels (module doc)."""
    if isinstance(seeds, bool) or not (isinstance(seeds, int) and 1 <= seeds <= INT32_MAX):
        raise ConfigError(f"--seeds: must be a whole number in [1, {INT32_MAX}], got {seeds!r}", key="--seeds")
    dt0 = cfg.simulation.dt
    dts = [dt0 / 2**j for j in range(levels)] if dts is None else list(dts)
    plan = []
    for dt in dts:  # every level validated and sized before the first one runs
        hold = dt0 / dt
        if abs(hold - round(hold)) > 1e-9 * hold or round(hold) < 1:
            raise ConfigError(f"convergence: step {dt:g} s must divide simulation.dt = {dt0:g} s", key="simulation.dt")
        check_count("--dt", int(round(hold)) * int(round(cfg.simulation.t_final / dt0)),
                    what=f"the steps of {dt:g} s over t_final = {cfg.simulation.t_final:g} s")
        c = cfg.updated({"simulation.dt": dt, "simulation.integrator": "rk4",
                         "simulation.record_every": cfg.simulation.record_every * int(round(hold))})
        s = dataclasses.replace(settings(c, record=False, wave_hold=int(round(hold))), **integration(c))
        check_batch_size(s, seeds)
        plan.append((dt, s, c))
    rows = []
    for dt, s, c in plan:
        rows.append(_row(s, c, f"rk4 dt={dt:.6g}", seeds))
        if progress:
            print(f"  dt = {dt:.6g} s done", flush=True)
    ref = None
    if adaptive is None:
        adaptive = cfg.integrator().name == "adaptive"
    if adaptive and cfg.controller.sampling == "continuous":
        c = cfg.updated({"simulation.integrator": "adaptive"})
        s = dataclasses.replace(settings(c, record=False), **integration(c))
        check_batch_size(s, seeds)
        ref = _row(s, c, f"adaptive {s.integrator.pair} rtol={s.integrator.rtol:g} atol={s.integrator.atol:g}", seeds)
        if seeds == 1:  # (over seeds, the paired changes below compare with it)
            for row in rows:
                row["rel_to_adaptive"] = {k: np.abs(row[k] - ref[k]) / np.maximum(np.abs(ref[k]), 1e-300)
                                          for k in ("rms_tau", "max_abs_tau", "tau_total_variation")}
        if progress:
            print("  adaptive done", flush=True)
    changes = []
    for a, b in zip(rows, rows[1:] + ([ref] if ref is not None and seeds > 1 else [])):
        if seeds > 1:
            changes.append(_paired_change(a, b))
        else:
            changes.append({"from_dt": a["dt"], "to_dt": b["dt"], **{k: np.abs(b[k] - a[k]) for k in QUANTITIES}})
    return {"law": cfg.controller.law, "sampling": cfg.controller.sampling,
            "period": cfg.controller.period if cfg.controller.sampling == "sampled" else None,
            "time_constant": list(cfg.actuator.time_constant), "seeds": seeds,
            "waves": cfg.waves.enabled, "t_final": cfg.simulation.t_final, "levels": rows, "changes": changes,
            "adaptive": ref}


def _fmt(v) -> str:
    v = np.atleast_1d(v)
    return " ".join(f"{x:10.5g}" for x in v)


def _mode(res: dict) -> str:
    mode = res["sampling"] + (f" (period {res['period']:g} s)" if res["period"] else "")
    if any(res.get("time_constant") or ()):
        mode += " lag T=" + "/".join(f"{T:g}" for T in res["time_constant"])
    return mode


def _pm(d: dict) -> str:
    return " ".join(f"{m:10.5g} ± {h:<8.2g}" for m, h in zip(d["mean"], d["half_width"]))


def format_mc_study(res: dict) -> str:
    """The multi-seed study: per level, means ± 95 % CI; per halving, the paired change."""
    lines = [f"step-size study over {res['seeds']} wave seeds: law={res['law']} {_mode(res)} waves={res['waves']} "
             f"t_final={res['t_final']:g} s (mean ± 95 % CI; change = paired per-seed difference)"]
    ref = res.get("adaptive")
    rows = res["levels"] + ([ref] if ref else [])
    for k in MC_QUANTITIES:
        lines.append(f"{k}:")
        for row in rows:
            tag = f"dt={row['dt']:<10.6g}" if row["integrator"] == "rk4" else row["label"]
            lines.append(f"  {tag} {_pm(row[k])}" + (f"   ({row['n_diverged']} diverged)" if row["n_diverged"] else ""))
        for ch in res["changes"]:
            to = f"{ch['to_dt']:.4g}" if ch["to"].startswith("rk4") else "adaptive"
            lines.append(f"  change {ch['from_dt']:.4g}->{to}: {_pm(ch[k])}   relative "
                         + " ".join(f"{m:+.2%} ± {h:.2%}" for m, h in zip(ch[k]["relative"], ch[k]["relative_half_width"])))
    lines.append("input metrics: " + "; ".join(f"{row['label']}: {row['status']}" for row in rows))
    return "\n".join(lines)


def format_study(res: dict) -> str:
    if res.get("seeds", 1) > 1:
        return format_mc_study(res)
    lines = [f"step-size study: law={res['law']} {_mode(res)} waves={res['waves']} t_final={res['t_final']:g} s"]
    ref = res.get("adaptive")
    for k in QUANTITIES:
        lines.append(f"{k}:")
        for row in res["levels"]:
            rel = row.get("rel_to_adaptive", {}).get(k)
            tail = f"   rel. to adaptive {_fmt(rel)}" if rel is not None else ""
            lines.append(f"  dt={row['dt']:<10.6g} {_fmt(row[k])}{tail}")
        if ref is not None:
            lines.append(f"  {ref['label']}: {_fmt(ref[k])}")
        for ch in res["changes"]:
            lines.append(f"  |change| {ch['from_dt']:.4g}->{ch['to_dt']:.4g}: {_fmt(ch[k])}")
    statuses = [f"{row['label']}: {row['status']}" for row in res["levels"] + ([ref] if ref else [])]
    lines.append("input metrics: " + "; ".join(statuses))
    return "\n".join(lines)
