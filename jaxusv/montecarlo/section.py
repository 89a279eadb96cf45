"""The ``[montecarlo]`` config section, :class:`MonteCarlo`: its keys (:mod:`.keys`) checked
against the rest of the config by laying out the run (:func:`.plan.make_plan`: gain sets,
laws, stability of the perturbed vessels, sizes).

The package hands the section to the config with :data:`SECTIONS`
(``jaxusv.load_config(..., sections=jaxusv.montecarlo.SECTIONS)``); a config loaded without
it keeps the table unparsed, and :func:`.plan.make_plan` (so :func:`jaxusv.montecarlo.run`)
parses and checks it."""
from __future__ import annotations

from dataclasses import dataclass

from ..config import BUILTIN_LAWS, Config
from .keys import (GAIN_KEYS, KERNEL_KEYS, LAWS, PERTURBATION_STREAM,  # noqa: F401 (the section's constants)
                   MonteCarloKeys, level_label)
from .plan import make_plan


@dataclass(frozen=True)
class MonteCarlo(MonteCarloKeys):
    """The ``[montecarlo]`` section (:class:`.keys.MonteCarloKeys`), checked against its config."""

    def check(self, cfg: Config) -> None:
        if cfg.controller.law in BUILTIN_LAWS and self.user_keys():
            return  # a user law's params: checked by make_plan against the law it runs with (law=)
        make_plan(cfg, self)


#: The section this package owns, as ``jaxusv.load_config(..., sections=)`` takes it.
SECTIONS = {"montecarlo": MonteCarlo}

