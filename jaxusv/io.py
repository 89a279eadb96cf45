"""Run directories: ``summary.json`` and ``trajectories.npz`` (docs/MODEL.md §9), written atomically.

A run claims its output directory when it starts (:func:`prepare_dir` creates a lock
file with ``O_EXCL``), so two runs aimed at the same directory cannot both write
there; every file is written to a temporary name and renamed into place, with the
permissions the user's umask gives a new file (not ``mkstemp``'s 0600).
"""
from __future__ import annotations

import atexit
import errno
import json
import math
import os
import platform
import sys
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np

#: Present in an output directory while a run writes to it; holds the writer's pid.
LOCK = ".jaxusv.lock"


class OutputError(RuntimeError):
    pass


def _why(e: OSError) -> str:
    return "disk full" if e.errno == errno.ENOSPC else (e.strerror or str(e)).lower()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _stale_lock(path: Path) -> bool:
    """A lock left by a process that no longer runs (killed with -9, power loss)."""
    try:
        pid = int((path / LOCK).read_text().strip() or "0")
    except (OSError, ValueError):
        return False
    return pid != os.getpid() and not _pid_alive(pid)


_HELD: dict = {}  # lock path -> True if this process created the directory


def _mine(lock: Path) -> bool:
    try:
        return lock.read_text().strip() == str(os.getpid())
    except OSError:
        return False


def release() -> None:
    """Give up every output directory this process claimed (the command line calls it when a
    command ends; it also runs at exit).  A directory this process created and left empty
    (the command was refused before writing anything) is removed again."""
    for lock, created in list(_HELD.items()):
        if _mine(lock):
            lock.unlink(missing_ok=True)
            if created:
                try:
                    lock.parent.rmdir()  # only succeeds if empty
                except OSError:
                    pass
        del _HELD[lock]


atexit.register(release)


def prepare_dir(path, force: bool = False) -> Path:
    """Create ``path`` and claim it for this process; refuse a non-empty one unless ``force``,
    and refuse one another live run is writing to, ``force`` or not."""
    path = Path(path)
    if path.is_symlink() and not path.exists():
        raise OutputError(f"--out {path}: is a dangling symbolic link")
    if path.exists() and not path.is_dir():
        raise OutputError(f"--out {path}: exists and is not a directory")
    for parent in path.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"--out {path}: {parent} is not a directory")
            break
    lock = path / LOCK
    if lock.exists() and _stale_lock(path):
        lock.unlink(missing_ok=True)
    if path.exists() and not force and any(p.name != LOCK for p in path.iterdir()):
        raise OutputError(f"--out {path}: directory is not empty (use --force to overwrite)")
    if _mine(lock):  # claimed earlier by this process: the claim holds
        return path
    created = not path.exists()
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        raise OutputError(f"--out {path}: another jaxusv run (pid {lock.read_text().strip() or '?'}) "
                          f"is writing there") from None
    except OSError as e:
        if created and path.is_dir():
            path.rmdir()  # a refusal leaves nothing behind
        raise OutputError(f"--out {path}: cannot write there ({_why(e)})") from None
    with os.fdopen(fd, "w") as f:
        f.write(str(os.getpid()))
    _HELD[lock] = created
    return path


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path, write) -> None:
    """Write via ``write(file_object)`` to a temporary file, then rename over ``path``.
    The file gets the umask's permissions (0644 under the usual 022); an OS error
    (disk full, read-only directory) becomes one :class:`OutputError` line."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise OutputError(f"{path}: cannot write ({_why(e)})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise OutputError(f"{path}: cannot write ({_why(e)})") from None
        raise


def jsonable(x):
    """NumPy/JAX values to JSON types; NaN and infinities become null."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return jsonable(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path, obj) -> None:
    data = json.dumps(jsonable(obj), indent=1).encode()
    atomic_write(path, lambda f: f.write(data))


def write_npz(path, arrays: dict) -> None:
    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def peak_rss_mib() -> Optional[float]:
    """Peak resident memory of this process in MiB, or None where the OS does not say
    (``ru_maxrss`` is KiB on Linux, bytes on macOS; Windows has no ``resource``)."""
    try:
        import resource
    except ImportError:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024.0


def provenance(seeds=None) -> dict:
    import jax

    from . import __version__

    devices = jax.devices()
    return {
        "package": "jaxusv", "version": __version__, "jax": jax.__version__, "numpy": np.__version__,
        "python": platform.python_version(), "platform": platform.platform(),
        "device": f"{devices[0].platform}:{devices[0].device_kind}", "n_devices": len(devices),
        "cpu_count": os.cpu_count(), "seeds": seeds,
    }


def per_trajectory(metrics: dict) -> list:
    """{name: (n, ...)} -> [{name: value}, ...] in trajectory order."""
    n = len(next(iter(metrics.values())))
    return [{k: v[i] for k, v in metrics.items()} for i in range(n)]


def write_run(out_dir, result, extra: dict | None = None) -> None:
    """Write a single-run :class:`~jaxusv.sim.simulate.Result` to ``out_dir``."""
    out_dir = Path(out_dir)
    cfg = result.config
    if result.record:
        write_npz(out_dir / "trajectories.npz", result.record)
    summary = {
        "kind": "simulate",
        "mode": {"sampling": cfg.controller.sampling, "dt": cfg.simulation.dt,
                 "period": cfg.controller.period if cfg.controller.sampling == "sampled" else None,
                 "precision": cfg.simulation.precision, "law": result.law or cfg.controller.law,
                 "law_origin": getattr(result, "law_origin", "") or "builtin",
                 **(result.integrator or cfg.integrator()).describe()},
        "n_trajectories": len(result.seeds),
        "trajectories": [dict(index=i, seed=s, **m) for i, (s, m) in enumerate(zip(result.seeds, per_trajectory(result.metrics)))],
        "wall_time_s": result.wall_time_s,
        "compile_time_s": result.compile_time_s,
        "config": cfg.to_dict(),
        "provenance": provenance(result.seeds),
        **(extra or {}),
    }
    write_json(out_dir / "summary.json", summary)
