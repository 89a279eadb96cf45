"""Batched rollouts: vmaps stacked outside the pure single-trajectory rollout.

A batch of parameter sets is the same :class:`~jaxusv.sim.rollout.Params` pytree
with a leading axis on the batched leaves, plus an ``in_axes`` pytree of the same
structure saying which leaves carry it (``0``) and which are shared (``None``),
as in brax's DomainRandomizationVmapWrapper.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as PS

from .rollout import Params, Rollout, Settings, rollout


def shared_axes(params: Params):
    """An ``in_axes`` pytree with every leaf shared (None)."""
    return jax.tree_util.tree_map(lambda _: None, params)


def stack(params_list) -> Params:
    """Stack a list of Params into one with a leading axis on every leaf."""
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *params_list)


def batch_axes(params: Params, batched_leaves) -> Params:
    """``in_axes`` with 0 on the leaves whose path (e.g. ``"gains.beta"``) is in ``batched_leaves``."""
    def axis(path, _):
        name = ".".join(str(getattr(k, "name", getattr(k, "key", k))) for k in path)
        return 0 if name in batched_leaves or any(name.startswith(b + ".") for b in batched_leaves) else None
    return jax.tree_util.tree_map_with_path(axis, params)


def batched_rollout(settings: Settings, in_axes, checkpoint: bool = False):
    """f(params, keys) -> Rollout with a leading batch axis; keys (n,) are per trajectory."""
    return jax.vmap(lambda p, k: rollout(settings, p, k, checkpoint=checkpoint), in_axes=(in_axes, 0))


#: Most trajectories a device runs side by side in :func:`run_batch`: its share of the batch
#: runs as a sequence of blocks of at most this many vmapped trajectories, each block its
#: whole rollout.  A narrow block keeps the step's working set in the core's caches, and
#: its step loop, under ``jaxusv.xla_flags.SMALL_LOOP_BYTES``, compiles into one kernel
#: (docs/development/performance.md); results per trajectory do not depend on it.
LANE = 128
#: Block widths are rounded to multiples of this (from ``lane`` >= it): float64 blocks of
#: such widths give the same bits as one vmap of the whole batch (a multiple of it too).
VECTOR = 8


def run_batch(settings: Settings, in_axes, params: Params, keys, lane: int | None = LANE) -> Rollout:
    """Jitted one-level batch: trajectory i uses the i-th slice of batched leaves and keys[i].

    With ``keys`` sharded along the batch (:func:`shard`), each device runs its slice;
    a device's slice runs in blocks of at most ``lane`` trajectories, one after another
    (balanced, widths a multiple of :data:`VECTOR`, the last block padded by repeating
    its final trajectory); ``lane=None`` vmaps the
    whole slice at once.  ``in_axes`` is static, held as (treedef, leaves): a law's params
    may be a dict."""
    return _run_batch(settings, *_static_axes(in_axes), _lane(lane), *_mesh_of(keys), params, keys)


def _lane(lane) -> int | None:
    if lane is not None and (isinstance(lane, bool) or int(lane) != lane or lane < 1):
        raise ValueError(f"run_batch: lane must be an integer >= 1 or None, got {lane!r}")
    return None if lane is None else int(lane)


def _static_axes(in_axes) -> tuple:
    leaves, treedef = jax.tree_util.tree_flatten(in_axes, is_leaf=lambda x: x is None)
    return treedef, tuple(leaves)


def _mesh_of(keys) -> tuple:
    """(mesh, axis name) when ``keys`` are split along the batch over several devices, else (None, None)."""
    sh = getattr(keys, "sharding", None)  # None on a tracer: the caller's jit places the batch
    if isinstance(sh, NamedSharding) and len(sh.device_set) > 1 and len(sh.spec) and sh.spec[0] is not None:
        return sh.mesh, sh.spec[0]
    return None, None


def blocked_rollout(settings: Settings, treedef, leaves: tuple, lane: int | None, params: Params, keys) -> Rollout:
    """The batch of ``keys`` as ``lax.map`` over blocks of at most ``lane`` vmapped trajectories."""
    in_axes = jax.tree_util.tree_unflatten(treedef, leaves)
    f = batched_rollout(settings, in_axes)
    n = keys.shape[0]
    if lane is None or n <= lane:
        return f(params, keys)
    if lane >= VECTOR:
        lane -= lane % VECTOR
    m = -(-n // lane)
    w = -(-n // m)
    if lane >= VECTOR:
        w = -(-w // VECTOR) * VECTOR
        m = -(-n // w)
    rows = np.minimum(np.arange(m * w), n - 1)  # the last block padded with trajectory n-1

    def blocks(a):
        return a[rows].reshape((m, w) + a.shape[1:])

    flat = treedef.flatten_up_to(params)
    batched = [blocks(a) for a, ax in zip(flat, leaves) if ax is not None]

    def block(xs):
        part, k = xs
        it = iter(part)
        return f(jax.tree_util.tree_unflatten(treedef, [next(it) if ax is not None else a
                                                         for a, ax in zip(flat, leaves)]), k)

    out = jax.lax.map(block, (batched, blocks(keys)))
    return jax.tree_util.tree_map(lambda a: a.reshape((m * w,) + a.shape[2:])[:n], out)


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4, 5))
def _run_batch(settings: Settings, treedef, leaves: tuple, lane, mesh, axis, params: Params, keys) -> Rollout:
    if mesh is None:  # one device (or the caller's jit places the batch)
        return blocked_rollout(settings, treedef, leaves, lane, params, keys)
    if lane is None or keys.shape[0] // mesh.shape[axis] <= lane:
        # one vmap of the whole batch, split over the devices by the sharding of its inputs
        return blocked_rollout(settings, treedef, leaves, None, params, keys)
    specs = jax.tree_util.tree_unflatten(treedef, [PS() if ax is None else PS(axis) for ax in leaves])
    local = functools.partial(blocked_rollout, settings, treedef, leaves, lane)
    return jax.shard_map(local, mesh=mesh, in_specs=(specs, PS(axis)), out_specs=PS(axis), check_vma=False)(params, keys)


def _lower(settings, in_axes, params, keys, lane: int | None = LANE):
    return _run_batch.lower(settings, *_static_axes(in_axes), _lane(lane), *_mesh_of(keys), params, keys)


run_batch.lower = _lower


def keys_for(seed: int, indices) -> jnp.ndarray:
    """Per-trajectory keys fold_in(key(seed), i) for global indices ``indices``."""
    base = jax.random.key(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(indices))


def devices_for(n: int, devices=None) -> list:
    """The most local devices (a prefix of ``devices``) whose count divides ``n``."""
    devices = list(jax.local_devices() if devices is None else devices)
    while n % len(devices):
        devices = devices[:-1]
    return devices


def shard(params: Params, keys, devices=None):
    """``params`` replicated and ``keys`` split along the batch over :func:`devices_for`:
    :func:`run_batch` (or any jit of a batched rollout) then runs one slice per device,
    in parallel -- on CPU one device per core (``jaxusv.xla_flags.use_all_cores``)."""
    mesh = Mesh(np.array(devices_for(len(keys), devices)), ("batch",))
    return (jax.device_put(params, NamedSharding(mesh, PS())),
            jax.device_put(keys, NamedSharding(mesh, PS("batch"))))
