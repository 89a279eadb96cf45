"""The ``[tuning]`` config section: a frozen dataclass validated once at the edge and
registered in :data:`jaxusv.config.EXTRA_SECTIONS` at import."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Mapping, Optional

import numpy as np

from .. import config as config_mod
from ..config import Config, ConfigError
from ..model import stability
from ..model.control import Gains

#: The fields of :class:`~jaxusv.model.control.Gains` that [tuning] may free, in ``Gains._fields`` order
#: (the order of every coordinate vector: labels, history, finite-difference directions).
TUNABLE = tuple(name for name in Gains._fields if name in ("eps", "beta", "ks"))
MODES = ("auto", "reverse", "forward", "fd", "es")
FALLBACKS = ("fd", "es")
OPTIMIZERS = ("adam", "sgd")
SCHEDULES = ("constant", "cosine", "exponential")
#: The largest tuning.seed: the held-out Monte Carlo runs on seed 2**40 + seed, which must stay below 2**63.
SEED_MAX = 2**63 - 1 - 2**40
#: What the loop does with a step that would give up the region (docs/TUNING.md, "Region keeping").
REGION_STEPS = ("backtrack", "refuse")


def _opt(default, **meta):
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class _Keys:
    """The [tuning] keys validated by :func:`jaxusv.config.parse_section` (all but ``free``)."""

    beta: Optional[tuple] = field(default=None, metadata={"len": 3, "positive": True})  # initial; default [controller]
    eps: Optional[float] = _opt(None, positive=True)
    ks: Optional[tuple] = field(default=None, metadata={"len": 3, "positive": True})
    w: tuple = field(default=(1.0, 1.0, 1.0), metadata={"len": 3, "nonnegative": True})
    lambda_region: float = _opt(1e-4, nonnegative=True)
    mode: str = _opt("auto", choices=MODES)
    fallback: str = _opt("fd", choices=FALLBACKS)              # auto: the estimator of an exploded iteration
    explosion_step: float = _opt(0.05, positive=True)          # relative gain step of the explosion test
    explosion_ratio: float = _opt(1.0, positive=True)          # refused: predicted |change| > ratio x cost
    es_directions: int = _opt(0, nonnegative=True)             # es: direction pairs (0: one per coordinate)
    barrier: bool = True                                       # the reference-speed barrier on eps
    barrier_margin: float = _opt(0.5, positive=True)           # eps <= margin x eps_max (docs/TUNING.md)
    region_keeping: float = _opt(0.05, nonnegative=True)       # max drop of the in-region fraction after entry
    region_step: str = _opt("backtrack", choices=REGION_STEPS)  # backtrack: halve a step until it keeps the region
    backtracks: int = _opt(3, nonnegative=True, maximum=30)     # halvings tried before a step is dropped
    screen: int = _opt(0, nonnegative=True, maximum=100000)     # random candidates screened for the start (0: none)
    optimizer: str = _opt("adam", choices=OPTIMIZERS)
    learning_rate: float = _opt(0.5, positive=True)            # log-gain: 0.5 is a 65 % step
    schedule: str = _opt("cosine", choices=SCHEDULES)
    final_lr_fraction: float = _opt(0.2, positive=True)
    clip_norm: float = _opt(1.0, positive=True)
    iterations: int = _opt(30, nonnegative=True)
    seeds_per_iteration: int = _opt(8, positive=True)
    horizon: Optional[float] = _opt(None, positive=True)       # s; default simulation.t_final
    perturbation: float = _opt(0.1, nonnegative=True)          # relative uniform spread, hydrodynamic coefficients
    seed: Optional[int] = _opt(None, nonnegative=True, maximum=SEED_MAX)  # default simulation.seed
    fd_step: float = _opt(0.05, positive=True)
    stability_margin: float = _opt(0.98, positive=True)
    checkpoint_every: int = _opt(5, positive=True)
    eval_trajectories: int = _opt(32, nonnegative=True)
    eval_horizon: Optional[float] = _opt(None, positive=True)  # s; default simulation.t_final
    random_search: bool = True
    random_search_range: float = _opt(3.0, positive=True)
    allow_continuous: bool = False
    max_steps: float = _opt(1e11, positive=True)               # trajectory-steps a run may take (.work)


def _bounds(name: str, raw) -> tuple:
    """``[tuning.bounds]``: {param: [lo, hi]} (numbers, or lists per element) as ((param, lo, hi), ...)."""
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{name}.bounds: expected a table of param = [lo, hi], got {raw!r}", key=f"{name}.bounds")
    out = []
    for param, box in raw.items():
        where = f"{name}.bounds.{param}"
        if not (isinstance(box, (list, tuple)) and len(box) == 2):
            raise ConfigError(f"{where}: expected [lo, hi] (numbers, or lists per element), got {box!r}", key=where)
        try:
            lo, hi = (np.asarray(b, np.float64) for b in box)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected [lo, hi] of numbers, got {box!r}", key=where) from None
        if lo.ndim > 1 or hi.ndim > 1 or np.isnan(lo).any() or np.isnan(hi).any() or not np.all(lo < hi):
            raise ConfigError(f"{where}: expected lo < hi (numbers, or lists per element), got {box!r}", key=where)
        out.append((str(param), lo.tolist(), hi.tolist()))
    return tuple(out)


@dataclass(frozen=True)
class Tuning(_Keys):
    free: tuple = TUNABLE
    bounds: tuple = ()  # ((param, lo, hi), ...) from [tuning.bounds], in the param's units

    @classmethod
    def from_table(cls, name: str, raw: Mapping) -> "Tuning":
        raw = dict(raw)
        allowed = ["free", "bounds"] + [config_mod.key_name(f) for f in dataclasses.fields(_Keys)]
        for key in raw:
            if key not in allowed:
                raise ConfigError(f"{name}.{key}: unknown key; allowed keys in [{name}]: {', '.join(allowed)}")
        free = raw.pop("free", cls.free)
        if isinstance(free, str):
            free = [free]
        if (not isinstance(free, (list, tuple)) or not free
                or any(not isinstance(g, str) or not g.isidentifier() for g in free)):
            raise ConfigError(f"{name}.free: expected a non-empty list of param names (the built-in laws: "
                              f"{list(TUNABLE)}), got {free!r}")
        if len(set(free)) != len(free):
            raise ConfigError(f"{name}.free: repeated gain in {free!r}")
        bounds = _bounds(name, raw.pop("bounds", {}))
        for param, _, _ in bounds:
            if param not in free:
                raise ConfigError(f"{name}.bounds.{param}: not a free param (tuning.free = {list(free)})",
                                  key=f"{name}.bounds.{param}")
        base = config_mod.parse_section(name, _Keys, raw)
        values = {f.name: getattr(base, f.name) for f in dataclasses.fields(_Keys)}
        # the built-in laws' gains in Gains._fields order (the order of every coordinate vector); a user law's as given
        free = tuple(g for g in TUNABLE if g in free) if set(free) <= set(TUNABLE) else tuple(free)
        tc = cls(free=free, bounds=bounds, **values)
        if not tc.stability_margin < 1.0:
            raise ConfigError(f"{name}.stability_margin: must lie in (0, 1), got {tc.stability_margin!r}")
        if not tc.perturbation < 1.0:
            raise ConfigError(f"{name}.perturbation: a relative spread must be < 1, got {tc.perturbation!r}")
        if not tc.random_search_range > 1.0:
            raise ConfigError(f"{name}.random_search_range: must be > 1 (a factor), got {tc.random_search_range!r}")
        if not tc.barrier_margin <= 1.0:
            raise ConfigError(f"{name}.barrier_margin: must lie in (0, 1], got {tc.barrier_margin!r}")
        if not tc.region_keeping <= 1.0:
            raise ConfigError(f"{name}.region_keeping: a drop of a fraction, in [0, 1]; got {tc.region_keeping!r}")
        if not tc.explosion_step < 1.0:
            raise ConfigError(f"{name}.explosion_step: a relative gain step, must be < 1; got {tc.explosion_step!r}")
        if not tc.final_lr_fraction <= 1.0:
            raise ConfigError(f"{name}.final_lr_fraction: must lie in (0, 1], got {tc.final_lr_fraction!r}")
        return tc

    def check(self, cfg: Config) -> None:
        ctl, sim = cfg.controller, cfg.simulation
        if ctl.law == "rc" and "ks" in self.free:
            raise ConfigError("tuning.free: 'ks' has no effect with controller.law = 'rc' (no switching term)")
        lag = any(T > 0 for T in cfg.actuator.time_constant)
        if ctl.sampling == "continuous" and not lag and not self.allow_continuous:
            raise ConfigError(
                "tuning: the input metrics of the continuous-mode loop depend on dt (R13); tune with "
                "controller.sampling = \"sampled\" (e.g. period = 0.005) or an actuator lag (R14), "
                "or set tuning.allow_continuous = true")
        for key in ("horizon", "eval_horizon"):
            T = getattr(self, key)
            if T is not None and abs(T / sim.dt - round(T / sim.dt)) > 1e-6 * max(1.0, T / sim.dt):
                raise ConfigError(f"tuning.{key}: {T:g} s must be a whole number of dt = {sim.dt:g} s steps")
        if self.seed is None and sim.seed > SEED_MAX:
            raise ConfigError(f"simulation.seed: tuning draws its held-out samples from 2**40 + seed; with a "
                              f"[tuning] section it must be <= {SEED_MAX} (or set tuning.seed)", key="simulation.seed")
        if self.mode in ("auto", "fd", "es") and self.fd_step > 1.0:
            raise ConfigError(f"tuning.fd_step: {self.fd_step:g} is a step in log-gain; must be <= 1")
        feasible = (all(0.0 < s < R for s, R in zip(ctl.sigma, cfg.region.bounds()))
                    and all(0.0 <= o <= 1.0 for o in ctl.omega)
                    and min(stability.inertias(cfg.vessel.params())) > 0)
        # a built-in law's gains: their model-derived box and the run's size are checked here; the params of a
        # user law (controller.law = "module:attribute", or a Law given to jaxusv.tuning.run) when the law is known
        if feasible and self.builtin_free and ctl.law in ("rc", "nttc"):  # otherwise Config.check names the culprit
            from .space import space
            from .work import check_work

            space(cfg, self)  # initial values inside the feasible box
            check_work(cfg, self)  # what cannot finish or fit is refused before anything compiles
        for key in ("horizon", "eval_horizon"):  # after the size check, which names a run that cannot finish
            T = getattr(self, key)
            if T is not None and T > sim.t_final * (1 + 1e-12):
                raise ConfigError(f"tuning.{key}: {T:g} s is longer than the scenario, simulation.t_final = "
                                  f"{sim.t_final:g} s; shorten it or raise simulation.t_final", key=f"tuning.{key}")

    @property
    def builtin_free(self) -> bool:
        """Whether every free name is a built-in law's tunable gain (``TUNABLE``)."""
        return set(self.free) <= set(TUNABLE)

    def bound(self, param: str):
        """(lo, hi) of ``[tuning.bounds]`` for ``param``, or None."""
        return next(((lo, hi) for p, lo, hi in self.bounds if p == param), None)

    def to_dict(self) -> dict:
        out = {"free": list(self.free)}
        if self.bounds:
            out["bounds"] = {p: [lo, hi] for p, lo, hi in self.bounds}
        for f in dataclasses.fields(_Keys):
            v = getattr(self, f.name)
            if v is not None:
                out[f.name] = list(v) if isinstance(v, tuple) else v
        return out


config_mod.EXTRA_SECTIONS["tuning"] = Tuning


def section(cfg: Config) -> Tuning:
    """The config's [tuning] section; without one, its defaults, checked against ``cfg`` like a
    written section (so a config the written defaults would refuse is refused here too)."""
    if "tuning" in cfg.extra:
        return cfg.extra["tuning"]
    tc = Tuning()
    tc.check(cfg)
    return tc
