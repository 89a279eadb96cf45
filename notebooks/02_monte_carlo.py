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
# # 02 — Monte Carlo over wave seeds and vessel perturbations
#
# Table 2 of the paper is one wave realisation.  `jaxusv.montecarlo.run` reruns the waves scenario over many
# seeds (and, optionally, perturbed hydrodynamic coefficients), batched with `vmap`, chunked and resumable.
# Trajectory `s` draws its sea from `fold_in(key(seed), s)` for both laws, so RC and NTTC are compared on the
# same seas (paired differences).
#
# **Size parameter**: `JAXUSV_NB_SIZE=small` (CI) uses a short horizon and a few seeds; `full` uses the
# paper's 200 s and 1024 seeds.  Outputs go to `$JAXUSV_NB_OUT` (default `notebooks/out/`, not in git).

# %%
import jax

import jaxusv.xla_flags

jaxusv.xla_flags.apply()  # the rollout's fast XLA CPU options, before the first JAX computation
jax.config.update("jax_enable_x64", True)  # float64, the default precision

import copy
import io
import os
from pathlib import Path

import numpy as np
from IPython.display import Image, Markdown, display
from matplotlib.figure import Figure
from matplotlib.ticker import ScalarFormatter

from jaxusv import load_config, stats

from jaxusv import montecarlo

from jaxusv import paper as reproduce

SIZE = os.environ.get("JAXUSV_NB_SIZE", "full")
OUT = Path(os.environ.get("JAXUSV_NB_OUT", "out")) / "02_monte_carlo"
small = SIZE != "full"
T_FINAL = 40.0 if small else 200.0
SEEDS = 8 if small else 1024
LANE = 8 if small else 64
size = reproduce.Size(SIZE, 400.0, T_FINAL, SEEDS, SEEDS, 1, LANE)
print(f"size = {SIZE}: {SEEDS} seeds, {T_FINAL:g} s, output in {OUT}")


def show(fig, dpi=110):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    display(Image(buf.getvalue()))


def mc_config(mode="continuous_rk4", **montecarlo_keys):
    """The waves scenario of Table 2 with a [montecarlo] section.  The default mode is the
    continuous law on fixed 5 ms RK4 steps: its input metrics are NOT converged (docs/MODEL.md
    R15; the summary says so), but the seed-to-seed spread and the region behaviour this
    notebook shows are, and the converged mode ("converged", adaptive) costs ~100x more."""
    base = reproduce.scenario("waves", "nttc", mode, size=size)
    raw = copy.deepcopy(dict(base.raw))
    raw["montecarlo"] = {"seeds": SEEDS, "laws": ["rc", "nttc"], "lane": LANE, **montecarlo_keys}
    return load_config(raw)


# %% [markdown]
# ## Wave seeds, both laws

# %%
res = montecarlo.run(mc_config(), OUT / "seeds", force=True)
rows = ["| law | n | RMS τu [N] | RMS τv [N] | RMS τr [N m] | in-region fraction | P(leaves after entry) |",
        "|---|---|---|---|---|---|---|"]
for g in res.groups():
    m = g["metrics"]
    ci = lambda k, i=None: (f"{m[k]['mean'][i]:.3f} [{m[k]['ci95_low'][i]:.3f}, {m[k]['ci95_high'][i]:.3f}]"
                            if i is not None else f"{m[k]['mean']:.3f}")
    rows.append(f"| {g['law'].upper()} | {g['n_valid']} | {ci('rms_tau', 0)} | {ci('rms_tau', 1)} | {ci('rms_tau', 2)} | "
                f"{ci('in_region_fraction')} | {g['left_after_entry']['p']:.2f} |")
display(Markdown("\n".join(rows)))

# %% [markdown]
# The same run as labelled data: `to_xarray()` names the axes (law, gain_set, level, perturbation, seed) and
# the vector components (`pose` = x, y, psi; `dof` = u, v, r) and carries units; `to_dataframe()` is one row
# per trajectory, one column per scalar metric or component.

# %%
ds = res.to_xarray()
print(ds["rms_tau"].attrs["units"], "|", ds["final_eta"].attrs["units"])
print(ds["rms_tau"].where(~ds["diverged"]).mean(("gain_set", "level", "perturbation", "seed")).to_pandas())
df = res.to_dataframe()
display(df.groupby("law")[["rms_tau_u", "rms_tau_v", "rms_tau_r", "in_region_fraction", "first_entry_time"]]
        .describe().T.round(3))

# %% [markdown]
# Metrics are arrays shaped (gain set, spread level, perturbation, seed, ...): here (1, 1, 1, SEEDS, 3).

# %%
rms = {law: res.metrics[law]["rms_tau"].reshape(-1, 3) for law in res.laws}
fig = Figure(figsize=(11, 3.4), layout="constrained")
for i, (ax, name) in enumerate(zip(fig.subplots(1, 3), ("τu [N]", "τv [N]", "τr [N m]"))):
    for law, colour in (("rc", "tab:red"), ("nttc", "tab:blue")):
        ax.hist(rms[law][:, i], bins=max(5, SEEDS // 16), alpha=0.6, color=colour, label=law.upper())
    ax.axvline(reproduce.PAPER_TABLE2["rc"][i], color="tab:red", ls=":", label="paper RC")
    ax.axvline(reproduce.PAPER_TABLE2["nttc"][i], color="tab:blue", ls=":", label="paper NTTC")
    ax.set_xlabel(f"RMS {name}")
    ax.set_ylabel("trajectories")
    ax.legend(fontsize=9)
fig.suptitle(f"RMS inputs over {SEEDS} wave seeds ({T_FINAL:g} s, continuous law, dt = 5 ms)")
show(fig)

# %% [markdown]
# ## Paired difference NTTC − RC and how the estimate settles with n

# %%
d = rms["nttc"] - rms["rc"]
for i, name in enumerate(("τu", "τv", "τr")):
    mean, lo, hi = stats.mean_ci(d[:, i])
    print(f"NTTC − RC RMS {name}: {mean:+.4f} [{lo:+.4f}, {hi:+.4f}] (95 % CI, n = {len(d)})")

n = np.arange(2, len(d) + 1)
fig = Figure(figsize=(8, 3.4), layout="constrained")
ax = fig.add_subplot()
for i, (name, colour) in enumerate(zip(("τu", "τv", "τr"), ("tab:green", "tab:purple", "tab:orange"))):
    ci = np.array([stats.mean_ci(d[:k, i]) for k in n])
    ax.plot(n, ci[:, 0], color=colour, label=f"Δ RMS {name}")
    ax.fill_between(n, ci[:, 1], ci[:, 2], color=colour, alpha=0.2)
ax.axhline(0, color="k", lw=0.8)
ax.set_xscale("log")
ax.xaxis.set_major_formatter(ScalarFormatter())
ax.set_xlabel("number of seeds n")
ax.set_ylabel("NTTC − RC [N, N m]")
ax.legend(fontsize=9)
ax.set_title("Running paired mean with its 95 % CI")
show(fig)

# %% [markdown]
# ## Model uncertainty: perturbed hydrodynamic coefficients
#
# `spread` levels scale a uniform relative perturbation of every hydrodynamic coefficient; the same unit draws
# are reused at every level (so the levels are comparable).

# %%
levels = [0.0, 0.1, 0.2]
pert = montecarlo.run(mc_config(seeds=2 if small else 16, perturbations=2 if small else 16, spread=levels),
                      OUT / "perturbations", force=True)
fig = Figure(figsize=(11, 3.4), layout="constrained")
axes = fig.subplots(1, 3)
for law, colour in (("rc", "tab:red"), ("nttc", "tab:blue")):
    groups = pert.groups(law=law)
    x = [g["spread"] for g in groups]
    for i, ax in enumerate(axes[:2]):
        m = [g["metrics"]["rms_tau"]["mean"][i + 1] for g in groups]
        ax.plot(x, m, "o-", color=colour, label=law.upper())
        ax.set_ylabel(f"mean RMS {('τv [N]', 'τr [N m]')[i]}")
    axes[2].plot(x, [g["metrics"]["in_region_fraction"]["mean"] for g in groups], "o-", color=colour, label=law.upper())
axes[2].set_ylabel("mean in-region fraction")
for ax in axes:
    ax.set_xlabel("relative spread of hydrodynamic coefficients")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9)
show(fig)
print("diverged trajectories:", pert.summary["n_diverged"], "of", pert.summary["n_trajectories"])
