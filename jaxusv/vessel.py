"""CyberShip II 3-DOF model (paper Eqs. 1-2, SPEC §1).

All functions are pure and take a :class:`VesselParams` pytree whose leaves are
scalars, so a batch of perturbed vessels is the same pytree with a leading axis.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

# Coefficient names, in pytree order.  ``Xuu`` is X_|u|u, ``Yrv`` is Y_|r|v, etc.
COEFFICIENTS = (
    "m", "Iz", "xg", "Xudot", "Yvdot", "Yrdot", "Nvdot", "Nrdot",
    "Xu", "Xuu", "Xuuu", "Yv", "Yvv", "Yr", "Nv", "Nvv",
    "Yrv", "Yvr", "Yrr", "Nrv", "Nr", "Nvr", "Nrr",
)
# Inertial terms are not hydrodynamic: perturbation ``all_hydrodynamic`` leaves them alone.
HYDRODYNAMIC = COEFFICIENTS[3:]
# The unknown parameter vector theta of Eq. 14, in order.
THETA_NAMES = ("Yrv", "Yr", "Yvr", "Yrr", "Nrv", "Nr", "Nvr", "Nrr")


class VesselParams(NamedTuple):
    """Rigid-body and hydrodynamic coefficients (SI units), one scalar leaf each."""

    m: float
    Iz: float
    xg: float
    Xudot: float
    Yvdot: float
    Yrdot: float
    Nvdot: float
    Nrdot: float
    Xu: float
    Xuu: float
    Xuuu: float
    Yv: float
    Yvv: float
    Yr: float
    Nv: float
    Nvv: float
    Yrv: float
    Yvr: float
    Yrr: float
    Nrv: float
    Nr: float
    Nvr: float
    Nrr: float


# R1: Table 1 of the paper, plus the adaptive entries from Skjetne et al. 2004.
_PAPER = dict(
    m=23.8, Iz=1.76, xg=0.046, Xudot=-2.0, Yvdot=-10.0, Yrdot=0.0, Nvdot=0.0, Nrdot=-1.0,
    Xu=-0.7225, Xuu=-1.3274, Xuuu=-5.8664, Yv=-0.8612, Yvv=-36.2823, Yr=0.1079,
    Nv=0.1052, Nvv=5.0437,
    Yrv=-0.805, Yvr=-0.845, Yrr=-3.45, Nrv=0.130, Nr=-1.9, Nvr=0.080, Nrr=-0.75,
)
PRESETS = {
    "paper": _PAPER,
    "skjetne2004": dict(
        _PAPER, Xu=-0.72253, Xuu=-1.32742, Xuuu=-5.86643, Yv=-0.88965, Yvv=-36.47287,
        Yr=-7.250, Nv=0.03130, Nvv=3.95645,
    ),
}


def preset(name: str = "paper", **overrides: float) -> VesselParams:
    """A preset's coefficients with any of them overridden by name."""
    return VesselParams(**{**PRESETS[name], **overrides})


def theta_true(p: VesselParams):
    """The true value of the adaptive parameter vector theta (8,)."""
    return jnp.stack([jnp.asarray(getattr(p, n)) for n in THETA_NAMES])


def mass_matrix(p: VesselParams):
    """M (3, 3), Eq. 2."""
    m11 = p.m - p.Xudot
    m22 = p.m - p.Yvdot
    m23 = p.m * p.xg - p.Yrdot
    m32 = p.m * p.xg - p.Nvdot
    m33 = p.Iz - p.Nrdot
    z = jnp.zeros_like(jnp.asarray(m11))
    return jnp.stack([
        jnp.stack([m11, z, z]),
        jnp.stack([z, m22, m23]),
        jnp.stack([z, m32, m33]),
    ])


def coriolis_matrix(p: VesselParams, nu):
    """C(nu) (3, 3), skew-symmetric, Eq. 2."""
    u, v, r = nu[0], nu[1], nu[2]
    c13 = -(p.m - p.Yvdot) * v - (p.m * p.xg - p.Yrdot) * r
    c23 = (p.m - p.Xudot) * u
    z = jnp.zeros_like(c13)
    return jnp.stack([
        jnp.stack([z, z, c13]),
        jnp.stack([z, z, c23]),
        jnp.stack([-c13, -c23, z]),
    ])


def damping_matrix(p: VesselParams, nu, known_only: bool = False):
    """D(nu) (3, 3), Eq. 2.

    With ``known_only`` the terms in theta are dropped: this is the D_known of
    g(.) in SPEC §5 (d11 whole, -Y_v - Y_|v|v|v| in d22, -N_v - N_|v|v|v| in d32).
    """
    u, v, r = nu[0], nu[1], nu[2]
    au, av, ar = jnp.abs(u), jnp.abs(v), jnp.abs(r)
    d11 = -p.Xu - p.Xuu * au - p.Xuuu * u**2
    d22 = -p.Yv - p.Yvv * av
    d32 = -p.Nv - p.Nvv * av
    if known_only:
        d23 = jnp.zeros_like(d11)
        d33 = jnp.zeros_like(d11)
    else:
        d22 = d22 - p.Yrv * ar
        d23 = -p.Yr - p.Yvr * av - p.Yrr * ar
        d32 = d32 - p.Nrv * ar
        d33 = -p.Nr - p.Nvr * av - p.Nrr * ar
    z = jnp.zeros_like(d11)
    return jnp.stack([
        jnp.stack([d11, z, z]),
        jnp.stack([z, d22, d23]),
        jnp.stack([z, d32, d33]),
    ])


def rotation(psi):
    """J(psi) (3, 3), earth-from-body, Eq. 1."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([
        jnp.stack([c, -s, z]),
        jnp.stack([s, c, z]),
        jnp.stack([z, z, o]),
    ])


def nu_dot(p: VesselParams, nu, tau):
    """Body-frame acceleration M^-1 (tau - C(nu) nu - D(nu) nu), Eq. 2 (tau includes waves)."""
    rhs = tau - coriolis_matrix(p, nu) @ nu - damping_matrix(p, nu) @ nu
    return solve_mass(p, rhs)


def solve_mass(p: VesselParams, rhs):
    """M^-1 rhs in closed form: M is diag(m11) (+) a 2x2 block."""
    m11, m22, m33 = p.m - p.Xudot, p.m - p.Yvdot, p.Iz - p.Nrdot
    m23, m32 = p.m * p.xg - p.Yrdot, p.m * p.xg - p.Nvdot
    det = m22 * m33 - m23 * m32
    return jnp.stack([
        rhs[0] / m11,
        (m33 * rhs[1] - m23 * rhs[2]) / det,
        (m22 * rhs[2] - m32 * rhs[1]) / det,
    ])


def eta_dot(eta, nu):
    """Earth-frame velocity J(psi) nu, Eq. 1."""
    return rotation(eta[2]) @ nu
