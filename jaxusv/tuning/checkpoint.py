"""Tuning checkpoints: the coordinate pytree, the optax state, the iteration and the history,
written atomically to one ``.npz`` (format 2: coordinates stored per gain, ``z.<name>``).

A checkpoint belongs to one config: only ``tuning.iterations`` and ``tuning.checkpoint_every``
may change on resume.  Format-1 checkpoints (one flat ``z`` vector) are refused with a message.
"""
from __future__ import annotations

import json
import zipfile
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import io
from ..config import Config, ConfigError, load_config
from ..model.control import Gains
from ..model.law import fingerprint as law_fingerprint
from .section import SECTIONS
from .space import coordinates_like, free_names, leaf

FORMAT = 2
#: Keys that may change between a checkpoint and its resume.
RESUMABLE = ("iterations", "checkpoint_every", "max_steps")
#: What reading a damaged ``.npz`` or JSON file can raise (a torn zip, a flipped byte, garbage, a missing key).
UNREADABLE = (OSError, ValueError, EOFError, KeyError, TypeError, zipfile.BadZipFile, zlib.error)


def fingerprint(cfg: Config) -> str:
    d = cfg.to_dict()
    for key in RESUMABLE:
        d.get("tuning", {}).pop(key, None)
    return json.dumps(d, sort_keys=True, default=str)


def law_identity(law) -> str:
    """What identifies a user law across a resume (its name, origin and a digest of its code, params
    and state: :func:`jaxusv.model.law.fingerprint`); "" for the built-in laws (the config names them)."""
    if law is None or law.builtin:
        return ""
    return json.dumps(law_fingerprint(law), sort_keys=True)


def save_checkpoint(path, cfg: Config, z: Gains, opt_state, iteration: int, history: list, status: str,
                    law=None) -> None:
    leaves = jax.tree_util.tree_leaves(opt_state)
    arrays = {"format": np.asarray(FORMAT), "iteration": np.asarray(iteration), "status": np.asarray(status),
              "history": np.asarray(json.dumps(io.jsonable(history))), "fingerprint": np.asarray(fingerprint(cfg)),
              "law": np.asarray(law_identity(law)),
              **{f"z.{name}": np.asarray(leaf(z, name)) for name in free_names(z)},
              **{f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)}}
    io.atomic_write(path, lambda f: np.savez(f, **arrays))


def recorded_config(out) -> dict:
    """The raw config a run directory recorded (``config.json``), or a one-line ConfigError naming the file."""
    path = Path(out) / "config.json"
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--resume: {path} not found (not a tuning run directory)") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ConfigError(f"--resume: {path} is not readable JSON ({type(e).__name__}: {_first_line(e)}); "
                          f"it is not a tuning run's config, start a new run") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"--resume: {path} holds a JSON {type(raw).__name__}, not a config table; start a new run")
    return raw


def _first_line(e: Exception) -> str:
    return (str(e).splitlines() or [""])[0][:120]


def check_run_config(out, cfg: Config) -> None:
    """Refuse to resume run directory ``out`` with a config other than the one it recorded
    (``tuning.`` RESUMABLE keys may change), checkpoint or not."""
    path = Path(out) / "config.json"
    try:
        recorded = load_config(recorded_config(out), sections=SECTIONS)
    except ConfigError as e:
        raise ConfigError(f"--resume: {path} is not a valid config ({e})") from None
    if fingerprint(recorded) != fingerprint(cfg):
        raise ConfigError(f"--resume: {out} holds a run of another config (its {path.name} differs; only "
                          f"tuning.{' and tuning.'.join(RESUMABLE)} may change on resume); resume with its own "
                          f"config (or none), or start a new run")


def check_resumable(path, cfg: Config, law=None) -> None:
    """Refuse (before anything is written) to resume ``path`` with a config or law it was not made for."""
    try:
        with np.load(path) as d:
            data = {k: d[k] for k in ("format", "fingerprint", "law") if k in d.files}
    except FileNotFoundError:
        return  # no checkpoint yet: the run starts from iteration 0
    except UNREADABLE as e:
        raise ConfigError(f"--resume: {path} is not a readable checkpoint ({type(e).__name__}); start a new run") from None
    _check_header(path, data, cfg, law)


def _check_header(path, data: dict, cfg: Config, law=None) -> None:
    if "format" not in data or int(data["format"]) != FORMAT:
        got = int(data["format"]) if "format" in data else 1
        raise ConfigError(f"--resume: {path} has checkpoint format {got} (this jaxusv reads format {FORMAT}: "
                          f"coordinates per gain); start a new run")
    recorded, given = str(data.get("law", "")), law_identity(law)
    if recorded != given:
        name = lambda s: json.loads(s)["name"] if s else "the config's controller.law"
        what = (f"was made with law {name(recorded)!r}" + (f", not {name(given)!r}" if given else "")
                + ("; give it again (law=...)" if recorded and not given else "")
                + ("; its code, params or state differ" if recorded and given and name(recorded) == name(given) else ""))
        raise ConfigError(f"--resume: {path} {what}; resume with the same law, or start a new run", key="law")
    if "fingerprint" not in data or str(data["fingerprint"]) != fingerprint(cfg):
        raise ConfigError(f"--resume: {path} belongs to another config (only tuning.{' and tuning.'.join(RESUMABLE)} "
                          f"may change on resume)")


def load_checkpoint(path, cfg: Config, z_template: Gains, opt_template, law=None):
    """(z, opt_state, next iteration, history, status) from ``path``, shaped like the templates;
    refuses another config's checkpoint and older formats."""
    try:
        with np.load(path) as d:
            data = {k: d[k] for k in d.files}
    except FileNotFoundError:
        raise ConfigError(f"--resume: {path} not found (no checkpoint yet: start a new run)") from None
    except UNREADABLE as e:
        raise ConfigError(f"--resume: {path} is not a readable checkpoint ({type(e).__name__}); start a new run") from None
    _check_header(path, data, cfg, law)
    names = free_names(z_template)
    leaves, tree = jax.tree_util.tree_flatten(opt_template)
    got = [data.get(f"opt_{i}") for i in range(len(leaves))]
    if (any(a is None or np.shape(a) != np.shape(b) for a, b in zip(got, leaves)) or f"opt_{len(leaves)}" in data
            or any(f"z.{n}" not in data or np.shape(data[f"z.{n}"]) != np.shape(leaf(z_template, n))
                   for n in names)):
        raise ConfigError(f"--resume: the optimiser state in {path} does not match [tuning]")
    try:
        iteration, history, status = int(data["iteration"]), json.loads(str(data["history"])), str(data["status"])
        z = coordinates_like(z_template, {n: np.asarray(data[f"z.{n}"], np.float64) for n in names})
        opt_state = jax.tree_util.tree_unflatten(tree, [jnp.asarray(a) for a in got])
    except UNREADABLE as e:
        raise ConfigError(f"--resume: {path} is not a readable checkpoint ({type(e).__name__}); start a new run") from None
    if not isinstance(history, list) or not 0 <= iteration <= len(history) + 1 or any(
            not isinstance(h, dict) for h in history):
        raise ConfigError(f"--resume: {path} holds an inconsistent history (iteration {iteration}, "
                          f"{len(history) if isinstance(history, list) else '?'} records); start a new run")
    return z, opt_state, iteration, history, status
