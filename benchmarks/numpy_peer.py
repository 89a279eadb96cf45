"""Plain NumPy peer of the jaxusv closed loop: one trajectory, one Python loop over steps.

This is the "what a scientist writes first" baseline of ``python -m benchmarks``: the same
maths as :mod:`jaxusv` (docs/MODEL.md §1-7, §10) -- RK4 of the closed loop with the RC/NTTC
law evaluated at all four stages, ``nu_re_dot`` in closed form (R5), the NTTC
switching term, saturation (R10), the exactly discretised wave filters (R11) and
per-step metrics -- written with small NumPy arrays (3-vectors, 3x3 matrices),
float64 only.  It simulates one trajectory at a time; the benchmark times a short
run and *extrapolates* linearly to the batch and horizon of the table (trajectories
are independent and the cost per step is constant), and says so.

It also holds what both peers share: :func:`problem` turns a jaxusv ``Config`` into
plain numbers (the flat float64 vector ``P`` the Numba kernel reads), the wave
discretisation, and :func:`finalise` (accumulators -> docs/MODEL.md §10 metrics).

Limits (both peers refuse the rest with ``ValueError``): continuous controller
sampling, no actuator lag, built-in trajectory kinds ``line`` and ``paper``.
"""
from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

#: Same guard of the LOS squared distance as jaxusv.model.trajectory.LOS_MIN_DISTANCE_SQ (R4).
LOS_MIN_DISTANCE_SQ = 1e-9
#: Boundary band of docs/MODEL.md §10.
BAND = 0.95

# ----------------------------------------------------------------------------- layout of P
# Scalars and vectors the kernels read, in a flat float64 vector; OFF[name] is the offset.
_LAYOUT = (
    # vessel (derived)
    ("m11", 1), ("m22", 1), ("m23", 1), ("m32", 1), ("m33", 1), ("det", 1),
    ("Xu", 1), ("Xuu", 1), ("Xuuu", 1), ("Yv", 1), ("Yvv", 1), ("Yr", 1), ("Nv", 1), ("Nvv", 1),
    ("Yrv", 1), ("Yvr", 1), ("Yrr", 1), ("Nrv", 1), ("Nr", 1), ("Nvr", 1), ("Nrr", 1),
    # trajectory
    ("U", 1), ("Kr", 1), ("w", 1), ("tph", 1), ("tsw", 1),
    # region
    ("Rp2", 1), ("Ry2", 1), ("Ry", 1), ("bp_lo", 1), ("bp_hi", 1), ("by_lo", 1), ("L", 3),
    # gains
    ("k12", 1), ("k3", 1), ("half_k12", 1), ("half_k3", 1), ("eps", 1), ("beta", 3), ("gamma", 8),
    ("omega", 3), ("ks", 3), ("tau_max", 3),
    # waves: A_d (row-major), chol (l00, l10, l11), K_w
    ("Ad", 4), ("chol", 3), ("Kw", 1),
    # initial state, step, divergence bound
    ("eta0", 3), ("nu0", 3), ("th0", 8), ("dt", 1), ("div", 1),
)
OFF = {}
_n = 0
for _name, _size in _LAYOUT:
    OFF[_name] = _n
    _n += _size
P_SIZE = _n
del _n, _name, _size


class Problem(NamedTuple):
    """One scenario as plain numbers (shared by the NumPy and Numba peers)."""

    law: str            # "nttc" | "rc"
    kind: str           # "line" | "paper"
    curve_yaw: str      # "tangent" | "printed"
    waves: bool
    dt: float
    n_steps: int
    t_final: float
    P: np.ndarray       # (P_SIZE,) float64, see OFF

    def get(self, name, size=1):
        o = OFF[name]
        return self.P[o] if size == 1 else self.P[o:o + size]


def expm(A: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a degree-20 Taylor series
    (float64 accurate for the small 4x4 Van Loan matrix; no SciPy needed)."""
    A = np.asarray(A, np.float64)
    norm = np.max(np.sum(np.abs(A), axis=1))
    j = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0 else 0
    X = A / 2.0**j
    E = np.eye(A.shape[0])
    term = np.eye(A.shape[0])
    for k in range(1, 21):
        term = term @ X / k
        E = E + term
    for _ in range(j):
        E = E @ E
    return E


def wave_model(sigma, lam, omega0, q, h):
    """Exact (Van Loan) discretisation over a hold interval h, as jaxusv.model.waves.discretise:
    (A_d (2,2), chol (2,2) lower factor of Q_d, K_w)."""
    A = np.array([[0.0, 1.0], [-omega0**2, -2.0 * lam * omega0]])
    BQB = np.array([[0.0, 0.0], [0.0, q]])
    Z = np.zeros((4, 4))
    Z[:2, :2] = -A
    Z[:2, 2:] = BQB
    Z[2:, 2:] = A.T
    F = expm(Z * h)
    A_d = F[2:, 2:].T
    Q_d = A_d @ F[:2, 2:]
    Q_d = 0.5 * (Q_d + Q_d.T)
    l11 = math.sqrt(max(Q_d[0, 0], 0.0))
    l21 = Q_d[1, 0] / l11 if l11 > 0 else 0.0
    l22 = math.sqrt(max(Q_d[1, 1] - l21**2, 0.0))
    return A_d, np.array([[l11, 0.0], [l21, l22]]), 2.0 * lam * omega0 * sigma


def problem(cfg) -> Problem:
    """A jaxusv :class:`~jaxusv.config.Config` as plain numbers (float64)."""
    from jaxusv.model import vessel as vs

    sim, ctl, reg, tr, wv = cfg.simulation, cfg.controller, cfg.region, cfg.trajectory, cfg.waves
    if ctl.sampling != "continuous":
        raise ValueError("peer supports controller.sampling = 'continuous' only")
    if any(T > 0 for T in cfg.actuator.time_constant):
        raise ValueError("peer supports actuator.time_constant = 0 (no lag) only")
    if tr.kind not in ("line", "paper"):
        raise ValueError(f"peer supports trajectory.kind 'line' or 'paper', got {tr.kind!r}")
    p = cfg.vessel.params()
    theta0 = cfg.initial.theta_hat
    if theta0 == "true":
        theta0 = [getattr(p, n) for n in vs.THETA_NAMES]
    m11, m22, m33 = p.m - p.Xudot, p.m - p.Yvdot, p.Iz - p.Nrdot
    m23, m32 = p.m * p.xg - p.Yrdot, p.m * p.xg - p.Nvdot
    kp = ctl.kp
    A_d, chol, K_w = wave_model(wv.sigma, wv.lambda_, wv.omega0, wv.intensity, sim.dt)
    vals = dict(
        m11=m11, m22=m22, m23=m23, m32=m32, m33=m33, det=m22 * m33 - m23 * m32,
        Xu=p.Xu, Xuu=p.Xuu, Xuuu=p.Xuuu, Yv=p.Yv, Yvv=p.Yvv, Yr=p.Yr, Nv=p.Nv, Nvv=p.Nvv,
        Yrv=p.Yrv, Yvr=p.Yvr, Yrr=p.Yrr, Nrv=p.Nrv, Nr=p.Nr, Nvr=p.Nvr, Nrr=p.Nrr,
        U=tr.speed, Kr=tr.amplitude, w=tr.frequency, tph=tr.phase_time, tsw=tr.t_switch,
        Rp2=reg.radius**2, Ry2=reg.yaw_bound**2, Ry=reg.yaw_bound,
        bp_lo=(BAND * reg.radius) ** 2, bp_hi=reg.radius**2, by_lo=BAND * reg.yaw_bound, L=reg.scaling,
        k12=kp[0] + kp[1], k3=kp[2], half_k12=0.5 * (kp[0] + kp[1]), half_k3=0.5 * kp[2], eps=ctl.eps,
        beta=ctl.beta, gamma=ctl.gamma, omega=ctl.omega, ks=ctl.ks_resolved(reg), tau_max=ctl.tau_max,
        Ad=A_d.ravel(), chol=[chol[0, 0], chol[1, 0], chol[1, 1]], Kw=K_w,
        eta0=cfg.initial.eta, nu0=cfg.initial.nu, th0=theta0, dt=sim.dt, div=sim.divergence_bound,
    )
    P = np.zeros(P_SIZE)
    for name, size in _LAYOUT:
        P[OFF[name]:OFF[name] + size] = vals[name]
    n = int(round(sim.t_final / sim.dt))
    return Problem(ctl.law, tr.kind, tr.curve_yaw, bool(wv.enabled), float(sim.dt), n, n * float(sim.dt), P)


# ----------------------------------------------------------------------------- metrics

#: Accumulator fields both peers return, per trajectory.
ACC_FIELDS = ("sum_tau2", "max_abs_tau", "tv", "sum_potential", "n_inside", "n_boundary",
              "first_entry", "n_after", "n_inside_after", "diverged", "eta", "nu", "theta_hat",
              "final_delta_eta")


def finalise(acc: dict, prob: Problem) -> dict:
    """Accumulators (arrays with a leading trajectory axis) -> the metrics of docs/MODEL.md §10
    under jaxusv.sim.metrics.Metrics' names, plus the final state."""
    n = float(prob.n_steps)
    n_in = acc["n_inside"].astype(float)
    n_after = acc["n_after"].astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "rms_tau": np.sqrt(acc["sum_tau2"] / n),
            "max_abs_tau": acc["max_abs_tau"],
            "final_eta": acc["eta"],
            "final_delta_eta": acc["final_delta_eta"],
            "in_region_fraction": n_in / n,
            "boundary_fraction": np.where(n_in > 0, acc["n_boundary"] / np.maximum(n_in, 1), np.nan),
            "first_entry_time": np.where(np.isfinite(acc["first_entry"]), acc["first_entry"], np.nan),
            "tau_total_variation": acc["tv"] / prob.t_final,
            "diverged": acc["diverged"].astype(bool),
            "left_after_entry": acc["n_inside_after"] < acc["n_after"],
            "in_region_fraction_after_entry": np.where(n_after > 0, acc["n_inside_after"] / np.maximum(n_after, 1), np.nan),
            "mean_potential": acc["sum_potential"] / n,
            "final_nu": acc["nu"],
            "final_theta_hat": acc["theta_hat"],
        }


# ----------------------------------------------------------------------------- the loop

def _wrap(a):
    return math.pi - (math.pi - a) % (2.0 * math.pi)


class _Numbers:
    """The Problem unpacked into NumPy arrays once (the loop reads attributes)."""

    def __init__(self, prob: Problem):
        g = prob.get
        self.nttc = prob.law == "nttc"
        self.paper = prob.kind == "paper"
        self.printed = prob.curve_yaw == "printed"
        self.M = np.array([[g("m11"), 0.0, 0.0], [0.0, g("m22"), g("m23")], [0.0, g("m32"), g("m33")]])
        self.Minv = np.linalg.inv(self.M)
        for k in ("Xu", "Xuu", "Xuuu", "Yv", "Yvv", "Yr", "Nv", "Nvv", "Yrv", "Yvr", "Yrr", "Nrv", "Nr",
                  "Nvr", "Nrr", "U", "Kr", "w", "tph", "tsw", "Rp2", "Ry2", "Ry", "bp_lo", "bp_hi", "by_lo",
                  "k12", "k3", "half_k12", "half_k3", "eps", "Kw", "div", "m11", "m22", "m23"):
            setattr(self, k, float(g(k)))
        for k, n in (("L", 3), ("beta", 3), ("gamma", 8), ("omega", 3), ("ks", 3), ("tau_max", 3)):
            setattr(self, k, np.array(g(k, n)))
        self.Ad = np.array(g("Ad", 4)).reshape(2, 2)
        l00, l10, l11 = g("chol", 3)
        self.chol = np.array([[l00, 0.0], [l10, l11]])


def _centre(S: _Numbers, t, eta, J, nu):
    """eta0, eta0_dot (along (1, J nu)) and eta0_ddot (nu held fixed)."""
    x0, x0d, x0dd = S.U * t, S.U, 0.0
    curved = S.paper and t > S.tsw
    if curved:
        ph = S.w * (t - S.tph)
        y0, y0d = S.Kr * math.sin(ph), S.Kr * S.w * math.cos(ph)
        y0dd, y0ddd = -S.Kr * S.w**2 * math.sin(ph), -S.Kr * S.w**3 * math.cos(ph)
        if S.printed:
            psi0 = S.w * S.Kr * math.cos(ph)
            psi0d = -S.w**2 * S.Kr * math.sin(ph)
            psi0dd = -S.w**3 * S.Kr * math.cos(ph)
        else:
            den = x0d**2 + y0d**2
            psi0 = math.atan2(y0d, x0d)
            psi0d = x0d * y0dd / den
            psi0dd = x0d * y0ddd / den - x0d * y0dd * 2.0 * y0d * y0dd / den**2
    else:
        y0 = y0d = y0dd = 0.0
        vel = J @ nu
        e = np.array([x0, y0]) - eta[:2]
        ed = np.array([x0d, y0d]) - vel[:2]
        edd = np.array([x0dd + vel[1] * nu[2], y0dd - vel[0] * nu[2]])
        raw = e @ e
        d2 = max(raw, LOS_MIN_DISTANCE_SQ)
        d2d = 2.0 * (e @ ed) if raw > LOS_MIN_DISTANCE_SQ else 0.0
        num = e[0] * ed[1] - e[1] * ed[0]
        numd = e[0] * edd[1] - e[1] * edd[0]
        psi0 = math.atan2(e[1], e[0])
        psi0d = num / d2
        psi0dd = numd / d2 - num * d2d / d2**2
    return np.array([x0, y0, psi0]), np.array([x0d, y0d, psi0d]), np.array([x0dd, y0dd, psi0dd])


def _law(S: _Numbers, t, eta, nu, th):
    """(tau after saturation, theta_hat_dot, delta_eta) at one instant (Eqs. 12-18)."""
    c, s = math.cos(eta[2]), math.sin(eta[2])
    J = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    dJT = np.array([[-s, c, 0.0], [-c, -s, 0.0], [0.0, 0.0, 0.0]])
    eta0, eta0d, eta0dd = _centre(S, t, eta, J, nu)
    de = eta - eta0
    de[2] = _wrap(de[2])
    dL = S.L * de
    dLd = S.L * (J @ nu - eta0d)
    f1 = dL[0] ** 2 + dL[1] ** 2 - S.Rp2
    f3 = dL[2] ** 2 - S.Ry2
    a = 2.0 * S.k12 * max(f1, 0.0)
    b = 2.0 * S.k3 * max(f3, 0.0)
    ad = 2.0 * S.k12 * 2.0 * (dL[0] * dLd[0] + dL[1] * dLd[1]) if f1 > 0 else 0.0
    bd = 2.0 * S.k3 * 2.0 * dL[2] * dLd[2] if f3 > 0 else 0.0
    gain = np.array([a, a, b])
    xi = gain * dL
    xid = np.array([ad, ad, bd]) * dL + gain * dLd
    w = eta0d - S.eps * xi / S.L
    wd = eta0dd - S.eps * xid / S.L
    nu_re = J.T @ w
    nu_re_dot = dJT @ w * nu[2] + J.T @ wd   # R5, closed form
    r_e = nu - nu_re
    u, v, r = nu
    row = np.array([-abs(r) * nu_re[1], -nu_re[2], -abs(v) * nu_re[2], -abs(r) * nu_re[2]])
    Phi = np.zeros((3, 8))
    Phi[1, :4] = row
    Phi[2, 4:] = row
    c13 = -S.m22 * v - S.m23 * r
    c23 = S.m11 * u
    C = np.array([[0.0, 0.0, c13], [0.0, 0.0, c23], [-c13, -c23, 0.0]])
    Dk = np.array([[-S.Xu - S.Xuu * abs(u) - S.Xuuu * u * u, 0.0, 0.0],
                   [0.0, -S.Yv - S.Yvv * abs(v), 0.0],
                   [0.0, -S.Nv - S.Nvv * abs(v), 0.0]])
    g = S.M @ nu_re_dot + C @ nu_re + Dk @ nu_re
    tau = -J.T @ (S.L * xi) - S.beta * r_e + Phi @ th + g
    if S.nttc:
        tau = tau - J.T @ (S.L * (np.expm1(np.abs(S.ks * de)) - S.omega) * np.sign(de))
    tau = np.clip(tau, -S.tau_max, S.tau_max)
    return tau, -S.gamma * (Phi.T @ r_e), de


def _vessel(S: _Numbers, eta, nu, tau):
    """(eta_dot, nu_dot) of Eqs. 1-2."""
    u, v, r = nu
    c, s = math.cos(eta[2]), math.sin(eta[2])
    J = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    c13 = -S.m22 * v - S.m23 * r
    c23 = S.m11 * u
    C = np.array([[0.0, 0.0, c13], [0.0, 0.0, c23], [-c13, -c23, 0.0]])
    au, av, ar = abs(u), abs(v), abs(r)
    D = np.array([[-S.Xu - S.Xuu * au - S.Xuuu * u * u, 0.0, 0.0],
                  [0.0, -S.Yv - S.Yvv * av - S.Yrv * ar, -S.Yr - S.Yvr * av - S.Yrr * ar],
                  [0.0, -S.Nv - S.Nvv * av - S.Nrv * ar, -S.Nr - S.Nvr * av - S.Nrr * ar]])
    return J @ nu, S.Minv @ (tau - C @ nu - D @ nu)


def _rhs(S, t, x, tau_wave):
    tau, thd, de = _law(S, t, x[0:3], x[3:6], x[6:14])
    eta_d, nu_d = _vessel(S, x[0:3], x[3:6], tau + tau_wave)
    return np.concatenate([eta_d, nu_d, thd]), tau, de


def _delta_eta(S, t, eta):
    c, s = math.cos(eta[2]), math.sin(eta[2])
    J = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    de = eta - _centre(S, t, eta, J, np.zeros(3))[0]
    de[2] = _wrap(de[2])
    return de


def simulate_one(prob: Problem, noise=None, seed: int = 0) -> dict:
    """One trajectory; returns its accumulators (ACC_FIELDS, no leading axis).

    ``noise`` (n_steps, 6): the standard normals that advance the wave filters after
    step k (row k, DOF-major: [z_u1, z_u2, z_v1, ...]), e.g. JAX's for a cross-check;
    default: NumPy's generator seeded ``seed``, drawn up front for the whole run.
    """
    S = _Numbers(prob)
    N, dt = prob.n_steps, prob.dt
    if prob.waves and noise is None:
        noise = np.random.default_rng(seed).standard_normal((N, 6))
    x = np.concatenate([prob.get("eta0", 3), prob.get("nu0", 3), prob.get("th0", 8)])
    wave = np.zeros((3, 2))
    sum_tau2 = np.zeros(3)
    max_tau = np.zeros(3)
    tv = np.zeros(3)
    prev = np.zeros(3)
    sum_pot = 0.0
    n_in = n_bd = n_after = n_in_after = 0
    first = math.inf
    diverged = False
    zero3 = np.zeros(3)
    for k in range(N):
        t = k * dt
        tw = S.Kw * wave[:, 1] if prob.waves else zero3
        k1, tau, de = _rhs(S, t, x, tw)
        # metrics of step k (state x_k, applied tau_k)
        dL = S.L * de
        dp2 = dL[0] ** 2 + dL[1] ** 2
        f1, f3 = dp2 - S.Rp2, dL[2] ** 2 - S.Ry2
        inside = f1 <= 0 and f3 <= 0
        dpsi = abs(dL[2])
        bnd = (S.bp_lo <= dp2 <= S.bp_hi) or (S.by_lo <= dpsi <= S.Ry)
        sum_tau2 += tau**2
        np.maximum(max_tau, np.abs(tau), out=max_tau)
        if k > 0:
            tv += np.abs(tau - prev)
        prev = tau
        sum_pot += S.half_k12 * max(f1, 0.0) ** 2 + S.half_k3 * max(f3, 0.0) ** 2
        if inside:
            n_in += 1
            n_bd += bool(bnd)
            first = min(first, t)
        if first < math.inf:
            n_after += 1
            n_in_after += inside
        # RK4 (law at every stage, wave force held)
        h = 0.5 * dt
        k2 = _rhs(S, t + h, x + h * k1, tw)[0]
        k3 = _rhs(S, t + h, x + h * k2, tw)[0]
        k4 = _rhs(S, t + dt, x + dt * k3, tw)[0]
        new = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if prob.waves:
            z = noise[k].reshape(3, 2)
            wave = wave @ S.Ad.T + z @ S.chol.T
        bad = not np.all(np.isfinite(new)) or np.any(np.abs(new[3:6]) > S.div)
        diverged = diverged or bad
        if not diverged:
            x = new
    de_N = _delta_eta(S, N * dt, x[0:3])
    return dict(sum_tau2=sum_tau2, max_abs_tau=max_tau, tv=tv, sum_potential=sum_pot, n_inside=n_in,
                n_boundary=n_bd, first_entry=first, n_after=n_after, n_inside_after=n_in_after,
                diverged=diverged, eta=x[0:3].copy(), nu=x[3:6].copy(), theta_hat=x[6:14].copy(),
                final_delta_eta=de_N)


def run(cfg, n_trajectories: int = 1, seed: int = 0, noise=None) -> dict:
    """Simulate ``n_trajectories`` of ``cfg`` one after another.

    Returns {'metrics': finalise(...), 'wall_s', 'steps_per_s', 'n_steps', ...}.
    ``noise`` (n_trajectories, n_steps, 6) replaces the generator (see simulate_one).
    """
    prob = problem(cfg)
    start = time.perf_counter()
    accs = [simulate_one(prob, None if noise is None else noise[i], seed + i) for i in range(n_trajectories)]
    wall = time.perf_counter() - start
    acc = {k: np.asarray([a[k] for a in accs]) for k in ACC_FIELDS}
    return {"metrics": finalise(acc, prob), "wall_s": wall, "n_steps": prob.n_steps,
            "n_trajectories": n_trajectories, "steps_per_s": n_trajectories * prob.n_steps / wall,
            "precision": "float64", "threads": 1}
