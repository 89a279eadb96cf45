"""Tuning checkpoints: the coordinate pytree, the optax state, the iteration and the history,
written atomically to one ``.npz`` (format 2: coordinates stored per gain, ``z.<name>``).

A checkpoint belongs to one config: only ``tuning.iterations`` and ``tuning.checkpoint_every``
may change on resume.  Format-1 checkpoints (one flat ``z`` vector) are refused with a message.
"""
from __future__ import annotations

import json
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

from .. import io
from ..config import Config, ConfigError
from ..model.control import Gains
from .space import coordinates, free_names

FORMAT = 2
#: Keys that may change between a checkpoint and its resume.
RESUMABLE = ("iterations", "checkpoint_every", "max_steps")


def fingerprint(cfg: Config) -> str:
    d = cfg.to_dict()
    for key in RESUMABLE:
        d.get("tuning", {}).pop(key, None)
    return json.dumps(d, sort_keys=True, default=str)


def save_checkpoint(path, cfg: Config, z: Gains, opt_state, iteration: int, history: list, status: str) -> None:
    leaves = jax.tree_util.tree_leaves(opt_state)
    arrays = {"format": np.asarray(FORMAT), "iteration": np.asarray(iteration), "status": np.asarray(status),
              "history": np.asarray(json.dumps(io.jsonable(history))), "fingerprint": np.asarray(fingerprint(cfg)),
              **{f"z.{name}": np.asarray(getattr(z, name)) for name in free_names(z)},
              **{f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)}}
    io.atomic_write(path, lambda f: np.savez(f, **arrays))


def check_resumable(path, cfg: Config) -> None:
    """Refuse (before anything is written) to resume ``path`` with a config it was not made for."""
    try:
        with np.load(path) as d:
            data = {k: d[k] for k in ("format", "fingerprint") if k in d.files}
    except FileNotFoundError:
        return  # no checkpoint yet: the run starts from iteration 0
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
        raise ConfigError(f"--resume: {path} is not a readable checkpoint ({type(e).__name__}); start a new run") from None
    _check_header(path, data, cfg)


def _check_header(path, data: dict, cfg: Config) -> None:
    if "format" not in data or int(data["format"]) != FORMAT:
        got = int(data["format"]) if "format" in data else 1
        raise ConfigError(f"--resume: {path} has checkpoint format {got} (this jaxusv reads format {FORMAT}: "
                          f"coordinates per gain); start a new run")
    if "fingerprint" not in data or str(data["fingerprint"]) != fingerprint(cfg):
        raise ConfigError(f"--resume: {path} belongs to another config (only tuning.{' and tuning.'.join(RESUMABLE)} "
                          f"may change on resume)")


def load_checkpoint(path, cfg: Config, z_template: Gains, opt_template):
    """(z, opt_state, next iteration, history, status) from ``path``, shaped like the templates;
    refuses another config's checkpoint and older formats."""
    try:
        with np.load(path) as d:
            data = {k: d[k] for k in d.files}
    except FileNotFoundError:
        raise ConfigError(f"--resume: {path} not found (no checkpoint yet: start a new run)") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ConfigError(f"--resume: {path} is not a readable checkpoint ({type(e).__name__}); start a new run") from None
    _check_header(path, data, cfg)
    names = free_names(z_template)
    leaves, tree = jax.tree_util.tree_flatten(opt_template)
    got = [data.get(f"opt_{i}") for i in range(len(leaves))]
    if (any(a is None or np.shape(a) != np.shape(b) for a, b in zip(got, leaves)) or f"opt_{len(leaves)}" in data
            or any(f"z.{n}" not in data for n in names)):
        raise ConfigError(f"--resume: the optimiser state in {path} does not match [tuning]")
    opt_state = jax.tree_util.tree_unflatten(tree, [jnp.asarray(a) for a in got])
    z = coordinates(**{n: np.asarray(data[f"z.{n}"], np.float64) for n in names})
    return z, opt_state, int(data["iteration"]), json.loads(str(data["history"])), str(data["status"])
