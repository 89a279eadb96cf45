"""The reference-speed barrier: an upper bound on eps derived from the model (docs/TUNING.md).

Outside the region the reference velocity of Eq. 12 is nu_re = J^T eta0_dot - eps J^T L^-1 Xi_e,
and the quartic potential makes |L^-1 Xi_e| large far from the centre (15 680 m/s per unit eps
at the paper's initial state).  It enters the held law twice:

- through C(nu) nu_re in g: the velocity loop sees d(M^-1 C(nu) nu_re)/d nu, a rate
  eps * k_C with k_C = || M^-1 d_nu[C(nu) w] ||_2, w = J^T L^-1 Xi_e per unit eps;
- through the feed-forward M nu_re_dot, nu_re_dot = -eps J^T L^-1 (dXi_e/d delta_eta) J nu:
  a rate eps * k_H with k_H the spectral radius of L^-1 dXi_e/d delta_eta.

Both must stay inside the stability interval of the discretisation, the same rate bound r
as beta_i/m_ii (RK4's real-axis bound and the sampled loop's: r = min(2.78 / dt, 2 / period)),
evaluated at the initial state, where |delta_eta| and therefore both rates are largest on the
approach:

    eps_max = r / max(k_C, k_H)

(inf when the ship starts inside the region: Xi_e = 0 there).  The box uses
``barrier_margin * eps_max``.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model import region as rg
from ..model import stability
from ..model import vessel as vs
from ..sim.rollout import Params, Settings


class Barrier(NamedTuple):
    eps_max: float     # r / max(k_C, k_H) (before the margin); inf inside the region
    rate_bound: float  # r = min(2.78 / dt, 2 / period), 1/s
    k_C: float         # 1/s per unit eps: the reference-speed coupling through C(nu) nu_re
    k_H: float         # 1/s per unit eps: the feed-forward through nu_re_dot
    speed: float       # |L^-1 Xi_e| at the initial state, per unit eps


def eps_barrier(settings: Settings, params: Params) -> Barrier:
    """The barrier at the initial state of ``params`` (nominal vessel), float64."""
    p = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), params)
    region, kp, L = p.region, p.gains.kp, p.region.scaling
    eta = tuple(p.initial.eta[i] for i in range(3))
    centre = settings.eta0_fn()(p.trajectory, jnp.asarray(0.0, jnp.float64), eta)
    d0 = jnp.stack(rg.delta_eta(eta, centre))

    def xi(d):  # L^-1 Xi_e(L delta_eta)
        return jnp.stack(rg.region_error(region, kp, rg.scaled(region, tuple(d)))) / L

    x = xi(d0)
    k_H = float(np.max(np.abs(np.linalg.eigvals(np.asarray(jax.jacfwd(xi)(d0))))))
    w = vs.earth_to_body(eta[2], tuple(x))
    A = jax.jacfwd(lambda nu: jnp.stack(vs.solve_mass(p.vessel, vs.coriolis_times(p.vessel, tuple(nu), w))))(
        jnp.zeros(3, jnp.float64))
    k_C = float(np.linalg.norm(np.asarray(A), 2))
    period = settings.period_steps * settings.dt if settings.sampling == "sampled" else None
    r = float(stability.beta_bound([1.0], settings.dt, period)[0])  # the fixed-step and sampling rate bound
    k = max(k_C, k_H)
    return Barrier(r / k if k > 0 else math.inf, r, k_C, k_H, float(np.linalg.norm(np.asarray(x))))
