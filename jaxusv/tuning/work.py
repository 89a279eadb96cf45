"""The size of a tuning run, estimated before anything compiles.

Work is counted in trajectory-steps (one rollout of one trajectory over one step of dt), with the
rollouts as ``history.json`` counts them (a pathwise rollout carries its derivative), an upper bound:

- training: ``iterations`` x (the estimator's rollouts + B for the initial gains on the same batch
  + B per step length the backtracking step may check) x the training steps, plus the final check
  (2 B); ``auto`` is counted as if every iteration fell back to its zeroth-order estimator and every
  step were halved ``backtracks`` times;
- random search: the same number of rollouts (the tuner's budget), at the training horizon;
- held-out: ``eval_trajectories`` x (initial, tuned, random search) x the evaluation steps.

Memory is that of the reverse pass, the only part that grows with the horizon: B trajectories x
(N or ~2 sqrt(N) stored carries, :func:`jaxusv.sim.rollout.checkpoint_for`), against the same
fraction of the machine's RAM as recorded samples (:func:`jaxusv.sim.scenario.check_size`).

A run above ``tuning.max_steps`` or that memory is refused with one line naming the key that sets
its size (of the keys behind the largest term, the one furthest above its default).
"""
from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import numpy as np

from ..config import Config, ConfigError, Simulation
from ..sim.rollout import carry_bytes, checkpoint_for
from ..sim.scenario import MEMORY_FRACTION, physical_memory
from .keys import TuningKeys
from .rollouts import pathwise_mode, tuning_settings
from .space import initial_gains

class Work(NamedTuple):
    per_iteration: int     # rollouts per training iteration, at most
    training_steps: int    # steps of one training rollout
    eval_steps: int        # steps of one held-out rollout
    training: int          # trajectory-steps of the optimiser loop (with the final check)
    search: int            # trajectory-steps of the random search
    held_out: int          # trajectory-steps of the held-out evaluation
    reverse_bytes: int     # memory of one reverse-mode batch (0 without a reverse pass)

    @property
    def total(self) -> int:
        return self.training + self.search + self.held_out

    def describe(self) -> str:
        return (f"~{self.total:.3g} trajectory-steps: training {self.training:.3g} (up to {self.per_iteration} "
                f"rollouts an iteration x {self.training_steps:,} steps), random search {self.search:.3g}, "
                f"held-out {self.held_out:.3g} ({self.eval_steps:,} steps a rollout)")


def _steps(T: float, dt: float) -> int:
    return int(round(T / dt))


def estimate(cfg: Config, tc: TuningKeys, n: Optional[int] = None, law=None) -> Work:
    """The :class:`Work` of ``jaxusv tune`` on ``cfg`` with [tuning] ``tc`` (no tracing of the rollout);
    ``n``: the coordinates (default: the built-in law's free gains), ``law``: a user law."""
    sim = cfg.simulation
    if n is None:
        n = sum(np.size(v) for g, v in initial_gains(cfg, tc).items() if g in tc.free)  # coordinates (Space.n)
    B = tc.seeds_per_iteration
    zeroth = {"fd": 2 * n + 1, "es": 2 * (tc.es_directions or n) + 1}
    rollouts = {"reverse": 1, "forward": 1, **zeroth, "auto": 1 + zeroth[tc.fallback]}[tc.mode]
    checks = 1 + tc.backtracks if tc.region_step == "backtrack" else 0  # step lengths checked, at most
    per_it = (rollouts + 1 + checks) * B
    N = _steps(tc.horizon if tc.horizon is not None else sim.t_final, sim.dt)
    N_eval = _steps(tc.eval_horizon if tc.eval_horizon is not None else sim.t_final, sim.dt)
    budget = tc.iterations * per_it + ((tc.screen + 2) * B if tc.screen and tc.iterations else 0)
    training = (budget + (2 * B if tc.iterations else 0)) * N
    search = budget * N if tc.random_search else 0
    held_out = tc.eval_trajectories * (3 if tc.random_search else 2) * N_eval
    reverse = tc.mode == "reverse" or (tc.mode == "auto" and pathwise_mode(n) == "reverse")
    memory = _reverse_bytes(cfg, N, B, law) if reverse and tc.iterations else 0
    return Work(per_it, N, N_eval, training, search, held_out, memory)


_carry_bytes = functools.lru_cache(maxsize=64)(carry_bytes)  # traces the carry: once per Settings


def _reverse_bytes(cfg: Config, N: int, B: int, law=None) -> int:
    """Stored carries of one reverse-mode batch; 0 where the run's precision is not available yet
    (float64 without x64: :func:`jaxusv.tuning.objective.problem` refuses it before anything runs)."""
    try:
        s = tuning_settings(cfg, N * cfg.simulation.dt, law=law)
    except ConfigError:
        return 0
    stored = N if checkpoint_for(s, B) == "steps" else N // s.block_steps + s.block_steps
    return B * stored * _carry_bytes(s)


def _culprit(cfg: Config, tc: TuningKeys, term: str) -> str:
    """The key behind ``term`` ("training" or "held_out") whose value is furthest above its default."""
    default = TuningKeys()
    t_default = Simulation.t_final
    horizon = "tuning.horizon" if tc.horizon is not None else "simulation.t_final"
    eval_horizon = "tuning.eval_horizon" if tc.eval_horizon is not None else "simulation.t_final"
    if term == "held_out":
        ratios = {eval_horizon: (tc.eval_horizon or cfg.simulation.t_final) / t_default,
                  "tuning.eval_trajectories": tc.eval_trajectories / default.eval_trajectories}
    else:
        ratios = {horizon: (tc.horizon or cfg.simulation.t_final) / t_default,
                  "tuning.iterations": tc.iterations / default.iterations,
                  "tuning.seeds_per_iteration": tc.seeds_per_iteration / default.seeds_per_iteration}
    ratios["simulation.dt"] = Simulation.dt / cfg.simulation.dt
    return max(ratios, key=ratios.get)


def check_work(cfg: Config, tc: TuningKeys, n: Optional[int] = None, law=None) -> Work:
    """Refuse, before anything compiles, a run that cannot finish (above ``tuning.max_steps``) or whose
    reverse pass cannot fit in memory; returns the estimate (``n``, ``law``: see :func:`estimate`)."""
    w = estimate(cfg, tc, n, law)
    if w.total > tc.max_steps:
        term = "held_out" if w.held_out > w.training + w.search else "training"
        key = "tuning.max_steps" if w.total <= TuningKeys.max_steps else _culprit(cfg, tc, term)
        if key == "tuning.max_steps":  # the run is no larger than the default bound allows: the bound is the culprit
            raise ConfigError(f"tuning.max_steps: this tuning run needs {w.describe()}; more than tuning.max_steps = "
                              f"{tc.max_steps:.3g}: raise tuning.max_steps (default {TuningKeys.max_steps:.3g}) or "
                              f"shorten the run", key=key)
        raise ConfigError(f"{key}: this tuning run needs {w.describe()}; more than tuning.max_steps = "
                          f"{tc.max_steps:.3g}: shorten it (or raise tuning.max_steps)", key=key)
    ram = physical_memory()
    if ram and w.reverse_bytes > MEMORY_FRACTION * ram:
        ratios = {"tuning.horizon" if tc.horizon is not None else "simulation.t_final":
                  w.training_steps * cfg.simulation.dt / Simulation.t_final,
                  "tuning.seeds_per_iteration": tc.seeds_per_iteration / TuningKeys.seeds_per_iteration}
        key = max(ratios, key=ratios.get)
        raise ConfigError(f"{key}: the reverse pass of {tc.seeds_per_iteration} trajectories x "
                          f"{w.training_steps:,} steps needs ~{w.reverse_bytes / 2**30:.3g} GiB, more than half of "
                          f"this machine's {ram / 2**30:.3g} GiB; shorten tuning.horizon or lower "
                          f"tuning.seeds_per_iteration", key=key)
    return w
