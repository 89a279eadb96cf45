"""``jaxusv.tuning.run``: the whole tuning pipeline as one library call.

Tune (the projected optax loop), run random search with the tuner's rollout budget, evaluate the
initial, tuned and random-search gains on held-out samples (through the Monte Carlo engine), and
return a :class:`TuningResult`.  Files are written only when ``out`` is given; ``jaxusv tune`` is
this function plus its report.  A run directory holds:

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
import tempfile
import time
from pathlib import Path
from typing import NamedTuple, Optional

import jax
import numpy as np

from .. import config as config_mod
from .. import io
from ..config import Config, ConfigError
from ..model.control import Gains
from ..sim.simulate import run_one
from . import work as work_mod
from .checkpoint import check_resumable, check_run_config, law_identity
from .evaluation import held_out, random_search
from .loop import TuningStopped, optimise
from .objective import Problem, problem, resolve, tuning_settings
from .outputs import gains_fragment, toml_text, tuned_config, write_text
from .samples import HELD_OUT_OFFSET, samples
from .section import SECTIONS, section
from .space import as_lists, gains_dict, with_gains


class TuningResult(NamedTuple):
    """What :func:`run` returns (``summary`` is summary.json's content)."""

    params: dict                     # the tuned gains {"beta": [3], "eps": float, "ks": [3]}
    initial: dict                    # the configured initial gains, the same keys
    z: Gains                         # the tuned coordinates
    history: list                    # per-iteration records (history.json)
    held_out: Optional[dict]         # held-out evaluation: per trajectory, summary, paired CIs (None: none)
    random_search: Optional[dict]    # best random-search candidate with the tuner's budget (None: off)
    status: str                      # "done: ..." (what moved)
    mode: dict                       # gradient mode, sampling, dt, period, law, horizon, estimators used
    convergence: Optional[dict]      # the held-out run's convergence status (jaxusv.sim.convergence.status)
    summary: dict
    problem: Problem

    def table(self) -> list:
        """One row per evaluated gain set: held-out cost, RMS inputs, in-region fraction after entry
        (never entered = 0), each with its paired change against the initial gains and 95 % CI."""
        if not self.held_out:
            return []
        rows = []
        for name, s in self.held_out["summary"].items():
            p = self.held_out["paired"].get(name)
            row = {"gains": name, "cost": s["cost"], "rms_tau": s["rms_tau"], "in_region_after_entry": s["keep"],
                   "entered": s["entered"], "n": self.held_out["n"]}
            if p is not None:
                row.update(cost_change_pct=p["cost"]["pct"], cost_change_pct_ci95=p["cost"]["pct_ci95"],
                           rms_tau_change=[r["diff"] for r in p["rms_tau"]],
                           rms_tau_change_ci95=[r["ci95"] for r in p["rms_tau"]],
                           in_region_change=p["in_region_fraction_after_entry"]["diff"],
                           in_region_change_ci95=p["in_region_fraction_after_entry"]["ci95"])
            rows.append(row)
        return rows


def header(cfg: Config, status: str) -> str:
    ctl = cfg.controller
    mode = f"{ctl.sampling}" + (f" period={ctl.period:g}s" if ctl.sampling == "sampled" else "")
    return (f"jaxusv tune: law={ctl.law} {mode} dt={cfg.simulation.dt:g}s "
            f"lag={list(cfg.actuator.time_constant)} waves={cfg.waves.enabled}\nstatus: {status}")


def _write_gains(out: Path, cfg: Config, gains: dict, status: str) -> None:
    write_text(out / "tuned_gains.toml", gains_fragment(gains, header(cfg, status)))
    write_text(out / "tuned_config.toml", toml_text(tuned_config(cfg, gains), header(cfg, status)))


def _recorded(pb: Problem, z, index: int, horizon: float) -> dict:
    """Recorded t, tau of held-out sample ``index`` with coordinates z."""
    s = tuning_settings(pb.cfg, horizon, record=True, law=None if pb.builtin else pb.law)
    smp = samples(pb.base, pb.seed, [HELD_OUT_OFFSET + index], pb.tc.perturbation)
    vessel = jax.tree_util.tree_map(lambda a: a[0], smp.vessels)
    gains = with_gains(pb.base.gains, pb.space.anchor, z)
    rec = run_one(s, pb.base._replace(vessel=vessel, gains=gains), smp.keys[0])
    return {"t": np.asarray(rec.record.t), "tau": np.asarray(rec.record.tau)}


def _mode(pb: Problem, history: list) -> dict:
    cfg, tc = pb.cfg, pb.tc
    return {"gradient": tc.mode, "sampling": cfg.controller.sampling, "dt": cfg.simulation.dt,
            "period": cfg.controller.period if cfg.controller.sampling == "sampled" else None,
            "lag": list(cfg.actuator.time_constant), "law": pb.law.name if pb.law is not None else cfg.controller.law,
            "law_origin": pb.law.origin if pb.law is not None else "builtin", "waves": cfg.waves.enabled,
            "precision": cfg.simulation.precision, "horizon": pb.settings.t_final,
            "checkpoint_block_steps": pb.settings.block,
            "estimators": {k: sum(h["estimator"] == k for h in history)
                           for k in sorted({h["estimator"] for h in history})},
            "fallbacks": sum(bool(h["fallback_reason"]) and h["estimator"] in ("fd", "es") for h in history),
            "region_refusals": sum(not h["accepted"] for h in history), "region_step": tc.region_step,
            "shortened_steps": sum(h.get("step_fraction") is not None and h["step_fraction"] < 1 for h in history),
            "screen": tc.screen}


def _stopped(out: Optional[Path], pb: Problem, e) -> None:
    """Write what a stopped run leaves: the last good gains, the history, its summary."""
    from . import plots as tp  # Matplotlib, needed only where figures are written

    if out is None:
        return
    cfg = pb.cfg
    gains = gains_dict(pb.space, pb.base.gains, e.z)
    _write_gains(out, cfg, gains, str(e))
    io.write_json(out / "history.json", e.history)
    if e.history and len(e.history) > 1:
        tp.loss_figure(e.history, title=str(e)[:120]).savefig(out / "loss.png", dpi=120)
    io.write_json(out / "summary.json", {"kind": "tune", "status": str(e), "tuned_gains": gains,
                                         "history_length": len(e.history), "config": cfg.to_dict(),
                                         "provenance": io.provenance([pb.seed])})


def run(config, law=None, out=None, *, resume: bool = False, force: bool = False,
        quiet: bool = True) -> TuningResult:
    """Tune the free gains of ``config`` ([tuning]), evaluate them on held-out samples, return a
    :class:`TuningResult`.

    ``config``: a Config, a TOML path or a dict.  ``out``: the run directory (files are written only
    when it is given; ``resume`` continues the run there from its last checkpoint, with the same
    config except ``tuning.iterations``, ``checkpoint_every`` and ``max_steps``).  ``quiet``: no
    progress bar or notes.  Raises :class:`jaxusv.tuning.TuningStopped` (after writing the last good
    gains) on a non-finite loss or gradient or a diverged trajectory."""
    from . import plots as tp  # Matplotlib, needed only where figures are written

    cfg = config if isinstance(config, Config) else config_mod.load_config(config, sections=SECTIONS)
    cfg = cfg.with_sections(SECTIONS)  # a [tuning] table loaded unparsed: parsed and checked here
    tc = section(cfg)  # a missing [tuning] section is its defaults, checked like a written one
    if resume and out is None:
        raise ConfigError("tuning.run: resume=True needs out, the run directory to continue")
    if resume:  # a refused resume changes nothing in the directory
        check_run_config(out, cfg)
        check_resumable(Path(out) / "checkpoint.npz", cfg, resolve(cfg, law))
    pb = problem(cfg, tc, law=law)  # a bad law, free name or box is refused before anything is written
    if out is not None:
        out = Path(out)
        if resume:
            io.prepare_dir(out, force=True)  # claim it: no second writer while we resume
        else:
            io.prepare_dir(out, force)
        io.write_json(out / "config.json", cfg.raw)  # on resume: with any --set changes (e.g. more iterations)
        if not pb.builtin:
            io.write_json(out / "law.json", {**json.loads(law_identity(pb.law)), "params": pb.law.params})
    work = work_mod.estimate(cfg, tc, pb.n, None if pb.builtin else pb.law)  # refused in problem() if too large
    if not quiet:
        for note in pb.notes + (f"tuning: {work.describe()}",):
            print(note, flush=True)
    t_start = time.perf_counter()
    try:
        res = optimise(pb, out / "checkpoint.npz" if out is not None else None, resume=resume, progress=not quiet)
    except TuningStopped as e:
        _stopped(out, pb, e)
        raise
    if out is not None:
        io.write_json(out / "history.json", res.history)
        _write_gains(out, cfg, res.gains, res.status)
    walls = [h["wall_s"] for h in res.history if not h.get("failed")]

    search = None
    budget = sum(h["rollouts"] for h in res.history)
    if tc.random_search and budget > 0:
        if not quiet:
            print(f"random search: {budget // tc.seeds_per_iteration} candidates x {tc.seeds_per_iteration} samples "
                  f"({budget} rollouts, the tuner's budget)", flush=True)
        search = random_search(pb, budget)

    evaluation, convergence = None, None
    if tc.eval_trajectories > 0:
        cands = {"initial": pb.space.z_config, "tuned": res.z}
        if search is not None:
            cands["random_search"] = search["z"]
        if not quiet:
            print(f"held-out evaluation: {tc.eval_trajectories} trajectories x {len(cands)} gain sets", flush=True)
        if not pb.builtin:  # a user law's held-out samples run in process (same streams as training's)
            evaluation = held_out(pb, cands)
        elif out is not None:
            evaluation = held_out(pb, cands, montecarlo_dir=out / "held_out")
        else:  # the same engine and samples, in a directory that is removed afterwards
            with tempfile.TemporaryDirectory(prefix="jaxusv-held-out-") as tmp:
                evaluation = held_out(pb, cands, montecarlo_dir=Path(tmp) / "held_out")
            evaluation["dir"] = None
        convergence = evaluation.get("convergence")
    mode = _mode(pb, res.history)
    summary = {
        "kind": "tune", "status": res.status, "mode": mode,
        "barrier": pb.barrier._asdict() if pb.barrier is not None else None, "notes": list(pb.notes),
        "final_check": res.final_check,
        "space": {"labels": list(pb.space.labels), "anchor": as_lists(pb.space.anchor),
                  "lo": as_lists(pb.space.lo), "hi": as_lists(pb.space.hi),
                  "beta_bound": pb.space.beta_bound, "ks_min": pb.space.ks_min,
                  "eps_max": pb.space.eps_max if np.isfinite(pb.space.eps_max) else None},
        "initial_gains": gains_dict(pb.space, pb.base.gains, pb.space.z_config), "tuned_gains": res.gains,
        "start_gains": gains_dict(pb.space, pb.base.gains, pb.space.z0),
        "iterations": len(walls), "rollouts": budget, "work_estimate": {**work._asdict(), "total": work.total},
        "timing": {"loop_wall_s": res.wall_s, "total_wall_s": time.perf_counter() - t_start,
                   "first_iteration_s": walls[0] if walls else None,
                   "median_iteration_s": float(np.median(walls[1:])) if len(walls) > 1 else None},
        "random_search": search, "held_out": evaluation, "config": cfg.to_dict(),
        "provenance": io.provenance([pb.seed]),
    }
    if out is not None:
        if evaluation is not None:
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
        summary["timing"]["total_wall_s"] = time.perf_counter() - t_start
        io.write_json(out / "summary.json", summary)
    return TuningResult(res.gains, summary["initial_gains"], res.z, res.history, evaluation, search, res.status,
                        mode, convergence, summary, pb)
