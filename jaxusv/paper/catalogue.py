"""The figure set of a reproduction: file name -> description (:data:`FIGURES`, also in
DIR/README.md) and how each is drawn from the calm and waves runs (:func:`make_figures`)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import io
from ..model.vessel import theta_true
from . import figures as plots
from .figures import PAPER_SNAPSHOTS, PAPER_ZOOMS
from .mechanisms import switching_equilibrium
from .scenarios import MODE_LABEL
from .segments import BAND

_SNAPSHOTS = ", ".join(f"{t:g}" for t in PAPER_SNAPSHOTS)

FIGURES = {
    "fig04_calm_rc_trajectory.png": "Figure 4: RC, calm: whole path with the region's boundary lines and centre path, "
                                    "zooms x = " + ", ".join(f"{a:g}..{b:g}" for a, b in PAPER_ZOOMS)
                                    + " m with region circles and ship positions.",
    "fig05_calm_nttc_trajectory.png": "Figure 5: the same for NTTC.",
    "fig06_calm_yaw.png": "Figure 6: yaw ψ against the desired-yaw band ψ0 ± R_yaw, RC (top) and NTTC (bottom).",
    "fig07_calm_error_x.png": "Figure 7: x error δx, RC and NTTC, with ±R_p.",
    "fig08_calm_error_y.png": "Figure 8: y error δy, RC and NTTC, with ±R_p.",
    "fig09_calm_error_yaw.png": f"Figure 9: yaw error δψ, RC and NTTC, with ±R_yaw and the {BAND:g} boundary band.",
    "fig10_calm_velocities.png": "Figure 10: u, v, r of RC and NTTC.",
    "fig11_calm_rc_inputs.png": "Figure 11: τu, τv, τr of RC (calm) with the saturation limits.",
    "fig12_calm_nttc_inputs.png": "Figure 12: the same for NTTC.",
    "fig13_waves_rc_trajectory.png": f"Figure 13: RC under waves: path, region circle and ship at t = {_SNAPSHOTS} s.",
    "fig14_waves_rc_errors.png": "Figure 14: RC under waves: δx, δy, |δp| and δψ with their bounds.",
    "fig15_waves_rc_inputs.png": "Figure 15: RC under waves: inputs.",
    "fig16_waves_nttc_trajectory.png": "Figure 16: NTTC under waves: path, circle and ship snapshots.",
    "fig17_waves_nttc_errors.png": "Figure 17: NTTC under waves: pose errors.",
    "fig18_waves_nttc_inputs.png": "Figure 18: NTTC under waves: inputs.",
    "extra_waves_relative_position.png": "Extra: δy against δx under waves (t ≥ 30 s) for RC, NTTC and NTTC with "
                                         "2 × K_s, with the circle and NTTC's switching boxes ln(1+ω)/K_s (claims M1).",
    "extra_waves_yaw_error.png": "Extra: yaw error δψ under waves, RC and NTTC, zoomed on −R_yaw where both rest "
                                 "(NTTC just outside; claims M3).",
    "extra_calm_estimates.png": "Extra: the adaptive estimates θ̂(t) in the calm scenario against the true values (claims M2).",
    "extra_calm_distance.png": "Extra: distance |δp| from the region centre and |δψ| against their bounds and the "
                               f"{BAND:g} boundary band, RC and NTTC, calm.",
}
GALLERY = ("fig05_calm_nttc_trajectory.png", "fig09_calm_error_yaw.png", "fig17_waves_nttc_errors.png",
           "extra_waves_relative_position.png")


def mode_note(task: dict) -> str:
    """A run's integration mode and convergence status, e.g. "continuous, fixed step RK4 5 ms: not converged"."""
    return f"{MODE_LABEL[task['mode']]}: {task['status']['status']}"


def _input_note(task: dict) -> str:
    """The line under an input figure's title: integration mode, convergence and recording interval."""
    c = task["result"].config
    rec = c.simulation.record_every * c.simulation.dt
    return (f"{mode_note(task)}; plotted every {rec:g} s "
            f"(switching between samples shows in the total variation, table2.md)")


def make_figures(calm: dict, waves: dict, out: Path, dpi: int = 110, only=None) -> list:
    """Write every figure of :data:`FIGURES` (or those in ``only``) as PNG into ``out``; the paths."""
    cr, cn = calm["rc"]["result"], calm["nttc"]["result"]
    wr, wn = waves["rc"]["result"], waves["nttc"]["result"]
    cm, wm = f"\n[{mode_note(calm['nttc'])}]", f"\n[{mode_note(waves['nttc'])}]"  # on a line of its own
    both_c = {"RC": cr, "NTTC": cn}
    ryaw_deg = math.degrees(wr.config.region.yaw_bound)
    figs = {
        "fig04_calm_rc_trajectory.png": lambda: plots.trajectory_zooms(cr, "RC", title="Figure 4 analogue: RC, calm scenario" + cm),
        "fig05_calm_nttc_trajectory.png": lambda: plots.trajectory_zooms(cn, "NTTC", title="Figure 5 analogue: NTTC, calm scenario" + cm),
        "fig06_calm_yaw.png": lambda: plots.yaw(both_c, title="Figure 6 analogue: yaw and desired-yaw band (calm)" + cm),
        "fig07_calm_error_x.png": lambda: plots.error(both_c, 0, title="Figure 7 analogue: x error (calm; start clipped)" + cm),
        "fig08_calm_error_y.png": lambda: plots.error(both_c, 1, title="Figure 8 analogue: y error (calm; start clipped)" + cm),
        "fig09_calm_error_yaw.png": lambda: plots.error(both_c, 2, title="Figure 9 analogue: yaw error (calm; start clipped)" + cm),
        "fig10_calm_velocities.png": lambda: plots.velocities(both_c, title="Figure 10 analogue: velocities (calm)" + cm),
        "fig11_calm_rc_inputs.png": lambda: plots.inputs(cr, "RC", "Figure 11 analogue: RC inputs (calm)", _input_note(calm["rc"])),
        "fig12_calm_nttc_inputs.png": lambda: plots.inputs(cn, "NTTC", "Figure 12 analogue: NTTC inputs (calm)", _input_note(calm["nttc"])),
        "fig13_waves_rc_trajectory.png": lambda: plots.trajectory_snapshots(
            wr, "RC", title=f"Figure 13 analogue: RC under waves, region circle and ship (triangle ×2) at {_SNAPSHOTS} s" + wm),
        "fig14_waves_rc_errors.png": lambda: plots.pose_errors(wr, "RC", "Figure 14 analogue: RC pose errors under waves" + wm),
        "fig15_waves_rc_inputs.png": lambda: plots.inputs(wr, "RC", "Figure 15 analogue: RC inputs under waves", _input_note(waves["rc"])),
        "fig16_waves_nttc_trajectory.png": lambda: plots.trajectory_snapshots(
            wn, "NTTC", title=f"Figure 16 analogue: NTTC under waves, region circle and ship (triangle ×2) at {_SNAPSHOTS} s" + wm),
        "fig17_waves_nttc_errors.png": lambda: plots.pose_errors(wn, "NTTC", "Figure 17 analogue: NTTC pose errors under waves" + wm),
        "fig18_waves_nttc_inputs.png": lambda: plots.inputs(wn, "NTTC", "Figure 18 analogue: NTTC inputs under waves", _input_note(waves["nttc"])),
        "extra_waves_relative_position.png": lambda: _relative_figure(waves),
        "extra_waves_yaw_error.png": lambda: plots.error(
            {"RC": wr, "NTTC": wn}, 2, ylim=(-ryaw_deg - 0.25, -ryaw_deg + 0.75), xlim=(20.0, wr.config.simulation.t_final),
            title="Yaw error under waves (seed 0), zoom on the lower bound −R_yaw" + wm),
        "extra_calm_distance.png": lambda: plots.pose_errors(both_c, rows=("dp", "dpsi"),
                                                             title="Calm: distance from the centre and yaw error" + cm),
        "extra_calm_estimates.png": lambda: plots.estimates(both_c, np.asarray(theta_true(cr.config.vessel.params())),
                                                            "Adaptive estimates θ̂ (calm), true values dotted" + cm),
    }
    written = []
    out = io.make_dir(out)
    for name, make in figs.items():
        if only is not None and name not in only:
            continue
        fig = make()
        io.atomic_write(out / name, lambda f: fig.savefig(f, format="png", dpi=dpi))
        written.append(out / name)
    return written


def _relative_figure(waves: dict):
    """Position relative to the centre under waves, with NTTC's switching boxes (M1)."""
    wr, wn = waves["rc"]["result"], waves["nttc"]["result"]
    runs = {"RC": wr, "NTTC": wn}
    boxes = {}
    for label, res in (("NTTC", wn), ("NTTC 2×K_s", waves["nttc"].get("ks2x"))):
        if res is None:
            continue
        runs[label] = res
        b = switching_equilibrium(res.config)
        boxes[label] = (b[0], b[1])
    return plots.relative_position(runs, boxes, t_from=30.0,
                                   title="Under waves, t ≥ 30 s: ship position relative to the region centre"
                                   + f"\n[{mode_note(waves['nttc'])}]")
