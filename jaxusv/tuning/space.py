"""Search space: the free gains as a pytree of log-coordinates, projected onto a box.

Coordinates ``z`` are a :class:`~jaxusv.model.control.Gains` whose free fields hold
arrays of the gain's shape and whose fixed fields are ``None`` (empty subtrees), so
optax, ``jax.grad`` and ``jax.jacfwd`` see only the free gains.  Every free gain is
``g = a exp(z)`` with an anchor ``a``:

    beta_i = beta_i,0 exp(z),   beta_i <= margin * b_i,
             b_i = m_ii,min * min(2.78 / dt, 2 / period [sampled])   (RK4 and sampled-loop stability)
             m_ii,min = the lightest perturbed inertia (corner of the perturbation box)
    eps    = eps_0 exp(z),      eps <= barrier_margin * eps_max      (the reference-speed barrier,
                                                                       docs/TUNING.md; off: > 0 only)
    K_si   = K_si,min exp(z),  z in [0, ln KS_MAX_FACTOR],
             K_si,min = ln(1 + omega_i) / (R_i - sigma_i)            (Eq. 18; z = 0 is the bound exactly)

and every gain stays within a factor ``GAIN_SPAN`` of its initial value (a guard
against overflow, normally inactive).  Because z is a log-gain, a learning rate
of 0.05 is a 5 % step.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ..config import Config, ConfigError
from ..model import stability
from ..model.control import Gains
from .keys import TuningKeys

#: K_s stays within [K_s,min, KS_MAX_FACTOR * K_s,min]: keeps exp(K_s3 |delta_psi|) finite for |delta_psi| <= pi.
KS_MAX_FACTOR = 10.0
#: Every free gain stays within [g0 / GAIN_SPAN, g0 * GAIN_SPAN] of its initial value.
GAIN_SPAN = 1e4
#: Component names of the (3,) gains, as in tau = (tau_u, tau_v, tau_r).
AXES = ("u", "v", "r")


def coordinates(**leaves) -> Gains:
    """A coordinate pytree of the built-in laws: ``Gains`` with the given fields and ``None`` elsewhere."""
    return Gains(**{name: leaves.get(name) for name in Gains._fields})


def coordinates_like(params, leaves: dict):
    """A coordinate pytree shaped like a law's ``params`` (a NamedTuple: ``None`` for the fixed
    entries; a dict: only the free ones), holding ``leaves`` {name: array}."""
    if isinstance(params, dict):
        return {name: leaves[name] for name in params if name in leaves}
    return type(params)(**{name: leaves.get(name) for name in params._fields})


def leaf(z, name: str):
    """The entry ``name`` of a coordinate or params pytree (dict or NamedTuple)."""
    return z[name] if isinstance(z, dict) else getattr(z, name)


def free_names(z) -> tuple:
    """The free entries of a coordinate pytree, in its flattening order (``Gains._fields`` order
    for the built-in laws, sorted names for a dict)."""
    if isinstance(z, dict):
        return tuple(sorted(z))
    return tuple(name for name in z._fields if getattr(z, name) is not None)


def labels(z) -> tuple:
    """One name per scalar coordinate, in flattening order: ("eps", "beta_u", ..., "ks_r");
    a (3,) entry is labelled by the axes u, v, r, any other by its flat index."""
    out = []
    for name in free_names(z):
        x = leaf(z, name)
        n = np.size(x)
        if np.ndim(x) == 0:
            out += [name]
        else:
            out += [f"{name}_{AXES[i] if n == 3 and np.ndim(x) == 1 else i}" for i in range(n)]
    return tuple(out)


def flat(z: Gains) -> np.ndarray:
    """The coordinates as one (n,) float64 vector, in :func:`labels` order."""
    return np.asarray(ravel_pytree(z)[0], np.float64)


def unflat(like: Gains, v) -> Gains:
    """The inverse of :func:`flat` for the structure of ``like``."""
    return ravel_pytree(like)[1](jnp.asarray(v, jnp.float64))


def to_host(z: Gains) -> Gains:
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), z)


@jax.tree_util.register_pytree_node_class
class Linear:
    """The anchor of an entry in linear coordinates, g = value + z (a pytree node: its kind is static)."""

    def __init__(self, value):
        self.value = value

    def tree_flatten(self):
        return (self.value,), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(children[0])


def as_lists(z) -> dict:
    """{name: float or list} of the free leaves (history.json, summary.json)."""
    plain = lambda x: x.value if isinstance(x, Linear) else x
    return {name: np.asarray(plain(leaf(z, name)), np.float64).tolist() for name in free_names(z)}


class Space(NamedTuple):
    anchor: Gains           # a per free gain
    z0: Gains               # initial coordinates (inside the box)
    lo: Gains               # box
    hi: Gains
    beta_bound: np.ndarray  # (3,) stability bound b_i (before the margin)
    ks_min: np.ndarray      # (3,)
    eps_max: float          # upper bound on eps: barrier_margin x the reference-speed barrier; inf when off
    z_config: Gains         # the configured initial gains (= z0 unless eps started above the barrier):
                            # the reference of region keeping and of the held-out comparison
    linear: tuple = ()      # the free entries in linear coordinates (anchor Linear(g0), g = g0 + z)

    @property
    def free(self) -> tuple:
        return free_names(self.z0)

    @property
    def labels(self) -> tuple:
        return labels(self.z0)

    @property
    def n(self) -> int:
        return len(self.labels)


def beta_bound(cfg: Config, spread: float) -> np.ndarray:
    """b_i with beta_i/m_ii * dt < 2.78 (RK4 stability) and, sampled, beta_i/m_ii * period < 2 (sampled-loop
    stability), for every perturbed vessel."""
    # m and I_z are not perturbed in tuning, the added masses are
    m_ii = np.array(stability.lightest_inertias(cfg.vessel.params(), dict.fromkeys(("Xudot", "Yvdot", "Nrdot"), spread)))
    if min(m_ii) <= 0:
        raise ConfigError(f"tuning.perturbation: perturbed inertias can reach {tuple(np.round(m_ii, 6))} (must stay > 0)")
    sampled = cfg.controller.sampling == "sampled"
    return stability.beta_bound(m_ii, cfg.simulation.dt, cfg.controller.period if sampled else None)


def initial_gains(cfg: Config, tc: TuningKeys) -> dict:
    """{"beta": (3,), "eps": float, "ks": (3,)}: [tuning] initial values, else the config's."""
    ctl = cfg.controller
    return {"beta": np.asarray(tc.beta if tc.beta is not None else ctl.beta, np.float64),
            "eps": float(tc.eps if tc.eps is not None else ctl.eps),
            "ks": np.asarray(tc.ks if tc.ks is not None else ctl.ks_resolved(cfg.region), np.float64)}


def _where(tc: TuningKeys, name: str) -> str:
    return f"tuning.{name}" if getattr(tc, name) is not None else f"controller.{name}"


def _beta(cfg, tc, v, b, span):
    sampled = cfg.controller.sampling == "sampled"
    for i, (vi, bi) in enumerate(zip(v, b)):
        cap = tc.stability_margin * bi
        if not vi < cap:
            raise ConfigError(
                f"{_where(tc, 'beta')}[{i}]: initial {vi:g} must be < stability_margin * bound = {cap:.6g} "
                f"(max beta/m_ii * {'period < 2' if sampled else 'dt < 2.78'} for the lightest perturbed vessel)")
    hi = np.log(tc.stability_margin * b / v)
    return v, np.zeros(3), np.full(3, -span), hi


def _ks(tc, v, ks_min, span):
    z = np.zeros(3)
    for i, (vi, km) in enumerate(zip(v, ks_min)):
        if vi < km * (1 - 1e-9):
            raise ConfigError(f"{_where(tc, 'ks')}[{i}]: initial {vi:g} must be >= ln(1+omega)/(R-sigma) = {km:.6g}")
        z[i] = max(0.0, math.log(vi / km))
        if z[i] > math.log(KS_MAX_FACTOR):
            raise ConfigError(f"{_where(tc, 'ks')}[{i}]: initial {vi:g} exceeds {KS_MAX_FACTOR:g} x the bound {km:.6g}")
    return ks_min, z, np.zeros(3), np.minimum(math.log(KS_MAX_FACTOR), z + span)


def space(cfg: Config, tc: TuningKeys, eps_max: float = math.inf) -> Space:
    """The box of ``tc.free`` around the initial gains.  ``eps_max``: the upper bound on eps
    (``barrier_margin`` x :func:`jaxusv.tuning.barrier.eps_barrier`); an initial eps above it
    starts on it (the caller says so)."""
    g0 = initial_gains(cfg, tc)
    b = beta_bound(cfg, tc.perturbation)
    ks_min = np.asarray(cfg.controller.ks_bound(cfg.region), np.float64)
    span = math.log(GAIN_SPAN)
    parts = {}
    if "beta" in tc.free:
        parts["beta"] = _beta(cfg, tc, g0["beta"], b, span)
    if "eps" in tc.free:
        e0 = g0["eps"]
        cap = math.log(eps_max / e0)
        z0 = min(0.0, cap)  # moved onto the barrier when it starts above it
        parts["eps"] = tuple(np.float64(x) for x in (e0, z0, z0 - span, min(z0 + span, cap)))
    if "ks" in tc.free:
        parts["ks"] = _ks(tc, g0["ks"], ks_min, span)
    for name, p in list(parts.items()):
        parts[name] = _boxed(tc, name, *p)
    pick = lambda k: coordinates(**{name: np.asarray(p[k], np.float64) for name, p in parts.items()})
    z0 = pick(1)
    z_config = z0._replace(eps=np.float64(0.0)) if "eps" in parts else z0
    return Space(pick(0), z0, pick(2), pick(3), np.asarray(b, np.float64), ks_min, float(eps_max), z_config)


def _box(tc: TuningKeys, name: str, shape) -> tuple:
    """[tuning.bounds] of ``name`` as two arrays of ``shape`` (None: no bounds given)."""
    b = tc.bound(name)
    if b is None:
        return None
    try:
        return tuple(np.broadcast_to(np.asarray(v, np.float64), shape).copy() for v in b)
    except ValueError:
        raise ConfigError(f"tuning.bounds.{name}: [lo, hi] must be numbers or lists of {int(np.prod(shape))} "
                          f"(the param's shape {tuple(shape)}), got {list(b)}", key=f"tuning.bounds.{name}") from None


def _boxed(tc: TuningKeys, name: str, anchor, z0, lo, hi, linear: bool = False) -> tuple:
    """(anchor, z0, lo, hi) with the box intersected with [tuning.bounds] (in the param's units)."""
    box = _box(tc, name, np.shape(anchor))
    if box is None:
        return anchor, z0, lo, hi
    a = np.asarray(anchor, np.float64)
    g0 = a + z0 if linear else a * np.exp(z0)
    if not (np.all(box[0] <= g0 * (1 + 1e-12)) and np.all(g0 <= box[1] * (1 + 1e-12))):
        raise ConfigError(f"tuning.bounds.{name}: the initial value {np.round(g0, 6).tolist()} lies outside "
                          f"[{box[0].tolist()}, {box[1].tolist()}]", key=f"tuning.bounds.{name}")
    with np.errstate(divide="ignore", invalid="ignore"):
        b_lo = box[0] - a if linear else np.where(box[0] > 0, np.log(np.maximum(box[0], 1e-300) / a), -np.inf)
        b_hi = box[1] - a if linear else np.log(box[1] / a)
    return anchor, z0, np.maximum(lo, b_lo), np.minimum(hi, b_hi)


def law_space(law_name: str, params, tc: TuningKeys) -> Space:
    """The box of ``tc.free`` for a user law's ``params`` (a dict or NamedTuple of arrays): an entry
    whose elements are all > 0 tunes in log coordinates, g = g0 exp(z), within a factor ``GAIN_SPAN``
    of its initial value; any other entry linearly, g = g0 + z (z in the param's units, unbounded);
    ``[tuning.bounds]`` narrows either.  The model-derived bounds (the K_s bound, the stability bounds, the barrier) belong to
    the built-in laws; a user law is guarded by these boxes, the explosion test and the fallback."""
    names = tuple(params) if isinstance(params, dict) else tuple(params._fields)
    unknown = [n for n in tc.free if n not in names]
    if unknown:
        raise ConfigError(f"tuning.free: law {law_name!r} has no param {unknown[0]!r}; its params: "
                          f"{', '.join(names)}", key="tuning.free")
    span = math.log(GAIN_SPAN)
    parts, linear = {}, []
    for name in tc.free:
        g0 = np.asarray(leaf(params, name), np.float64)
        if not np.all(np.isfinite(g0)):
            raise ConfigError(f"tuning.free: param {name!r} of law {law_name!r} is not finite ({g0.tolist()})",
                              key="tuning.free")
        lin = not np.all(g0 > 0)
        if lin:
            linear.append(name)
            parts[name] = _boxed(tc, name, g0, np.zeros_like(g0), np.full_like(g0, -np.inf), np.full_like(g0, np.inf),
                                 linear=True)
        else:
            parts[name] = _boxed(tc, name, g0, np.zeros_like(g0), np.full_like(g0, -span), np.full_like(g0, span))
    pick = lambda k: coordinates_like(params, {n: np.asarray(p[k], np.float64) for n, p in parts.items()})
    z0 = pick(1)
    anchor = coordinates_like(params, {n: Linear(np.asarray(p[0], np.float64)) if n in linear
                                       else np.asarray(p[0], np.float64) for n, p in parts.items()})
    return Space(anchor, z0, pick(2), pick(3), None, None, math.inf, z0, tuple(linear))


def project(sp: Space, z) -> Gains:
    """z clipped onto [lo, hi], leaf by leaf (float64 NumPy)."""
    return jax.tree_util.tree_map(lambda x, lo, hi: np.clip(np.asarray(x, np.float64), lo, hi), z, sp.lo, sp.hi)


def _value(a, z):
    return a.value + z if isinstance(a, Linear) else a * jnp.exp(z)


def with_gains(gains, anchor, z):
    """``gains`` (a law's params) with each free entry set to anchor * exp(z), or anchor + z where the
    anchor is :class:`Linear` (z leaves of the entry's shape, or with a leading axis)."""
    values = {name: _value(leaf(anchor, name), leaf(z, name)) for name in free_names(z)}
    return {**gains, **values} if isinstance(gains, dict) else gains._replace(**values)


def gains_dict(sp: Space, base, z) -> dict:
    """The params of coordinates z (free and fixed), as floats: {"beta": [...], "eps": x, "ks": [...]}
    for the built-in laws, {name: float or list} of every param for a user law."""
    g = with_gains(base, sp.anchor, jax.tree_util.tree_map(jnp.asarray, z))
    if isinstance(g, Gains):
        return {"beta": [float(x) for x in np.asarray(g.beta)], "eps": float(np.asarray(g.eps)),
                "ks": [float(x) for x in np.asarray(g.ks)]}
    names = tuple(g) if isinstance(g, dict) else tuple(g._fields)
    return {name: np.asarray(leaf(g, name), np.float64).tolist() for name in names}


def stack(zs) -> Gains:
    """A list of coordinate pytrees as one with a leading axis."""
    return jax.tree_util.tree_map(lambda *x: np.stack([np.asarray(a, np.float64) for a in x]), *zs)
