# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 01 — Reproducing the paper's Section 4
#
# The two scenarios of the paper (docs/MODEL.md §3 calm: a 2000 s line-then-sinusoid region trajectory; §6
# waves: a 200 s straight line under second-order waves), run with the RC and NTTC laws through the public
# API (`jaxusv.simulate`, `jaxusv.paper.figures`, the scenario definitions of `jaxusv.paper`).  The figures are
# analogues of the paper's Figures 4–18; `jaxusv reproduce --out DIR` writes all of them plus Table 2 with a
# Monte Carlo, the claims and the sensitivity study.
#
# **Size parameter**: `JAXUSV_NB_SIZE=small` (CI) shortens the horizons; the default `full` uses the paper's.
#
# **Integration modes** are named explicitly (`reproduce.MODES`), never left to the config's default: the calm
# runs use fixed 5 ms RK4 steps (a converged 2000 s calm run is not affordable), and their input metrics are
# *not converged* (docs/MODEL.md R15); the waves runs are converged (error-controlled Dormand–Prince 5(4)) in
# the `full` size and fixed-step in `small`, to keep CI short. Every run prints its convergence status.

# %%
import jax

import jaxusv.xla_flags

jaxusv.xla_flags.apply()  # the rollout's fast XLA CPU options, before the first JAX computation
jax.config.update("jax_enable_x64", True)  # float64, the default precision

import io
import math
import os

import numpy as np
from IPython.display import Image, Markdown, display

import jaxusv
from jaxusv.paper import figures as plots
from jaxusv.paper import mechanisms
from jaxusv import paper as reproduce
from jaxusv.model.vessel import theta_true

SIZE = os.environ.get("JAXUSV_NB_SIZE", "full")
size = reproduce.FULL if SIZE == "full" else reproduce.Size("small", 260.0, 40.0, 4, 4, 1, 4)
CALM_MODE = reproduce.FIGURE_MODES["calm"]
WAVES_MODE = reproduce.FIGURE_MODES["waves"] if SIZE == "full" else "continuous_rk4"
print(f"size = {SIZE}: calm {size.calm_t_final:g} s ({reproduce.MODE_LABEL[CALM_MODE]}), "
      f"waves {size.waves_t_final:g} s ({reproduce.MODE_LABEL[WAVES_MODE]})")


def show(fig, dpi=80):
    """Display a matplotlib Figure (jaxusv.paper.figures builds them without pyplot)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    display(Image(buf.getvalue()))


# %% [markdown]
# ## Calm scenario (Figures 4–12)
#
# `reproduce.scenario` returns the validated `Config` (identical to `sweeps/paper_calm.toml` but for a finer
# recording interval).  Each run takes a few seconds after compilation.

# %%
calm = {law: jaxusv.simulate(reproduce.scenario("calm", law, CALM_MODE, size=size)) for law in ("rc", "nttc")}
for law, res in calm.items():
    m = res.metrics
    print(f"{law.upper():4s} RMS tau = {np.round(m['rms_tau'][0], 3)}, in-region fraction "
          f"{m['in_region_fraction'][0]:.3f}, wall {res.wall_time_s:.1f} s; input metrics "
          f"{reproduce.run_status(res)['status']} ({reproduce.MODE_LABEL[CALM_MODE]})")

# %%
show(plots.trajectory_zooms(calm["rc"], "RC", title="Figure 4 analogue: RC, calm"))

# %%
show(plots.trajectory_zooms(calm["nttc"], "NTTC", title="Figure 5 analogue: NTTC, calm"))

# %% [markdown]
# The centre of the region jumps at `t_switch`: the paper prints `y0 = K_r sin(w (t - phase_time))` for
# t > t_switch with phase_time ≠ t_switch (R3).  Both laws leave the region and come back on the curve.

# %%
tr = calm["rc"].config.trajectory
print(f"y0 jumps by {mechanisms.centre_jump(calm['rc'].config):.1f} m at t = {tr.t_switch:g} s "
      f"(phase_time = {tr.phase_time:g} s)")
both = {"RC": calm["rc"], "NTTC": calm["nttc"]}
show(plots.yaw(both, title="Figure 6 analogue: yaw and desired-yaw band"))
for c in range(3):
    show(plots.error(both, c, title=f"Figure {7 + c} analogue"))

# %%
show(plots.velocities(both, title="Figure 10 analogue"))
show(plots.inputs(calm["rc"], "RC", "Figure 11 analogue: RC inputs"))
show(plots.inputs(calm["nttc"], "NTTC", "Figure 12 analogue: NTTC inputs"))

# %% [markdown]
# ### Where does the ship sit inside the region?
#
# `reproduce.segment_stats` counts, on the recorded samples of a time window, how often the ship is inside
# and how often it is in the boundary band (|δp| ≥ BAND R_p or |δψ| ≥ BAND R_yaw, `reproduce.BAND` = 0.95).

# %%
rows = ["| law | window | inside | boundary band | mean \\|δp\\|/R_p | mean \\|δψ\\|/R_yaw |", "|---|---|---|---|---|---|"]
for law, res in calm.items():
    s = plots.series(res)
    for name, key in (("line", "calm_line"), ("curve", "calm_curve")):
        t0, t1 = reproduce.SEGMENTS[key]
        st = reproduce.segment_stats(s, t0, t1)
        if "inside" in st:
            rows.append(f"| {law.upper()} | {name} | {st['inside']:.2f} | {st['boundary']:.2f} | "
                        f"{st['mean_dp_over_R']:.2f} | {st['mean_abs_dpsi_over_Ryaw']:.2f} |")
display(Markdown("\n".join(rows)))

# %% [markdown]
# ## Waves (Figures 13–18, Table 2)

# %%
waves = {law: jaxusv.simulate(reproduce.scenario("waves", law, WAVES_MODE, size=size)) for law in ("rc", "nttc")}
for law, res in waves.items():
    show(plots.trajectory_snapshots(res, law.upper()))
    show(plots.pose_errors(res, law.upper()))
    show(plots.inputs(res, law.upper()))

# %%
# %% [markdown]
# Table 2 compares RMS inputs, which depend on how the run was integrated: in continuous mode fixed 5 ms RK4
# steps do not resolve the fast, saturation-bounded mode of the approach (R15) and overstate τv and τr by tens
# of per cent. Only converged values (the `full` size here, or `jaxusv reproduce`) are the model's numbers.

# %%
rows = ["| law | source | mode | τu [N] | τv [N] | τr [N m] | input metrics |", "|---|---|---|---|---|---|---|"]
for law, res in waves.items():
    rows.append(f"| {law.upper()} | paper | | " + " | ".join(f"{x:.2f}" for x in reproduce.PAPER_TABLE2[law]) + " | |")
    rows.append(f"| {law.upper()} | this run (seed 0, {size.waves_t_final:g} s) | {reproduce.MODE_LABEL[WAVES_MODE]} | "
                + " | ".join(f"{x:.2f}" for x in res.metrics["rms_tau"][0]) + f" | {reproduce.run_status(res)['status']} |")
display(Markdown("\n".join(rows)))

# %% [markdown]
# ## Why NTTC does not sit inside: the switching term's equilibrium
#
# NTTC's switching term `-Jᵀ (exp(|K_s δη|) - 1 - ω) sgn(δη)` pushes each component of δη *away* from zero
# while `|δη_i| < ln(1 + ω_i) / K_si` and towards it beyond.  With `K_s` at its lower bound (R7) that
# point is `R_i - σ_i` per position component, and that box corner lies outside the position circle.
# Doubling `K_s` halves it, inside (the numbers are printed below).

# %%
base = reproduce.scenario("waves", "nttc", WAVES_MODE, size=size)
kb = base.controller.ks_bound(base.region)
ks2 = jaxusv.simulate(base, changes={"controller.ks": [2 * k for k in kb]})
runs = {"RC": waves["rc"], "NTTC": waves["nttc"], "NTTC 2×K_s": ks2}
boxes = {label: tuple(reproduce.switching_equilibrium(r.config)[:2]) for label, r in (("NTTC", waves["nttc"]), ("NTTC 2×K_s", ks2))}
for label, (bx, by) in boxes.items():
    print(f"{label}: box corner ({bx:.3f}, {by:.3f}) m, {math.hypot(bx, by):.2f} m from the centre; "
          f"R_p = {base.region.radius:g} m")
show(plots.relative_position(runs, boxes, t_from=min(30.0, size.waves_t_final / 2)), dpi=70)
for label, r in runs.items():
    d = r.metrics["final_delta_eta"][0]
    print(f"{label:11s} final |δx|, |δy| = {abs(d[0]):.3f}, {abs(d[1]):.3f} m; in-region fraction "
          f"{r.metrics['in_region_fraction'][0]:.3f}")

# %% [markdown]
# ## Adaptive estimates
#
# While the ship is far from the region the reference velocity `ν_re = -ε Jᵀ Ξ_e` is huge, the saturated
# input cannot follow, and the update law integrates the large error: θ̂ drifts far from the true values.

# %%
theta = np.asarray(theta_true(calm["rc"].config.vessel.params()))
show(plots.estimates(both, theta), dpi=70)
