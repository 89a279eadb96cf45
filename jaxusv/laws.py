"""The laws a run can use, as :class:`~jaxusv.model.law.Law` values: the built-in :data:`RC` and
:data:`NTTC`, a user's law named ``"module:attribute"`` in ``controller.law``, or a ``law_fn``.

:func:`for_config` turns a config (and an optional Python law) into the one law a run uses,
with its params and initial state filled in: the built-in laws take the config's
``[controller]`` gains and ``initial.theta_hat``; a user law its own defaults with
``[controller.params]`` applied by name.  This is the only place strings become laws.
"""
from __future__ import annotations

import dataclasses
import functools
import importlib
import os
import sys
import weakref
from typing import Callable, Optional

import numpy as np

from .config import BUILTIN_LAWS, Config, ConfigError, is_law_spec
from .model import control
from .model import vec
from .model import vessel as vs
from .model.control import Gains
from .model.law import Law, LawContext, LawError, checked_param


def config_gains(cfg: Config) -> Gains:
    """The controller gains of a config as float64 NumPy leaves (K_s resolved: unset means its lower bound)."""
    f = lambda x: np.asarray(x, np.float64)
    ctl = cfg.controller
    return Gains(kp=f(ctl.kp), eps=f(ctl.eps), beta=f(ctl.beta), gamma=f(ctl.gamma), omega=f(ctl.omega),
                 sigma=f(ctl.sigma), ks=f(ctl.ks_resolved(cfg.region)), tau_max=f(ctl.tau_max))


def config_theta_hat(cfg: Config) -> np.ndarray:
    """initial.theta_hat (8,), the vessel's values for "true"."""
    theta0 = cfg.initial.theta_hat
    if theta0 == "true":
        vessel = cfg.vessel.params()
        theta0 = [getattr(vessel, n) for n in vs.THETA_NAMES]
    return np.asarray(theta0, np.float64)


def _builtin(name: str) -> Law:
    def fn(params, ctx: LawContext, t, eta, nu, z):
        """The law with arrays in and out: (tau (3,), theta_hat_dot (8,))."""
        eta0_fn = lambda traj, t_, e_: vec.of(ctx.eta0(t_, vec.stack(vec.of(e_, 3))), 3)
        out = control.control(name, eta0_fn, ctx.vessel, ctx.trajectory, ctx.region, params, t, eta, nu, z)
        return out.tau, out.theta_hat_dot

    fn.__name__ = fn.__qualname__ = f"{name}_law"
    return Law(name, fn, config_gains(Config()), np.zeros(8), origin="builtin",
               kernel=functools.partial(control.law, name))


#: The paper's traditional region control, NTTC without its switching term: params the
#: [controller] gains, state theta_hat (8,).
RC = _builtin("rc")
#: The non-linear time-varying control of Eq. 15: the same params and state as RC.
NTTC = _builtin("nttc")
BUILTIN = {"nttc": NTTC, "rc": RC}
assert tuple(sorted(BUILTIN)) == tuple(sorted(BUILTIN_LAWS))


# --------------------------------------------------------------------------- "module:attribute"

def load(spec: str, where: str = "controller.law") -> Law:
    """The :class:`Law` named by ``spec`` = "module:attribute", importable from the current
    directory or ``PYTHONPATH``; a ConfigError naming ``where`` otherwise."""
    if not is_law_spec(spec):
        raise ConfigError(f'{where}: {spec!r} is not "module:attribute"', key=where)
    module_name, _, attr = spec.partition(":")
    cwd = os.getcwd()
    added = cwd not in sys.path and "" not in sys.path
    if added:
        sys.path.insert(0, cwd)
    try:
        module = importlib.import_module(module_name)
    except Exception as e:  # the user's module: say why it did not import
        raise ConfigError(f"{where}: module {module_name!r} does not import ({type(e).__name__}: {e})".replace("\n", " "),
                          key=where) from None
    finally:
        if added:
            sys.path.remove(cwd)
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"{where}: module {module_name!r} has no attribute {attr!r}", key=where)
        obj = getattr(obj, part)
    if not isinstance(obj, Law):
        raise ConfigError(f"{where}: {spec} is a {type(obj).__name__}, not a jaxusv.Law", key=where)
    return dataclasses.replace(obj, origin=spec)


def with_config_params(law: Law, params: dict, where: str = "controller.params") -> Law:
    """``law`` with ``[controller.params]`` applied by name (shapes checked against its defaults)."""
    for name, value in params.items():
        try:
            law = law.with_params({name: checked_param(law, name, value)})
        except LawError as e:
            raise ConfigError(f"{where}.{name}: {e}", key=f"{where}.{name}") from None
    return law


# --------------------------------------------------------------------------- law_fn

_WRAPPED: "weakref.WeakKeyDictionary[Callable, Callable]" = weakref.WeakKeyDictionary()


def _wrapped(law_fn: Callable) -> Callable:
    """fn(params, ctx, t, eta, nu, z) = law_fn(ctx with gains = params, t, eta, nu, z); one
    function per ``law_fn`` object, so compiled programs are reused."""
    try:
        return _WRAPPED[law_fn]
    except (KeyError, TypeError):
        pass

    def fn(params, ctx, t, eta, nu, z):
        return law_fn(ctx._replace(gains=params), t, eta, nu, z)

    fn.law_fn = law_fn
    try:
        _WRAPPED[law_fn] = fn
    except TypeError:
        pass
    return fn


def from_law_fn(law_fn: Callable, cfg: Config) -> Law:
    """A ``law_fn(ctx, t, eta, nu, theta_hat) -> (tau, theta_hat_dot)`` as a Law named "user":
    its params are the config's gains (``ctx.gains``), its state theta_hat (8,) from
    ``initial.theta_hat``."""
    return Law("user", _wrapped(law_fn), config_gains(cfg), config_theta_hat(cfg), origin="law_fn")


def for_config(cfg: Config, law: Optional[Law] = None, law_fn: Optional[Callable] = None) -> Law:
    """The law a run of ``cfg`` uses, with its params and initial state:

    * ``law`` (a :class:`Law` given in Python): its own params and state, ``[controller.params]``
      applied by name;
    * ``law_fn``: :func:`from_law_fn`;
    * else ``controller.law``: RC / NTTC with the config's gains and ``initial.theta_hat``, or the
      Law named "module:attribute" with its defaults and ``[controller.params]``.
    """
    ctl = cfg.controller
    if law is not None and law_fn is not None:
        raise ValueError("give law= or law_fn=, not both")
    if law_fn is not None:
        return from_law_fn(law_fn, cfg)
    if law is None:
        if ctl.law in BUILTIN:
            return BUILTIN[ctl.law].with_params(config_gains(cfg)._asdict()).with_state(config_theta_hat(cfg))
        law = load(ctl.law)
    elif not isinstance(law, Law):
        raise TypeError(f"law: expected a jaxusv.Law, got {type(law).__name__} (a plain function goes in law_fn=)")
    return with_config_params(law, ctl.params)
