"""Gradient estimators of the batch-mean cost, and ``mode = "auto"``.

- ``reverse``: per-trajectory ``jax.value_and_grad`` through ``lax.scan``, each step
  rematerialised (``checkpoint_for`` picks "steps" while the N x B carries fit in
  512 MiB, else "blocks" of ~sqrt(N) steps), vmapped over the batch.
- ``forward``: per-trajectory ``jax.jacfwd`` (one jvp per free coordinate), vmapped.
- ``fd``: central differences of the batch-mean cost with common random numbers,
  step ``fd_step`` in z (one-sided at an active bound): 2n + 1 rollouts per sample.
- ``es``: antithetic Gaussian smoothing with common random numbers, ``es_directions``
  pairs of directions u ~ N(0, I) of length scale ``fd_step``: (2K + 1) rollouts per sample.
- ``auto``: pathwise (forward for at most ``FORWARD_MAX`` coordinates, reverse above),
  then the explosion test; an iteration that fails it uses ``fallback`` (fd or es).

The explosion test (per trajectory j of the batch): the pathwise gradient is refused
when any gradient of a kept trajectory is non-finite, its norm overflows, or it predicts
a change of more than ``explosion_ratio`` x c_j for a step of ``explosion_step`` (5 %)
on every gain: ln(1 + step) ||dc_j/dz||_1 > ratio |c_j|.  The zeroth-order estimates
are of the *smoothed* cost; the pathwise ones are exact derivatives of the batch.
"""
from __future__ import annotations

import functools
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ..model.control import Gains
from ..sim.rollout import Params, Settings, checkpoint_for
from .objective import Problem, Terms, Weights, grid_terms, masked_mean, trajectory_cost
from .samples import Samples
from .section import MODES
from .rollouts import FORWARD_MAX, pathwise_mode  # noqa: F401 (FORWARD_MAX: part of this module's interface)
from .space import flat, stack, to_host, unflat


@functools.partial(jax.jit, static_argnames=("settings", "mode"))
def pathwise(settings: Settings, mode: str, z: Gains, anchor: Gains, base: Params, smp: Samples, wt: Weights):
    """(c (B,), Terms (B,), dc_j/dz: a pytree like z with a leading axis B) on one batch."""
    axes = (None, 0, 0)
    if mode == "reverse":
        ck = checkpoint_for(settings, smp.keys.shape[0])
        f = lambda zz, v, k: trajectory_cost(settings, ck, zz, anchor, base, v, k, wt)
        (c, t), g = jax.vmap(jax.value_and_grad(f, has_aux=True), in_axes=axes)(z, smp.vessels, smp.keys)
        return c, t, g
    if mode != "forward":
        raise ValueError(f"not a pathwise mode: {mode!r}")
    f = lambda zz, v, k: (lambda c, t: (c, (c, t)))(*trajectory_cost(settings, False, zz, anchor, base, v, k, wt))
    g, (c, t) = jax.vmap(jax.jacfwd(f, has_aux=True), in_axes=axes)(z, smp.vessels, smp.keys)
    return c, t, g


@functools.partial(jax.jit, static_argnames=("settings",))
def zeroth_order(settings: Settings, z: Gains, U, anchor: Gains, base: Params, smp: Samples, wt: Weights,
                 lo: Gains, hi: Gains, h):
    """Differences of the batch-mean cost along the rows of U (K, n), common random numbers.

    Rows z + h u and z - h u are clipped onto [lo, hi] (one-sided at an active bound).
    Returns (Terms (B,) at z, the K difference quotients (J(z + h u) - J(z - h u)) / |step|
    along u, the K step lengths |step| in units of u)."""
    v, unravel = ravel_pytree(z)
    zp = jnp.minimum(v + h * U, ravel_pytree(hi)[0])
    zm = jnp.maximum(v - h * U, ravel_pytree(lo)[0])
    t = grid_terms(settings, jax.vmap(unravel)(jnp.concatenate([v[None], zp, zm])), anchor, base, smp, wt)
    J = masked_mean(t.input + t.region, t.ok)
    K = U.shape[0]
    # the clipped step along u: (zp - zm) . u / |u|^2 (= 2h without clipping)
    step = jnp.sum((zp - zm) * U, axis=1) / jnp.maximum(jnp.sum(U * U, axis=1), 1e-300)
    q = jnp.where(step > 0, (J[1:K + 1] - J[K + 1:]) / jnp.where(step > 0, step, 1.0), 0.0)
    return jax.tree_util.tree_map(lambda x: x[0], t), q, step


def _fd(pb: Problem, z: Gains, smp: Samples) -> dict:
    U = np.eye(pb.n)
    t, q, _ = zeroth_order(pb.settings, z, U, pb.space.anchor, pb.base, smp, pb.weights, pb.space.lo,
                           pb.space.hi, jnp.asarray(pb.tc.fd_step, jnp.float64))
    return {"terms": t, "grad": np.asarray(q), "rollouts": (2 * pb.n + 1) * smp.keys.shape[0]}


def _es(pb: Problem, z: Gains, smp: Samples, iteration: int) -> dict:
    K = pb.tc.es_directions or pb.n
    U = np.random.default_rng([pb.seed, 0xE5, iteration]).standard_normal((K, pb.n))
    t, q, _ = zeroth_order(pb.settings, z, U, pb.space.anchor, pb.base, smp, pb.weights, pb.space.lo,
                           pb.space.hi, jnp.asarray(pb.tc.fd_step, jnp.float64))
    # E[u u^T] = I: the smoothed gradient is E[q u]
    return {"terms": t, "grad": np.asarray(q) @ U / K, "rollouts": (2 * K + 1) * smp.keys.shape[0]}


def explosion(pb: Problem, c, t: Terms, g_flat) -> tuple:
    """(reason or None, largest predicted relative change) of per-trajectory gradients g_flat (B, n)."""
    ok = np.asarray(t.ok)
    g, c = np.asarray(g_flat)[ok], np.asarray(c)[ok]
    if not ok.any():
        return None, math.nan
    if not np.all(np.isfinite(g)):
        return "non-finite pathwise gradient", math.inf
    with np.errstate(over="ignore"):
        l1 = np.sum(np.abs(g), axis=1)
        norm = np.linalg.norm(np.sum(g, axis=0) / len(g))
    if not np.all(np.isfinite(l1)) or not np.isfinite(norm):
        return "pathwise gradient norm overflowed", math.inf
    ratio = float(np.max(math.log1p(pb.tc.explosion_step) * l1 / np.maximum(np.abs(c), 1e-300)))
    if ratio > pb.tc.explosion_ratio:
        return (f"pathwise gradient predicts a {100 * ratio:.3g} % change of a trajectory's cost for a "
                f"{100 * pb.tc.explosion_step:g} % gain step"), ratio
    return None, ratio


def _summary(t: Terms) -> dict:
    ok = np.asarray(t.ok)
    mean = lambda x: float(np.sum(np.where(ok, x, 0.0)) / max(int(ok.sum()), 1))
    inp, reg = np.asarray(t.input), np.asarray(t.region)
    return {"cost": mean(inp + reg), "input": mean(inp), "region": mean(reg), "n_diverged": int((~ok).sum()),
            "keep": float(np.mean(np.asarray(t.keep)))}


def evaluate_gradient(pb: Problem, z: Gains, smp: Samples, mode: Optional[str] = None, iteration: int = 0) -> dict:
    """One estimate at coordinates ``z``: {"cost", "input", "region", "n_diverged", "keep", "grad" (a pytree
    like z, NumPy), "estimator", "pathwise_norm", "explosion_ratio", "fallback_reason", "rollouts"}."""
    mode = mode or pb.tc.mode
    sp = pb.space
    out = {"pathwise_norm": None, "explosion_ratio": None, "fallback_reason": None}
    use, est = mode, None
    if mode in ("auto", "reverse", "forward"):
        use = pathwise_mode(pb.n) if mode == "auto" else mode
        c, t, g = pathwise(pb.settings, use, z, sp.anchor, pb.base, smp, pb.weights)
        g_flat = np.stack([flat(jax.tree_util.tree_map(lambda x: x[j], g)) for j in range(len(np.asarray(c)))])
        ok = np.asarray(t.ok)
        with np.errstate(over="ignore", invalid="ignore"):
            mean = g_flat[ok].sum(axis=0) / max(int(ok.sum()), 1) if ok.any() else np.zeros(pb.n)
            out["pathwise_norm"] = float(np.linalg.norm(mean))
        reason, out["explosion_ratio"] = explosion(pb, c, t, g_flat)
        est = {"terms": t, "grad": mean, "rollouts": len(ok)}
        if reason is not None and (mode == "auto" or math.isinf(out["explosion_ratio"])):
            out["fallback_reason"] = reason  # explicit modes have no fallback: the loop stops on an overflow
            if mode == "auto":
                use = pb.tc.fallback
    if use in ("fd", "es"):
        zo = _fd(pb, z, smp) if use == "fd" else _es(pb, z, smp, iteration)
        est = {**zo, "rollouts": zo["rollouts"] + (est["rollouts"] if est is not None else 0)}
    elif use not in ("reverse", "forward"):
        raise ValueError(f"unknown mode {mode!r}; allowed: {MODES}")
    grad = to_host(unflat(z, est["grad"]))
    return {**_summary(est["terms"]), "grad": grad, "estimator": use, "rollouts": est["rollouts"], **out}


@functools.partial(jax.jit, static_argnames=("settings",))
def _terms(settings: Settings, Z: Gains, anchor: Gains, base: Params, smp: Samples, wt: Weights) -> Terms:
    return grid_terms(settings, Z, anchor, base, smp, wt)


def check(pb: Problem, zs, smp: Samples) -> list:
    """Forward-only summaries ({"cost", "input", "region", "n_diverged", "keep"}) of the coordinate pytrees ``zs``
    on the batch ``smp`` (common random numbers): the region-keeping reference and the final check.
    One gain set a call, so that every check of a run is one compiled program (and a gain set's
    summary does not depend on the others checked with it)."""
    out = []
    for z in zs:
        t = _terms(pb.settings, stack([z]), pb.space.anchor, pb.base, smp, pb.weights)
        out.append(_summary(jax.tree_util.tree_map(lambda x: x[0], t)))
    return out
