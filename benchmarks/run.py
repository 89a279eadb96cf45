"""The benchmark driver: every measurement in turn (peers, JAX forward per batch size,
NumPy, recompilation, gradient, roofline, horizon sweep) into one JSON-able dict, and
the targets it is judged against (reported, never asserted)."""
from __future__ import annotations

import os
import time

import numpy as np

from jaxusv import examples
from jaxusv.config import Config, ConfigError, load_config
from jaxusv.sim.batch import LANE
from jaxusv.sim.scenario import check_precision

from . import DEFAULT_BATCHES
from .forward import cfg_with, jax_forward, recompilation_check, steps_for
from .gradient import jax_gradients
from .hlo import roofline
from .machine import current_rss_mb, machine
from .peers import numba_forward, numba_peer, numpy_forward, numpy_peer

#: The shipped sweep (:mod:`jaxusv.examples`) of the workload: the Table 2 scenario.
TABLE2 = "paper_waves"
#: --quick: the reduced CI form.
QUICK = dict(batches=(32,), t_final=0.5, repeats=2, numpy_t_final=0.05, horizons=())
#: Targets (reported, never asserted).
TARGETS = {
    "forward_vs_numba_at_4096": 2.0,      # JAX steps/s >= 2x the Numba peer at batch 4096
    "gradient_vs_forward": 0.25,          # reverse-mode steps/s >= 0.25x forward
    "compile_s": 10.0,                    # compile of the batched kernel < 10 s
}


#: The benchmark times the fixed-step kernel, the peers' integrator; the converged (adaptive)
#: mode has its own benchmark, ``python -m benchmarks.converged``.
FIXED_STEP = {"simulation.integrator": "rk4"}


def table2_config(changes=None) -> Config:
    """The workload: the Table 2 scenario of the paper, ``sweeps/paper_waves.toml``, with
    fixed 5 ms RK4 steps (+ ``changes``)."""
    return load_config(examples.path(TABLE2), {**FIXED_STEP, **(changes or {})})


def run_bench(cfg: Config | None = None, batches=DEFAULT_BATCHES, t_final: float | None = None,
              repeats: int = 3, precision: str | None = None, quick: bool = False,
              numpy: bool = True, numba: bool = True, grad: bool | None = None, roof: bool = True,
              recompile: bool = True, numpy_t_final: float = 1.0, grad_batch: int | None = None,
              grad_t_final: float | None = None, horizons=None, numba_threads=None, lane=LANE,
              progress=None) -> dict:
    """Run the benchmark; returns a JSON-able dict (see :func:`format_table`).

    ``grad=None``: the gradient benchmark runs except with ``quick`` (its two compiles
    take minutes on a small machine).  ``lane``: :func:`jaxusv.sim.batch.run_batch`'s block
    width (None: one vmap of each device's share)."""
    say = progress or (lambda *a: None)
    if grad is None:
        grad = not quick
    if quick:
        batches, t_final, repeats = QUICK["batches"], QUICK["t_final"], min(repeats, QUICK["repeats"])
        numpy_t_final = QUICK["numpy_t_final"]
        horizons = QUICK["horizons"] if horizons is None else horizons
    cfg = cfg if cfg is not None else table2_config()
    full_t = cfg.simulation.t_final
    cfg = cfg_with(cfg, steps_for(cfg, t_final) if t_final else None, precision)
    prec = cfg.simulation.precision
    check_precision(prec)
    batches = [int(b) for b in batches]
    if not batches or min(batches) < 1 or repeats < 1:
        raise ConfigError("bench: --batch sizes and --repeats must be >= 1", key="--batch" if repeats >= 1 else "--repeats")
    res = {"kind": "bench", "quick": quick,
           "scenario": {"law": cfg.controller.law, "trajectory": cfg.trajectory.kind, "waves": cfg.waves.enabled,
                        "sampling": cfg.controller.sampling, "dt": cfg.simulation.dt,
                        "t_final": cfg.simulation.t_final, "full_t_final": full_t,
                        "n_steps": int(round(cfg.simulation.t_final / cfg.simulation.dt)),
                        "full_n_steps": int(round(full_t / cfg.simulation.dt)),
                        "extrapolated": cfg.simulation.t_final < full_t,
                        "batched": "per-trajectory wave keys keys_for(0, i); all other parameters shared"},
           "machine": machine(prec), "repeats": repeats, "lane": lane, "rss_baseline_mb": current_rss_mb()}
    n_full = res["scenario"]["full_n_steps"]
    phases = res["phase_s"] = {}
    clock = [time.perf_counter()]

    def lap(name):
        now = time.perf_counter()
        phases[name] = now - clock[0]
        clock[0] = now

    nb_mod, nb_why = (numba_peer() if numba else (None, "not requested"))
    res["numba"] = {"available": nb_mod is not None, "why_not": nb_why}
    if nb_mod is not None:
        say("numba: compiling (or loading the cached kernel) ...")
        res["numba"].update(version=nb_mod._numba.__version__, compile_or_cache_load_s=nb_mod.compile_kernel(),
                            fastmath=sorted(nb_mod.FASTMATH), precision="float64")
        res["numba"]["threading_layer"] = nb_mod._threading_layer()
    lap("numba_compile")

    rows, compiled_small = [], None
    for n in batches:
        say(f"jax: batch {n}, {res['scenario']['n_steps']} steps: compile + {repeats} runs ...")
        row = {"batch": n}
        row["jax"], compiled = jax_forward(cfg, n, repeats, lane=lane)
        if n == min(batches):
            compiled_small = compiled
        del compiled
        row["jax"]["wall_full_horizon_s"] = n * n_full / row["jax"]["steps_per_s"]
        if nb_mod is not None:
            say(f"numba: batch {n} ...")
            row["numba"] = numba_forward(nb_mod, cfg, n, repeats, numba_threads)
            row["numba"]["wall_full_horizon_s"] = n * n_full / row["numba"]["steps_per_s"]
            row["jax_over_numba"] = row["jax"]["steps_per_s"] / row["numba"]["steps_per_s"]
            # per CPU-second (process CPU time, all threads): less sensitive to a loaded machine
            row["jax_over_numba_per_cpu_s"] = row["jax"]["steps_per_cpu_s"] / row["numba"]["steps_per_cpu_s"]
        rows.append(row)
    res["rows"] = rows
    lap("forward")
    res["machine"]["numba_threads"] = rows[0]["numba"]["threads"] if nb_mod is not None else None

    if numpy:
        np_mod, np_why = numpy_peer()
        res["numpy"] = {"available": np_mod is not None, "why_not": np_why}
        if np_mod is not None:
            t_np = min(cfg.simulation.t_final, numpy_t_final)
            say(f"numpy: one trajectory, {t_np:g} s ...")
            res["numpy"].update(numpy_forward(np_mod, cfg, t_np, repeats))
            sps = res["numpy"]["steps_per_s"]
            for row in rows:
                row["numpy_extrapolated_wall_s"] = row["batch"] * res["scenario"]["n_steps"] / sps
                row["jax_over_numpy"] = row["jax"]["steps_per_s"] / sps
    else:
        res["numpy"] = {"available": False, "why_not": "not requested"}
    lap("numpy")

    if recompile:
        say("jax: recompilation check (numeric config changes) ...")
        res["recompilation"] = recompilation_check(cfg, min(batches), lane)
        lap("recompilation")

    if not grad:
        res["gradient_skipped"] = "--quick (use --grad to include it)" if quick else "not requested"
    if grad:
        gb = grad_batch or min(batches)
        gt = grad_t_final or cfg.simulation.t_final
        cg = cfg_with(cfg, steps_for(cfg, gt))
        reuse = next((r["jax"] for r in rows if r["batch"] == gb), None) \
            if cg.simulation.t_final == cfg.simulation.t_final else None
        say(f"jax: gradients, batch {gb}, {cg.simulation.t_final:g} s ...")
        res["gradient"] = jax_gradients(cg, gb, repeats, forward=reuse)
        lap("gradient")

    if roof:
        say("jax: roofline (cost analysis at three horizons) ...")
        big = max(rows, key=lambda r: r["batch"])["jax"]["steps_per_s"]
        n_steps = res["scenario"]["n_steps"]
        small = min(rows, key=lambda r: r["batch"])["jax"]
        whole = lane is None or small["batch"] // small["devices"] <= lane  # compiled as one vmap a device
        reuse = (n_steps, compiled_small) if whole and n_steps % cfg.simulation.record_every == 0 else None
        res["roofline"] = roofline(cfg, min(batches), big, res["machine"]["peak"], reuse)
        res["roofline"]["throughput_batch"] = max(batches)
        lap("roofline")

    if horizons:
        res["horizon_sweep"] = horizon_sweep(cfg, min(batches), horizons, repeats, nb_mod, say, rows, lane)
        lap("horizon_sweep")

    res["targets"] = targets(res)
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    res["machine"]["load_average_end"] = list(load) if load else None
    res["machine"]["shared"] = bool(load and max(load[0], (res["machine"]["load_average_start"] or [0])[0])
                                    > 0.5 * res["machine"]["cores"] + 0.5)
    return res


def horizon_sweep(cfg, n, horizons, repeats, nb_mod, say, rows, lane=LANE) -> dict:
    """Wall time against horizon at batch n (JAX compiled per horizon; Numba too)."""
    pts = []
    for T in sorted(set(steps_for(cfg, h) for h in horizons)):
        c = cfg.updated({"simulation.t_final": T})
        say(f"jax: horizon {T:g} s, batch {n} ...")
        reuse = next((r for r in rows if r["batch"] == n and r["jax"]["n_steps"] == round(T / cfg.simulation.dt)), None)
        j = reuse["jax"] if reuse else jax_forward(c, n, repeats, lane=lane)[0]
        pt = {"t_final": T, "n_steps": j["n_steps"], "jax_median_s": j["median_s"], "jax_cpu_s": j["median_cpu_s"]}
        if nb_mod is not None:
            nb = reuse["numba"] if reuse and "numba" in reuse else numba_forward(nb_mod, c, n, repeats)
            pt["numba_median_s"], pt["numba_cpu_s"] = nb["median_s"], nb["median_cpu_s"]
        pts.append(pt)
    out = {"batch": n, "points": pts}
    for who in ("jax", "numba"):
        for kind, key in (("", f"{who}_median_s"), ("_cpu", f"{who}_cpu_s")):
            if len(pts) >= 2 and all(key in p for p in pts):
                x = np.array([p["t_final"] for p in pts])
                y = np.array([p[key] for p in pts])
                slope, icpt = np.polyfit(x, y, 1)
                r2 = 1 - np.sum((y - (slope * x + icpt)) ** 2) / max(np.sum((y - y.mean()) ** 2), 1e-300)
                out[who + kind] = {"slope_s_per_s": slope, "intercept_s": icpt, "r2": r2}
    return out


def targets(res: dict) -> dict:
    """Each target of :data:`TARGETS` with what was measured and whether it is met."""
    out = {}
    rows = res["rows"]
    at4096 = next((r for r in rows if r["batch"] == 4096 and "jax_over_numba" in r), None)
    if at4096:
        out["forward_vs_numba_at_4096"] = {"target": ">= 2", "measured": at4096["jax_over_numba"],
                                           "met": at4096["jax_over_numba"] >= TARGETS["forward_vs_numba_at_4096"]}
    g = res.get("gradient")
    if g:
        rel = g["reverse_mode"]["relative_to_forward"]
        out["gradient_vs_forward"] = {"target": ">= 0.25 (reverse mode)", "measured": rel,
                                      "met": rel >= TARGETS["gradient_vs_forward"]}
    worst = max(r["jax"]["compile_s"] for r in rows)
    out["compile_s"] = {"target": "< 10 s", "measured": worst, "met": worst < TARGETS["compile_s"]}
    rc = res.get("recompilation")
    if rc:
        out["no_recompilation"] = {"target": "no recompilation on numeric changes",
                                   "measured": f"{rc['traces']} traces, {rc['backend_compiles']} backend compiles",
                                   "met": not rc["recompiled"]}
    return out
