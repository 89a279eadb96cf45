"""What XLA compiled: a census of the step loop in the HLO text (fusions, dots, nested
loops and where they come from), and the roofline from XLA's cost analysis."""
from __future__ import annotations

import dataclasses
import os
import re

import numpy as np

from jaxusv.config import Config
from jaxusv.sim import batch, scenario


_HEADER = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s+\(.*\)\s+->\s+.*\{\s*$")
_OPCODE = re.compile(r"(?:^|\s)([a-z][a-z0-9\-]*)\(")
_TRIVIAL = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}


def _computations(text: str) -> dict:
    comps, cur = {}, None
    for line in text.splitlines():
        if cur is None:
            m = _HEADER.match(line)
            if m:
                cur = m.group(1)
                comps[cur] = []
            continue
        if line.startswith("}"):
            cur = None
            continue
        if " = " in line:
            rest = line.split(" = ", 1)[1]
            m = _OPCODE.search(rest)
            if m:
                comps[cur].append((m.group(1), line))
    return comps


def _stack_frames(text: str) -> dict:
    """stack_frame_id -> "file.py:line function" of the innermost frame (HLO text's
    FileNames / FunctionNames / FileLocations / StackFrames tables, where present)."""
    tables, cur = {"FileNames": {}, "FunctionNames": {}, "FileLocations": {}, "StackFrames": {}}, None
    for line in text.splitlines():
        if line.strip() in tables:
            cur = tables[line.strip()]
            continue
        if cur is None:
            continue
        m = re.match(r"^(\d+)\s+(.*)$", line)
        if not m:
            cur = None
            continue
        cur[int(m.group(1))] = m.group(2)
    files = {k: os.path.basename(v.strip('"')) for k, v in tables["FileNames"].items()}
    funcs = {k: v.strip('"') for k, v in tables["FunctionNames"].items()}
    locs = {}
    for k, v in tables["FileLocations"].items():
        f = re.search(r"file_name_id=(\d+)", v)
        fn = re.search(r"function_name_id=(\d+)", v)
        ln = re.search(r"\bline=(\d+)", v)
        if f and fn and ln:
            locs[k] = f"{files.get(int(f.group(1)), '?')}:{ln.group(1)} {funcs.get(int(fn.group(1)), '?')}"
    out = {}
    for k, v in tables["StackFrames"].items():
        loc = re.search(r"file_location_id=(\d+)", v)
        if loc:
            out[k] = locs.get(int(loc.group(1)), "?")
    return out


def hlo_step_stats(text: str) -> dict:
    """Statistics of the step loop in compiled HLO text: the while body with the most
    instructions is the per-step body; counts its fusions, dots, copies, nested loops."""
    comps = _computations(text)
    whiles = []
    for name, instrs in comps.items():
        for op, line in instrs:
            if op == "while":
                body = re.search(r"body=%?([\w.\-]+)", line)
                trips = re.search(r'"known_trip_count":\{"n":"(\d+)"\}', line)
                if body and body.group(1) in comps:
                    whiles.append((body.group(1), int(trips.group(1)) if trips else None))
    if not whiles:
        return {"found": False}
    body, trips = max(whiles, key=lambda w: len(comps[w[0]]))
    ops = [op for op, _ in comps[body]]
    counts = {op: ops.count(op) for op in sorted(set(ops))}
    nested = []
    executed = sum(1 for op in ops if op not in _TRIVIAL)
    for op, line in comps[body]:
        if op == "while":
            b = re.search(r"body=%?([\w.\-]+)", line).group(1)
            n = re.search(r'"known_trip_count":\{"n":"(\d+)"\}', line)
            n = int(n.group(1)) if n else None
            inner = [o for o, _ in comps.get(b, [])]
            name = re.search(r'op_name="([^"]*)"', line)
            jits = re.findall(r"jit\((\w+)\)", name.group(1)) if name else []
            nontrivial = sum(1 for o in inner if o not in _TRIVIAL)
            nested.append({"trip_count": n, "ops": nontrivial, "fusions": inner.count("fusion"),
                           "op_name": jits[-1] if jits else (name.group(1) if name else None)})
            executed += (n or 1) * nontrivial
    frames = _stack_frames(text)
    sources = {}
    for op, line in comps[body]:
        if op in ("dot", "copy", "fusion"):
            fid = re.search(r"stack_frame_id=(\d+)", line)
            where = frames.get(int(fid.group(1)), "?") if fid else "?"
            sources.setdefault(op, {}).setdefault(where, 0)
            sources[op][where] += 1
    top = {op: dict(sorted(d.items(), key=lambda kv: -kv[1])[:12]) for op, d in sources.items()}
    multi = sum(1 for op, line in comps[body] if op == "fusion" and re.search(r"=\s*\(", line.split("fusion(")[0]))
    return {"found": True, "body": body, "trip_count": trips, "instructions": len(ops),
            "fusions": counts.get("fusion", 0), "multi_output_fusions": multi,
            "dots": counts.get("dot", 0), "copies": counts.get("copy", 0),
            "custom_calls": counts.get("custom-call", 0), "nested_while": nested,
            "ops_executed_per_step": executed, "opcode_counts": counts, "sources": top,
            # loops XLA compiled into one kernel each (jaxusv/xla_flags.py: the small-loop threshold);
            # inside them the ops above run without a dispatch each
            "small_loop_kernels": text.count('xla_cpu_small_call="true"')}


def _cost(compiled) -> dict:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return {k: float(ca.get(k, 0.0)) for k in ("flops", "transcendentals", "bytes accessed")}


def roofline(cfg: Config, n: int, throughput: float | None, peak: dict, reuse=None) -> dict:
    """Flops per vehicle-step from XLA's cost analysis, normalised by comparing horizons.

    Compiles the kernel for N1 steps (a whole number of blocks), 2 N1 and N1 + 1 (one
    remainder step); ``reuse`` = (N1, compiled) skips the first compile.  If F(2 N1) ~ F(N1) the analysis counts a loop body once and the
    flops of one step are F(N1 + 1) - F(N1) (the remainder loop of one step is inlined);
    if it grows linearly, (F(2 N1) - F(N1)) / N1.  Everything is divided by the batch.
    """
    every = cfg.simulation.record_every
    n1 = reuse[0] if reuse else 2 * every
    costs, texts = {}, {}
    if reuse:
        costs[n1] = _cost(reuse[1])
        texts = reuse[1].as_text()
    for steps in (n1, 2 * n1, n1 + 1):
        if steps in costs:
            continue
        s, p = scenario.build(cfg, record=False)
        s = dataclasses.replace(s, n_steps=steps)  # N1 + 1 is no multiple of record_every: no config has it
        axes = batch.shared_axes(p)
        keys = batch.keys_for(0, np.arange(n))
        compiled = batch.run_batch.lower(s, axes, p, keys, lane=None).compile()  # one vmap: one step loop
        costs[steps] = _cost(compiled)
        if steps == n1:
            texts = compiled.as_text()
    f1, f2, f3 = (costs[k]["flops"] for k in (n1, 2 * n1, n1 + 1))
    body_once = abs(f2 - f1) < 0.5 * abs(f3 - f1)
    per = {}
    for key in ("flops", "transcendentals", "bytes accessed"):
        a, b, c3 = costs[n1][key], costs[2 * n1][key], costs[n1 + 1][key]
        per[key] = ((c3 - a) if body_once else (b - a) / n1) / n
    res = {"batch": n, "horizons_steps": [n1, 2 * n1, n1 + 1],
           "raw": {str(k): v for k, v in costs.items()},
           "loop_body_counted_once": bool(body_once),
           "method": ("F(N1+1) - F(N1): XLA counts a while body once; the one-step remainder loop is inlined"
                      if body_once else "(F(2 N1) - F(N1)) / N1: XLA multiplies loop bodies by their trip count"),
           "flops_per_step": per["flops"], "transcendentals_per_step": per["transcendentals"],
           "bytes_accessed_per_step": per["bytes accessed"],
           "arithmetic_intensity": per["flops"] / per["bytes accessed"] if per["bytes accessed"] else None,
           "hlo_step": hlo_step_stats(texts)}
    if throughput:
        achieved = per["flops"] * throughput / 1e9
        res["throughput_steps_per_s"] = throughput
        res["achieved_gflops"] = achieved
        res["peak_gflops"] = peak.get("gflops")
        res["fraction_of_peak"] = achieved / peak["gflops"] if peak.get("gflops") else None
    return res
