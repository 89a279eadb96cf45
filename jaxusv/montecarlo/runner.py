"""``run``: prepare the directory, compute this process's share of the jobs, merge on process 0."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Optional

from .. import config as config_mod
from .. import io
from ..config import Config, ConfigError
from . import distributed
from ..sim.convergence import format_status, status
from .engine import compute
from .plan import make_plan
from .result import MonteCarloResult
from .store import check_manifest, config_from_manifest, merge, missing, prepare


def run(config, out, *, law_fn: Optional[Callable] = None, resume: bool = False, force: bool = False,
        quiet: bool = True, process_index: int = 0, process_count: int = 1, devices=None,
        timeout_s: float = 7 * 24 * 3600) -> Optional["MonteCarloResult"]:
    """Run (or resume) a Monte Carlo into directory ``out``; returns the merged result on process 0.

    ``config``: a Config, a TOML path, a dict, or None to resume from ``out``'s manifest.
    ``law_fn``: a user control law in place of ``controller.law`` (run and reported as law
    ``"user"``; see :func:`jaxusv.model.control.user_law`); give it again to resume such a run.
    With several processes, process 0 merges once the others' chunk files are all in ``out``
    (or ``timeout_s`` passed: the merge then names what is missing).  ``summary.json`` carries
    each law's convergence status (R15, :func:`jaxusv.sim.convergence.status`), printed
    unless ``quiet``."""
    t_start = time.perf_counter()
    out = Path(out)
    if config is None:
        if not resume:
            raise ConfigError("montecarlo: a config is needed (or resume a run directory)")
        cfg = config_from_manifest(out)
    else:
        cfg = config if isinstance(config, Config) else config_mod.load_config(config)
    plan = make_plan(cfg, law_fn=law_fn)
    if process_index == 0:
        prepare(out, plan, resume=resume, force=force)
    distributed.barrier("jaxusv-montecarlo-prepared")
    if process_index != 0:
        check_manifest(out, plan)  # the one process 0 wrote
    mine = distributed.share(plan.jobs(), process_index, process_count)
    todo = missing(out, plan, mine) if resume else mine
    timing = compute(out, plan, todo, quiet=quiet, devices=devices)
    if process_index != 0:
        return None
    if process_count > 1:
        _wait_for_chunks(out, plan, [j for j in plan.jobs() if j not in mine], timeout_s)
    timing.update({"wall_s": time.perf_counter() - t_start, "n_processes": process_count,
                   "jobs_computed_here": len(todo), "jobs_total": len(plan.jobs())})
    res = merge(out, plan, timing)
    res.summary["convergence"] = {lp.law: status(lp.settings, res.metrics[lp.law]) for lp in plan.laws}
    io.write_json(out / "summary.json", res.summary)
    if not quiet:
        for law, st in res.summary["convergence"].items():
            print(f"{law}: {format_status(st)}")
    return res


#: How often process 0 looks for the other processes' chunk files.
POLL_S = 0.5


def _wait_for_chunks(out: Path, plan, pending: list, timeout_s: float) -> None:
    """Wait until the chunk files of ``pending`` jobs are written and readable."""
    end = time.monotonic() + timeout_s
    pending = missing(out, plan, pending)
    while pending and time.monotonic() < end:
        time.sleep(POLL_S)
        pending = missing(out, plan, pending)
