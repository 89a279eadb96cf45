"""Adaptive integration of the continuous mode (R15): the embedded pair, the step
controller, the hold-point breakpoints, the metrics as integrals, batching, gradients."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxusv.config import ConfigError, load_config
from jaxusv.sim import adaptive
from jaxusv.sim.batch import keys_for, run_batch, shared_axes
from jaxusv.sim.integrators import Adaptive
from jaxusv.sim.scenario import build
from jaxusv.sim.simulate import run_one, trajectory_key

# As tests/test_rollout.py: inside the region, unsaturated, no sign change of nu or delta_eta.
SMOOTH = {"trajectory.kind": "line", "initial.eta": [-0.5, 0.1, math.atan2(-0.1, 0.5) + 0.02],
          "initial.nu": [0.3, 0.05, 0.05], "controller.beta": [10.0, 10.0, 20.0],
          "simulation.t_final": 1.0, "simulation.record_every": 10}


#: Hold interval of the adaptive cases: long enough that the step controller, not the
#: breakpoints, sets the steps (no waves: dt only places breakpoints).
DT = 0.05


def case(changes=None, dt=DT, record=False, **settings):
    """Fixed-step RK4 unless ``settings`` (Settings fields) say otherwise; ``integrator="adaptive"``
    with ``pair``, ``rtol``, ``atol``, ``max_substeps``: an Adaptive integrator with those."""
    cfg = load_config(None, {**SMOOTH, "simulation.dt": dt, "simulation.integrator": "rk4", **(changes or {})})
    s, p = build(cfg, record=record)
    if settings.pop("integrator", None) == "adaptive":
        settings["integrator"] = Adaptive(**{k: settings.pop(k) for k in ("pair", "rtol", "atol", "max_substeps")
                                             if k in settings})
    return dataclasses.replace(s, **settings), p


def final(out):
    pl = out.final.plant
    return np.concatenate([pl.eta, pl.nu, pl.theta_hat])


ADAPTIVE = {"integrator": "adaptive", "rtol": 1e-10, "atol": 1e-10}


@pytest.mark.parametrize("tab", list(adaptive.PAIRS.values()), ids=list(adaptive.PAIRS))
def test_tableaux_are_consistent(tab):
    for i, row in enumerate(tab.a, start=1):
        assert math.isclose(sum(row), tab.c[i], abs_tol=1e-15)
    assert tab.a[-1] == tab.b[:-1] and tab.b[-1] == 0.0  # FSAL: the last stage is the new state
    assert math.isclose(sum(tab.b), 1.0, abs_tol=1e-15) and abs(sum(tab.b_err)) < 1e-15
    # the propagated solution is of order k (Dopri5: 5, Bosh3: 3): sum b c^(q-1) = 1/q
    for q in range(1, tab.k + 1):
        assert math.isclose(sum(b * c ** (q - 1) for b, c in zip(tab.b, tab.c)), 1 / q, abs_tol=1e-14)


@pytest.fixture(scope="module")
def reference():
    """RK4 at dt / 64 on the smooth case: an independent, much finer solution."""
    s, p = case(dt=0.005 / 64)  # (R12 holds: max beta_i / m_ii dt is small for these gains)
    return final(run_one(s, p, trajectory_key(0, 0)))


def test_dopri5_meets_its_tolerance(reference):
    errs = []
    for tol in (1e-6, 1e-10):
        s, p = case(**{**ADAPTIVE, "rtol": tol, "atol": tol})
        out = run_one(s, p, trajectory_key(0, 0))
        assert int(out.metrics.intervals_capped) == 0
        errs.append(np.abs(final(out) - reference).max())
    assert errs[0] < 1e-6 and errs[1] < 1e-10, errs
    assert errs[1] < errs[0] / 10, errs  # a tighter tolerance, a smaller error


def test_bosh3_meets_its_tolerance(reference):
    s, p = case(integrator="adaptive", pair="bosh3", rtol=1e-8, atol=1e-8)
    out = run_one(s, p, trajectory_key(0, 0))
    assert np.abs(final(out) - reference).max() < 1e-6
    d, _ = case(**ADAPTIVE)
    # third order needs more steps than fifth order for a looser tolerance
    assert int(out.metrics.steps_accepted) > int(run_one(d, p, trajectory_key(0, 0)).metrics.steps_accepted)


def test_metrics_are_integrals_not_sums_over_the_grid():
    """Without waves the hold grid only places breakpoints: the integrals do not move with dt,
    while the fixed-step sums do (by O(dt))."""
    m = {}
    for dt in (DT, DT / 2):
        for integ in ("rk4", "adaptive"):
            s, p = case(dt=dt, **({**ADAPTIVE} if integ == "adaptive" else {}))
            m[dt, integ] = run_one(s, p, trajectory_key(0, 0)).metrics
    rms = {k: np.asarray(v.rms_tau) for k, v in m.items()}
    fixed = np.abs(rms[DT, "rk4"] - rms[DT / 2, "rk4"]).max()
    adapt = np.abs(rms[DT, "adaptive"] - rms[DT / 2, "adaptive"]).max()
    assert adapt < 1e-8 < fixed / 100, (adapt, fixed)
    np.testing.assert_allclose(m[DT, "adaptive"].mean_potential, m[DT / 2, "adaptive"].mean_potential,
                               rtol=1e-8, atol=1e-14)
    assert float(m[DT, "adaptive"].in_region_fraction) == pytest.approx(1.0)


def test_the_held_wave_force_is_a_breakpoint():
    """With waves the force jumps at every hold point: RK4 at dt / 16 holding each draw over
    16 steps sees the same force; the adaptive run (steps cut at the hold points) agrees
    with it to RK4's error, which a step across the jump would not."""
    waves = {"waves.enabled": True, "waves.sigma": 5.0}
    s, p = case(waves, **ADAPTIVE)
    a = final(run_one(s, p, trajectory_key(3, 0)))
    s16, p16 = case(waves, dt=DT / 16)
    b = final(run_one(dataclasses.replace(s16, wave_hold=16), p16, trajectory_key(3, 0)))
    s1, p1 = case(waves)
    c = final(run_one(s1, p1, trajectory_key(3, 0)))
    assert np.abs(a - b).max() < 1e-9 and np.abs(c - b).max() > 1e-9, (np.abs(a - b).max(), np.abs(c - b).max())


def test_per_trajectory_step_sizes_in_a_batch():
    """Lanes with different initial states take different step counts; each lane's result is
    what it gives alone."""
    s, p = case(**ADAPTIVE)
    p2 = p._replace(initial=p.initial._replace(nu=np.stack([p.initial.nu, p.initial.nu * 1.5])))
    axes = shared_axes(p2)._replace(initial=shared_axes(p2.initial)._replace(nu=0))
    out = run_batch(s, axes, p2, keys_for(0, [0, 0]))
    for i in range(2):
        alone = run_one(s, p._replace(initial=p.initial._replace(nu=p2.initial.nu[i])), trajectory_key(0, 0))
        np.testing.assert_allclose(final(jax.tree_util.tree_map(lambda x: x[i], out)), final(alone),
                                   rtol=1e-12, atol=1e-13)
        assert int(out.metrics.steps_accepted[i]) == int(alone.metrics.steps_accepted)
    assert int(out.metrics.steps_accepted[0]) != int(out.metrics.steps_accepted[1])


def test_reverse_mode_gradient_matches_finite_differences():
    s, p = case({"simulation.t_final": 0.5}, **ADAPTIVE, max_substeps=16)
    key = trajectory_key(0, 0)

    def cost(beta):
        out = run_one(s, p._replace(gains=p.gains._replace(beta=beta)), key, checkpoint="steps")
        return jnp.sum(out.metrics.rms_tau ** 2) + jnp.sum(out.final.plant.nu ** 2), out.metrics.intervals_capped

    beta = jnp.asarray(p.gains.beta)
    cost = jax.jit(cost)  # one compiled forward program for the check and the six differences
    assert int(cost(beta)[1]) == 0  # the bound of 16 substeps per interval was enough
    g = jax.jit(jax.grad(lambda b: cost(b)[0]))(beta)
    for i in range(3):
        h = 1e-4 * float(beta[i])
        e = jnp.zeros(3).at[i].set(h)
        fd = (cost(beta + e)[0] - cost(beta - e)[0]) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-4, abs=1e-9), (i, g, fd)


def test_config_keys_and_refusals():
    from jaxusv.config import ConfigError
    from jaxusv.sim.rollout import integration

    cfg = load_config(None, {"simulation.integrator": "adaptive", "simulation.rtol": 1e-8, "simulation.pair": "bosh3"})
    from jaxusv.sim.integrators import Adaptive

    assert integration(cfg) == {"integrator": Adaptive(pair="bosh3", rtol=1e-8, atol=1e-10, max_substeps=100_000)}
    for changes, key in [({"simulation.rtol": 1e-16}, "simulation.rtol"),
                         ({"simulation.precision": "float32", "simulation.rtol": 1e-6, "simulation.atol": 1e-9}, "simulation.atol"),
                         ({"simulation.pair": "euler"}, "simulation.pair")]:
        with pytest.raises(ConfigError) as e:
            load_config(None, {"simulation.integrator": "adaptive", **changes})
        assert e.value.key == key and "\n" not in str(e.value)
    # a sampled law is held over its period, which RK4 integrates: an adaptive integrator is refused there
    from jaxusv.sim.rollout import Settings

    assert Settings(integrator="adaptive").adaptive
    with pytest.raises(ValueError, match="sampled"):
        Settings(integrator="adaptive", sampling="sampled")


def test_auto_is_the_default_and_picks_the_integrator_by_mode():
    """R15: the default "auto" integrates the continuous law adaptively (the fast mode) and
    steps fixed RK4 where the held law (sampled) or a lag filters it; explicit choices win."""
    assert load_config(None).simulation.integrator == "auto"
    cases = [({}, "adaptive"),
             ({"controller.sampling": "sampled"}, "rk4"),
             ({"actuator.time_constant": [0.1, 0.0, 0.0]}, "rk4"),
             ({"simulation.integrator": "rk4"}, "rk4"),
             ({"simulation.integrator": "adaptive", "actuator.time_constant": [0.1, 0.1, 0.1]}, "adaptive"),
             ({"simulation.integrator": "adaptive", "controller.sampling": "sampled"}, "rk4")]  # R13: held law
    for changes, want in cases:
        cfg = load_config(None, changes)
        assert cfg.integrator().name == want, changes
        s, _ = build(cfg, record=False)
        assert s.integrator == cfg.integrator() and s.adaptive == (want == "adaptive"), changes
    with pytest.raises(ConfigError, match=r'simulation.rtol: .*"auto".*simulation.integrator = "rk4"'):
        load_config(None, {"simulation.precision": "float32"})  # auto -> adaptive, whose 1e-10 float32 cannot meet
    load_config(None, {"simulation.precision": "float32", "controller.sampling": "sampled"})  # RK4: fine
