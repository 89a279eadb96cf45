"""Validation of single config values: the rules every key obeys, and the one error type.

:class:`ConfigError` is a configuration problem phrased as one line that names the key;
:func:`check_number` / :func:`check_value` check one value against its field's metadata
(``len``, ``choices``, ``positive``, ``nonnegative``, ``minimum``, ``maximum``).  Cross-field checks live
in :meth:`jaxusv.config.Config.check`.

Integers end up in fixed-width machine integers (JAX loop counters and index arrays are
int32, seeds int64), where a value past the limit wraps silently.  Every integer key is
therefore bounded: by its field's ``maximum`` (:data:`INT32_MAX` for counts that reach an
int32), and by :data:`INT64_MAX` where it names no tighter one.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Optional

import numpy as np

#: Largest value of an int32: step counters, substep counters and index arrays inside JAX.
INT32_MAX = 2**31 - 1
#: Largest value of an int64: any integer key without a tighter bound (seeds: ``jax.random.key``).
INT64_MAX = 2**63 - 1


class ConfigError(ValueError):
    """A configuration problem, phrased as one line that names the key.

    ``key`` is the dotted key (``"controller.beta[2]"``, ``"[waves]"``, a file path) the
    message starts with, so callers can map an error back to where the user wrote it."""

    def __init__(self, message: str, key: Optional[str] = None):
        super().__init__(message)
        self.key = key


def key_name(f: dataclasses.Field) -> str:
    return f.metadata.get("key", f.name)


def show(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, for messages that echo what the user wrote."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def plain(x: Any) -> Any:
    """NumPy scalars and arrays (and tuples) as the Python numbers and lists TOML would give."""
    if isinstance(x, Mapping):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, (np.generic, np.ndarray)):
        return plain(x.tolist())
    return x


def check_number(where: str, value: Any, kind: type, meta: Mapping) -> Any:
    given = value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {show(value)}", key=where)
    if kind is int:
        if isinstance(value, float):
            if not value.is_integer():
                raise ConfigError(f"{where}: expected an integer, got {show(value)}", key=where)
            value = int(value)
        limit = meta.get("maximum", INT64_MAX)
        if value < -INT64_MAX - 1:
            raise ConfigError(f"{where}: must be >= {-INT64_MAX - 1}, got {show(value)}", key=where)
        if value > limit:
            why = " (it is counted in an int32)" if limit == INT32_MAX else ""
            raise ConfigError(f"{where}: must be <= {limit}{why}, got {show(value)}", key=where)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be a finite number, got {value!r}", key=where)
    if meta.get("positive") and not value > 0:
        raise ConfigError(f"{where}: must be > 0, got {value!r}", key=where)
    if meta.get("nonnegative") and not value >= 0:
        raise ConfigError(f"{where}: must be >= 0, got {value!r}", key=where)
    if "maximum" in meta and not value <= meta["maximum"]:
        raise ConfigError(f"{where}: must be <= {meta['maximum']}, got {show(value)}", key=where)
    if "minimum" in meta and not value >= meta["minimum"]:
        raise ConfigError(f"{where}: must be >= {meta['minimum']}, got {given!r}", key=where)
    return value


def check_value(where: str, value: Any, f: dataclasses.Field, hint: Any) -> Any:
    meta = f.metadata
    choices = meta.get("choices")
    if "len" in meta:
        if isinstance(value, str) and choices and value in choices:
            return value
        if not isinstance(value, (list, tuple)):
            extra = f" or one of {list(choices)}" if choices else ""
            raise ConfigError(f"{where}: expected a list of {meta['len']} numbers{extra}, got {show(value)}", key=where)
        if len(value) != meta["len"]:
            raise ConfigError(f"{where}: expected {meta['len']} values, got {len(value)}", key=where)
        return tuple(check_number(f"{where}[{i}]", v, float, meta) for i, v in enumerate(value))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {show(value)}", key=where)
        return value
    if hint is str:
        if not isinstance(value, str) or (choices and value not in choices):
            raise ConfigError(f"{where}: got {show(value)}; allowed: {', '.join(map(repr, choices or ()))}", key=where)
        return value
    return check_number(where, value, hint, meta)


def check_count(where: str, value: int, limit: int = INT32_MAX, what: str = "") -> int:
    """Refuse a derived count (e.g. the number of steps t_final / dt) that would wrap the
    fixed-width integer it is carried in; ``what`` says how the count arises."""
    if value > limit:
        kind = "an int32" if limit == INT32_MAX else "an int64" if limit == INT64_MAX else f"<= {limit}"
        shown = f"{value:,}" if value < 10**15 else f"{float(value):.3g}"
        raise ConfigError(f"{where}: {what + ' = ' if what else ''}{shown} is more than {kind} holds "
                          f"(at most {limit:,})", key=where)
    return value
