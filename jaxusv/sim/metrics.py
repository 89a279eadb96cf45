"""Per-trajectory metrics accumulated at every integration step (docs/MODEL.md §10).

Fixed step (:func:`accumulate`): sums over the steps k = 0..N-1, divided by N.
Adaptive (:func:`accumulate_span`): the same fields hold integrals over time --
``int tau^2 dt`` and ``int P dt`` from the integrator's quadrature, time inside and on
the boundary as sums of substep lengths -- and :func:`finalise` divides by t_final.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..model import region as rg
from ..model import vec


class Accumulator(NamedTuple):
    """Running sums carried through the scan."""

    sum_tau2: tuple             # (3) components, see jaxusv.model.vec
    max_abs_tau: tuple          # (3)
    tv: tuple                   # (3) sum |tau_k - tau_k-1|
    prev_tau: tuple             # (3)
    sum_potential: jnp.ndarray  # () sum_k P(delta_eta_L)
    n_inside: jnp.ndarray       # () int
    n_boundary: jnp.ndarray     # () int, inside and on the boundary band
    first_entry: jnp.ndarray    # () s, +inf until the first entry
    n_after: jnp.ndarray        # () int, steps at or after the first entry
    n_inside_after: jnp.ndarray  # () int
    started: jnp.ndarray        # () bool, k > 0 (for the total variation)
    max_nu_re: jnp.ndarray      # () max_k |nu_re(t_k)|, the fast-mode criterion (R15)


class Metrics(NamedTuple):
    """Per-trajectory results; the first block is docs/MODEL.md §9's contract."""

    rms_tau: jnp.ndarray              # (3,)
    max_abs_tau: jnp.ndarray          # (3,)
    final_eta: jnp.ndarray            # (3,)
    final_delta_eta: jnp.ndarray      # (3,)
    in_region_fraction: jnp.ndarray   # ()
    boundary_fraction: jnp.ndarray    # () among steps inside; NaN if never inside
    first_entry_time: jnp.ndarray     # () s; NaN if never inside
    tau_total_variation: jnp.ndarray  # (3,) per second
    diverged: jnp.ndarray             # () bool
    # beyond the contract
    left_after_entry: jnp.ndarray               # () bool: outside at some step after first entry
    in_region_fraction_after_entry: jnp.ndarray  # (); NaN if never inside
    mean_potential: jnp.ndarray                  # () mean_k P(delta_eta_L), the tuning's region term
    # integration counts: fixed step N, 0, 0
    steps_accepted: jnp.ndarray    # () int
    steps_rejected: jnp.ndarray    # () int
    intervals_capped: jnp.ndarray  # () int, hold intervals the adaptive loop left unfinished
    max_nu_re: jnp.ndarray         # () max over the step starts of |nu_re| (m/s, rad/s mixed, R15); NaN sampled


def init_accumulator(dtype, timed: bool = False) -> Accumulator:
    """Zero sums; ``timed``: the counters are times (dtype) for :func:`accumulate_span`."""
    z3 = (jnp.zeros((), dtype),) * 3
    zi = jnp.zeros((), dtype if timed else jnp.int32)
    return Accumulator(z3, z3, z3, z3, jnp.zeros((), dtype), zi, zi,
                       jnp.asarray(jnp.inf, dtype), zi, zi, jnp.array(False), jnp.zeros((), dtype))


def observe_reference(acc: Accumulator, nu_re) -> Accumulator:
    """Track max |nu_re| (Euclidean norm of the 3 components) at a step start.  A
    diagnostic: no derivative (sqrt at 0 would put 0 * inf into a reverse pass)."""
    norm = jnp.sqrt(sum(jax.lax.stop_gradient(x) ** 2 for x in nu_re))
    return acc._replace(max_nu_re=jnp.maximum(acc.max_nu_re, norm))


def _flags(region, first_entry, t, d):
    """(d_L, inside, inside and on the boundary, first entry so far, after the first entry)."""
    d_L = rg.scaled(region, d)
    inside = rg.inside(region, d_L)
    boundary = inside & rg.on_boundary(region, d_L)
    first = jnp.where(inside, jnp.minimum(first_entry, t), first_entry)
    return d_L, inside, boundary, first, jnp.isfinite(first)


def _input_terms(acc: Accumulator, tau):
    """max |tau| and total variation after the input tau (at a step or substep start)."""
    return (tuple(jnp.maximum(m, jnp.abs(ti)) for m, ti in zip(acc.max_abs_tau, tau)),
            tuple(v + jnp.where(acc.started, jnp.abs(ti - p), 0.0) for v, ti, p in zip(acc.tv, tau, acc.prev_tau)))


def _add(acc: Accumulator, flags, tau, tau2, potential, weigh) -> Accumulator:
    """The accumulator after one step or substep: ``flags`` from :func:`_flags`, ``tau`` at
    its start, ``tau2`` (3) and ``potential`` what it adds to the sums of tau_i^2 and P,
    ``weigh(flag)`` what a true flag adds to the counters (1, or the substep's length)."""
    _, inside, boundary, first, after = flags
    max_abs_tau, tv = _input_terms(acc, tau)
    return Accumulator(
        sum_tau2=tuple(s + q for s, q in zip(acc.sum_tau2, tau2)),
        max_abs_tau=max_abs_tau,
        tv=tv,
        prev_tau=tuple(tau),
        sum_potential=acc.sum_potential + potential,
        n_inside=acc.n_inside + weigh(inside),
        n_boundary=acc.n_boundary + weigh(boundary),
        first_entry=first,
        n_after=acc.n_after + weigh(after),
        n_inside_after=acc.n_inside_after + weigh(inside & after),
        started=jnp.array(True),
        max_nu_re=acc.max_nu_re,
    )


def accumulate(acc: Accumulator, region, kp, t, tau, d, diverged) -> Accumulator:
    """Add step k (state at t_k, applied input tau_k, error delta_eta_k)."""
    flags = _flags(region, acc.first_entry, t, d)
    return _add(acc, flags, tau, tuple(ti**2 for ti in tau), rg.potential(region, kp, flags[0]),
                lambda b: b.astype(jnp.int32))


def accumulate_span(acc: Accumulator, region, t, h, tau, d, int_tau2, int_potential) -> Accumulator:
    """Add the substep [t, t + h] of an adaptive run: tau, d at its start, ``int_tau2``
    (3) and ``int_potential`` its integrals of tau_i^2 and P (accumulator from
    ``init_accumulator(dtype, timed=True)``)."""
    return _add(acc, _flags(region, acc.first_entry, t, d), tau, int_tau2, int_potential,
                lambda b: jnp.where(b, h, 0.0))


def finalise(acc: Accumulator, n_steps, t_final: float, eta_N, d_N, diverged, steps=None) -> Metrics:
    """``n_steps``: what the sums are divided by -- N (fixed step) or t_final (timed);
    ``steps``: (accepted, rejected, capped) of an adaptive run, None for fixed step."""
    dtype = acc.sum_potential.dtype
    sum_tau2, max_abs_tau, tv = (vec.stack(x) for x in (acc.sum_tau2, acc.max_abs_tau, acc.tv))
    n = jnp.asarray(n_steps, dtype)
    n_in = acc.n_inside.astype(dtype)
    n_after = acc.n_after.astype(dtype)
    nan = jnp.asarray(jnp.nan, dtype)
    return Metrics(
        rms_tau=jnp.sqrt(sum_tau2 / n),
        max_abs_tau=max_abs_tau,
        final_eta=vec.stack(eta_N),
        final_delta_eta=vec.stack(d_N),
        in_region_fraction=n_in / n,
        boundary_fraction=jnp.where(acc.n_inside > 0, acc.n_boundary.astype(dtype) / jnp.maximum(n_in, 1), nan),
        first_entry_time=jnp.where(jnp.isfinite(acc.first_entry), acc.first_entry, nan),
        tau_total_variation=tv / jnp.asarray(t_final, dtype),
        diverged=diverged,
        left_after_entry=acc.n_inside_after < acc.n_after,
        in_region_fraction_after_entry=jnp.where(acc.n_after > 0, acc.n_inside_after.astype(dtype) / jnp.maximum(n_after, 1), nan),
        mean_potential=acc.sum_potential / n,
        max_nu_re=acc.max_nu_re,
        **dict(zip(("steps_accepted", "steps_rejected", "intervals_capped"),
                   steps if steps is not None else (jnp.asarray(n_steps, jnp.int32), jnp.int32(0), jnp.int32(0)))),
    )
