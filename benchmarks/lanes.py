"""Lane-width sweep: steps/s of the vmapped rollout on one device, fixed-step RK4 and the
adaptive integrator, against how many trajectories run side by side (``--lane-sweep``).

On a GPU the lane width is what fills the device; on a CPU core it trades the per-kernel
dispatch cost (paid once per loop iteration, whatever the width) against the lockstep
waste of the adaptive loop (a vmapped ``while`` runs until its slowest lane is done).
Each point: one jitted ``vmap`` of ``width`` trajectories (own wave keys) on the first
device, compile apart, median wall of ``repeats`` runs.  Reported: hold-interval steps
per second (trajectories x N / wall), and for the adaptive integrator the attempted
substeps per second and the lockstep waste.
"""
from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np

from jaxusv.config import Config


def sweep(cfg: Config, widths, t_final: float, repeats: int = 3, integrators=("rk4", "adaptive"),
          progress=None) -> dict:
    import jax

    from jaxusv.sim.batch import keys_for, shared_axes
    from jaxusv.sim.rollout import rollout
    from jaxusv.sim.scenario import build

    say = progress or (lambda *a: None)
    dev = jax.devices()[0]
    points = []
    for integ in integrators:
        steps = max(1, round(t_final / cfg.simulation.dt))  # nothing recorded: record_every is free
        c = cfg.updated({"simulation.t_final": steps * cfg.simulation.dt, "simulation.record_every": steps,
                         "simulation.integrator": integ})
        s, p = build(c, record=False)
        if s.adaptive:
            s = dataclasses.replace(s, lane_axis="lanes")
        for w in widths:
            say(f"lane sweep: {integ}, width {w}, {s.n_steps} steps ...")
            keys = jax.device_put(keys_for(0, np.arange(w)), dev)
            f = jax.jit(jax.vmap(lambda q, k: rollout(s, q, k), in_axes=(shared_axes(p), 0), axis_name="lanes"))
            t0 = time.perf_counter()
            compiled = f.lower(jax.device_put(p, dev), keys).compile()
            compile_s = time.perf_counter() - t0
            walls = []
            for _ in range(repeats):
                t1 = time.perf_counter()
                out = jax.block_until_ready(compiled(p, keys))
                walls.append(time.perf_counter() - t1)
            wall = statistics.median(walls)
            pt = {"integrator": integ, "width": w, "n_steps": s.n_steps, "compile_s": compile_s, "median_s": wall,
                  "steps_per_s": w * s.n_steps / wall}
            if s.adaptive:
                m = out.metrics
                needed = float(np.sum(np.asarray(m.steps_accepted) + np.asarray(m.steps_rejected)))
                ran = float(np.asarray(out.final.stepper.lockstep)[0]) * w
                pt.update(attempts_per_s=needed / wall, lockstep_waste=1.0 - needed / ran)
            points.append(pt)
    return {"device": f"{dev.platform}:{dev.device_kind}", "t_final": t_final, "points": points}


def format_sweep(res: dict) -> str:
    lines = [f"lane-width sweep on {res['device']} ({res['t_final']:g} s a trajectory):",
             f"{'integrator':<10} {'width':>6} {'compile s':>9} {'wall s':>9} {'steps/s':>11} {'attempts/s':>11} "
             f"{'lockstep':>8}"]
    for p in res["points"]:
        extra = (f"{p['attempts_per_s']:11.4g} {p['lockstep_waste']:8.3f}" if "attempts_per_s" in p
                 else f"{'-':>11} {'-':>8}")
        lines.append(f"{p['integrator']:<10} {p['width']:>6} {p['compile_s']:9.1f} {p['median_s']:9.3f} "
                     f"{p['steps_per_s']:11.4g} " + extra)
    return "\n".join(lines)
