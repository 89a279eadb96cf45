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


def run_batch(settings: Settings, in_axes, params: Params, keys) -> Rollout:
    """Jitted one-level batch: trajectory i uses the i-th slice of batched leaves and keys[i].
    ``in_axes`` is static, held as (treedef, leaves): a law's params may be a dict."""
    return _run_batch(settings, *_static_axes(in_axes), params, keys)


def _static_axes(in_axes) -> tuple:
    leaves, treedef = jax.tree_util.tree_flatten(in_axes, is_leaf=lambda x: x is None)
    return treedef, tuple(leaves)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _run_batch(settings: Settings, treedef, leaves: tuple, params: Params, keys) -> Rollout:
    return batched_rollout(settings, jax.tree_util.tree_unflatten(treedef, leaves))(params, keys)


run_batch.lower = lambda settings, in_axes, params, keys: _run_batch.lower(settings, *_static_axes(in_axes), params, keys)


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
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as PS

    mesh = Mesh(np.array(devices_for(len(keys), devices)), ("batch",))
    return (jax.device_put(params, NamedSharding(mesh, PS())),
            jax.device_put(keys, NamedSharding(mesh, PS("batch"))))
