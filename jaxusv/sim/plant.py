"""The plant alone, for your own controller (gymnax / brax style).

``step(vessel, state, tau, dt) -> state`` is one classic RK4 step of the vessel model
(docs/MODEL.md §1, Eqs. 1-2) with the input ``tau`` (and an optional wave force) held
over the step: the same vector field the closed-loop rollout integrates, without a
law.  ``run(vessel, state, law, carry, dt, n_steps)`` strings steps together with
``lax.scan`` for a user law ``law(t, state, carry) -> (tau, carry)`` evaluated at the
start of each step (a controller sampled every ``dt``).  Everything is pure: ``jit``,
``vmap`` over states, vessels or gains, and ``grad`` through it as you like::

    import jax, jax.numpy as jnp
    from jaxusv.sim import plant
    from jaxusv.model.vessel import preset

    def hold_heading(t, s, carry):           # a PD law on yaw, surge thrust 1 N
        return jnp.array([1.0, 0.0, -5.0 * s.eta[2] - 2.0 * s.nu[2]]), carry

    s0 = plant.PlantState(eta=jnp.array([0.0, 0.0, 0.3]), nu=jnp.zeros(3))
    final, (states, taus) = plant.run(preset("paper"), s0, hold_heading, None, 0.01, 1000)

To run your law inside the full closed loop instead -- region metrics, waves, actuator lag,
sampled or adaptive integration, batches, Monte Carlo, gradients -- write it as a
:class:`jaxusv.Law` and pass it as ``law=`` to ``jaxusv.simulate``, ``scenario.build`` or
``jaxusv.montecarlo.run`` (docs/usage/your_controller.md).
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from ..model import vec
from .integrators import RK4
from ..model.vessel import VesselParams, eta_dot, nu_dot


class PlantState(NamedTuple):
    eta: jnp.ndarray  # (3,) [x, y, psi]: m, m, rad (earth frame)
    nu: jnp.ndarray   # (3,) [u, v, r]: m/s, m/s, rad/s (body frame)


def derivative(vessel: VesselParams, state: PlantState, tau) -> PlantState:
    """(eta_dot, nu_dot) = (J(psi) nu, M^-1 (tau - C(nu) nu - D(nu) nu)), Eqs. 1-2; tau (3,) in N, N, N m."""
    eta, nu, tau = vec.of(state.eta, 3), vec.of(state.nu, 3), vec.of(tau, 3)
    return PlantState(vec.stack(eta_dot(eta, nu)), vec.stack(nu_dot(vessel, nu, tau)))


def step(vessel: VesselParams, state: PlantState, tau, dt, tau_wave: Optional[jnp.ndarray] = None) -> PlantState:
    """One RK4 step of length ``dt`` (s) with ``tau`` (+ ``tau_wave``, body frame) held over it."""
    tau = jnp.asarray(tau) if tau_wave is None else jnp.asarray(tau) + tau_wave
    return RK4.step(lambda t, x: (derivative(vessel, x, tau), None), 0.0, state, dt)[0]


def run(vessel: VesselParams, state: PlantState, law: Callable, carry, dt: float, n_steps: int):
    """Close the loop with a user ``law(t, state, carry) -> (tau, carry)``, held over each step.

    Returns ``(final_state, (states, taus))`` with ``states`` the state at the start of each of
    the ``n_steps`` steps (leading axis n_steps) and ``taus`` the input applied over it.
    ``carry`` is the law's own state (an integrator, a parameter estimate; ``None`` if none).
    """
    def body(c, k):
        s, law_state = c
        t = k * dt
        tau, law_state = law(t, s, law_state)
        return (step(vessel, s, tau, dt), law_state), (s, jnp.asarray(tau))

    (final, _), (states, taus) = jax.lax.scan(body, (state, carry), jnp.arange(n_steps))
    return final, (states, taus)
