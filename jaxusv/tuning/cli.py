"""``jaxusv tune CONFIG --out DIR`` (or ``--resume DIR``): gain tuning, held-out evaluation, plots.

A run directory holds:

    config.json          the raw config (what --resume reads)
    checkpoint.npz       coordinates z, optax state, iteration, history (atomic, every checkpoint_every)
    history.json         per-iteration cost, input/region terms, gradient, gains, wall time
    tuned_gains.toml     [controller] beta, eps, ks -- the last good gains (also after a NaN stop)
    tuned_config.toml    the resolved config with the tuned gains (a plain run definition)
    summary.json         held-out evaluation (paired differences, 95 % CIs), random search, timing
    held_out/            the held-out Monte Carlo (jaxusv.montecarlo run directory: summary, results.npz)
    loss.png, inputs.png
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .. import commands
from .. import io
from ..config import Config, ConfigError
from .checkpoint import check_resumable


def _args(p, common) -> None:
    p.add_argument("config", nargs="?", help="TOML run definition with a [tuning] section "
                   "(optional with --resume: the run directory holds its config)")
    p.add_argument("--set", dest="changes", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config key, e.g. --set tuning.iterations=50 (repeatable)")
    p.add_argument("--out", help="output directory of a new run")
    p.add_argument("--resume", metavar="DIR", help="continue an interrupted run from its last checkpoint")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty --out directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar or report")


def _header(cfg: Config, status: str) -> str:
    ctl = cfg.controller
    mode = f"{ctl.sampling}" + (f" period={ctl.period:g}s" if ctl.sampling == "sampled" else "")
    return (f"jaxusv tune: law={ctl.law} {mode} dt={cfg.simulation.dt:g}s "
            f"lag={list(cfg.actuator.time_constant)} waves={cfg.waves.enabled}\nstatus: {status}")


def _write_gains(out: Path, cfg: Config, gains: dict, status: str) -> None:
    from .. import tuning as tu

    tu.write_text(out / "tuned_gains.toml", tu.gains_fragment(gains, _header(cfg, status)))
    tu.write_text(out / "tuned_config.toml", tu.toml_text(tu.tuned_config(cfg, gains), _header(cfg, status)))


def _recorded(pb, z, index: int, horizon: float) -> dict:
    """Recorded t, tau of held-out sample ``index`` with coordinates z."""
    import jax

    from .. import tuning as tu
    from ..sim.simulate import run_one

    s = tu.tuning_settings(pb.cfg, horizon, record=True)
    smp = tu.samples(pb.base, pb.seed, [tu.HELD_OUT_OFFSET + index], pb.tc.perturbation)
    vessel = jax.tree_util.tree_map(lambda a: a[0], smp.vessels)
    gains = tu.with_gains(pb.base.gains, pb.space.anchor, z)
    out = run_one(s, pb.base._replace(vessel=vessel, gains=gains), smp.keys[0])
    return {"t": np.asarray(out.record.t), "tau": np.asarray(out.record.tau)}


def run(cfg: Config, out, resume: bool = False, force: bool = False, quiet: bool = False) -> dict:
    """Tune, evaluate on held-out samples, write the run directory; returns summary.json's content."""
    from .. import tuning as tu
    from . import plots as tp

    out = Path(out)
    if resume:
        io.prepare_dir(out, force=True)  # claim it: no second writer while we resume
        check_resumable(out / "checkpoint.npz", cfg)  # a refused resume changes nothing in the directory
    else:
        io.prepare_dir(out, force)
    io.write_json(out / "config.json", cfg.raw)  # on resume: with any --set changes (e.g. more iterations)
    pb = tu.problem(cfg)
    tc = pb.tc
    work = tu.work.estimate(cfg, tc)  # refused in Tuning.check if it cannot finish or fit
    if not quiet:
        for note in pb.notes + (f"tuning: {work.describe()}",):
            print(note, flush=True)
    t_start = time.perf_counter()
    try:
        res = tu.optimise(pb, out / "checkpoint.npz", resume=resume, progress=not quiet)
    except tu.TuningStopped as e:
        gains = tu.gains_dict(pb.space, pb.base.gains, e.z)
        _write_gains(out, cfg, gains, str(e))
        io.write_json(out / "history.json", e.history)
        if e.history and len(e.history) > 1:
            tp.loss_figure(e.history, title=str(e)[:120]).savefig(out / "loss.png", dpi=120)
        io.write_json(out / "summary.json", {"kind": "tune", "status": str(e), "tuned_gains": gains,
                                             "history_length": len(e.history), "config": cfg.to_dict(),
                                             "provenance": io.provenance([pb.seed])})
        raise
    io.write_json(out / "history.json", res.history)
    _write_gains(out, cfg, res.gains, res.status)
    walls = [h["wall_s"] for h in res.history if not h.get("failed")]

    search = None
    budget = sum(h["rollouts"] for h in res.history)
    if tc.random_search and budget > 0:
        if not quiet:
            print(f"random search: {budget // tc.seeds_per_iteration} candidates x {tc.seeds_per_iteration} samples "
                  f"({budget} rollouts, the tuner's budget)", flush=True)
        search = tu.random_search(pb, budget)

    evaluation = None
    if tc.eval_trajectories > 0:
        cands = {"initial": pb.space.z_config, "tuned": res.z}
        if search is not None:
            cands["random_search"] = search["z"]
        if not quiet:
            print(f"held-out evaluation: {tc.eval_trajectories} trajectories x {len(cands)} gain sets", flush=True)
        evaluation = tu.held_out(pb, cands, montecarlo_dir=out / "held_out")
        horizon = evaluation["horizon"]
        recs = {"initial": _recorded(pb, pb.space.z_config, 0, horizon), "tuned": _recorded(pb, res.z, 0, horizon)}
        tp.inputs_figure(recs, cfg.controller.tau_max,
                         title=f"held-out trajectory 0 ({cfg.controller.law}, {cfg.controller.sampling}, "
                               f"dt={cfg.simulation.dt:g} s)").savefig(out / "inputs.png", dpi=120)
    held = {k: v["cost"] for k, v in evaluation["summary"].items()} if evaluation else None
    tp.loss_figure(res.history, title=f"{cfg.controller.law} {cfg.controller.sampling}, mode={tc.mode}, "
                   f"B={tc.seeds_per_iteration}, horizon={pb.settings.t_final:g} s",
                   held_out=held, held_out_horizon=evaluation["horizon"] if evaluation else None
                   ).savefig(out / "loss.png", dpi=120)

    summary = {
        "kind": "tune", "status": res.status,
        "mode": {"gradient": tc.mode, "sampling": cfg.controller.sampling, "dt": cfg.simulation.dt,
                 "period": cfg.controller.period if cfg.controller.sampling == "sampled" else None,
                 "lag": list(cfg.actuator.time_constant), "law": cfg.controller.law, "waves": cfg.waves.enabled,
                 "precision": cfg.simulation.precision, "horizon": pb.settings.t_final,
                 "checkpoint_block_steps": pb.settings.block,
                 "estimators": {k: sum(h["estimator"] == k for h in res.history)
                                for k in sorted({h["estimator"] for h in res.history})},
                 "fallbacks": sum(bool(h["fallback_reason"]) and h["estimator"] in ("fd", "es") for h in res.history),
                 "region_refusals": sum(not h["accepted"] for h in res.history)},
        "barrier": pb.barrier._asdict() if pb.barrier is not None else None, "notes": list(pb.notes),
        "final_check": res.final_check,
        "space": {"labels": list(pb.space.labels), "anchor": tu.as_lists(pb.space.anchor),
                  "lo": tu.as_lists(pb.space.lo), "hi": tu.as_lists(pb.space.hi),
                  "beta_bound": pb.space.beta_bound, "ks_min": pb.space.ks_min, 
                  "eps_max": pb.space.eps_max if np.isfinite(pb.space.eps_max) else None},
        "initial_gains": tu.gains_dict(pb.space, pb.base.gains, pb.space.z_config), "tuned_gains": res.gains,
        "start_gains": tu.gains_dict(pb.space, pb.base.gains, pb.space.z0),
        "iterations": len(walls), "rollouts": budget, "work_estimate": {**work._asdict(), "total": work.total},
        "timing": {"loop_wall_s": res.wall_s, "total_wall_s": time.perf_counter() - t_start,
                   "first_iteration_s": walls[0] if walls else None,
                   "median_iteration_s": float(np.median(walls[1:])) if len(walls) > 1 else None},
        "random_search": search, "held_out": evaluation, "config": cfg.to_dict(),
        "provenance": io.provenance([pb.seed]),
    }
    io.write_json(out / "summary.json", summary)
    return summary


def _fmt_pair(p: dict) -> str:
    lo, hi = p["pct_ci95"]
    return f"{p['pct']:+.1f} % [{lo:+.1f}, {hi:+.1f}]"


def format_report(summary: dict) -> str:
    g0, g1 = summary["initial_gains"], summary["tuned_gains"]
    f = lambda g: f"beta={[round(x, 4) for x in g['beta']]} eps={g['eps']:.4g} ks={[round(x, 4) for x in g['ks']]}"
    t, m = summary["timing"], summary["mode"]
    used = ", ".join(f"{k} {v}" for k, v in m["estimators"].items())
    lines = [f"status: {summary['status']}",
             f"{summary['iterations']} iterations ({used}; {m['region_refusals']} refused for region keeping), "
             f"median {t['median_iteration_s'] or float('nan'):.2f} s/iteration (first {t['first_iteration_s'] or 0:.1f} s)",
             f"initial: {f(g0)}", f"tuned:   {f(g1)}"]
    if summary.get("barrier"):
        lines.insert(1, f"barrier: eps <= {summary['space']['eps_max']:.4g} (eps_max {summary['barrier']['eps_max']:.4g} "
                        f"x margin; docs/TUNING.md)")
    rs = summary.get("random_search")
    if rs:
        lines.append(f"random search ({rs['candidates']} candidates): {f(rs['gains'])}")
    ev = summary.get("held_out")
    if ev:
        s = ev["summary"]
        lines.append(f"held-out ({ev['n']} trajectories, {ev['horizon']:g} s):")
        for name, v in s.items():
            rms = ", ".join(f"{x:.3g}" for x in v["rms_tau"]) if v["rms_tau"] else "-"
            lines.append(f"  {name:>13}: cost {v['cost']:.4g} (input {v['input']:.4g}, region {v['region']:.3g}), "
                         f"RMS tau [{rms}], entered {v['entered']}/{ev['n']} (first at {v['first_entry_time']:.3g} s), "
                         f"in-region after entry {v['keep']:.3f}, left after entry {v['leave_probability']:.2f}")
        for name, p in ev["paired"].items():
            if name == "tuned_vs_random_search":
                lines.append(f"  tuned vs random search: cost {_fmt_pair(p['cost'])}")
                continue
            k = p["in_region_fraction_after_entry"]
            lines.append(f"  {name} vs initial: cost {_fmt_pair(p['cost'])}, input {_fmt_pair(p['input'])}, "
                         f"in-region after entry (never entered = 0) {k['diff']:+.3f} "
                         f"[{k['ci95'][0]:+.3f}, {k['ci95'][1]:+.3f}], "
                         f"left after entry {p['left_after_entry']['diff']:+.2f} "
                         f"[{p['left_after_entry']['ci95'][0]:+.2f}, {p['left_after_entry']['ci95'][1]:+.2f}]")
    return "\n".join(lines)


@commands.command("tune", "tune beta, eps, K_s by gradients of the closed-loop cost ([tuning] section)", _args)
def cmd_tune(args) -> int:
    import sys

    from .. import tuning as tu
    from ..config import load_config, parse_assignments

    if bool(args.out) == bool(args.resume):
        raise ConfigError("tune: give either --out DIR (new run) or --resume DIR")
    changes = parse_assignments(args.changes)
    if args.resume:
        path = Path(args.resume) / "config.json"
        try:
            raw = json.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"--resume: {path} not found (not a tuning run directory)") from None
        cfg = load_config(args.config) if args.config else Config.from_dict(raw)
        if changes:
            cfg = cfg.updated(changes)
    elif args.config is None:
        raise ConfigError("tune: a CONFIG file is needed for a new run")
    else:
        cfg = load_config(args.config, changes)
    out = args.out or args.resume
    try:
        summary = run(cfg, out, resume=bool(args.resume), force=args.force, quiet=args.quiet)
    except tu.TuningStopped as e:
        print(f"jaxusv: error: {e}; last good gains in {Path(out) / 'tuned_gains.toml'}", file=sys.stderr)
        return tu.EXIT_NONFINITE
    if not args.quiet:
        print(format_report(summary))
        print(f"-> {out}")
    return 0


__all__ = ["cmd_tune", "run", "format_report"]
