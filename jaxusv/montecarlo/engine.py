"""The kernel: one block of ``lane`` vmapped trajectories per device, sharded with
``shard_map``; :class:`Engine` runs a plan's jobs and :func:`compute` writes them as chunk files."""
from __future__ import annotations

import dataclasses
import functools
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model import vessel as vs
from ..sim.batch import batch_axes, batched_rollout, keys_for, stack
from ..sim import results
from ..sim.rollout import Params, Settings
from ..sim.simulate import RECORD_FIELDS
from . import store
from .plan import Job, LawPlan, Plan
from .section import PERTURBATION_STREAM


class Tables(NamedTuple):
    """Everything per-trajectory inputs are gathered from (replicated on every device)."""

    nominal: Params
    gains: object               # (G, ...) batched gain sets: the law's params (Params.gains)
    spreads: jnp.ndarray        # (L, 23)
    initial_spread: jnp.ndarray  # (3,)


def tables(plan: Plan, lp: LawPlan) -> Tables:
    return Tables(plan.nominal, stack([gs.gains for gs in lp.gain_sets]), np.asarray(plan.spreads, np.float64),
                  np.asarray(plan.mc.initial_spread, np.float64))


def _unit(key, n, distribution):
    if distribution == "normal":
        return jax.random.normal(key, (n,), jnp.float64)
    return jax.random.uniform(key, (n,), jnp.float64, -1.0, 1.0)


def trajectory_inputs(tab: Tables, i, shape, seed, distribution, per_seed, nominal_first):
    """(vessel, gains, initial, seed index) of global index ``i`` (traced int)."""
    g, l, p, s = jnp.unravel_index(i, shape)
    gains = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[g], tab.gains)
    k = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), PERTURBATION_STREAM), p)
    if per_seed:
        k = jax.random.fold_in(k, s)
    k_vessel, k_eta = jax.random.split(k)
    factor = 1.0 + jnp.asarray(tab.spreads)[l] * _unit(k_vessel, len(vs.COEFFICIENTS), distribution)
    d_eta = tab.initial_spread * _unit(k_eta, 3, distribution)
    if nominal_first:
        factor = jnp.where(p == 0, 1.0, factor)
        d_eta = jnp.where(p == 0, 0.0, d_eta)
    vessel = vs.VesselParams(*(c * factor[j] for j, c in enumerate(tab.nominal.vessel)))
    init = tab.nominal.initial
    return vessel, gains, init._replace(eta=init.eta + d_eta, theta_hat=init.theta_hat), s


@functools.lru_cache(maxsize=64)
def kernel(settings: Settings, shape: tuple, seed: int, distribution: str, per_seed: bool,
           nominal_first: bool, devices: tuple):
    """Jitted f(Tables, idx (n_devices, lane)) -> Metrics (or (Metrics, Record)) with the same leading axes."""
    from jax.sharding import Mesh, PartitionSpec as PS

    def block(tab: Tables, idx):
        vessel, gains, initial, s = jax.vmap(
            lambda i: trajectory_inputs(tab, i, shape, seed, distribution, per_seed, nominal_first))(idx)
        p = tab.nominal._replace(vessel=vessel, gains=gains, initial=initial)
        out = batched_rollout(settings, batch_axes(p, ("vessel", "gains", "initial")))(p, keys_for(seed, s))
        return (out.metrics, out.record) if settings.record else out.metrics

    def local(tab, idx):  # idx (1, lane) on each device
        return jax.tree_util.tree_map(lambda a: a[None], block(tab, idx[0]))

    mesh = Mesh(np.array(devices), ("d",))
    return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(PS(), PS("d")), out_specs=PS("d"),
                                 check_vma=False))


_COMPILED: dict = {}


def compiled(plan: Plan, lp: LawPlan, record: bool, devices: tuple):
    """(AOT-compiled kernel, Tables) for one law, cached per process: the program depends
    on the settings, the layout and the lane width, never on the chunk size."""
    mc = plan.mc
    s = dataclasses.replace(lp.settings, record=record)
    key = (s, lp.shape, plan.seed, mc.distribution, mc.per_seed, mc.nominal_first, devices, mc.lane)
    tab = tables(plan, lp)
    if key not in _COMPILED:
        f = kernel(*key[:-1])
        idx = np.zeros((len(devices), mc.lane), np.int32)
        t0 = time.perf_counter()
        _COMPILED[key] = (f.lower(tab, idx).compile(), time.perf_counter() - t0)
    return _COMPILED[key][0], tab, _COMPILED[key][1]


#: Time series of one block (every device) the chunks may compute and drop so that the
#: record job needs no kernel of its own; above it, the record job compiles its own.
SHARED_RECORD_BYTES = 256 * 2**20


def record_bytes(plan: Plan, n_devices: int) -> int:
    """Bytes of time series one block of every device returns with recording on."""
    s = plan.laws[0].settings
    per_sample = sum(len(results.COMPONENTS[f.dim]) if f.dim else 1 for f in map(results.field, RECORD_FIELDS))
    return n_devices * plan.mc.lane * s.n_samples * per_sample * np.dtype(s.dtype).itemsize


class Engine:
    """Runs jobs of a plan on this process's local devices: one compiled kernel per law.

    With ``montecarlo.record > 0`` that kernel also returns the time series (the metrics
    are the same bits as without, tested), fetched for the record job only, so recording
    costs no second compilation -- unless a block's series exceed
    :data:`SHARED_RECORD_BYTES`: the chunks then run the kernel without them."""

    def __init__(self, plan: Plan, devices=None):
        self.plan = plan
        self.devices = tuple(devices if devices is not None else jax.local_devices())
        self.shared = plan.n_record > 0 and record_bytes(plan, len(self.devices)) <= SHARED_RECORD_BYTES
        self.compile_s = 0.0
        self._ready = {}

    def _recording(self, job: Job) -> bool:
        """Whether ``job`` runs the kernel that returns time series."""
        return self.shared or job.kind == "record"

    def ready(self, job: Job) -> bool:
        return (job.law, self._recording(job)) in self._ready

    def _fn(self, job: Job):
        key = (job.law, self._recording(job))
        if key not in self._ready:
            fn, tab, secs = compiled(self.plan, self.plan.law(job.law), key[1], self.devices)
            self.compile_s += secs
            self._ready[key] = (fn, jax.device_put(tab, fn.input_shardings[0][0]))
        return self._ready[key]

    def compute(self, job: Job, progress=None) -> dict:
        """{metric or record field: np.ndarray (stop - start, ...)} for one job;
        ``progress(n)`` is called as each block of n trajectories is done."""
        f, tab = self._fn(job)
        width = len(self.devices) * self.plan.mc.lane
        n = job.stop - job.start
        idx = np.full(-(-n // width) * width, job.start, np.int32)  # padding: a valid index, dropped below
        idx[:n] = np.arange(job.start, job.stop, dtype=np.int32)
        outs = [f(tab, b.reshape(len(self.devices), -1)) for b in idx.reshape(-1, width)]  # async dispatch
        record = job.kind == "record"
        parts = []
        for b in range(len(outs)):
            out, outs[b] = outs[b], None  # the device buffers go as soon as they are fetched
            if self._recording(job) and not record:
                out = out[0]
            parts.append(jax.device_get(out))
            if progress is not None:
                progress(min(width, n - b * width))
        cat = lambda *xs: np.concatenate([x.reshape(width, *x.shape[2:]) for x in xs])[:n]
        if record:
            metrics = jax.tree_util.tree_map(cat, *[o[0] for o in parts])
            rec = jax.tree_util.tree_map(cat, *[o[1] for o in parts])
            return {**metrics._asdict(), **{f"record.{k}": v for k, v in rec._asdict().items()}}
        return jax.tree_util.tree_map(cat, *parts)._asdict()


def compute(out, plan: Plan, jobs: list, quiet: bool = False, devices=None) -> dict:
    """Compute ``jobs`` (skipping none) and write each as a chunk file; returns timing."""
    out = Path(out)
    engine = Engine(plan, devices)
    from tqdm.auto import tqdm

    total = sum(j.stop - j.start for j in jobs)
    bar = tqdm(total=total, unit="traj", disable=quiet or not jobs, file=sys.stderr, dynamic_ncols=True,
               desc="montecarlo")
    compute_s, steps = 0.0, 0
    try:
        for k, job in enumerate(jobs):
            label = f"{job.law} {job.kind} {k + 1}/{len(jobs)}"
            if not engine.ready(job):
                bar.set_postfix_str(label + " (compiling)")
                engine._fn(job)
            bar.set_postfix_str(label)
            t0 = time.perf_counter()
            arrays = engine.compute(job, progress=bar.update)
            wall = time.perf_counter() - t0
            store.write_chunk(out, plan, job, arrays, wall, len(engine.devices))
            compute_s += wall
            steps += (job.stop - job.start) * plan.law(job.law).settings.n_steps
    finally:
        bar.close()
    return {"compile_s": engine.compile_s, "compute_s": compute_s, "vehicle_steps": steps,
            "n_devices": len(engine.devices), "device": str(engine.devices[0].device_kind)}

