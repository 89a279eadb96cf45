"""A control law as a value: :class:`Law` = a pure function with its parameter and state pytrees.

``fn(params, ctx, t, eta, nu, z) -> (tau, z_dot)``: ``params`` the law's parameters (a pytree
whose top-level entries are named: a dict or a NamedTuple), ``ctx`` a :class:`LawContext`
(the run's vessel, trajectory, region, the region centre ``ctx.eta0(t, eta)`` and the
saturation ``ctx.tau_max``), ``t`` () s, ``eta`` (3,) [x, y, psi], ``nu`` (3,) [u, v, r],
``z`` the law's own state (any pytree of float arrays, or None); it returns the commanded
input ``tau`` (3,) [N, N, N m] and ``z_dot``, the rate of ``z`` with the same structure.
RC and NTTC are two such values (:data:`jaxusv.laws.RC`, :data:`jaxusv.laws.NTTC`).

Inside the rollout every vector leaf is a tuple of scalar components (:mod:`jaxusv.model.vec`);
:func:`to_components` / :func:`from_components` convert a law's params and state, and
:func:`evaluate` calls a law in that layout.  The built-in laws carry a ``kernel`` written
in that layout directly; a user law's ``fn`` sees arrays.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import re
import types
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import region as rg
from . import vec
from .region import RegionParams
from .trajectory import TrajectoryParams
from .vessel import VesselParams


class LawContext(NamedTuple):
    """What a law sees besides its params and the state: the run's numbers (batched or
    differentiated with the rollout), vectors as arrays.  ``eta0(t, eta (3,)) -> (3,)`` is the
    region centre [x0, y0, psi0] of the run's trajectory (docs/MODEL.md §3; the LOS yaw depends
    on ``eta``); ``tau_max`` (3,) the saturation [N, N, N m] of ``controller.tau_max``.
    ``gains``: the config's [controller] gains, given to a ``law_fn`` (None for a :class:`Law`)."""

    vessel: VesselParams        # 23 scalars (docs/MODEL.md §1)
    trajectory: TrajectoryParams
    region: RegionParams        # radius, yaw_bound, scaling (3,)
    eta0: Callable              # eta0(t, eta (3,)) -> (3,)
    tau_max: jnp.ndarray        # (3,)
    gains: Any = None


class ControllerParams(NamedTuple):
    """The ``[controller]`` values every law runs under (leaves of ``Params.control``):
    ``tau_max`` is ``ctx.tau_max``; a user law's metrics take the region potential P from
    ``kp`` (docs/MODEL.md §10) and its fast-mode diagnostic the reference velocity of
    Eq. 12 from ``kp`` and ``eps`` (RC and NTTC use their own gains for both)."""

    kp: jnp.ndarray       # (3,)
    eps: jnp.ndarray      # ()
    tau_max: jnp.ndarray  # (3,) [N, N, N m], R10


class LawOutput(NamedTuple):
    tau: tuple            # (3) commanded input
    z_dot: Any            # the state's rate, in the state's layout
    delta_eta: tuple      # (3) eta - eta0, yaw wrapped


class LawError(ValueError):
    """A law, its params or its state that the rollout cannot run (one line, naming the law)."""


def _named(params) -> tuple:
    if isinstance(params, dict):
        return tuple(params)
    if isinstance(params, tuple) and hasattr(params, "_fields"):
        return tuple(params._fields)
    return None


def _as_float(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), tree)


def structure(tree) -> tuple:
    """(treedef, leaf shapes): what a pytree's layout in the compiled program depends on."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple(tuple(np.shape(x)) for x in leaves)


@dataclasses.dataclass(frozen=True, eq=False)
class Law:
    """A control law: ``fn(params, ctx, t, eta, nu, z) -> (tau, z_dot)`` (see the module docstring).

    ``params``: the default parameters, a dict or NamedTuple of float arrays (top-level names
    are what ``[controller.params]``, ``[montecarlo] gains`` / ``[montecarlo.grid]`` and tuning
    refer to); ``state``: the initial state ``z`` (any pytree of float arrays, or None).
    ``origin``: ``"builtin"``, ``"module:attribute"`` (named in a config) or ``"python"``.

    How it runs: the rollout's :class:`~jaxusv.sim.rollout.Params` holds the params as
    ``Params.gains`` (same structure as ``law.params``, every leaf traced: batched with
    ``vmap``, differentiated with ``grad``) and the initial state as
    ``Params.initial.theta_hat``; :class:`~jaxusv.sim.rollout.Settings` holds the law itself,
    static.  Two laws are equal (one compiled program) when their name, origin, function and
    the structure and shapes of their params and state are; the parameter *values* do not
    enter, so :meth:`with_params` gives a law that reuses the compiled program.  To read or
    replace one named parameter inside a traced ``Params``: :func:`get_param` /
    :func:`set_param` on ``params.gains`` (``p._replace(gains=set_param(p.gains, "kd", x))``);
    :attr:`param_names` lists the names (a dict's in sorted order, as JAX flattens it; a
    NamedTuple's in field order), :func:`checked_param` converts and checks a value for one.
    """

    name: str
    fn: Callable
    params: Any
    state: Any = None
    origin: str = "python"
    kernel: Optional[Callable] = dataclasses.field(default=None, repr=False)  # built-in: tuple layout

    def __post_init__(self):
        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", self.name):
            raise LawError(f"Law: name must be a non-empty string of letters, digits, '_', '.', '-' "
                           f"(it names files), got {self.name!r}")
        if not callable(self.fn):
            raise LawError(f"law {self.name!r}: fn must be callable, got {type(self.fn).__name__}")
        if _named(self.params) is None:
            raise LawError(f"law {self.name!r}: params must be a dict or a NamedTuple of named entries, "
                           f"got {type(self.params).__name__}")
        if isinstance(self.params, dict) and not all(isinstance(k, str) for k in self.params):
            raise LawError(f"law {self.name!r}: params names must be strings, got {list(self.params)}")
        for what in ("params", "state"):
            try:
                tree = _as_float(getattr(self, what))
            except (TypeError, ValueError) as e:
                raise LawError(f"law {self.name!r}: {what} must hold numbers, got {getattr(self, what)!r} ({e})") from None
            object.__setattr__(self, what, tree)
        key = (self.name, self.origin, self.fn, self.kernel, structure(self.params), structure(self.state))
        object.__setattr__(self, "_identity", key)

    # -- identity: what the compiled program depends on ------------------------------------
    def _key(self):
        return self._identity

    def __eq__(self, other):
        return isinstance(other, Law) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    # -- parameters by name -----------------------------------------------------------------
    @property
    def param_names(self) -> tuple:
        return _named(self.params)

    @property
    def builtin(self) -> bool:
        return self.origin == "builtin"

    def with_params(self, values=None, **kw) -> "Law":
        """The same law with some params replaced by name; shapes are checked against the
        current ones (:class:`LawError` names the param)."""
        values = {**(values or {}), **kw}
        params = self.params
        for name, value in values.items():
            params = set_param(params, name, checked_param(self, name, value))
        return dataclasses.replace(self, params=params)

    def with_state(self, state) -> "Law":
        """The same law with another initial state of the same structure and shapes."""
        state = _as_float(state)
        if structure(state) != structure(self.state):
            raise LawError(f"law {self.name!r}: the state must have the structure and shapes of "
                           f"{structure(self.state)}, got {structure(state)}")
        return dataclasses.replace(self, state=state)

    @property
    def state_size(self) -> int:
        """Scalars in the state (the width of its recorded series)."""
        return sum(int(np.size(x)) for x in jax.tree_util.tree_leaves(self.state))


def get_param(params, name: str):
    """The entry ``name`` of a params pytree (dict or NamedTuple)."""
    return params[name] if isinstance(params, dict) else getattr(params, name)


def set_param(params, name: str, value):
    """``params`` with entry ``name`` replaced (works on traced pytrees)."""
    if isinstance(params, dict):
        return {**params, name: value}
    return params._replace(**{name: value})


def checked_param(law: Law, name: str, value) -> np.ndarray:
    """``value`` as the float64 array param ``name`` of ``law`` takes, or :class:`LawError`."""
    if name not in law.param_names:
        raise LawError(f"law {law.name!r} has no param {name!r}; its params: {', '.join(law.param_names)}")
    like = get_param(law.params, name)
    try:
        v = jax.tree_util.tree_map(lambda _, x: np.asarray(x, np.float64), like, value)
    except (TypeError, ValueError) as e:
        raise LawError(f"law {law.name!r}: param {name!r} must have the structure and shape of its default "
                       f"({structure(like)[1]}), got {value!r}") from None
    if structure(v) != structure(like) or not all(np.isfinite(x).all() for x in jax.tree_util.tree_leaves(v)):
        shapes = lambda t: ", ".join(map(str, structure(t)[1]))
        got = shapes(v) if structure(v)[0] == structure(like)[0] else repr(value)
        raise LawError(f"law {law.name!r}: param {name!r} must be finite numbers of shape {shapes(like)}, got {got}")
    return v


# --------------------------------------------------------------------------- layout in the scan

def to_components(tree):
    """Every array leaf of rank >= 1 as a tuple of its scalars (row-major), the rollout's layout."""
    def split(x):
        if jnp.ndim(x) == 1:
            return tuple(x[i] for i in range(x.shape[0]))
        if jnp.ndim(x) > 1:
            x = jnp.ravel(x)
            return tuple(x[i] for i in range(x.shape[0]))
        return x
    return jax.tree_util.tree_map(split, tree)


def from_components(comp, like):
    """The inverse of :func:`to_components` for a tree shaped like ``like`` (arrays or shape structs)."""
    return jax.tree_util.tree_map(
        lambda l, c: jnp.reshape(vec.stack(c), jnp.shape(l)) if len(jnp.shape(l)) >= 1 else c, like, comp)


def flat(comp, dtype) -> jnp.ndarray:
    """A state in the rollout's layout as one (n,) array (its scalars in leaf order)."""
    leaves = jax.tree_util.tree_leaves(comp)
    return vec.stack(leaves) if leaves else jnp.zeros((0,), dtype)


def _arrays(tree):
    """Every tuple-of-components leaf of a NamedTuple of the rollout's params as one array."""
    return jax.tree_util.tree_map(lambda x: vec.stack(x) if type(x) is tuple else x, tree,
                                  is_leaf=lambda x: type(x) is tuple)


def context(eta0_fn: Callable, vessel, traj, region, tau_max, gains=None) -> LawContext:
    """The :class:`LawContext` of the rollout's params (components) for a user law."""
    eta0 = lambda t_, e_: vec.stack(vec.of(eta0_fn(traj, t_, vec.of(e_, 3)), 3))
    return LawContext(_arrays(vessel), _arrays(traj), _arrays(region), eta0, _arrays(tau_max), gains)


def evaluate(law: Law, eta0_fn: Callable, vessel, traj, region, tau_max, params, t, eta, nu, z) -> LawOutput:
    """The law at one instant, everything in the rollout's layout (tuples of components):
    ``params`` and ``z`` as :func:`to_components` of the law's params and state."""
    if law.kernel is not None:
        return LawOutput(*law.kernel(eta0_fn, vessel, traj, region, params, t, eta, nu, z))
    eta = vec.of(eta, 3)
    dtype = jnp.result_type(eta[0])
    ctx = context(eta0_fn, vessel, traj, region, tau_max)
    tau, z_dot = law.fn(from_components(params, law.params), ctx, t, vec.stack(eta), vec.stack(vec.of(nu, 3)),
                        from_components(z, law.state))
    tau = jnp.asarray(tau, dtype)
    z_dot = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), z_dot)
    return LawOutput(vec.of(tau, 3), to_components(z_dot), rg.delta_eta(eta, eta0_fn(traj, t, eta)))


# --------------------------------------------------------------------------- checked once

def _describe(x) -> str:
    leaves = jax.tree_util.tree_leaves(x)
    return ", ".join(f"{tuple(l.shape)} {l.dtype}" for l in leaves) or "nothing"


def check(law: Law, eta0_fn: Callable, vessel, traj, region, tau_max, params, state, dtype) -> None:
    """Refuse, in one line naming the law, a ``fn`` that fails on the run's shapes or does not
    return ``(tau (3,), z_dot)`` with ``z_dot`` of the state's structure and shapes, floats
    (abstract evaluation: nothing runs).  The other arguments: the run's values (any leaves)."""
    if law.kernel is not None:
        return
    spec = lambda x: jax.ShapeDtypeStruct(jnp.shape(x), dtype)
    t, e3 = jax.ShapeDtypeStruct((), dtype), jax.ShapeDtypeStruct((3,), dtype)
    args = jax.tree_util.tree_map(spec, (vessel, traj, region, tau_max, params, state))
    name = jnp.dtype(dtype).name

    def call(vessel, traj, region, tau_max, params, state, t, eta, nu):
        eta0 = lambda t_, e_: vec.stack(vec.of(eta0_fn(traj, t_, vec.of(e_, 3)), 3))
        return law.fn(params, LawContext(vessel, traj, region, eta0, tau_max), t, eta, nu, state)

    where = f"law {law.name!r}"
    try:
        out = jax.eval_shape(call, *args, t, e3, e3)
    except Exception as e:  # the user's code: say where it failed, keep JAX's reason
        raise LawError(f"{where}: calling fn(params, ctx, t: () {name}, eta: (3,) {name}, nu: (3,) {name}, z) "
                       f"failed: {type(e).__name__}: {e}".replace("\n", " ")) from e
    if not (isinstance(out, (tuple, list)) and len(out) == 2):
        raise LawError(f"{where}: fn must return a pair (tau (3,), z_dot), got {_describe(out)}")
    tau, z_dot = out
    try:
        tau = jax.eval_shape(jnp.asarray, tau)
    except Exception:
        raise LawError(f"{where}: tau must be a (3,) array, got {_describe(tau)}") from None
    if tau.shape != (3,) or not jnp.issubdtype(tau.dtype, jnp.floating):
        raise LawError(f"{where}: tau must be a (3,) float array, got {_describe(tau)}")
    want = jax.tree_util.tree_structure(law.state)
    got = jax.tree_util.tree_structure(z_dot)
    if got != want:
        raise LawError(f"{where}: z_dot must have the structure of the state {want}, got {got}")
    for a, b in zip(jax.tree_util.tree_leaves(z_dot), jax.tree_util.tree_leaves(law.state)):
        if tuple(a.shape) != tuple(np.shape(b)) or not jnp.issubdtype(a.dtype, jnp.floating):
            raise LawError(f"{where}: z_dot must have the state's shapes ({_describe(law.state)}) as floats, "
                           f"got {_describe(z_dot)}")



# --------------------------------------------------------------------------- identity of a run's law

def _digest_value(v, h, seen) -> None:
    if isinstance(v, (bool, int, float, complex, str, bytes, type(None))):
        h.update(repr(v).encode())
    elif isinstance(v, (np.ndarray, np.generic, jax.Array)):
        a = np.asarray(v)
        h.update(f"{a.dtype}{a.shape}".encode() + a.tobytes())
    elif isinstance(v, (tuple, list)):
        h.update(f"{type(v).__name__}{len(v)}".encode())
        for x in v:
            _digest_value(x, h, seen)
    elif isinstance(v, dict):
        for k in sorted(v, key=repr):
            h.update(repr(k).encode())
            _digest_value(v[k], h, seen)
    elif isinstance(v, Law):
        _digest_value((v.name, v.origin, v.params, v.state), h, seen)
        _digest_code(v.fn, h, seen)
    elif callable(v):
        _digest_code(v, h, seen)
    else:
        h.update(type(v).__qualname__.encode())


def _digest_code(fn, h, seen) -> None:
    """The code of ``fn``: its bytecode and constants (nested code too), its closure's values and
    the numbers, arrays and functions of its own module it refers to by global name."""
    if id(fn) in seen:
        return
    seen.add(id(fn))
    if isinstance(fn, functools.partial):
        _digest_code(fn.func, h, seen)
        _digest_value((fn.args, fn.keywords), h, seen)
        return
    fn = getattr(fn, "__func__", fn)
    code = getattr(fn, "__code__", None)
    if code is None:  # a builtin or a callable object: its type's name
        h.update(f"{getattr(fn, '__module__', '')}.{getattr(fn, '__qualname__', type(fn).__qualname__)}".encode())
        return
    names = []

    def walk(c):
        h.update(c.co_code)
        names.extend(c.co_names)
        for k in c.co_consts:
            walk(k) if isinstance(k, types.CodeType) else _digest_value(k, h, seen)
    walk(code)
    for cell in fn.__closure__ or ():
        try:
            _digest_value(cell.cell_contents, h, seen)
        except ValueError:  # an empty cell
            pass
    module = getattr(fn, "__module__", None)
    for name in names:
        g = fn.__globals__.get(name)
        if isinstance(g, (bool, int, float, complex, np.ndarray, np.generic, jax.Array)):
            h.update(name.encode())
            _digest_value(g, h, seen)
        elif isinstance(g, types.FunctionType) and g.__module__ == module:
            h.update(name.encode())
            _digest_code(g, h, seen)
    if hasattr(fn, "law_fn"):  # a wrapped law_fn (jaxusv.laws.from_law_fn)
        _digest_code(fn.law_fn, h, seen)


def fingerprint(law: Law) -> dict:
    """What identifies a run's law for a resumed run: its name and origin, a digest of its code
    (:func:`_digest_code`), of its params and of its initial state."""
    out = {"name": law.name, "origin": law.origin}
    for what, obj, fn in (("code", law.fn, _digest_code), ("params", law.params, _digest_value),
                          ("state", law.state, _digest_value)):
        h = hashlib.sha256()
        fn(obj, h, set())
        out[what] = h.hexdigest()[:16]
    return out
