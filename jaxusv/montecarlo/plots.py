"""Figures of a merged Monte Carlo run (``jaxusv plot DIR``): violins of the RMS inputs,
of the in-region fraction and of the boundary fraction, one violin per (law, gain set,
spread level) group with the diverged trajectories left out, and the proportions that
entered and that left the region after entering, with 95 % Wilson intervals.

Drawn on ``matplotlib.figure.Figure`` (no pyplot, no backend chosen); PNG at 150 dpi,
or PDF / SVG.  A group without data (e.g. the boundary fraction of trajectories that
never entered the region) is marked "no data" in the figure instead of left blank.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io

#: At most this many groups per figure (the first ones, in summary order).
MAX_GROUPS = 24
FORMATS = ("png", "pdf", "svg")
DPI = 150
#: Font sizes (pt): tick labels and legends, axis labels, titles.
SMALL, MEDIUM, LARGE = 9, 10, 11
DOF = ("surge force tau_u [N]", "sway force tau_v [N]", "yaw moment tau_r [N m]")
LAWS = {"rc": "RC", "nttc": "NTTC"}


def is_montecarlo_dir(path) -> bool:
    path = Path(path)
    return (path / "results.npz").exists() and (path / "summary.json").exists()


def group_label(law: str, gain_set: int, n_sets: int, level_label: str, n_levels: int) -> str:
    """A tick label in words, e.g. "NTTC / gain set 1 / spread 0.1" (parts that do not vary are left out)."""
    parts = [LAWS.get(law, law)]
    if n_sets > 1:
        parts.append(f"gain set {gain_set}")
    if n_levels > 1:
        parts.append(level_label.replace("spread=", "spread "))
    return "\n".join(parts)


def _groups(res) -> list:
    """[(tick label, summary group, {metric: non-diverged values})] in summary order."""
    out = []
    levels = res.meta["levels"]
    for law in res.laws:
        m = res.metrics[law]
        G, L = m["diverged"].shape[:2]
        for g in range(G):
            for l in range(L):
                ok = ~m["diverged"][g, l].reshape(-1).astype(bool)
                label = group_label(law, g, G, levels[l], L)
                group = next(iter(res.groups(law, g, l)), None)
                out.append((label, group, {k: v[g, l].reshape(-1, *v.shape[4:])[ok] for k, v in m.items()}))
    return out[:MAX_GROUPS]


def _ticks(ax, labels) -> None:
    ax.set_xticks(range(1, len(labels) + 1))
    ax.set_xticklabels(labels, fontsize=SMALL)
    ax.tick_params(axis="y", labelsize=SMALL)
    ax.set_xlim(0.4, len(labels) + 0.6)
    ax.grid(alpha=0.3)


def _no_data(ax, x, why="no data") -> None:
    ax.text(x, 0.5, why, transform=ax.get_xaxis_transform(), ha="center", va="center", fontsize=SMALL,
            color="0.35", rotation=90 if x is not None else 0, style="italic")


def _violin(ax, data, labels, ylabel, why="no data") -> None:
    data = [d[np.isfinite(d)] for d in data]
    keep = [i for i, d in enumerate(data) if d.size]
    if keep:
        ax.violinplot([data[i] for i in keep], positions=[i + 1 for i in keep], showmedians=True)
    for i, d in enumerate(data):
        if not d.size:
            _no_data(ax, i + 1, why)
    _ticks(ax, labels)
    ax.set_ylabel(ylabel, fontsize=MEDIUM)


def _proportions(ax, groups, labels) -> None:
    """Entered the region and left it after entering: proportion and 95 % Wilson interval per group."""
    for offset, key, name, colour in ((-0.12, "entered", "entered the region", "tab:blue"),
                                      (0.12, "left_after_entry", "left it after entering", "tab:red")):
        drawn = False
        for i, (_, group, _) in enumerate(groups):
            p = (group or {}).get(key) or {}
            if not p.get("n"):
                _no_data(ax, i + 1 + offset, f"{name}: no data")
                continue
            ax.errorbar(i + 1 + offset, p["p"], yerr=[[p["p"] - p["low"]], [p["high"] - p["p"]]], fmt="o",
                        color=colour, capsize=3, label=None if drawn else f"{name} (95 % Wilson interval)")
            drawn = True
    ax.set_ylim(-0.05, 1.05)
    _ticks(ax, labels)
    ax.set_ylabel("proportion of trajectories", fontsize=MEDIUM)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=SMALL, loc="best")


def _caption(res) -> str:
    """Which gain set is which, in one or two lines under the figure."""
    sets = {tuple(v) for v in res.meta["gain_sets"].values()}
    names = res.meta["gain_sets"][res.laws[0]]
    if len(names) < 2 or len(sets) > 1:
        return ""
    return "; ".join(f"gain set {i}: {name}" for i, name in enumerate(names))


def _mode(res) -> str:
    mode = res.summary["mode"]
    sampling = "continuous control" if mode["sampling"] == "continuous" else f"control sampled every {mode['period']:g} s"
    return (f"{sampling}, dt = {mode['dt'] * 1e3:g} ms, {mode['t_final']:g} s, "
            f"waves {'on' if mode['waves'] else 'off'}; diverged trajectories left out")


def figures(res) -> dict:
    """{name: Figure}: rms_tau, in_region_fraction, boundary_fraction, region_keeping of a
    :class:`~jaxusv.montecarlo.result.MonteCarloResult`."""
    from matplotlib.figure import Figure

    groups = _groups(res)
    labels = [g[0] for g in groups]
    mode, caption = _mode(res), _caption(res)
    width = max(7.0, 1.1 * len(labels) + 2.5)
    out = {}

    def finish(fig, title, name):
        fig.suptitle(f"{title}\n{mode}", fontsize=LARGE)
        if caption:
            fig.supxlabel(caption, fontsize=SMALL)  # under the tick labels (constrained layout)
        out[name] = fig

    fig = Figure(figsize=(width, 10.0), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    for i, ax in enumerate(axes):
        _violin(ax, [g[2]["rms_tau"][:, i] for g in groups], labels, f"RMS {DOF[i]}")
        ax.tick_params(axis="x", labelbottom=ax is axes[-1])
    finish(fig, "RMS control input per trajectory", "rms_tau")

    for name, title, ylabel, why in (
            ("in_region_fraction", "Fraction of the time inside the region", "fraction of steps inside", "no data"),
            ("boundary_fraction", "Fraction of the in-region time on the boundary band (0.95 R to R)",
             "fraction of in-region steps", "no data: never inside the region")):
        fig = Figure(figsize=(width, 5.0), layout="constrained")
        _violin(fig.subplots(), [g[2][name] for g in groups], labels, ylabel, why)
        finish(fig, title, name)

    fig = Figure(figsize=(width, 5.0), layout="constrained")
    _proportions(fig.subplots(), groups, labels)
    finish(fig, "Trajectories that entered the region, and that left it again after entering", "region_keeping")
    return out


def plot_dir(path, out=None, fmt: str = "png") -> list:
    """Write the :func:`figures` of a merged run as ``fmt`` (png, pdf or svg) files in
    ``out`` (default DIR/plots); return their paths."""
    from .result import load

    path = Path(path)
    if not is_montecarlo_dir(path):
        raise io.OutputError(f"{path}: not a merged Monte Carlo run directory (no results.npz / summary.json)")
    figs = figures(load(path))
    out = Path(out) if out else path / "plots"
    out = io.make_dir(out)
    return [save(fig, out / name, fmt) for name, fig in figs.items()]


def save(fig, path: Path, fmt: str = "png") -> Path:
    """Write ``fig`` to ``path`` with the suffix of ``fmt`` (PNG at :data:`DPI`), atomically."""
    if fmt not in FORMATS:
        raise io.OutputError(f"--format: got {fmt!r}; allowed: {', '.join(FORMATS)}")
    path = Path(path).with_suffix(f".{fmt}")
    io.atomic_write(path, lambda f: fig.savefig(f, format=fmt, dpi=DPI))
    return path
