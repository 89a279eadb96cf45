"""Step-size and sample-period stability of the velocity loop (R12, R13), and the inertias m_ii.

Near the target the closed-loop velocity error obeys m_ii r_e' = -beta_i r_e, a real
eigenvalue -beta_i/m_ii per axis.  RK4 is stable for lambda dt < 2.78 on the negative real
axis; a law held over a sample period T (zero-order hold) is stable for
lambda T < 2.  These are the only places the bounds and the inertias are computed:
config validation, Monte Carlo and tuning call them.

During the approach the saturated continuous law has a second, fast mode (R15): a weakly
unstable oscillation at about 3.7 |nu_re| rad/s, nu_re the reference velocity (Eq. 12),
nearly on the imaginary axis.  RK4 follows it only while dt 3.7 |nu_re| stays inside its
stability interval on the imaginary axis, |lambda| dt < 2 sqrt 2 (:func:`fast_mode_ratio`).
"""
from __future__ import annotations

from typing import Mapping, Optional

import numpy as np

from . import vessel as vs

#: RK4's stability interval on the negative real axis is about (-2.785, 0); stated as 2.78.
RK4_STABILITY_BOUND = 2.78
#: RK4's stability interval on the imaginary axis is (-2 sqrt 2, 2 sqrt 2) i.
RK4_IMAGINARY_BOUND = 2.0 * 2.0**0.5
#: Angular frequency of the fast mode per unit |nu_re| (1/m): 2.7-3.7 measured, the upper end.
FAST_MODE_PER_NU_RE = 3.7
#: A zero-order-hold loop is refused when max beta_i/m_ii * period >= 2.
SAMPLED_STABILITY_BOUND = 2.0


def inertias(vessel: vs.VesselParams) -> tuple:
    """(m_11, m_22, m_33) = (m - X_udot, m - Y_vdot, I_z - N_rdot), the diagonal of M (Eq. 2)."""
    return (vessel.m - vessel.Xudot, vessel.m - vessel.Yvdot, vessel.Iz - vessel.Nrdot)


def lightest_inertias(vessel: vs.VesselParams, spread: Mapping[str, float]) -> tuple:
    """Smallest (m_11, m_22, m_33) when each coefficient ``c`` named in ``spread`` ranges over
    ``c (1 -+ spread[c])``; coefficients not named stay nominal."""
    c = vessel._asdict()

    def low(name, sign):
        s = float(spread.get(name, 0.0))
        return min(sign * c[name] * (1 - s), sign * c[name] * (1 + s))

    return (low("m", 1) + low("Xudot", -1), low("m", 1) + low("Yvdot", -1), low("Iz", 1) + low("Nrdot", -1))


def rate(beta, m_ii) -> float:
    """max_i beta_i / m_ii (1/s): the fastest velocity-loop eigenvalue."""
    return float(max(np.asarray(beta, np.float64) / np.asarray(m_ii, np.float64)))


def max_dt(beta, m_ii) -> float:
    """Largest RK4 step (s) that keeps every axis of the velocity loop stable."""
    return RK4_STABILITY_BOUND / rate(beta, m_ii)


def max_period(beta, m_ii) -> float:
    """Largest sample period (s) of a held law that keeps the velocity loop stable."""
    return SAMPLED_STABILITY_BOUND / rate(beta, m_ii)


def beta_bound(m_ii, dt: float, period: Optional[float] = None) -> np.ndarray:
    """Per-axis upper bound b_i on beta_i: beta_i/m_ii dt < 2.78 and, if sampled, beta_i/m_ii T < 2."""
    r = RK4_STABILITY_BOUND / dt
    if period is not None:
        r = min(r, SAMPLED_STABILITY_BOUND / period)
    return np.asarray(m_ii, np.float64) * r


def min_lag(dt: float) -> float:
    """Smallest actuator time constant (s) RK4 at step dt integrates stably (its pole -1/T)."""
    return dt / RK4_STABILITY_BOUND


def fast_mode_rate(nu_re_max) -> float:
    """|lambda| (1/s) of the fast oscillatory mode at the largest |nu_re| of a run."""
    return FAST_MODE_PER_NU_RE * float(nu_re_max)


def fast_mode_ratio(dt: float, nu_re_max) -> float:
    """dt 3.7 max|nu_re| over RK4's imaginary-axis bound: > 1 means fixed-step RK4 at ``dt``
    cannot follow the fast mode and the input metrics depend on dt."""
    return dt * fast_mode_rate(nu_re_max) / RK4_IMAGINARY_BOUND


def max_dt_fast_mode(nu_re_max) -> float:
    """Largest RK4 step (s) that resolves the fast mode at |nu_re| = ``nu_re_max``."""
    return RK4_IMAGINARY_BOUND / fast_mode_rate(nu_re_max)
