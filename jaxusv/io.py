"""Run directories: ``summary.json`` and ``trajectories.npz`` (docs/MODEL.md §9), written atomically.

A run claims its output directory when it starts (:func:`prepare_dir` creates a lock
file holding its pid, atomically), so two runs aimed at the same directory cannot both
write there; every file is written to a temporary name and renamed into place, with the
permissions the user's umask gives a new file (not ``mkstemp``'s 0600).

What a write may replace: a regular file, or nothing.  A target that is a directory, a
device (``/dev/full``), a FIFO or a socket is refused with one line -- a rename would put a
regular file in its place, and writing into it would not be atomic.  A symbolic link is
followed: the file it points to is replaced (the temporary file is made beside that file)
and the link is kept; a dangling link is refused.
"""
from __future__ import annotations

import atexit
import errno
import json
import math
import os
import platform
import stat
import sys
import tempfile
from pathlib import Path
from typing import Optional

import jax
import numpy as np

from . import __version__

#: Present in an output directory while a run writes to it; holds the writer's pid.
LOCK = ".jaxusv.lock"
#: Files of a run that ``--resume`` continues (a Monte Carlo manifest, a tuning checkpoint).
RESUMABLE = ("run.json", "checkpoint.npz")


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


def _lock_pid(lock: Path):
    """(pid, text) of a lock file: pid None when the file holds no process id (empty, garbage)."""
    try:
        text = lock.read_bytes()[:64].decode("ascii", "backslashreplace").strip()
    except OSError:
        return None, ""
    return (int(text), text) if text.isdigit() and int(text) > 0 else (None, text)


def _stale_lock(path: Path) -> bool:
    """A lock left by a process that no longer runs (killed with -9, power loss)."""
    pid, _ = _lock_pid(path / LOCK)
    return pid is not None and pid != os.getpid() and not _pid_alive(pid)


def live_writer(path) -> bool:
    """Whether another live process holds the lock of directory ``path``."""
    pid, _ = _lock_pid(Path(path) / LOCK)
    return pid is not None and pid != os.getpid() and _pid_alive(pid)


def _bad_lock(path: Path, lock: Path, text: str) -> OutputError:
    held = repr(text[:20]) if text else "nothing"
    return OutputError(f"--out {path}: {lock.name} is a jaxusv lock file but holds {held}, not a process id "
                       f"(damaged, or a run stopped as it started); if no jaxusv run writes to {path}, "
                       f"remove it: rm {lock}")


def _create_lock(lock: Path) -> None:
    """Create ``lock`` holding this pid, atomically (a hard link of a finished file), so no other
    process can see it empty; where links are not supported, ``O_EXCL`` and a write."""
    fd, tmp = tempfile.mkstemp(dir=lock.parent, prefix=f"{lock.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        os.chmod(tmp, 0o644)
        try:
            os.link(tmp, lock)
            return
        except FileExistsError:
            raise
        except OSError:
            pass
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
    finally:
        os.unlink(tmp)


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
    if not str(path).strip():
        raise OutputError("--out: an empty path; give a directory (--out . for the current one)")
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
    if lock.exists() or lock.is_symlink():
        pid, text = _lock_pid(lock)
        if pid is None or not lock.is_file():
            raise _bad_lock(path, lock, text if lock.is_file() else "no file")
    if path.exists() and not force and any(p.name != LOCK for p in path.iterdir()):
        resumable = next((name for name in RESUMABLE if (path / name).is_file()), None)
        hint = f", or --resume {path} to continue the run it holds ({resumable})" if resumable else ""
        raise OutputError(f"--out {path}: directory is not empty (use --force to overwrite{hint})")
    if _mine(lock):  # claimed earlier by this process: the claim holds
        return path
    created = not path.exists()
    try:
        path.mkdir(parents=True, exist_ok=True)
        _create_lock(lock)
    except FileExistsError:
        raise OutputError(f"--out {path}: another jaxusv run (pid {_lock_pid(lock)[1] or '?'}) "
                          f"is writing there") from None
    except OSError as e:
        if created and path.is_dir():
            path.rmdir()  # a refusal leaves nothing behind
        raise OutputError(f"--out {path}: cannot write there ({_why(e)})") from None
    _HELD[lock] = created
    return path


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_KINDS = ((stat.S_ISDIR, "directory"), (stat.S_ISCHR, "character device"), (stat.S_ISBLK, "block device"),
          (stat.S_ISFIFO, "FIFO (named pipe)"), (stat.S_ISSOCK, "socket"))


def special(path) -> Optional[str]:
    """What ``path`` is when it exists and is not a regular file (symbolic links followed):
    "directory", "character device", ...; None for a regular file or nothing."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return None
    except OSError as e:
        raise OutputError(f"{path}: cannot write ({_why(e)})") from None
    if stat.S_ISREG(mode):
        return None
    return next((kind for test, kind in _KINDS if test(mode)), "special file")


def write_target(path) -> Path:
    """The file a write to ``path`` replaces: ``path``, or the file its symbolic link points to;
    refuses a dangling link and a target that is not a regular file (module docstring)."""
    if not str(path).strip():
        raise OutputError("an empty file name; give a file path")
    path = Path(path)
    target = Path(os.path.realpath(path)) if path.is_symlink() else path
    if path.is_symlink() and not target.exists():
        raise OutputError(f"{path}: is a dangling symbolic link (to {os.readlink(path)}); not written")
    kind = special(target)
    if kind is not None:
        via = f" (the target of symbolic link {path})" if target != path else ""
        raise OutputError(f"{target}{via}: is a {kind}, not a regular file; jaxusv replaces files by an atomic "
                          f"rename and does not write over a {kind}: give a file path")
    return target


def make_dir(path) -> Path:
    """``mkdir -p path`` for an output folder; one :class:`OutputError` line if ``path`` (or a
    parent) exists and is not a directory, or cannot be created."""
    path = Path(path)
    if not str(path).strip():
        raise OutputError("an empty directory name; give a directory")
    for p in (path, *path.absolute().parents):
        if p.exists() or p.is_symlink():
            kind = special(p) if p.exists() else "dangling symbolic link"
            if kind != "directory":
                raise OutputError(f"{path}: {'' if p == path else f'{p} '}is {('a ' + kind) if kind else 'a file'}, "
                                  "not a directory")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{path}: cannot create the directory ({_why(e)})") from None
    return path


def atomic_write(path, write) -> None:
    """Write via ``write(file_object)`` to a temporary file, then rename over ``path``
    (:func:`write_target`: a regular file or nothing; a symbolic link's target).
    The file gets the umask's permissions (0644 under the usual 022); an OS error
    (disk full, read-only directory) becomes one :class:`OutputError` line."""
    path = write_target(path)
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


def write_text(path, text: str) -> None:
    data = text.encode()
    atomic_write(path, lambda f: f.write(data))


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
