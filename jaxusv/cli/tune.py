"""``jaxusv tune CONFIG --out DIR`` (or ``--resume DIR``): :func:`jaxusv.tuning.run` and its report
(the run directory's files: :mod:`jaxusv.tuning.pipeline`)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from .. import tuning as tu
from ..config import ConfigError, parse_assignments
from ..sections import load_config
from ..tuning.checkpoint import recorded_config
from .common import add_run_arguments


def add_arguments(p) -> None:
    add_run_arguments(p, "tuning", "tuning.iterations=50",
                      "continue an interrupted run from its last checkpoint", "no progress bar or report")


def _num(x, spec: str) -> str:
    """``x`` formatted, "nan" for a missing value (an interval of fewer than two trajectories)."""
    return format(float("nan") if x is None else x, spec)


def _fmt_pair(p: dict) -> str:
    lo, hi = p["pct_ci95"]
    return f"{_num(p['pct'], '+.1f')} % [{_num(lo, '+.1f')}, {_num(hi, '+.1f')}]"


def format_report(summary: dict) -> str:
    g0, g1 = summary["initial_gains"], summary["tuned_gains"]
    def f(g):
        if set(g) == {"beta", "eps", "ks"}:
            return f"beta={[round(x, 4) for x in g['beta']]} eps={g['eps']:.4g} ks={[round(x, 4) for x in g['ks']]}"
        return " ".join(f"{k}={np.round(np.asarray(v, float), 4).tolist()}" for k, v in g.items())  # a user law
    t, m = summary["timing"], summary["mode"]
    used = ", ".join(f"{k} {v}" for k, v in m["estimators"].items())
    lines = [f"status: {summary['status']}",
             f"{summary['iterations']} iterations ({used}; {m['region_refusals']} refused for region keeping, "
             f"{m.get('shortened_steps', 0)} steps shortened), "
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
            k, left = p["in_region_fraction_after_entry"], p["left_after_entry"]
            lines.append(f"  {name} vs initial: cost {_fmt_pair(p['cost'])}, input {_fmt_pair(p['input'])}, "
                         f"in-region after entry (never entered = 0) {_num(k['diff'], '+.3f')} "
                         f"[{_num(k['ci95'][0], '+.3f')}, {_num(k['ci95'][1], '+.3f')}], "
                         f"left after entry {_num(left['diff'], '+.2f')} "
                         f"[{_num(left['ci95'][0], '+.2f')}, {_num(left['ci95'][1], '+.2f')}]")
    return "\n".join(lines)


def cmd_tune(args) -> int:
    if bool(args.out) == bool(args.resume):
        raise ConfigError("tune: give either --out DIR (new run) or --resume DIR")
    changes = parse_assignments(args.changes)
    if args.resume:
        try:
            recorded = load_config(recorded_config(args.resume))
        except ConfigError as e:
            if str(e).startswith("--resume"):
                raise
            raise ConfigError(f"--resume: {Path(args.resume) / 'config.json'} is not a valid config ({e})") from None
        cfg = recorded
        if args.config:  # the run's own config file: the same run definition as config.json records
            cfg = load_config(args.config)
            if cfg.to_dict() != recorded.to_dict():
                raise ConfigError(f"--resume {args.resume}: {args.config} is not the config of the run written there "
                                  f"(its config.json differs); resume with no CONFIG (the run's own), and "
                                  f"--set tuning.iterations=N to extend it")
        if changes:
            cfg = cfg.updated(changes)
    elif args.config is None:
        raise ConfigError("tune: a CONFIG file is needed for a new run")
    else:
        cfg = load_config(args.config, changes)
    out = args.out or args.resume
    try:
        summary = tu.run(cfg, out=out, resume=bool(args.resume), force=args.force, quiet=args.quiet).summary
    except tu.TuningStopped as e:
        print(f"jaxusv: error: {e}; last good gains in {Path(out) / 'tuned_gains.toml'}", file=sys.stderr)
        return tu.EXIT_NONFINITE
    if not args.quiet:
        print(format_report(summary))
        print(f"-> {out}")
    return 0


__all__ = ["cmd_tune", "format_report"]
