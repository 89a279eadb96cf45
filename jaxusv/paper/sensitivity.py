"""How the Table 2 values (waves, Monte Carlo) and the calm-scenario metrics move under
each alternative resolution of the paper's gaps (:func:`jaxusv.paper.scenarios.alternatives`)."""
from __future__ import annotations

import math

import numpy as np

from ..config import Config
from .fmt import delta, mean_ci, num, valid
from .scenarios import FIGURE_MODES, LAWS, MODE_LABEL, SEGMENTS, Size, alternatives
from .segments import first_metrics, segments
from .series import series


def sensitivity(calm: dict, sens: dict) -> dict:
    """{'waves': {mode: {law: {alt: stats}}}, 'calm': {law: {alt: ...}}}."""
    waves = {}
    for (law, mode), per_alt in sens.items():
        for key, m in per_alt.items():
            ok = valid(m)
            waves.setdefault(mode, {}).setdefault(law, {})[key] = {
                "rms_tau": mean_ci(m["rms_tau"][ok]), "tv": mean_ci(m["tau_total_variation"][ok]),
                "in_region_fraction": mean_ci(m["in_region_fraction"][ok]),
                "boundary_fraction": mean_ci(m["boundary_fraction"][ok]),
                "final_abs_delta_eta": mean_ci(np.abs(m["final_delta_eta"][ok])),
                "final_distance": mean_ci(np.hypot(m["final_delta_eta"][ok, 0], m["final_delta_eta"][ok, 1])),
                "n": int(ok.sum()), "n_diverged": int((~ok).sum())}
    calm_out = {}
    for law, c in calm.items():
        res = c["result"]
        calm_out[law] = {"baseline": {"metrics": first_metrics(res), "segments": segments(series(res), "calm")},
                         **c["alternatives"]}
    return {"waves": waves, "calm": calm_out}


def sensitivity_md(sj: dict, size: Size, cfg_w: Config, cfg_c: Config) -> str:
    """sensitivity.md from :func:`sensitivity`'s output; ``cfg_w``, ``cfg_c``: the waves and calm scenarios."""
    alts = {a.key: a for a in alternatives(cfg_w)}
    t_switch = cfg_c.trajectory.t_switch
    L = ["# Sensitivity to the paper's gaps", "",
         "Each row changes one unstated or inconsistent choice of the paper (a resolution of docs/MODEL.md, "
         "named in the 'varies' column) and reruns the "
         "scenario; (±x) is the change from the baseline row. A blank law column means the change cannot act on "
         "that law (K_s and σ enter only NTTC's switching term; RC rows would equal the baseline).",
         "The alternatives run with fixed 5 ms RK4 steps (continuous law: **not converged**, the fixed step does not "
         "resolve the approach's fast mode; the sampled law's "
         "values converge within ~2 %): each row is a fixed-step Monte Carlo, cheap enough for every alternative. "
         "They say how far each choice moves the results at fixed dt; the converged values of the baseline are in "
         "table2.md.", ""]
    if size.name != "full":
        L += ["**Quick run: short horizons, few seeds.**", ""]
    for mode, laws in sj["waves"].items():
        n = next(iter(laws["rc"].values()))["n"]
        conv = ", not converged" if mode == "continuous_rk4" else ""
        L += [f"## Table 2 values under waves: {MODE_LABEL[mode]}{conv} (mean over {n} wave seeds)", "",
              "| varies | alternative | RC RMS τu | RC RMS τv | RC RMS τr | NTTC RMS τu | NTTC RMS τv | NTTC RMS τr "
              "| RC in-region | NTTC in-region | NTTC boundary | NTTC final \\|δx\\|, \\|δy\\| [m], \\|δψ\\| [deg] |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        base = {law: laws[law]["baseline"] for law in LAWS}
        for key, alt in alts.items():
            if "waves" not in alt.scenarios:
                continue
            cells = []
            for law in LAWS:
                r = laws[law].get(key)
                cells += ([delta(r["rms_tau"]["mean"][i], base[law]["rms_tau"]["mean"][i]) for i in range(3)]
                          if r else ["", "", ""])
            rc, nt = laws["rc"].get(key), laws["nttc"].get(key)
            cells.append(delta(rc["in_region_fraction"]["mean"], base["rc"]["in_region_fraction"]["mean"]) if rc else "")
            cells.append(delta(nt["in_region_fraction"]["mean"], base["nttc"]["in_region_fraction"]["mean"]))
            cells.append(num(nt["boundary_fraction"]["mean"]))
            fd = nt["final_abs_delta_eta"]["mean"]
            cells.append(f"{fd[0]:.2f}, {fd[1]:.2f}, {math.degrees(fd[2]):.2f}")
            L.append(f"| {alt.varies} | {alt.label} | " + " | ".join(cells) + " |")
        L.append("")
    L += [f"## Calm scenario (docs/MODEL.md §3, single run, no waves, {MODE_LABEL[FIGURE_MODES['calm']]}): "
          "where the sinusoid phase and the curve heading act", "",
          f"They only change the curved part (t > {t_switch:g} s). Segment columns use the recorded samples: "
          f"line = t in {list(SEGMENTS['calm_line'])} s, curve = t ≥ {SEGMENTS['calm_curve'][0]:g} s; "
          "'in' = fraction inside the region, 'bnd' = fraction of inside samples in the boundary band "
          "(|δp| ≥ 0.95 R_p or |δψ| ≥ 0.95 R_yaw).", "",
          "| varies | alternative | law | RMS τu | RMS τv | RMS τr | whole-run in-region | line in / bnd | curve in / bnd "
          "| curve exits |", "|---|---|---|---|---|---|---|---|---|---|"]
    for key, alt in alts.items():
        if "calm" not in alt.scenarios:
            continue
        for law in LAWS:
            r = sj["calm"][law].get(key)
            if r is None:
                continue
            b = sj["calm"][law]["baseline"]
            m, mb = r["metrics"], b["metrics"]
            seg = r["segments"]
            ln, cv = seg.get("calm_line", {}), seg.get("calm_curve", {})
            L.append(f"| {alt.varies} | {alt.label} | {law.upper()} | "
                     + " | ".join(delta(m["rms_tau"][i], mb["rms_tau"][i]) for i in range(3)) + " | "
                     + delta(m["in_region_fraction"], mb["in_region_fraction"]) + " | "
                     + f"{num(ln.get('inside'), 2)} / {num(ln.get('boundary'), 2)} | "
                     + f"{num(cv.get('inside'), 2)} / {num(cv.get('boundary'), 2)} | {cv.get('exits', 'n/a')} |")
    L += ["", "## Which gap matters", ""] + [f"- {s}" for s in _which_matters(sj, alts)] + [""]
    return "\n".join(L)


def _which_matters(sj: dict, alts: dict) -> list:
    """One line per alternative: how far it moves the RMS and the in-region fraction."""
    lines = []
    for key, alt in alts.items():
        if key == "baseline":
            continue
        parts = []
        if "waves" in alt.scenarios:
            for law in alt.laws:
                rel, din = [], []
                for mode in sj["waves"]:
                    r, b = sj["waves"][mode][law][key], sj["waves"][mode][law]["baseline"]
                    rel.append(max(abs(r["rms_tau"]["mean"][i] / b["rms_tau"]["mean"][i] - 1) for i in range(3)))
                    din.append(r["in_region_fraction"]["mean"] - b["in_region_fraction"]["mean"])
                parts.append(f"waves {law.upper()}: Table 2 RMS moves by up to "
                             + " / ".join(f"{100 * x:.1f} %" for x in rel)
                             + f" ({' / '.join(MODE_LABEL[m] for m in sj['waves'])}), in-region fraction "
                             + " / ".join(f"{x:+.2f}" for x in din))
        if "calm" in alt.scenarios:
            for law in alt.laws:
                r, b = sj["calm"][law].get(key), sj["calm"][law]["baseline"]
                if r is None:
                    continue
                rel = max(abs(r["metrics"]["rms_tau"][i] / b["metrics"]["rms_tau"][i] - 1) for i in range(3))
                din = r["metrics"]["in_region_fraction"] - b["metrics"]["in_region_fraction"]
                parts.append(f"calm {law.upper()}: RMS moves by up to {100 * rel:.1f} %, in-region fraction {din:+.2f}")
        lines.append(f"{alt.varies} ({alt.label}): " + "; ".join(parts))
    return lines
