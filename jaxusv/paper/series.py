"""One recorded run as NumPy arrays (:class:`Series`) and the moving region's geometry
along it (centre path, boundary lines, jumps of the centre)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

import numpy as np


@dataclass
class Series:
    """One trajectory's recorded series as NumPy arrays (time along axis 0)."""

    t: np.ndarray          # (n,) s
    eta: np.ndarray        # (n, 3) [x m, y m, psi rad]
    nu: np.ndarray         # (n, 3) [u m/s, v m/s, r rad/s]
    tau: np.ndarray        # (n, 3) [N, N, N m]
    delta_eta: np.ndarray  # (n, 3) eta - eta0, yaw wrapped
    radius: float = 2.0
    yaw_bound: float = np.pi / 36
    tau_max: Sequence[float] = (20.0, 15.0, 15.0)
    law: Optional[str] = None

    @property
    def eta0(self) -> np.ndarray:
        """Region centre eta - delta_eta (yaw wrapped to (-pi, pi])."""
        c = self.eta - self.delta_eta
        c[:, 2] = np.pi - np.mod(np.pi - c[:, 2], 2 * np.pi)
        return c

    @property
    def distance(self) -> np.ndarray:
        """|delta_p| = sqrt(dx^2 + dy^2) (n,) m."""
        return np.hypot(self.delta_eta[:, 0], self.delta_eta[:, 1])


def series(run, radius: Optional[float] = None, yaw_bound: Optional[float] = None) -> Series:
    """A :class:`Series` from a Result or a mapping of recorded arrays."""
    if isinstance(run, Series):
        return run
    rec = getattr(run, "record", run)
    if not rec:
        raise ValueError("the run has no recorded series (simulate with record=True)")

    def arr(name):
        a = np.asarray(rec[name], dtype=float)
        want = 1 if name == "t" else 2
        return a[0] if a.ndim > want else a

    cfg = getattr(run, "config", None)
    kw = {}
    if cfg is not None:
        kw = dict(radius=cfg.region.radius, yaw_bound=cfg.region.yaw_bound,
                  tau_max=tuple(cfg.controller.tau_max), law=cfg.controller.law)
    if radius is not None:
        kw["radius"] = radius
    if yaw_bound is not None:
        kw["yaw_bound"] = yaw_bound
    return Series(arr("t"), arr("eta"), arr("nu"), arr("tau"), arr("delta_eta"), **kw)


def runs_of(runs) -> dict:
    """{label: Series} from one run or a {label: run} mapping (label: the law, upper case)."""
    if isinstance(runs, Mapping) and not ("t" in runs and "eta" in runs):
        return {k: series(v) for k, v in runs.items()}
    s = series(runs)
    return {(s.law or "run").upper(): s}


def _break_jumps(t, xy, factor: float = 20.0):
    """Insert NaN rows where the path jumps (y0 jumps at t_switch), so no line is drawn across."""
    step = np.hypot(*np.diff(xy, axis=0).T)
    typical = np.median(step) if len(step) else 0.0
    jumps = np.nonzero(step > factor * max(typical, 1e-9) + 1.0)[0]
    if not len(jumps):
        return t, xy
    t = np.insert(t.astype(float), jumps + 1, np.nan)
    xy = np.insert(xy.astype(float), jumps + 1, np.nan, axis=0)
    return t, xy


def centre_jumps(s: Series, factor: float = 20.0):
    """[(t, centre before (2,), centre after (2,))] where the recorded centre path jumps."""
    c = s.eta0[:, :2]
    step = np.hypot(*np.diff(c, axis=0).T)
    typical = np.median(step) if len(step) else 0.0
    idx = np.nonzero(step > factor * max(typical, 1e-9) + 1.0)[0]
    return [(s.t[i + 1], c[i], c[i + 1]) for i in idx]


def region_edges(s: Series):
    """The moving region's boundary lines: the centre path offset by +-R_p along its normal.

    Returns (left (n, 2), right (n, 2)) with NaN rows across jumps of the centre.
    """
    c = s.eta0[:, :2]
    t, c = _break_jumps(s.t, c)
    # Tangent by central differences within each continuous piece.
    d = np.full_like(c, np.nan)
    ok = np.isfinite(c[:, 0])
    pieces = np.split(np.arange(len(c)), np.nonzero(~ok)[0])
    for idx in pieces:
        idx = idx[ok[idx]]
        if len(idx) >= 2:
            d[idx] = np.gradient(c[idx], t[idx], axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return c + s.radius * n, c - s.radius * n, c
