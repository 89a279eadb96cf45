"""A user control law (a ``jaxusv.Law``, and the older ``law_fn``) through the rollout, the
batch and the Monte Carlo engine.

The user law here is RC written afresh from docs/MODEL.md §4-§5 with ``jnp`` matrices, its own
params and ``theta_hat`` as its state -- nothing from ``jaxusv.model.control`` or
``jaxusv.model.vessel``; only the region centre ``ctx.eta0`` and ``ctx.tau_max`` come from the
library -- so reproducing ``controller.law = "rc"`` checks the plumbing (modes, lag,
adaptation, batching, gradients), not a law against itself.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxusv
from jaxusv import montecarlo
from jaxusv.config import load_config
from jaxusv.model.law import LawContext, get_param, set_param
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


def _region_error(ctx: LawContext, g, t, eta):
    """(delta_eta, Xi_e) (docs/MODEL.md §2); ``g``: the gains by name."""
    R, kp, L = ctx.region, g["kp"], ctx.region.scaling
    d = eta - ctx.eta0(t, eta)
    d = d.at[2].set(_wrap(d[2]))
    dL = L * d
    f1 = dL[0] ** 2 + dL[1] ** 2 - R.radius ** 2
    f3 = dL[2] ** 2 - R.yaw_bound ** 2
    a, b = 2.0 * (kp[0] + kp[1]) * jnp.maximum(f1, 0.0), 2.0 * kp[2] * jnp.maximum(f3, 0.0)
    return d, jnp.array([a * dL[0], a * dL[1], b * dL[2]])


def _nu_re(ctx, g, t, eta, nu):
    """Eq. 12 with constant L; eta0_dot along (1, J nu)."""
    _, eta0_dot = jax.jvp(ctx.eta0, (t, eta), (jnp.ones_like(t), _J(eta[2]) @ nu))
    _, xi = _region_error(ctx, g, t, eta)
    return _J(eta[2]).T @ (eta0_dot - g["eps"] * xi / ctx.region.scaling)


def rc(params, ctx: LawContext, t, eta, nu, theta_hat):
    """tau_RC = -J^T L Xi_e - beta r_e + Phi theta_hat + g, saturated at ctx.tau_max (R6, R10);
    theta_hat_dot = -Gamma Phi^T r_e.  ``params``: kp, eps, beta, gamma by name."""
    nu_re, nu_re_dot = jax.jvp(lambda t_, e_: _nu_re(ctx, params, t_, e_, nu), (t, eta),
                               (jnp.ones_like(t), _J(eta[2]) @ nu))  # R5
    _, xi = _region_error(ctx, params, t, eta)
    r_e = nu - nu_re
    row = jnp.array([-jnp.abs(nu[2]) * nu_re[1], -nu_re[2], -jnp.abs(nu[1]) * nu_re[2], -jnp.abs(nu[2]) * nu_re[2]])
    Phi = jnp.zeros((3, 8)).at[1, :4].set(row).at[2, 4:].set(row)
    M, C, D = _matrices(ctx.vessel, nu)
    g = M @ nu_re_dot + C @ nu_re + D @ nu_re
    tau = -_J(eta[2]).T @ (ctx.region.scaling * xi) - params["beta"] * r_e + Phi @ theta_hat + g
    return jnp.clip(tau, -ctx.tau_max, ctx.tau_max), -params["gamma"] * (Phi.T @ r_e)


def rc_law(ctx: LawContext, t, eta, nu, theta_hat):
    """The same RC as a ``law_fn`` (the config's gains in ``ctx.gains``)."""
    return rc(ctx.gains._asdict(), ctx, t, eta, nu, theta_hat)


#: RC as a user Law: its own params (the paper's gains) and theta_hat (8,) as its state.
RC_LAW = jaxusv.Law("my_rc", rc, params={"kp": jnp.array([2.0, 2.0, 400.0]), "eps": 5.0,
                                         "beta": jnp.array([10.0, 10.0, 1000.0]),
                                         "gamma": jnp.array([7.5e-9, 2e-8, 4e-9, 1.5e-7, 1e-8, 1.5e-8, 1e-8, 1.5e-7])},
                    state=jnp.zeros(8))


def rc_for(cfg) -> jaxusv.Law:
    """RC_LAW with the config's gains and initial theta_hat, as law = "rc" runs them."""
    ctl = cfg.controller
    return RC_LAW.with_params(kp=ctl.kp, eps=ctl.eps, beta=ctl.beta, gamma=ctl.gamma).with_state(
        jaxusv.laws.config_theta_hat(cfg))


# --------------------------------------------------------------------------- simulate

def _close(a, b, rtol=RTOL, atol=ATOL):
    np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=rtol, atol=atol)


#: The adaptive integrator's step counts: which attempts the error controller accepts depends on
#: rounding-level differences between two codes of the same law (and on how XLA compiles the loop),
#: so the counts agree to a few percent while every physical metric agrees to the tolerance.
STEP_COUNTS = ("steps_accepted", "steps_rejected", "intervals_capped")


def _same_metrics(a: dict, b: dict, rtol=RTOL, atol=ATOL):
    assert a.keys() == b.keys()
    for k in a:
        if k in STEP_COUNTS:
            _close(a[k], b[k], rtol=0.05, atol=2)
        else:
            _close(a[k], b[k], rtol, atol)


@pytest.fixture(scope="module", params=list(MODES))
def pair(request):
    changes = {**BASE, **MODES[request.param]}
    cfg = load_config(None, changes)
    return request.param, jaxusv.simulate(cfg), jaxusv.simulate(cfg, law=rc_for(cfg))


def test_user_rc_reproduces_rc_through_simulate(pair):
    mode, rc_run, user = pair
    rtol, atol = TOLERANCES[mode]
    assert (rc_run.law, user.law, user.law_origin) == ("rc", "my_rc", "python")
    _same_metrics(rc_run.metrics, user.metrics, rtol, atol)
    for k in rc_run.record:
        _close(rc_run.record[k], user.record[k], rtol, atol * 100)
    assert np.ptp(rc_run.record["theta_hat"][0], axis=0).max() > 0  # the adaptation ran
    if mode == "adaptive":
        assert user.metrics["steps_accepted"][0] > 0


def test_law_fn_reproduces_rc_and_differs_when_the_law_differs():
    """The older law_fn form runs as law "user" with the config's gains in ctx.gains; a detuned
    one gives other numbers (the law is really used)."""
    detuned = lambda ctx, t, eta, nu, th: rc_law(ctx._replace(gains=ctx.gains._replace(beta=2 * ctx.gains.beta)),
                                                 t, eta, nu, th)
    changes = {**BASE, **MODES["continuous"]}  # the rc run compiled for test_user_rc_reproduces_rc_through_simulate
    a = jaxusv.simulate(None, changes=changes)
    user = jaxusv.simulate(None, changes=changes, law_fn=rc_law)
    assert (user.law, user.law_origin) == ("user", "law_fn")
    _same_metrics(a.metrics, user.metrics)
    b = jaxusv.simulate(None, changes=changes, law_fn=detuned)
    assert np.abs(a.metrics["rms_tau"] - b.metrics["rms_tau"]).max() > 1e-3


# --------------------------------------------------------------------------- batch and gradients

def _batch(cfg, law=None):
    s, p = build(cfg, record=False, law=law)
    beta = get_param(p.gains, "beta")
    pb = p._replace(gains=set_param(p.gains, "beta", np.stack([beta, beta * np.array([0.5, 2.0, 1.0])])))
    axes = batch_axes(pb, ("gains.beta",))
    return run_batch(s, axes, pb, keys_for(0, np.arange(2))).metrics


def test_user_rc_reproduces_rc_through_the_batch():
    cfg = load_config(None, {**BASE, **MODES["continuous"]})
    builtin, user = _batch(cfg), _batch(cfg, rc_for(cfg))
    _same_metrics(builtin._asdict(), user._asdict())
    assert not np.allclose(builtin.rms_tau[0], builtin.rms_tau[1])  # two different gain sets


def _cost(cfg, law=None, checkpoint=False):
    s, p = build(cfg, record=False, law=law)

    def cost(beta):
        m = jaxusv.sim.rollout.rollout(s, p._replace(gains=set_param(p.gains, "beta", beta)), jax.random.key(0),
                                       checkpoint=checkpoint).metrics
        return jnp.sum(m.rms_tau ** 2)
    return cost, jnp.asarray(get_param(p.gains, "beta"))


def test_reverse_gradient_through_a_user_law_matches_the_builtin():
    """Reverse mode through the user Law's params equals forward mode through the built-in
    RC's gains: two implementations and two evaluation orders of one derivative (forward mode
    costs a fraction of reverse mode to trace and compile; the built-in's reverse against
    forward mode is tests/test_gradients.py's).  Reverse mode rematerialises step by step, as tuning
    does (``checkpoint="steps"``): the schedules agree (test_gradients.py), and this one is the
    cheaper to compile."""
    cfg = load_config(None, {**BASE, "simulation.t_final": 0.5})
    cost_user, beta = _cost(cfg, rc_for(cfg), checkpoint="steps")
    cost_rc, _ = _cost(cfg)
    value, grad = jax.jit(jax.value_and_grad(cost_user))(beta)
    grad_rc, value_rc = jax.jit(jax.jacfwd(lambda b: (cost_rc(b),) * 2, has_aux=True))(beta)  # one forward pass
    assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0
    _close(value, value_rc)
    _close(grad, grad_rc, rtol=1e-7, atol=1e-12)


# --------------------------------------------------------------------------- Monte Carlo

MC = {**BASE, "simulation.t_final": 2.0, "montecarlo.seeds": 2, "montecarlo.perturbations": 2,
      "montecarlo.spread": 0.1, "montecarlo.lane": 2, "montecarlo.chunk_size": 4}


def test_user_rc_reproduces_rc_through_montecarlo(tmp_path, capsys):
    cfg = load_config(None, MC)
    law = rc_for(cfg)
    builtin = montecarlo.run(cfg, tmp_path / "rc")
    user = montecarlo.run(cfg, tmp_path / "user", law=law, quiet=False)
    assert list(user.metrics) == ["my_rc"] and user.summary["mode"]["laws"] == ["my_rc"]
    assert user.summary["mode"]["law_origins"] == {"my_rc": "python"}
    _same_metrics(builtin.metrics["rc"], user.metrics["my_rc"])
    # both record the convergence of their input metrics, and the user run printed it
    assert user.summary["convergence"]["my_rc"]["status"] == builtin.summary["convergence"]["rc"]["status"]
    assert convergence.format_status(user.summary["convergence"]["my_rc"]) in capsys.readouterr().out
    # a user law is not in the config: resuming without it, or with another, is refused naming it
    with pytest.raises(jaxusv.io.OutputError, match=r"made with the user law 'my_rc' \(python\)"):
        montecarlo.run(None, tmp_path / "user", resume=True)
    with pytest.raises(jaxusv.io.OutputError, match=r"the law 'my_rc' \(python\) differs .*: its params"):
        montecarlo.run(None, tmp_path / "user", resume=True, law=law.with_params(eps=2.0))
    again = montecarlo.run(None, tmp_path / "user", resume=True, law=law)
    _same_metrics(again.metrics["my_rc"], user.metrics["my_rc"], rtol=0, atol=0)


def test_law_fn_runs_through_montecarlo_and_resumes_only_with_itself(tmp_path):
    cfg = load_config(None, {**MC, "montecarlo.seeds": 1, "montecarlo.perturbations": 1})
    user = montecarlo.run(cfg, tmp_path / "user", law_fn=rc_law)
    assert list(user.metrics) == ["user"]
    with pytest.raises(jaxusv.io.OutputError, match=r"the law 'user' \(law_fn\) differs .*: its code"):
        montecarlo.run(None, tmp_path / "user", resume=True, law_fn=lambda *a: rc_law(*a))
    again = montecarlo.run(None, tmp_path / "user", resume=True, law_fn=rc_law)
    _same_metrics(again.metrics["user"], user.metrics["user"], rtol=0, atol=0)


def test_montecarlo_user_law_refuses_laws_it_cannot_run(tmp_path):
    cfg = load_config(None, {**MC, "montecarlo.laws": ["rc", "nttc"]})
    with pytest.raises(jaxusv.config.ConfigError, match=r"^montecarlo.laws: .*law_fn"):
        montecarlo.make_plan(cfg, law_fn=rc_law)
    with pytest.raises(jaxusv.config.ConfigError, match=r"^montecarlo.laws: .*'my_rc'"):
        montecarlo.make_plan(cfg, law=RC_LAW)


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


def test_settings_carry_the_law():
    s, p = build(load_config(None, BASE), law_fn=rc_law)
    assert s.law.name == "user" and s.law.fn.law_fn is rc_law
    assert build(load_config(None, BASE), law_fn=rc_law)[0] == s  # one compiled program per law_fn
    s2, p2 = build(load_config(None, BASE), law=RC_LAW)
    assert s2.law == RC_LAW and s2.law == RC_LAW.with_params(eps=2.0)  # values are traced, not static
    assert set(p2.gains) == {"kp", "eps", "beta", "gamma"}
    assert dataclasses.replace(s, law="rc").law is jaxusv.RC
