"""Error-controlled integration of the continuous-mode closed loop (R15).

An embedded explicit Runge-Kutta pair with a PI step-size controller, written in the
rollout's element-wise style: the state is a pytree of scalars (tuples of components,
:mod:`jaxusv.model.vec`), every stage is a handful of scalar fused loops under ``vmap``.

The wave force is held over each interval [t_k, t_k + dt) of the base grid (docs/MODEL.md §6),
so the hold points are breakpoints: :func:`interval` substeps from t_k to t_k + dt and
never steps across t_k + dt.  Each trajectory has its own step size; in a vmapped batch
the loop runs until every lane has finished its interval (finished lanes are masked),
so lanes re-synchronise at every hold point.

Two loop forms, the same arithmetic:

* forward (``differentiable=False``): a ``lax.while_loop`` per interval, bounded by
  ``max_substeps`` attempts;
* reverse-differentiable (``differentiable=True``): a ``lax.scan`` of exactly
  ``max_substeps`` attempts per interval, masked once the interval is done, each
  attempt rematerialised (``jax.checkpoint``) in the backward pass.  Its cost is
  ``max_substeps`` attempts per interval whatever the lane needs: choose it for the
  problem (a smooth case needs a few; the saturated approach needs thousands).

The §10 metrics are integrals over the accepted substeps
(:func:`jaxusv.sim.metrics.accumulate_span`): ``int tau^2 dt`` and ``int P dt`` by the
pair's own quadrature of the stage values, time inside / on the boundary by the
substep lengths, total variation over the substep end points.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import metrics as mt


class Tableau(NamedTuple):
    """An explicit embedded pair whose last stage is evaluated at the new state (FSAL)."""

    name: str
    c: tuple      # stage times, c[0] = 0
    a: tuple      # a[i] (i stages) for stage i = 1..s-1; a[s-1] = b (FSAL)
    b: tuple      # weights of the propagated solution (s entries, b[s-1] = 0)
    b_err: tuple  # b - b_hat: the local error estimate is h sum b_err[i] k_i
    k: int        # order of the error estimate + 1: the controller's exponent is 1/k


#: Dormand-Prince 5(4) (Hairer, Norsett & Wanner, Table II.5.2); 6 new stages a step.
DOPRI5 = Tableau(
    "dopri5",
    c=(0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0),
    a=((1 / 5,),
       (3 / 40, 9 / 40),
       (44 / 45, -56 / 15, 32 / 9),
       (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
       (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
       (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)),
    b=(35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0.0),
    b_err=(71 / 57600, 0.0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40),
    k=5,
)

#: Bogacki-Shampine 3(2); 3 new stages a step.
BOSH3 = Tableau(
    "bosh3",
    c=(0.0, 1 / 2, 3 / 4, 1.0),
    a=((1 / 2,),
       (0.0, 3 / 4),
       (2 / 9, 1 / 3, 4 / 9)),
    b=(2 / 9, 1 / 3, 4 / 9, 0.0),
    b_err=(2 / 9 - 7 / 24, 1 / 3 - 1 / 4, 4 / 9 - 1 / 3, -1 / 8),
    k=3,
)

PAIRS = {t.name: t for t in (DOPRI5, BOSH3)}


class Controller(NamedTuple):
    """Step-size control (static: hashable floats).  PI controller on the RMS error norm
    ``|e_i / (atol + rtol max(|x_i|, |x_new_i|))|``: an accepted step's next size is
    ``h safety err^-(p+i)/k err_prev^(p/k)``, a rejected one ``h max(fac_min, safety err^(-1/k))``."""

    rtol: float
    atol: float
    pcoeff: float = 0.4
    icoeff: float = 0.3
    safety: float = 0.9
    fac_min: float = 0.2
    fac_max: float = 10.0
    max_substeps: int = 100_000  # attempts per hold interval


class Stepper(NamedTuple):
    """Controller state carried from interval to interval (scalars)."""

    h: jnp.ndarray           # () next step to try, s
    err_prev: jnp.ndarray    # () error norm of the last accepted step
    accepted: jnp.ndarray    # () int32, accepted steps so far
    rejected: jnp.ndarray    # () int32
    capped: jnp.ndarray      # () int32, intervals left unfinished at max_substeps
    lockstep: jnp.ndarray    # () int32, attempts the batch ran (max over lanes per interval; see rollout)


def init_stepper(dt: float, dtype) -> Stepper:
    zi = jnp.zeros((), jnp.int32)
    return Stepper(jnp.asarray(dt / 16, dtype), jnp.ones((), dtype), zi, zi, zi, zi)


def _error_norm(x, x_new, err, ctl: Controller):
    xs, ns, es = (jax.tree_util.tree_leaves(y) for y in (x, x_new, err))
    terms = [(e / (ctl.atol + ctl.rtol * jnp.maximum(jnp.abs(a), jnp.abs(b)))) ** 2
             for a, b, e in zip(xs, ns, es)]
    return jnp.sqrt(functools.reduce(lambda u, v: u + v, terms) / len(terms))


def attempt(tab: Tableau, f, t, x, h, k1, aux1):
    """One try of the pair from (t, x) with step h.  ``f(t, x) -> (x', aux)``, aux =
    (tau, delta_eta, P) with tau a 3-tuple and P a scalar; ``k1, aux1 = f(t, x)``.
    Returns (x_new, error estimate, (k, aux) at x_new, (int tau^2, int P) over the step).

    The stages run in a ``lax.fori_loop`` with each component's stage values as an (s,)
    array: ``f`` is traced once.  Unrolled (one trace per stage) compiled 6x slower and,
    measured on the Table 2 scenario (RC, seed 0, 200 s), ran 3x slower (388 s vs 123 s)."""
    n = len(tab.c)
    A = jnp.asarray([list(r) + [0.0] * (n - len(r)) for r in ((),) + tab.a], dtype=jnp.result_type(t))
    C = jnp.asarray(tab.c, dtype=A.dtype)
    put = lambda K, i, k: jax.tree_util.tree_map(lambda Kl, kl: Kl.at[i].set(kl), K, k)
    K = jax.tree_util.tree_map(lambda v: jnp.zeros((n,) + jnp.shape(v), v.dtype).at[0].set(v), k1)
    AUX = jax.tree_util.tree_map(lambda v: jnp.zeros((n,) + jnp.shape(v), v.dtype).at[0].set(v), aux1)

    def stage(i, c):
        K, AUX = c
        xi = jax.tree_util.tree_map(lambda xl, Kl: xl + h * jnp.dot(A[i], Kl), x, K)
        ki, auxi = f(t + C[i] * h, xi)
        return put(K, i, ki), put(AUX, i, auxi)

    K, AUX = jax.lax.fori_loop(1, n, stage, (K, AUX))
    comb = lambda w: jax.tree_util.tree_map(lambda Kl: h * jnp.dot(jnp.asarray(w, A.dtype), Kl), K)
    x_new = jax.tree_util.tree_map(lambda xl, d: xl + d, x, comb(tab.b))
    err = comb(tab.b_err)
    b = jnp.asarray(tab.b, A.dtype)
    tau2 = tuple(h * jnp.dot(b, AUX[0][i] ** 2) for i in range(3))
    pot = h * jnp.dot(b, AUX[2])
    last = lambda tree: jax.tree_util.tree_map(lambda v: v[n - 1], tree)
    return x_new, err, (last(K), last(AUX)), (tau2, pot)


class _Loop(NamedTuple):
    elapsed: jnp.ndarray  # () time since t_k
    x: object
    k1: object
    aux1: object
    step: Stepper
    acc: mt.Accumulator
    done: jnp.ndarray     # () bool
    tries: jnp.ndarray    # () int32, attempts in this interval
    finite: jnp.ndarray   # () bool, the last attempt's solution, error and integrals were finite


def interval(tab: Tableau, ctl: Controller, f, accumulate, t0, dt, x, step: Stepper, acc,
             differentiable: bool = False, skip=False):
    """Integrate x' = f(t, x) over [t0, t0 + dt] with error control.

    ``accumulate(acc, t, h, aux, integrals) -> acc`` adds one accepted substep starting
    at t (``aux`` = f's aux there).  ``skip`` (bool scalar): leave x as it is (a diverged
    lane).  The loop also stops when the step falls below 1e-12 dt (no progress; counted
    as capped).  An attempt whose error norm or integrals are not finite is rejected; if the
    loop stops short after one, the returned state is NaN (a diverged trajectory for the
    caller, as under RK4).  Returns (x(t0 + dt), stepper, acc, tries, f's aux at (t0, x)):
    the last is the interval's first stage, which the caller records instead of evaluating
    f there once more."""
    dtype = jnp.result_type(t0)
    dt = jnp.asarray(dt, dtype)
    inv_k = 1.0 / tab.k

    def body(c: _Loop) -> _Loop:
        remaining = dt - c.elapsed
        clip = c.step.h >= remaining
        h = jnp.where(clip, remaining, c.step.h)
        t = t0 + c.elapsed
        x_new, err, (k_new, aux_new), integrals = attempt(tab, f, t, c.x, h, c.k1, c.aux1)
        e = _error_norm(c.x, x_new, err, ctl)
        # A non-finite attempt (the law's outputs, the new state or its integrals) is rejected
        # like a too-large step; the interval reports it if no smaller step is finite either.
        finite = jnp.isfinite(e) & jnp.isfinite(sum(integrals[0]) + integrals[1])
        ok = (e <= 1.0) & finite  # e <= 1 is False for NaN
        # The step sizes carry no derivative: gradients are those of the discrete solution.
        e_safe = jax.lax.stop_gradient(jnp.maximum(jnp.where(jnp.isfinite(e), e, 1e10), 1e-10))
        grow = ctl.safety * e_safe ** (-(ctl.pcoeff + ctl.icoeff) * inv_k) * c.step.err_prev ** (ctl.pcoeff * inv_k)
        shrink = jnp.maximum(ctl.fac_min, ctl.safety * e_safe ** (-inv_k))
        factor = jnp.where(ok, jnp.clip(grow, ctl.fac_min, ctl.fac_max), jnp.minimum(shrink, 1.0))
        h_next = h * factor
        h_next = jnp.where(ok & clip, jnp.maximum(h_next, c.step.h), h_next)  # a step cut to the hold point
        sel = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)
        acc_new = accumulate(c.acc, t, h, c.aux1, integrals)
        step = c.step._replace(h=h_next, err_prev=jnp.where(ok, e_safe, c.step.err_prev),
                               accepted=c.step.accepted + ok.astype(jnp.int32),
                               rejected=c.step.rejected + (~ok).astype(jnp.int32))
        return _Loop(jnp.where(ok, jnp.where(clip, dt, c.elapsed + h), c.elapsed), sel(x_new, c.x),
                     sel(k_new, c.k1), sel(aux_new, c.aux1), step, sel(acc_new, c.acc),
                     ok & clip, c.tries + 1, finite)

    k1, aux1 = f(t0, x)
    skip = jnp.asarray(skip)
    init = _Loop(jnp.zeros((), dtype), x, k1, aux1, step, acc, skip, jnp.zeros((), jnp.int32), jnp.array(True))
    h_min = 1e-12 * dt
    stop = lambda c: c.done | (c.step.h < h_min)
    if differentiable:
        def scan_body(c, _):
            new = body(c)
            return jax.tree_util.tree_map(lambda a, b: jnp.where(stop(c), b, a), new, c), None

        out, _ = jax.lax.scan(jax.checkpoint(scan_body), init, None, length=ctl.max_substeps)
    else:
        out = jax.lax.while_loop(lambda c: ~stop(c) & (c.tries < ctl.max_substeps), body, init)
    step = out.step._replace(capped=out.step.capped + (~out.done).astype(jnp.int32))
    # Stopped short on a non-finite attempt: the state is returned non-finite, so the caller's
    # divergence check sees it (as it sees RK4's) and freezes the trajectory at x(t0).
    failed = ~out.done & ~out.finite
    x_out = jax.tree_util.tree_map(lambda v: jnp.where(failed, jnp.asarray(jnp.nan, v.dtype), v), out.x)
    return x_out, step, out.acc, out.tries, aux1
