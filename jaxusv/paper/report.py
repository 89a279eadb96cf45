"""``jaxusv reproduce`` as a function: run every task, cache the results, write the
figures, table2, sensitivity, claims and an index (:func:`run`); regenerate the reports
from the cache without simulating (:func:`rewrite`)."""
from __future__ import annotations

import dataclasses
import json
import os
import pickle
import time
from pathlib import Path
from typing import Callable, Optional

from .. import io
from ..montecarlo import plots as mc_plots
from .catalogue import FIGURES, GALLERY, make_figures
from .claims import build_claims, claims_md
from .mechanisms import mechanisms
from .scenarios import CACHE, FULL, LAWS, MODES, SENSITIVITY_MODES, STUDY_MODES, Size, alternatives, scenario
from .sensitivity import sensitivity, sensitivity_md
from .table2 import table2, table2_md
from .tasks import calm_task, mc_task, run_tasks, study_task, waves_task


def run(out, size: Size = FULL, *, seed: int = 0, jobs: Optional[int] = None, force: bool = False,
        log: Callable = print, gallery: Optional[Path] = None) -> dict:
    """Run everything into directory ``out`` and return the summary (also in reproduce.json)."""
    t_start = time.perf_counter()
    out = io.prepare_dir(out, force)
    runs = io.make_dir(out / "runs")
    jobs = jobs or min(2, os.cpu_count() or 1)
    log(f"jaxusv reproduce ({size.name}): calm {size.calm_t_final:g} s, waves {size.waves_t_final:g} s, "
        f"{size.mc_seeds} Monte Carlo seeds ({size.converged_seeds} converged), {size.sensitivity_seeds} sensitivity "
        f"seeds, {size.levels} step sizes, "
        f"{jobs} worker thread(s) -> {out}")
    tasks = {}
    for mode in MODES:  # longest first
        tasks[f"montecarlo {mode}"] = (lambda m=mode: mc_task(m, size, seed, runs))
    for law in LAWS:
        tasks[f"calm {law}"] = (lambda l=law: calm_task(l, size, seed))
        tasks[f"waves {law}"] = (lambda l=law: waves_task(l, size, seed))
    for mode in STUDY_MODES:
        for law in LAWS:
            tasks[f"study {law} {mode}"] = (lambda l=law, m=mode: study_task(l, m, size, seed))
    r = run_tasks(tasks, jobs, log)
    t_compute = time.perf_counter() - t_start
    io.atomic_write(runs / CACHE, lambda f: pickle.dump({"size": size, "seed": seed, "results": r}, f))
    return write_reports(out, r, size, seed, jobs=jobs, log=log, gallery=gallery,
                         timing={"compute_time_s": t_compute, "t_start": t_start})


def rewrite(out, log: Callable = print, gallery: Optional[Path] = None) -> dict:
    """Regenerate figures and reports from ``out/runs/tasks.pkl`` (no simulation)."""
    out = Path(out)
    path = out / "runs" / CACHE
    try:
        with open(path, "rb") as f:
            cache = pickle.load(f)
    except FileNotFoundError:
        raise io.OutputError(f"{out}: no runs/{CACHE}; run `jaxusv reproduce --out {out}` first") from None
    except Exception as e:  # truncated, damaged or not a pickle at all
        raise io.OutputError(f"{path}: unreadable ({type(e).__name__}); run `jaxusv reproduce --out {out} --force` "
                             "again") from None
    if not (isinstance(cache, dict) and {"size", "seed", "results"} <= set(cache)
            and isinstance(cache["results"], dict) and isinstance(cache["size"], Size)):
        raise io.OutputError(f"{path}: not the task cache of jaxusv reproduce; run `jaxusv reproduce --out {out} "
                             "--force` again")
    if not all(f"montecarlo {mode}" in cache["results"] for mode in MODES):
        raise io.OutputError(f"{out}: runs/{CACHE} predates the integration modes {', '.join(MODES)}; "
                             f"run `jaxusv reproduce --out {out} --force` again")
    timing = {"t_start": time.perf_counter(), "rewritten": True}
    try:
        old = json.loads((out / "reproduce.json").read_text())
        timing.update(original_wall_time_s=old.get("original_wall_time_s", old.get("wall_time_s")),
                      compute_time_s=old.get("compute_time_s"), jobs=old.get("jobs"))
    except (FileNotFoundError, json.JSONDecodeError):
        pass
    return write_reports(out, cache["results"], cache["size"], cache["seed"], log=log, gallery=gallery, timing=timing)


def write_reports(out: Path, r: dict, size: Size, seed: int, *, jobs: Optional[int] = None, log: Callable = print,
                  gallery: Optional[Path] = None, timing: Optional[dict] = None) -> dict:
    """Figures, tables, claims, sensitivity and the index from the computed results ``r``."""
    timing = dict(timing or {})
    t_start = timing.pop("t_start", time.perf_counter())
    jobs = timing.pop("jobs", None) or jobs
    figdir, runs = out / "figures", out / "runs"
    calm = {law: r[f"calm {law}"] for law in LAWS}
    waves = {law: r[f"waves {law}"] for law in LAWS}
    studies = {(law, mode): r[f"study {law} {mode}"] for law in LAWS for mode in STUDY_MODES}
    mcs = {mode: r[f"montecarlo {mode}"] for mode in MODES}
    sens = {(law, mode): mcs[mode]["sensitivity"][law] for law in LAWS for mode in SENSITIVITY_MODES}

    for name, group in (("calm", calm), ("waves", waves)):
        for law in LAWS:
            d = io.make_dir(runs / f"{name}_{law}")
            io.write_run(d, group[law]["result"], {"convergence": group[law]["status"]})
    log("writing figures")
    figures = make_figures(calm, waves, figdir)
    for mode, mc in mcs.items():
        if mc.get("dir"):
            figures += mc_plots.plot_dir(mc["dir"], figdir / f"mc_{mode}")
    if gallery is not None:
        io.make_dir(gallery)
        make_figures(calm, waves, Path(gallery), dpi=70, only=GALLERY)

    cfg_w, cfg_c = scenario("waves", size=size, seed=seed), scenario("calm", size=size, seed=seed)
    t2 = table2(studies, mcs, waves, size)
    io.write_json(out / "table2.json", t2)
    io.write_text(out / "table2.md", table2_md(t2, cfg_w))
    sj = sensitivity(calm, sens)
    io.write_json(out / "sensitivity.json", {"alternatives": [dataclasses.asdict(a) for a in alternatives(cfg_w)], **sj})
    io.write_text(out / "sensitivity.md", sensitivity_md(sj, size, cfg_w, cfg_c))
    cl = build_claims(calm, waves, t2)
    mech = mechanisms(calm, waves, sj, cfg_w)
    io.write_json(out / "claims.json", {"claims": cl, "mechanisms": mech})
    io.write_text(out / "claims.md", claims_md(cl, mech, size, cfg_c, t2))

    summary = {"kind": "reproduce", "size": dataclasses.asdict(size), "seed": seed, "jobs": jobs,
               "wall_time_s": time.perf_counter() - t_start, **timing,
               "montecarlo_engine": {m: mc["engine"] for m, mc in mcs.items()},
               "verdicts": {c["id"]: c["verdict"] for c in cl},
               "figures": [str(p.relative_to(out)) for p in figures],
               "provenance": io.provenance([seed])}
    io.write_json(out / "reproduce.json", summary)
    io.write_text(out / "README.md", _index_md(summary, figures, out))
    log(f"done in {summary['wall_time_s']:.0f} s: {out / 'table2.md'}, {out / 'claims.md'}, "
        f"{out / 'sensitivity.md'}, {len(figures)} figures")
    return summary


def _index_md(summary: dict, figures: list, out: Path) -> str:
    """DIR/README.md: what was written, with one line per figure."""
    wall = summary.get("original_wall_time_s") or summary["wall_time_s"]
    L = [f"# jaxusv reproduce ({summary['size']['name']})", "",
         f"Wall time {wall:.0f} s on {summary['provenance']['device']} "
         f"({summary['provenance']['cpu_count']} CPUs, {summary['jobs']} worker threads), jax {summary['provenance']['jax']}.", "",
         "- [table2.md](table2.md): Table 2 of the paper next to this reproduction",
         "- [claims.md](claims.md): the paper's claims with evidence and verdicts",
         "- [sensitivity.md](sensitivity.md): how the results move under each alternative resolution of the paper's gaps",
         "- runs/: the single runs (summary.json, trajectories.npz) and the Monte Carlo run directories", "",
         "## Figures", ""]
    for p in figures:
        rel = p.relative_to(out)
        L.append(f"- [{rel}]({rel}): {FIGURES.get(p.name, 'Monte Carlo distribution (jaxusv.montecarlo.plots)')}")
    return "\n".join(L) + "\n"
