"""Integrators as values: :class:`RK4` (fixed steps of dt) and :class:`Adaptive`
(an embedded pair with error control inside each wave-hold interval, :mod:`jaxusv.sim.adaptive`).

A config's ``simulation.integrator`` (``"auto"`` included) is resolved once, by
:meth:`jaxusv.config.Config.integrator`, into one of them; :class:`~jaxusv.sim.rollout.Settings`
carries it and the rollout, the reports and the bench read it.
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax

from . import adaptive


@dataclasses.dataclass(frozen=True)
class RK4:
    """The classic fourth-order Runge-Kutta method with fixed steps of ``Settings.dt``."""

    name: ClassVar[str] = "rk4"

    @staticmethod
    def step(f, t, x, dt):
        """One step of x' = f(t, x) for a pytree x; ``f`` returns (x', aux).
        Returns (x_next, aux of the first stage)."""
        add = lambda a, b, c: jax.tree_util.tree_map(lambda ai, bi: ai + c * bi, a, b)
        k1, aux = f(t, x)
        k2, _ = f(t + 0.5 * dt, add(x, k1, 0.5 * dt))
        k3, _ = f(t + 0.5 * dt, add(x, k2, 0.5 * dt))
        k4, _ = f(t + dt, add(x, k3, dt))
        x_next = jax.tree_util.tree_map(
            lambda xi, a, b, c, d: xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d), x, k1, k2, k3, k4)
        return x_next, aux

    def describe(self) -> dict:
        return {"integrator": self.name}


@dataclasses.dataclass(frozen=True)
class Adaptive:
    """Error-controlled substeps of an embedded pair (``"dopri5"`` or ``"bosh3"``), RMS error
    norm against ``atol + rtol |x|``, at most ``max_substeps`` attempts per hold interval."""

    pair: str = "dopri5"
    rtol: float = 1e-10
    atol: float = 1e-10
    max_substeps: int = 100_000
    name: ClassVar[str] = "adaptive"

    def __post_init__(self):
        if self.pair not in adaptive.PAIRS:
            raise ValueError(f"Adaptive: pair must be one of {tuple(adaptive.PAIRS)}, got {self.pair!r}")
        if not (self.rtol > 0 and self.atol > 0 and self.max_substeps >= 1):
            raise ValueError(f"Adaptive: rtol, atol must be > 0 and max_substeps >= 1, got {self}")

    @property
    def tableau(self) -> adaptive.Tableau:
        return adaptive.PAIRS[self.pair]

    @property
    def controller(self) -> adaptive.Controller:
        return adaptive.Controller(rtol=self.rtol, atol=self.atol, max_substeps=self.max_substeps)

    def describe(self) -> dict:
        return {"integrator": self.name, "pair": self.pair, "rtol": self.rtol, "atol": self.atol,
                "max_substeps": self.max_substeps}


Integrator = RK4 | Adaptive
NAMES = ("rk4", "adaptive")


def named(name: str, **tolerances) -> Integrator:
    """``"rk4"`` -> RK4(), ``"adaptive"`` -> Adaptive(**tolerances)."""
    if name == "rk4":
        return RK4()
    if name == "adaptive":
        return Adaptive(**tolerances)
    raise ValueError(f"integrator must be one of {NAMES} (or an RK4 / Adaptive object), got {name!r}")
