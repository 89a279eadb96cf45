"""``jaxusv montecarlo CONFIG --out DIR`` (or ``--resume DIR``): :func:`jaxusv.montecarlo.run` and its summary table."""
from __future__ import annotations

from .. import montecarlo as mc
from ..config import ConfigError, parse_assignments
from ..sections import SECTIONS, load_config
from ..montecarlo import distributed
from .common import add_run_arguments


def add_arguments(p) -> None:
    add_run_arguments(p, "montecarlo", "montecarlo.seeds=256",
                      "finish an interrupted run: compute only its missing chunks", "no progress bar or table")
    g = p.add_argument_group("several processes / hosts (jax.distributed)")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0")
    g.add_argument("--num-processes", type=int, help="number of processes")
    g.add_argument("--process-id", type=int, help="index of this process (0 merges the results)")
    g.add_argument("--distributed", action="store_true",
                   help="auto-detect the cluster (SLURM, Open MPI, ...) with jax.distributed.initialize()")


def _row(group) -> str:
    m = group["metrics"]["rms_tau"]
    ci = lambda i: f"{m['mean'][i]:.3f} [{m['ci95_low'][i]:.3f}, {m['ci95_high'][i]:.3f}]"
    lae = group["left_after_entry"]
    return (f"{group['law']:>4} {group['gain_set']:>3} {group['level']:>3} {group['n_valid']:>7} "
            f"{group['n_diverged']:>4}  {ci(0)}  {ci(1)}  {ci(2)}  "
            f"{group['metrics']['in_region_fraction']['mean']:.3f}  {lae['p']:.3f}")


def format_summary(summary: dict) -> str:
    mode = summary["mode"]
    lines = [f"Monte Carlo: {summary['n_trajectories']} trajectories, {mode['sampling']} dt={mode['dt']:g} s "
             f"t_final={mode['t_final']:g} s, waves={mode['waves']}, diverged={summary['n_diverged']}",
             " law gs lvl   valid  div  rms tau_u mean [95% CI]   rms tau_v mean [95% CI]   "
             "rms tau_r mean [95% CI]   in_reg  P(leave)"]
    lines += [_row(g) for g in summary["groups"]]
    t = summary["timing"]
    if t.get("trajectories_per_s"):
        lines.append(f"compute {t['chunk_compute_s_total']:.1f} s ({t['trajectories_per_s']:.1f} traj/s, "
                     f"{t['vehicle_steps_per_s']:.3g} vehicle-steps/s), compile {t.get('compile_s', 0):.1f} s, "
                     f"wall {t.get('wall_s', 0):.1f} s, peak RSS {t['peak_rss_mib']:.0f} MiB")
    return "\n".join(lines)


def cmd_montecarlo(args) -> int:
    if bool(args.out) == bool(args.resume):
        raise ConfigError("montecarlo: give either --out DIR (new run) or --resume DIR")
    index, count = distributed.initialize(args.coordinator, args.num_processes, args.process_id, args.distributed)
    out = args.out or args.resume
    changes = parse_assignments(args.changes)
    if args.config is not None:
        cfg = load_config(args.config, changes)
    elif args.resume:
        cfg = mc.config_from_manifest(out).with_sections(SECTIONS)
        if changes:
            cfg = cfg.updated(changes)
    else:
        raise ConfigError("montecarlo: a CONFIG file is needed for a new run")
    res = mc.run(cfg, out, resume=bool(args.resume), force=args.force, quiet=args.quiet,
                 process_index=index, process_count=count)
    if res is not None and not args.quiet:
        print(format_summary(res.summary))
        print(f"-> {out}")
    return 0


__all__ = ["cmd_montecarlo", "format_summary"]
