"""The run directory: manifest (run.json), one file per job under chunks/, and the
merge into results.npz, trajectories_<law>.npz and summary.json.

A chunk file carries its own identity -- the run's fingerprint, the law, the job kind and
number, the index range ``[start, stop)`` -- and a SHA-256 checksum of that identity and of
every array it holds.  A chunk is used only when all of them match the job it stands for:
resuming recomputes one that does not (torn, truncated, a flipped byte, another job's file
put in its place), and the merge refuses it with one line naming the file.
"""
from __future__ import annotations

import copy
import hashlib
import json
import shutil
from pathlib import Path
from typing import Optional

import numpy as np

from .. import config as config_mod
from .. import io
from ..config import Config
from ..sim.metrics import Metrics
from ..sim.simulate import RECORD_FIELDS
from .keys import FIXED_STEP_LANE
from .plan import Job, LawPlan, Plan
from .result import AXES, MonteCarloResult, summarise
from .section import level_label

MANIFEST = "run.json"
CHUNKS = "chunks"


def _manifest(plan: Plan) -> dict:
    return {"kind": "montecarlo", "fingerprint": plan.fingerprint, "raw_config": plan.cfg.raw,
            "config": plan.cfg.to_dict(), "chunk_size": plan.chunk_size,
            "jobs": [j._asdict() | {"file": j.name} for j in plan.jobs()]}


def read_manifest(out: Path) -> dict:
    path = Path(out) / MANIFEST
    try:
        man = json.loads(path.read_text())
    except FileNotFoundError:
        raise io.OutputError(f"{out}: no {MANIFEST}; not a Monte Carlo run directory") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise io.OutputError(f"{path}: unreadable ({e})") from None
    if not isinstance(man, dict) or man.get("kind") != "montecarlo" or not {"fingerprint", "raw_config"} <= set(man):
        raise io.OutputError(f"{path}: not the manifest of a Monte Carlo run")
    return man


def check_manifest(out: Path, plan: Plan) -> None:
    """Refuse to resume ``out`` with a plan other than the one its manifest records."""
    man = read_manifest(out)
    lane = _recorded_lane(man)
    if man["fingerprint"] != plan.fingerprint and lane != plan.mc.lane:
        raise io.OutputError(f"--resume {out}: the run was written with montecarlo.lane = {lane} and this config "
                             f"runs lane {plan.mc.lane} (the lane fixes the results' bits); give "
                             f"montecarlo.lane = {lane}, or resume without a config")
    if man["fingerprint"] != plan.fingerprint:
        raise io.OutputError(f"--resume {out}: the config differs from the run written there "
                             f"(fingerprint {plan.fingerprint} vs {man['fingerprint']}); "
                             "resume with the same config (or none)")


def _recorded_lane(man: dict) -> int:
    """The lane a run was made with: its resolved config's, or 256 where that has no [montecarlo]
    (a run at lane 256 without the section, whose identity leaves the lane out)."""
    return man.get("config", {}).get("montecarlo", {}).get("lane", FIXED_STEP_LANE)


def config_from_manifest(out: Path) -> Config:
    """The config a run was made with, its lane pinned to the recorded one where the run's own
    config leaves it to the integrator's default, so a resume runs the lane the chunks were made with."""
    man = read_manifest(out)
    raw = copy.deepcopy(man["raw_config"])
    section = raw.get("montecarlo")
    if isinstance(section, dict) and "lane" not in section:
        section["lane"] = _recorded_lane(man)
    return config_mod.load_config(raw)


#: Entries of a chunk file besides its arrays: the identity the checksum covers, then bookkeeping.
IDENTITY = ("fingerprint", "law", "kind", "number", "start", "stop")
BOOKKEEPING = ("wall_s", "n_devices", "checksum")


def _identity(plan: Plan, job: Job) -> dict:
    return {"fingerprint": plan.fingerprint, "law": job.law, "kind": job.kind, "number": job.number,
            "start": job.start, "stop": job.stop}


def checksum(identity: dict, arrays: dict) -> str:
    """SHA-256 of a chunk's identity and of each array (name, dtype, shape and bytes)."""
    h = hashlib.sha256(json.dumps(identity, sort_keys=True).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"\0{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_chunk(out: Path, plan: Plan, job: Job, arrays: dict, wall_s: float, n_devices: int):
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    ident = _identity(plan, job)
    extra = {**{k: np.array(v) for k, v in ident.items()}, "wall_s": wall_s, "n_devices": n_devices,
             "checksum": np.array(checksum(ident, arrays))}
    io.write_npz(out / CHUNKS / job.name, {**arrays, **extra})


def read_chunk(out: Path, plan: Plan, job: Job):
    """(arrays, wall_s) of ``job``'s chunk file, or (None, why) when it is missing, unreadable,
    another job's or run's file, or its checksum does not match its content."""
    path = Path(out) / CHUNKS / job.name
    if not path.is_file():
        return None, "not a regular file" if path.exists() or path.is_symlink() else "missing"
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # torn, truncated or garbage bytes: zip, zlib and format errors alike
        return None, f"unreadable ({type(e).__name__})"
    try:
        found = {k: data.pop(k).item() for k in IDENTITY}
        stored, wall = str(data.pop("checksum")), float(data.pop("wall_s"))
        data.pop("n_devices")
    except (KeyError, ValueError, TypeError):
        return None, "not a chunk file of this version (no identity or checksum)"
    want = _identity(plan, job)
    wrong = [k for k in IDENTITY if found[k] != want[k]]
    if wrong:
        return None, f"holds {', '.join(f'{k} {found[k]!r}' for k in wrong)}, not {job.name}'s"
    if checksum(found, data) != stored:
        return None, "its content does not match its checksum (damaged)"
    return data, wall


#: What a run and ``jaxusv plot`` write in a run directory besides the manifest and chunks/.
MERGED = ("summary.json", "results.npz", "trajectories_*.npz", "plots")


def prepare(out, plan: Plan, resume: bool = False, force: bool = False) -> Path:
    """Create (or, resuming, check) the run directory and its manifest, and claim it for
    this process.  ``force`` clears an old run first (its merged results before its manifest,
    so nothing of it can be read beside the new one); resuming removes the temporary files
    of writes that were killed."""
    out = Path(out)
    if resume:
        check_manifest(out, plan)
        io.prepare_dir(out, force=True)
        _remove(out.glob(".*.tmp"), (out / CHUNKS).glob(".*.tmp"))
        (out / CHUNKS).mkdir(exist_ok=True)
        return out
    if not force and (out / MANIFEST).is_file() and not io.live_writer(out):
        state = "a merged" if (out / "summary.json").exists() else "an unfinished"
        raise io.OutputError(f"--out {out}: holds {state} Monte Carlo run ({MANIFEST}); finish or re-merge it with "
                             f"--resume {out} (computes only its missing chunks), or start over with --force")
    io.prepare_dir(out, force)
    if force:
        _remove(*(out.glob(pattern) for pattern in MERGED), [out / MANIFEST, out / CHUNKS], out.glob(".*.tmp"))
    (out / CHUNKS).mkdir(exist_ok=True)
    io.write_json(out / MANIFEST, _manifest(plan))
    return out


def _remove(*groups) -> None:
    for path in (p for group in groups for p in group):
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def missing(out, plan: Plan, jobs=None) -> list:
    """The jobs whose chunk file is missing or fails :func:`read_chunk`'s checks (to compute)."""
    return [j for j in (plan.jobs() if jobs is None else jobs) if read_chunk(out, plan, j)[0] is None]


def _load_all(out: Path, plan: Plan) -> dict:
    """{job: (arrays, wall_s)} of every job, each chunk verified; refuses the first bad one."""
    loaded, bad = {}, []
    for job in plan.jobs():
        arrays, why = read_chunk(out, plan, job)
        if arrays is None:
            bad.append((job, why))
        else:
            loaded[job] = (arrays, why)
    if bad:
        job, why = bad[0]
        raise io.OutputError(f"{out / CHUNKS / job.name}: {why}; {len(bad)} chunk(s) cannot be merged, nothing was "
                             f"merged: rerun with --resume {out} to recompute them")
    return loaded


def _law_metrics(plan: Plan, lp: LawPlan, loaded: dict):
    jobs = sorted((j for j in plan.jobs() if j.law == lp.law and j.kind == "chunk"), key=lambda j: j.start)
    parts = [loaded[j][0] for j in jobs]
    metrics = {k: np.concatenate([p[k] for p in parts]).reshape(*lp.shape, *parts[0][k].shape[1:])
               for k in Metrics._fields}
    return metrics, sum(loaded[j][1] for j in jobs)


def merge(out, plan: Plan, timing: Optional[dict] = None) -> "MonteCarloResult":
    """Assemble the chunk files into results.npz, trajectories_<law>.npz and summary.json;
    a chunk that fails its identity or checksum is refused, never merged."""
    out = Path(out)
    loaded = _load_all(out, plan)
    metrics, compute_s = {}, 0.0
    for lp in plan.laws:
        metrics[lp.law], w = _law_metrics(plan, lp, loaded)
        compute_s += w
    steps = sum(lp.n * lp.settings.n_steps for lp in plan.laws)
    timing = dict(timing or {})
    timing.update({"chunk_compute_s_total": compute_s,
                   "trajectories_per_s": plan.n / compute_s if compute_s else None,
                   "vehicle_steps_per_s": steps / compute_s if compute_s else None,
                   "peak_rss_mib": io.peak_rss_mib()})
    meta = {"axes": list(AXES), "laws": [lp.law for lp in plan.laws],
            "shape": {lp.law: list(lp.shape) for lp in plan.laws},
            "gain_sets": {lp.law: [gs.label for gs in lp.gain_sets] for lp in plan.laws},
            "levels": [level_label(lv) for lv in plan.mc.spread], "seed": plan.seed,
            "metrics": list(Metrics._fields), "vector_dim": "dof"}
    arrays = {f"{law}.{k}": v for law, m in metrics.items() for k, v in m.items()}
    io.write_npz(out / "results.npz", {**arrays, "meta": np.array(json.dumps(meta))})
    for lp in plan.laws if plan.n_record else ():
        z = loaded[Job(lp.law, "record", 0, 0, plan.n_record)][0]
        rec = {k: z[f"record.{k}"] for k in RECORD_FIELDS}
        idx = np.arange(plan.n_record)
        io.write_npz(out / f"trajectories_{lp.law}.npz",
                     {**rec, "index": idx, "index_axes": np.stack(np.unravel_index(idx, lp.shape), axis=1)})
    summary = summarise(plan, metrics, timing)
    io.write_json(out / "summary.json", summary)
    return MonteCarloResult(out, summary, metrics, meta)

