"""Several processes (hosts) on one Monte Carlo: ``jax.distributed`` set-up, the share
of jobs each process computes, and a barrier.

Every process computes the jobs ``i, i + n, i + 2n, ...`` of the run's job list
(``i`` its process index, ``n`` the process count) and writes them to the shared
output directory; process 0 prepares the directory before the others start (the
barrier) and merges once every chunk file is there.
"""
from __future__ import annotations

from ..config import ConfigError
from ..validate import INT32_MAX

#: Generous: a process that finished its share waits at shutdown for the slowest one.
SHUTDOWN_TIMEOUT_S = 7 * 24 * 3600


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, auto: bool = False) -> tuple[int, int]:
    """Start ``jax.distributed`` when asked; return (process_index, process_count).

    ``coordinator`` is ``HOST:PORT`` of process 0; ``auto`` lets JAX detect the
    cluster (SLURM, Open MPI, Kubernetes, TPU pods).  Without either, one process."""
    import jax

    given = [coordinator is not None, num_processes is not None, process_id is not None]
    if not auto and not any(given):
        return 0, 1
    if not auto and not all(given):
        raise ConfigError("--coordinator, --num-processes and --process-id go together "
                          "(or use --distributed to auto-detect the cluster)")
    if num_processes is not None and not 1 <= num_processes <= INT32_MAX:
        raise ConfigError(f"--num-processes: must lie in [1, {INT32_MAX}], got {num_processes}")
    if process_id is not None and not 0 <= process_id < (num_processes or 1):
        raise ConfigError(f"--process-id: must lie in [0, {num_processes}), got {process_id}")
    if coordinator is not None:
        host, sep, port = coordinator.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise ConfigError(f"--coordinator: expected HOST:PORT, got {coordinator!r}")
    if jax.distributed.is_initialized():
        return jax.process_index(), jax.process_count()
    kwargs = {} if auto else dict(coordinator_address=coordinator, num_processes=num_processes,
                                  process_id=process_id)
    try:
        jax.distributed.initialize(**kwargs, shutdown_timeout_seconds=SHUTDOWN_TIMEOUT_S)
    except (RuntimeError, ValueError) as e:
        raise ConfigError(f"jax.distributed.initialize failed: {str(e).splitlines()[0]}") from None
    return jax.process_index(), jax.process_count()


def share(jobs: list, index: int, count: int) -> list:
    """The jobs process ``index`` of ``count`` computes: every ``count``-th from ``index``."""
    return list(jobs[index::count])


def barrier(name: str) -> None:
    """Wait until every process reaches ``name`` (no-op with one process)."""
    import jax

    if not jax.distributed.is_initialized() or jax.process_count() == 1:
        return
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices(name)
