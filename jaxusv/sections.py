"""Every section a config file may hold, the application packages' included, composed above
them: :data:`SECTIONS` and :func:`load_config`, which parses and checks ``[montecarlo]`` and
``[tuning]`` at load.

:func:`jaxusv.load_config` (the config layer, which imports no application package) checks
the model's sections and keeps those two tables as written; :func:`jaxusv.montecarlo.run` and
:func:`jaxusv.tuning.run` check theirs before they start.  The command line loads with this
module, so a bad key of any section is refused before a run starts."""
from __future__ import annotations

from typing import Any, Mapping, Optional

from . import config
from .montecarlo import SECTIONS as MONTECARLO
from .tuning import SECTIONS as TUNING

#: Section name -> dataclass of every application section (``sections=`` of :func:`jaxusv.load_config`).
SECTIONS = {**MONTECARLO, **TUNING}


def load_config(source=None, changes: Optional[Mapping[str, Any]] = None) -> config.Config:
    """:func:`jaxusv.load_config` with every section parsed and checked at load."""
    return config.load_config(source, changes, sections=SECTIONS)
