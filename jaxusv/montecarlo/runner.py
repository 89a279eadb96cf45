"""``run``: prepare the directory, compute this process's share of the jobs, merge on process 0."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Optional

from .. import config as config_mod
from .. import io
from ..config import Config, ConfigError
from ..model import law as lw
from . import distributed
from ..sim.convergence import format_status, status
from .engine import compute
from .plan import make_plan
from .result import MonteCarloResult
from .store import check_manifest, config_from_manifest, merge, missing, prepare


def run(config, out, *, law=None, law_fn: Optional[Callable] = None, resume: bool = False, force: bool = False,
        quiet: bool = True, process_index: int = 0, process_count: int = 1, devices=None,
        timeout_s: float = 7 * 24 * 3600) -> Optional["MonteCarloResult"]:
    """Run (or resume) a Monte Carlo into directory ``out``; returns the merged result on process 0.

    ``config``: a Config, a TOML path, a dict, or None to resume from ``out``'s manifest.
    ``law``: a :class:`jaxusv.Law` in place of ``controller.law`` (its params are the gain-set keys
    of ``[montecarlo] gains`` / ``[montecarlo.grid]``); ``law_fn``: the older form of a user law (run
    and reported as law ``"user"``).  Give the same law again to resume such a run: its name,
    code, params and state are recorded (``law.json``) and a resume with another is refused.
    With several processes, process 0 merges once the others' chunk files are all in ``out``
    (or ``timeout_s`` passed: the merge then names what is missing).  ``summary.json`` carries
    each law's convergence status (:func:`jaxusv.sim.convergence.status`), printed
    unless ``quiet``."""
    t_start = time.perf_counter()
    out = Path(out)
    if config is None:
        if not resume:
            raise ConfigError("montecarlo: a config is needed (or resume a run directory)")
        cfg = config_from_manifest(out)
    else:
        cfg = config if isinstance(config, Config) else config_mod.load_config(config)
    plan = make_plan(cfg, law_fn=law_fn, law=law)
    if process_index == 0:
        if resume:
            check_law(out, plan)
        prepare(out, plan, resume=resume, force=force)
        if not resume:
            record_law(out, plan)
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


#: The identity of a run's user law, beside the manifest (none for the built-in laws).
LAW_FILE = "law.json"


def plan_law(plan) -> Optional[dict]:
    return lw.fingerprint(plan.user_law) if plan.user_law is not None else None


def record_law(out: Path, plan) -> None:
    """Write ``law.json`` for a user law's run (and remove one a forced run left behind)."""
    if plan.user_law is not None:
        io.write_json(out / LAW_FILE, {"law": plan_law(plan)})
    elif (out / LAW_FILE).exists():
        (out / LAW_FILE).unlink()


def check_law(out: Path, plan) -> None:
    """Refuse to resume ``out`` with another law than it was run with, in one line naming the law."""
    path = out / LAW_FILE
    if not path.exists():
        if plan.user_law is not None and (out / "run.json").exists():
            now = plan_law(plan)
            raise io.OutputError(f"--resume {out}: the run was made with the config's built-in laws, not the law "
                                 f"{now['name']!r} given now")
        return  # a built-in law's run: the fingerprint decides
    try:
        recorded = json.loads(path.read_text())["law"]
        recorded["name"], recorded["origin"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise io.OutputError(f"{path}: unreadable ({e})") from None
    now = plan_law(plan)
    if recorded == now:
        return
    if now is None:
        raise io.OutputError(f"--resume {out}: the run was made with the user law {recorded['name']!r} "
                             f"({recorded['origin']}); resume it with that law (law=, or controller.law)")
    parts = [k for k in ("name", "origin", "code", "params", "state") if recorded.get(k) != now.get(k)]
    raise io.OutputError(f"--resume {out}: the law {now['name']!r} ({now['origin']}) differs from the law "
                         f"{recorded['name']!r} the run was made with: its {', '.join(parts)}")


#: How often process 0 looks for the other processes' chunk files.
POLL_S = 0.5


def _wait_for_chunks(out: Path, plan, pending: list, timeout_s: float) -> None:
    """Wait until the chunk files of ``pending`` jobs are written and readable."""
    end = time.monotonic() + timeout_s
    pending = missing(out, plan, pending)
    while pending and time.monotonic() < end:
        time.sleep(POLL_S)
        pending = missing(out, plan, pending)
