"""The cost and the tuning problem.

Cost (per trajectory j, averaged over the non-diverged trajectories of a batch)::

    c_j = sum_i w_i (rms_tau_ij / tau_max_i)^2  +  lambda_region * mean_k P(delta_eta_L)
    J   = mean_j c_j      (both terms are reported separately)

over wave seeds x hydrodynamic perturbations (:mod:`.samples`), computed with the
pure :func:`jaxusv.sim.rollout.rollout` (gains are leaves of ``Params.gains``).
Region keeping (``keep_j``) is the in-region fraction after first entry, 0 for a
trajectory that never entered: not a term of J (it is piecewise constant in the
gains), but a constraint of the loop (``tuning.region_keeping``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..config import Config, ConfigError
from ..model.control import Gains
from ..model.law import Law, LawError
from ..sim.batch import batch_axes, batched_rollout
from ..sim.rollout import Params, Settings, rollout
from ..sim.scenario import params, resolve_law
from .barrier import Barrier, eps_barrier
from .rollouts import tuning_settings
from .samples import Samples, samples
from .section import SECTIONS, TUNABLE, Tuning, section
from .space import Space, free_names, law_space, space, with_gains
from .work import check_work


class Weights(NamedTuple):
    w: jnp.ndarray          # (3,)
    lam: jnp.ndarray        # ()
    tau_max: jnp.ndarray    # (3,)


class Terms(NamedTuple):
    """Per-trajectory terms (any leading shape)."""

    input: jnp.ndarray
    region: jnp.ndarray
    ok: jnp.ndarray         # not diverged, both terms finite
    keep: jnp.ndarray       # in-region fraction after first entry; 0 if never entered


def per_trajectory(metrics, wt: Weights) -> Terms:
    """:class:`Terms` of Metrics with any leading shape."""
    inp = jnp.sum(wt.w * (metrics.rms_tau / wt.tau_max) ** 2, axis=-1)
    reg = wt.lam * metrics.mean_potential
    ok = ~metrics.diverged & jnp.isfinite(inp) & jnp.isfinite(reg)
    keep = jnp.where(jnp.isfinite(metrics.first_entry_time),
                     jnp.nan_to_num(metrics.in_region_fraction_after_entry), 0.0)
    return Terms(inp, reg, ok, keep)


def masked_mean(x, ok):
    return jnp.sum(jnp.where(ok, x, 0.0), axis=-1) / jnp.maximum(jnp.sum(ok, axis=-1), 1)


def trajectory_cost(settings: Settings, checkpoint, z: Gains, anchor: Gains, base: Params, vessel, key,
                    wt: Weights):
    """(c_j, Terms) of one trajectory: the function the pathwise estimators differentiate."""
    p = base._replace(vessel=vessel, gains=with_gains(base.gains, anchor, z))
    t = per_trajectory(rollout(settings, p, key, checkpoint=checkpoint).metrics, wt)
    return t.input + t.region, t


def grid_metrics(settings: Settings, Z: Gains, anchor: Gains, base: Params, smp: Samples):
    """Metrics of every coordinate set in Z (leaves with a leading axis G) on every sample (B): (G, B) leaves,
    common random numbers across the G sets."""
    G, B = jax.tree_util.tree_leaves(Z)[0].shape[0], smp.keys.shape[0]
    rep = lambda a: jnp.reshape(jnp.broadcast_to(a[None], (G,) + a.shape), (G * a.shape[0],) + a.shape[1:])
    gains = with_gains(base.gains, anchor, jax.tree_util.tree_map(lambda x: jnp.repeat(x, B, axis=0), Z))
    p = base._replace(vessel=jax.tree_util.tree_map(rep, smp.vessels), gains=gains)
    axes = batch_axes(p, ["vessel"] + [f"gains.{g}" for g in free_names(Z)])
    m = batched_rollout(settings, axes)(p, rep(smp.keys)).metrics
    return jax.tree_util.tree_map(lambda x: x.reshape((G, B) + x.shape[1:]), m)


def grid_terms(settings: Settings, Z: Gains, anchor: Gains, base: Params, smp: Samples, wt: Weights) -> Terms:
    """:class:`Terms` (G, B) of :func:`grid_metrics`."""
    return per_trajectory(grid_metrics(settings, Z, anchor, base, smp), wt)


@dataclass(frozen=True)
class Problem:
    cfg: Config
    tc: Tuning
    space: Space
    base: Params          # nominal params, float64 NumPy leaves
    settings: Settings    # training settings (record=False, horizon, block ~ sqrt(N))
    weights: Weights
    seed: int
    barrier: Optional[Barrier] = None  # the reference-speed barrier on eps (None: tuning.barrier = false or a user law)
    notes: tuple = ()                  # one-line messages for the user (e.g. eps moved onto the barrier)
    law: Any = None                    # the jaxusv.Law tuned (its params are Params.gains)

    @property
    def builtin(self) -> bool:
        return self.law is None or self.law.builtin

    @property
    def n(self) -> int:
        return self.space.n


def resolve(cfg: Config, law=None):
    """The law a tuning run of ``cfg`` tunes (:func:`jaxusv.laws.for_config`): ``law`` (a Python
    :class:`jaxusv.Law`), else ``controller.law``; a bad one is one line (ConfigError)."""
    if law is not None and not isinstance(law, Law):
        raise ConfigError(f"tuning.run: law must be a jaxusv.Law, got {type(law).__name__}", key="law")
    if law is not None and law.builtin:
        raise ConfigError(f"tuning.run: the built-in law {law.name!r} takes its gains from [controller]; set "
                          f"controller.law = {law.name!r} instead of passing it", key="law")
    try:
        return resolve_law(cfg, law)
    except LawError as e:
        raise ConfigError(f"controller.law: {e}" if law is None else str(e), key="controller.law") from None


def problem(cfg: Config, tc: Optional[Tuning] = None, wave_hold: int = 1, law=None) -> Problem:
    """The tuning problem of ``cfg`` ([tuning] ``tc``, default the config's) for its ``controller.law``
    or the Python :class:`jaxusv.Law` ``law``.  The built-in laws tune [controller] gains in the
    model-derived box (the K_s bound of Eq. 18, the RK4 and sampled-loop stability bounds, the barrier); a user law its named params (:func:`.space.law_space`)."""
    cfg = cfg.with_sections(SECTIONS)  # a [tuning] table loaded unparsed: parsed and checked here
    tc = tc if tc is not None else section(cfg)
    the_law = resolve(cfg, law)
    horizon = tc.horizon if tc.horizon is not None else cfg.simulation.t_final
    wt = Weights(np.asarray(tc.w, np.float64), np.asarray(tc.lambda_region, np.float64),
                 np.asarray(cfg.controller.tau_max, np.float64))
    seed = tc.seed if tc.seed is not None else cfg.simulation.seed
    if not the_law.builtin:
        base = params(cfg, the_law)
        try:
            s = tuning_settings(cfg, horizon, wave_hold, law=the_law)
        except LawError as e:
            raise ConfigError(str(e), key="law") from None
        sp = law_space(the_law.name, base.gains, tc)
        check_work(cfg, tc, n=sp.n, law=the_law)
        return Problem(cfg, tc, sp, base, s, wt, seed, None, (), the_law)
    if not tc.builtin_free:
        bad = next(g for g in tc.free if g not in TUNABLE)
        raise ConfigError(f"tuning.free: {bad!r} is not a tunable gain of the built-in law {cfg.controller.law!r} "
                          f"(tunable: {', '.join(TUNABLE)})", key="tuning.free")
    base = params(cfg)
    s = tuning_settings(cfg, horizon, wave_hold)
    barrier = eps_barrier(s, base) if tc.barrier else None
    sp = space(cfg, tc, barrier.eps_max * tc.barrier_margin if barrier is not None else math.inf)
    notes = ()
    if "eps" in sp.free and sp.z0.eps < 0:
        e0 = float(sp.anchor.eps)
        notes = (f"tuning: initial eps = {e0:g} lies above the reference-speed barrier "
                 f"{tc.barrier_margin:g} x {barrier.eps_max:.4g}; starting on it, eps = {e0 * math.exp(sp.z0.eps):.4g} "
                 f"(docs/TUNING.md; tuning.barrier = false to switch it off)",)
    return Problem(cfg, tc, sp, base, s, wt, seed, barrier, notes, s.law)


def training_samples(pb: Problem, iteration: int) -> Samples:
    B = pb.tc.seeds_per_iteration
    return samples(pb.base, pb.seed, np.arange(iteration * B, (iteration + 1) * B), pb.tc.perturbation)
