"""A user control law (``law_fn``) through the rollout, the batch and the Monte Carlo engine.

The user law here is RC written afresh from docs/MODEL.md §4-§5 with ``jnp`` matrices --
nothing from ``jaxusv.model.control`` or ``jaxusv.model.vessel``; only the region centre
``ctx.eta0`` comes from the library -- so reproducing ``controller.law = "rc"`` checks the
plumbing (modes, lag, adaptation, batching, gradients), not a law against itself.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxusv
from jaxusv import montecarlo
from jaxusv.config import load_config
from jaxusv.model.control import LawContext
from jaxusv.sim import convergence
from jaxusv.sim.batch import batch_axes, keys_for, run_batch
from jaxusv.sim.scenario import build

#: Start outside the region with gains that keep the law mostly off its saturation: a law
#: chattering between its bounds (the paper's gains from the paper's start) amplifies
#: rounding differences, so two implementations of RC part after a second.
BASE = {"simulation.t_final": 3.0, "simulation.record_every": 20, "simulation.integrator": "rk4",
        "controller.law": "rc", "initial.eta": [-2.3, -1.0, 0.1], "controller.kp": [0.05, 0.05, 10.0],
        "controller.eps": 1.0}
#: Distinct compiled modes: continuous RK4 with waves; adaptive; sampled with an actuator lag.
MODES = {
    "continuous": {"waves.enabled": True},
    "adaptive": {"simulation.integrator": "adaptive", "simulation.rtol": 1e-8, "simulation.atol": 1e-8},
    "sampled+lag": {"controller.sampling": "sampled", "controller.period": 0.005,
                    "actuator.time_constant": [0.1, 0.1, 0.05]},
}
RTOL, ATOL = 1e-9, 1e-11
#: The adaptive error controller picks its steps from rounding-level differences: agreement within its tolerance.
TOLERANCES = {"continuous": (RTOL, ATOL), "adaptive": (1e-6, 1e-8), "sampled+lag": (RTOL, ATOL)}


# --------------------------------------------------------------------------- RC from docs/MODEL.md

def _J(psi):
    c, s = jnp.cos(psi), jnp.sin(psi)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap(a):
    return jnp.pi - jnp.mod(jnp.pi - a, 2.0 * jnp.pi)


def _matrices(v, nu):
    """M, C(nu), D_known(nu) (docs/MODEL.md §1, §5)."""
    u, vv, r = nu
    M = jnp.array([[v.m - v.Xudot, 0.0, 0.0],
                   [0.0, v.m - v.Yvdot, v.m * v.xg - v.Yrdot],
                   [0.0, v.m * v.xg - v.Nvdot, v.Iz - v.Nrdot]])
    c13 = -(v.m - v.Yvdot) * vv - (v.m * v.xg - v.Yrdot) * r
    c23 = (v.m - v.Xudot) * u
    C = jnp.array([[0.0, 0.0, c13], [0.0, 0.0, c23], [-c13, -c23, 0.0]])
    D = jnp.array([[-v.Xu - v.Xuu * jnp.abs(u) - v.Xuuu * u * u, 0.0, 0.0],
                   [0.0, -v.Yv - v.Yvv * jnp.abs(vv), 0.0],
                   [0.0, -v.Nv - v.Nvv * jnp.abs(vv), 0.0]])
    return M, C, D


def _region_error(ctx: LawContext, t, eta):
    """(delta_eta, Xi_e) (docs/MODEL.md §2)."""
    R, kp, L = ctx.region, ctx.gains.kp, ctx.region.scaling
    d = eta - ctx.eta0(t, eta)
    d = d.at[2].set(_wrap(d[2]))
    dL = L * d
    f1 = dL[0] ** 2 + dL[1] ** 2 - R.radius ** 2
    f3 = dL[2] ** 2 - R.yaw_bound ** 2
    a, b = 2.0 * (kp[0] + kp[1]) * jnp.maximum(f1, 0.0), 2.0 * kp[2] * jnp.maximum(f3, 0.0)
    return d, jnp.array([a * dL[0], a * dL[1], b * dL[2]])


def _nu_re(ctx, t, eta, nu):
    """Eq. 12 with constant L; eta0_dot along (1, J nu)."""
    _, eta0_dot = jax.jvp(ctx.eta0, (t, eta), (jnp.ones_like(t), _J(eta[2]) @ nu))
    _, xi = _region_error(ctx, t, eta)
    return _J(eta[2]).T @ (eta0_dot - ctx.gains.eps * xi / ctx.region.scaling)


def rc_law(ctx: LawContext, t, eta, nu, theta_hat):
    """tau_RC = -J^T L Xi_e - beta r_e + Phi theta_hat + g, saturated (R6, R10); -Gamma Phi^T r_e."""
    g_ = ctx.gains
    nu_re, nu_re_dot = jax.jvp(lambda t_, e_: _nu_re(ctx, t_, e_, nu), (t, eta),
                               (jnp.ones_like(t), _J(eta[2]) @ nu))  # R5
    _, xi = _region_error(ctx, t, eta)
    r_e = nu - nu_re
    row = jnp.array([-jnp.abs(nu[2]) * nu_re[1], -nu_re[2], -jnp.abs(nu[1]) * nu_re[2], -jnp.abs(nu[2]) * nu_re[2]])
    Phi = jnp.zeros((3, 8)).at[1, :4].set(row).at[2, 4:].set(row)
    M, C, D = _matrices(ctx.vessel, nu)
    g = M @ nu_re_dot + C @ nu_re + D @ nu_re
    tau = -_J(eta[2]).T @ (ctx.region.scaling * xi) - g_.beta * r_e + Phi @ theta_hat + g
    return jnp.clip(tau, -g_.tau_max, g_.tau_max), -g_.gamma * (Phi.T @ r_e)


# --------------------------------------------------------------------------- simulate

def _close(a, b, rtol=RTOL, atol=ATOL):
    np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=rtol, atol=atol)


def _same_metrics(a: dict, b: dict, rtol=RTOL, atol=ATOL):
    assert a.keys() == b.keys()
    for k in a:
        _close(a[k], b[k], rtol, atol)


@pytest.fixture(scope="module", params=list(MODES))
def pair(request):
    changes = {**BASE, **MODES[request.param]}
    return request.param, jaxusv.simulate(None, changes=changes), jaxusv.simulate(None, changes=changes, law_fn=rc_law)


def test_user_rc_reproduces_rc_through_simulate(pair):
    mode, rc, user = pair
    rtol, atol = TOLERANCES[mode]
    assert (rc.law, user.law) == ("rc", "user")
    _same_metrics(rc.metrics, user.metrics, rtol, atol)
    for k in rc.record:
        _close(rc.record[k], user.record[k], rtol, atol * 100)
    assert np.ptp(rc.record["theta_hat"][0], axis=0).max() > 0  # the adaptation ran
    if mode == "adaptive":
        assert user.metrics["steps_accepted"][0] > 0


def test_user_law_runs_differ_when_the_law_differs():
    """The same run with a detuned user law gives other numbers (the law is really used)."""
    detuned = lambda ctx, t, eta, nu, th: rc_law(ctx._replace(gains=ctx.gains._replace(beta=2 * ctx.gains.beta)),
                                                 t, eta, nu, th)
    changes = {**BASE, **MODES["continuous"]}  # the rc run compiled for test_user_rc_reproduces_rc_through_simulate
    a = jaxusv.simulate(None, changes=changes)
    b = jaxusv.simulate(None, changes=changes, law_fn=detuned)
    assert np.abs(a.metrics["rms_tau"] - b.metrics["rms_tau"]).max() > 1e-3


# --------------------------------------------------------------------------- batch and gradients

def _batch(cfg, law_fn=None):
    s, p = build(cfg, record=False, law_fn=law_fn)
    betas = np.stack([p.gains.beta, p.gains.beta * np.array([0.5, 2.0, 1.0])])
    pb = p._replace(gains=p.gains._replace(beta=betas))
    axes = batch_axes(pb, ("gains.beta",))
    return run_batch(s, axes, pb, keys_for(0, np.arange(2))).metrics


def test_user_rc_reproduces_rc_through_the_batch():
    cfg = load_config(None, {**BASE, **MODES["continuous"]})
    rc, user = _batch(cfg), _batch(cfg, rc_law)
    _same_metrics(rc._asdict(), user._asdict())
    assert not np.allclose(rc.rms_tau[0], rc.rms_tau[1])  # two different gain sets


def _cost(cfg, law_fn=None):
    s, p = build(cfg, record=False, law_fn=law_fn)

    def cost(beta):
        m = jaxusv.sim.rollout.rollout(s, p._replace(gains=p.gains._replace(beta=beta)), jax.random.key(0)).metrics
        return jnp.sum(m.rms_tau ** 2)
    return cost, jnp.asarray(p.gains.beta)


def test_gradient_through_a_user_law():
    """Reverse mode through the user law equals forward mode through the built-in RC
    (one compilation each: a reverse pass compiles in ~80 s here)."""
    cfg = load_config(None, {**BASE, "simulation.t_final": 0.5})
    cost_user, beta = _cost(cfg, rc_law)
    cost_rc, _ = _cost(cfg)
    value, grad = jax.jit(jax.value_and_grad(cost_user))(beta)
    direction = jnp.array([1.0, -2.0, 3.0])
    value_rc, slope_rc = jax.jit(lambda b: jax.jvp(cost_rc, (b,), (direction,)))(beta)
    assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0
    _close(value, value_rc)
    _close(grad @ direction, slope_rc, rtol=1e-7, atol=1e-12)


# --------------------------------------------------------------------------- Monte Carlo

MC = {**BASE, "simulation.t_final": 2.0, "montecarlo.seeds": 2, "montecarlo.perturbations": 2,
      "montecarlo.spread": 0.1, "montecarlo.lane": 2, "montecarlo.chunk_size": 4}


def test_user_rc_reproduces_rc_through_montecarlo(tmp_path, capsys):
    cfg = load_config(None, MC)
    rc = montecarlo.run(cfg, tmp_path / "rc")
    user = montecarlo.run(cfg, tmp_path / "user", law_fn=rc_law, quiet=False)
    assert list(user.metrics) == ["user"] and user.summary["mode"]["laws"] == ["user"]
    _same_metrics(rc.metrics["rc"], user.metrics["user"])
    # both record the convergence of their input metrics, and the user run printed it
    assert user.summary["convergence"]["user"]["status"] == rc.summary["convergence"]["rc"]["status"]
    assert convergence.format_status(user.summary["convergence"]["user"]) in capsys.readouterr().out
    # a user law is not in the config: resuming without it (or with another) is refused, with it the run merges
    with pytest.raises(jaxusv.io.OutputError, match="fingerprint"):
        montecarlo.run(None, tmp_path / "user", resume=True)
    with pytest.raises(jaxusv.io.OutputError, match="fingerprint"):
        montecarlo.run(None, tmp_path / "user", resume=True, law_fn=lambda *a: rc_law(*a))
    again = montecarlo.run(None, tmp_path / "user", resume=True, law_fn=rc_law)
    _same_metrics(again.metrics["user"], user.metrics["user"], rtol=0, atol=0)


def test_montecarlo_user_law_refuses_laws_it_cannot_run(tmp_path):
    cfg = load_config(None, {**MC, "montecarlo.laws": ["rc", "nttc"]})
    with pytest.raises(jaxusv.config.ConfigError, match=r"^montecarlo.laws: .*law_fn"):
        montecarlo.make_plan(cfg, law_fn=rc_law)


@pytest.mark.parametrize("changes, status", [
    ({}, convergence.NOT_CONVERGED),  # fixed-step RK4 in continuous mode, no lag: R15's fast mode
    ({"simulation.integrator": "adaptive", "simulation.rtol": 1e-6, "simulation.atol": 1e-6}, convergence.CONVERGED),
    ({"controller.sampling": "sampled", "controller.period": 0.005}, convergence.NOT_CHECKED),
])
def test_montecarlo_summary_carries_the_convergence_status(tmp_path, changes, status):
    plain = {k: v for k, v in MC.items() if k.startswith(("simulation.", "montecarlo.", "controller.law"))}
    cfg = load_config(None, {**plain, "simulation.t_final": 1.0, "montecarlo.seeds": 1, **changes})  # paper's gains
    res = montecarlo.run(cfg, tmp_path)
    import json
    conv = json.loads((tmp_path / "summary.json").read_text())["convergence"]["rc"]
    assert conv["status"] == status, conv
    assert res.summary["convergence"]["rc"] == conv


# --------------------------------------------------------------------------- refusals

BAD_LAWS = {
    "tau of 2": (lambda c, t, e, n, th: (jnp.zeros(2), jnp.zeros(8)), r"^law_fn: tau must be a \(3,\) array, got \(2,\)"),
    "theta_hat_dot of 3": (lambda c, t, e, n, th: (jnp.zeros(3), jnp.zeros(3)),
                           r"^law_fn: theta_hat_dot must be a \(8,\) array, got \(3,\)"),
    "tau only": (lambda c, t, e, n, th: jnp.zeros(3), r"^law_fn: must return a pair \(tau \(3,\), theta_hat_dot \(8,\)\), got \(3,\)"),
    "integers": (lambda c, t, e, n, th: (jnp.zeros(3, int), jnp.zeros(8)), r"^law_fn: tau must be floating-point, got int"),
    "fails": (lambda c, t, e, n, th: (c.gains.no_such_gain, jnp.zeros(8)),
              r"^law_fn: calling it as law_fn\(LawContext, t: \(\) float64, .* failed: AttributeError"),
}


@pytest.mark.parametrize("name", list(BAD_LAWS))
def test_a_bad_user_law_is_refused_before_anything_compiles(name):
    fn, message = BAD_LAWS[name]
    with pytest.raises(TypeError, match=message):
        jaxusv.simulate(None, changes=BASE, law_fn=fn)


def test_settings_law_name_goes_with_law_fn():
    s, _ = build(load_config(None, BASE), law_fn=rc_law)
    assert s.law == "user" and s.law_fn is rc_law
    with pytest.raises(ValueError, match="law_fn"):
        dataclasses.replace(s, law="rc")
