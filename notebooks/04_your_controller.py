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
# # 04 — Your controller: a PID law, simulated, swept by Monte Carlo, tuned by gradients
#
# A control law is a value: a pure function `fn(params, ctx, t, eta, nu, z) -> (tau, z_dot)` together with
# its parameter pytree and its state pytree (`jaxusv.Law`).  RC and NTTC are two such values.  This notebook
# writes a PID law whose integral of the error is its state, runs it through `jaxusv.simulate`, a Monte Carlo
# grid over `kd` (the controller sampled at 200 Hz, waves on), then tunes `kp` and `kd` with
# `jaxusv.tuning.run` in reverse mode from deliberately poor gains, and compares the held-out cost, RMS inputs
# and in-region fraction before and after, beside RC and NTTC on the same held-out samples.
#
# **Size parameter**: `JAXUSV_NB_SIZE=small` (CI) uses short horizons, few seeds and two iterations.

# %%
import jax

import jaxusv.xla_flags

jaxusv.xla_flags.apply()  # the rollout's fast XLA CPU options, before the first JAX computation
jax.config.update("jax_enable_x64", True)  # float64, the default precision

import copy
import io
import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from IPython.display import Image, Markdown, display
from matplotlib.figure import Figure

import jaxusv
from jaxusv import load_config, montecarlo, stats, tuning

SIZE = os.environ.get("JAXUSV_NB_SIZE", "full")
OUT = Path(os.environ.get("JAXUSV_NB_OUT", "out")) / "04_your_controller"
small = SIZE != "full"
T_FINAL = 20.0 if small else 200.0       # s, simulate, Monte Carlo and held-out evaluation
SEEDS = 4 if small else 32               # Monte Carlo seeds per kd, held-out trajectories


def show(fig, dpi=80):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    display(Image(buf.getvalue()))


# %% [markdown]
# ## 1. A PID law with an integral state
#
# The error is the distance to the region centre `ctx.eta0(t, eta)` in the body frame, `e = J(ψ)ᵀ δη`
# (yaw wrapped).  The law commands `τ = −(k_p e + k_d ν + k_i z)`, saturated at `ctx.tau_max`, and its state
# integrates the error, `ż = e`.  The gains are the law's params, named: they are what `[controller.params]`,
# a Monte Carlo grid and `[tuning] free` refer to.

# %%
def pid(params, ctx, t, eta, nu, z):
    d = eta - ctx.eta0(t, eta)
    c, s = jnp.cos(eta[2]), jnp.sin(eta[2])
    e = jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1], jnp.arctan2(jnp.sin(d[2]), jnp.cos(d[2]))])
    tau = -(params["kp"] * e + params["kd"] * nu + params["ki"] * z)
    return jnp.clip(tau, -ctx.tau_max, ctx.tau_max), e      # tau (3,), z_dot: the state's structure


PID = jaxusv.Law(name="pid", fn=pid,
                 params={"kp": jnp.array([4.0, 4.0, 2.0]), "kd": jnp.array([8.0, 8.0, 2.0]),
                         "ki": jnp.array([0.1, 0.1, 0.05])},
                 state=jnp.zeros(3))

# The Table 2 scenario (straight line, waves, the paper's initial state), the controller sampled at 200 Hz (R13)
base = load_config("tune_nttc_waves", {"simulation.t_final": T_FINAL, "tuning.horizon": min(60.0, T_FINAL)})
raw = copy.deepcopy(dict(base.raw))
raw.pop("tuning")
cfg = load_config(raw)
res = jaxusv.simulate(cfg, law=PID)
print({k: np.round(np.asarray(res.metrics[k])[0], 3).tolist() for k in ("rms_tau", "in_region_fraction")})

rec = {k: v[0] for k, v in res.record.items()}  # one trajectory: (n_samples, k)
fig = Figure(figsize=(9, 3.2))
ax, bx = fig.subplots(1, 2)
ax.plot(rec["eta"][:, 0], rec["eta"][:, 1], label="ship")
ax.set_xlabel("x [m]"), ax.set_ylabel("y [m]"), ax.set_title("PID, waves, sampled at 200 Hz", fontsize=10)
for i, name in enumerate(("τu [N]", "τv [N]", "τr [N m]")):
    bx.plot(rec["t"], rec["tau"][:, i], lw=0.8, label=name)
bx.set_xlabel("t [s]"), bx.legend(fontsize=8)
fig.tight_layout()
show(fig)

# %% [markdown]
# ## 2. A Monte Carlo grid over `kd`
#
# `[montecarlo.grid]` takes the law's param names; the gain sets run batched in the same fixed-lane kernel as
# RC and NTTC, and a grid cell is a `simulate` run with those params on the same seed.

# %%
kds = [[4.0, 4.0, 1.0], [8.0, 8.0, 2.0], [16.0, 16.0, 4.0]]
mraw = copy.deepcopy(raw)
mraw["montecarlo"] = {"seeds": SEEDS, "grid": {"kd": kds}, "lane": 8 if small else 64}
grid = montecarlo.run(load_config(mraw), OUT / "kd_grid", law=PID, force=True)
m = grid.metrics[PID.name]
rows = ["| kd | RMS τu [N] | RMS τv [N] | RMS τr [N m] | in-region fraction |", "|---|---|---|---|---|"]
for g, kd in enumerate(kds):
    cell = lambda x: "{:.3g} [{:.3g}, {:.3g}]".format(*stats.mean_ci(np.ravel(x)))
    rows.append(f"| {kd} | " + " | ".join(cell(m["rms_tau"][g, ..., i]) for i in range(3))
                + f" | {cell(m['in_region_fraction'][g])} |")
display(Markdown("\n".join(rows) + f"\n\nMeans over {SEEDS} seeds with 95 % CIs."))

# %% [markdown]
# ## 3. Tune `kp` and `kd` by reverse mode, from poor gains
#
# `[tuning] free = ["kd", "kp"]` frees the two named params; both are positive, so they tune in log
# coordinates (`g = g₀ exp(z)`) within `[tuning.bounds]`.  The model-derived bounds of RC and NTTC (R7,
# R12/R13, the reference-speed barrier) do not apply to a user law: its guards are these boxes, the explosion
# test of the gradient and the region-keeping step.  `jaxusv.tuning.run` returns the tuned params, the history
# and the held-out table, and writes nothing without `out`.

# %%
POOR = PID.with_params(kp=[0.5, 0.5, 0.2], kd=[40.0, 40.0, 8.0])   # sluggish: slow to reach the region
traw = copy.deepcopy(raw)
traw["tuning"] = {"free": ["kd", "kp"], "mode": "reverse",
                  "bounds": {"kp": [0.05, 100.0], "kd": [0.5, 200.0]},
                  "iterations": 2 if small else 30, "seeds_per_iteration": 2 if small else 8,
                  "horizon": 10.0 if small else 60.0, "eval_trajectories": SEEDS, "eval_horizon": T_FINAL,
                  "random_search": not small}
tcfg = load_config(traw)
tuned = tuning.run(tcfg, law=POOR, quiet=True)
print("status:", tuned.status)
for h in tuned.history:
    print(f"iteration {h['iteration']}: cost {h['cost']:.5f} (input {h['input']:.5f}, region {h['region']:.4g}), "
          f"|grad| {h['grad_norm']:.3g} ({h['estimator']}), step fraction {h.get('step_fraction')}")
print("tuned:", {k: np.round(v, 3).tolist() for k, v in tuned.params.items()})

# %% [markdown]
# ## 4. Held-out: the PID before and after, beside RC and NTTC on the same samples
#
# The same held-out wave seeds and perturbed vessels for every row (`tuning.held_out` on the tuning seed's
# held-out stream); RC and NTTC with the paper's gains.  Each cell is the mean over the held-out trajectories
# with its 95 % CI; the in-region fraction is after first entry (0 for a trajectory that never entered).

# %%
ev = tuned.held_out
per = dict(ev["per_trajectory"])
names = {"initial": "PID, poor gains", "tuned": "PID, tuned", "random_search": "PID, random search"}
for law in ("rc", "nttc"):
    lcfg = load_config({**copy.deepcopy(traw), "controller": {**traw["controller"], "law": law},
                        "tuning": {**traw["tuning"], "free": ["eps"], "bounds": {}}})
    pb = tuning.problem(lcfg)
    other = tuning.held_out(pb, {"initial": pb.space.z_config})  # the paper gains, in process: the same samples
    per[law] = other["per_trajectory"]["initial"]
    names[law] = f"{law.upper()}, paper gains"

cell = lambda x: "{:.3g} [{:.3g}, {:.3g}]".format(*stats.mean_ci(np.asarray(x, float)))
rows = ["| law, gains | cost | RMS τu [N] | RMS τv [N] | RMS τr [N m] | in-region fraction after entry |",
        "|---|---|---|---|---|---|"]
for key, label in names.items():
    if key not in per:
        continue
    p = per[key]
    keep = np.where(np.isfinite(p["first_entry_time"]), np.nan_to_num(p["in_region_fraction_after_entry"]), 0.0)
    rows.append(f"| {label} | {cell(p['cost'])} | " + " | ".join(cell(np.asarray(p["rms_tau"])[:, i]) for i in range(3))
                + f" | {cell(keep)} |")
pc = ev["paired"]["tuned"]["cost"]
rows.append(f"\nTuned PID against its poor start, paired over {ev['n']} held-out trajectories of {ev['horizon']:g} s: "
            f"cost {pc['pct']:+.1f} % (95 % CI {pc['pct_ci95'][0]:+.1f} … {pc['pct_ci95'][1]:+.1f} %).")
display(Markdown("\n".join(rows)))

fig = Figure(figsize=(6, 3))
ax = fig.subplots()
labels = [names[k] for k in names if k in per]
ax.bar(range(len(labels)), [np.mean(per[k]["cost"]) for k in names if k in per],
       yerr=[np.diff(stats.mean_ci(np.asarray(per[k]["cost"], float))[1:])[0] / 2 for k in names if k in per],
       color=["tab:gray", "tab:blue", "tab:cyan", "tab:orange", "tab:red"][:len(labels)])
ax.set_xticks(range(len(labels)), labels, rotation=20, fontsize=8)
ax.set_ylabel("held-out cost")
fig.tight_layout()
show(fig)
print(tuning.gains_fragment(tuned.params, "tuned PID params (paste into a run definition)"))
