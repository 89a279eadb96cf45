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
# # 03 — Gains: a Monte Carlo over a gain grid, then gradient tuning
#
# The paper leaves `K_s` open (R7 in docs/MODEL.md: any `K_si ≥ ln(1+ω_i)/(R_i − σ_i)`).  Its value decides whether NTTC
# keeps the ship inside the region (claims.md, M1): the switching term's per-component equilibrium is
# `|δη_i| = ln(1+ω_i)/K_si`, so the position corner lies inside the circle only when
# `√2 · ln(1+ω)/K_s < R_p`.  Part 1 sweeps `K_s` with `jaxusv.montecarlo` (a `[montecarlo.grid]`); part 2
# tunes `β, ε, K_s` by gradients of the closed-loop cost with `jaxusv.tuning` (sampled controller, where the
# input metrics converge in dt, R13).
#
# **Size parameter**: `JAXUSV_NB_SIZE=small` (CI) uses short horizons, few seeds and two iterations.

# %%
import jax

import jaxusv.xla_flags

jaxusv.xla_flags.apply()  # the rollout's fast XLA CPU options, before the first JAX computation
jax.config.update("jax_enable_x64", True)  # float64, the default precision

import copy
import io
import math
import os
from pathlib import Path

import numpy as np
from IPython.display import Image, Markdown, display
from matplotlib.figure import Figure

from jaxusv import load_config

from jaxusv import montecarlo

from jaxusv import paper as reproduce

SIZE = os.environ.get("JAXUSV_NB_SIZE", "full")
OUT = Path(os.environ.get("JAXUSV_NB_OUT", "out")) / "03_gain_tuning"
small = SIZE != "full"
T_FINAL = 40.0 if small else 200.0
SEEDS = 4 if small else 128
size = reproduce.Size(SIZE, 400.0, T_FINAL, SEEDS, SEEDS, 1, 8 if small else 64)


def show(fig, dpi=80):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    display(Image(buf.getvalue()))


# %% [markdown]
# ## 1. Monte Carlo over a `K_s` grid (NTTC, waves)

# %%
base = reproduce.scenario("waves", "nttc", "continuous_rk4", size=size)
kb = np.asarray(base.controller.ks_bound(base.region))
factors = [1.0, 1.25, 1.5, 2.0, 3.0] if not small else [1.0, 2.0]
raw = copy.deepcopy(dict(base.raw))
# mode "continuous_rk4": fixed 5 ms steps, cheap, and the K_s trend is visible; the continuous law's
# input metrics are then not converged (docs/MODEL.md R15), the converged (adaptive) grid costs ~100x more
raw["montecarlo"] = {"seeds": SEEDS, "laws": ["nttc"], "lane": size.lane,
                     "grid": {"ks": [list(f * kb) for f in factors]}}
grid = montecarlo.run(load_config(raw), OUT / "ks_grid", force=True)

rows = ["| K_s / bound | predicted corner \\|δp\\| [m] | in-region fraction | boundary fraction | final \\|δp\\| [m] | RMS τv [N] | RMS τr [N m] |",
        "|---|---|---|---|---|---|---|"]
summary = []
for g, f in zip(grid.groups(law="nttc"), factors):
    m = grid.metrics["nttc"]
    fd = m["final_delta_eta"][g["gain_set"]].reshape(-1, 3)
    corner = math.sqrt(2) * math.log1p(0.5) / (f * kb[0])
    st = g["metrics"]
    summary.append((f, st["in_region_fraction"]["mean"], np.hypot(fd[:, 0], fd[:, 1]).mean()))
    rows.append(f"| {f:g} | {corner:.2f} | {st['in_region_fraction']['mean']:.3f} | "
                f"{st['boundary_fraction']['mean']:.3f} | {summary[-1][2]:.3f} | "
                f"{st['rms_tau']['mean'][1]:.3f} | {st['rms_tau']['mean'][2]:.3f} |")
display(Markdown("\n".join(rows)))

# %%
fig = Figure(figsize=(7, 3.4), layout="constrained")
ax = fig.add_subplot()
f, irf, dist = map(np.asarray, zip(*summary))
ax.plot(f, dist, "o-", label="final |δp| (MC mean)")
ax.plot(f, math.sqrt(2) * math.log1p(0.5) / (f * kb[0]), "k--", label="√2 ln(1+ω)/K_s (switching corner)")
ax.axhline(base.region.radius, color="tab:red", lw=1, label="R_p")
ax.set_xlabel("K_s / R7 lower bound")
ax.set_ylabel("distance from the centre [m]")
ax2 = ax.twinx()
ax2.plot(f, irf, "s:", color="tab:green", label="in-region fraction")
ax2.set_ylabel("in-region fraction")
ax.legend(loc="upper right", fontsize=9)
ax2.legend(loc="center right", fontsize=9)
show(fig)

# %% [markdown]
# ## 2. Gradient tuning (`jaxusv.tuning`)
#
# Cost per trajectory: `Σ_i w_i (RMS τ_i / τ_max,i)² + λ_region · mean P(δη)`, averaged over fresh wave seeds
# and perturbed vessels each iteration; gains are `g = a·exp(z)` with `z` projected onto the feasible box
# (R7 bound for `K_s`, R12/R13 stability for `β`, the reference-speed barrier for `ε`: docs/TUNING.md).
# The default `mode = "auto"` differentiates through the rollout and falls back to central differences for an
# iteration whose pathwise gradient fails the explosion test; `history.json`-style records say which estimator
# each iteration used.  Then tuned and initial gains are compared on held-out trajectories (paired), with the
# region-keeping metrics beside the cost.

# %%
from jaxusv import tuning  # noqa: E402

traw = copy.deepcopy(dict(reproduce.scenario("waves", "nttc", "sampled", size=size).raw))
traw["tuning"] = {"free": ["eps", "ks"], "iterations": 2 if small else 20,
                  "seeds_per_iteration": 2 if small else 8, "horizon": 10.0 if small else 60.0,
                  "eval_trajectories": 4 if small else 64, "eval_horizon": 10.0 if small else T_FINAL,
                  "random_search": False}
tcfg = load_config(traw)
pb = tuning.problem(tcfg)
print(*pb.notes, sep="\n")
result = tuning.optimise(pb)
print("status:", result.status, f"({result.wall_s:.1f} s)")
for rec in result.history:
    print(f"iteration {rec['iteration']}: cost {rec['cost']:.5f} (input {rec['input']:.5f}, region {rec['region']:.4g}), "
          f"|grad| {rec['grad_norm']:.3g} ({rec['estimator']}{', ' + rec['fallback_reason'] if rec['fallback_reason'] else ''})")
print("tuned gains:", {k: np.round(v, 4).tolist() for k, v in result.gains.items()})

# %%
ev = tuning.held_out(pb, {"initial": pb.space.z0, "tuned": result.z})
rows = ["| gains | cost | input term | region term | in-region after entry | left after entry | first entry [s] |",
        "|---|---|---|---|---|---|---|"]
for name, s in ev["summary"].items():
    rows.append(f"| {name} | {s['cost']:.5f} | {s['input']:.5f} | {s['region']:.4g} | {s['keep']:.3f} | "
                f"{s['leave_probability']:.2f} | {s['first_entry_time']:.3g} |")
p = ev["paired"]["tuned"]["cost"]
rows.append(f"\nPaired change of the cost on {ev['n']} held-out trajectories: {p['pct']:+.1f} % "
            f"(95 % CI {p['pct_ci95'][0]:+.1f} … {p['pct_ci95'][1]:+.1f} %).")
display(Markdown("\n".join(rows)))
print(tuning.gains_fragment(result.gains, "tuned gains (paste into a run definition)"))
