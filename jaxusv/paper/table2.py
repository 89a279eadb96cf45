"""Table 2 of the paper (RMS of the inputs under waves) against this reproduction, per
integration mode (:data:`~jaxusv.paper.scenarios.MODES`): single seed and Monte Carlo over
wave seeds, each with its convergence status (:func:`jaxusv.sim.convergence.status`), and the step-size studies."""
from __future__ import annotations

import numpy as np

from ..config import Config
from .fmt import mean_ci, num, pm, valid
from .scenarios import DOF, LAWS, MODE_LABEL, MODES, PAPER_TABLE2, STUDY_MODES, Size


def _rms(row) -> list:
    return np.asarray(row["rms_tau"]).tolist()


def _study_rows(st: dict) -> list:
    rows = []
    for r in st["levels"]:
        row = {"dt": r["dt"], "rms_tau": _rms(r), "tau_total_variation": np.asarray(r["tau_total_variation"]).tolist(),
               "final_eta": np.asarray(r["final_eta"]).tolist(), "status": r["status"]}
        if "rel_to_adaptive" in r:
            row["rms_tau_rel_to_adaptive"] = np.asarray(r["rel_to_adaptive"]["rms_tau"]).tolist()
        rows.append(row)
    return rows


def _adaptive_row(st: dict) -> dict:
    a = st["adaptive"]
    return {"label": a["label"], "rms_tau": _rms(a), "tau_total_variation": np.asarray(a["tau_total_variation"]).tolist(),
            "final_eta": np.asarray(a["final_eta"]).tolist(), "status": a["status"]}


def _single(studies: dict, waves: dict, law: str, mode: str) -> dict:
    """The single-seed run of ``mode``: the study's first level, or for the converged mode its
    waves figure run (``jaxusv simulate`` of the scenario)."""
    if mode == "converged":
        w = waves[law]
        return {k: w["result"].metrics[k][0] for k in ("rms_tau", "tau_total_variation")} | {"status": w["status"]["status"]}
    return studies[(law, mode)]["levels"][0]


def study_change(study_rows: list) -> float:
    """Largest relative change of an RMS input between the last two fixed steps of a study."""
    if len(study_rows) < 2:
        return float("nan")
    a, b = np.asarray(study_rows[-2]["rms_tau"]), np.asarray(study_rows[-1]["rms_tau"])
    return float(np.max(np.abs(b - a) / np.abs(b)))


def table2(studies: dict, mcs: dict, waves: dict, size: Size) -> dict:
    """Table 2 as JSON: the paper's values, and per integration mode and law the single-seed
    run, the Monte Carlo mean ± 95 % CI, their convergence status, the step-size study
    (with the adaptive reference in continuous mode); NTTC − RC paired over the seas."""
    out = {"paper": {k: list(v) for k, v in PAPER_TABLE2.items()}, "size": size.name, "modes": {}}
    for mode in MODES:
        mc = mcs[mode]
        entry = {"engine": mc["engine"], "label": MODE_LABEL[mode], "changes": dict(MODES[mode]), "laws": {}}
        for law in LAWS:
            one = _single(studies, waves, law, mode)
            m = mc["metrics"][law]
            ok = valid(m)
            d = entry["laws"][law] = {
                "single_seed": _rms(one),
                "single_seed_tv": np.asarray(one["tau_total_variation"]).tolist(),
                "single_seed_status": one["status"],
                "mc_status": mc["convergence"][law]["status"],
                "mc_convergence": mc["convergence"][law],
                "mc_seed0_rms_tau": np.asarray(m["rms_tau"][0]).tolist(),
                "mc_rms_tau": mean_ci(m["rms_tau"][ok]),
                "mc_tv": mean_ci(m["tau_total_variation"][ok]),
                "mc_in_region_fraction": mean_ci(m["in_region_fraction"][ok]),
                "mc_boundary_fraction": mean_ci(m["boundary_fraction"][ok]),
                "n_seeds": int(len(ok)), "n_diverged": int((~ok).sum()),
                "study": _study_rows(studies[(law, mode)]) if mode in STUDY_MODES else None,
            }
            if mode in STUDY_MODES and studies[(law, mode)].get("adaptive") is not None:
                d["study_adaptive"] = _adaptive_row(studies[(law, mode)])
        rc, nt = mc["metrics"]["rc"], mc["metrics"]["nttc"]
        ok = valid(rc) & valid(nt)
        entry["paired_nttc_minus_rc"] = {
            "rms_tau": mean_ci(nt["rms_tau"][ok] - rc["rms_tau"][ok]),
            "tau_total_variation": mean_ci(nt["tau_total_variation"][ok] - rc["tau_total_variation"][ok]),
            "n": int(ok.sum())}
        out["modes"][mode] = entry
    return out


def convergence_note(t2: dict, mode: str, law: str) -> str:
    """Whether ``mode``'s numbers for ``law`` converged, in a few words, from the run's status
    and, where the run cannot say, the step-size study."""
    d = t2["modes"][mode]["laws"][law]
    st = d["mc_convergence"]
    if st["status"] == "converged":
        return f"converged (rtol = atol = {st['rtol']:g})" if st["rtol"] == st["atol"] else "converged"
    if mode == "continuous_rk4" and "converged" in t2["modes"]:
        rel = np.abs(np.divide(d["single_seed"], t2["modes"]["converged"]["laws"][law]["single_seed"]) - 1)
        return "not converged: seed 0 off the converged run by " + " / ".join(f"{100 * x:.0f} %" for x in rel)
    if st["status"] == "not converged":
        return "not converged"
    ch = study_change(d["study"]) if d["study"] else float("nan")
    return st["status"] + ("" if not np.isfinite(ch) else f"; study: RMS moves ≤ {100 * ch:.1f} % at the last halving")


def summary_md(t2: dict) -> list:
    """The compact Table 2: paper, then seed 0 and Monte Carlo per mode, one row per law."""
    head, cols = ["| | paper"], []
    for mode, e in t2["modes"].items():
        n = e["laws"]["rc"]["n_seeds"]
        head.append(f"{e['label']}, seed 0 | MC n = {n}")
        cols.append(mode)
    L = [" | ".join(head) + " |", "|---|---|" + "---|---|" * len(cols)]
    for law in LAWS:
        cells = [law.upper(), " / ".join(f"{x:.2f}" for x in t2["paper"][law])]
        for mode in cols:
            d = t2["modes"][mode]["laws"][law]
            cells += [" / ".join(num(x, 3) for x in d["single_seed"]),
                      " / ".join(num(x, 3) for x in d["mc_rms_tau"]["mean"])]
        L.append("| " + " | ".join(cells) + " |")
    L += ["", "Convergence: " + "; ".join(
        f"{t2['modes'][m]['label']}: " + ", ".join(f"{law.upper()} {convergence_note(t2, m, law)}" for law in LAWS)
        for m in cols) + "."]
    return L


def table2_md(t2: dict, cfg: Config) -> str:
    """table2.md from :func:`table2`'s output; ``cfg`` is the waves scenario."""
    sim = cfg.simulation
    L = ["# Table 2: RMS of the control inputs under waves", "",
         f"Scenario (docs/MODEL.md §6): straight-line region, waves σ_w = {cfg.waves.sigma:g}, λ = {cfg.waves.lambda_:g}, "
         f"w0 = {cfg.waves.omega0:g} rad/s, white-noise intensity q = {cfg.waves.intensity:g}, t_final = {sim.t_final:g} s, "
         f"wave force held over dt = {sim.dt * 1e3:g} ms, {sim.precision}. RMS of the saturated input: the integral of "
         "τ² over the run (adaptive: over its substeps; fixed step: over every step).",
         "Integration modes, each named explicitly: " + "; ".join(
             f"**{e['label']}** (" + ", ".join(f"{k} = {v}" for k, v in e["changes"].items()) + ")"
             for e in t2["modes"].values()) + ".",
         f"Single seed: wave key fold_in(key({sim.seed}), 0), i.e. `jaxusv simulate sweeps/paper_waves.toml` with the "
         "mode's keys. Monte Carlo: mean ± 95 % Student-t half-width over the wave seeds s = 0..n-1 "
         "(the same seas for both laws: paired).", ""]
    if t2["size"] != "full":
        L += ["**Quick run (`--quick`): shortened horizon and few seeds; not the paper comparison.**", ""]
    L += summary_md(t2) + ["", "## Every entry with its 95 % interval", "",
                           "| method | mode | source | " + " | ".join(DOF) + " | convergence |", "|---|---|---|---|---|---|---|"]
    for law in LAWS:
        L.append(f"| {law.upper()} | — | paper | " + " | ".join(f"{x:.2f}" for x in PAPER_TABLE2[law]) + " | |")
        for mode, e in t2["modes"].items():
            d = e["laws"][law]
            L.append(f"| {law.upper()} | {e['label']} | seed 0 | " + " | ".join(num(x) for x in d["single_seed"])
                     + f" | {d['single_seed_status']} |")
            L.append(f"| {law.upper()} | {e['label']} | MC n = {d['n_seeds'] - d['n_diverged']}"
                     + (f" ({d['n_diverged']} diverged)" if d["n_diverged"] else "") + " | "
                     + " | ".join(pm(d["mc_rms_tau"], i) for i in range(3)) + f" | {convergence_note(t2, mode, law)} |")
    L += ["", "## NTTC − RC (paired over the same seas)", "",
          "| mode | quantity | " + " | ".join(DOF) + " | NTTC lower in all three? |", "|---|---|---|---|---|---|"]
    for mode, e in t2["modes"].items():
        p = e["paired_nttc_minus_rc"]
        for q, name in (("rms_tau", "Δ RMS"), ("tau_total_variation", "Δ total variation [unit/s]")):
            lower = all(h < 0 for h in p[q]["high"])
            L.append(f"| {e['label']} (n = {p['n']}) | {name} | " + " | ".join(pm(p[q], i) for i in range(3))
                     + f" | {'yes' if lower else 'no'} |")
    L += _study_md(t2)
    L += ["## Region metrics (Monte Carlo means)", "",
          "| mode | law | in-region fraction | boundary fraction (of in-region steps) | TV τu | TV τv | TV τr |",
          "|---|---|---|---|---|---|---|"]
    for mode, e in t2["modes"].items():
        for law in LAWS:
            d = e["laws"][law]
            L.append(f"| {e['label']} | {law.upper()} | {pm(d['mc_in_region_fraction'])} | "
                     f"{pm(d['mc_boundary_fraction'])} | " + " | ".join(pm(d["mc_tv"], i, 1) for i in range(3)) + " |")
    dev = max(abs(a / b - 1) for e in t2["modes"].values() for d in e["laws"].values()
              for a, b in zip(d["mc_seed0_rms_tau"], d["single_seed"]))
    L += ["", f"Monte Carlo engine: {', '.join(sorted({e['engine'] for e in t2['modes'].values()}))}. Its trajectory 0 "
          f"has the single run's sea but runs vmapped; the saturated law amplifies last-bit differences, so its RMS "
          f"differs from the single run's by up to {100 * dev:.2f} % (docs/development/architecture.md, lane width).", ""]
    return "\n".join(L)


def _study_md(t2: dict) -> list:
    """The step-size studies: fixed steps dt / 2^j, and in continuous mode the adaptive reference."""
    L = ["", "## Step-size study (single seed; dt halved, same wave path held on the base grid)", "",
         "Continuous mode: during the approach a fast, saturation-bounded mode needs dt < ~7e-6 s, so the "
         "fixed-step input metrics depend on dt; the adaptive run is the reference and the last column is each "
         "fixed step's relative distance from it. Sampled mode: the held law is resolved by the fixed steps.", ""]
    for mode, e in t2["modes"].items():
        if mode not in STUDY_MODES:
            continue
        L += [f"### {e['label']}", "", "| law | dt [ms] | RMS " + " | RMS ".join(DOF)
              + " | TV τu | TV τv | TV τr | |Δ final position| vs previous dt [m] | RMS rel. to adaptive |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        for law in LAWS:
            d, prev = e["laws"][law], None
            for r in d["study"]:
                fe = np.asarray(r["final_eta"])
                dpos = "—" if prev is None else f"{np.hypot(*(fe[:2] - prev[:2])):.2e}"
                rel = r.get("rms_tau_rel_to_adaptive")
                L.append(f"| {law.upper()} | {r['dt'] * 1e3:g} | " + " | ".join(num(x) for x in r["rms_tau"]) + " | "
                         + " | ".join(num(x, 1) for x in r["tau_total_variation"]) + f" | {dpos} | "
                         + ("—" if rel is None else " / ".join(f"{100 * x:.2g} %" for x in rel)) + " |")
                prev = fe
            a = d.get("study_adaptive")
            if a is not None:
                fe = np.asarray(a["final_eta"])
                L.append(f"| {law.upper()} | {a['label']} ({a['status']}) | " + " | ".join(num(x) for x in a["rms_tau"])
                         + " | " + " | ".join(num(x, 1) for x in a["tau_total_variation"])
                         + f" | {np.hypot(*(fe[:2] - prev[:2])):.2e} (vs the last fixed step) | reference |")
        L.append("")
    return L
