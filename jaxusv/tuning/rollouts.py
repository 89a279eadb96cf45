"""The rollouts a tuning run takes: their :class:`~jaxusv.sim.rollout.Settings` (horizon and
checkpoint block) and the pathwise mode of a gradient of ``n`` coordinates.  Shared by the
objective, the estimators and the size estimate of a run (:mod:`.work`)."""
from __future__ import annotations

import dataclasses
import math
from typing import Optional

from ..config import Config
from ..sim.rollout import Settings
from ..sim.scenario import settings

#: ``auto`` differentiates in forward mode up to this many free coordinates, in reverse mode above.
FORWARD_MAX = 4


def pathwise_mode(n: int) -> str:
    """"forward" or "reverse": the pathwise mode ``tuning.mode = "auto"`` uses for ``n`` coordinates."""
    return "forward" if n <= FORWARD_MAX else "reverse"


def sqrt_block(n_steps: int) -> int:
    """Checkpoint block length ~ sqrt(N) (the remainder < block runs without checkpointing)."""
    return max(1, int(round(math.sqrt(n_steps))))


def tuning_settings(cfg: Config, horizon: float, wave_hold: int = 1, record: bool = False,
                    block: Optional[int] = None, law=None) -> Settings:
    """Settings of a tuning rollout of ``horizon`` s (``law``: a :class:`jaxusv.Law`, default the config's)."""
    s = settings(cfg, record=record, wave_hold=wave_hold, law=law)
    n = int(round(horizon / cfg.simulation.dt))
    block = block if block is not None else sqrt_block(n)
    return dataclasses.replace(s, n_steps=n, block_steps=block, record_every=s.record_every if record else block)
