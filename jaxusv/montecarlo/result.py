"""A merged run: the statistics of summary.json and :class:`MonteCarloResult` (arrays,
records, ``to_xarray``), read back with :func:`load`."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from .. import io
from .. import stats
from ..sim import results
from ..sim.simulate import RECORD_FIELDS
from .plan import Plan
from .section import level_label

#: Axes of the per-trajectory arrays in results.npz.
AXES = ("gain_set", "level", "perturbation", "seed")
#: Boolean metrics: reported as proportions, not averaged.
FLAGS = ("diverged", "left_after_entry")


def group_stats(metrics: dict, g: int, l: int) -> dict:
    m = {k: v[g, l].reshape(-1, *v.shape[4:]) for k, v in metrics.items()}
    div = m["diverged"].astype(bool)
    ok = ~div
    entered = np.isfinite(m["first_entry_time"]) & ok
    out = {"n": int(div.size), "n_diverged": int(div.sum()), "n_valid": int(ok.sum()),
           "diverged": stats.proportion(div),
           "entered": stats.proportion(entered[ok]),
           "left_after_entry": stats.proportion(m["left_after_entry"][entered]),
           "metrics": {k: stats.describe(v[ok]) for k, v in m.items() if k not in FLAGS}}
    return out


def summarise(plan: Plan, metrics: dict, timing: dict) -> dict:
    mc, s0 = plan.mc, plan.laws[0].settings
    ctl = plan.cfg.controller
    groups = []
    for lp in plan.laws:
        for g, gs in enumerate(lp.gain_sets):
            for l, level in enumerate(mc.spread):
                groups.append({"law": lp.law, "gain_set": g, "gain_set_index": gs.index, "gain_label": gs.label,
                               "level": l, "spread": level, **group_stats(metrics[lp.law], g, l)})
    n_div = int(sum(metrics[lp.law]["diverged"].sum() for lp in plan.laws))
    return {
        "kind": "montecarlo",
        "mode": {"sampling": ctl.sampling, "dt": s0.dt, "t_final": s0.t_final,
                 "period": ctl.period if ctl.sampling == "sampled" else None,
                 "precision": s0.dtype, "waves": s0.waves, "laws": [lp.law for lp in plan.laws],
                 "law_origins": {lp.law: lp.settings.law.origin for lp in plan.laws},
                 **s0.integrator.describe()},
        "seed": plan.seed,
        "keys": {"waves": "fold_in(key(seed), seed_index): shared across gain sets, levels, perturbations and laws",
                 "perturbations": "fold_in(fold_in(key(seed), 2**31 - 1), perturbation_index)"
                                  + (" then fold_in(., seed_index)" if mc.per_seed else "")
                                  + "; the same unit draw at every level"},
        "axes": list(AXES),
        "shape": {lp.law: list(lp.shape) for lp in plan.laws},
        "n_trajectories": plan.n, "n_diverged": n_div,
        "gain_sets": {lp.law: [gs.describe(lp.law) for gs in lp.gain_sets] for lp in plan.laws},
        "levels": [{"index": l, "spread": lv, "label": level_label(lv)} for l, lv in enumerate(mc.spread)],
        "distribution": mc.distribution, "nominal_first": mc.nominal_first, "per_seed": mc.per_seed,
        "initial_spread": list(mc.initial_spread),
        "lane": mc.lane, "chunk_size": plan.chunk_size, "n_chunks": sum(len(lp.chunks) for lp in plan.laws),
        "statistics": "mean, std (ddof 1), 95% Student-t CI, quantiles over non-diverged trajectories "
                      "of each (law, gain set, level), NaN values (never entered) left out per metric; "
                      "proportions with 95% Wilson intervals",
        "groups": groups,
        "timing": timing,
        "config": plan.cfg.to_dict(),
        "provenance": io.provenance([plan.seed]),
    }


@dataclass
class MonteCarloResult:
    """A merged Monte Carlo run: ``metrics[law][name]`` shaped (gain_set, level, perturbation, seed, ...)."""

    path: Path
    summary: dict
    metrics: dict
    meta: dict

    @property
    def laws(self) -> list:
        return list(self.meta["laws"])

    def groups(self, law: Optional[str] = None, gain_set: Optional[int] = None, level: Optional[int] = None) -> list:
        """Statistics groups of summary.json, filtered."""
        return [g for g in self.summary["groups"] if (law is None or g["law"] == law)
                and (gain_set is None or g["gain_set"] == gain_set) and (level is None or g["level"] == level)]

    def record(self, law: str) -> dict:
        """The recorded time series of the first ``record`` trajectories of ``law``."""
        path = self.path / f"trajectories_{law}.npz"
        if not path.exists():
            raise io.OutputError(f"{path}: no recorded trajectories (set montecarlo.record)")
        with np.load(path) as z:
            return {k: z[k] for k in z.files}

    def _records(self, law: str) -> dict:
        """Like :meth:`record`, but {} when the run kept no time series."""
        return self.record(law) if (self.path / f"trajectories_{law}.npz").exists() else {}

    def to_xarray(self, law: Optional[str] = None):
        """An ``xarray.Dataset`` of the per-trajectory metrics over (gain_set, level,
        perturbation, seed) and, when recorded, the time series over (record, time); vector
        components on ``pose`` (x, y, psi) or ``dof`` (u, v, r), units and long names as
        attributes (jaxusv.sim.results.FIELDS).  Needs the optional xarray.

        With ``law`` None and several laws, the laws are stacked along a ``law``
        dimension, which needs the same number of gain sets for each."""
        import xarray as xr

        laws = self._laws(law)
        if len(laws) == 1:
            return self._dataset(laws[0])
        ds = xr.concat([self._dataset(n).drop_vars("gain_label") for n in laws], dim="law")
        ds = ds.assign_coords(law=laws, gain_label=(("law", "gain_set"), [list(self.meta["gain_sets"][n]) for n in laws]))
        ds.attrs = {**self._attrs(), "laws": ",".join(laws)}
        return ds

    def to_dataframe(self, law: Optional[str] = None):
        """The per-trajectory metrics as a tidy pandas DataFrame: one row per trajectory
        (columns law, gain_set, level, perturbation, seed and their labels), one column per
        scalar metric and per component (``rms_tau_u``, ``final_eta_psi``); needs xarray."""
        laws = self._laws(law)
        ds = self.to_xarray(law)
        rows = ("law", *AXES) if len(laws) > 1 else AXES
        df = results.frame(ds, rows)
        if len(laws) == 1:
            df.insert(0, "law", laws[0])
        return df

    def _laws(self, law: Optional[str]) -> list:
        laws = [law] if law is not None else self.laws
        for name in laws:
            if name not in self.metrics:
                raise ValueError(f"law {name!r} not in this run; laws: {self.laws}")
        sets = [len(self.meta["gain_sets"][name]) for name in laws]
        if len(set(sets)) > 1:
            raise ValueError(f"laws have {sets} gain sets; pick one with to_xarray(law=...)")
        return laws

    def _attrs(self) -> dict:
        mode = self.summary.get("mode", {})
        attrs = {"kind": "montecarlo", "base_seed": self.meta["seed"]}
        attrs.update({k: mode[k] for k in ("sampling", "dt", "t_final", "precision", "period")
                      if mode.get(k) is not None})
        if "waves" in mode:
            attrs["waves"] = int(mode["waves"])
        return attrs

    def _dataset(self, name: str):
        import xarray as xr

        shape = self.meta["shape"][name]
        data = {k: results.variable(k, AXES, v) for k, v in self.metrics[name].items()}
        coords = {"gain_set": np.arange(shape[0]), "level": np.arange(shape[1]),
                  "perturbation": np.arange(shape[2]), "seed": np.arange(shape[3]),
                  "gain_label": ("gain_set", list(self.meta["gain_sets"][name])),
                  "level_label": ("level", list(self.meta["levels"]))}
        rec = self._records(name)
        origin = self.summary.get("mode", {}).get("law_origins", {}).get(name, "")
        t = results.add_records(data, {k: rec[k] for k in RECORD_FIELDS if k in rec}, ("record",),
                                origin not in results.THETA_ORIGINS)
        if t is not None:
            coords["time"] = results.time_coord(t)
            coords["record"] = rec["index"]
            for a, axis in enumerate(AXES):
                coords[f"record_{axis}"] = ("record", rec["index_axes"][:, a])
        coords.update(results.component_coords({d for v in data.values() for d in v[0]}))
        return xr.Dataset(data, coords=coords, attrs={**self._attrs(), "law": name})


def load(out) -> MonteCarloResult:
    """Read a merged run directory."""
    out = Path(out)
    try:
        summary = json.loads((out / "summary.json").read_text())
        z = np.load(out / "results.npz")
    except FileNotFoundError as e:
        raise io.OutputError(f"{out}: not a merged Monte Carlo run ({Path(e.filename).name} missing)") from None
    with z:
        meta = json.loads(str(z["meta"]))
        metrics = {law: {k: z[f"{law}.{k}"] for k in meta["metrics"]} for law in meta["laws"]}
    return MonteCarloResult(out, summary, metrics, meta)
