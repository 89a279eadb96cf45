"""The converged continuous mode of jaxusv (adaptive Dormand-Prince 5(4)) against its
Numba Dormand-Prince peer (:mod:`benchmarks.numba_dopri5`: same model, pair, tolerances,
PI controller, hold grid and wave noise), and against the 5 ms fixed step, in one process
on one machine.

    python -m benchmarks.converged                       # the full sizes below (32 min on 2 quiet cores)
    python -m benchmarks.converged --single-t-final 10 --seeds 64 --horizons 10 --no-fixed
    python -m benchmarks.converged --fixed-only --seeds 8 --t-final 200   # adaptive / 5 ms RK4 only

Reported, each row the same trajectories on both sides (trajectory i has jaxusv's wave key
i of seed 0; the peer computes the same normals):

* **single trajectory** (``--single-t-final``, default 200 s): ``jaxusv.simulate``'s compiled
  rollout (record on, as ``simulate`` runs it) against the peer's one-thread loop; wall,
  compile (apart), the jaxusv / peer ratio;
* **batched** (``--seeds`` x ``--horizons``, default 64 and 256 seeds, 10 s and 200 s):
  jaxusv's vmapped batch (``--lane`` trajectories a lane group, default the Monte Carlo
  engine's for the adaptive integrator, 64, or the batch per device where that is fewer; the
  batch split over the CPU devices as the engine does) against the peer's ``prange``
  over trajectories; wall, process CPU seconds, trajectories per CPU second (throughput
  per core) and the jaxusv / peer ratio of it;
* per row: vector-field evaluations per trajectory (6 a Dormand-Prince attempt + 1 at each
  hold point), CPU ns per evaluation, lockstep waste (1 - attempts the lanes needed /
  attempts the batch ran; 0 for the peer's independent loops), accepted / rejected steps,
  and the RMS agreement: max over trajectories and components of |rms_tau jaxusv - rms_tau
  peer| / rms_tau peer.  The fast mode chatters (saturated bang-bang), so two float64
  implementations of the same step sequence drift apart by rounding and resolve a few
  switches differently: agreement is at the 1e-6 level, not 1e-12;
* ``--fixed`` (default on): the adaptive run against 5 ms RK4 on ``--fixed-seeds`` seeds over
  ``--t-final`` (the cost of convergence, :func:`measure`).

Targets (reported, never asserted): single trajectory within 2x the peer; batched
throughput per core at least the peer's.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

from jaxusv import xla_flags
from jaxusv.montecarlo import ADAPTIVE_LANE

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENARIO = os.path.join(ROOT, "sweeps", "paper_waves.toml")
TARGETS = {"single_vs_peer": 2.0, "batched_per_core_vs_peer": 1.0}


def _config(law: str, t_final: float, changes=None):
    from jaxusv.config import load_config

    return load_config(SCENARIO, {"controller.law": law, "simulation.t_final": t_final,
                                  "simulation.integrator": "adaptive", **(changes or {})})


def _run(settings, params, keys, axes, repeat: int):
    """(output, compile s, best wall s of ``repeat`` runs)."""
    import jax

    from jaxusv.sim.rollout import rollout

    f = jax.jit(jax.vmap(lambda p, k: rollout(settings, p, k), in_axes=(axes, 0), axis_name="lanes"))
    t0 = time.perf_counter()
    compiled = f.lower(params, keys).compile()
    compile_s, walls = time.perf_counter() - t0, []
    for _ in range(repeat):
        t1 = time.perf_counter()
        out = jax.block_until_ready(compiled(params, keys))
        walls.append(time.perf_counter() - t1)
    return out, compile_s, min(walls)


def measure(law: str, seeds: int, t_final: float, rtol: float, atol: float, pair: str, seed: int = 0,
            repeat: int = 5, changes=None) -> dict:
    """Adaptive against 5 ms fixed-step RK4, same vmapped batch.  The fixed-step run is timed
    ``repeat`` times (best kept: it is short and a shared machine's noise would dominate
    it), the adaptive run once."""
    import jax
    import numpy as np

    from jaxusv.sim.adaptive import PAIRS
    from jaxusv.sim.batch import keys_for, shared_axes
    from jaxusv.sim.integrators import RK4, Adaptive
    from jaxusv.sim.scenario import build

    cfg = _config(law, t_final, {"simulation.seed": seed, **(changes or {})})
    s, p = build(cfg, record=False)
    keys, axes = keys_for(seed, np.arange(seeds)), shared_axes(p)
    n = s.n_steps
    rows = {}
    for name, st in (("rk4 dt=5ms", dataclasses.replace(s, integrator=RK4())),
                     ("adaptive", dataclasses.replace(s, integrator=Adaptive(pair=pair, rtol=rtol, atol=atol),
                                                      lane_axis="lanes"))):
        out, compile_s, wall_s = _run(st, p, keys, axes, 1 if st.adaptive else repeat)
        m = out.metrics
        acc, rej = np.asarray(m.steps_accepted, float), np.asarray(m.steps_rejected, float)
        row = {"compile_s": compile_s, "wall_s": wall_s, "steps_accepted": acc.mean(), "steps_rejected": rej.mean(),
               "rejected_fraction": float(rej.sum() / (acc.sum() + rej.sum())),
               "rms_tau_mean": np.asarray(m.rms_tau).mean(axis=0).tolist(),
               "diverged": int(np.sum(m.diverged)), "intervals_capped": int(np.sum(m.intervals_capped))}
        if st.adaptive:
            stages = len(PAIRS[pair].c) - 1  # new stages an attempt evaluates (FSAL)
            ran = float(np.asarray(out.final.stepper.lockstep)[0])  # the same for every lane
            row.update(lockstep_waste=1.0 - (acc + rej).mean() / ran, attempts_batch_ran=ran,
                       evaluations=float(stages * (acc + rej).mean() + n))  # + k1 at each hold point
        else:
            row.update(lockstep_waste=0.0, evaluations=4.0 * n)
        rows[name] = row
    fixed, adapt = rows["rk4 dt=5ms"], rows["adaptive"]
    return {"device": _device(), "law": law, "seeds": seeds, "t_final": t_final, "pair": pair, "rtol": rtol,
            "atol": atol, "rows": rows, "cost_ratio": adapt["wall_s"] / fixed["wall_s"]}


def _device() -> str:
    import jax

    from .machine import cpu_info

    return f"{jax.devices()[0].device_kind} ({cpu_info()['model']}, {xla_flags.cores()} cores)"


def _evaluations(acc, rej, n_steps):
    """Vector-field evaluations per trajectory: 6 new stages an attempt (FSAL) + k1 at each hold point."""
    return 6.0 * (acc + rej) + n_steps


def _agreement(a, b) -> float:
    """max |a - b| / |b| over trajectories and components (NaN-safe: NaN where either is)."""
    import numpy as np

    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def jax_single(law: str, t_final: float, repeat: int, record: bool = True) -> dict:
    """One trajectory as ``jaxusv.simulate`` runs it (``run_one``, record on); trajectory 0 of seed 0."""
    import jax
    import numpy as np

    from jaxusv.sim.scenario import build
    from jaxusv.sim.simulate import run_one, trajectory_key

    s, p = build(_config(law, t_final), record=record)
    key = trajectory_key(0, 0)
    t0 = time.perf_counter()
    compiled = run_one.lower(s, p, key).compile()
    compile_s = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        out = jax.block_until_ready(compiled(p, key))
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    m = out.metrics
    acc, rej = float(m.steps_accepted), float(m.steps_rejected)
    return {"compile_s": compile_s, "wall_s": statistics.median(walls), "walls": walls,
            "cpu_s": statistics.median(cpus), "steps_accepted": acc, "steps_rejected": rej,
            "evaluations": _evaluations(acc, rej, s.n_steps), "lockstep_waste": 0.0,
            "rms_tau": np.asarray(m.rms_tau)[None].tolist(), "diverged": int(m.diverged),
            "intervals_capped": int(m.intervals_capped)}


def jax_batched(law: str, t_final: float, seeds: int, repeat: int, lane: int | None = None) -> dict:
    """``seeds`` trajectories as the Monte Carlo engine runs them: vmapped lanes of ``lane``
    trajectories (default: ``montecarlo.lane``'s for the adaptive integrator, or the batch per
    device where that is fewer), the lane groups of each device one
    after the other (``lax.map``), the devices side by side (``shard_map``, one program per
    device); wall and process CPU time of the run (compile apart).

    A ``lax.map`` over a batch axis sharded by ``jit`` alone is not split: XLA's partitioner
    runs every lane group on every device (twice the CPU of one device for the same result
    on 2 devices, measured), so the split is explicit."""
    import jax
    import numpy as np
    from jax.sharding import Mesh, PartitionSpec as PS

    from jaxusv.sim.batch import devices_for, keys_for, shared_axes
    from jaxusv.sim.rollout import rollout
    from jaxusv.sim.scenario import build

    s, p = build(_config(law, t_final), record=False)
    s = dataclasses.replace(s, lane_axis="lanes")
    keys = keys_for(0, np.arange(seeds))
    per_dev = -(-seeds // len(jax.local_devices()))
    lane = min(lane or ADAPTIVE_LANE, per_dev)
    groups = -(-seeds // lane)
    devices = devices_for(groups)
    n_dev = len(devices)
    one = jax.vmap(lambda q, k: rollout(s, q, k), in_axes=(shared_axes(p), 0), axis_name="lanes")
    local = lambda q, kk: jax.lax.map(lambda k: one(q, k), kk)  # noqa: E731  (groups of one device, lane)
    f = jax.jit(jax.shard_map(local, mesh=Mesh(np.array(devices), ("d",)), in_specs=(PS(), PS("d")),
                              out_specs=PS("d"), check_vma=False))
    pad = groups * lane - seeds
    ks = keys if not pad else jax.numpy.concatenate([keys, keys[:pad]])
    ks = ks.reshape((groups, lane) + ks.shape[1:])
    t0 = time.perf_counter()
    compiled = f.lower(p, ks).compile()
    compile_s = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        out = jax.block_until_ready(compiled(p, ks))
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    m = jax.tree_util.tree_map(lambda x: np.asarray(x).reshape((groups * lane,) + x.shape[2:])[:seeds], out.metrics)
    ran = np.asarray(out.final.stepper.lockstep).reshape(groups, lane)[:, 0]  # per lane group
    acc, rej = np.asarray(m.steps_accepted, float), np.asarray(m.steps_rejected, float)
    needed = (acc + rej).sum()
    return {"compile_s": compile_s, "wall_s": statistics.median(walls), "walls": walls,
            "cpu_s": statistics.median(cpus), "lane": lane, "devices": n_dev,
            "steps_accepted": float(acc.mean()), "steps_rejected": float(rej.mean()),
            "evaluations": float(_evaluations(acc, rej, s.n_steps).mean()),
            "lockstep_waste": float(1.0 - needed / (ran.sum() * lane)),
            "rms_tau": np.asarray(m.rms_tau).tolist(), "final_eta": np.asarray(m.final_eta).tolist(),
            "diverged": int(np.sum(m.diverged)), "intervals_capped": int(np.sum(m.intervals_capped))}


def peer(mod, law: str, t_final: float, seeds: int, repeat: int, parallel: bool, threads=None) -> dict:
    """The Numba Dopri5 peer on the same trajectories: ``parallel`` (prange) or one thread."""
    import numpy as np

    cfg = _config(law, t_final)
    walls, cpus = [], []
    for _ in range(repeat):
        r = mod.run(cfg, seeds, seed=0, parallel=parallel, threads=threads)
        walls.append(r["wall_s"])
        cpus.append(r["cpu_s"])
    m = r["metrics"]
    acc, rej = np.asarray(m["steps_accepted"]), np.asarray(m["steps_rejected"])
    return {"wall_s": statistics.median(walls), "walls": walls, "cpu_s": statistics.median(cpus),
            "threads": r["threads"], "steps_accepted": float(acc.mean()), "steps_rejected": float(rej.mean()),
            "evaluations": float(_evaluations(acc, rej, r["n_steps"]).mean()), "lockstep_waste": 0.0,
            "rms_tau": np.asarray(m["rms_tau"]).tolist(), "diverged": int(np.sum(m["diverged"])),
            "intervals_capped": int(np.sum(m["intervals_capped"]))}


def _pair_row(kind, t_final, seeds, j, nb) -> dict:
    row = {"kind": kind, "t_final": t_final, "seeds": seeds, "jaxusv": j, "numba": nb,
           "rms_agreement": _agreement(j["rms_tau"], nb["rms_tau"])}
    for side in (j, nb):
        side["cpu_ns_per_evaluation"] = side["cpu_s"] / (seeds * side["evaluations"]) * 1e9
        side["trajectories_per_cpu_s"] = seeds / side["cpu_s"]
    row["wall_ratio"] = j["wall_s"] / nb["wall_s"]
    row["per_core_throughput_ratio"] = j["trajectories_per_cpu_s"] / nb["trajectories_per_cpu_s"]
    return row


def compare(law: str = "nttc", single_t_final: float | None = 200.0, seeds=(64, 256), horizons=(10.0, 200.0),
            repeat: int = 1, lane: int | None = None, threads=None, progress=None) -> dict:
    """jaxusv against the Numba Dopri5 peer: the single trajectory, then every (horizon, seeds)."""
    import os as _os

    from . import numba_dopri5 as nd
    from .machine import machine

    say = progress or (lambda *a: None)
    ok, why = nd.available()
    if not ok:
        raise SystemExit(f"benchmarks.converged: the Numba peer cannot run: {why}")
    res = {"device": _device(), "law": law, "machine": machine("float64"), "rows": [],
           "peer_compile_or_cache_load_s": nd.compile_kernel()}
    if single_t_final:
        say(f"single trajectory, {single_t_final:g} s: jaxusv ...")
        j = jax_single(law, single_t_final, repeat)
        say("single trajectory: numba ...")
        res["rows"].append(_pair_row("single", single_t_final, 1, j, peer(nd, law, single_t_final, 1, repeat, False)))
    for T in horizons:
        for n in seeds:
            say(f"batched {n} x {T:g} s: jaxusv ...")
            j = jax_batched(law, T, n, repeat, lane)
            say(f"batched {n} x {T:g} s: numba ...")
            res["rows"].append(_pair_row("batched", T, n, j, peer(nd, law, T, n, repeat, True, threads)))
    load = _os.getloadavg()
    res["machine"]["load_average_end"] = list(load)
    res["targets"] = targets(res)
    return res


def targets(res: dict) -> dict:
    out = {}
    single = [r for r in res["rows"] if r["kind"] == "single"]
    if single:
        w = single[0]["wall_ratio"]
        out["single_vs_peer"] = {"target": "<= 2 (jaxusv wall / peer wall)", "measured": w,
                                 "met": w <= TARGETS["single_vs_peer"]}
    batched = [r for r in res["rows"] if r["kind"] == "batched"]
    if batched:
        worst = min(r["per_core_throughput_ratio"] for r in batched)
        out["batched_per_core_vs_peer"] = {"target": ">= 1 (trajectories per CPU s, jaxusv / peer)",
                                           "measured": worst, "met": worst >= TARGETS["batched_per_core_vs_peer"]}
    return out


def format_compare(res: dict) -> str:
    m = res["machine"]
    lines = [f"converged mode (dopri5, rtol = atol = 1e-10): jaxusv vs the Numba Dopri5 peer, {res['law']}, "
             f"{res['device']}",
             f"load average at start {m.get('load_average_start')}, end {m.get('load_average_end')}; "
             f"peer compile / cache load {res['peer_compile_or_cache_load_s']:.1f} s",
             f"{'run':<22} {'who':<7} {'compile':>7} {'wall s':>9} {'cpu s':>9} {'traj/cpu s':>10} {'evals/traj':>10} "
             f"{'ns/eval':>8} {'lockstep':>8} {'acc/traj':>9} {'rej/traj':>9}"]
    for r in res["rows"]:
        name = f"{r['kind']} {r['seeds']} x {r['t_final']:g} s"
        for who in ("jaxusv", "numba"):
            x = r[who]
            comp = f"{x['compile_s']:7.1f}" if "compile_s" in x else f"{'-':>7}"
            lines.append(f"{name:<22} {who:<7} {comp} {x['wall_s']:9.3f} {x['cpu_s']:9.3f} "
                         f"{x['trajectories_per_cpu_s']:10.4g} {x['evaluations']:10.4g} {x['cpu_ns_per_evaluation']:8.1f} "
                         f"{x['lockstep_waste']:8.3f} {x['steps_accepted']:9.4g} {x['steps_rejected']:9.4g}")
            name = ""
        lines.append(f"{'':<22} jaxusv/numba: wall {r['wall_ratio']:.2f}x, per-core throughput "
                     f"{r['per_core_throughput_ratio']:.2f}x; RMS agreement {r['rms_agreement']:.2g}"
                     + (f"; lane {r['jaxusv']['lane']} on {r['jaxusv']['devices']} devices" if "lane" in r["jaxusv"] else ""))
    for name, t in res.get("targets", {}).items():
        lines.append(f"target {name}: {t['target']}: measured {t['measured']:.2f} -> {'met' if t['met'] else 'NOT met'}")
    return "\n".join(lines)


def format_result(res: dict) -> str:
    lines = [f"converged mode vs 5 ms fixed step: {res['law']}, {res['seeds']} seeds, {res['t_final']:g} s, "
             f"{res['pair']} rtol={res['rtol']:g} atol={res['atol']:g}, {res['device']}",
             f"{'integrator':<12} {'compile s':>9} {'wall s':>9} {'acc/traj':>10} {'rej/traj':>10} {'rej frac':>8} "
             f"{'lockstep':>8} {'evals/traj':>11}  rms tau (mean)"]
    for name, r in res["rows"].items():
        lines.append(f"{name:<12} {r['compile_s']:9.1f} {r['wall_s']:9.2f} {r['steps_accepted']:10.4g} "
                     f"{r['steps_rejected']:10.4g} {r['rejected_fraction']:8.3f} {r['lockstep_waste']:8.3f} "
                     f"{r['evaluations']:11.4g}  " + " ".join(f"{x:.5g}" for x in r["rms_tau_mean"]))
    lines.append(f"cost ratio (wall, adaptive / fixed step): {res['cost_ratio']:.1f}x")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.converged",
                                 description="The converged continuous mode of jaxusv (adaptive Dormand-Prince 5(4)) "
                                             "against its Numba Dormand-Prince peer")
    ap.add_argument("--law", default="nttc", choices=("nttc", "rc"))
    ap.add_argument("--single-t-final", type=float, default=200.0, help="single-trajectory horizon, s (0: skip)")
    ap.add_argument("--seeds", type=int, nargs="*", default=[64, 256], help="batch sizes of the batched rows")
    ap.add_argument("--horizons", type=float, nargs="*", default=[10.0, 200.0], help="horizons of the batched rows, s")
    ap.add_argument("--lane", type=int, default=None, help="jaxusv lane width (default: the Monte Carlo engine's for the adaptive integrator, "
                    "or the batch per device where that is fewer)")
    ap.add_argument("--threads", type=int, default=None, help="Numba threads (default: all cores)")
    ap.add_argument("--repeat", type=int, default=1, help="timed runs per measurement (median)")
    ap.add_argument("--no-fixed", action="store_true", help="skip the adaptive vs 5 ms RK4 comparison")
    ap.add_argument("--fixed-only", action="store_true", help="only the adaptive vs 5 ms RK4 comparison")
    ap.add_argument("--fixed-seeds", type=int, default=8, help="seeds of the adaptive vs 5 ms RK4 comparison")
    ap.add_argument("--t-final", type=float, default=10.0, help="horizon of the adaptive vs 5 ms RK4 comparison, s")
    ap.add_argument("--rtol", type=float, default=None, help="fixed-step comparison only; default: the [simulation] default")
    ap.add_argument("--atol", type=float, default=None)
    ap.add_argument("--pair", default="dopri5", choices=("dopri5", "bosh3"), help="fixed-step comparison only")
    ap.add_argument("--set", dest="changes", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="fixed-step comparison only: override a key of the Table 2 scenario (repeatable)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)
    for flag, vals in (("--seeds", args.seeds), ("--horizons", args.horizons), ("--repeat", [args.repeat]),
                       ("--fixed-seeds", [args.fixed_seeds]), ("--t-final", [args.t_final])):
        if any(not v > 0 for v in vals):
            ap.error(f"{flag}: must be > 0")
    xla_flags.apply()  # what the command line sets, before JAX starts
    xla_flags.use_all_cores()
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxusv.config import Simulation, parse_assignments

    out = {}
    if not args.fixed_only:
        progress = lambda msg: print(f"[converged] {msg}", flush=True)  # noqa: E731
        out["peer"] = compare(args.law, args.single_t_final or None, args.seeds, args.horizons, args.repeat,
                              args.lane, args.threads, progress)
        print(format_compare(out["peer"]), flush=True)
    if args.fixed_only or not args.no_fixed:
        out["fixed"] = measure(args.law, args.fixed_seeds, args.t_final,
                               args.rtol if args.rtol is not None else Simulation.rtol,
                               args.atol if args.atol is not None else Simulation.atol, args.pair,
                               changes=parse_assignments(args.changes))
        print(format_result(out["fixed"]))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
