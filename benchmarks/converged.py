"""Converged continuous mode (R15) against today's 5 ms fixed-step RK4: same process,
same seeds, same vmapped batch.

    python -m benchmarks.converged --seeds 64 --law nttc --t-final 200 [--out converged.json]

Reports, per integrator: compile time (separate), wall time of the batch, accepted and
rejected steps per trajectory, rejected fraction, lockstep waste (a vmapped while loop
runs every lane until the slowest is done: 1 - attempts the lanes needed / attempts the
batch ran), vector-field evaluations per trajectory, the mean RMS tau, and the cost
ratio adaptive / fixed step.

Measured (shared 2-core x86-64 CPU, load 10-14, NTTC, 8 seeds, 200 s, same process):
rtol = atol = 1e-10 (default): 1.85e6 accepted + 0.41e6 rejected steps per trajectory
(18 % rejected), lockstep waste 5.4 %, 99 s vs 0.80 s for the 5 ms fixed step: 124x;
rtol = atol = 1e-9: 1.22e6 + 0.27e6, 142 s vs 1.52 s in a noisier minute (94x).
The issue's target (20x) is not met: the fast mode needs ~85x the vector-field
evaluations of the 5 ms run (1.36e7 vs 1.6e5 per trajectory) at 1e-10.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

from jaxusv import xla_flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENARIO = os.path.join(ROOT, "sweeps", "paper_waves.toml")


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
            repeat: int = 5) -> dict:
    """The fixed-step run is timed ``repeat`` times (best kept: it is short and a shared
    machine's noise would dominate it), the adaptive run once."""
    import jax
    import numpy as np

    from jaxusv.config import load_config
    from jaxusv.sim.adaptive import PAIRS
    from jaxusv.sim.batch import keys_for, shared_axes
    from jaxusv.sim.integrators import RK4, Adaptive
    from jaxusv.sim.scenario import build

    cfg = load_config(SCENARIO, {"controller.law": law, "simulation.t_final": t_final, "simulation.seed": seed})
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
    return {"device": f"{jax.devices()[0].device_kind} ({platform.processor() or platform.machine()}, "
                      f"{xla_flags.cores()} cores)",
            "law": law, "seeds": seeds, "t_final": t_final, "pair": pair, "rtol": rtol, "atol": atol,
            "rows": rows, "cost_ratio": adapt["wall_s"] / fixed["wall_s"]}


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
    ap = argparse.ArgumentParser(prog="python -m benchmarks.converged", description=__doc__.splitlines()[0])
    ap.add_argument("--law", default="nttc", choices=("nttc", "rc"))
    ap.add_argument("--seeds", type=int, default=64, help="trajectories in the batch (the issue asks 1024)")
    ap.add_argument("--t-final", type=float, default=200.0)
    ap.add_argument("--rtol", type=float, default=None, help="default: the [simulation] default")
    ap.add_argument("--atol", type=float, default=None)
    ap.add_argument("--pair", default="dopri5", choices=("dopri5", "bosh3"))
    ap.add_argument("--out", default=None, help="write the result as JSON here")
    args = ap.parse_args(argv)
    xla_flags.apply()  # what the command line sets, before JAX starts
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxusv.config import Simulation

    res = measure(args.law, args.seeds, args.t_final, args.rtol if args.rtol is not None else Simulation.rtol,
                  args.atol if args.atol is not None else Simulation.atol, args.pair)
    print(format_result(res))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
