"""The benchmark's outputs: the text table printed by ``python -m benchmarks`` and the plots
(Matplotlib figures built without pyplot)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure


def _g(x, fmt="{:.3g}"):
    return "-" if x is None else fmt.format(x)


def format_table(res: dict) -> str:
    """The human-readable report of :func:`benchmarks.run.run_bench`'s result (also read back from JSON)."""
    sc, mc = res["scenario"], res["machine"]
    lines = []
    ext = (f"; timed over {sc['t_final']:g} s, {sc['full_t_final']:g} s walls EXTRAPOLATED"
           if sc["extrapolated"] else "")
    lines.append(f"python -m benchmarks: {sc['law']} {sc['sampling']}, waves={'on' if sc['waves'] else 'off'}, "
                 f"trajectory {sc['trajectory']}, dt={sc['dt']:g} s, {sc['n_steps']} steps/trajectory{ext}"
                 + (f"; run_batch lane {res['lane'] or 'none'}" if "lane" in res else ""))
    nb = res["numba"]
    lines.append(f"device {mc['device']} ({mc['cpu_model']}, {mc['cores']} cores, {' '.join(mc['simd'])}); "
                 f"JAX {mc['jax']} {mc['precision']}; "
                 + (f"Numba {nb['version']} float64, {mc.get('numba_threads')} threads, fastmath "
                    f"{','.join(nb['fastmath'])}" if nb["available"] else f"Numba peer unavailable: {nb['why_not']}"))
    la = mc.get("load_average_start")
    if la:
        lines.append(f"load average {la[0]:.2f} at start, {(mc.get('load_average_end') or [0])[0]:.2f} at end"
                     + (" -- SHARED machine: timings are noisy" if mc.get("shared") else ""))
    lines.append("")
    hdr = (f"{'batch':>6} | {'JAX steps/s':>11} | {'Numba steps/s':>13} | {'JAX/Numba':>9} | {'JAX/NumPy':>9} | "
           f"{'compile s':>9} | {'JAX RSS MB':>10} | {'Numba RSS MB':>12} | {'JAX cpu/wall':>12} | "
           f"{'JAX wall ' + format(sc['full_t_final'], 'g') + ' s':>14}")
    lines.append(hdr)
    lines.append("-" * len(hdr))
    for r in res["rows"]:
        j, n = r["jax"], r.get("numba", {})
        lines.append(f"{r['batch']:>6} | {_g(j['steps_per_s']):>11} | {_g(n.get('steps_per_s')):>13} | "
                     f"{_g(r.get('jax_over_numba')):>9} | {_g(r.get('jax_over_numpy')):>9} | "
                     f"{j['compile_s']:>9.2f} | {j['peak_rss_mb']:>10.0f} | {_g(n.get('peak_rss_mb'), '{:.0f}'):>12} | "
                     f"{j['cpu_utilisation']:>12.2f} | {_g(j['wall_full_horizon_s'], '{:.1f}'):>14}"
                     + (" (extrap.)" if sc["extrapolated"] else ""))
    if res["numba"].get("available") and any("jax_over_numba_per_cpu_s" in r for r in res["rows"]):
        lines.append("per CPU-second (process CPU time of all threads; robust to other load): "
                     + "; ".join(f"batch {r['batch']}: JAX {r['jax']['steps_per_cpu_s']:.3g}, Numba "
                                 f"{r['numba']['steps_per_cpu_s']:.3g}, ratio {r['jax_over_numba_per_cpu_s']:.3g}"
                                 for r in res["rows"] if "jax_over_numba_per_cpu_s" in r))
    lines.append(f"(median of {res['repeats']} runs; compile excluded; RSS = peak during the measurement, "
                 f"process baseline {_g(res.get('rss_baseline_mb'), '{:.0f}')} MB; "
                 f"Numba compile/cache load {_g(nb.get('compile_or_cache_load_s'), '{:.1f}')} s)")
    if any(r["jax"].get("compile_from_cache") for r in res["rows"]):
        lines.append("compile s: loaded from the persistent compilation cache, not compiled "
                     "(JAXUSV_COMPILATION_CACHE=off times XLA's compile)")
    npy = res.get("numpy", {})
    if npy.get("available"):
        lines.append(f"NumPy peer: {npy['steps_per_s']:.3g} steps/s (1 trajectory, {npy['n_steps']} steps, 1 core); "
                     f"batch/horizon figures EXTRAPOLATED linearly")
    else:
        lines.append(f"NumPy peer: unavailable ({npy.get('why_not')})")
    g = res.get("gradient")
    if not g:
        lines.append(f"gradient: skipped ({res.get('gradient_skipped', 'not requested')})")
    if g:
        fp = g["forward_pass"]
        lines.append(f"gradient of J(beta, eps, ks) [{g['cost']}], batch {g['batch']}, {fp['n_steps']} steps: "
                     f"forward pass {fp['steps_per_s']:.3g} steps/s")
        for mode in ("reverse", "forward"):
            m = g[f"{mode}_mode"]
            lines.append(f"  {mode:>7}: {m['steps_per_s']:.3g} steps/s = {m['relative_to_forward']:.3f} x forward "
                         f"(compile {m['compile_s']:.1f} s, RSS {m['peak_rss_mb']:.0f} MB; {m['how']})")
        num = lambda x: float("nan") if x is None else x  # NaN comes back from JSON as null
        gmax = max(abs(num(x)) for x in g["reverse_mode"]["gradient"])
        lines.append(f"  J = {num(g['reverse_mode']['value']):.4g}, max |dJ/dtheta| = {gmax:.3g}; modes agree to "
                     f"{num(g['modes_agree_rel']):.1e} (relative)")
        if not np.isfinite(gmax):
            lines.append("  (the gradient is not finite: from the Table 2 start the saturated approach is locally "
                         "unstable and pathwise derivatives overflow; only the throughput is measured here, "
                         "correctness is tested on smooth cases in tests/test_gradients.py)")
    rf = res.get("roofline")
    if rf:
        lines.append(f"roofline: {rf['flops_per_step']:.0f} flops, {rf['transcendentals_per_step']:.0f} "
                     f"transcendentals, {rf['bytes_accessed_per_step']:.0f} bytes accessed per vehicle-step "
                     f"(XLA cost analysis; {rf['method']})")
        if rf.get("achieved_gflops") is not None:
            pk = res["machine"]["peak"]
            lines.append(f"  achieved {rf['achieved_gflops']:.3g} GFLOP/s at batch {rf['throughput_batch']} = "
                         f"{100 * (rf['fraction_of_peak'] or 0):.2f} % of {_g(pk['gflops'])} GFLOP/s peak "
                         f"[{pk['how']}]")
        h = rf["hlo_step"]
        if h.get("found"):
            nest = ", ".join(f"{w['op_name']} x{w['trip_count']} ({w['ops']} ops)" for w in h["nested_while"])
            mof = h.get("multi_output_fusions")
            mof = "" if mof is None else (f" ({mof} multi-output)" if mof else
                                          " (none multi-output: XLA_FLAGS lacks jaxusv's fusion option, see jaxusv/xla_flags.py)")
            lines.append(f"  HLO step body: {h['instructions']} instructions, {h['fusions']} fusions{mof}, {h['dots']} dots, "
                         f"{h['copies']} copies, {h['custom_calls']} custom-calls; nested loops: {nest or 'none'}; "
                         f"~{h['ops_executed_per_step']} kernels executed per step")
    rc = res.get("recompilation")
    if rc:
        lines.append(f"recompilation on numeric changes ({', '.join(rc['changed'])}): "
                     f"{'YES' if rc['recompiled'] else 'none'} ({rc['traces']} traces, "
                     f"{rc['backend_compiles']} backend compiles)")
    hs = res.get("horizon_sweep")
    if hs:
        for who in ("jax", "numba"):
            if who in hs:
                fit, cpu = hs[who], hs.get(who + "_cpu")
                lines.append(f"wall vs horizon ({who}, batch {hs['batch']}): {fit['slope_s_per_s']:.3g} s per simulated s, "
                             f"intercept {fit['intercept_s']:.3g} s, R^2 = {fit['r2']:.5f}"
                             + (f"; CPU time: R^2 = {cpu['r2']:.5f}, intercept {cpu['intercept_s']:.3g} s" if cpu else ""))
    lines.append("targets (reported, not asserted):")
    for k, t in res["targets"].items():
        meas = t["measured"]
        meas = f"{meas:.3g}" if isinstance(meas, float) else meas
        lines.append(f"  {k}: {t['target']}: measured {meas} -> {'met' if t['met'] else 'NOT met'}")
    return "\n".join(lines)


def write_plots(res: dict, folder) -> list:
    """throughput_vs_batch.png and (with a horizon sweep) wall_vs_horizon.png."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    rows = res["rows"]
    b = [r["batch"] for r in rows]
    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot()
    ax.plot(b, [r["jax"]["steps_per_s"] for r in rows], "o-", color="C0", label=f"JAX ({res['machine']['precision']})")
    if all("numba" in r for r in rows):
        ax.plot(b, [r["numba"]["steps_per_s"] for r in rows], "s-", color="C1", label="Numba peer (float64)")
    if res.get("numpy", {}).get("available"):
        ax.axhline(res["numpy"]["steps_per_s"], color="grey", ls="--", label="NumPy peer (1 trajectory)")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("batch size (trajectories)")
    ax.set_ylabel("vehicle-steps per second")
    ax.set_title(f"throughput, {res['scenario']['n_steps']} steps, {res['machine']['cores']} cores")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    p = folder / "throughput_vs_batch.png"
    fig.savefig(p, dpi=120)
    written.append(str(p))
    hs = res.get("horizon_sweep")
    if hs and len(hs["points"]) >= 2:
        fig = Figure(figsize=(6, 4))
        ax = fig.add_subplot()
        x = np.array([q["t_final"] for q in hs["points"]])
        for who, mark, colour in (("jax", "o", "C0"), ("numba", "s", "C1")):
            key = f"{who}_median_s"
            if all(key in q for q in hs["points"]):
                ax.plot(x, [q[key] for q in hs["points"]], mark, color=colour, label=f"{who} (batch {hs['batch']})")
                if who in hs:
                    xx = np.linspace(0, x.max(), 50)
                    ax.plot(xx, hs[who]["slope_s_per_s"] * xx + hs[who]["intercept_s"], "-", color=colour,
                            alpha=0.6, label=f"{who} fit, R^2={hs[who]['r2']:.4f}")
        ax.set_xlabel("simulated horizon (s)")
        ax.set_ylabel("wall time (s)")
        ax.set_title("wall time against horizon (compile excluded)")
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        p = folder / "wall_vs_horizon.png"
        fig.savefig(p, dpi=120)
        written.append(str(p))
    return written
