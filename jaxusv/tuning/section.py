"""The ``[tuning]`` config section, :class:`Tuning`: its keys (:mod:`.keys`) checked against the
rest of the config (the feasible box of the free gains, :func:`.space.space`, and the size of the
run, :func:`.work.check_work`).

The package hands the section to the config with :data:`SECTIONS`
(``jaxusv.load_config(..., sections=jaxusv.tuning.SECTIONS)``); :func:`section` is the section of
a config, parsed there if the config was loaded without it."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import Config, ConfigError
from ..model import stability
from .keys import (FALLBACKS, MODES, OPTIMIZERS, REGION_STEPS, SCHEDULES, SEED_MAX,  # noqa: F401 (the section's constants)
                   TUNABLE, TuningKeys)
from .space import space
from .work import check_work


@dataclass(frozen=True)
class Tuning(TuningKeys):
    """The ``[tuning]`` section (:class:`.keys.TuningKeys`), checked against its config."""

    def check(self, cfg: Config) -> None:
        ctl, sim = cfg.controller, cfg.simulation
        if ctl.law == "rc" and "ks" in self.free:
            raise ConfigError("tuning.free: 'ks' has no effect with controller.law = 'rc' (no switching term)")
        lag = any(T > 0 for T in cfg.actuator.time_constant)
        if ctl.sampling == "continuous" and not lag and not self.allow_continuous:
            raise ConfigError(
                "tuning: the input metrics of the continuous-mode loop depend on dt (fixed steps do not resolve its fast "
                "mode); tune with controller.sampling = \"sampled\" (e.g. period = 0.005) or an actuator lag "
                "(actuator.time_constant), "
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
            space(cfg, self)  # initial values inside the feasible box
            check_work(cfg, self)  # what cannot finish or fit is refused before anything compiles
        for key in ("horizon", "eval_horizon"):  # after the size check, which names a run that cannot finish
            T = getattr(self, key)
            if T is not None and T > sim.t_final * (1 + 1e-12):
                raise ConfigError(f"tuning.{key}: {T:g} s is longer than the scenario, simulation.t_final = "
                                  f"{sim.t_final:g} s; shorten it or raise simulation.t_final", key=f"tuning.{key}")



#: The section this package owns, as ``jaxusv.load_config(..., sections=)`` takes it.
SECTIONS = {"tuning": Tuning}


def section(cfg: Config) -> Tuning:
    """The config's [tuning] section (parsed and checked here if ``cfg`` holds it unparsed); without
    one, its defaults, checked against ``cfg`` like a written section (so a config the written
    defaults would refuse is refused here too)."""
    cfg = cfg.with_sections(SECTIONS)
    if "tuning" in cfg.extra:
        return cfg.extra["tuning"]
    tc = Tuning()
    tc.check(cfg)
    return tc
