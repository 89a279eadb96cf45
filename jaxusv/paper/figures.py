"""Single-run figures in the layout of the paper's Figures 4-18 (Matplotlib only).

Every function takes one run, or a ``{label: run}`` mapping, and returns a
:class:`matplotlib.figure.Figure` built without pyplot (no global state, no GUI
backend: ``fig.savefig(path)`` renders with Agg).  A *run* is a
:class:`jaxusv.sim.simulate.Result` (its first trajectory is used) or a mapping with
the recorded series ``t (n,)``, ``eta (n, 3)``, ``nu``, ``tau``, ``delta_eta``
(a leading trajectory axis of 1 is accepted).

Region geometry comes from the run's config when it has one, else from the
keyword arguments (``radius`` in m, ``yaw_bound`` in rad).
"""
from __future__ import annotations

from typing import Mapping, Optional, Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from matplotlib.ticker import SymmetricalLogLocator

from .. import io
from .series import Series, centre_jumps, region_edges, runs_of as _runs, series

__all__ = ["Series", "series", "centre_jumps", "region_edges", "trajectory_zooms", "trajectory_snapshots", "yaw",
           "error", "velocities", "inputs", "pose_errors", "relative_position", "estimates", "save"]

#: The paper's zoom windows of Figures 4b-d and 5b-d (x range, m).
PAPER_ZOOMS = ((-10.0, 40.0), (790.0, 805.0), (225.0, 298.0))
#: Snapshot instants of Figures 13 and 16 (s).
PAPER_SNAPSHOTS = (0.0, 10.0, 20.0, 80.0, 120.0, 200.0)
#: CyberShip II length and breadth (m), for the ship triangles.
SHIP_LENGTH, SHIP_BREADTH = 1.255, 0.29
#: Colours: RC red dashed, NTTC blue solid (as in the paper's Figure 7).
STYLE = {"rc": dict(color="tab:red", ls="--", lw=1.1), "nttc": dict(color="tab:blue", ls="-", lw=1.0)}
_FALLBACK = [dict(color=c, ls="-", lw=1.0) for c in ("tab:green", "tab:purple", "tab:orange", "tab:brown")]

DEG = 180.0 / np.pi


def _style(label: str, i: int) -> dict:
    return dict(STYLE.get(label.lower(), _FALLBACK[i % len(_FALLBACK)]))


def _circle(ax, centre, radius, **kw):
    a = np.linspace(0, 2 * np.pi, 121)
    ax.plot(centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), **kw)


def _ship(ax, eta, scale: float = 1.0, **kw):
    """A triangle of the ship's length and breadth (times ``scale``), bow at the apex."""
    x, y, psi = eta
    L, B = SHIP_LENGTH * scale, SHIP_BREADTH * scale
    pts = np.array([[L / 2, 0.0], [-L / 2, B / 2], [-L / 2, -B / 2]])
    R = np.array([[np.cos(psi), -np.sin(psi)], [np.sin(psi), np.cos(psi)]])
    ax.add_patch(Polygon(pts @ R.T + [x, y], closed=True, **kw))


def _index_at(t, when):
    return int(np.argmin(np.abs(t - when)))


def _trajectory_axes(ax, s: Series, label: str, style: dict, circles_at=(), ship_at=(), ship_scale=1.0,
                     edges=True, legend=True):
    left, right, c = region_edges(s)
    if edges:
        ax.plot(*left.T, color="tab:red", lw=1.0, label=f"region boundary (centre ± {s.radius:g} m)")
        ax.plot(*right.T, color="tab:red", lw=1.0)
    ax.plot(*c.T, color="k", ls="--", lw=0.9, label="region centre path")
    ax.plot(s.eta[:, 0], s.eta[:, 1], label=f"ship path ({label})", **style)
    for i, when in enumerate(circles_at):
        k = _index_at(s.t, when)
        _circle(ax, s.eta0[k, :2], s.radius, color="0.3", ls=":", lw=1.0,
                label="region at snapshot times" if i == 0 else None)
        if not ship_at:
            ax.plot(*s.eta[k, :2], "o", ms=3.5, color=style["color"],
                    label="ship at snapshot times" if i == 0 else None)
    for i, when in enumerate(ship_at):
        k = _index_at(s.t, when)
        _ship(ax, s.eta[k], ship_scale, facecolor="tab:blue", edgecolor="navy", lw=0.6, alpha=0.8,
              label=(f"ship (triangle ×{ship_scale:g})" if i == 0 else None))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    if legend:
        ax.legend(loc="best", fontsize=9)


def _window(s: Series, x_range, pad: float = 1.0):
    """y limits covering the centre path (+-R) and the ship while x is in ``x_range``."""
    lo, hi = x_range
    ys = []
    for xy in (s.eta[:, :2], s.eta0[:, :2]):
        m = (xy[:, 0] >= lo) & (xy[:, 0] <= hi)
        ys.append(xy[m, 1])
    y = np.concatenate(ys) if ys else np.array([0.0])
    if not len(y):
        return None
    return y.min() - s.radius - pad, y.max() + s.radius + pad


def trajectory_zooms(run, label: Optional[str] = None, zooms=PAPER_ZOOMS, title: Optional[str] = None) -> Figure:
    """Figures 4-5: the whole path (a) and one panel per x window (b-d), with the moving
    region's boundary lines, its centre path, the ship's path and the region circle
    at a few instants inside each window."""
    s = series(run)
    label = label or (s.law or "run").upper()
    style = dict(color="tab:blue", ls="--", lw=1.3)  # the paper's blue dashed ship path
    fig = Figure(figsize=(11, 8.5), layout="constrained")
    gs = fig.add_gridspec(2, len(zooms), height_ratios=[1.15, 1])
    ax = fig.add_subplot(gs[0, :])
    _trajectory_axes(ax, s, label, style)
    ax.set_title("(a) whole run")
    for tj, a, b in centre_jumps(s):
        ylo = min(s.eta0[:, 1].min(), s.eta[:, 1].min())
        ax.annotate(f"centre jumps {np.hypot(*(b - a)):.0f} m\nat t = {tj:g} s", xy=(b[0], (a[1] + b[1]) / 2),
                    xytext=(s.eta0[0, 0], (a[1] + b[1]) / 2 + 0.6 * (ylo - (a[1] + b[1]) / 2)), fontsize=9,
                    arrowprops=dict(arrowstyle="->", lw=0.7))
    letters = "bcdefg"
    for j, xr in enumerate(zooms):
        z = fig.add_subplot(gs[1, j])
        m = (s.eta0[:, 0] >= xr[0]) & (s.eta0[:, 0] <= xr[1])
        when = s.t[m][:: max(1, m.sum() // 4)][:5] if m.any() else ()
        _trajectory_axes(z, s, label, style, circles_at=when, legend=False)
        z.set_xlim(*xr)
        if not m.any():
            z.text(0.5, 0.5, "no data: the run ends before\nthe centre reaches this window", transform=z.transAxes,
                   ha="center", va="center", fontsize=9, color="0.4")
        yl = _window(s, xr)
        if yl:
            z.set_ylim(*yl)
        z.set_title(f"({letters[j]}) x from {xr[0]:g} to {xr[1]:g} m (not to scale)", fontsize=10)
        ax.axvspan(*xr, color="0.85", alpha=0.5, lw=0)
    fig.suptitle(title or f"Moving-region tracking, {label}")
    return fig


def trajectory_snapshots(run, label: Optional[str] = None, times=PAPER_SNAPSHOTS, ship_scale: float = 2.0,
                         title: Optional[str] = None) -> Figure:
    """Figures 13 and 16: the path with the region circle and a ship triangle at ``times``.
    The triangle is the ship's length x breadth, enlarged ``ship_scale`` times to be visible."""
    s = series(run)
    label = label or (s.law or "run").upper()
    times = [w for w in times if s.t[0] - 1e-9 <= w <= s.t[-1] + 1e-9]
    fig = Figure(figsize=(11, 4.8), layout="constrained")
    ax = fig.add_subplot()
    _trajectory_axes(ax, s, label, dict(color="tab:red", ls="--", lw=1.1), circles_at=times, ship_at=times,
                     ship_scale=ship_scale, edges=False)
    for w in times:
        k = _index_at(s.t, w)
        ax.annotate(f"{w:g} s", s.eta0[k, :2] + [0, s.radius + 0.6], ha="center", fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title or f"Tracking under waves, {label}: region circle and ship at t = "
                 + ", ".join(f"{w:g}" for w in times) + " s")
    return fig


def yaw(runs, title: Optional[str] = None) -> Figure:
    """Figure 6: yaw psi against the desired-yaw band psi0 +- R_yaw, one panel per run (deg)."""
    rs = _runs(runs)
    fig = Figure(figsize=(11, 2.9 * len(rs) + 0.6), layout="constrained")
    axes = fig.subplots(len(rs), 1, sharex=True, squeeze=False)[:, 0]
    for i, (ax, (label, s)) in enumerate(zip(axes, rs.items())):
        psi0 = s.eta0[:, 2]
        # Unwrap the centre yaw; the ship's yaw is shown as psi0 + wrapped error so they share a branch.
        psi0u = np.unwrap(psi0)
        ax.fill_between(s.t, (psi0u - s.yaw_bound) * DEG, (psi0u + s.yaw_bound) * DEG, color="0.8",
                        label=f"desired yaw band ψ0 ± {s.yaw_bound * DEG:.3g}°")
        ax.plot(s.t, psi0u * DEG, color="k", lw=0.7, ls="--", label="desired yaw ψ0")
        ax.plot(s.t, (psi0u + s.delta_eta[:, 2]) * DEG, label=f"ship yaw ψ ({label})", **_style(label, i))
        ax.set_ylabel("yaw [deg]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=9)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title or "Yaw and desired-yaw band")
    return fig


_COMPONENTS = {0: ("x error δx", "m", 1.0), 1: ("y error δy", "m", 1.0), 2: ("yaw error δψ", "deg", DEG)}


def error(runs, component: int, title: Optional[str] = None, band: float = 0.95, ylim=None, xlim=None) -> Figure:
    """Figures 7-9: the ``component`` (0 x, 1 y, 2 yaw) of delta_eta for every run on one
    axes, with the region bounds +-R (black dashed) and the 0.95 R boundary band."""
    rs = _runs(runs)
    name, unit, k = _COMPONENTS[component]
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax = fig.add_subplot()
    first = next(iter(rs.values()))
    R = (first.radius if component < 2 else first.yaw_bound) * k
    for i, (label, s) in enumerate(rs.items()):
        ax.plot(s.t, s.delta_eta[:, component] * k, label=label, **_style(label, i))
    for sgn in (1, -1):
        ax.axhline(sgn * R, color="k", ls="--", lw=1.0, label=f"region bound ±{R:.3g} {unit}" if sgn > 0 else None)
        if component == 2:  # the position region is a circle: a per-component band would mislead
            ax.axhspan(sgn * band * R, sgn * R, color="0.85", lw=0,
                       label=f"boundary band [{band:g}R, R]" if sgn > 0 else None)
    lim = 3 * R
    ax.set_ylim(*(ylim if ylim is not None else (-lim, lim)))
    if xlim is not None:
        ax.set_xlim(*xlim)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"{name} [{unit}]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=9)
    ax.set_title(title or f"{name} (clipped to ±{lim:.3g} {unit}; the start lies outside)")
    return fig


def velocities(runs, title: Optional[str] = None) -> Figure:
    """Figure 10: surge u, sway v and yaw rate r of every run."""
    rs = _runs(runs)
    fig = Figure(figsize=(11, 7.5), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    names = (("(a) surge u", "m/s", 1.0), ("(b) sway v", "m/s", 1.0), ("(c) yaw rate r", "deg/s", DEG))
    for j, (ax, (name, unit, k)) in enumerate(zip(axes, names)):
        for i, (label, s) in enumerate(rs.items()):
            ax.plot(s.t, s.nu[:, j] * k, label=label, **_style(label, i))
        ax.set_ylabel(f"{name.split(' ', 1)[1]} [{unit}]")
        ax.set_title(name, fontsize=9, loc="left")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=9)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title or "Velocities")
    return fig


def inputs(run, label: Optional[str] = None, title: Optional[str] = None, note: Optional[str] = None,
           held: Optional[bool] = None) -> Figure:
    """Figures 11-12, 15, 18: tau_u, tau_v, tau_r against time with the saturation limits.
    ``note`` (e.g. the sampling mode and recording interval) is printed under the title.
    ``held``: draw the inputs as steps (a sampled law's output, held over its period);
    default: when the run's config is in sampled mode."""
    s = series(run)
    label = label or (s.law or "run").upper()
    fig = Figure(figsize=(11, 7.5), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    names = (("τ_u", "N"), ("τ_v", "N"), ("τ_r", "N m"))
    if held is None:
        cfg = getattr(run, "config", None)
        held = cfg is not None and cfg.controller.sampling == "sampled"
    for j, (ax, (name, unit)) in enumerate(zip(axes, names)):
        ax.plot(s.t, s.tau[:, j], lw=0.6, color=_style(label, 0)["color"], label=f"{name} ({label})",
                drawstyle="steps-post" if held else "default")
        for sgn in (1, -1):
            ax.axhline(sgn * s.tau_max[j], color="k", ls=":", lw=0.8, label="saturation" if sgn > 0 else None)
        ax.set_ylabel(f"{name} [{unit}]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=9)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle((title or f"Control inputs, {label}") + (f"\n{note}" if note else ""))
    return fig


def pose_errors(runs, label: Optional[str] = None, title: Optional[str] = None, band: float = 0.95,
                rows: Sequence[str] = ("dx", "dy", "dp", "dpsi")) -> Figure:
    """Figures 14 and 17: delta x, delta y, the distance |delta p| (the region is a circle) and
    delta psi with their bounds, and the boundary band [band R, R] on |delta p| and |delta psi|.
    ``runs`` is one run or a {label: run} mapping (all on the same axes); ``rows`` picks panels."""
    rs = _runs(runs) if label is None else {label: series(runs)}
    first = next(iter(rs.values()))
    spec = {"dx": ("δx [m]", first.radius, True, False, lambda s: s.delta_eta[:, 0]),
            "dy": ("δy [m]", first.radius, True, False, lambda s: s.delta_eta[:, 1]),
            "dp": ("|δp| [m]", first.radius, False, True, lambda s: s.distance),
            "dpsi": ("δψ [deg]", first.yaw_bound * DEG, True, True, lambda s: s.delta_eta[:, 2] * DEG)}
    fig = Figure(figsize=(11, 2.1 * len(rows) + 0.5), layout="constrained")
    axes = fig.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    for ax, key in zip(axes, rows):
        name, R, signed, with_band, get = spec[key]
        for i, (lab, s) in enumerate(rs.items()):
            ax.plot(s.t, get(s), label=lab, **_style(lab, i))
        for sgn in ((1, -1) if signed else (1,)):
            ax.axhline(sgn * R, color="k", ls="--", lw=1.0, label="bound R" if sgn > 0 else None)
            if with_band:
                ax.axhspan(sgn * band * R, sgn * R, color="0.85", lw=0, label=f"[{band:g}R, R]" if sgn > 0 else None)
        lim = (3 if key == "dpsi" else 1.5 if not signed else 2) * R
        ax.set_ylim(-lim if signed else 0, lim)
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=9)
    axes[-1].set_xlabel("t [s]")
    names = ", ".join(rs)
    fig.suptitle(title or f"Pose errors, {names} (axes clipped; the start lies outside)")
    return fig


def relative_position(runs, boxes: Optional[Mapping] = None, t_from: float = 0.0, title: Optional[str] = None,
                      band: float = 0.95) -> Figure:
    """The ship's position relative to the region centre (delta y against delta x) from
    ``t_from`` on, with the region circle R_p, its boundary band, and for each run in
    ``boxes`` ({label: (bx, by)}) the box |dx| <= bx, |dy| <= by where NTTC's switching
    term ln(1 + omega)/K_s changes sign (its per-component equilibrium, Eq. 27)."""
    rs = _runs(runs)
    first = next(iter(rs.values()))
    R = first.radius
    fig = Figure(figsize=(6.8, 6.4), layout="constrained")
    ax = fig.add_subplot()
    a = np.linspace(0, 2 * np.pi, 241)
    ax.fill(np.r_[R * np.cos(a), band * R * np.cos(a[::-1])], np.r_[R * np.sin(a), band * R * np.sin(a[::-1])],
            color="0.85", lw=0, label=f"boundary band [{band:g}R, R]")
    ax.plot(R * np.cos(a), R * np.sin(a), color="k", lw=1.2, label=f"region circle R_p = {R:g} m")
    for i, (label, s) in enumerate(rs.items()):
        st = _style(label, i)
        m = s.t >= t_from
        ax.plot(s.delta_eta[m, 0], s.delta_eta[m, 1], label=f"{label} (t ≥ {t_from:g} s)", **st)
        ax.plot(*s.delta_eta[-1, :2], "o", color=st["color"], ms=5)
        if boxes and label in boxes:
            bx, by = boxes[label]
            ax.plot([-bx, bx, bx, -bx, -bx], [-by, -by, by, by, -by], color=st["color"], lw=0.9, ls=":",
                    label=f"{label}: |δx|, |δy| = ln(1+ω)/K_s = {bx:.3g} m")
    lim = 1.5 * R
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("δx [m]")
    ax.set_ylabel("δy [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=9)
    ax.set_title(title or "Ship position relative to the region centre (dot: end)", fontsize=10)
    return fig


THETA_LABELS = ("Y_|r|v", "Y_r", "Y_|v|r", "Y_|r|r", "N_|r|v", "N_r", "N_|v|r", "N_|r|r")


def estimates(runs, theta_true=None, title: Optional[str] = None) -> Figure:
    """The adaptive estimates theta_hat(t) (8 panels, symmetric-log scale) with the true values dashed.
    Runs need a recorded ``theta_hat`` series."""
    rs = {}
    for label, run in (runs.items() if isinstance(runs, Mapping) and "t" not in runs else [(None, runs)]):
        rec = getattr(run, "record", run)
        th = np.asarray(rec["theta_hat"], float)
        t = np.asarray(rec["t"], float)
        th, t = (th[0], t[0]) if th.ndim == 3 else (th, t)
        law = getattr(getattr(run, "config", None), "controller", None)
        rs[label or (law.law.upper() if law else "run")] = (t, th)
    fig = Figure(figsize=(11, 8), layout="constrained")
    axes = fig.subplots(4, 2, sharex=True).T.ravel()
    for j, ax in enumerate(axes):
        for i, (label, (t, th)) in enumerate(rs.items()):
            ax.plot(t, th[:, j], label=label, **_style(label, i))
        if theta_true is not None:
            ax.axhline(float(np.asarray(theta_true)[j]), color="k", ls=":", lw=1.0, label="true value")
        ax.set_yscale("symlog", linthresh=1.0)
        lo, hi = ax.get_ylim()
        if max(abs(lo), abs(hi)) > 1e4:  # at most ~8 labelled decades
            ax.yaxis.set_major_locator(SymmetricalLogLocator(base=100.0, linthresh=1.0))
        ax.set_ylabel(f"θ̂ {THETA_LABELS[j]}")
        ax.grid(True, alpha=0.3)
        if j == 0:
            ax.legend(fontsize=9)
    for ax in (axes[3], axes[7]):
        ax.set_xlabel("t [s]")
    fig.suptitle(title or "Adaptive parameter estimates θ̂ (symmetric log scale, linear within ±1)")
    return fig


def save(fig: Figure, path, dpi: int = 110) -> None:
    """Write ``fig`` as PNG (rendered by Agg, without pyplot), atomically (:func:`jaxusv.io.atomic_write`)."""
    io.atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=dpi))
