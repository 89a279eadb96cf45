"""The compiled program's structure: the law is emitted in few places, the record takes the
step's own evaluation, and a batched lane does not depend on its neighbours."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxusv
from jaxusv.config import load_config
from jaxusv.sim import rollout as ro
from jaxusv.sim.batch import keys_for, run_batch, shared_axes
from jaxusv.sim.integrators import Adaptive
from jaxusv.sim.scenario import build
from jaxusv.sim.simulate import run_one, trajectory_key

SMOOTH = {"trajectory.kind": "line", "initial.eta": [-0.5, 0.1, math.atan2(-0.1, 0.5) + 0.02],
          "initial.nu": [0.3, 0.05, 0.05], "controller.beta": [10.0, 10.0, 20.0],
          "simulation.t_final": 0.5, "simulation.record_every": 2, "simulation.dt": 0.05,
          "simulation.integrator": "rk4"}
ADAPTIVE = Adaptive(rtol=1e-10, atol=1e-10)


def case(changes=None, **settings):
    s, p = build(load_config(None, {**SMOOTH, **(changes or {})}), record=True)
    return dataclasses.replace(s, **settings), p


def test_the_adaptive_program_traces_the_law_three_times():
    """Traced once for the stage loop, once for each interval's first stage, once for the
    final record: not again for the record samples (they take the interval's first stage)
    nor for scans of no steps."""
    calls = []

    def damper(p, ctx, t, eta, nu, z):
        calls.append(1)
        return -p["kd"] * nu, None

    law = jaxusv.Law("damper", damper, params={"kd": jnp.ones(3)})
    s, p = build(load_config(None, SMOOTH), record=True, law=law)
    s = dataclasses.replace(s, integrator=ADAPTIVE)
    calls.clear()  # build checks the law's shapes once
    run_one.trace(s, p, trajectory_key(0, 0))
    assert len(calls) == 3


def check_record_is_the_law(s, p, out):
    r = out.record
    q = ro._components(ro.cast(p, s.dtype))

    @jax.jit
    def observe(k, eta, nu, theta):
        plant = ro.Plant(tuple(eta), tuple(nu), ro.lw.to_components(theta), ())
        state = ro.initial_state(s, q)._replace(plant=plant)
        tau, d = ro._observe(s, q, k, state)
        return jnp.stack(tau), jnp.stack(d)

    for j in range(len(r.t)):
        tau, d = observe(jnp.asarray(j * s.record_every), r.eta[j], r.nu[j], r.theta_hat[j])
        np.testing.assert_allclose(r.tau[j], tau, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(r.delta_eta[j], d, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("integrator", [ADAPTIVE, None], ids=["adaptive", "rk4"])
def test_the_record_is_the_law_at_the_recorded_state(integrator):
    """The recorded tau and delta_eta (the step's first evaluation) are the law evaluated
    afresh at the recorded time and state."""
    s, p = case(**({"integrator": integrator} if integrator else {}))
    check_record_is_the_law(s, p, run_one(s, p, trajectory_key(0, 0)))


def test_a_diverged_trajectory_records_the_law_at_its_frozen_state():
    """A trajectory frozen by the divergence check (here at once: |nu_1| is above the bound)
    still records the law's input at its frozen state: its intervals skip the integration
    but evaluate the first stage."""
    s, p = case(integrator=ADAPTIVE, divergence_bound=0.2)
    out = run_one(s, p, trajectory_key(0, 0))
    assert bool(out.metrics.diverged) and np.all(out.record.nu == out.record.nu[0])
    assert np.all(np.abs(out.record.tau) > 0)
    check_record_is_the_law(s, p, out)


def test_a_lane_does_not_depend_on_its_neighbours():
    """Lanes with different initial states (different step counts) give, bit for bit,
    what each gives next to another neighbour."""
    s, p = case(integrator=ADAPTIVE)
    nus = np.stack([p.initial.nu, p.initial.nu * 1.5, p.initial.nu * 0.5])
    axes = shared_axes(p)._replace(initial=shared_axes(p.initial)._replace(nu=0))
    run = lambda nu: run_batch(s, axes, p._replace(initial=p.initial._replace(nu=nu)), keys_for(0, [0, 0]))
    a, b = run(nus[[0, 1]]), run(nus[[0, 2]])
    for x, y in zip(jax.tree_util.tree_leaves((a.metrics, a.record)), jax.tree_util.tree_leaves((b.metrics, b.record))):
        np.testing.assert_array_equal(np.asarray(x)[0], np.asarray(y)[0])
    assert int(a.metrics.steps_accepted[1]) != int(b.metrics.steps_accepted[1])


@pytest.mark.parametrize("integrator", ["rk4", "adaptive"])
def test_blocks_give_the_bits_of_one_vmap(integrator):
    """run_batch's blocks (a lax.map over vmaps of multiples of VECTOR trajectories, the last
    block padded) give what one vmap of the whole batch gives, lanes apart: metrics, final
    state and recorded states bit for bit; the recorded tau, the law evaluated once more at
    the recorded state in a program of another width, to the last bits (measured 4e-16)."""
    from jaxusv.sim.batch import VECTOR

    s, p = case() if integrator == "rk4" else case(integrator=ADAPTIVE)
    n = 3 * VECTOR
    axes = shared_axes(p)._replace(initial=shared_axes(p.initial)._replace(nu=0))
    pb = p._replace(initial=p.initial._replace(nu=np.asarray(p.initial.nu) * (1 + 0.05 * np.arange(n))[:, None]))
    whole = run_batch(s, axes, pb, keys_for(0, np.arange(n)), lane=None)
    assert len(set(np.asarray(whole.metrics.rms_tau[:, 0]).tolist())) == n  # the lanes differ
    exact = lambda r: (r.metrics, r.final.plant, r.record._replace(tau=None))  # noqa: E731
    # 2 blocks of 2 VECTOR, the last half padding (an exact multiple takes the same rows arithmetic
    # in run_batch, without the padded rows)
    out = run_batch(s, axes, pb, keys_for(0, np.arange(n)), lane=2 * VECTOR)
    for x, y in zip(jax.tree_util.tree_leaves(exact(whole)), jax.tree_util.tree_leaves(exact(out))):
        assert np.shape(x) == np.shape(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_allclose(np.asarray(out.record.tau), np.asarray(whole.record.tau), rtol=1e-12, atol=1e-14)


def test_run_batch_refuses_a_lane_below_one():
    s, p = case()
    with pytest.raises(ValueError, match="lane"):
        run_batch(s, shared_axes(p), p, keys_for(0, [0]), lane=0)
