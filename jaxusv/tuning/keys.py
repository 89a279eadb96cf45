"""The keys of the ``[tuning]`` config section: :class:`TuningKeys`, parsed and validated key by
key (``free`` and ``bounds`` here, the others by :func:`jaxusv.config.parse_section` from their
field metadata).

The section checked against the rest of the config (the box of the free gains and the size of
the run) is :class:`jaxusv.tuning.section.Tuning`."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Mapping, Optional

import numpy as np

from .. import config as config_mod
from ..config import ConfigError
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

    beta: Optional[tuple] = field(default=None, metadata={"len": 3, "positive": True, "help": "initial beta_v; unset: [controller] beta"})
    eps: Optional[float] = _opt(None, positive=True, help="initial epsilon; unset: [controller] eps")
    ks: Optional[tuple] = field(default=None, metadata={"len": 3, "positive": True, "help": "initial K_s; unset: [controller] ks or its lower bound"})
    w: tuple = field(default=(1.0, 1.0, 1.0), metadata={"len": 3, "nonnegative": True, "help": "weights w_i of the input terms (rms_tau_i / tau_max_i)^2 of the cost"})
    lambda_region: float = _opt(1e-4, nonnegative=True, help="weight of the mean region potential in the cost")
    mode: str = _opt("auto", choices=MODES, help="gradient estimator: \"auto\" (pathwise with an explosion test and a fallback), \"reverse\", \"forward\", \"fd\" (central differences), \"es\" (antithetic Gaussian smoothing)")
    fallback: str = _opt("fd", choices=FALLBACKS, help="estimator of an iteration whose pathwise gradient the explosion test refuses (auto mode)")
    explosion_step: float = _opt(0.05, positive=True, help="relative gain step of the explosion test")
    explosion_ratio: float = _opt(1.0, positive=True, help="a pathwise gradient is refused when it predicts a change above this times the cost for that step")
    es_directions: int = _opt(0, nonnegative=True, help="direction pairs of es; 0: one per coordinate")
    barrier: bool = _opt(True, help="cap eps at barrier_margin times the reference-speed barrier eps_max, derived from the model")
    barrier_margin: float = _opt(0.5, positive=True, help="eps <= barrier_margin x eps_max; in (0, 1]")
    region_keeping: float = _opt(0.05, nonnegative=True, help="refuse gains whose in-region fraction after entry falls more than this below the initial gains'; in [0, 1]")
    region_step: str = _opt("backtrack", choices=REGION_STEPS, help="\"backtrack\": a step that loses the region is halved until it keeps it (at most backtracks times); \"refuse\": it is dropped")
    backtracks: int = _opt(3, nonnegative=True, maximum=30, help="halvings of a step tried before it is dropped (region_step = \"backtrack\")")
    screen: int = _opt(0, nonnegative=True, maximum=100000, help="random candidates that keep the region screened for the starting point, counted in the budget (0: start from the initial gains)")
    optimizer: str = _opt("adam", choices=OPTIMIZERS, help="optax optimiser on the log-gains")
    learning_rate: float = _opt(0.5, positive=True, help="step size in log-gain (0.5 is a factor 1.65)")
    schedule: str = _opt("cosine", choices=SCHEDULES, help="learning-rate schedule over the iterations")
    final_lr_fraction: float = _opt(0.2, positive=True, help="final learning rate as a fraction of learning_rate (cosine, exponential); in (0, 1]")
    clip_norm: float = _opt(1.0, positive=True, help="global-norm clip of the gradient")
    iterations: int = _opt(30, nonnegative=True, help="optimisation iterations")
    seeds_per_iteration: int = _opt(8, positive=True, help="training samples (wave seed and perturbed vessel) per iteration, drawn afresh every iteration")
    horizon: Optional[float] = _opt(None, positive=True, help="training horizon, s, a whole number of dt; unset: simulation.t_final")
    perturbation: float = _opt(0.1, nonnegative=True, help="relative uniform spread of the hydrodynamic coefficients in training; < 1")
    seed: Optional[int] = _opt(None, nonnegative=True, maximum=SEED_MAX, help="seed of the training draws, the random search and the held-out set; unset: simulation.seed")
    fd_step: float = _opt(0.05, positive=True, help="step in log-gain of the finite differences; <= 1")
    stability_margin: float = _opt(0.98, positive=True, help="beta stays below this times the sampling / fixed-step stability bound of the lightest perturbed vessel; in (0, 1)")
    checkpoint_every: int = _opt(5, positive=True, help="iterations between checkpoints")
    eval_trajectories: int = _opt(32, nonnegative=True, help="held-out trajectories of the final comparison (0: none)")
    eval_horizon: Optional[float] = _opt(None, positive=True, help="held-out horizon, s; unset: simulation.t_final")
    random_search: bool = _opt(True, help="also run a random search with the tuner's rollout budget, for comparison")
    random_search_range: float = _opt(3.0, positive=True, help="random-search candidates lie within this factor of the initial gains; > 1")
    allow_continuous: bool = _opt(False, help="allow tuning the continuous law without an actuator lag, whose input metrics depend on dt")
    max_steps: float = _opt(1e11, positive=True, help="trajectory-steps a run may take; a larger run is refused before anything compiles")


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
class TuningKeys(_Keys):
    """The keys of ``[tuning]`` (each field's ``help`` is its meaning)."""

    free: tuple = _opt(TUNABLE, help="the law's params to tune (for RC and NTTC a subset of eps, beta, ks); the others stay fixed")
    bounds: tuple = _opt((), table_default="{}", type="table of [lo, hi]", help="[tuning.bounds]: a table param = [lo, hi] (numbers, or lists per element) of per-param boxes, in the param's units")

    @classmethod
    def from_table(cls, name: str, raw: Mapping) -> "TuningKeys":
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
