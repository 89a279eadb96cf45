"""The paper's claims (docs/MODEL.md §8) measured: evidence and a verdict for each, and
claims.md (with the mechanisms of :mod:`jaxusv.paper.mechanisms`)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..config import Config
from .fmt import num, pm, vec
from .mechanisms import crest_times, switching_equilibrium, wave_force_std
from .scenarios import CALM_MODE_WHY, FIGURE_MODES, LAWS, MODE_LABEL, MODES, PAPER_TABLE2, SEGMENTS, Size
from .segments import BAND, segment_stats, segments
from .series import series
from .table2 import convergence_note

#: The paper's instants of RC's velocity overshoots (Figure 10, s).
PAPER_OVERSHOOTS = (200.0, 600.0, 1400.0)
#: The paper's example window where RC's yaw leaves the band (Figure 9, s).
PAPER_RC_YAW_EXIT = (300.0, 400.0)
#: A measured Table 2 value within this relative distance of the paper's matches it.
MATCH_REL = 0.2
#: A converged Table 2 mean within this relative distance of the paper's value reproduces it
#: (the converged Monte Carlo's 95 % half-width is ~0.3 %).
REPRODUCED_REL = 0.02


def _seg_line(label: str, seg: dict) -> str:
    if not seg or "inside" not in seg:
        return f"{label}: no samples in this window (run too short)"
    md = seg["mean_abs_delta"]
    return (f"{label} (t {seg['t0']:g}-{seg['t1']:g} s): inside {seg['inside']:.2f}, boundary band {num(seg['boundary'], 2)} "
            f"of inside samples (position {num(seg['position_boundary'], 2)}, yaw {num(seg['yaw_boundary'], 2)}), "
            f"mean |δp|/R_p = {seg['mean_dp_over_R']:.2f}, mean |δψ|/R_yaw = {seg['mean_abs_dpsi_over_Ryaw']:.2f}, "
            f"mean |δx|, |δy| = {md[0]:.2f}, {md[1]:.2f} m, exits = {seg['exits']}")


def _verdict(ok: Optional[bool], partly: bool = False) -> str:
    if ok is None:
        return "not measurable in this run"
    return "holds" if ok else ("partly" if partly else "does not hold")


@dataclass(frozen=True)
class Evidence:
    """What the claims are judged on: the calm and waves runs (configs, recorded series,
    settled-window statistics) and Table 2 (its Monte Carlo entries per mode)."""

    calm: dict
    cfg_c: Config
    cfg_w: Config
    cs: dict     # {law: Series} calm
    ws: dict     # {law: Series} waves
    cseg: dict   # {law: {"calm_line", "calm_curve": segment_stats}}
    wseg: dict   # {law: segment_stats of the settled waves window}
    mc: dict     # {mode: {law: table2 entry}}
    t2: dict

    waves: dict  # {law: waves task output (result, status)}

    @property
    def ws0(self) -> str:
        """The waves figure runs: seed, integration mode and convergence status."""
        st = self.waves["nttc"]["status"]["status"]
        return f"waves seed {self.cfg_w.simulation.seed} ({MODE_LABEL[FIGURE_MODES['waves']]}, {st})"

    @property
    def c0(self) -> str:
        """The calm runs' integration mode and convergence status."""
        return f"{MODE_LABEL[FIGURE_MODES['calm']]}, {self.calm['nttc']['status']['status']}"

    def mc_label(self, mode: str, law: str) -> str:
        return f"waves MC n = {self.mc[mode][law]['n_seeds']}, {MODE_LABEL[mode]} ({convergence_note(self.t2, mode, law)})"

    def mc_region(self, law: str) -> list:
        return [f"{self.mc_label(m, law)}: in-region fraction {pm(self.mc[m][law]['mc_in_region_fraction'])}, "
                f"boundary fraction {pm(self.mc[m][law]['mc_boundary_fraction'])}" for m in MODES]


def build_claims(calm: dict, waves: dict, t2: dict) -> list:
    """Claims C1-C10 of the paper, each with evidence (lines of text) and a verdict."""
    cs = {law: series(calm[law]["result"]) for law in LAWS}
    ws = {law: series(waves[law]["result"]) for law in LAWS}
    e = Evidence(calm, calm["nttc"]["result"].config, waves["nttc"]["result"].config, cs, ws,
                 {law: segments(cs[law], "calm") for law in LAWS},
                 {law: segments(ws[law], "waves")["waves"] for law in LAWS},
                 {mode: t2["modes"][mode]["laws"] for mode in MODES}, t2, waves)
    return [_c1(e), _c2(e), _c3(e), _c4(e), _c5(e), _c6(e), _c7(e), *_c8_c9(e), _c10(e)]


def _claim(cid, claim, figs, evidence, verdict, note="") -> dict:
    return {"id": cid, "claim": claim, "figures": figs, "evidence": evidence, "verdict": verdict, "note": note}


def _c1(e: Evidence) -> dict:
    """RC converges onto the boundary."""
    cseg, wseg = e.cseg["rc"], e.wseg["rc"]
    rc_b = [cseg["calm_line"].get("boundary"), wseg.get("boundary"), e.mc["converged"]["rc"]["mc_boundary_fraction"]["mean"]]
    ok = None if any(v is None or not np.isfinite(v) for v in rc_b) else all(v > 0.5 for v in rc_b)
    return _claim("C1", "RC: the ship converges onto the boundary of the moving region (not into it).",
                  "4, 8, 9, 13, 14",
                  [_seg_line(f"calm line, RC ({e.c0})", cseg["calm_line"]), _seg_line("calm curve, RC", cseg["calm_curve"]),
                   _seg_line(f"{e.ws0}, RC", wseg)] + e.mc_region("rc"),
                  _verdict(ok),
                  "Inside the region RC has no position feedback (Ξ_e = 0): the ship keeps the offset with which it "
                  "entered, which is the boundary, and any steady residual force drifts it back onto the boundary. On "
                  "the curved part both laws leave the region near every crest of the sinusoid (the exits above) and "
                  "come back.")


def _c2(e: Evidence) -> dict:
    """NTTC converges into the region rather than onto the boundary."""
    R, Ryaw = e.cfg_w.region.radius, e.cfg_w.region.yaw_bound
    eq = switching_equilibrium(e.cfg_w)
    cseg, wseg, mc = e.cseg["nttc"], e.wseg["nttc"], e.mc
    vals = [(s.get("inside"), s.get("boundary")) for s in (cseg["calm_line"], wseg)] + \
           [(mc[m]["nttc"]["mc_in_region_fraction"]["mean"], mc[m]["nttc"]["mc_boundary_fraction"]["mean"]) for m in MODES]
    measurable = all(v[0] is not None for v in vals)
    ok = None if not measurable else all(i > 0.9 and (b is None or not np.isfinite(b) or b < 0.5) for i, b in vals)
    return _claim("C2", "NTTC: the ship's position and yaw converge *into* the region rather than onto its boundary.",
                  "5, 6, 8, 9, 16, 17",
                  [_seg_line(f"calm line, NTTC ({e.c0})", cseg["calm_line"]), _seg_line("calm curve, NTTC", cseg["calm_curve"]),
                   _seg_line(f"{e.ws0}, NTTC", wseg)] + e.mc_region("nttc"),
                  _verdict(ok),
                  "See M1: with K_s at its lower bound ln(1+ω_i)/(R_i − σ_i) the switching term pushes every component to "
                  f"|δη_i| = ln(1+ω_i)/K_si = R_i − σ_i ({eq[0] / R:.2f} R_p, {eq[2] / Ryaw:.2f} R_yaw: inside the "
                  f"boundary band), and the position pair ({eq[0]:.1f}, {eq[1]:.1f}) m lies outside the {R:g} m "
                  "circle, so the region potential holds the ship just outside it.")


def _yaw_line(seg: dict, label: str) -> str:
    if "yaw_inside" not in seg:
        return f"{label}: no samples"
    return (f"{label}: |δψ| ≤ R_yaw in {seg['yaw_inside']:.2f} of samples, of which {num(seg['yaw_boundary'], 2)} "
            f"in [{BAND:g}, 1] R_yaw; mean |δψ|/R_yaw = {seg['mean_abs_dpsi_over_Ryaw']:.2f}")


def _c3(e: Evidence) -> dict:
    """Yaw: NTTC inside the band, RC on the bounds, RC leaving the band in the paper's window."""
    Ryaw, (t0, t1) = math.degrees(e.cfg_w.region.yaw_bound), PAPER_RC_YAW_EXIT
    w34 = segment_stats(e.cs["rc"], t0, t1)
    ev = [_yaw_line(e.cseg[law][k], f"calm {k.split('_')[1]}, {law.upper()}") for law in LAWS
          for k in ("calm_line", "calm_curve")]
    ev += [_yaw_line(e.wseg[law], f"{e.ws0}, {law.upper()}") for law in LAWS]
    ev.append(f"RC calm {t0:g}-{t1:g} s: yaw outside the band in "
              f"{num(1 - w34['yaw_inside'], 3) if 'yaw_inside' in w34 else 'n/a'} of samples")
    ny = [e.cseg["nttc"]["calm_line"].get("yaw_boundary"), e.wseg["nttc"].get("yaw_boundary")]
    ok = None if any(v is None for v in ny) else all(v < 0.5 for v in ny)
    return _claim("C3", f"Yaw: NTTC's yaw error converges into [−{Ryaw:g}°, {Ryaw:g}°]; RC's converges to the bounds "
                  f"and even leaves them at times (e.g. {t0:g}-{t1:g} s).", "6, 9", ev, _verdict(ok),
                  "Both laws end on a yaw bound on the straight line: LOS guidance points the bow at the centre while "
                  "the ship sits off-centre, so it crabs, and the residual yaw moment (imperfect feed-forward, θ̂ far "
                  "from θ, see M2) can only be balanced by the yaw potential, i.e. at the bound.")


def _c4(e: Evidence) -> dict:
    """x errors within [-R_p, R_p]."""
    R = e.cfg_w.region.radius
    mx = {law: e.cseg[law]["calm_line"].get("max_abs_delta", [math.nan])[0] for law in LAWS}
    mxc = {law: e.cseg[law]["calm_curve"].get("max_abs_delta", [math.nan])[0] for law in LAWS}
    ok = all(np.isfinite(mx[l]) and mx[l] <= R for l in LAWS)
    return _claim("C4", f"Both laws keep the x error within [−{R:g}, {R:g}] m once converged.", "7",
                  [f"max |δx| on the calm line part: RC {mx['rc']:.2f} m, NTTC {mx['nttc']:.2f} m",
                   f"max |δx| on the calm curve part: RC {mxc['rc']:.2f} m, NTTC {mxc['nttc']:.2f} m "
                   "(the ship leaves the region briefly near every crest of the sinusoid)"],
                  _verdict(ok and all(not np.isfinite(mxc[l]) or mxc[l] <= R for l in LAWS), partly=ok))


def _c5(e: Evidence) -> dict:
    """RC's velocities overshoot at the paper's instants; NTTC's are smoother."""
    ev = []
    for law in LAWS:
        s = e.cs[law]
        peaks = []
        for tc in PAPER_OVERSHOOTS:
            m = (s.t >= tc - 20) & (s.t <= tc + 80)
            peaks.append(f"{tc:g} s: max|v| {np.abs(s.nu[m, 1]).max():.2f} m/s, max|r| "
                         f"{math.degrees(np.abs(s.nu[m, 2]).max()):.1f} deg/s" if m.any() else f"{tc:g} s: n/a")
        tv = e.cseg[law]["calm_curve"].get("nu_total_variation")
        ev.append(f"{law.upper()}: " + "; ".join(peaks)
                  + (f"; total variation of (u, v, r) on the curve {vec(tv, '{:.3g}')} per s" if tv else ""))
    tvr, tvn = (e.cseg[l]["calm_curve"].get("nu_total_variation") for l in LAWS)
    ok = None if not (tvr and tvn) else all(a < b for a, b in zip(tvn, tvr))
    at = ", ".join(f"{t:g}" for t in PAPER_OVERSHOOTS[:-1]) + f" and {PAPER_OVERSHOOTS[-1]:g}"
    crests = ", ".join(f"{t:.0f}" for t in crest_times(e.cfg_c)) or "none in this run"
    return _claim("C5", f"Velocities: RC overshoots at t = {at} s; NTTC's velocities are smoother.", "10", ev,
                  _verdict(ok), f"The velocity transients of both laws come near the crests of the sinusoid "
                  f"(t = {crests} s), where the ship touches the outer boundary and the saturated inputs switch.")


def _c6(e: Evidence) -> dict:
    """Calm: NTTC's inputs are smoother."""
    metrics = {law: e.calm[law]["result"].metrics for law in LAWS}
    tv = {law: np.asarray(metrics[law]["tau_total_variation"][0]) for law in LAWS}
    lower = tv["nttc"] < tv["rc"]
    return _claim("C6", "Calm: NTTC's inputs chatter less (change less often) than RC's.", "11, 12",
                  [f"total variation per second ({e.c0}, whole run): RC {vec(tv['rc'], '{:.1f}')}, "
                   f"NTTC {vec(tv['nttc'], '{:.1f}')} (NTTC lower in {int(lower.sum())}/3)",
                   f"RMS: RC {vec(metrics['rc']['rms_tau'][0], '{:.2f}')}, "
                   f"NTTC {vec(metrics['nttc']['rms_tau'][0], '{:.2f}')}"],
                  _verdict(bool(lower.all()), partly=bool(lower.any())),
                  "A single run: the saturated switching while outside the region (and the relay-like sway input of "
                  "M2) dominates both laws' total variation.")


def _c7(e: Evidence) -> dict:
    """Waves: RC moves in and out of the region frequently."""
    ex = {law: e.wseg[law].get("exits") for law in LAWS}
    ws = e.ws["rc"]
    return _claim("C7", "Waves: RC's ship moves in and out of the region frequently (chattering inputs); NTTC's does "
                  "not.", "13, 14, 15",
                  [f"exits from the region after {SEGMENTS['waves'][0]:g} s (seed {e.cfg_w.simulation.seed}, samples "
                   f"every {ws.t[1] - ws.t[0]:g} s): RC {ex['rc']}, NTTC {ex['nttc']}",
                   _seg_line(f"{e.ws0}, RC", e.wseg["rc"]), _seg_line(f"{e.ws0}, NTTC", e.wseg["nttc"])],
                  _verdict(None if None in ex.values()
                           else (ex["rc"] > ex["nttc"] and e.wseg["nttc"].get("inside", 0) > 0.9),
                           partly=bool(ex["rc"] and ex["nttc"] is not None and ex["rc"] > ex["nttc"])),
                  f"At a white-noise intensity q = {e.cfg_w.waves.intensity:g} the wave force has a standard deviation of only "
                  f"{wave_force_std(e.cfg_w):.2f} N, so under both laws the paths look almost straight; the wave-intensity rows "
                  "of sensitivity.md show stronger seas.")


def _c8_c9(e: Evidence) -> list:
    """Waves: NTTC's inputs smoother (C8) and lower in RMS (C9, Table 2), paired over the seas."""
    out, ws, wseg = [], e.ws["rc"], e.wseg
    for cid, q, claim, figs in (
            ("C8", "tau_total_variation", "Waves: NTTC's inputs are smoother (lower total variation) than RC's.",
             "15, 18"),
            ("C9", "rms_tau", "Table 2: the RMS of all three NTTC inputs is lower than RC's under waves.", "Table 2")):
        ev, oks = [], []
        for mode in MODES:
            p = e.t2["modes"][mode]["paired_nttc_minus_rc"]
            lower = [h < 0 for h in p[q]["high"]]
            higher = [lo > 0 for lo in p[q]["low"]]
            oks.append(all(lower))
            ev.append(f"whole run, {MODE_LABEL[mode]} ({convergence_note(e.t2, mode, 'nttc')}): NTTC − RC = "
                      + ", ".join(pm(p[q], i) for i in range(3))
                      + f" (paired over {p['n']} seeds); significantly lower in {sum(lower)}/3, higher in {sum(higher)}/3")
        settled = [wseg[law].get(q) for law in LAWS]
        late_lower = None
        if all(v is not None for v in settled):
            late_lower = [a < b for a, b in zip(settled[1], settled[0])]
            ev.append(f"after the approach (seed {e.cfg_w.simulation.seed}, t {wseg['rc']['t0']:g}-"
                      f"{wseg['rc']['t1']:g} s, recorded samples every {ws.t[1] - ws.t[0]:g} s, "
                      f"{MODE_LABEL[FIGURE_MODES['waves']]}): RC {vec(settled[0], '{:.3g}')}, "
                      f"NTTC {vec(settled[1], '{:.3g}')}; NTTC lower in {sum(late_lower)}/3")
        note = ("The whole-run values are dominated by the saturated, switching approach of the first ~20 s, which is "
                "nearly the same for both laws; the settled window isolates the tracking phase.")
        out.append(_claim(cid, claim, figs, ev, _verdict(all(oks), partly=any(oks) or bool(late_lower and any(late_lower))),
                          note))
    return out


def reading(t2: dict) -> dict:
    """Which of the paper's Table 2 numbers the converged model reproduces (the converged
    Monte Carlo mean within :data:`REPRODUCED_REL` of the paper's value) and which it does not:
    {"reproduced": [...], "not_reproduced": [...]}, each entry (law, input, measured, paper, relative)."""
    out = {"reproduced": [], "not_reproduced": []}
    for law in LAWS:
        m = t2["modes"]["converged"]["laws"][law]["mc_rms_tau"]["mean"]
        for dof, a, b in zip(("τu", "τv", "τr"), m, PAPER_TABLE2[law]):
            rel = a / b - 1
            out["reproduced" if abs(rel) <= REPRODUCED_REL else "not_reproduced"].append((law, dof, a, b, rel))
    return out


def reading_lines(rd: dict, t2: dict) -> list:
    """The reading of the paper in plain sentences."""
    item = lambda r: f"{r[0].upper()} {r[1]} ({r[2]:.2f} vs {r[3]:.2f}, {100 * r[4]:+.1f} %)"
    n = t2["modes"]["converged"]["laws"]["rc"]["n_seeds"]
    return [f"Converged continuous-mode Monte Carlo ({n} seeds) against the paper's Table 2, within "
            f"{100 * REPRODUCED_REL:g} %:",
            "reproduced: " + (", ".join(item(r) for r in rd["reproduced"]) or "none"),
            "not reproduced: " + (", ".join(item(r) for r in rd["not_reproduced"]) or "none")]


def _c10(e: Evidence) -> dict:
    """Table 2 magnitudes: the converged values against the paper's, the fixed-step ones beside."""
    rd = reading(e.t2)
    ev = reading_lines(rd, e.t2)
    for mode in MODES:
        for law in LAWS:
            m = e.mc[mode][law]["mc_rms_tau"]["mean"]
            ev.append(f"{e.mc_label(mode, law)}, {law.upper()}: measured/paper = "
                      + ", ".join(f"{a / b:.2f}" for a, b in zip(m, PAPER_TABLE2[law])))
    paper = ", ".join(f"{law.upper()} " + " / ".join(f"{x:.2f}" for x in PAPER_TABLE2[law]) for law in LAWS)
    c = _claim("C10", f"Table 2 magnitudes: {paper} (N, N, N m).", "Table 2", ev,
               _verdict(not rd["not_reproduced"], partly=bool(rd["reproduced"])),
               f"Judged on the converged mode (the model's numbers, not the step size's): within "
               f"{100 * REPRODUCED_REL:g} % counts as reproduced. The fixed-step continuous values are dominated by "
               "integration error during the saturated approach from "
               f"{e.ws['rc'].distance[0]:.0f} m away (fixed steps do not resolve its fast mode); the sampled law "
               "(a zero-order hold) is another controller. The RMS is "
               "dominated by that approach, so it also depends on anything that shapes the transient.")
    c["reading"] = rd
    return c


def claims_md(claims: list, mech: list, size: Size, cfg_c: Config, t2: dict) -> str:
    """claims.md from :func:`build_claims` and :func:`jaxusv.paper.mechanisms.mechanisms`;
    ``cfg_c`` is the calm scenario, ``t2`` Table 2 (:func:`jaxusv.paper.table2.table2`)."""
    sim = cfg_c.simulation
    c10 = next(c for c in claims if c["id"] == "C10")
    L = ["# The paper's claims, measured", "",
         "Each claim of Section 4 (docs/MODEL.md §8) with the evidence this reproduction measures and a verdict. "
         f"Calm = docs/MODEL.md §3 ({size.calm_t_final:g} s, line then sinusoid, no waves), single run, "
         f"{MODE_LABEL[FIGURE_MODES['calm']]} ({CALM_MODE_WHY}); waves = docs/MODEL.md §6 "
         f"({size.waves_t_final:g} s line), seed {sim.seed} ({MODE_LABEL[FIGURE_MODES['waves']]}) and the Monte "
         "Carlo of table2.md in every integration mode, each line naming its mode and convergence. Boundary band: "
         f"|δp| ∈ [{BAND:g}, 1] R_p or |δψ| ∈ [{BAND:g}, 1] R_yaw among in-region samples; segment statistics use the "
         "recorded samples.", ""]
    if size.name != "full":
        L += ["**Quick run: short horizons and few seeds; verdicts may differ from the full run.**", ""]
    L += ["## Reading of the paper's Table 2", ""] + [f"- {x}" for x in reading_lines(c10["reading"], t2)] + [
        "- The fixed-step continuous values (RK4 5 ms) are not converged (the fast mode of the approach needs "
        "dt < ~7e-6 s) and are kept in table2.md only "
        "beside the converged ones.", ""]
    L += ["| claim | paper figures | verdict |", "|---|---|---|"]
    L += [f"| {c['id']}: {c['claim']} | {c['figures']} | **{c['verdict']}** |" for c in claims]
    L.append("")
    for c in claims:
        L += [f"## {c['id']}: {c['claim']}", "", f"Paper: Figures {c['figures']}. Verdict: **{c['verdict']}**.", ""]
        L += [f"- {e}" for e in c["evidence"]]
        if c["note"]:
            L += ["", c["note"]]
        L.append("")
    L += ["# Why", ""]
    for m in mech:
        L += [f"## {m['id']}: {m['title']}", "", m["text"], ""] + [f"- {e}" for e in m["evidence"]] + [""]
    return "\n".join(L)
