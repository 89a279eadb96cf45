"""Reference trajectory of the moving region's centre, eta0(t, eta) (docs/MODEL.md §3).

A trajectory is a pure function ``eta0(params, t, eta) -> (3,)``: the centre
[x0, y0, psi0] at time ``t`` (the built-in ones return the tuple (x0, y0, psi0), see
:mod:`jaxusv.model.vec`; a user's function gets ``eta`` as a (3,) array and may return
any sequence of 3 scalars).  It may depend on the ship's pose ``eta`` (the
line-of-sight yaw does).  Its time derivatives are taken by forward-mode
differentiation along the flow (see :mod:`jaxusv.model.control`), so any smooth JAX
function of ``(t, eta)`` works; pass your own with
``Settings(trajectory_fn=my_fn)`` or ``jaxusv.simulate(cfg, trajectory_fn=my_fn)``.
``my_fn`` receives the :class:`TrajectoryParams` of the config as first argument.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from . import vec
from .elementary import atan2, sincos

#: Lower bound on the squared ship-to-centre distance in the derivative of the
#: LOS angle (m^2).  Keeps d(psi0)/dt finite when the ship sits on the centre.
LOS_MIN_DISTANCE_SQ = 1e-9

KINDS = ("paper", "line")
CURVE_YAWS = ("tangent", "printed")


class TrajectoryParams(NamedTuple):
    speed: float        # m/s, x0 = speed * t
    amplitude: float    # K_r, m
    frequency: float    # w, rad/s
    phase_time: float   # s, y0 = K_r sin(w (t - phase_time)) (R3: 80 as printed)
    t_switch: float     # s, line before, sinusoid after


@jax.custom_jvp
def los_angle(dy, dx):
    """atan2(dy, dx) whose derivative guards the squared distance (docs/MODEL.md §3)."""
    return atan2(dy, dx)


@los_angle.defjvp
def _los_angle_jvp(primals, tangents):
    dy, dx = primals
    ddy, ddx = tangents
    d2 = jnp.maximum(dx * dx + dy * dy, LOS_MIN_DISTANCE_SQ)
    return los_angle(dy, dx), (dx * ddy - dy * ddx) / d2


def _los(x0, y0, eta):
    return los_angle(y0 - eta[1], x0 - eta[0])


def line(p: TrajectoryParams, t, eta):
    """Straight line along x at ``speed``, LOS yaw throughout."""
    x0 = p.speed * t
    y0 = jnp.zeros_like(x0)
    return (x0, y0, _los(x0, y0, eta))


def paper(p: TrajectoryParams, t, eta, curve_yaw: str = "tangent"):
    """Section 4 of the paper: line with LOS yaw, then a sinusoid after ``t_switch``.

    ``curve_yaw`` (R4): ``"tangent"`` uses atan2(dy0/dt, dx0/dt); ``"printed"``
    uses the paper's formula w K_r cos(w (t - phase_time)) (which is dy0/dt).
    """
    on_curve = t > p.t_switch
    x0 = p.speed * t
    phase = p.frequency * (t - p.phase_time)
    sin_phase, cos_phase = sincos(phase)
    y0 = jnp.where(on_curve, p.amplitude * sin_phase, 0.0)
    y0_dot = p.amplitude * p.frequency * cos_phase
    if curve_yaw == "tangent":
        psi_curve = atan2(y0_dot, p.speed * jnp.ones_like(t))
    else:
        psi_curve = y0_dot
    psi0 = jnp.where(on_curve, psi_curve, _los(x0, y0, eta))
    return (x0, y0, psi0)


def check_user(fn: Callable, params: TrajectoryParams, dtype) -> None:
    """Refuse a user ``eta0(params, t, eta)`` that does not return 3 floating-point scalars,
    with a message that says what it returned (checked once, by abstract evaluation)."""
    t = jax.ShapeDtypeStruct((), dtype)
    eta = jax.ShapeDtypeStruct((3,), dtype)
    p = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((), dtype), params)
    try:
        out = jax.eval_shape(fn, p, t, eta)
    except Exception as e:  # the user's code: say where it failed, keep JAX's reason
        raise TypeError(f"trajectory_fn: calling it as fn(TrajectoryParams, t: () {jnp.dtype(dtype).name}, "
                        f"eta: (3,) {jnp.dtype(dtype).name}) failed: {type(e).__name__}: {e}") from e
    leaves = jax.tree_util.tree_leaves(out)
    if len(leaves) == 1 and leaves[0].shape == (3,):
        shapes_ok, kinds = True, {leaves[0].dtype}
    else:
        shapes_ok = len(leaves) == 3 and all(x.shape == () for x in leaves)
        kinds = {x.dtype for x in leaves}
    if not shapes_ok:
        got = ", ".join(f"{x.shape} {x.dtype}" for x in leaves) or "nothing"
        raise TypeError(f"trajectory_fn: must return (x0, y0, psi0) as a (3,) array or 3 scalars, got {got}")
    if not all(jnp.issubdtype(k, jnp.floating) for k in kinds):
        raise TypeError(f"trajectory_fn: must return floating-point values, got {sorted(map(str, kinds))} "
                        f"(write 0.0, not 0, or cast with jnp.asarray(..., float))")


def resolve(kind: str, curve_yaw: str = "tangent", fn: Callable | None = None):
    """The eta0(params, t, eta) function for a trajectory kind (or a user's ``fn``)."""
    if fn is not None:
        return lambda p, t, eta: vec.of(fn(p, t, vec.stack(eta)), 3)
    if kind == "line":
        return line
    if kind == "paper":
        return lambda p, t, eta: paper(p, t, eta, curve_yaw)
    raise ValueError(f"unknown trajectory kind {kind!r}; allowed: {KINDS}")
