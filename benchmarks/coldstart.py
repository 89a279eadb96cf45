"""The cold start of ``jaxusv simulate``: tracing, lowering and XLA's compile of the one
program a config compiles, timed apart (no compilation cache), with the program's size.

    python -m benchmarks.coldstart sweeps/paper_waves.toml --repeat 3

Each repeat traces, lowers and compiles from scratch (a fresh ``Settings`` object each
time defeats JAX's in-memory caches).  ``--run`` also times the compiled run.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

from jaxusv import xla_flags


def measure(path: str, repeat: int, run: bool, changes=None) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxusv.config import load_config
    from jaxusv.sim import simulate as sm
    from jaxusv.sim.scenario import build

    cfg = load_config(path)
    if changes:
        cfg = cfg.updated(changes)
    rows = []
    for i in range(repeat):
        settings, params = build(cfg, None, True)
        # A distinct but equal-behaving Settings each repeat: JAX's trace cache keys on it.
        settings = dataclasses.replace(settings, divergence_bound=settings.divergence_bound + 1e-9 * (i + 1))
        key = sm.trajectory_key(cfg.simulation.seed, 0)
        t0 = time.perf_counter()
        traced = sm.run_one.trace(settings, params, key)
        t1 = time.perf_counter()
        lowered = traced.lower()
        t2 = time.perf_counter()
        compiled = lowered.compile()
        t3 = time.perf_counter()
        row = {"trace_s": t1 - t0, "lower_s": t2 - t1, "compile_s": t3 - t2, "total_s": t3 - t0,
               "stablehlo_chars": len(lowered.as_text()), "hlo_chars": len(compiled.as_text())}
        if run:
            t4 = time.perf_counter()
            jax.block_until_ready(compiled(params, key))
            row["run_s"] = time.perf_counter() - t4
        rows.append(row)
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    return {"runs": rows, "median": med}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.coldstart", description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default="sweeps/paper_waves.toml")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--run", action="store_true", help="also time the compiled run")
    ap.add_argument("--set", dest="changes", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--no-flags", action="store_true", help="leave XLA_FLAGS as they are (no jaxusv.xla_flags.apply)")
    a = ap.parse_args(argv)
    if not a.no_flags:
        xla_flags.apply()
    changes = dict(c.split("=", 1) for c in a.changes) if a.changes else None
    res = measure(a.config, a.repeat, a.run, changes)
    print("median:", json.dumps({k: round(v, 3) for k, v in res["median"].items()}))


if __name__ == "__main__":
    main()
