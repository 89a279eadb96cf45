"""Rollout behaviour: RK4 order, determinism, sampled mode, actuator lag, divergence."""
import math

import jax
import numpy as np
import pytest

import jaxusv
from jaxusv.config import load_config
from jaxusv.sim.scenario import build
from jaxusv.sim.simulate import run_one, trajectory_key

#: Fixed-step RK4: these tests check the fixed-step integrator (the default "auto" is adaptive in continuous mode).
RK4 = {"simulation.integrator": "rk4"}

# Inside the region, unsaturated, and no component of nu or delta_eta crosses zero
# (|v|, |r| in D(nu) and sgn(delta_eta) in NTTC are kinks): a smooth closed loop.
SMOOTH = {"trajectory.kind": "line", "initial.eta": [-0.5, 0.1, math.atan2(-0.1, 0.5) + 0.02],
          "initial.nu": [0.3, 0.05, 0.05], "controller.beta": [10.0, 10.0, 20.0],
          "simulation.t_final": 1.0, "simulation.record_every": 1}


def final_state(changes, dt):
    cfg = load_config(None, {**RK4, **changes, "simulation.dt": dt})
    s, p = build(cfg, record=False)
    out = run_one(s, p, trajectory_key(0, 0))
    return np.concatenate([out.final.plant.eta, out.final.plant.nu, out.final.plant.theta_hat])


@pytest.mark.parametrize("law", ["rc", "nttc"])
def test_rk4_is_fourth_order_on_a_smooth_case(law):
    ch = {**SMOOTH, "controller.law": law}
    fine = final_state(ch, 0.01 / 64)
    e = [np.abs(final_state(ch, dt) - fine).max() for dt in (0.01, 0.005)]
    ratio = e[0] / e[1]
    assert 12 < ratio < 20, (e, ratio)  # 2^4 = 16


def test_same_config_and_seed_is_bit_identical(paper_waves_path):
    ch = {"simulation.t_final": 2.0, "simulation.record_every": 10}
    a = jaxusv.simulate(paper_waves_path, changes={**RK4, **ch})
    b = jaxusv.simulate(paper_waves_path, changes={**RK4, **ch})
    for k in a.record:
        assert np.array_equal(a.record[k], b.record[k]), k
    for k in a.metrics:
        assert np.array_equal(a.metrics[k], b.metrics[k], equal_nan=True), k
    c = jaxusv.simulate(paper_waves_path, changes={**RK4, **ch, "simulation.seed": 1})
    assert not np.array_equal(a.record["eta"], c.record["eta"])


def test_record_layout_and_time_grid(paper_waves_path):
    res = jaxusv.simulate(paper_waves_path, changes={**RK4, "simulation.t_final": 2.0, "simulation.record_every": 10})
    n = 2.0 / 0.005 / 10 + 1
    assert res.record["t"].shape == (1, n)
    for k, width in [("eta", 3), ("nu", 3), ("tau", 3), ("delta_eta", 3), ("theta_hat", 8)]:
        assert res.record[k].shape == (1, n, width)
    np.testing.assert_allclose(res.record["t"][0], np.arange(n) * 0.05, atol=1e-12)
    np.testing.assert_array_equal(res.record["eta"][0, -1], res.metrics["final_eta"][0])
    assert np.all(np.abs(res.record["tau"]) <= np.array([20, 15, 15]) + 1e-12)  # R10


def test_sampled_mode_holds_tau_over_each_period():
    cfg = load_config(None, {**RK4, **SMOOTH, "simulation.t_final": 0.1, "simulation.dt": 0.00125,
                             "controller.sampling": "sampled", "controller.period": 0.005})
    res = jaxusv.simulate(cfg)
    tau = res.record["tau"][0, :-1].reshape(-1, 4, 3)  # 4 steps per period
    assert np.array_equal(tau, np.repeat(tau[:, :1], 4, axis=1))
    assert not np.array_equal(tau[0, 0], tau[1, 0])
    assert np.isnan(res.metrics["max_nu_re"][0])  # no fast-mode criterion for a held law


def test_actuator_lag_is_first_order():
    T = 0.5
    ch = {"simulation.t_final": 0.5, "simulation.record_every": 1, "actuator.time_constant": [T, T, T]}
    lag = jaxusv.simulate(None, changes={**RK4, **ch})
    free = jaxusv.simulate(None, changes={**RK4, **ch, "actuator.time_constant": [0.0, 0.0, 0.0]})
    # Starting at 10 m off, tau_cmd saturates at +-tau_max: the lagged force follows 1 - exp(-t/T).
    t = lag.record["t"][0]
    cmd = free.record["tau"][0, 0]
    assert np.all(np.abs(cmd) == [20.0, 15.0, 15.0])
    approx = cmd * (1 - np.exp(-t[:20, None] / T))
    np.testing.assert_allclose(lag.record["tau"][0, :20], approx, rtol=2e-3, atol=1e-9)


def test_divergence_is_flagged_and_state_frozen():
    cfg = load_config(None, {**RK4, "simulation.t_final": 1.0, "simulation.divergence_bound": 0.05})
    res = jaxusv.simulate(cfg)
    assert bool(res.metrics["diverged"][0])
    assert np.all(np.isfinite(res.record["eta"]))


def test_user_trajectory_function():
    import jax.numpy as jnp

    def circle(p, t, eta):
        x0, y0 = 5 * jnp.cos(0.05 * t), 5 * jnp.sin(0.05 * t)
        return jnp.stack([x0, y0, jnp.arctan2(jnp.cos(0.05 * t), -jnp.sin(0.05 * t))])

    res = jaxusv.simulate(None, changes={**RK4, "simulation.t_final": 1.0, "initial.eta": [5.0, 0.0, 1.5707963]},
                          trajectory_fn=circle)
    d0 = res.record["delta_eta"][0, 0]
    np.testing.assert_allclose(d0, [0.0, 0.0, 0.0], atol=1e-6)
    assert np.all(np.isfinite(res.record["eta"]))


def test_los_on_the_centre_has_no_nan():
    res = jaxusv.simulate(None, changes={**RK4, "simulation.t_final": 0.1, "simulation.record_every": 1,
                                         "initial.eta": [0.0, 0.0, 0.0], "trajectory.kind": "line"})
    assert np.all(np.isfinite(res.record["tau"])) and not bool(res.metrics["diverged"][0])


def test_block_length_does_not_change_any_number(paper_waves_path):
    import dataclasses

    from jaxusv.sim.scenario import build

    cfg = load_config(paper_waves_path, {**RK4, "simulation.t_final": 2.0, "simulation.record_every": 10})
    s, p = build(cfg)
    key = trajectory_key(0, 0)
    a = run_one(s, p, key)  # blocks of record_every = 10 steps
    b = run_one(dataclasses.replace(s, block_steps=25), p, key)  # chunks of gcd = 5, 16 blocks
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        assert np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)


def test_fixed_step_run_reports_the_fast_mode(paper_waves_path):
    """At 5 ms the approach drives |nu_re| so high that dt 3.7 |nu_re| is far beyond RK4's
    imaginary-axis bound: the status says not converged and names the step it would need."""
    from jaxusv.model import stability
    from jaxusv.sim.convergence import NOT_CONVERGED, format_status, status

    cfg = load_config(paper_waves_path, {**RK4, "simulation.t_final": 2.0, "simulation.record_every": 10})
    s, p = build(cfg)
    m = run_one(s, p, trajectory_key(0, 0)).metrics
    st = status(s, m)
    assert st["status"] == NOT_CONVERGED and st["fast_mode_ratio"] > 1
    assert st["max_dt_fast_mode"] == pytest.approx(stability.RK4_IMAGINARY_BOUND / (3.7 * float(m.max_nu_re)))
    assert st["max_dt_fast_mode"] < 0.005 and "not converged" in format_status(st)
    # |nu_re| at t = 0 from the initial state alone is a lower bound on the run's maximum
    from jaxusv.model.control import reference_velocity

    import jax.numpy as jnp

    comps = lambda x: tuple(jnp.asarray(x, jnp.float64))
    nu_re0 = reference_velocity(s.eta0_fn(), p.trajectory, p.region, p.gains, jnp.asarray(0.0),
                                comps(p.initial.eta), comps(p.initial.nu))
    assert float(m.max_nu_re) >= float(np.linalg.norm(np.asarray(nu_re0))) * (1 - 1e-12)
