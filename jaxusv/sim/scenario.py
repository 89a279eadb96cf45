"""From a validated :class:`~jaxusv.config.Config` to the static :class:`Settings`
and numeric :class:`Params` the rollout takes."""
from __future__ import annotations

import os
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import laws
from ..model import trajectory as tj
from ..model import vessel as vs
from ..config import Config, ConfigError
from ..model import law as lw
from ..model.control import Gains
from ..model.control import check_user as check_user_law
from ..model.law import ControllerParams, Law
from ..model.region import RegionParams
from .rollout import InitialState, Params, Settings, integration
from ..model.trajectory import TrajectoryParams
from ..model.waves import WaveParams


def check_precision(precision: str) -> None:
    """float64 needs JAX's x64 mode, which a library must not switch on behind the user's
    back; float32 runs either way (all leaves are cast)."""
    if precision == "float64" and not jax.config.jax_enable_x64:
        raise ConfigError(
            'simulation.precision: "float64" needs JAX\'s 64-bit mode; run '
            'jax.config.update("jax_enable_x64", True) before any JAX computation '
            '(the jaxusv command line does), or set simulation.precision = "float32"',
            key="simulation.precision")


def resolve_law(cfg: Config, law: Optional[Law] = None, law_fn: Optional[Callable] = None) -> Law:
    """The law a run of ``cfg`` uses, params and initial state filled in (:func:`jaxusv.laws.for_config`)."""
    return laws.for_config(cfg, law, law_fn)


def settings(cfg: Config, trajectory_fn: Optional[Callable] = None, law_fn: Optional[Callable] = None, *,
             law: Optional[Law] = None, record: bool = True, wave_hold: int = 1) -> Settings:
    """The static settings of ``cfg``; a user ``trajectory_fn`` replaces the config's trajectory
    kind, a ``law`` (a :class:`~jaxusv.model.law.Law`) or a ``law_fn`` the ``controller.law``;
    each is checked once here (a wrong shape or structure is one line naming the law)."""
    sim, ctl = cfg.simulation, cfg.controller
    check_precision(sim.precision)
    the_law = resolve_law(cfg, law, law_fn)
    if trajectory_fn is not None or not the_law.builtin:
        p, dtype = params(cfg, the_law), jnp.dtype(sim.precision)
    if trajectory_fn is not None:
        tj.check_user(trajectory_fn, p.trajectory, dtype)
    if not the_law.builtin:
        eta0_fn = tj.resolve(cfg.trajectory.kind, cfg.trajectory.curve_yaw, trajectory_fn)
        if law_fn is not None:
            check_user_law(law_fn, eta0_fn, p.vessel, p.trajectory, p.region, p.gains, dtype)
        else:
            try:
                lw.check(the_law, eta0_fn, p.vessel, p.trajectory, p.region, p.control.tau_max, p.gains,
                         p.initial.theta_hat, dtype)
            except lw.LawError as e:
                if law is None:  # named in the config: the config's key is the culprit
                    raise ConfigError(f"controller.law: {e}", key="controller.law") from None
                raise
    return Settings(
        law=the_law,
        trajectory=cfg.trajectory.kind,
        curve_yaw=cfg.trajectory.curve_yaw,
        trajectory_fn=trajectory_fn,
        dt=sim.dt,
        n_steps=int(round(sim.t_final / sim.dt)),
        record_every=sim.record_every,
        sampling=ctl.sampling,
        period_steps=int(round(ctl.period / sim.dt)),
        waves=cfg.waves.enabled,
        wave_hold=wave_hold,
        lag=any(T > 0 for T in cfg.actuator.time_constant),
        dtype=sim.precision,
        divergence_bound=sim.divergence_bound,
        **integration(cfg),
        record=record,
    )


#: Values recorded per sample besides the law's state: t, eta, nu, tau, delta_eta.
RECORD_WIDTH = 1 + 3 + 3 + 3 + 3
#: A run may plan to hold at most this fraction of the machine's memory in recorded samples.
MEMORY_FRACTION = 0.5


def physical_memory() -> Optional[int]:
    """Bytes of RAM (POSIX sysconf: Linux and macOS), or None where it cannot be read."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_size(s: Settings, n_trajectories: int = 1, where: str = "simulation.record_every") -> int:
    """Bytes the recorded samples of ``n_trajectories`` runs will take; refuse, before anything
    compiles, a run whose records cannot fit in memory (the message gives the estimate)."""
    if not s.record:
        return 0
    n = n_trajectories * s.n_samples * (RECORD_WIDTH + s.law.state_size) * jnp.dtype(s.dtype).itemsize
    ram = physical_memory()
    if ram and n > MEMORY_FRACTION * ram:
        raise ConfigError(
            f"{where}: recording {s.n_samples:,} samples x {n_trajectories} trajectories needs ~{n / 2**30:.3g} GiB, "
            f"more than half of this machine's {ram / 2**30:.3g} GiB; raise {where} or shorten the run",
            key=where)
    return n


def gains(cfg: Config) -> Gains:
    """The controller gains of a config as float64 NumPy leaves (K_s resolved: unset means its lower bound)."""
    return laws.config_gains(cfg)


def control(cfg: Config) -> ControllerParams:
    """``Params.control``: the config's kp, eps, tau_max as float64 NumPy leaves."""
    f = lambda x: np.asarray(x, np.float64)
    ctl = cfg.controller
    return ControllerParams(kp=f(ctl.kp), eps=f(ctl.eps), tau_max=f(ctl.tau_max))


def params(cfg: Config, law: Optional[Law] = None) -> Params:
    """Numeric parameters as float64 NumPy leaves (cast to the run's dtype inside the rollout);
    ``law``: the run's law (:func:`resolve_law`; default that of ``cfg``), whose params are
    ``Params.gains`` and whose state is ``Params.initial.theta_hat``."""
    f = lambda x: np.asarray(x, np.float64)
    law = law if law is not None else resolve_law(cfg)
    vessel = vs.VesselParams(*map(f, cfg.vessel.params()))
    reg, tr, w = cfg.region, cfg.trajectory, cfg.waves
    return Params(
        vessel=vessel,
        trajectory=TrajectoryParams(f(tr.speed), f(tr.amplitude), f(tr.frequency), f(tr.phase_time), f(tr.t_switch)),
        region=RegionParams(f(reg.radius), f(reg.yaw_bound), f(reg.scaling)),
        gains=law.params,
        waves=WaveParams(f(w.sigma), f(w.lambda_), f(w.omega0), f(w.intensity)),
        time_constant=f(cfg.actuator.time_constant),
        initial=InitialState(f(cfg.initial.eta), f(cfg.initial.nu), law.state),
        control=control(cfg),
    )


def build(cfg: Config, trajectory_fn: Optional[Callable] = None, record: bool = True, *,
          law_fn: Optional[Callable] = None, law: Optional[Law] = None):
    """(Settings, Params) for one config (``trajectory_fn``, ``law``, ``law_fn``: see :func:`settings`)."""
    s = settings(cfg, trajectory_fn, law_fn, law=law, record=record)
    return s, params(cfg, s.law)
