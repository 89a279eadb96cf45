"""The ``[montecarlo]`` config section: parsed and validated into :class:`MonteCarlo`
(listed in ``config.OWNED_SECTIONS``, which imports this module the first time a config has
the section)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional

import numpy as np

from ..config import BUILTIN_LAWS, Config, ConfigError, Controller, check_number
from ..model import vessel as vs
from ..model.control import Gains
from ..validate import INT32_MAX, INT64_MAX

#: [controller] keys a gain set of a built-in law may vary: the law (it groups the sets by law) and every
#: gain; a gain set of a user law (a jaxusv.Law) takes the law's param names instead (checked in plan.py).
GAIN_KEYS = ("law",) + Gains._fields
#: [controller] keys that change the compiled kernel: never gain-set keys.
KERNEL_KEYS = tuple(f.name for f in dataclasses.fields(Controller) if f.name not in GAIN_KEYS)
#: The built-in control laws montecarlo.laws may list.
LAWS = BUILTIN_LAWS
#: fold_in data of the perturbation stream (wave keys use the seed indices below it).
PERTURBATION_STREAM = 2**31 - 1


def _int(where, value, minimum=0, maximum=INT64_MAX):
    v = check_number(where, value, int, {"maximum": maximum})
    if v < minimum:
        raise ConfigError(f"{where}: must be >= {minimum}, got {value!r}", key=where)
    return v


def _bool(where, value):
    if not isinstance(value, bool):
        raise ConfigError(f"{where}: expected true or false, got {value!r}", key=where)
    return value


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


def _gain_table(where, table):
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table of [controller] keys, got {table!r}", key=where)
    for key in table:
        _gain_key(f"{where}.{key}", key)
    return dict(table)


def _gain_key(where, key):
    """Refuse the [controller] keys no gain set may vary; a law's own param names are checked
    against the law in plan.py."""
    if key in KERNEL_KEYS:
        why = (" (sampling and period change the compiled kernel: run them as separate Monte Carlos)"
               if key in ("sampling", "period") else "")
        raise ConfigError(f"{where}: not a gain-set key{why}; allowed: {', '.join(GAIN_KEYS)}, "
                          "or the params of a user law", key=where)


@dataclass(frozen=True)
class MonteCarlo:
    """The ``[montecarlo]`` section (see the module docstring; each field's ``help`` is its meaning)."""

    seeds: int = field(default=1, metadata={"help": "wave realisations per (gain set, level, perturbation): seed indices 0 ... seeds-1", "positive": True})
    seed: Optional[int] = field(default=None, metadata={"help": "base seed; unset: simulation.seed", "nonnegative": True, "maximum": 2**63 - 1})
    laws: Optional[tuple] = field(default=None, metadata={"help": "laws to run, each its own compiled kernel; unset: [controller.law]", "choices": LAWS})
    perturbations: int = field(default=1, metadata={"help": "vessel draws per spread level", "positive": True})
    spread: tuple = field(default=(0.0,), metadata={"help": "a level or a list of levels: a relative spread of every hydrodynamic coefficient, or a table {Yvv = 0.2, m = 0.05} spreading only those", "type": "float, table or list of them", "allowed": "each in [0, 1)"})
    distribution: str = field(default="uniform", metadata={"help": "factor 1 + s u with u ~ U[-1, 1] (\"uniform\") or N(0, 1) (\"normal\")", "choices": ("uniform", "normal")})
    per_seed: bool = field(default=False, metadata={"help": "a new vessel draw for every seed index as well"})
    nominal_first: bool = field(default=False, metadata={"help": "perturbation 0 is the nominal vessel and initial state at every level"})
    initial_spread: tuple = field(default=(0.0, 0.0, 0.0), metadata={"help": "absolute spread of the initial eta: m, m, rad", "len": 3, "nonnegative": True})
    gains: tuple = field(default=(), metadata={"help": "explicit gain sets: tables of [controller] keys (law and the gains)", "type": "list of tables", "allowed": "keys: " + ", ".join(GAIN_KEYS) + "; for a user law (controller.law = \"module:attribute\"), its param names"})
    grid: Mapping = field(default_factory=dict, metadata={"help": "product of value lists over the gain-set keys (last key varies fastest), placed after gains", "type": "table of lists", "allowed": "keys: " + ", ".join(GAIN_KEYS) + "; for a user law, its param names"})
    chunk_size: int = field(default=4096, metadata={"help": "trajectories per chunk file, rounded up to a multiple of lane", "positive": True})
    lane: int = field(default=256, metadata={"help": "trajectories per vmapped block and device, the compiled unit (fixed for bitwise determinism)", "positive": True})
    record: int = field(default=0, metadata={"help": "the first N trajectories of each law keep full time series", "nonnegative": True})

    KEYS = ("seeds", "seed", "laws", "perturbations", "spread", "distribution", "per_seed", "nominal_first",
            "initial_spread", "gains", "grid", "chunk_size", "lane", "record")

    @classmethod
    def from_table(cls, name: str, raw: Mapping) -> "MonteCarlo":
        v: dict[str, Any] = {}
        for key, value in raw.items():
            where = f"{name}.{key}"
            if key == "seeds":
                v[key] = _int(where, value, 1, PERTURBATION_STREAM - 1)  # seed indices lie below the stream
            elif key == "seed":
                v[key] = _int(where, value, 0)
                if v[key] >= 2**63:
                    raise ConfigError(f"{where}: must be < 2**63, got {value!r}", key=where)
            elif key == "laws":
                laws = [value] if isinstance(value, str) else value
                if not isinstance(laws, list) or not laws:
                    raise ConfigError(f"{where}: expected a non-empty list of laws, got {value!r}", key=where)
                for i, law in enumerate(laws):
                    if law not in LAWS:
                        raise ConfigError(f"{where}[{i}]: got {law!r}; allowed: {', '.join(map(repr, LAWS))}",
                                          key=f"{where}[{i}]")
                if len(set(laws)) != len(laws):
                    raise ConfigError(f"{where}: a law is listed twice: {laws!r}", key=where)
                v[key] = tuple(laws)
            elif key in ("perturbations", "chunk_size"):  # indices of int32 arrays
                v[key] = _int(where, value, 1, INT32_MAX)
            elif key == "lane":  # bounded far below an int32 by the block's memory (plan.MAX_BLOCK_BYTES)
                v[key] = _int(where, value, 1)
            elif key == "record":
                v[key] = _int(where, value, 0, INT32_MAX)
            elif key == "spread":
                levels = value if isinstance(value, list) else [value]
                if not levels:
                    raise ConfigError(f"{where}: expected a spread or a non-empty list of levels", key=where)
                v[key] = tuple(_level(f"{where}[{i}]" if isinstance(value, list) else where, s)
                               for i, s in enumerate(levels))
            elif key == "distribution":
                if value not in ("uniform", "normal"):
                    raise ConfigError(f"{where}: got {value!r}; allowed: 'uniform', 'normal'", key=where)
                v[key] = value
            elif key in ("per_seed", "nominal_first"):
                v[key] = _bool(where, value)
            elif key == "initial_spread":
                if not isinstance(value, list) or len(value) != 3:
                    raise ConfigError(f"{where}: expected a list of 3 numbers (m, m, rad), got {value!r}", key=where)
                v[key] = tuple(check_number(f"{where}[{i}]", x, float, {"nonnegative": True})
                               for i, x in enumerate(value))
            elif key == "gains":
                sets = [value] if isinstance(value, Mapping) else value
                if not isinstance(sets, list):
                    raise ConfigError(f"{where}: expected a list of tables of [controller] keys, got {value!r}",
                                      key=where)
                v[key] = tuple(_gain_table(f"{where}[{i}]", t) for i, t in enumerate(sets))
            elif key == "grid":
                if not isinstance(value, Mapping):
                    raise ConfigError(f"{where}: expected a table key = [values...], got {value!r}", key=where)
                grid = {}
                for k, vals in value.items():
                    _gain_key(f"{where}.{k}", k)
                    if not isinstance(vals, list) or not vals:
                        raise ConfigError(f"{where}.{k}: expected a non-empty list of values, got {vals!r}",
                                          key=f"{where}.{k}")
                    grid[k] = tuple(vals)
                v[key] = grid
            else:
                raise ConfigError(f"{where}: unknown key; allowed keys in [{name}]: {', '.join(cls.KEYS)}",
                                  key=where)
        return cls(**v)

    def user_keys(self) -> set:
        """Gain-set keys that are not built-in gains: a user law's param names."""
        keys = {k for table in self.gains for k in table} | set(self.grid)
        return keys - set(GAIN_KEYS)

    def check(self, cfg: Config) -> None:
        from .plan import make_plan

        if cfg.controller.law in BUILTIN_LAWS and self.user_keys():
            return  # a user law's params: checked by make_plan against the law it runs with (law=)
        make_plan(cfg, self)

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
