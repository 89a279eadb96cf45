"""jaxusv against the independent float64 NumPy/SciPy reference in tests/reference.py.

Tolerances: both sides do the same arithmetic in a different order, so they differ
by rounding (1e-16) at first; the saturated switching law amplifies that by
roughly a decade per few tenths of a second, hence short horizons (1-3 s) and
1e-7 on states.  Law-level checks at random points have no such amplification
and use 1e-9 relative.
"""
import math

import jax
import numpy as np
import pytest

import reference as ref
from jaxusv.model import waves as wv
from jaxusv.config import load_config
from jaxusv.model.control import control
from jaxusv.sim.rollout import cast
from jaxusv.sim.scenario import build
from jaxusv.sim.simulate import run_one, trajectory_key


CONFIGS = {
    "paper_nttc": {"simulation": {"t_final": 1.5}},
    "line_rc_skjetne": {
        "simulation": {"t_final": 2.0}, "trajectory": {"kind": "line"}, "vessel": {"preset": "skjetne2004"},
        "initial": {"eta": [-3.0, 1.5, 0.3], "nu": [0.2, 0.0, 0.0]},
        "controller": {"law": "rc", "kp": [1.0, 3.0, 200.0], "eps": 2.0, "beta": [15.0, 8.0, 500.0]}},
    "curve_printed_nttc": {
        "simulation": {"t_final": 2.0}, "trajectory": {"t_switch": 0.5, "phase_time": 0.0, "curve_yaw": "printed",
                                                        "amplitude": 3.0, "frequency": 0.2},
        "initial": {"eta": [0.5, -0.5, 0.1], "theta_hat": "true"}, "region": {"scaling": [1.2, 0.8, 1.5]},
        "controller": {"ks": [0.4, 0.5, 6.0], "omega": [0.3, 0.6, 0.5]}},
    "tangent_rc_sampled": {
        "simulation": {"t_final": 2.0, "dt": 0.0025}, "trajectory": {"t_switch": 0.5, "phase_time": 0.0,
                                                                      "amplitude": 3.0, "frequency": 0.2},
        "initial": {"eta": [1.0, 1.0, -0.2]},
        "controller": {"law": "rc", "sampling": "sampled", "period": 0.005}},
    "lag_nttc": {
        "simulation": {"t_final": 2.0}, "initial": {"eta": [-2.0, 1.0, 0.2]},
        "actuator": {"time_constant": [0.2, 0.0, 0.05]}},
}


def rk4(raw):
    """``raw`` with fixed-step RK4, the integrator the reference implements (the default
    "auto" is adaptive in continuous mode)."""
    return {**raw, "simulation": {**raw.get("simulation", {}), "integrator": "rk4"}}


def jax_run(raw, key=None):
    cfg = load_config(rk4({**raw, "simulation": {**raw.get("simulation", {}), "record_every": 1}}))
    s, p = build(cfg)
    return cfg, s, p, run_one(s, p, key if key is not None else trajectory_key(0, 0))


def compare(raw, wave_force=None, key=None, state_tol=1e-7):
    cfg, s, p, out = jax_run(raw, key)
    r = ref.simulate_rk4(ref.merged(raw), wave_force=wave_force)
    rec = out.record
    scale = lambda a: np.maximum(1.0, np.abs(a))
    for name in ("eta", "nu", "theta_hat"):
        a, b = np.asarray(getattr(rec, name)), r[name]
        assert np.max(np.abs(a - b) / scale(b)) < state_tol, (name, np.max(np.abs(a - b)))
    np.testing.assert_allclose(np.asarray(rec.tau)[:-1], r["tau"], rtol=1e-6, atol=1e-6)
    m, mr = out.metrics, r["metrics"]
    for k in ("rms_tau", "max_abs_tau", "final_eta", "final_delta_eta", "tau_total_variation"):
        np.testing.assert_allclose(np.asarray(getattr(m, k)), mr[k], rtol=1e-6, atol=1e-9, err_msg=k)
    for k in ("in_region_fraction", "boundary_fraction", "first_entry_time"):
        np.testing.assert_allclose(float(getattr(m, k)), mr[k], rtol=1e-9, atol=1e-12, equal_nan=True, err_msg=k)
    return out, r


@pytest.mark.parametrize("name", list(CONFIGS))
def test_rollout_matches_reference(name):
    compare(CONFIGS[name])


def test_rollout_with_waves_matches_reference():
    raw = {"simulation": {"t_final": 1.5}, "waves": {"enabled": True, "sigma": 5.0}, "trajectory": {"kind": "line"},
           "controller": {"law": "rc"}}
    key = trajectory_key(4, 2)
    cfg = load_config(rk4(raw))
    # The wave force jaxusv applies over each step: its documented noise stream, fed to the reference.
    model = wv.discretise(wv.WaveParams(5.0, 0.1, 0.8, 1.0), cfg.simulation.dt)
    A_d, Q_d = ref.wave_discretization(5.0, 0.1, 0.8, 1.0, cfg.simulation.dt)
    np.testing.assert_allclose(np.asarray(model.A_d), A_d, rtol=1e-12, atol=1e-14)
    x, forces = wv.initial_state(), []
    for k in range(int(round(1.5 / 0.005))):
        forces.append(np.asarray(wv.force(model, x)))
        x = wv.step(model, x, key, k + 1)
    forces = np.array(forces)
    assert forces.std() > 0.1
    compare(raw, wave_force=forces, key=key)


def test_solve_ivp_agrees_on_an_unsaturated_case():
    """Continuous-time truth (DOP853, tol 1e-10) against RK4 at dt = 1 ms over 5 s."""
    raw = {"simulation": {"t_final": 5.0, "dt": 0.001}, "trajectory": {"kind": "line"},
           "initial": {"eta": [-2.5, 0.8, math.atan2(-0.8, 2.5) + 0.1], "nu": [0.995, 0.023, -0.0019]},
           "controller": {"law": "rc", "kp": [0.02, 0.02, 4.0], "eps": 1.0, "beta": [10.0, 10.0, 10.0],
                          "gamma": [1e-3] * 8}}
    cfg, s, p, out = jax_run(raw)
    assert np.abs(np.asarray(out.record.tau)).max(axis=0).tolist() < [20, 15, 15]
    t = np.asarray(out.record.t)[::500]
    truth = ref.simulate_solve_ivp(ref.merged(raw), t)
    np.testing.assert_allclose(np.asarray(out.record.eta)[::500], truth["eta"], atol=2e-9)
    np.testing.assert_allclose(np.asarray(out.record.nu)[::500], truth["nu"], atol=1e-8)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_law_matches_reference_at_random_states(name):
    """tau (unsaturated: tau_max = 1e9) and theta_hat_dot at 50 random points, incl. nu_re_dot (R5)."""
    raw = {**CONFIGS[name], "controller": {**CONFIGS[name].get("controller", {}), "tau_max": [1e9] * 3}}
    cfg = load_config(rk4(raw))
    s, p = build(cfg)
    p = cast(p, "float64")
    S = ref._Setup(ref.merged(raw))
    law = jax.jit(lambda t, eta, nu, th: control(s.law.name, s.eta0_fn(), p.vessel, p.trajectory, p.region, p.gains,
                                                   t, eta, nu, th))
    rng = np.random.default_rng(0)
    for _ in range(50):
        t = rng.uniform(0, 3.0)
        eta = np.array([0.4 * t, 0.0, 0.0]) + rng.normal(0, [2.0, 2.0, 0.3])
        nu = rng.normal(0, [0.5, 0.2, 0.2])
        th = rng.normal(0, 1.0, 8)
        out = law(t, eta, nu, th)
        tau_ref, thd_ref = ref.control_law(S, t, eta, nu, th)
        np.testing.assert_allclose(np.asarray(out.tau), tau_ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.asarray(out.theta_hat_dot), thd_ref, rtol=1e-9, atol=1e-18)


@pytest.mark.parametrize("name", ["paper_nttc", "line_rc_skjetne"])
def test_reference_closed_form_nu_re_dot_matches_finite_differences(name):
    """The oracle itself: its hand-derived nu_re_dot (R5) is the derivative of its nu_re along the
    exact flow with nu held fixed (central differences, h = 1e-5: error ~ h^2)."""
    raw = CONFIGS[name]
    cfg = ref.merged(raw)
    rng = np.random.default_rng(1)
    for _ in range(20):
        t = rng.uniform(0, 3.0)
        eta = np.array([0.4 * t, 0.0, 0.0]) + rng.normal(0, [2.0, 2.0, 0.3])
        nu = rng.normal(0, [0.5, 0.2, 0.2])
        closed, fd = ref.check_nu_re_dot(cfg, t, eta, nu, 1e-5)
        np.testing.assert_allclose(closed, fd, rtol=1e-6, atol=1e-7)
