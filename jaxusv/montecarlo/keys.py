"""The keys of the ``[montecarlo]`` config section: :class:`MonteCarloKeys`, one field per key,
parsed like every other section by :func:`jaxusv.config.parse_section` from its field metadata
(type, ``minimum`` / ``maximum`` / ``nonnegative``, ``choices``, ``len``, ``help``; ``parse`` for the
keys whose value is a structure: laws, spread levels, gain sets and the grid).

The section checked against the rest of the config (its gain sets, laws and sizes laid out by
:func:`jaxusv.montecarlo.plan.make_plan`) is :class:`jaxusv.montecarlo.section.MonteCarlo`."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Mapping, Optional

import numpy as np

from ..config import BUILTIN_LAWS, Controller
from ..model import vessel as vs
from ..model.control import Gains
from ..sim import integrators
from ..validate import INT32_MAX, INT64_MAX, ConfigError, check_number

#: [controller] keys a gain set of a built-in law may vary: the law (it groups the sets by law) and every
#: gain; a gain set of a user law (a jaxusv.Law) takes the law's param names instead (checked in plan.py).
GAIN_KEYS = ("law",) + Gains._fields
#: [controller] keys that change the compiled kernel: never gain-set keys.
KERNEL_KEYS = tuple(f.name for f in dataclasses.fields(Controller) if f.name not in GAIN_KEYS)
#: The built-in control laws montecarlo.laws may list.
LAWS = BUILTIN_LAWS
#: fold_in data of the perturbation stream (wave keys use the seed indices below it).
PERTURBATION_STREAM = 2**31 - 1
#: ``montecarlo.lane`` when unset, by the run's integrator.  Every block runs exactly ``lane``
#: trajectories a device, a short last block padded with copies, so a run of N trajectories costs
#: ceil(N / (devices x lane)) whole blocks.  A fixed step is cheap and vectorises best in wide
#: blocks.  An adaptive run costs some 100x more a trajectory and is usually tens to hundreds of
#: seeds: at lane 256 on 2 devices, 100 seeds would run 512 lanes, at lane 64 128 of them.  Per
#: evaluation, 64 and 128 lanes are within the machine's noise of each other (2-core AMD EPYC,
#: 256 seeds of the Table 2 scenario: docs/results/benchmarks.md, "The lane of adaptive runs").
FIXED_STEP_LANE = 256
ADAPTIVE_LANE = 64


def _laws(where, value) -> tuple:
    laws = [value] if isinstance(value, str) else value
    if not isinstance(laws, list) or not laws:
        raise ConfigError(f"{where}: expected a non-empty list of laws, got {value!r}", key=where)
    for i, law in enumerate(laws):
        if law not in LAWS:
            raise ConfigError(f"{where}[{i}]: got {law!r}; allowed: {', '.join(map(repr, LAWS))}", key=f"{where}[{i}]")
    if len(set(laws)) != len(laws):
        raise ConfigError(f"{where}: a law is listed twice: {laws!r}", key=where)
    return tuple(laws)


def _spread_value(where, value):
    v = check_number(where, value, float, {"nonnegative": True})
    if not v < 1.0:
        raise ConfigError(f"{where}: a relative spread must be < 1, got {value!r}", key=where)
    return v


def _level(where, value):
    if isinstance(value, Mapping):
        out = {}
        for name, s in value.items():
            if name not in vs.COEFFICIENTS:
                raise ConfigError(f"{where}.{name}: unknown vessel coefficient; allowed: {', '.join(vs.COEFFICIENTS)}",
                                  key=f"{where}.{name}")
            out[name] = _spread_value(f"{where}.{name}", s)
        return out
    return _spread_value(where, value)


def _spread(where, value) -> tuple:
    levels = value if isinstance(value, list) else [value]
    if not levels:
        raise ConfigError(f"{where}: expected a spread or a non-empty list of levels", key=where)
    return tuple(_level(f"{where}[{i}]" if isinstance(value, list) else where, s) for i, s in enumerate(levels))


def _gain_key(where, key):
    """Refuse the [controller] keys no gain set may vary; a law's own param names are checked
    against the law in plan.py."""
    if key in KERNEL_KEYS:
        why = (" (sampling and period change the compiled kernel: run them as separate Monte Carlos)"
               if key in ("sampling", "period") else "")
        raise ConfigError(f"{where}: not a gain-set key{why}; allowed: {', '.join(GAIN_KEYS)}, "
                          "or the params of a user law", key=where)


def _gain_table(where, table):
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table of [controller] keys, got {table!r}", key=where)
    for key in table:
        _gain_key(f"{where}.{key}", key)
    return dict(table)


def _gains(where, value) -> tuple:
    sets = [value] if isinstance(value, Mapping) else value
    if not isinstance(sets, list):
        raise ConfigError(f"{where}: expected a list of tables of [controller] keys, got {value!r}", key=where)
    return tuple(_gain_table(f"{where}[{i}]", t) for i, t in enumerate(sets))


def _grid(where, value) -> dict:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: expected a table key = [values...], got {value!r}", key=where)
    grid = {}
    for k, vals in value.items():
        _gain_key(f"{where}.{k}", k)
        if not isinstance(vals, list) or not vals:
            raise ConfigError(f"{where}.{k}: expected a non-empty list of values, got {vals!r}", key=f"{where}.{k}")
        grid[k] = tuple(vals)
    return grid


def _key(default, help, **meta):
    return field(default=default, metadata={"help": help, **meta})


@dataclass(frozen=True)
class MonteCarloKeys:
    """The keys of ``[montecarlo]`` (each field's ``help`` is its meaning)."""

    # seed indices lie below the perturbation stream
    seeds: int = _key(1, "wave realisations per (gain set, level, perturbation): seed indices 0 ... seeds-1", minimum=1, maximum=PERTURBATION_STREAM - 1)
    seed: Optional[int] = _key(None, "base seed; unset: simulation.seed", nonnegative=True, maximum=INT64_MAX)
    laws: Optional[tuple] = _key(None, "laws to run, each its own compiled kernel; unset: [controller.law]", choices=LAWS, parse=_laws)
    perturbations: int = _key(1, "vessel draws per spread level", minimum=1, maximum=INT32_MAX)  # an index of int32 arrays
    spread: tuple = _key((0.0,), "a level or a list of levels: a relative spread of every hydrodynamic coefficient, or a table {Yvv = 0.2, m = 0.05} spreading only those", type="float, table or list of them", allowed="each in [0, 1)", parse=_spread)
    distribution: str = _key("uniform", "factor 1 + s u with u ~ U[-1, 1] (\"uniform\") or N(0, 1) (\"normal\")", choices=("uniform", "normal"))
    per_seed: bool = _key(False, "a new vessel draw for every seed index as well")
    nominal_first: bool = _key(False, "perturbation 0 is the nominal vessel and initial state at every level")
    initial_spread: tuple = _key((0.0, 0.0, 0.0), "absolute spread of the initial eta: m, m, rad", len=3, nonnegative=True)
    gains: tuple = _key((), "explicit gain sets: tables of [controller] keys (law and the gains)", type="list of tables", allowed="keys: " + ", ".join(GAIN_KEYS) + "; for a user law (controller.law = \"module:attribute\"), its param names", parse=_gains)
    grid: Mapping = field(default_factory=dict, metadata={"help": "product of value lists over the gain-set keys (last key varies fastest), placed after gains", "type": "table of lists", "allowed": "keys: " + ", ".join(GAIN_KEYS) + "; for a user law, its param names", "parse": _grid})
    chunk_size: int = _key(4096, "trajectories per chunk file, rounded up to a multiple of lane", minimum=1, maximum=INT32_MAX)  # an index of int32 arrays
    # bounded far below an int64 by the block's memory (plan.MAX_BLOCK_BYTES)
    lane: Optional[int] = _key(None, f"trajectories per vmapped block and device, the compiled unit (fixed for bitwise determinism); unset: {ADAPTIVE_LANE} with the adaptive integrator, {FIXED_STEP_LANE} with a fixed step", minimum=1)
    record: int = _key(0, "the first N trajectories of each law keep full time series", nonnegative=True, maximum=INT32_MAX)

    def resolved(self, integrator) -> "MonteCarloKeys":
        """These keys with ``lane`` set: given, or the default for ``integrator`` (a run's
        :meth:`jaxusv.config.Config.integrator`)."""
        if self.lane is not None:
            return self
        adaptive = isinstance(integrator, integrators.Adaptive)
        return dataclasses.replace(self, lane=ADAPTIVE_LANE if adaptive else FIXED_STEP_LANE)

    def user_keys(self) -> set:
        """Gain-set keys that are not built-in gains: a user law's param names."""
        keys = {k for table in self.gains for k in table} | set(self.grid)
        return keys - set(GAIN_KEYS)

    def to_dict(self) -> dict:
        d = {}
        for f in dataclasses.fields(self):
            val = getattr(self, f.name)
            if val is None:
                continue
            if f.name == "grid":
                val = {k: list(x) for k, x in val.items()}
            elif f.name in ("gains", "spread"):
                val = [dict(x) if isinstance(x, Mapping) else x for x in val]
            elif isinstance(val, tuple):
                val = list(val)
            d[f.name] = val
        return d

    def level_spreads(self) -> np.ndarray:
        """(L, 23) relative spread of each vessel coefficient at each level."""
        out = np.zeros((len(self.spread), len(vs.COEFFICIENTS)))
        for l, level in enumerate(self.spread):
            if isinstance(level, Mapping):
                for name, s in level.items():
                    out[l, vs.COEFFICIENTS.index(name)] = s
            else:
                out[l, [vs.COEFFICIENTS.index(n) for n in vs.HYDRODYNAMIC]] = level
        return out


def level_label(level) -> str:
    if isinstance(level, Mapping):
        return ",".join(f"{k}={v:g}" for k, v in level.items()) or "nominal"
    return f"spread={level:g}"
