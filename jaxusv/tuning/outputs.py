"""Files of a tuning run: the tuned gains as a TOML fragment and as a whole config."""
from __future__ import annotations

import json
from typing import Mapping

import numpy as np

from .. import io
from ..config import Config


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def toml_text(tables: Mapping[str, Mapping], header: str = "") -> str:
    """TOML of {table: {key: value}}; a value that is itself a table is written as [table.key]."""
    lines = [f"# {line}" for line in header.splitlines()]

    def table(name, t):
        out = ["", f"[{name}]"] + [f"{k} = {_toml_value(v)}" for k, v in t.items()
                                   if v is not None and not isinstance(v, Mapping)]
        for k, v in t.items():
            if isinstance(v, Mapping):
                out += table(f"{name}.{k}", v)
        return out

    for name, t in tables.items():
        lines += table(name, t)
    return "\n".join(lines).lstrip("\n") + "\n"


BUILTIN_KEYS = ("beta", "eps", "ks")


def _builtin(gains: Mapping) -> bool:
    return set(gains) == set(BUILTIN_KEYS)


def _flat(v):
    """A param as TOML takes it: a number or a flat list (a user law's [controller.params] checks the shape)."""
    a = np.asarray(v, np.float64)
    return float(a) if a.ndim == 0 else a.ravel().tolist() if a.ndim == 1 else a.tolist()


def gains_fragment(gains: Mapping, header: str = "") -> str:
    """A [controller] TOML table with beta, eps, ks (accepted by simulate and montecarlo); a user law's
    params as a [controller.params] table."""
    if not _builtin(gains):
        return toml_text({"controller.params": {k: _flat(v) for k, v in gains.items()}}, header)
    return toml_text({"controller": {"beta": list(gains["beta"]), "eps": gains["eps"], "ks": list(gains["ks"])}},
                     header)


def tuned_config(cfg: Config, gains: Mapping) -> dict:
    """The resolved config with the tuned gains, without [tuning] (a plain run definition)."""
    d = cfg.to_dict()
    d.pop("tuning", None)
    if not _builtin(gains):
        d["controller"]["params"] = {k: _flat(v) for k, v in gains.items()}
        return d
    d["controller"].update(beta=list(gains["beta"]), eps=gains["eps"], ks=list(gains["ks"]))
    return d


def write_text(path, text: str) -> None:
    data = text.encode()
    io.atomic_write(path, lambda f: f.write(data))
