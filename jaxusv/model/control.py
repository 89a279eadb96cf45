"""The RC and NTTC control laws and the adaptation law (Eqs. 12-18, docs/MODEL.md §4-§5),
written on tuples of components (the rollout's layout); :data:`jaxusv.laws.RC` and
:data:`jaxusv.laws.NTTC` wrap :func:`law` as :class:`~jaxusv.model.law.Law` values.

:func:`check_user` checks the older form of a user law, ``law_fn(ctx, t, eta, nu, theta_hat)
-> (tau, theta_hat_dot)`` with (3,) / (8,) arrays, which :func:`jaxusv.laws.from_law_fn`
wraps as a :class:`~jaxusv.model.law.Law` whose params are the config's gains.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from . import region as rg
from . import vec
from .vec import Vec
from .law import LawContext
from .region import RegionParams
from .trajectory import TrajectoryParams
from .vessel import (VesselParams, body_to_earth, coriolis_times, damping_times, earth_to_body, mass,
                     mass_times)

LAWS = ("nttc", "rc")


class Gains(NamedTuple):
    """Controller gains; every leaf may be batched or differentiated."""

    kp: jnp.ndarray       # (3,) potential gains k_p
    eps: jnp.ndarray      # () reference-vector gain epsilon, Eq. 12
    beta: jnp.ndarray     # (3,) diag(beta_v), Eq. 15
    gamma: jnp.ndarray    # (8,) diag(Gamma), Eq. 16
    omega: jnp.ndarray    # (3,) switching offsets, Eq. 15
    sigma: jnp.ndarray    # (3,) margins sigma, Eq. 18
    ks: jnp.ndarray       # (3,) diag(K_s), Eq. 17
    tau_max: jnp.ndarray  # (3,) saturation [N, N, N m], R10


class LawOutput(NamedTuple):
    tau: tuple            # (3) commanded input after saturation
    theta_hat_dot: tuple  # (8) Eq. 16
    delta_eta: tuple      # (3) eta - eta0, yaw wrapped


def regression_row(nu, nu_re) -> tuple:
    """phi (4) with Phi(nu, nu_re) = [[0, 0], [phi, 0], [0, phi]] (3 x 8), Eq. 14, for
    theta = [Y_|r|v, Y_r, Y_|v|r, Y_|r|r, N_|r|v, N_r, N_|v|r, N_|r|r]."""
    v, r = nu[1], nu[2]
    v_re, r_re = nu_re[1], nu_re[2]
    return (-jnp.abs(r) * v_re, -r_re, -jnp.abs(v) * r_re, -jnp.abs(r) * r_re)


def _dot(a, b):
    return sum(ai * bi for ai, bi in zip(a, b))


def _region_terms(eta0_fn, traj, region, gains, t, eta):
    d = rg.delta_eta(eta, eta0_fn(traj, t, eta))
    return d, rg.region_error(region, gains.kp, rg.scaled(region, d))


def reference_velocity(eta0_fn: Callable, traj: TrajectoryParams, region: RegionParams,
                       gains: Gains, t, eta, nu) -> tuple:
    """nu_re, Eq. 12 with constant L: J^T eta0_dot - eps J^T L^-1 Xi_e.

    eta0_dot is the derivative of eta0(t, eta) along (1, J(psi) nu): the LOS yaw
    depends on the ship's position, hence on ``nu``.
    """
    _, eta0_dot = jax.jvp(lambda t_, e_: eta0_fn(traj, t_, e_), (t, eta),
                          (jnp.ones_like(t), body_to_earth(eta[2], nu)))
    _, xi = _region_terms(eta0_fn, traj, region, gains, t, eta)
    w = tuple(eta0_dot[i] - (gains.eps / region.scaling[i]) * xi[i] for i in range(3))  # eps L^-1: no division in the loop
    return earth_to_body(eta[2], w)


def law(law: str, eta0_fn: Callable, vessel: VesselParams, traj: TrajectoryParams,
        region: RegionParams, gains: Gains, t, eta, nu, theta_hat) -> LawOutput:
    """Evaluate the RC or NTTC law (Eq. 15) and the update law (Eq. 16) at one instant.
    Vectors in and out are tuples of components (:mod:`jaxusv.model.vec`)."""
    eta, nu, theta_hat = vec.of(eta, 3), Vec(vec.of(nu, 3)), vec.of(theta_hat, 8)
    # R5: nu_re_dot is the exact derivative of nu_re(t, eta) along (1, J nu), nu held fixed.
    nu_re, nu_re_dot = jax.jvp(
        lambda t_, e_: reference_velocity(eta0_fn, traj, region, gains, t_, e_, nu),
        (t, eta), (jnp.ones_like(t), body_to_earth(eta[2], nu)))
    d, xi = _region_terms(eta0_fn, traj, region, gains, t, eta)
    nu_re = Vec(nu_re)
    r_e = nu - nu_re  # Eq. 13
    phi = regression_row(nu, nu_re)
    Phi_theta = (0.0, _dot(phi, theta_hat[:4]), _dot(phi, theta_hat[4:]))  # Phi theta_hat, Eq. 14
    g = (Vec(mass_times(mass(vessel), nu_re_dot)) + coriolis_times(vessel, nu, nu_re)
         + damping_times(vessel, nu, nu_re, known_only=True))
    z = Vec(rg.scaled(region, xi))  # L Xi_e
    if law == "nttc":
        # Eq. 17, k_bar = e^|K_s delta_eta| - 1: exp - 1 rather than expm1 (2.5x the cost in XLA's CPU
        # loops); the difference, < 1 ulp of 1, is nothing beside omega = 0.5.
        k_bar = Vec(jnp.exp(jnp.abs(gains.ks[i] * d[i])) - 1.0 for i in range(3))
        z = z + rg.scaled(region, (k_bar - gains.omega) * Vec(map(jnp.sign, d)))
    elif law != "rc":
        raise ValueError(f"unknown law {law!r}; allowed: {LAWS}")
    Jz = Vec(earth_to_body(eta[2], z))
    tau = -Jz - gains.beta * r_e + Phi_theta + g  # RC (R6) / NTTC (Eq. 15)
    tau = tuple(jnp.clip(tau[i], -gains.tau_max[i], gains.tau_max[i]) for i in range(3))  # R10
    theta_hat_dot = tuple(-gains.gamma[j] * phi[j % 4] * r_e[1 + j // 4] for j in range(8))  # Eq. 16: -Gamma Phi^T r_e
    return LawOutput(tau, theta_hat_dot, d)


def control(law_name: str, eta0_fn: Callable, vessel: VesselParams, traj: TrajectoryParams,
            region: RegionParams, gains: Gains, t, eta, nu, theta_hat) -> LawOutput:
    """:func:`law` with (3,), (3,), (8,) arrays in and out."""
    out = law(law_name, eta0_fn, vessel, traj, region, gains, t, eta, nu, theta_hat)
    return LawOutput(*(vec.stack(x) for x in out))


# --------------------------------------------------------------------------- a user's law_fn

def _describe(x) -> str:
    leaves = jax.tree_util.tree_leaves(x)
    return ", ".join(f"{tuple(l.shape)} {l.dtype}" for l in leaves) or "nothing"


def check_user(law_fn: Callable, eta0_fn: Callable, vessel, traj, region, gains, dtype) -> None:
    """Refuse a ``law_fn`` that does not return ``(tau (3,), theta_hat_dot (8,))`` of floats, with
    a one-line message naming ``law_fn`` and what it returned (checked once, by abstract
    evaluation: nothing runs).  ``vessel`` ... ``gains``: the run's parameters (any leaves)."""
    spec = lambda x: jax.ShapeDtypeStruct(jnp.shape(x), dtype)
    t, e3, e8 = jax.ShapeDtypeStruct((), dtype), jax.ShapeDtypeStruct((3,), dtype), jax.ShapeDtypeStruct((8,), dtype)
    args = jax.tree_util.tree_map(spec, (vessel, traj, region, gains))
    name = jnp.dtype(dtype).name

    def call(vessel, traj, region, gains, t, eta, nu, theta_hat):
        eta0 = lambda t_, e_: vec.stack(vec.of(eta0_fn(traj, t_, vec.of(e_, 3)), 3))
        return law_fn(LawContext(vessel, traj, region, eta0, gains.tau_max, gains), t, eta, nu, theta_hat)

    try:
        out = jax.eval_shape(call, *args, t, e3, e3, e8)
    except Exception as e:  # the user's code: say where it failed, keep JAX's reason
        raise TypeError(f"law_fn: calling it as law_fn(LawContext, t: () {name}, eta: (3,) {name}, nu: (3,) {name}, "
                        f"theta_hat: (8,) {name}) failed: {type(e).__name__}: {e}") from e
    if not (isinstance(out, (tuple, list)) and len(out) == 2):
        raise TypeError(f"law_fn: must return a pair (tau (3,), theta_hat_dot (8,)), got {_describe(out)}")
    for what, x, n in (("tau", out[0], 3), ("theta_hat_dot", out[1], 8)):
        try:
            x = jax.eval_shape(jnp.asarray, x)
        except Exception:  # a ragged or non-numeric value
            raise TypeError(f"law_fn: {what} must be a ({n},) array, got {_describe(x)}") from None
        if x.shape != (n,):
            raise TypeError(f"law_fn: {what} must be a ({n},) array, got {_describe(x)}")
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise TypeError(f"law_fn: {what} must be floating-point, got {x.dtype} "
                            f"(write 0.0, not 0, or cast with jnp.asarray(..., float))")
