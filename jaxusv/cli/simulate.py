"""``jaxusv simulate CONFIG --out DIR``: one run; writes summary.json and trajectories.npz."""
from __future__ import annotations

from ..io import prepare_dir, write_run
from ..sim.convergence import format_status, status
from ..sim.scenario import settings
from ..sim.simulate import simulate
from .common import add_config_arguments, load


def add_arguments(p) -> None:
    add_config_arguments(p)


def cmd_simulate(args) -> int:
    cfg = load(args)
    s = settings(cfg, record=False)  # the law and the integrator, resolved and checked before anything is written
    out = prepare_dir(args.out, args.force)
    res = simulate(cfg)
    conv = status(s, res.metrics)  # does this number belong to the model or to dt?
    write_run(out, res, {"convergence": conv})
    if not args.quiet:
        m = res.metrics
        fmt = lambda a: "[" + ", ".join(f"{x:.4g}" for x in a) + "]"
        print(f"{res.law} {cfg.controller.sampling} dt={cfg.simulation.dt:g}s "
              f"t_final={cfg.simulation.t_final:g}s: rms_tau={fmt(m['rms_tau'][0])} "
              f"in_region={m['in_region_fraction'][0]:.3f} wall={res.wall_time_s:.2f}s "
              f"(compile {res.compile_time_s:.2f}s) -> {out}")
        print(format_status(conv))
    return 0
