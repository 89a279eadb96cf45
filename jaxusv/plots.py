"""The figures of a run directory of ``jaxusv simulate``, ``jaxusv montecarlo`` or ``jaxusv
tune`` (``jaxusv plot DIR``), the kind read from the directory's summary.json.

- simulate: the path of the ship and of the region centre, the tracking error and the
  inputs over time (held inputs of sampled control drawn as steps);
- montecarlo: :func:`jaxusv.montecarlo.plots.plot_dir`;
- tune: the loss figure of :mod:`jaxusv.tuning.plots` from history.json.

PNG at 150 dpi by default, ``--format pdf`` or ``svg`` for vector figures.
"""
from __future__ import annotations

import json
import zipfile
import zlib
from pathlib import Path

import numpy as np

from . import io
from .montecarlo import plots as mcp
from .sim import results

KINDS = ("simulate", "montecarlo", "tune")


def kind_of(path) -> str:
    """"simulate", "montecarlo" or "tune", from DIR/summary.json; OutputError otherwise."""
    path = Path(path)
    summary = path / "summary.json"
    if path.exists() and not path.is_dir():
        raise io.OutputError(f"{path}: is a file, not a run directory; give the directory a run wrote "
                             f"(jaxusv plot DIR)")
    if not path.is_dir():
        raise io.OutputError(f"{path}: no such directory")
    if not summary.exists():
        if (path / "run.json").exists():
            raise io.OutputError(f"{path}: a Monte Carlo run that is not merged yet (no summary.json); "
                                 f"finish it with: jaxusv montecarlo --resume {path}")
        raise io.OutputError(f"{path}: not a run directory of jaxusv simulate, montecarlo or tune (no summary.json)")
    try:
        kind = json.loads(summary.read_text()).get("kind")
    except (OSError, UnicodeDecodeError, ValueError, AttributeError):
        raise io.OutputError(f"{summary}: unreadable, or not the summary of a jaxusv run") from None
    if kind not in KINDS:
        raise io.OutputError(f"{summary}: kind {kind!r} is none of {', '.join(KINDS)}; nothing to plot")
    return kind


def plot(path, out=None, fmt: str = "png") -> list:
    """Draw the figures of run directory ``path`` into ``out`` (default ``path``/plots); return the files."""
    if fmt not in mcp.FORMATS:
        raise io.OutputError(f"--format: got {fmt!r}; allowed: {', '.join(mcp.FORMATS)}")
    path = Path(path)
    kind = kind_of(path)
    if kind == "montecarlo":
        return mcp.plot_dir(path, out, fmt)
    figs = simulate_figures(path) if kind == "simulate" else tune_figures(path)
    out = io.make_dir(Path(out) if out else path / "plots")
    return [mcp.save(fig, out / name, fmt) for name, fig in figs.items()]


# ---------------------------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------------------------

_ERRORS = (("x error", "m"), ("y error", "m"), ("yaw error", "rad"))
_INPUTS = (("surge force tau_u", "N"), ("sway force tau_v", "N"), ("yaw moment tau_r", "N m"))


def _style(ax) -> None:
    ax.tick_params(labelsize=mcp.SMALL)
    ax.grid(alpha=0.3)


def simulate_figures(path: Path) -> dict:
    """{"path", "errors", "inputs": Figure} of a simulate run directory (needs its trajectories.npz;
    NumPy and Matplotlib only)."""
    from matplotlib.figure import Figure

    try:
        res = results.load(path)
    except (KeyError, IndexError, TypeError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise io.OutputError(f"{path}: unreadable run files ({type(e).__name__}: {e})") from None
    if not res.record:
        raise io.OutputError(f"{path}: no trajectories.npz (the run kept no time series); nothing to plot")
    try:
        t = np.asarray(res.record["t"][0], float)
        eta, d, tau = (np.asarray(res.record[k][0], float).reshape(len(t), 3) for k in ("eta", "delta_eta", "tau"))
    except (KeyError, IndexError, ValueError) as e:
        raise io.OutputError(f"{path / 'trajectories.npz'}: not the time series of a simulate run ({e})") from None
    centre = eta[:, :2] - d[:, :2]
    cfg = res.config
    held = cfg.controller.sampling == "sampled"
    law = res.law or cfg.controller.law
    mode = (f"{law.upper()}, " + (f"control sampled every {cfg.controller.period:g} s" if held else "continuous control")
            + f", dt = {cfg.simulation.dt * 1e3:g} ms, waves {'on' if cfg.waves.enabled else 'off'}, seed {res.seeds[0]}")
    figs = {}

    fig = Figure(figsize=(7.0, 6.0), layout="constrained")
    ax = fig.subplots()
    ax.plot(centre[:, 1], centre[:, 0], color="tab:orange", ls="--", lw=1.4, label="region centre eta0")
    ax.plot(eta[:, 1], eta[:, 0], color="tab:blue", ls="-", lw=1.2, label="ship")
    ax.plot(eta[0, 1], eta[0, 0], "o", color="tab:blue", label="ship at t = 0")
    ax.set_xlabel("y (east) [m]", fontsize=mcp.MEDIUM)
    ax.set_ylabel("x (north) [m]", fontsize=mcp.MEDIUM)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=mcp.SMALL)
    _style(ax)
    fig.suptitle(f"Path of the ship and of the region centre\n{mode}", fontsize=mcp.LARGE)
    figs["path"] = fig

    for name, series, names, title in (
            ("errors", d, _ERRORS, "Tracking error eta - eta0 over time"),
            ("inputs", tau, _INPUTS, "Applied inputs over time"
             + (" (held between samples: drawn as steps)" if held else ""))):
        fig = Figure(figsize=(8.0, 6.5), layout="constrained")
        axes = fig.subplots(3, 1, sharex=True)
        for i, ax in enumerate(axes):
            if held and name == "inputs":
                ax.step(t, series[:, i], where="post", lw=0.9)
            else:
                ax.plot(t, series[:, i], lw=0.9)
            ax.set_ylabel(f"{names[i][0]} [{names[i][1]}]", fontsize=mcp.MEDIUM)
            _style(ax)
        axes[-1].set_xlabel("t [s]", fontsize=mcp.MEDIUM)
        fig.suptitle(f"{title}\n{mode}", fontsize=mcp.LARGE)
        figs[name] = fig
    return figs


# ---------------------------------------------------------------------------------------------
# tune
# ---------------------------------------------------------------------------------------------

def tune_figures(path: Path) -> dict:
    """{"loss": Figure} of a tuning run directory, from history.json (held-out costs from summary.json)."""
    from .tuning import plots as tp

    try:
        history = json.loads((path / "history.json").read_text())
        summary = json.loads((path / "summary.json").read_text())
    except FileNotFoundError as e:
        raise io.OutputError(f"{path}: a tuning run without {Path(e.filename).name}; nothing to plot") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise io.OutputError(f"{path}: unreadable tuning files ({e})") from None
    if not [h for h in history if not h.get("failed")]:
        raise io.OutputError(f"{path / 'history.json'}: no completed iteration; nothing to plot")
    evaluation = summary.get("held_out") or {}
    held = {k: v.get("cost") for k, v in (evaluation.get("summary") or {}).items()} or None
    mode = summary.get("mode") or {}
    title = (f"Gain tuning: {mode.get('law', '?').upper()}, {mode.get('sampling', '?')} control, "
             f"gradient {mode.get('gradient', '?')}, status: {summary.get('status', '?')}")
    fig = tp.loss_figure(history, title=title[:160], held_out=held,
                         held_out_horizon=evaluation.get("horizon") if evaluation else None)
    return {"loss": fig}


__all__ = ["plot", "kind_of", "simulate_figures", "tune_figures", "KINDS"]
