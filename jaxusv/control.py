"""The RC and NTTC control laws and the adaptation law (Eqs. 12-18, SPEC §4-§5)."""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from . import region as rg
from .region import RegionParams
from .trajectory import TrajectoryParams
from .vessel import VesselParams, coriolis_matrix, damping_matrix, mass_matrix, rotation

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
    tau: jnp.ndarray            # (3,) commanded input after saturation
    theta_hat_dot: jnp.ndarray  # (8,) Eq. 16
    delta_eta: jnp.ndarray      # (3,) eta - eta0, yaw wrapped


def regression(nu, nu_re):
    """Phi(nu, nu_re) (3, 8), Eq. 14, for theta = [Y_|r|v, Y_r, Y_|v|r, Y_|r|r, N_|r|v, N_r, N_|v|r, N_|r|r]."""
    v, r = nu[1], nu[2]
    v_re, r_re = nu_re[1], nu_re[2]
    row = jnp.stack([-jnp.abs(r) * v_re, -r_re, -jnp.abs(v) * r_re, -jnp.abs(r) * r_re])
    z = jnp.zeros_like(row)
    return jnp.stack([jnp.concatenate([z, z]), jnp.concatenate([row, z]), jnp.concatenate([z, row])])


def _region_terms(eta0_fn, traj, region, gains, t, eta):
    d = rg.delta_eta(eta, eta0_fn(traj, t, eta))
    return d, rg.region_error(region, gains.kp, region.scaling * d)


def reference_velocity(eta0_fn: Callable, traj: TrajectoryParams, region: RegionParams,
                       gains: Gains, t, eta, nu):
    """nu_re (3,), Eq. 12 with constant L.

    eta0_dot is the derivative of eta0(t, eta) along (1, J(psi) nu): the LOS yaw
    depends on the ship's position, hence on ``nu``.
    """
    J = rotation(eta[2])
    _, eta0_dot = jax.jvp(lambda t_, e_: eta0_fn(traj, t_, e_), (t, eta), (jnp.ones_like(t), J @ nu))
    _, xi = _region_terms(eta0_fn, traj, region, gains, t, eta)
    return J.T @ eta0_dot - gains.eps * (J.T @ (xi / region.scaling))


def control(law: str, eta0_fn: Callable, vessel: VesselParams, traj: TrajectoryParams,
            region: RegionParams, gains: Gains, t, eta, nu, theta_hat) -> LawOutput:
    """Evaluate the RC or NTTC law (Eq. 15) and the update law (Eq. 16) at one instant."""
    J = rotation(eta[2])
    # R5: nu_re_dot is the exact derivative of nu_re(t, eta) along (1, J nu), nu held fixed.
    nu_re, nu_re_dot = jax.jvp(
        lambda t_, e_: reference_velocity(eta0_fn, traj, region, gains, t_, e_, nu),
        (t, eta), (jnp.ones_like(t), J @ nu))
    d, xi = _region_terms(eta0_fn, traj, region, gains, t, eta)
    r_e = nu - nu_re  # Eq. 13
    Phi = regression(nu, nu_re)
    g = (mass_matrix(vessel) @ nu_re_dot + coriolis_matrix(vessel, nu) @ nu_re
         + damping_matrix(vessel, nu, known_only=True) @ nu_re)
    tau = -J.T @ (region.scaling * xi) - gains.beta * r_e + Phi @ theta_hat + g  # RC (R6)
    if law == "nttc":
        k_bar = jnp.expm1(jnp.abs(gains.ks * d))  # Eq. 17
        tau = tau - J.T @ (region.scaling * (k_bar - gains.omega) * jnp.sign(d))  # Eq. 15
    elif law != "rc":
        raise ValueError(f"unknown law {law!r}; allowed: {LAWS}")
    tau = jnp.clip(tau, -gains.tau_max, gains.tau_max)  # R10
    theta_hat_dot = -gains.gamma * (Phi.T @ r_e)  # Eq. 16
    return LawOutput(tau, theta_hat_dot, d)
