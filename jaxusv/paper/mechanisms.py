"""Why the claims come out as they do (M1-M5): each explanation with the numbers behind
it, and the closed-form quantities it quotes (switching equilibrium, wave-force standard
deviation, crests and jump of the paper's trajectory)."""
from __future__ import annotations

import math

import numpy as np

from ..config import Config
from ..model import stability
from ..model.vessel import theta_true
from ..model.waves import WaveParams, stationary_variance
from .fmt import pm, vec
from .scenarios import LAWS, MODE_LABEL, MODES, alternatives
from .segments import BAND


def switching_equilibrium(cfg: Config) -> np.ndarray:
    """|δη_i| = ln(1 + ω_i) / K_si (3,): where NTTC's switching term (Eq. 15) changes sign."""
    c = cfg.controller
    return np.log1p(np.asarray(c.omega)) / np.asarray(c.ks_resolved(cfg.region))


def wave_force_std(cfg: Config) -> float:
    """Stationary standard deviation of the wave force of one DOF (N)."""
    w = cfg.waves
    return math.sqrt(stationary_variance(WaveParams(w.sigma, w.lambda_, w.omega0, w.intensity)))


def crest_times(cfg: Config) -> list:
    """Instants (s) of the sinusoid's crests, w (t - phase_time) = pi/2 + k pi, on the curved part."""
    tr, t_final = cfg.trajectory, cfg.simulation.t_final
    out, k = [], 0
    while (t := tr.phase_time + (math.pi / 2 + k * math.pi) / tr.frequency) <= t_final:
        if t > tr.t_switch:
            out.append(t)
        k += 1
    return out


def centre_jump(cfg: Config) -> float:
    """The jump of y0 = K_r sin(w (t - phase_time)) at t_switch (m; the printed phase_time = 80 s makes it ~93 m)."""
    tr = cfg.trajectory
    return tr.amplitude * math.sin(tr.frequency * (tr.t_switch - tr.phase_time))


def mechanisms(calm: dict, waves: dict, sj: dict, cfg_w: Config) -> list:
    """Explanations with the numbers behind them (M1-M5), sorted by id."""
    cfg_c = calm["nttc"]["result"].config
    out = [_m1(sj, cfg_w), _m2(calm, cfg_c), _m3(waves, cfg_w), _m5(sj, cfg_w), _m4(calm, cfg_c)]
    return sorted(out, key=lambda m: m["id"])


def _m1(sj: dict, cfg_w: Config) -> dict:
    reg = cfg_w.region
    nt = sj["waves"]["continuous_rk4"]["nttc"]  # the final position converges at 5 ms (table2.md)
    rows = []
    for key in ("baseline", "ks_2x", "ks_example", "sigma3_005R", "sigma3_05R"):
        if key not in nt:
            continue
        alt = next(a for a in alternatives(cfg_w) if a.key == key)
        c = cfg_w.updated(alt.changes) if alt.changes else cfg_w
        ks = np.asarray(c.controller.ks_resolved(c.region))
        pred = switching_equilibrium(c)
        meas = nt[key]["final_abs_delta_eta"]["mean"]
        rows.append(f"{alt.label}: K_s = {vec(ks)}; predicted |δx|, |δy|, |δψ| = {pred[0]:.3f} m, {pred[1]:.3f} m, "
                    f"{math.degrees(pred[2]):.2f}° (corner distance {np.hypot(pred[0], pred[1]):.2f} m vs R_p = "
                    f"{reg.radius:g} m); measured mean |final δ| = {meas[0]:.3f} m, {meas[1]:.3f} m, "
                    f"{math.degrees(meas[2]):.2f}°, final |δp| = {pm(nt[key]['final_distance'])} m, "
                    f"in-region fraction {pm(nt[key]['in_region_fraction'])}")
    eq, R = switching_equilibrium(cfg_w), reg.radius
    return {"id": "M1", "title": "NTTC's switching term has its equilibrium at |δη_i| = ln(1+ω_i)/K_si, per component",
            "text": ("Eq. 15 adds −Jᵀ(exp(|K_s δη|) − 1 − ω) sgn(δη). For |δη_i| < ln(1+ω_i)/K_si the bracket is "
                     "negative, so the term pushes component i *away* from the centre; beyond it, towards it. "
                     "Inside the region nothing else acts on the position (Ξ_e = 0), so each component settles at "
                     f"ln(1+ω_i)/K_si. With K_s at its lower bound ln(1+ω_i)/(R_i − σ_i) that is "
                     f"R_i − σ_i = {eq[0]:.1f} m, {eq[1]:.1f} m and "
                     f"{math.degrees(eq[2]):.1f}°: the paper's Eq. 27 treats the region as the box [−R, R]³, but the "
                     f"position region is a circle, and the box corner ({eq[0]:.1f}, {eq[1]:.1f}) lies "
                     f"{np.hypot(eq[0], eq[1]):.2f} m from the centre, outside the {R:g} m circle, so the ship rests "
                     "where the outward switching force balances the region potential, a few mm outside the "
                     f"circle (in-region fraction ≈ 0). The yaw equilibrium, {eq[2] / reg.yaw_bound:.2f} R_yaw, is "
                     f"itself inside the {BAND:g} boundary band. A K_s large enough that sqrt(2)·ln(1+ω)/K_s < "
                     f"{BAND:g} R_p (e.g. 2 × bound) puts the ship inside, at the predicted box corner."),
            "evidence": ["measured: the fixed-step (RK4 5 ms) Monte Carlo of sensitivity.md; its RMS inputs are not "
                         "converged (fixed steps do not resolve the approach's fast mode), but the final position moves "
                         "by under 1 mm per halving of dt (table2.md)"]
            + rows}


def _m2(calm: dict, cfg_c: Config) -> dict:
    th = {}
    for law in LAWS:
        res = calm[law]["result"]
        t, theta = res.record["t"][0], res.record["theta_hat"][0]
        k10 = int(np.argmin(np.abs(t - 10.0)))
        th[law] = (theta[k10], theta[-1], t[-1])
    true = np.asarray(theta_true(cfg_c.vessel.params()))
    d0 = float(np.hypot(*calm["nttc"]["result"].record["delta_eta"][0][0, :2]))
    tr = cfg_c.trajectory
    return {"id": "M2", "title": "Adaptive estimates drift far from the true parameters",
            "text": ("While the ship is far outside the region, Ξ_e grows like f·δ (quartic potential), so "
                     f"ν_re = −ε Jᵀ Ξ_e is of order 1e4-1e5 m/s at t = 0 ({d0:.0f} m away) and 1e7 m/s after the "
                     f"{centre_jump(cfg_c):.0f} m jump of the calm trajectory at t = {tr.t_switch:g} s. The "
                     "saturated input cannot follow, r_e stays huge, and the update law θ̂' = −Γ Φᵀ r_e integrates "
                     "it: θ̂ leaves the true values within seconds and never returns (no projection). After the jump, "
                     "Y_|r|v's estimate is about −1e7, which turns the sway feed-forward Φθ̂ into a relay: τ_v "
                     f"switches between ±{cfg_c.controller.tau_max[1]:g} N whenever r v_re ≠ 0, even deep inside the "
                     "region (Figures 11-12)."),
            "evidence": [f"true θ = {vec(true)}"] + [
                f"{law.upper()} calm: θ̂(10 s) = {vec(a)}; θ̂({tf:g} s) = {vec(b)}" for law, (a, b, tf) in th.items()]}


def _m3(waves: dict, cfg_w: Config) -> dict:
    ctl, reg = cfg_w.controller, cfg_w.region
    ks3 = float(ctl.ks_resolved(reg)[2])
    final_dpsi = {law: math.degrees(waves[law]["result"].metrics["final_delta_eta"][0][2]) for law in LAWS}
    return {"id": "M3", "title": "Yaw rests on a bound on the straight line",
            "text": ("Inside the yaw band RC has no yaw feedback and NTTC's switching term pushes outwards; "
                     "LOS guidance makes the off-centre ship crab, and the remaining yaw-moment mismatch drives "
                     f"δψ to the bound where the yaw potential (k_p3 = {ctl.kp[2]:g}) balances it: |δψ| ends within a "
                     "fraction of a per cent of R_yaw. For NTTC the switching term pushes outwards up to "
                     "R_yaw − σ_3 and inwards beyond, but between R_yaw − σ_3 and R_yaw its inward moment is "
                     "tiny (at most exp(K_s3 R_yaw) − 1 − ω_3), smaller than the residual, so δψ ends on, in fact "
                     "a hair outside, −R_yaw."),
            "evidence": [f"waves seed {cfg_w.simulation.seed} final δψ: RC {final_dpsi['rc']:.4f}°, "
                         f"NTTC {final_dpsi['nttc']:.4f}° (R_yaw = {math.degrees(reg.yaw_bound):.4f}°)",
                         f"NTTC's largest inward switching yaw moment inside the band: exp(K_s3 R_yaw) − 1 − ω_3 = "
                         f"{math.expm1(ks3 * reg.yaw_bound) - ctl.omega[2]:.4f} N m (K_s3 = {ks3:.4g} 1/rad)"]}


def _m5(sj: dict, cfg_w: Config) -> dict:
    m_ii = np.asarray(stability.inertias(cfg_w.vessel.params()))
    T = float(MODES["sampled"]["controller.period"])
    pole = 1.0 - np.asarray(cfg_w.controller.beta) * T / m_ii
    tvs = {mode: {law: laws[law]["baseline"]["tv"]["mean"][2] for law in LAWS} for mode, laws in sj["waves"].items()}
    return {"id": "M5", "title": f"At {1 / T:g} Hz the sampled velocity loops ring at the Nyquist frequency",
            "text": (f"With the law held over T = {T * 1e3:g} ms, the velocity loop m_ii r_e' = −β_i r_e becomes "
                     "r_e[k+1] = (1 − β_i T / m_ii) r_e[k]. For yaw, 1 − β_3 T / m_33 is close to −1 (a sampled loop only "
                     "requires β_i T / m_ii < 2): every kick (a wave impulse, the yaw potential switching on at "
                     "the bound, NTTC's sgn term) rings with alternating sign every sample, decaying slowly. "
                     "The sampled controller's τ_r RMS and total variation are dominated by this ringing, not by "
                     "the waves: they converge in dt (table2.md) but are not comparable to the paper's "
                     "continuous-time Table 2."),
            "evidence": [f"discrete velocity-loop poles 1 − β_i T / m_ii (u, v, r): {vec(pole, '{:.3f}')}"]
            + [f"waves baseline, {MODE_LABEL[mode]}: total variation of τ_r RC {tvs[mode]['rc']:.0f}, "
               f"NTTC {tvs[mode]['nttc']:.0f} N m/s" for mode in tvs]}


def _m4(calm: dict, cfg_c: Config) -> dict:
    tr = cfg_c.trajectory
    tangent = math.degrees(math.atan2(tr.amplitude * tr.frequency, tr.speed))  # psi0 at t_switch with phase_time = t_switch
    frac = {law: calm[law]["result"].metrics["in_region_fraction"][0] for law in LAWS}
    return {"id": "M4", "title": f"The printed trajectory jumps at t = {tr.t_switch:g} s",
            "text": (f"y0 = K_r sin(w(t − {tr.phase_time:g})) jumps from 0 to {centre_jump(cfg_c):.0f} m at "
                     f"t = {tr.t_switch:g} s, so both laws leave the region for ~70 s in the calm scenario "
                     f"(Figures 4-9). With phase_time = {tr.t_switch:g} (sensitivity.md, row phase_200) y0 is continuous, but "
                     f"ψ0 still jumps from the LOS angle to the tangent angle ({tangent:.0f}°)."),
            "evidence": [f"calm whole-run in-region fraction: RC {frac['rc']:.3f}, NTTC {frac['nttc']:.3f}"]}
