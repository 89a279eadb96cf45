"""Example run definitions shipped with the package (listed by ``jaxusv sweeps``).

The TOML files of the repository's ``sweeps/`` folder are installed as the data
package ``jaxusv.sweeps`` (``pyproject.toml`` maps it onto ``sweeps/``), so after a
plain ``pip install`` a bare name runs from any directory::

    jaxusv simulate paper_waves --out out      # = sweeps/paper_waves.toml of a clone
    jaxusv sweeps                               # list them
    jaxusv sweeps paper_waves > my_run.toml     # a copy to edit

:func:`resolve` is what :func:`jaxusv.config.load_config` calls on a source: an existing
file always wins; otherwise a bare name (no folder, ``.toml`` optional) of a shipped
example is that example's path.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Optional, Union

from .validate import ConfigError

SUFFIX = ".toml"
PACKAGE = "jaxusv.sweeps"


def folder() -> Optional[Path]:
    """The folder holding the shipped examples: the installed ``jaxusv.sweeps`` data
    package, else the ``sweeps/`` folder of the source checkout this module runs from."""
    try:
        spec = importlib.util.find_spec(PACKAGE)
    except ModuleNotFoundError:
        spec = None
    for location in (spec.submodule_search_locations or ()) if spec else ():
        if any(Path(location).glob(f"*{SUFFIX}")):
            return Path(location)
    root = Path(__file__).resolve().parent.parent
    checkout = root / "sweeps"
    if (root / "pyproject.toml").is_file() and any(checkout.glob(f"*{SUFFIX}")):
        return checkout
    return None


def names() -> list[str]:
    """The bare names of the shipped examples, sorted."""
    where = folder()
    return sorted(p.stem for p in where.glob(f"*{SUFFIX}")) if where else []


def _bare(text: str) -> Optional[str]:
    """``text`` without ``.toml`` if it names no folder, else None."""
    if not text or "/" in text or "\\" in text or text in (".", ".."):
        return None
    return text[: -len(SUFFIX)] if text.endswith(SUFFIX) else text


def path(name: str) -> Path:
    """The file of the shipped example ``name`` (``.toml`` optional)."""
    stem = _bare(str(name))
    where = folder()
    if stem is None or where is None or not (where / f"{stem}{SUFFIX}").is_file():
        shipped = ", ".join(names()) or "none found"
        raise ConfigError(f"{name}: no such config file or shipped example (examples: {shipped}; "
                          f"see jaxusv sweeps)", key=str(name))
    return where / f"{stem}{SUFFIX}"


def resolve(source: Union[str, Path]) -> Union[str, Path]:
    """``source`` itself if it is an existing file or names a folder; the shipped example's
    path if it is a bare example name; a :class:`ConfigError` naming it otherwise."""
    text = str(source)
    if Path(source).exists() or _bare(text) is None:
        return source
    return path(text)


def description(file: Path) -> str:
    """The first comment line of an example file (its one-line description)."""
    for line in file.read_text().splitlines():
        line = line.strip()
        if line.startswith("#"):
            return line.lstrip("#").strip()
        if line:
            break
    return ""
