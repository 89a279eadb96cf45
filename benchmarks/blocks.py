"""Block-width sweep of the batched forward kernel (``--block-sweep``): the batch split over
every device as :func:`jaxusv.sim.batch.shard` does, each device's share run by
:func:`jaxusv.sim.batch.run_batch` in blocks of at most ``lane`` vmapped trajectories, and
(``lane`` "none") as one vmap of the whole share; beside it the Numba RK4 peer on the same
workload, in the same process.

Each point: AOT compile apart, median wall and process CPU time of ``repeats`` runs.
Reported: vehicle-steps per second and per CPU-second, the ratio to the Numba peer and to
the whole-share vmap, and the largest difference of any metric from the whole-share vmap
(0 when the block width leaves the bits alone).
"""
from __future__ import annotations

import time

import numpy as np

from jaxusv.config import Config

from .forward import steps_for, timed
from .peers import numba_forward, numba_peer


def _max_difference(a, b) -> float:
    import jax

    return max((float(np.max(np.abs(np.asarray(x, float) - np.asarray(y, float)), initial=0.0))
                for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b))), default=0.0)


def sweep(cfg: Config, batches, lanes, t_final: float, repeats: int = 3, numba: bool = True, threads=None,
          progress=None) -> dict:
    """``lanes``: block widths, ``None`` for one vmap of each device's share."""
    import jax

    from jaxusv.sim import batch, scenario

    say = progress or (lambda *a: None)
    c = cfg.updated({"simulation.t_final": steps_for(cfg, t_final)})
    s, p = scenario.build(c, record=False)
    axes = batch.shared_axes(p)
    nb_mod, why = numba_peer() if numba else (None, "not requested")
    if nb_mod is not None:
        nb_mod.compile_kernel()
    points, peers = [], {}
    lanes = [None] + [w for w in lanes if w is not None]  # the whole-share vmap first: the reference
    for n in batches:
        ps, keys = batch.shard(p, batch.keys_for(0, np.arange(n)))
        devices = len(keys.sharding.device_set)
        if nb_mod is not None:
            say(f"block sweep: numba, batch {n} ...")
            peers[n] = numba_forward(nb_mod, c, n, repeats, threads)
        ref = whole = None
        for lane in lanes:
            say(f"block sweep: batch {n}, lane {lane or 'none'}, {s.n_steps} steps ...")
            t0 = time.perf_counter()
            compiled = batch.run_batch.lower(s, axes, ps, keys, lane=lane).compile()
            compile_s = time.perf_counter() - t0
            walls, cpus, out = timed(lambda f=compiled, q=ps, k=keys: f(q, k), repeats)
            wall, cpu = float(np.median(walls)), float(np.median(cpus))
            ref = out.metrics if ref is None else ref
            pt = {"batch": n, "lane": lane, "devices": devices, "per_device": n // devices, "n_steps": s.n_steps,
                  "compile_s": compile_s, "median_s": wall, "median_cpu_s": cpu,
                  "steps_per_s": n * s.n_steps / wall, "steps_per_cpu_s": n * s.n_steps / cpu,
                  "max_metric_difference": _max_difference(out.metrics, ref)}
            whole = pt["steps_per_s"] if lane is None else whole
            pt["over_whole"] = pt["steps_per_s"] / whole
            if n in peers:
                pt["over_numba"] = pt["steps_per_s"] / peers[n]["steps_per_s"]
                pt["over_numba_per_cpu_s"] = pt["steps_per_cpu_s"] / peers[n]["steps_per_cpu_s"]
            points.append(pt)
    dev = jax.devices()[0]
    return {"device": f"{dev.platform}:{dev.device_kind}", "t_final": c.simulation.t_final, "precision": s.dtype,
            "points": points, "numba": {str(n): v for n, v in peers.items()}, "numba_why_not": why}


def format_sweep(res: dict) -> str:
    lines = [f"block-width sweep of run_batch on {res['device']} ({res['t_final']:g} s a trajectory, "
             f"{res['precision']}); Numba RK4 peer in the same process"
             + ("" if res["numba"] else f" unavailable: {res['numba_why_not']}") + ":",
             f"{'batch':>6} {'lane':>5} {'devices':>7} {'compile s':>9} {'wall s':>8} {'steps/s':>10} "
             f"{'steps/cpu-s':>11} {'/whole':>7} {'/Numba':>7} {'/Numba cpu':>10} {'max diff':>8}"]
    for n, nb in res["numba"].items():
        lines.append(f"{n:>6} {'numba':>5} {nb['threads']:>7} {'-':>9} {nb['median_s']:8.3f} {nb['steps_per_s']:10.3g} "
                     f"{nb['steps_per_cpu_s']:11.3g}")
    for p in res["points"]:
        lines.append(f"{p['batch']:>6} {p['lane'] or 'none':>5} {p['devices']:>7} {p['compile_s']:9.1f} "
                     f"{p['median_s']:8.3f} {p['steps_per_s']:10.3g} {p['steps_per_cpu_s']:11.3g} "
                     f"{p['over_whole']:7.2f} {p.get('over_numba', float('nan')):7.2f} "
                     f"{p.get('over_numba_per_cpu_s', float('nan')):10.2f} {p['max_metric_difference']:8.1e}")
    return "\n".join(lines)
