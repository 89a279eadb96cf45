"""Closed-loop rollout: fixed-step RK4 or, in continuous mode, error-controlled substeps
inside each step (:mod:`jaxusv.sim.adaptive`) under ``lax.scan``, with metrics
accumulated at every step (docs/MODEL.md §7, §10).

``rollout(settings, params, key)`` simulates one trajectory.  It is pure: batch it
with ``jax.vmap`` over ``params`` (a batched :class:`Params` with an ``in_axes``
pytree) and ``key`` -- see :mod:`jaxusv.sim.batch`.

Time grid: t_k = k dt, k = 0..N.  Step k applies ``tau_k`` over [t_k, t_k+1):
in continuous mode the law is re-evaluated at every RK4 stage and ``tau_k`` is its
value at the first stage; in sampled mode (R13) it is the held output.  Metrics use
the states x_k and inputs tau_k of k = 0..N-1.  Samples are recorded at
k = 0, record_every, 2 record_every, ..., up to N.  The scan runs in blocks of
``block_steps`` steps, the unit of reverse-mode rematerialisation.  With
``integrator="adaptive"`` step k is the hold interval [t_k, t_k+1) of the wave force,
integrated in substeps, and the metrics are integrals over the substeps.

The law is ``Settings.law``, a :class:`~jaxusv.model.law.Law` (RC, NTTC or a user's):
its params are ``Params.gains``, its state ``z`` is integrated with the plant (``Plant.theta_hat``,
the name of the law's state throughout: the 8 adaptive estimates of RC / NTTC) in every mode --
RK4, adaptive, sampled (held with the law's output) and with the actuator lag.
The integrator is ``Settings.integrator``, an :class:`~jaxusv.sim.integrators.RK4` or
:class:`~jaxusv.sim.integrators.Adaptive` object.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import adaptive
from . import metrics as mt
from .integrators import RK4, Adaptive, Integrator
from .integrators import named as named_integrator
from .. import laws as builtin_laws
from ..model import region as rg
from ..model import rng
from ..model import trajectory as tj
from ..model import vec
from ..model import waves as wv
from ..model import law as lw
from ..model.control import reference_velocity
from ..model.law import ControllerParams, Law
from ..model.region import RegionParams
from ..model.trajectory import TrajectoryParams
from ..model.vessel import VesselParams, coriolis_times, damping_times, eta_dot, solve_mass


@dataclasses.dataclass(frozen=True)
class Settings:
    """Static settings: anything that changes shapes, branches or step counts."""

    law: Law = builtin_laws.NTTC     # the control law (a name "nttc" / "rc" is taken as the built-in one)
    trajectory: str = "paper"        # "paper" | "line"
    curve_yaw: str = "tangent"       # "tangent" | "printed" (R4)
    trajectory_fn: Optional[Callable] = None  # user eta0(params, t, eta); overrides ``trajectory``
    dt: float = 0.005                # s; the wave-hold interval (and the adaptive breakpoints)
    n_steps: int = 40_000            # N = t_final / dt
    record_every: int = 100
    block_steps: Optional[int] = None  # remat block length in steps; None = record_every
    sampling: str = "continuous"     # "continuous" | "sampled" (R13)
    period_steps: int = 1            # control period in steps (sampled mode)
    waves: bool = False
    wave_hold: int = 1               # steps the wave force is held (1 = one step, docs/MODEL.md §6)
    lag: bool = False                # actuator lag present (R14)
    dtype: str = "float64"
    divergence_bound: float = 100.0  # |nu_i| above this (m/s, rad/s) counts as diverged
    record: bool = True              # keep the decimated time series
    integrator: Integrator = RK4()   # RK4() | Adaptive(pair, rtol, atol, max_substeps) (continuous mode, R15)
    lane_axis: Optional[str] = None  # adaptive, benchmarks: vmap axis name; counts the lockstep attempts

    @property
    def t_final(self) -> float:
        return self.n_steps * self.dt

    @property
    def n_samples(self) -> int:
        return self.n_steps // self.record_every + 1

    @property
    def block(self) -> int:
        """Steps per block of the scan (the unit ``checkpoint="blocks"`` recomputes)."""
        return self.block_steps if self.block_steps is not None else self.record_every

    @property
    def adaptive(self) -> bool:
        """Error-controlled steps (``integrator`` is an :class:`Adaptive`)."""
        return isinstance(self.integrator, Adaptive)

    def __post_init__(self):
        if isinstance(self.law, str):  # a name, as a config writes it
            if self.law not in builtin_laws.BUILTIN:
                raise ValueError(f"law: {self.law!r} is not a built-in law ({', '.join(builtin_laws.BUILTIN)}); "
                                 "pass a jaxusv.Law")
            object.__setattr__(self, "law", builtin_laws.BUILTIN[self.law])
        if not isinstance(self.law, Law):
            raise TypeError(f"law: expected a jaxusv.Law, got {type(self.law).__name__}")
        if isinstance(self.integrator, str):
            object.__setattr__(self, "integrator", named_integrator(self.integrator))
        if not isinstance(self.integrator, (RK4, Adaptive)):
            raise TypeError(f"integrator: expected RK4() or Adaptive(...), got {self.integrator!r}")
        if self.adaptive and self.sampling != "continuous":
            raise ValueError("integrator: a sampled law is held over its period, stepped by fixed-step RK4; "
                             "use RK4() in sampled mode")

    def eta0_fn(self):
        return tj.resolve(self.trajectory, self.curve_yaw, self.trajectory_fn)


def integration(cfg) -> dict:
    """The :class:`Settings` fields set by a config's ``[simulation]`` integrator keys:
    the integrator object of :meth:`jaxusv.config.Config.integrator`."""
    return {"integrator": cfg.integrator()}


class InitialState(NamedTuple):
    eta: jnp.ndarray        # (3,)
    nu: jnp.ndarray         # (3,)
    theta_hat: Any          # the law's initial state z (Law.state's structure; (8,) for RC / NTTC)


class Params(NamedTuple):
    """Every number of a run that may be batched or differentiated."""

    vessel: VesselParams
    trajectory: TrajectoryParams
    region: RegionParams
    gains: Any                  # the law's params (Law.params' structure: a model.control.Gains for RC / NTTC)
    waves: wv.WaveParams
    time_constant: jnp.ndarray  # (3,) actuator lag T (R14), 0 = none
    initial: InitialState
    control: ControllerParams = None  # [controller] kp, eps, tau_max: ctx.tau_max, a user law's metrics


class Plant(NamedTuple):
    """The continuous ODE state integrated by RK4.  Inside the scan every vector is a
    tuple of components (:mod:`jaxusv.model.vec`); ``Rollout.final`` holds arrays."""

    eta: tuple      # (3)
    nu: tuple       # (3)
    theta_hat: Any  # the law's state z, every array leaf as a tuple of scalars (model.law.to_components)
    tau_act: tuple  # (3) actuator output (R14); () without lag


class State(NamedTuple):
    plant: Plant
    wave: tuple            # 3 pairs (x1, x2): wave filter states; (3, 2) in Rollout.final
    held_tau: tuple        # (3) sampled-mode hold; () in continuous mode
    held_theta_dot: Any    # the held z_dot (sampled mode); () in continuous mode
    diverged: jnp.ndarray  # () bool, sticky
    stepper: tuple = ()    # adaptive.Stepper (adaptive integrator); () with RK4


class Record(NamedTuple):
    t: jnp.ndarray
    eta: jnp.ndarray
    nu: jnp.ndarray
    tau: jnp.ndarray
    delta_eta: jnp.ndarray
    theta_hat: jnp.ndarray  # the law's state, flattened (model.law.flat): (n, 8) for RC / NTTC


class Rollout(NamedTuple):
    metrics: mt.Metrics
    record: Optional[Record]
    final: State


def cast(params: Params, dtype) -> Params:
    """All leaves as arrays of ``dtype``."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), params)


def _components(params: Params) -> Params:
    """Every array leaf as a tuple of its scalars: the layout inside the scan (see jaxusv.model.vec,
    :func:`jaxusv.model.law.to_components`).  Done once, outside the loop."""
    return lw.to_components(params)


def _law(s: Settings, p: Params, t, plant: Plant) -> lw.LawOutput:
    tau_max = p.control.tau_max if p.control is not None else None
    return lw.evaluate(s.law, s.eta0_fn(), p.vessel, p.trajectory, p.region, tau_max, p.gains, t,
                       plant.eta, plant.nu, plant.theta_hat)


def _measure(s: Settings, p: Params):
    """The kp and eps the metrics' potential P and the fast-mode reference velocity use:
    the gains of a built-in law or a ``law_fn`` (the config's), the [controller] values for a user law."""
    return p.gains if s.law.origin in ("builtin", "law_fn") else p.control


def _applied(s: Settings, p: Params, plant: Plant, tau_cmd):
    """The force reaching the vessel: tau_act where a lag is configured (R14)."""
    if not s.lag:
        return tau_cmd
    return tuple(jnp.where(T > 0, a, c) for T, a, c in zip(p.time_constant, plant.tau_act, tau_cmd))


def _vector_field(s: Settings, p: Params, t, plant: Plant, tau_wave, held):
    """(d plant / dt, (tau applied, delta_eta or None))."""
    if s.sampling == "sampled":
        (tau_cmd, theta_dot), d = held, None
    else:
        out = _law(s, p, t, plant)
        tau_cmd, theta_dot, d = out.tau, out.z_dot, out.delta_eta
    tau = _applied(s, p, plant, tau_cmd)
    if s.lag:
        tau_act_dot = tuple(jnp.where(T > 0, (c - a) / jnp.where(T > 0, T, 1.0), 0.0)
                            for T, c, a in zip(p.time_constant, tau_cmd, plant.tau_act))
    else:
        tau_act_dot = ()  # no lag: no actuator state
    v, nu = p.vessel, plant.nu
    rhs = vec.sub(vec.sub(vec.add(tau, tau_wave), coriolis_times(v, nu, nu)), damping_times(v, nu, nu))
    return Plant(eta_dot(plant.eta, nu), solve_mass(v, rhs), theta_dot, tau_act_dot), (tau, d)


rk4 = RK4.step


def initial_state(s: Settings, p: Params) -> State:
    """The state at k = 0, vectors as tuples (``p`` as from :func:`_components`)."""
    z = jnp.zeros((), s.dtype)
    init = p.initial
    # States a configuration does not use are empty tuples: nothing carried through the loop.
    theta = lw.to_components(init.theta_hat)
    plant = Plant(vec.of(init.eta, 3), vec.of(init.nu, 3), theta, (z,) * 3 if s.lag else ())
    sampled = s.sampling == "sampled"
    held_theta_dot = jax.tree_util.tree_map(lambda x: jnp.zeros((), s.dtype), theta) if sampled else ()
    return State(plant, wv.initial_state(s.dtype), (z,) * 3 if sampled else (), held_theta_dot,
                 jnp.array(False), adaptive.init_stepper(s.dt, s.dtype) if s.adaptive else ())


def as_arrays(s: Settings, state: State) -> State:
    """A state with its vectors stacked: (3,), the law's state as ``Law.state`` (``(8,)`` for
    RC / NTTC) and the (3, 2) wave state (unused states as zeros)."""
    dtype = state.plant.eta[0].dtype
    lead = jnp.shape(state.plant.eta[0])
    arr = lambda x, n: vec.stack(x) if x else jnp.zeros(lead + (n,), dtype)
    like = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(lead + np.shape(x), dtype), s.law.state)
    zeros = lambda: jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, dtype), like)
    z = lambda c: lw.from_components(c, like)
    plant = Plant(arr(state.plant.eta, 3), arr(state.plant.nu, 3), z(state.plant.theta_hat),
                  arr(state.plant.tau_act, 3))
    held = z(state.held_theta_dot) if s.sampling == "sampled" else zeros()
    return State(plant, jnp.stack([vec.stack(w) for w in state.wave]), arr(state.held_tau, 3),
                 held, state.diverged, state.stepper)


def _time(s: Settings, k):
    return k.astype(s.dtype) * jnp.asarray(s.dt, s.dtype)


def _hold(s: Settings, p: Params, k, state: State) -> State:
    """Sampled mode: if k is a sampling instant, evaluate the law at ``state`` (x_k) and
    hold its outputs.  Called once per instant -- at k = 0 and at the end of step k - 1 --
    so steps and records read the same held value."""
    if s.sampling != "sampled":
        return state

    def sample(st):
        out = _law(s, p, _time(s, k), st.plant)
        return st._replace(held_tau=out.tau, held_theta_dot=out.z_dot)

    if s.period_steps == 1:
        return sample(state)
    return jax.lax.cond(k % s.period_steps == 0, sample, lambda st: st, state)


def _delta_eta(s: Settings, p: Params, t, eta):
    return rg.delta_eta(eta, s.eta0_fn()(p.trajectory, t, eta))


def _observe(s: Settings, p: Params, k, state: State):
    """(tau_k applied over step k, delta_eta_k) at the start of step k, without stepping."""
    t = _time(s, k)
    plant = state.plant
    if s.sampling == "sampled":
        return _applied(s, p, plant, state.held_tau), _delta_eta(s, p, t, plant.eta)
    out = _law(s, p, t, plant)
    return _applied(s, p, plant, out.tau), out.delta_eta


def _interval(s: Settings, p: Params, t, state: State, tau_wave, acc, differentiable: bool):
    """Continuous mode, adaptive: the hold interval [t_k, t_k + dt] in error-controlled substeps."""
    def f(tt, x):
        dx, (tau, d) = _vector_field(s, p, tt, x, tau_wave, None)
        return dx, (tau, d, rg.potential(p.region, _measure(s, p).kp, rg.scaled(p.region, d)))

    def add(a, tt, h, aux, integrals):
        return mt.accumulate_span(a, p.region, tt, h, aux[0], aux[1], *integrals)

    plant, stepper, acc, tries, aux = adaptive.interval(s.integrator.tableau, s.integrator.controller, f, add, t,
                                                        s.dt, state.plant, state.stepper, acc, differentiable,
                                                        skip=state.diverged)
    # A vmapped while loop runs until its slowest lane is done: that is what the batch pays.
    lock = jax.lax.pmax(tries, s.lane_axis) if s.lane_axis else tries
    return plant, stepper._replace(lockstep=stepper.lockstep + lock), acc, aux[:2]


def _step(s: Settings, p: Params, wave_model: wv.WaveModel, key, k, state: State, acc: mt.Accumulator,
          differentiable: bool = False):
    t = _time(s, k)
    tau_wave = wv.force(wave_model, state.wave) if s.waves else (jnp.zeros((), s.dtype),) * 3
    held = (state.held_tau, state.held_theta_dot)
    stepper = state.stepper
    if s.sampling == "continuous":  # the fast-mode criterion (R15)
        nu_re = reference_velocity(s.eta0_fn(), p.trajectory, p.region, _measure(s, p), t, state.plant.eta,
                                   state.plant.nu)
        acc = mt.observe_reference(acc, nu_re)
    if s.adaptive:
        plant, stepper, acc, (tau_k, d_k) = _interval(s, p, t, state, tau_wave, acc, differentiable)
    else:
        # Continuous mode: the first RK4 stage is the law at x_k, so it also gives tau_k.
        plant, (tau_k, d_k) = s.integrator.step(lambda tt, x: _vector_field(s, p, tt, x, tau_wave, held), t,
                                                state.plant, s.dt)
        if d_k is None:
            d_k = _delta_eta(s, p, t, state.plant.eta)
        acc = mt.accumulate(acc, p.region, _measure(s, p).kp, t, tau_k, d_k, state.diverged)

    wave = state.wave
    if s.waves:  # hold interval (k + 1) // wave_hold ends after this step: advance with its draws
        advance = lambda w: wv.step(wave_model, w, key, (k + 1) // s.wave_hold)
        if s.wave_hold == 1:
            wave = advance(wave)
        else:
            wave = jax.lax.cond((k + 1) % s.wave_hold == 0, advance, lambda w: w, wave)

    finite = [jnp.isfinite(x) for x in list(plant.eta + plant.nu) + jax.tree_util.tree_leaves(plant.theta_hat)]
    bad = ~functools.reduce(jnp.logical_and, finite) | functools.reduce(
        jnp.logical_or, [jnp.abs(x) > s.divergence_bound for x in plant.nu])
    diverged = state.diverged | bad
    # Freeze a diverged trajectory at its last good state so no NaN spreads.
    plant = jax.tree_util.tree_map(lambda new, old: jnp.where(diverged, old, new), plant, state.plant)
    new = _hold(s, p, k + 1, state._replace(plant=plant, wave=wave, diverged=diverged, stepper=stepper))
    return new, acc, (tau_k, d_k)


def _sample(s: Settings, p: Params, k, state: State, observed=None) -> Record:
    """The record at step k: ``observed`` = (tau_k, delta_eta_k) as the step computed them,
    or None to evaluate them here (the final state, which no step starts from)."""
    tau, d = _observe(s, p, k, state) if observed is None else observed
    pl = state.plant
    return Record(_time(s, k), *(vec.stack(x) for x in (pl.eta, pl.nu, tau, d)), lw.flat(pl.theta_hat, s.dtype))


def _run_steps(s, p, wave_model, key, k0, n, carry, checkpoint=False):
    """Steps k0 .. k0+n-1; the wave noise is drawn inside each step (jaxusv.model.rng).
    ``checkpoint``: rematerialise each step (and, adaptive, differentiate the bounded loop).
    Returns (carry, (tau_k0, delta_eta_k0) or None): adaptive and recording, the first
    step's observation of its start, which the record takes instead of evaluating the law
    there once more."""
    def body(c, k):
        state, acc, obs = _step(s, p, wave_model, key, k, *c, differentiable=bool(checkpoint))
        # Adaptive: the interval's first stage, a second copy of the law saved.  RK4 evaluates
        # the law four times a step anyway; writing its first stage out each step cost more.
        return (state, acc), obs if s.record and s.adaptive else None

    if checkpoint:
        body = jax.checkpoint(body)
    if n == 0:  # not traced at all: a smaller program to compile
        return carry, None
    carry, obs = jax.lax.scan(body, carry, k0 + jnp.arange(n))
    return carry, None if obs is None else jax.tree_util.tree_map(lambda v: v[0], obs)


CHECKPOINT_MODES = (False, True, "blocks", "steps")
#: The stored step carries :func:`checkpoint_for` allows before it falls back to "blocks".
STEP_CARRY_BUDGET = 512 * 2**20


def carry_bytes(s: Settings) -> int:
    """Bytes of the scan carry (state and metric accumulators) of one trajectory."""
    z = jnp.zeros((3,), s.dtype)
    init = InitialState(z, z, jax.tree_util.tree_map(lambda x: jnp.zeros(np.shape(x), s.dtype), s.law.state))
    p = Params(**{**dict.fromkeys(Params._fields), "initial": init})  # initial_state reads only p.initial
    shapes = jax.eval_shape(lambda: (initial_state(s, p), mt.init_accumulator(s.dtype)))
    return sum(int(x.size) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(shapes))


def checkpoint_for(s: Settings, batch: int, budget: int = STEP_CARRY_BUDGET) -> str:
    """Reverse-mode rematerialisation for ``batch`` trajectories of ``s``: ``"steps"``
    (one carry stored per step: one forward pass fewer) while N x batch carries fit in
    ``budget`` bytes, else ``"blocks"`` (memory ~ N / block + block)."""
    return "steps" if s.n_steps * batch * carry_bytes(s) <= budget else "blocks"


@jax.custom_jvp
def _tangent_like(tree, p):
    """``tree`` itself; differentiated with respect to ``p``, its tangent is an explicit zero
    where it would be a symbolic one.

    ``lax.scan``'s JVP and partial-evaluation rules, like its batching rule, process the body
    again until the carry leaves with a nonzero tangent are a fixed point; the initial state
    does not depend on the gains, so without this each nested scan is differentiated twice."""
    return tree


@_tangent_like.defjvp
def _tangent_like_jvp(primals, tangents):
    return primals[0], tangents[0]


def _batched_as(like, tree):
    """``tree`` with the same values, batched wherever the array ``like`` is (under ``jax.vmap``).

    ``lax.scan``'s batching rule batches its body again until the batched leaves of the
    carry are a fixed point; a carry that starts unbatched and is batched after one step (the
    plant state, once it has met the wave noise) costs a second pass at every level of the
    nested scans below (blocks, chunks, steps).  Batched like the key from the start, each
    body is batched once.  A select between two equal operands: the same bits."""
    same = like == like
    return jax.tree_util.tree_map(lambda x: jnp.where(same, x, x), tree)


def rollout(s: Settings, p: Params, key, checkpoint: bool | str = False) -> Rollout:
    """Simulate one trajectory.  ``key`` seeds the wave noise (unused without waves).

    ``checkpoint`` (reverse mode; forward results are the same):

    * ``False``: no rematerialisation -- the backward pass stores every step's
      residuals (thousands of values a step), and its reverse program is the slowest of
      the three to compile: to differentiate, pass what :func:`checkpoint_for` chooses.
    * ``True`` or ``"blocks"``: each block of ``settings.block`` steps is rematerialised
      and so is each step inside a block, so memory grows with N / block + block
      carries, not N steps of residuals.  Cost: the forward pass, the block
      again (storing its step carries), each step again (its residuals), the backward
      pass -- storing the block's residuals instead was 1.46x slower (batch 256).
    * ``"steps"``: only each step is rematerialised, the carry of every step is kept
      from the forward pass: one forward pass fewer than ``"blocks"`` (1.26x faster
      ``value_and_grad``, batch 256, 5 s) for N carries of memory
      (:func:`carry_bytes` each; :func:`checkpoint_for` chooses).
    """
    if checkpoint not in CHECKPOINT_MODES:
        raise ValueError(f"checkpoint must be one of {CHECKPOINT_MODES}, got {checkpoint!r}")
    blocks, steps = checkpoint in (True, "blocks"), bool(checkpoint)
    p = cast(p, s.dtype)
    wave_model = wv.discretise(p.waves, s.dt * s.wave_hold) if s.waves else None  # expm: not traced without waves
    p = _components(p)
    words = None if key is None else rng.key_words(key)
    carry = (_hold(s, p, jnp.asarray(0), initial_state(s, p)), mt.init_accumulator(s.dtype, timed=s.adaptive))
    if words is not None:  # the trajectory's key: batched under vmap
        carry = _batched_as(words[0], carry)
    state, acc = _tangent_like(carry, p)
    key = words if s.waves else key
    # A block of B steps is a scan over chunks of g = gcd(B, R) steps, sampled at each
    # chunk start; every (R / g)-th sample lies on the record grid k = 0, R, 2R, ...
    B, R = s.block, s.record_every
    g = math.gcd(B, R) if s.record else B
    n_blocks = s.n_steps // B
    n_chunks, tail = divmod(s.n_steps - n_blocks * B, g)

    def chunk(c, k0):
        out, obs = _run_steps(s, p, wave_model, key, k0, g, c, checkpoint=steps)
        return out, _sample(s, p, k0, c[0], obs) if s.record else None

    def block(c, b):
        return jax.lax.scan(chunk, c, b * B + g * jnp.arange(B // g))

    if blocks:
        block = jax.checkpoint(block)
    # Scans of no steps are left out (not traced: a smaller program).
    carry, recs = (state, acc), []
    if n_blocks:
        carry, rb = jax.lax.scan(block, carry, jnp.arange(n_blocks))
        flat = lambda r: r.reshape((r.shape[0] * r.shape[1],) + r.shape[2:])  # explicit: a stateless law records (n, 0)
        recs.append(jax.tree_util.tree_map(flat, rb))
    if n_chunks:
        carry, rc = jax.lax.scan(chunk, carry, n_blocks * B + g * jnp.arange(n_chunks))
        recs.append(rc)
    (state, acc), _ = _run_steps(s, p, wave_model, key, s.n_steps - tail, tail, carry, checkpoint=steps)

    record = None
    if s.record:
        # The last sample is the final state x_N; it stands for k = (N // R) R (= N when R divides N).
        last = _sample(s, p, jnp.asarray((s.n_samples - 1) * R), state)
        grid = [jax.tree_util.tree_map(lambda *r: jnp.concatenate(r)[:: R // g][: s.n_samples - 1], *recs)] if recs else []
        record = jax.tree_util.tree_map(lambda *r: jnp.concatenate(r), *grid, jax.tree_util.tree_map(lambda b: b[None], last))
    t_N = _time(s, jnp.asarray(s.n_steps))
    d_N = _delta_eta(s, p, t_N, state.plant.eta)
    if s.adaptive:
        st = state.stepper
        metrics = mt.finalise(acc, s.t_final, s.t_final, state.plant.eta, d_N, state.diverged,
                              (st.accepted, st.rejected, st.capped))
    else:
        metrics = mt.finalise(acc, s.n_steps, s.t_final, state.plant.eta, d_N, state.diverged)
    if s.sampling != "continuous":  # not tracked: the held law has no fast mode
        metrics = metrics._replace(max_nu_re=jnp.asarray(jnp.nan, s.dtype))
    return Rollout(metrics, record, as_arrays(s, state))
