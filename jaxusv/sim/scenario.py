"""From a validated :class:`~jaxusv.config.Config` to the static :class:`Settings`
and numeric :class:`Params` the rollout takes."""
from __future__ import annotations

import os
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..model import trajectory as tj
from ..model import vessel as vs
from ..config import Config, ConfigError
from ..model.control import Gains
from ..model.control import check_user as check_user_law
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


def settings(cfg: Config, trajectory_fn: Optional[Callable] = None, law_fn: Optional[Callable] = None, *,
             record: bool = True, wave_hold: int = 1) -> Settings:
    """The static settings of ``cfg``; a user ``trajectory_fn`` / ``law_fn`` replaces the config's
    trajectory kind / ``controller.law`` (the law is then named ``"user"``), each checked once here."""
    sim, ctl = cfg.simulation, cfg.controller
    check_precision(sim.precision)
    if trajectory_fn is not None or law_fn is not None:
        p, dtype = params(cfg), jnp.dtype(sim.precision)
    if trajectory_fn is not None:
        tj.check_user(trajectory_fn, p.trajectory, dtype)
    if law_fn is not None:
        eta0_fn = tj.resolve(cfg.trajectory.kind, cfg.trajectory.curve_yaw, trajectory_fn)
        check_user_law(law_fn, eta0_fn, p.vessel, p.trajectory, p.region, p.gains, dtype)
    return Settings(
        law="user" if law_fn is not None else ctl.law,
        law_fn=law_fn,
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


#: Values recorded per sample: t, eta, nu, tau, delta_eta, theta_hat.
RECORD_WIDTH = 1 + 3 + 3 + 3 + 3 + 8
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
    n = n_trajectories * s.n_samples * RECORD_WIDTH * jnp.dtype(s.dtype).itemsize
    ram = physical_memory()
    if ram and n > MEMORY_FRACTION * ram:
        raise ConfigError(
            f"{where}: recording {s.n_samples:,} samples x {n_trajectories} trajectories needs ~{n / 2**30:.3g} GiB, "
            f"more than half of this machine's {ram / 2**30:.3g} GiB; raise {where} or shorten the run",
            key=where)
    return n


def gains(cfg: Config) -> Gains:
    """The controller gains of a config as float64 NumPy leaves (K_s resolved, R7)."""
    f = lambda x: np.asarray(x, np.float64)
    ctl = cfg.controller
    return Gains(kp=f(ctl.kp), eps=f(ctl.eps), beta=f(ctl.beta), gamma=f(ctl.gamma), omega=f(ctl.omega),
                 sigma=f(ctl.sigma), ks=f(ctl.ks_resolved(cfg.region)), tau_max=f(ctl.tau_max))


def params(cfg: Config) -> Params:
    """Numeric parameters as float64 NumPy leaves (cast to the run's dtype inside the rollout)."""
    f = lambda x: np.asarray(x, np.float64)
    vessel = vs.VesselParams(*map(f, cfg.vessel.params()))
    reg, tr, w = cfg.region, cfg.trajectory, cfg.waves
    theta0 = cfg.initial.theta_hat
    if theta0 == "true":  # R9
        theta0 = [getattr(vessel, n) for n in vs.THETA_NAMES]
    return Params(
        vessel=vessel,
        trajectory=TrajectoryParams(f(tr.speed), f(tr.amplitude), f(tr.frequency), f(tr.phase_time), f(tr.t_switch)),
        region=RegionParams(f(reg.radius), f(reg.yaw_bound), f(reg.scaling)),
        gains=gains(cfg),
        waves=WaveParams(f(w.sigma), f(w.lambda_), f(w.omega0), f(w.intensity)),
        time_constant=f(cfg.actuator.time_constant),
        initial=InitialState(f(cfg.initial.eta), f(cfg.initial.nu), f(theta0)),
    )


def build(cfg: Config, trajectory_fn: Optional[Callable] = None, record: bool = True, *,
          law_fn: Optional[Callable] = None):
    """(Settings, Params) for one config (``trajectory_fn``, ``law_fn``: see :func:`settings`)."""
    return settings(cfg, trajectory_fn, law_fn, record=record), params(cfg)
