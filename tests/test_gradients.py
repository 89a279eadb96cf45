"""Gradient correctness of the tuning cost (docs/usage/tuning.md).

Set-up: the Table 2 scenario (waves on, perturbed vessels) sampled at 200 Hz, 2 s,
two trajectories, the ship starting inside the region so that the sampled loop is
locally stable along the path (from [-10, -10, 0] it is not: see
``test_pathwise_gradient_explodes_outside_region``).

Reverse (checkpointed) and forward mode are two evaluation orders of the same
derivative of the same discrete map: they must agree to float64 round-off.

Central finite differences, step h in the log-gain coordinates z: the truncation
error is O(h^2 J''') and the round-off O(eps_mach J / h); h = 1e-4 gives both
below 1e-6 relative.  The cost is only piecewise smooth: jnp.sign(delta_eta) jumps
(AD sees derivative 0), jnp.clip and max(0, f) have kinks, the yaw wrap is a mod.
A difference quotient is only a derivative if no sample instant crosses one of
these within +-h; we check that by requiring the quotients at h and h/4 to agree
before comparing with AD (a straddled jump would make them differ by ~jump/h).
Tolerance: |FD - AD| <= 1e-4 |AD| + 1e-6 max|AD| (measured: <= 1e-6 relative).
"""
import dataclasses
import os

import numpy as np
import pytest

from jaxusv import tuning as tu
from jaxusv.config import load_config

from conftest import SWEEPS

H = 1e-4


def _problem(law, eta=(-1.0, 0.5, 0.0), t_final=2.0, **extra):
    ch = {"controller.sampling": "sampled", "controller.period": 0.005, "simulation.t_final": t_final,
          "initial.eta": list(eta), "controller.law": law, "tuning.seeds_per_iteration": 2,
          "tuning.barrier": False}  # the paper's eps (the barrier has its own tests below)
    if law == "nttc":
        ch["tuning.ks"] = [0.3, 0.3, 6.0]  # above the bound: central differences in every direction
    else:
        ch["tuning.free"] = ["beta", "eps"]
    ch.update(extra)
    cfg = load_config(os.path.join(SWEEPS, "paper_waves.toml"), ch)
    return tu.problem(cfg)


def _grad(pb, z, smp, mode):
    """evaluate_gradient with the gradient as one flat vector (Space.labels order)."""
    out = tu.evaluate_gradient(pb, z, smp, mode)
    return {**out, "grad": tu.flat(out["grad"])}


def _fd(pb, z, smp, h):
    return _grad(dataclasses.replace(pb, tc=dataclasses.replace(pb.tc, fd_step=h)), z, smp, "fd")


@pytest.fixture(scope="module", params=["nttc", "rc"])
def grads(request):
    pb = _problem(request.param)
    smp = tu.training_samples(pb, 0)
    z = pb.space.z0
    return {"pb": pb, "smp": smp, "reverse": _grad(pb, z, smp, "reverse"),
            "forward": _grad(pb, z, smp, "forward"),
            "fd": _fd(pb, z, smp, H), "fd4": _fd(pb, z, smp, H / 4)}


def test_reverse_equals_forward(grads):
    r, f = grads["reverse"], grads["forward"]
    assert r["cost"] == pytest.approx(f["cost"], rel=1e-13)
    assert np.all(np.abs(r["grad"]) > 0), r["grad"]  # every free gain acts on the cost
    np.testing.assert_allclose(r["grad"], f["grad"], rtol=1e-10, atol=1e-13 * np.abs(r["grad"]).max())


def test_finite_differences(grads):
    ad, fd, fd4 = grads["reverse"]["grad"], grads["fd"]["grad"], grads["fd4"]["grad"]
    scale = np.abs(ad).max()
    # no kink or jump straddled: the difference quotients at h and h/4 agree
    np.testing.assert_allclose(fd, fd4, rtol=1e-4, atol=1e-6 * scale)
    for name in ("reverse", "forward"):
        np.testing.assert_allclose(fd, grads[name]["grad"], rtol=1e-4, atol=1e-6 * scale, err_msg=name)
    assert grads["fd"]["cost"] == pytest.approx(grads["reverse"]["cost"], rel=1e-12)


def test_gradient_finite_at_los_singularity(grads):
    """Ship exactly on the region centre at t = 0: atan2(0, 0) and its guarded derivative (R4)."""
    pb = grads["pb"]
    base = pb.base._replace(initial=pb.base.initial._replace(eta=np.zeros(3)))
    pb0 = dataclasses.replace(pb, base=base)
    out = _grad(pb0, pb.space.z0, grads["smp"], "reverse")
    assert np.isfinite(out["cost"]) and np.all(np.isfinite(out["grad"])), out


def test_pathwise_gradient_explodes_outside_region():
    """Why mode "auto" tests every pathwise gradient for explosion and can fall back to
    differences: without the reference-speed barrier, just outside the region the sampled
    loop with the paper gains is locally unstable (only saturation bounds it), and the
    derivative of one trajectory is astronomically large after 2 s, while the smoothed
    (CRN, h = 0.05) difference quotient of the same batch stays O(1)."""
    pb = _problem("nttc", eta=(-2.3, 0.8, 0.1))
    smp = tu.training_samples(pb, 0)
    r = _grad(pb, pb.space.z0, smp, "forward")
    s = _fd(pb, pb.space.z0, smp, 0.05)
    assert np.abs(r["grad"]).max() > 1e8
    assert np.abs(s["grad"]).max() < 1e2


def test_checkpoint_modes_give_the_same_gradient():
    """No rematerialisation, "blocks" and "steps" (jaxusv.sim.rollout.rollout) are three
    schedules of the same reverse pass: same value and gradient to round-off."""
    import jax
    import jax.numpy as jnp

    from jaxusv.sim.batch import batch_axes, batched_rollout

    pb = _problem("nttc", t_final=0.5)
    smp = tu.training_samples(pb, 0)
    s = dataclasses.replace(pb.settings, record_every=10)

    def J(theta, ckpt):  # theta = beta (3), eps, ks (3)
        g = pb.base.gains._replace(beta=theta[:3], eps=theta[3], ks=theta[4:])
        p = pb.base._replace(vessel=smp.vessels, gains=g)
        m = batched_rollout(s, batch_axes(p, ["vessel"]), checkpoint=ckpt)(p, smp.keys).metrics
        return jnp.sum(m.rms_tau ** 2) + jnp.sum(m.mean_potential)

    gains = pb.base.gains
    theta = jnp.asarray(np.concatenate([gains.beta, [gains.eps], gains.ks]), jnp.float64)
    out = {c: jax.jit(jax.value_and_grad(J), static_argnums=1)(theta, c) for c in (False, "blocks", "steps")}
    v0, g0 = out[False]
    assert np.sum(np.abs(np.asarray(g0)) > 0) >= 5, g0
    for c in ("blocks", "steps"):
        assert float(out[c][0]) == pytest.approx(float(v0), rel=1e-13), c
        np.testing.assert_allclose(out[c][1], g0, rtol=1e-11, err_msg=str(c))


def test_checkpoint_choice_and_bad_mode():
    from jaxusv.sim import rollout as ro

    pb = _problem("nttc")
    s = pb.settings
    per = ro.carry_bytes(s)
    assert 100 < per < 1000  # a few dozen float64 states and accumulators
    assert ro.checkpoint_for(s, 8) == "steps"
    assert ro.checkpoint_for(dataclasses.replace(s, n_steps=10**7), 8) == "blocks"
    assert ro.checkpoint_for(s, 8, budget=s.n_steps * 8 * per - 1) == "blocks"
    with pytest.raises(ValueError, match="checkpoint"):
        ro.rollout(s, pb.base, None, checkpoint="everything")


# ----------------------------------------------------------------------------- barrier, auto, a step

TABLE2 = {"controller.sampling": "sampled", "controller.period": 0.005, "tuning.seeds_per_iteration": 2}


def _table2(**changes):
    return tu.problem(load_config(os.path.join(SWEEPS, "tune_nttc_waves.toml"), {**TABLE2, **changes}))


def test_barrier_from_the_model():
    """eps_max = r / max(k_C, k_H), recomputed here in NumPy from docs/MODEL.md §1-§4 (docs/TUNING.md)."""
    pb = _table2(**{"simulation.t_final": 1.0, "tuning.horizon": 1.0})
    b, v = pb.barrier, pb.cfg.vessel.params()
    dx, dy = pb.cfg.initial.eta[0], pb.cfg.initial.eta[1]       # the line's centre is at the origin at t = 0
    kp, R = pb.cfg.controller.kp, pb.cfg.region.radius
    dp2 = dx * dx + dy * dy
    assert b.k_H == pytest.approx(2 * (kp[0] + kp[1]) * (3 * dp2 - R * R), rel=1e-12)
    psi0 = np.arctan2(-dy, -dx)                                  # LOS yaw towards the centre
    f1, f3 = dp2 - R * R, psi0 ** 2 - pb.cfg.region.yaw_bound ** 2
    xi = np.array([2 * (kp[0] + kp[1]) * f1 * dx, 2 * (kp[0] + kp[1]) * f1 * dy,
                   2 * kp[2] * max(f3, 0.0) * (-psi0)])          # delta_psi = psi - psi0 = -psi0
    w = xi                                                       # J^T(0) = I
    M = np.array([[v.m - v.Xudot, 0, 0], [0, v.m - v.Yvdot, v.m * v.xg - v.Yrdot],
                  [0, v.m * v.xg - v.Nvdot, v.Iz - v.Nrdot]])

    def C(nu):  # Eq. 2
        u, vv, r = nu
        c13 = -(v.m - v.Yvdot) * vv - (v.m * v.xg - v.Yrdot) * r
        c23 = (v.m - v.Xudot) * u
        return np.array([[0, 0, c13], [0, 0, c23], [-c13, -c23, 0]])

    A = np.linalg.solve(M, np.stack([C(e) @ w for e in np.eye(3)], axis=1))  # C is linear in nu
    assert b.k_C == pytest.approx(np.linalg.norm(A, 2), rel=1e-9)
    assert b.rate_bound == pytest.approx(min(2.78 / 0.005, 2 / 0.005))
    assert b.eps_max == pytest.approx(b.rate_bound / max(b.k_C, b.k_H), rel=1e-12)
    # the box caps eps at barrier_margin x eps_max, the paper's eps = 5 starts on it and says so
    assert pb.space.eps_max == pytest.approx(pb.tc.barrier_margin * b.eps_max)
    assert tu.gains_dict(pb.space, pb.base.gains, pb.space.z0)["eps"] == pytest.approx(pb.space.eps_max)
    assert len(pb.notes) == 1 and "barrier" in pb.notes[0]
    inside = _table2(**{"simulation.t_final": 1.0, "tuning.horizon": 1.0, "initial.eta": [-1.0, 0.0, 0.0]})  # LOS yaw 0
    assert inside.barrier.eps_max == np.inf and inside.space.eps_max == np.inf and inside.notes == ()


SHORT = {"simulation.t_final": 4.0, "tuning.horizon": 4.0}


def test_explosion_test_falls_back_without_the_barrier():
    """Table 2 scenario, 4 s: with the barrier off the pathwise gradient at the paper gains fails the
    explosion test and ``auto`` uses fd (recorded); with the barrier on it passes."""
    off = _table2(**SHORT, **{"tuning.barrier": False, "tuning.free": ["eps"]})
    smp = tu.training_samples(off, 0)
    est = tu.evaluate_gradient(off, off.space.z0, smp)
    assert est["estimator"] == "fd" and est["fallback_reason"], est
    assert est["explosion_ratio"] > off.tc.explosion_ratio
    assert est["rollouts"] == 2 + 3 * 2  # the pathwise pass, then 2n + 1 rollouts per sample
    on = _table2(**SHORT, **{"tuning.free": ["eps"]})
    est = tu.evaluate_gradient(on, on.space.z0, smp)
    assert est["estimator"] == "forward" and est["fallback_reason"] is None, est
    assert est["explosion_ratio"] <= on.tc.explosion_ratio


def test_reverse_mode_step_lowers_the_cost():
    """Reverse-mode tuning of all 7 gains on the problem of the fixture ``grads`` (its reverse pass is
    the same program): one projected SGD step lowers the batch-mean cost on the batch it was computed
    on (common random numbers)."""
    pb = _problem("nttc", **{"tuning.mode": "reverse", "tuning.iterations": 1, "tuning.optimizer": "sgd",
                             "tuning.learning_rate": 0.02, "tuning.schedule": "constant"})
    res = tu.optimise(pb)
    (h,) = res.history
    assert h["estimator"] == "reverse" and h["accepted"] and h["grad_norm"] > 0
    z1 = tu.project(pb.space, tu.unflat(pb.space.z0, tu.flat(pb.space.z0) - 0.02 * tu.flat(
        tu.coordinates(**{k: np.asarray(v) for k, v in h["grad"].items()})) / max(1.0, h["grad_norm"])))
    before, after = tu.estimators.check(pb, [pb.space.z0, z1], tu.training_samples(pb, 0))
    assert after["cost"] < before["cost"], (before, after)


def test_es_quotients_are_directional_derivatives(grads):
    """es: the K = n antithetic quotients along u_k ~ N(0, I) (recovered from the estimate through U)
    are the directional derivatives u_k . dJ/dz of the pathwise gradient (smooth case, h = 1e-4)."""
    pb, z = grads["pb"], grads["pb"].space.z0
    U = np.random.default_rng([pb.seed, 0xE5, 0]).standard_normal((pb.n, pb.n))
    q = {}
    for h in (H, H / 4):
        es = _grad(dataclasses.replace(pb, tc=dataclasses.replace(pb.tc, fd_step=h)), z, grads["smp"], "es")
        q[h] = pb.n * np.linalg.solve(U.T, es["grad"])      # es grad = q @ U / K
    ad = U @ grads["reverse"]["grad"]
    scale = np.abs(ad).max()
    # as in test_finite_differences: compare where no kink is straddled (quotients at h and h/4 agree)
    smooth = np.isclose(q[H], q[H / 4], rtol=1e-4, atol=1e-6 * scale)
    assert smooth.sum() >= pb.n - 1, (q[H], q[H / 4])
    np.testing.assert_allclose(q[H][smooth], ad[smooth], rtol=1e-3, atol=1e-5 * scale)
    assert es["estimator"] == "es" and es["rollouts"] == (2 * pb.n + 1) * 2


def test_auto_mode_with_actuator_lag():
    """The actuator-lag mode (continuous law, R14) tunes with the default mode: "auto" takes the
    pathwise estimate (no fallback) and it agrees with central differences at h and h/4.
    RC (beta, eps free) keeps it cheap; the sampled mode's laws are checked above."""
    pb = _problem("rc", t_final=1.0, **{"controller.sampling": "continuous",
                                        "actuator.time_constant": [0.05, 0.05, 0.05]})
    assert pb.settings.lag and not pb.settings.adaptive  # "auto" integrates the lag mode with RK4
    smp = tu.training_samples(pb, 0)
    z = pb.space.z0
    auto = _grad(pb, z, smp, "auto")
    assert auto["estimator"] in ("forward", "reverse") and auto["fallback_reason"] is None, auto
    fd, fd4 = _fd(pb, z, smp, H), _fd(pb, z, smp, H / 4)
    scale = np.abs(auto["grad"]).max()
    assert scale > 0 and np.all(np.isfinite(auto["grad"]))
    np.testing.assert_allclose(fd["grad"], fd4["grad"], rtol=1e-4, atol=1e-6 * scale)  # no kink straddled
    np.testing.assert_allclose(fd["grad"], auto["grad"], rtol=1e-4, atol=1e-6 * scale)
