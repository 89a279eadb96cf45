"""The paper's scenarios (docs/MODEL.md §3 calm, §6 waves), the sizes of a reproduction,
and the alternative resolutions of the paper's gaps that sensitivity.md measures."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

from .. import examples
from ..config import Config, load_config
from .fmt import vec

LAWS = ("rc", "nttc")
#: Table 2 of the paper: RMS of [tau_u N, tau_v N, tau_r N m] (waves, 200 s, straight line).
PAPER_TABLE2 = {"rc": (6.41, 3.71, 1.26), "nttc": (4.65, 3.45, 1.14)}
#: Integration modes of Table 2, each named explicitly (never the config's default): the
#: paper's continuous law integrated to convergence by the error-controlled pair, the same law
#: with fixed 5 ms RK4 steps (which do not resolve the approach's fast mode, docs/MODEL.md §7),
#: and the law sampled at 200 Hz (a zero-order hold, RK4 of the held law at 5 ms).
MODES = {"converged": {"controller.sampling": "continuous", "simulation.integrator": "adaptive"},
         "continuous_rk4": {"controller.sampling": "continuous", "simulation.integrator": "rk4"},
         "sampled": {"controller.sampling": "sampled", "controller.period": 0.005, "simulation.integrator": "rk4"}}
MODE_LABEL = {"converged": "continuous, adaptive Dormand–Prince 5(4)",
              "continuous_rk4": "continuous, fixed step RK4 5 ms",
              "sampled": f"sampled {1 / MODES['sampled']['controller.period']:g} Hz (ZOH), RK4 5 ms"}
#: The modes with a step-size study (the continuous one with the adaptive run as its
#: reference where ``Size.study_adaptive``); the converged mode's single seed is its waves
#: figure run.
STUDY_MODES = ("continuous_rk4", "sampled")
#: The modes whose Monte Carlo also runs the waves alternatives of sensitivity.md (the
#: converged mode costs ~100x a 5 ms run: its Table 2 columns only).
SENSITIVITY_MODES = ("continuous_rk4", "sampled")
#: The integration mode of the figure runs: converged under waves (200 s, ~30 s a run); the
#: calm runs (2000 s) stay on fixed 5 ms steps, for the reason in CALM_MODE_WHY.
FIGURE_MODES = {"calm": "continuous_rk4", "waves": "converged"}
CALM_MODE_WHY = ("converged, the calm run is not affordable: its first 20 s alone took 1.6 M adaptive steps "
                 "(5 min on a shared 2-core CPU), and the trajectory's jump at t_switch restarts the approach with "
                 "|ν_re| ~ 1e7 m/s")
DOF = ("τu [N]", "τv [N]", "τr [N m]")

#: docs/MODEL.md §3 / §6 scenarios: the shipped sweep file (:mod:`jaxusv.examples`) of each,
#: and the finer recording interval (steps) the figures use.
SCENARIOS = {"calm": ("paper_calm", 20), "waves": ("paper_waves", 4)}
#: Everything computed, pickled so reports can be regenerated (``--rewrite``) without simulating.
CACHE = "tasks.pkl"
#: Settled windows for the segment statistics (s): calm line part, calm curved part, waves.
SEGMENTS = {"calm_line": (50.0, 200.0), "calm_curve": (300.0, math.inf), "waves": (50.0, math.inf)}


@dataclass(frozen=True)
class Size:
    """How much to compute: horizons (s), seeds, step-size levels, Monte Carlo lane width;
    the converged mode's seeds and lane width (it costs ~100x a 5 ms run: the fast mode sets its steps)."""

    name: str
    calm_t_final: float
    waves_t_final: float
    mc_seeds: int
    sensitivity_seeds: int
    levels: int
    lane: int
    converged_seeds: int = 2
    converged_lane: int = 1
    study_adaptive: bool = False  # the continuous study's adaptive reference run (two more compilations)
    converged_tol: Optional[float] = None  # rtol = atol of the converged mode; None: the config's (1e-10)


#: 32 converged seeds: 64 of one law did not finish in 12 min on the shared 2-core CPU (load ~9).
FULL = Size("full", 2000.0, 200.0, 1024, 64, 4, 64, 32, 16, True)
#: --quick: the converged mode at rtol = atol = 1e-8 (RMS tau within 0.4 % of 1e-10's, 2.4x fewer steps).
QUICK = Size("quick", 400.0, 100.0, 8, 8, 2, 8, 2, 1, False, 1e-8)


def scenario(name: str, law: str = "nttc", mode: Optional[str] = None, size: Size = FULL, seed: int = 0,
             changes: Optional[dict] = None) -> Config:
    """The validated config of scenario ``name`` ("calm" or "waves") for one law and mode: its
    sweep file with the horizon of ``size``, wave seed ``seed`` and the finer recording interval;
    ``mode`` (a key of :data:`MODES`) defaults to the scenario's figure mode (:data:`FIGURE_MODES`)."""
    sweep, record_every = SCENARIOS[name]
    mode = mode or FIGURE_MODES[name]
    t_final = size.calm_t_final if name == "calm" else size.waves_t_final
    tol = {"simulation.rtol": size.converged_tol, "simulation.atol": size.converged_tol} \
        if mode == "converged" and size.converged_tol is not None else {}
    cfg = load_config(examples.path(sweep), {"simulation.t_final": t_final, "simulation.seed": seed,
                                             "simulation.record_every": record_every,
                                             "controller.law": law, **MODES[mode], **tol})
    return cfg.updated(changes) if changes else cfg


# Alternative resolutions of the paper's gaps (docs/MODEL.md)

@dataclass(frozen=True)
class Alternative:
    """One changed choice: ``changes`` (dotted keys) applied to ``scenarios`` for ``laws``;
    ``key`` labels its outputs, ``varies`` names the choice it changes."""

    key: str
    varies: str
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
    sigma, traj = base.controller.sigma, base.trajectory
    rel = sigma[0] / base.region.radius  # the position's sigma / R
    nttc_only = "RC has no switching term: identical to the baseline"
    return [
        Alternative("baseline", "—", "docs/MODEL.md defaults (paper preset)", {}),
        Alternative("phase_200", "sinusoid phase", f"trajectory.phase_time = {traj.t_switch:g} (y0 continuous at "
                    f"t = {traj.t_switch:g} s)",
                    {"trajectory.phase_time": traj.t_switch}, ("calm",), note="curved part only"),
        Alternative("yaw_printed", "heading on the curve",
                    f"trajectory.curve_yaw = \"printed\" (ψ0 = w K_r cos(w(t-{traj.phase_time:g})))",
                    {"trajectory.curve_yaw": "printed"}, ("calm",), note="curved part only"),
        Alternative("ks_2x", "switching gain K_s", "controller.ks = 2 × bound = " + vec(2 * k for k in kb),
                    {"controller.ks": [2 * k for k in kb]}, laws=("nttc",), note=nttc_only),
        Alternative("ks_example", "switching gain K_s", "controller.ks = [0.3, 0.3, 8.0] (docs/MODEL.md §9 example)",
                    {"controller.ks": [0.3, 0.3, 8.0]}, laws=("nttc",), note=nttc_only),
        Alternative("sigma3_005R", "yaw margin σ3", f"σ3 = {rel:g} R_yaw = {rel * Ryaw:.5f} rad (position's σ/R)",
                    {"controller.sigma": [*sigma[:2], rel * Ryaw]}, laws=("nttc",), note=nttc_only),
        Alternative("sigma3_05R", "yaw margin σ3", f"σ3 = 0.5 R_yaw = {0.5 * Ryaw:.5f} rad",
                    {"controller.sigma": [*sigma[:2], 0.5 * Ryaw]}, laws=("nttc",), note=nttc_only),
        Alternative("theta_true", "initial θ̂", "initial.theta_hat = \"true\" (the vessel's values)",
                    {"initial.theta_hat": "true"}),
        Alternative("q_dt", "wave intensity q", f"waves.intensity = dt = {base.simulation.dt:g} (MSS-style N(0,1) per step)",
                    {"waves.intensity": base.simulation.dt}, ("waves",)),
        Alternative("q_force_std", "wave intensity q",
                    f"waves.intensity = 1/(λ w0) = {1 / (w.lambda_ * w.omega0):g} (wave-force std = σ_w)",
                    {"waves.intensity": 1.0 / (w.lambda_ * w.omega0)}, ("waves",)),
        Alternative("skjetne2004", "vessel coefficients", "vessel.preset = \"skjetne2004\"", {"vessel.preset": "skjetne2004"}),
    ]
