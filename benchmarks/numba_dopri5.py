"""Numba peer of jaxusv's converged continuous mode: Dormand-Prince 5(4) with the same PI
step-size controller and hold grid as :mod:`jaxusv.sim.adaptive`, ``prange`` over
trajectories, float64.

Per hold interval [t_k, t_k + dt) the wave force is held; the vector field (the RC/NTTC
law and the vessel, :func:`benchmarks.numba_peer.rhs`) is integrated in error-controlled
substeps that never cross t_k + dt, the step size carried from interval to interval:

* error norm: RMS over the 14 state components of ``e_i / (atol + rtol max(|x_i|, |x_new_i|))``,
  a step accepted when it is <= 1;
* PI controller: an accepted step's next size is ``h 0.9 err^-0.14 err_prev^0.08`` clipped
  to [0.2, 10] h, a rejected one ``h max(0.2, 0.9 err^-0.2)`` (at most h); a step cut to
  the hold point keeps the uncut size for the next interval; h0 = dt / 16;
* an interval stops after ``max_substeps`` attempts or when h < 1e-12 dt (counted capped);
* metrics as integrals over the accepted substeps (docs/MODEL.md §10): int tau^2 dt and
  int P dt by the pair's quadrature of the stage values, times inside / on the boundary
  / after the first entry by substep lengths, max |tau| and total variation at the
  substep starts;
* after each interval the wave filters advance and a non-finite state or |nu_i| above the
  divergence bound freezes the trajectory (diverged), as in the rollout.

Noise: the JAX rollout's own normals (:mod:`jaxusv.model.rng`: Threefry-2x32-20 of
(interval index, j) under the trajectory key, Box-Muller), computed in the kernel from
each trajectory's two key words, so the peer integrates the same trajectories as jaxusv
and their results agree to the tolerance, at any batch size, without a table of draws.

Not computed: the fast-mode diagnostic max |nu_re| (one reference-velocity evaluation per
interval in jaxusv, against ~300 vector-field evaluations per interval in the fast mode).
"""
from __future__ import annotations

import math
import time

import numpy as np

from . import numba_peer as _nb
from . import numpy_peer as _base

_numba = _nb._numba
available = _nb.available

#: Dormand-Prince 5(4) (Hairer, Norsett & Wanner, Table II.5.2), the pair jaxusv uses.
DP_C = np.array([0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0])
DP_A = np.zeros((7, 7))
for _i, _row in enumerate(((1 / 5,), (3 / 40, 9 / 40), (44 / 45, -56 / 15, 32 / 9),
                           (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
                           (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
                           (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)), start=1):
    DP_A[_i, :len(_row)] = _row
DP_B = np.array([35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0.0])
DP_E = np.array([71 / 57600, 0.0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40])

#: Per-trajectory outputs (see :func:`_unpack`).
N_OUT = 37

if _numba is not None:
    from numba import njit, prange

    rhs, centre, wrap = _nb.rhs, _nb.centre, _nb.wrap
    O = _base.OFF
    opts = dict(fastmath=_nb.FASTMATH, cache=True, error_model="numpy")
    eta0_, nu0_, th0_, div_ = O["eta0"], O["nu0"], O["th0"], O["div"]
    Ad, chol, Kw, L = O["Ad"], O["chol"], O["Kw"], O["L"]
    Rp2, Ry2, Ry, bp_lo, bp_hi, by_lo = O["Rp2"], O["Ry2"], O["Ry"], O["bp_lo"], O["bp_hi"], O["by_lo"]
    hk12, hk3 = O["half_k12"], O["half_k3"]
    M32 = np.uint64(0xFFFFFFFF)
    PARITY = np.uint64(0x1BD11BDA)
    ROT = np.array([[13, 15, 26, 6], [17, 29, 16, 24]], np.uint64)

    @njit(inline="always", **opts)
    def rotl(x, r):
        return ((x << r) | (x >> (np.uint64(32) - r))) & M32

    @njit(**opts)
    def threefry(k0, k1, x0, x1):
        """Threefry-2x32-20 (jaxusv.model.rng.threefry2x32), uint32 values held in uint64."""
        k2 = k0 ^ k1 ^ PARITY
        x0 = (x0 + k0) & M32
        x1 = (x1 + k1) & M32
        for i in range(5):
            for j in range(4):
                x0 = (x0 + x1) & M32
                x1 = rotl(x1, ROT[i % 2, j]) ^ x0
            a = (i + 1) % 3
            c = (i + 2) % 3
            x0 = (x0 + (k0 if a == 0 else (k1 if a == 1 else k2))) & M32
            x1 = (x1 + (k0 if c == 0 else (k1 if c == 1 else k2)) + np.uint64(i + 1)) & M32
        return x0, x1

    @njit(inline="always", **opts)
    def uniform53(a, b):
        return ((a >> np.uint64(5)) * 67108864.0 + (b >> np.uint64(6))) * (1.0 / 9007199254740992.0)

    @njit(**opts)
    def normal_pair(k0, k1, index, j):
        """Normals 2j, 2j + 1 of counter ``index`` (jaxusv.model.rng.normals, float64)."""
        a, b = threefry(k0, k1, np.uint64(index) & M32, np.uint64(2 * j))
        c, d = threefry(k0, k1, np.uint64(index) & M32, np.uint64(2 * j + 1))
        u1 = 1.0 - uniform53(a, b)
        u2 = uniform53(c, d)
        rad = math.sqrt(-2.0 * math.log(u1))
        ang = (2.0 * math.pi) * u2
        return rad * math.cos(ang), rad * math.sin(ang)

    @njit(inline="always", **opts)
    def stage(P, nttc, paper, printed, t, XS, tw0, tw1, tw2, K, TAU, D, POT, i):
        """Evaluate the vector field at (t, XS) into stage row i."""
        o = rhs(P, nttc, paper, printed, t, XS[0], XS[1], XS[2], XS[3], XS[4], XS[5],
                XS[6], XS[7], XS[8], XS[9], XS[10], XS[11], XS[12], XS[13], tw0, tw1, tw2)
        for q in range(14):
            K[i, q] = o[q]
        TAU[i, 0], TAU[i, 1], TAU[i, 2] = o[14], o[15], o[16]
        D[i, 0], D[i, 1], D[i, 2] = o[17], o[18], o[19]
        l0, l1, l2 = P[L] * o[17], P[L + 1] * o[18], P[L + 2] * o[19]
        f1 = l0 * l0 + l1 * l1 - P[Rp2]
        f3 = l2 * l2 - P[Ry2]
        POT[i] = P[hk12] * max(f1, 0.0) ** 2 + P[hk3] * max(f3, 0.0) ** 2

    @njit(**opts)
    def trajectory(P, nttc, paper, printed, waves, n_steps, dt, rtol, atol, max_sub, k0, k1, o):
        """One trajectory; writes its accumulators and step counts into ``o`` (see _unpack)."""
        X = np.empty(14)
        XS = np.empty(14)
        XN = np.empty(14)
        K = np.zeros((7, 14))
        TAU = np.zeros((7, 3))
        D = np.zeros((7, 3))
        POT = np.zeros(7)
        for q in range(3):
            X[q] = P[eta0_ + q]
            X[3 + q] = P[nu0_ + q]
        for q in range(8):
            X[6 + q] = P[th0_ + q]
        for q in range(14):
            XN[q] = X[q]
        a00, a01, a10, a11 = P[Ad], P[Ad + 1], P[Ad + 2], P[Ad + 3]
        c00, c10, c11, kw = P[chol], P[chol + 1], P[chol + 2], P[Kw]
        rp2, ry2, ry, blo, bhi, bylo = P[Rp2], P[Ry2], P[Ry], P[bp_lo], P[bp_hi], P[by_lo]
        Lx, Ly, Lp, divb = P[L], P[L + 1], P[L + 2], P[div_]
        wu1 = wu2 = wv1 = wv2 = wr1 = wr2 = 0.0
        s0 = s1 = s2 = m0 = m1 = m2 = v0 = v1 = v2 = pr0 = pr1 = pr2 = spot = 0.0
        n_in = n_bd = n_af = n_ia = 0.0
        first = np.inf
        started = False
        dvg = False
        h = dt / 16.0
        err_prev = 1.0
        accepted = rejected = capped = 0
        h_min = 1e-12 * dt
        for k in range(n_steps):
            t0 = k * dt
            tw0, tw1, tw2 = kw * wu2, kw * wv2, kw * wr2
            if not dvg:
                for q in range(14):
                    XS[q] = X[q]
                stage(P, nttc, paper, printed, t0, XS, tw0, tw1, tw2, K, TAU, D, POT, 0)
                elapsed = 0.0
                done = False
                tries = 0
                while not done and h >= h_min and tries < max_sub:
                    remaining = dt - elapsed
                    clip = h >= remaining
                    hs = remaining if clip else h
                    t = t0 + elapsed
                    for i in range(1, 7):
                        for q in range(14):
                            acc = 0.0
                            for j in range(i):
                                acc += DP_A[i, j] * K[j, q]
                            XS[q] = X[q] + hs * acc
                        stage(P, nttc, paper, printed, t + DP_C[i] * hs, XS, tw0, tw1, tw2, K, TAU, D, POT, i)
                    # XS holds the last stage's state: x + h sum b_j k_j, the new solution (FSAL)
                    en = 0.0
                    for q in range(14):
                        e = 0.0
                        for j in range(7):
                            e += DP_E[j] * K[j, q]
                        e = hs * e / (atol + rtol * max(abs(X[q]), abs(XS[q])))
                        en += e * e
                    en = math.sqrt(en / 14.0)
                    ok = en <= 1.0
                    es = en if math.isfinite(en) else 1e10
                    es = max(es, 1e-10)
                    if ok:
                        fac = min(max(0.9 * es ** -0.14 * err_prev ** 0.08, 0.2), 10.0)
                    else:
                        fac = min(max(0.2, 0.9 * es ** -0.2), 1.0)
                    h_next = hs * fac
                    if ok and clip:
                        h_next = max(h_next, h)
                    tries += 1
                    if ok:
                        # the substep [t, t + hs]: tau, delta_eta at its start (stage 0)
                        ta, tb, tc = TAU[0, 0], TAU[0, 1], TAU[0, 2]
                        q0 = q1 = q2 = qp = 0.0
                        for j in range(7):
                            q0 += DP_B[j] * TAU[j, 0] * TAU[j, 0]
                            q1 += DP_B[j] * TAU[j, 1] * TAU[j, 1]
                            q2 += DP_B[j] * TAU[j, 2] * TAU[j, 2]
                            qp += DP_B[j] * POT[j]
                        s0 += hs * q0
                        s1 += hs * q1
                        s2 += hs * q2
                        spot += hs * qp
                        m0 = max(m0, abs(ta))
                        m1 = max(m1, abs(tb))
                        m2 = max(m2, abs(tc))
                        if started:
                            v0 += abs(ta - pr0)
                            v1 += abs(tb - pr1)
                            v2 += abs(tc - pr2)
                        pr0, pr1, pr2 = ta, tb, tc
                        started = True
                        l0, l1, l2 = Lx * D[0, 0], Ly * D[0, 1], Lp * D[0, 2]
                        dp2 = l0 * l0 + l1 * l1
                        inside = dp2 - rp2 <= 0.0 and l2 * l2 - ry2 <= 0.0
                        if inside:
                            n_in += hs
                            apsi = abs(l2)
                            if (dp2 >= blo and dp2 <= bhi) or (apsi >= bylo and apsi <= ry):
                                n_bd += hs
                            if t < first:
                                first = t
                        if first < np.inf:
                            n_af += hs
                            if inside:
                                n_ia += hs
                        for q in range(14):
                            X[q] = XS[q]
                            K[0, q] = K[6, q]
                        for q in range(3):
                            TAU[0, q] = TAU[6, q]
                            D[0, q] = D[6, q]
                        POT[0] = POT[6]
                        err_prev = es
                        accepted += 1
                        if clip:
                            done = True
                        else:
                            elapsed += hs
                    else:
                        rejected += 1
                    h = h_next
                if not done:
                    capped += 1
            if waves:
                z0, z1 = normal_pair(k0, k1, k + 1, 0)
                z2, z3 = normal_pair(k0, k1, k + 1, 1)
                z4, z5 = normal_pair(k0, k1, k + 1, 2)
                wu1, wu2 = a00 * wu1 + a01 * wu2 + c00 * z0, a10 * wu1 + a11 * wu2 + c10 * z0 + c11 * z1
                wv1, wv2 = a00 * wv1 + a01 * wv2 + c00 * z2, a10 * wv1 + a11 * wv2 + c10 * z2 + c11 * z3
                wr1, wr2 = a00 * wr1 + a01 * wr2 + c00 * z4, a10 * wr1 + a11 * wr2 + c10 * z4 + c11 * z5
            if not dvg:
                fin = True
                for q in range(14):
                    if not math.isfinite(X[q]):
                        fin = False
                if not fin or abs(X[3]) > divb or abs(X[4]) > divb or abs(X[5]) > divb:
                    dvg = True
                    # frozen at the last good state: the interval start
                    for q in range(14):
                        X[q] = XN[q]
                else:
                    for q in range(14):
                        XN[q] = X[q]
        tN = n_steps * dt
        x, y, psi, u, v, r = X[0], X[1], X[2], X[3], X[4], X[5]
        c, s = math.cos(psi), math.sin(psi)
        x0, y0, psi0 = centre(P, paper, printed, tN, x, y, c, s, u, v, r)[:3]
        o[0], o[1], o[2] = s0, s1, s2
        o[3], o[4], o[5] = m0, m1, m2
        o[6], o[7], o[8] = v0, v1, v2
        o[9] = spot
        o[10], o[11], o[12], o[13], o[14] = n_in, n_bd, first, n_af, n_ia
        o[15] = 1.0 if dvg else 0.0
        for q in range(14):
            o[16 + q] = X[q]
        o[30], o[31], o[32] = x - x0, y - y0, wrap(psi - psi0)
        o[33], o[34], o[35] = accepted, rejected, capped
        o[36] = 0.0

    @njit(parallel=True, **opts)
    def batch(P, nttc, paper, printed, waves, n_steps, dt, rtol, atol, max_sub, keys, out):
        for b in prange(out.shape[0]):
            trajectory(P, nttc, paper, printed, waves, n_steps, dt, rtol, atol, max_sub,
                       np.uint64(keys[b, 0]), np.uint64(keys[b, 1]), out[b])

    @njit(**opts)
    def serial(P, nttc, paper, printed, waves, n_steps, dt, rtol, atol, max_sub, keys, out):
        for b in range(out.shape[0]):
            trajectory(P, nttc, paper, printed, waves, n_steps, dt, rtol, atol, max_sub,
                       np.uint64(keys[b, 0]), np.uint64(keys[b, 1]), out[b])


def _unpack(out: np.ndarray) -> dict:
    return dict(sum_tau2=out[:, 0:3], max_abs_tau=out[:, 3:6], tv=out[:, 6:9], sum_potential=out[:, 9],
                n_inside=out[:, 10], n_boundary=out[:, 11], first_entry=out[:, 12], n_after=out[:, 13],
                n_inside_after=out[:, 14], diverged=out[:, 15], eta=out[:, 16:19], nu=out[:, 19:22],
                theta_hat=out[:, 22:30], final_delta_eta=out[:, 30:33])


def key_words(seed: int, n: int) -> np.ndarray:
    """(n, 2) uint32: the two words of jaxusv's key of trajectory i = 0..n-1 of a run seeded ``seed``."""
    import jax

    from jaxusv.sim.batch import keys_for

    return np.asarray(jax.random.key_data(keys_for(seed, np.arange(n))), np.uint32).reshape(n, 2)


def run(cfg, n_trajectories: int, seed: int = 0, threads: int | None = None, parallel: bool = True,
        keys: np.ndarray | None = None) -> dict:
    """``n_trajectories`` of ``cfg`` (a jaxusv Config; rtol, atol, max_substeps from its
    [simulation]), trajectory i with jaxusv's key i of ``seed``.  ``parallel=False``: one
    thread, the trajectories in turn.  Compile excluded after :func:`compile_kernel`."""
    _nb._need()
    prob = _base.problem(cfg)
    sim = cfg.simulation
    keys = key_words(seed, n_trajectories) if keys is None else np.asarray(keys, np.uint32)
    if threads is not None:
        _numba.set_num_threads(threads)
    out = np.zeros((n_trajectories, N_OUT))
    fn = batch if parallel else serial
    c0 = time.process_time()
    start = time.perf_counter()
    fn(prob.P, prob.law == "nttc", prob.kind == "paper", prob.curve_yaw == "printed", prob.waves, prob.n_steps,
       prob.dt, float(sim.rtol), float(sim.atol), int(sim.max_substeps), keys.astype(np.int64), out)
    wall = time.perf_counter() - start
    cpu = time.process_time() - c0
    acc = _unpack(out)
    # the sums are integrals over time: finalise divides by n_steps, so give it t_final
    metrics = _base.finalise(acc, prob._replace(n_steps=prob.t_final))
    metrics.update(steps_accepted=out[:, 33], steps_rejected=out[:, 34], intervals_capped=out[:, 35])
    return {"metrics": metrics, "wall_s": wall, "cpu_s": cpu, "n_steps": prob.n_steps,
            "n_trajectories": n_trajectories, "threads": _numba.get_num_threads() if parallel else 1}


def compile_kernel() -> float:
    """Compile (or load from the on-disk cache) both kernels; seconds it took."""
    _nb._need()
    start = time.perf_counter()
    prob = _base.Problem("nttc", "line", "tangent", True, 0.005, 1, 0.005, np.zeros(_base.P_SIZE))
    keys = np.zeros((1, 2), np.int64)
    for fn in (batch, serial):
        fn(prob.P, True, False, False, True, 1, 0.005, 1e-10, 1e-10, 10, keys, np.zeros((1, N_OUT)))
    return time.perf_counter() - start
