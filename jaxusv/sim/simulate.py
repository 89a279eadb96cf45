"""Python API for single runs: config in, NumPy arrays and metrics out, no files."""
from __future__ import annotations

import functools
import time
from typing import Callable, Optional

import jax
import numpy as np

from ..config import Config, load_config
from .results import RECORD_FIELDS, Result  # noqa: F401 (re-exported: the public path of Result)
from .rollout import Rollout, rollout
from .scenario import build, check_size


def trajectory_key(seed: int, index):
    """The wave-noise key of trajectory ``index`` of a run seeded ``seed`` (docs/MODEL.md §6):
    ``fold_in(key(seed), index)``, so it does not depend on batching."""
    return jax.random.fold_in(jax.random.key(seed), index)


@functools.partial(jax.jit, static_argnums=(0,), static_argnames=("checkpoint",))
def run_one(settings, params, key, checkpoint: bool = False) -> Rollout:
    """Jitted :func:`jaxusv.sim.rollout.rollout` (compiled once per Settings)."""
    return rollout(settings, params, key, checkpoint=checkpoint)


def simulate(config=None, *, changes: Optional[dict] = None, trajectory_fn: Optional[Callable] = None,
             law=None, law_fn: Optional[Callable] = None, record: bool = True) -> Result:
    """Run one config (a :class:`Config`, a TOML path, a dict, or None for the defaults).

    ``changes`` applies ``{"section.key": value}`` overrides; ``trajectory_fn`` is an
    optional user trajectory ``eta0(TrajectoryParams, t, eta) -> (3,)``; ``law`` a
    :class:`jaxusv.Law` in place of ``controller.law`` (run with its own params and state,
    ``[controller.params]`` applied); ``law_fn`` the older form of a user law,
    ``law_fn(ctx, t, eta (3,), nu (3,), theta_hat (8,)) -> (tau (3,), theta_hat_dot (8,))``
    with ``ctx`` a :class:`jaxusv.model.law.LawContext` whose ``gains`` are the config's
    (``Result.law`` is then ``"user"``).
    """
    cfg = config if isinstance(config, Config) else load_config(config)
    if changes:
        cfg = cfg.updated(changes)
    settings, params = build(cfg, trajectory_fn, record, law_fn=law_fn, law=law)
    check_size(settings)
    seed = cfg.simulation.seed
    key = trajectory_key(seed, 0)
    start = time.perf_counter()
    compiled = run_one.lower(settings, params, key).compile()
    compiled_at = time.perf_counter()
    out = jax.block_until_ready(compiled(params, key))
    wall = time.perf_counter() - start
    metrics = {k: np.asarray(v)[None] for k, v in out.metrics._asdict().items()}
    rec = {k: np.asarray(v)[None] for k, v in out.record._asdict().items()} if record else {}
    return Result(cfg, metrics, rec, [seed], wall, compiled_at - start, settings.law.name, settings.law.origin,
                  settings.integrator)
