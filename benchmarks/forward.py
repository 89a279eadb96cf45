"""The JAX side: the batched forward kernel compiled ahead of time and timed, and the
check that numeric config changes reuse the compiled kernel."""
from __future__ import annotations

import contextlib
import statistics
import time

import jax
import numpy as np
from jax import monitoring

from jaxusv.config import Config
from jaxusv.sim import batch, scenario

from .machine import peak_rss_mb, reset_peak_rss

#: Numeric-only changes for the recompilation check (Settings unchanged).
NUMERIC_CHANGES = {"controller.eps": 4.0, "controller.beta": [12.0, 11.0, 900.0], "waves.sigma": 0.4,
                   "initial.eta": [-9.0, -10.5, 0.1], "region.radius": 2.5, "vessel.Yvv": -36.0}


def cfg_with(cfg: Config, t_final: float | None = None, precision: str | None = None) -> Config:
    changes = {}
    if t_final is not None:
        changes["simulation.t_final"] = float(t_final)
    if precision is not None:
        changes["simulation.precision"] = precision
    return cfg.updated(changes) if changes else cfg


def steps_for(cfg: Config, t_final: float) -> float:
    """t_final rounded to a whole number of record blocks (no remainder loop)."""
    dt, every = cfg.simulation.dt, cfg.simulation.record_every
    n = max(1, int(round(t_final / dt / every))) * every
    return n * dt


def timed(fn, repeats: int):
    """Run ``fn`` ``repeats`` times: (wall times, cpu times (all threads), last output)."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        out = jax.block_until_ready(fn())
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return walls, cpus, out



#: jax.monitoring events: a function traced to a jaxpr (a jit cache miss), an XLA compile.
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
#: jax.monitoring event: an executable loaded from the persistent compilation cache.
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"


@contextlib.contextmanager
def compile_events():
    """Count traces and XLA backend compiles while the block runs: ``{"traces", "backend_compiles"}``."""
    counts = {"traces": 0, "backend_compiles": 0}

    def listener(name, duration, **kw):
        if name == TRACE_EVENT:
            counts["traces"] += 1
        elif name == COMPILE_EVENT:
            counts["backend_compiles"] += 1

    monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counts
    finally:
        monitoring.unregister_event_duration_listener(listener)


@contextlib.contextmanager
def cache_hits():
    """Count loads from the persistent compilation cache while the block runs: ``{"n"}``."""
    counts = {"n": 0}

    def listener(name, **kw):
        if name == CACHE_HIT_EVENT:
            counts["n"] += 1

    monitoring.register_event_listener(listener)
    try:
        yield counts
    finally:
        monitoring.unregister_event_listener(listener)


def jax_forward(cfg: Config, n: int, repeats: int, seed: int = 0, lane: int | None = batch.LANE) -> dict:
    """Compile the batched kernel (jaxusv.sim.batch.run_batch at block width ``lane``, AOT)
    and time it.  Returns (results, the compiled executable)."""
    s, p = scenario.build(cfg, record=False)
    axes = batch.shared_axes(p)
    p, keys = batch.shard(p, batch.keys_for(seed, np.arange(n)))
    reset_peak_rss()
    t0 = time.perf_counter()
    lowered = batch.run_batch.lower(s, axes, p, keys, lane=lane)
    t1 = time.perf_counter()
    with cache_hits() as hits:
        compiled = lowered.compile()
    t2 = time.perf_counter()
    walls, cpus, out = timed(lambda: compiled(p, keys), repeats)
    med = statistics.median(walls)
    m = out.metrics
    res = {"batch": n, "lane": lane, "n_steps": s.n_steps, "trace_lower_s": t1 - t0, "compile_s": t2 - t1,
           "compile_from_cache": hits["n"] > 0,
           "wall_s": walls, "median_s": med, "steps_per_s": n * s.n_steps / med,
           "cpu_s": cpus, "median_cpu_s": statistics.median(cpus),
           "cpu_utilisation": statistics.median(c / w for c, w in zip(cpus, walls)),
           "steps_per_cpu_s": n * s.n_steps / statistics.median(cpus),
           "peak_rss_mb": peak_rss_mb(), "precision": s.dtype, "devices": len(keys.sharding.device_set),
           "diverged": int(np.sum(np.asarray(m.diverged))),
           "mean_rms_tau": np.mean(np.asarray(m.rms_tau), axis=0).tolist()}
    return res, compiled



def recompilation_check(cfg: Config, n: int = 4, lane: int | None = batch.LANE) -> dict:
    """Call run_batch on cfg, then on cfg with NUMERIC_CHANGES: the second call must neither
    trace nor compile (counted by :func:`compile_events`).  The inputs are placed as
    :func:`jax_forward` places them, so at its batch and lane the first call runs the kernel
    that :func:`jax_forward` already compiled in this process, not a program of its own."""
    s, p = scenario.build(cfg, record=False)
    axes = batch.shared_axes(p)
    p, keys = batch.shard(p, batch.keys_for(0, np.arange(n)))
    out0 = jax.block_until_ready(batch.run_batch(s, axes, p, keys, lane=lane))
    cfg2 = cfg.updated(NUMERIC_CHANGES)
    s2, p2 = scenario.build(cfg2, record=False)
    p2 = batch.shard(p2, keys)[0]  # replicated on the same mesh (the keys are already placed)
    with compile_events() as counts:
        out = jax.block_until_ready(batch.run_batch(s2, batch.shared_axes(p2), p2, keys, lane=lane))
    return {"changed": sorted(NUMERIC_CHANGES), "settings_equal": s == s2, **counts,
            "recompiled": counts["traces"] + counts["backend_compiles"] > 0,
            "results_changed": bool(np.any(np.asarray(out.metrics.final_eta) != np.asarray(out0.metrics.final_eta)))}
