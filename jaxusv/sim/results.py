"""Results as labelled data: the names, units and component labels of every metric and
recorded series (one table, used by single runs and Monte Carlo alike), the loader of a
``jaxusv simulate`` directory, and xarray / pandas views of a single run.

Component dimensions: ``pose`` = (x, y, psi) for position vectors (eta, delta_eta),
``dof`` = (u, v, r) for velocity and input vectors (nu, tau: surge, sway, yaw),
``theta`` = the 8 parameters of docs/MODEL.md §5 for theta_hat.  Units are SI; a vector
with mixed units says them per component, e.g. "m (x, y), rad (psi)".  ``theta_hat`` is the
recorded state of the law, whatever the law: RC / NTTC's 8 estimates on ``theta``, a user
law's state flattened (its leaves in pytree order, each row-major) on ``state``.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import NamedTuple, Optional

import numpy as np

from .. import io
from ..config import Config, load_config

#: Names of the recorded time series, each (n_trajectories, n_samples, k) (t: (n_traj, n_samples)).
RECORD_FIELDS = ("t", "eta", "nu", "tau", "delta_eta", "theta_hat")

#: Component labels of each vector dimension.
COMPONENTS = {
    "pose": ("x", "y", "psi"),
    "dof": ("u", "v", "r"),
    "theta": ("Y_|r|v", "Y_r", "Y_|v|r", "Y_|r|r", "N_|r|v", "N_r", "N_|v|r", "N_|r|r"),
}


class Field(NamedTuple):
    dim: Optional[str]  # component dimension, None for a scalar per trajectory / sample
    units: str
    long_name: str


_POSE, _VELOCITY, _INPUT = "m (x, y), rad (psi)", "m/s (u, v), rad/s (r)", "N (u, v), N m (r)"

#: Every metric (docs/MODEL.md §10) and recorded series (§9): component dimension, units, long name.
FIELDS = {
    "rms_tau": Field("dof", _INPUT, "RMS of the applied input over the steps"),
    "max_abs_tau": Field("dof", _INPUT, "largest absolute applied input"),
    "final_eta": Field("pose", _POSE, "position and heading at t_final"),
    "final_delta_eta": Field("pose", _POSE, "tracking error eta - eta0 at t_final (yaw wrapped)"),
    "in_region_fraction": Field(None, "1", "fraction of steps inside the region"),
    "boundary_fraction": Field(None, "1", "fraction of in-region steps on the boundary band (NaN: never inside)"),
    "first_entry_time": Field(None, "s", "time of the first step inside the region (NaN: never inside)"),
    "tau_total_variation": Field("dof", "N/s (u, v), N m/s (r)", "total variation of the input per second"),
    "diverged": Field(None, "1", "diverged (non-finite state or |nu_i| above the divergence bound)"),
    "left_after_entry": Field(None, "1", "outside the region at some step after the first entry"),
    "in_region_fraction_after_entry": Field(None, "1", "fraction of steps inside the region after the first entry"),
    "mean_potential": Field(None, "1", "mean region potential P over the steps"),
    "steps_accepted": Field(None, "1", "integration steps accepted"),
    "steps_rejected": Field(None, "1", "integration steps rejected (adaptive)"),
    "intervals_capped": Field(None, "1", "hold intervals the adaptive loop left unfinished"),
    "max_nu_re": Field(None, "m/s, rad/s (Euclidean norm of mixed components)", "largest |nu_re| at a step start"),
    # recorded series
    "t": Field(None, "s", "time"),
    "eta": Field("pose", _POSE, "position and heading eta"),
    "nu": Field("dof", _VELOCITY, "body-fixed velocity nu"),
    "tau": Field("dof", _INPUT, "applied input tau (after saturation and lag)"),
    "delta_eta": Field("pose", _POSE, "tracking error eta - eta0 (yaw wrapped)"),
    "theta_hat": Field("theta", "SI (per parameter, docs/MODEL.md §5)",
                       "the law's state: adaptive parameter estimate theta_hat (RC / NTTC)"),
}
#: The dimension of a user law's flattened state (recorded as theta_hat).
STATE_DIM = "state"
#: Law origins whose state is theta_hat on the labelled ``theta`` dimension.
THETA_ORIGINS = ("", "builtin", "law_fn")


def field(name: str) -> Field:
    try:
        return FIELDS[name]
    except KeyError:
        raise KeyError(f"{name!r} has no entry in jaxusv.sim.results.FIELDS (units and labels)") from None


def variable(name: str, lead: tuple, values, user_state: bool = False):
    """(dims, values, attrs) of ``name`` with leading dimensions ``lead``; ``user_state``: the
    run's law is a user law, whose state ``theta_hat`` lies on :data:`STATE_DIM`."""
    f = field(name)
    dim, units, long_name = f.dim, f.units, f.long_name
    if name == "theta_hat" and (user_state or np.shape(values)[-1] != len(COMPONENTS["theta"])):
        dim, units, long_name = STATE_DIM, "the law's own", "the law's state, flattened (pytree order, row-major)"
    dims = lead + ((dim,) if dim else ())
    return dims, np.asarray(values), {"units": units, "long_name": long_name}


def component_coords(dims) -> dict:
    """Coordinates of the component dimensions among ``dims``."""
    return {d: (d, list(COMPONENTS[d])) for d in dims if d in COMPONENTS}


def add_records(data: dict, record: dict, lead: tuple, user_state: bool = False) -> Optional[np.ndarray]:
    """Put the recorded series (leading axes ``lead`` + sample) into ``data`` on a ``time``
    dimension; returns the time grid (None without records)."""
    if not record:
        return None
    t = np.asarray(record["t"])
    grid = t.reshape(-1, t.shape[-1])
    if not (grid == grid[:1]).all():
        raise ValueError("recorded trajectories have different time grids")
    for name, values in record.items():
        if name != "t":
            data[name] = variable(name, lead + ("time",), values, user_state)
    return grid[0]


def time_coord(t) -> tuple:
    f = field("t")
    return ("time", t, {"units": f.units, "long_name": f.long_name})


def frame(ds, rows: tuple):
    """A tidy pandas DataFrame: one row per element of the ``rows`` dimensions, one column
    per scalar variable and per vector component (``rms_tau_u``, ``final_eta_psi``);
    variables with other dimensions are left out; coordinates along ``rows`` are columns."""
    import pandas as pd
    import xarray as xr

    shape = xr.DataArray(np.zeros([ds.sizes[d] for d in rows]), dims=rows)
    columns = {name: coord.broadcast_like(shape).transpose(*rows).values.reshape(-1)
               for name, coord in ds.coords.items()
               if name not in rows and coord.dims and set(coord.dims) <= set(rows)}
    for name, var in ds.data_vars.items():
        extra = [d for d in var.dims if d not in rows]
        if len(extra) > 1 or (extra and extra[0] not in COMPONENTS) or not set(rows) <= set(var.dims):
            continue
        var = var.transpose(*rows, *extra)
        if extra:
            for label in var[extra[0]].values:
                columns[f"{name}_{label}"] = var.sel({extra[0]: label}).values.reshape(-1)
        else:
            columns[name] = var.values.reshape(-1)
    index = pd.MultiIndex.from_product([ds[d].values for d in rows], names=list(rows))
    df = pd.DataFrame(columns, index=index)
    return df.reset_index()


# ---------------------------------------------------------------------------------------------
# a single run (jaxusv simulate)
# ---------------------------------------------------------------------------------------------

SUMMARY, TRAJECTORIES = "summary.json", "trajectories.npz"


@dataclasses.dataclass
class Result:
    """Outcome of :func:`simulate`: one trajectory, arrays with a leading axis of 1."""

    config: Config
    metrics: dict      # name -> np.ndarray (1, ...) per-trajectory metrics
    record: dict       # name -> np.ndarray (1, n_samples, k); empty if not recorded
    seeds: list
    wall_time_s: float      # compile + run
    compile_time_s: float = float("nan")
    law: str = ""           # the name of the law that ran ("user" for a law_fn)
    law_origin: str = ""    # where it came from: "builtin", "module:attribute", "python" or "law_fn"
    integrator: object = None  # the integrator object that ran (jaxusv.sim.integrators)

    def __getitem__(self, name):
        return self.record[name] if name in self.record else self.metrics[name]

    def to_xarray(self):
        """The run as an ``xarray.Dataset``: labelled pose / dof dimensions, units (needs xarray)."""
        return to_xarray(self)

    def to_dataframe(self):
        """The recorded samples as a tidy ``pandas.DataFrame``, one row per time sample."""
        return to_dataframe(self)


def is_simulate_dir(path) -> bool:
    return _kind(Path(path)) == "simulate"


def _kind(path: Path) -> Optional[str]:
    try:
        return json.loads((path / SUMMARY).read_text()).get("kind")
    except (OSError, ValueError, AttributeError):
        return None


def load(path):
    """Read a ``jaxusv simulate`` directory (summary.json, trajectories.npz if recorded) as a
    :class:`Result` (JSON nulls back to NaN)."""
    path = Path(path)
    try:
        summary = json.loads((path / SUMMARY).read_text())
    except FileNotFoundError:
        raise io.OutputError(f"{path}: no {SUMMARY}; not a simulate run directory") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise io.OutputError(f"{path / SUMMARY}: unreadable ({e})") from None
    if not isinstance(summary, dict) or summary.get("kind") != "simulate":
        raise io.OutputError(f"{path / SUMMARY}: not the summary of a simulate run")
    rows = summary["trajectories"]
    names = [k for k in rows[0] if k not in ("index", "seed")]
    nan = lambda v: np.nan if v is None else v
    metrics = {k: np.array([_nulls_to_nan(r[k], nan) for r in rows]) for k in names}
    for k in ("diverged", "left_after_entry"):
        if k in metrics:
            metrics[k] = metrics[k].astype(bool)
    record = {}
    if (path / TRAJECTORIES).exists():
        with np.load(path / TRAJECTORIES) as z:
            record = {k: z[k] for k in RECORD_FIELDS if k in z.files}
    mode = summary.get("mode", {})
    return Result(load_config(summary["config"]), metrics, record, [r["seed"] for r in rows],
                  summary.get("wall_time_s", float("nan")), summary.get("compile_time_s", float("nan")),
                  mode.get("law", ""), mode.get("law_origin", ""))


def _nulls_to_nan(v, nan):
    return [_nulls_to_nan(x, nan) for x in v] if isinstance(v, list) else nan(v)


def _single(result) -> int:
    n = len(next(iter(result.metrics.values())))
    if n != 1:
        raise ValueError(f"a single-run Result holds one trajectory, this one {n}")
    return 0


def to_xarray(result):
    """An ``xarray.Dataset`` of one run: the metrics as scalars / component vectors, the
    recorded series over ``time`` (seconds), units and long names as attributes."""
    import xarray as xr

    i = _single(result)
    data = {k: variable(k, (), v[i]) for k, v in result.metrics.items()}
    t = add_records(data, {k: v[i] for k, v in result.record.items()}, (),
                    getattr(result, "law_origin", "") not in THETA_ORIGINS)
    dims = {d for v in data.values() for d in v[0]}
    coords = component_coords(dims)
    if t is not None:
        coords["time"] = time_coord(t)
    cfg = result.config
    attrs = {"kind": "simulate", "law": result.law or cfg.controller.law,
             "law_origin": getattr(result, "law_origin", "") or "builtin", "sampling": cfg.controller.sampling,
             "dt": cfg.simulation.dt, "t_final": cfg.simulation.t_final, "precision": cfg.simulation.precision,
             "waves": int(cfg.waves.enabled), "seed": result.seeds[i]}
    if cfg.controller.sampling == "sampled":
        attrs["period"] = cfg.controller.period
    return xr.Dataset(data, coords=coords, attrs=attrs)


def to_dataframe(result):
    """The recorded series of one run as a tidy DataFrame: one row per sample, columns
    ``time``, ``eta_x`` ... ``tau_r``, ``theta_hat_<name>``."""
    ds = to_xarray(result)
    if "time" not in ds.dims:
        raise ValueError("this run kept no time series (simulate(..., record=True))")
    return frame(ds, ("time",))


__all__ = ["COMPONENTS", "FIELDS", "Field", "load", "to_xarray", "to_dataframe", "is_simulate_dir", "frame"]
