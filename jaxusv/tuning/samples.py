"""Samples: wave keys and perturbed vessels, drawn with :mod:`jaxusv.montecarlo`'s conventions,
so a sample is the Monte Carlo trajectory of the same seed, wave index and perturbation index.

Training sample ``b`` of iteration ``it`` is index ``it * B + b``; random search uses
``SEARCH_OFFSET + j``; the held-out evaluation ``HELD_OUT_OFFSET + j`` -- disjoint.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model import vessel as vs
from ..sim.batch import keys_for
from ..sim.rollout import Params

#: Sample-index offsets of the random-search and held-out streams (training uses [0, SEARCH_OFFSET)).
SEARCH_OFFSET = 2**29
#: Sample-index offset of the start screen (``tuning.screen``), inside the random-search range, disjoint from it.
SCREEN_OFFSET = 2**29 + 2**28
HELD_OUT_OFFSET = 2**30


def _spreads(spread: float) -> np.ndarray:
    out = np.zeros((1, len(vs.COEFFICIENTS)))
    out[0, [vs.COEFFICIENTS.index(n) for n in vs.HYDRODYNAMIC]] = spread
    return out


@jax.jit
def _vessels(nominal: Params, spreads, seed, idx) -> vs.VesselParams:
    try:
        from .. import montecarlo as mc
    except ImportError:  # pragma: no cover - the Monte Carlo engine ships with the package
        mc = None
    if mc is not None and hasattr(mc, "trajectory_inputs"):
        tab = mc.Tables(nominal, jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], nominal.gains),
                        spreads, jnp.zeros(3))
        fn = lambda i: mc.trajectory_inputs(tab, i, (1, 1, 2**31 - 1, 1), seed, "uniform", False, False)[0]
    else:  # the same formula as jaxusv.montecarlo.trajectory_inputs
        def fn(i):
            k = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), 2**31 - 1), i)
            u = jax.random.uniform(jax.random.split(k)[0], (len(vs.COEFFICIENTS),), jnp.float64, -1.0, 1.0)
            factor = 1.0 + spreads[0] * u
            return vs.VesselParams(*(c * factor[j] for j, c in enumerate(nominal.vessel)))
    return jax.vmap(fn)(idx)


def perturbed_vessels(nominal: Params, seed: int, indices, spread: float) -> vs.VesselParams:
    """Vessels with (n,) leaves: c_j (1 + spread u_j), u ~ U[-1, 1] on the hydrodynamic coefficients
    (vessel.HYDRODYNAMIC), drawn as Monte Carlo perturbation ``p = index`` of ``seed`` (jaxusv.montecarlo)."""
    idx = jnp.asarray(np.asarray(indices, np.int64).astype(np.int32))
    # the seed as the Monte Carlo engine takes it (jax.random.key of an int64); int32 while it fits, the same key
    seed = jnp.asarray(seed, jnp.int32 if seed < 2**31 else jnp.int64)
    out = _vessels(nominal, jnp.asarray(_spreads(spread)), seed, idx)
    return jax.tree_util.tree_map(np.asarray, out)


class Samples(NamedTuple):
    vessels: vs.VesselParams  # (n,) leaves
    keys: Any                 # (n,) wave keys


def samples(nominal: Params, seed: int, indices, spread: float) -> Samples:
    idx = np.asarray(indices, np.int64)
    return Samples(perturbed_vessels(nominal, seed, idx, spread), keys_for(seed, idx.astype(np.int32)))
