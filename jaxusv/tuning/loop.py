"""The optimisation loop: an optax chain (clip, Adam/SGD, schedule) on the log-gain pytree,
projected onto the box after every step, with atomic checkpoints and resume.

Every iteration evaluates the current gains z_it on a fresh batch (one estimator call,
:func:`.estimators.evaluate_gradient`) and the initial gains on the same batch (the
region-keeping reference).  Then, in this order:

- a non-finite cost, a non-finite or overflowing gradient (after any fallback), or a
  diverged trajectory stops the run (:class:`TuningStopped`, exit status 3);
- region keeping: if the batch's in-region fraction after entry at z_it is more than
  ``region_keeping`` below the configured initial gains', z_it is refused and the next
  iterate is half-way back to the last accepted gains (no gradient step);
- otherwise z_it is *accepted* and the projected optimiser step u is taken:

  - ``region_step = "backtrack"`` (default): the step is checked on the same batch (common
    random numbers, forward rollouts only) and halved, up to ``backtracks`` times, until the
    new gains keep the region, are finite and diverge nowhere; a step that fails every
    length is dropped (the gains stay where they are, the optimiser state has moved on).
    The next iterate is then feasible on the batch its gradient came from, and refusals
    are rare (a new batch that disagrees);
  - ``region_step = "refuse"``: the step is taken unchecked; a refusal at the next
    iteration halves the optimiser's steps (a trust factor, doubled back by each acceptance).

The gains kept (``tuned_gains.toml``) are the last accepted ones: evaluated, finite, no
diverged trajectory, region kept.  After the last step the final gains get the same check
on one more batch and are kept only if they pass.
"""
from __future__ import annotations

import time
from typing import NamedTuple, Optional

import jax
import numpy as np
import optax

from ..model.control import Gains
from . import estimators
from .checkpoint import load_checkpoint, save_checkpoint
from .evaluation import batch_metrics
from .objective import Problem, training_samples
from .samples import SCREEN_OFFSET, samples
from .section import Tuning
from .space import as_lists, coordinates_like, flat, gains_dict, project, unflat

#: Exit status of ``jaxusv tune`` when a non-finite loss or gradient stopped the run.
EXIT_NONFINITE = 3


class TuningStopped(RuntimeError):
    """The run stopped; ``.z`` holds the last accepted gains, ``.history`` the records."""

    def __init__(self, message: str, z=None, history=None):
        super().__init__(message)
        self.z, self.history = z, history


def optimizer(tc: Tuning):
    n = max(tc.iterations, 1)
    if tc.schedule == "constant":
        lr = tc.learning_rate
    elif tc.schedule == "cosine":
        lr = optax.cosine_decay_schedule(tc.learning_rate, n, alpha=tc.final_lr_fraction)
    else:
        lr = optax.exponential_decay(tc.learning_rate, n, tc.final_lr_fraction)
    step = optax.adam(lr) if tc.optimizer == "adam" else optax.sgd(lr)
    return optax.chain(optax.clip_by_global_norm(tc.clip_norm), step)


class TuneResult(NamedTuple):
    z: Gains                 # the kept coordinates (the final ones when they pass the final check)
    gains: dict              # {"beta", "eps", "ks"} of z
    history: list            # per-iteration records
    status: str              # "done: ..." (what moved, said plainly)
    wall_s: float            # optimiser loop wall time (this process)
    final_check: Optional[dict] = None  # the final gains on one more batch (None: no iterations)


def _z(record, like) -> Gains:
    return coordinates_like(like, {k: np.asarray(v, np.float64) for k, v in record["z"].items()})


def _norm(g: Gains) -> float:
    """|g| (inf when it overflows, NaN when g is not finite)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.linalg.norm(flat(g)))


def _failure(est: dict, tc: Tuning) -> Optional[str]:
    if not np.isfinite(est["cost"]):
        return "non-finite loss"
    if not np.all(np.isfinite(flat(est["grad"]))):
        return f"non-finite gradient ({est['estimator']})"
    if not np.isfinite(_norm(est["grad"])):
        return f"gradient norm overflowed ({est['estimator']}: |grad| = inf)"
    if est.get("fallback_reason") and est["estimator"] in ("reverse", "forward"):
        return f"{est['fallback_reason']} ({est['estimator']}; mode = \"auto\" falls back to {tc.fallback})"
    if est["n_diverged"] > 0:
        return f"diverged trajectories ({est['n_diverged']} of {tc.seeds_per_iteration})"
    return None


def _region_ok(est: dict, ref: dict, tc: Tuning) -> bool:
    return est["keep"] >= ref["keep"] - tc.region_keeping


def _feasible(s: dict, ref: dict, tc: Tuning) -> bool:
    """Gains whose forward check ``s`` is finite, diverges nowhere and keeps the region against ``ref``."""
    return bool(np.isfinite(s["cost"]) and s["n_diverged"] == 0 and _region_ok(s, ref, tc))


def _backtrack(pb: Problem, z: Gains, updates, smp, ref: dict):
    """(next z, the step fraction taken (0: dropped), step lengths checked): the projected step z + f u
    for f = 1, 1/2, ..., 2^-backtracks, the longest one feasible on the batch ``smp`` (one forward
    batch per length checked)."""
    tc = pb.tc
    for k in range(tc.backtracks + 1):
        f = 0.5 ** k
        cand = project(pb.space, optax.apply_updates(z, jax.tree_util.tree_map(lambda u: f * u, updates)))
        if np.array_equal(flat(cand), flat(z)):
            return z, f, k  # the box leaves no step: nothing to check
        if _feasible(estimators.check(pb, [cand], smp)[0], ref, tc):
            return cand, f, k + 1
    return z, 0.0, tc.backtracks + 1


def screen(pb: Problem) -> dict:
    """The start of the gradient steps: the best of ``tuning.screen`` candidates (drawn like random search,
    log-uniform within ``random_search_range`` of the initial coordinates, projected, on their own stream)
    and the initial coordinates, on one batch of the screen's own samples (common random numbers), among
    those that keep the region against the configured gains, finite and diverging nowhere."""
    tc, sp = pb.tc, pb.space
    B = tc.seeds_per_iteration
    rng = np.random.default_rng([pb.seed, 0x5C4EE7])
    r = np.log(tc.random_search_range)
    draws = flat(sp.z0) + rng.uniform(-r, r, size=(tc.screen, sp.n))
    zs = [sp.z_config, sp.z0] + [project(sp, unflat(sp.z0, d)) for d in draws]
    smp = samples(pb.base, pb.seed, SCREEN_OFFSET + np.arange(B), tc.perturbation)
    res = batch_metrics(pb, pb.settings, zs, smp)
    ok = res["ok"].all(axis=1) & ~res["diverged"].any(axis=1)
    keep = np.mean(np.where(np.isfinite(res["first_entry_time"]),
                            np.nan_to_num(res["in_region_fraction_after_entry"]), 0.0), axis=1)
    cost = np.where(ok & (keep >= keep[0] - tc.region_keeping), np.mean(np.where(res["ok"], res["cost"], 0.0), axis=1),
                    np.inf)
    cost[0] = np.inf  # the configured gains are the reference, not a start (z0 is: candidate 1)
    best = int(np.argmin(cost)) if np.isfinite(cost).any() else 1
    return {"z": zs[best], "candidates": len(zs) - 1, "best": best - 1, "cost": float(cost[best]),
            "start_cost": float(cost[1]), "rollouts": len(zs) * B}


def _done(pb: Problem, z: Gains, history: list) -> str:
    n = len(history)
    moved = float(np.max(np.abs(flat(z) - flat(pb.space.z0)))) if pb.n else 0.0
    if moved > 0:
        return (f"done: {n} iterations; the gains moved by up to {moved:.3g} in log-gain "
                f"(x{np.exp(moved):.3g}) from the initial ones")
    return f"done: {n} iterations; the gains did not move (every gradient step was zero or projected away)"


def optimise(pb: Problem, checkpoint_path=None, resume: bool = False, progress: bool = False) -> TuneResult:
    """Run (or continue) the projected optimiser for ``tc.iterations`` iterations.

    Raises :class:`TuningStopped` (after checkpointing) on a non-finite loss or gradient or a diverged
    trajectory; its ``.z`` are the last accepted gains (the initial ones if none was accepted)."""
    tc, sp = pb.tc, pb.space
    opt = optimizer(tc)
    z, state, start, history = sp.z0, opt.init(sp.z0), 0, []
    if resume:
        z, state, start, history, _ = load_checkpoint(checkpoint_path, pb.cfg, sp.z0, state, pb.law)
        history = [h for h in history if not h.get("failed")][:start]  # a stopped run retries its bad iteration
    accepted = [h for h in history if h.get("accepted")]
    kept = _z(accepted[-1], sp.z0) if accepted else sp.z0
    trust = history[-1].get("trust", 1.0) if history else 1.0  # step scale: halved by a region refusal, doubled back
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=tc.iterations, initial=min(start, tc.iterations), desc=f"tune ({tc.mode})", unit="it")
    t_loop = time.perf_counter()

    def checkpoint(it, status):
        if checkpoint_path is not None:
            save_checkpoint(checkpoint_path, pb.cfg, z, state, it, history, status, pb.law)

    screened = None
    if tc.screen and start == 0 and not history and tc.iterations:
        screened = screen(pb)
        z = kept = screened["z"]
        state = opt.init(z)
    good = (z, state, len(history), kept)  # the last consistent (z, optimiser state, iterations done, kept)
    try:
        for it in range(start, tc.iterations):
            t0 = time.perf_counter()
            smp = training_samples(pb, it)
            est = estimators.evaluate_gradient(pb, z, smp, iteration=it)
            ref = estimators.check(pb, [sp.z_config], smp)[0]
            rec = {"iteration": it, **{k: est[k] for k in ("cost", "input", "region", "n_diverged", "keep",
                                                           "estimator", "pathwise_norm", "explosion_ratio",
                                                           "fallback_reason")},
                   "keep_initial": ref["keep"], "rollouts": est["rollouts"] + tc.seeds_per_iteration,
                   "grad_norm": _norm(est["grad"]), "grad": as_lists(est["grad"]), "z": as_lists(z),
                   "gains": gains_dict(sp, pb.base.gains, z)}
            if screened is not None and it == 0:  # the screen's rollouts count in the budget
                rec.update(rollouts=rec["rollouts"] + screened["rollouts"],
                           screen={k: v for k, v in screened.items() if k != "z"})
            failure = _failure(est, tc)
            if failure is not None:
                k = next((h["iteration"] for h in reversed(history) if h.get("accepted")), None)
                status = (f"stopped: {failure} at iteration {it} (cost={est['cost']!r}); kept "
                          + (f"the gains of iteration {k}, the last accepted" if k is not None else
                             "the initial gains (no iteration was accepted)"))
                history.append({**rec, "wall_s": time.perf_counter() - t0, "failed": True, "accepted": False})
                checkpoint(it, status)
                raise TuningStopped(status, kept, history)
            if _region_ok(est, ref, tc):
                kept = z
                rec["accepted"] = True
                updates, state = opt.update(est["grad"], state, z)
                if tc.region_step == "backtrack":
                    z, rec["step_fraction"], rec["step_checks"] = _backtrack(pb, z, updates, smp, ref)
                    rec["rollouts"] += rec["step_checks"] * tc.seeds_per_iteration
                else:
                    trust = min(1.0, 2.0 * trust)
                    z = project(sp, optax.apply_updates(z, jax.tree_util.tree_map(lambda u: trust * u, updates)))
            else:  # region given up: half-way back to the last accepted gains, shorter steps from there
                rec["accepted"] = False
                trust = 0.5 * trust
                z = project(sp, jax.tree_util.tree_map(lambda a, b: 0.5 * (np.asarray(a) + np.asarray(b)), z, kept))
            rec["trust"] = trust
            rec["wall_s"] = time.perf_counter() - t0
            history.append(rec)
            good = (z, state, len(history), kept)
            if bar is not None:
                bar.set_postfix(cost=f"{est['cost']:.4g}", est=est["estimator"], keep=f"{est['keep']:.2f}",
                                grad=f"{rec['grad_norm']:.2g}")
                bar.update(1)
            if (it + 1) % tc.checkpoint_every == 0:
                checkpoint(it + 1, "running")
        it = max(start, tc.iterations)
        final = None
        if history:
            smp = training_samples(pb, it)
            final, ref = estimators.check(pb, [z, sp.z_config], smp)
            final = {**final, "keep_initial": ref["keep"], "batch": it, "accepted": _feasible(final, ref, tc)}
            if final["accepted"]:
                kept = z
        status = _done(pb, kept, history)
        if final is not None and not final["accepted"]:
            status += "; the final gains failed the final check, kept the last accepted ones"
        checkpoint(it, status)
    except KeyboardInterrupt:
        z, state, done, kept = good
        del history[done:]
        checkpoint(done, "interrupted")
        raise
    finally:
        if bar is not None:
            bar.close()
    return TuneResult(kept, gains_dict(sp, pb.base.gains, kept), history, status, time.perf_counter() - t_loop, final)
