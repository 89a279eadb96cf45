"""[tuning] section, the gain pytree and its box, the optimiser loop (checkpoint / resume / stops,
region keeping, reach), step-size independence of the cost, and ``jaxusv tune`` end to end (short horizons).

Loop tests replace the estimator with a fake (``fake`` fixture: monkeypatched, no rollout)."""
import dataclasses
import json
import os
import tomllib

import numpy as np
import pytest
import scipy.stats

from jaxusv import cli, montecarlo
from jaxusv import tuning as tu
from jaxusv.config import ConfigError
from jaxusv.sections import load_config  # every section checked at load

from conftest import SWEEPS

SAMPLED = {"controller.sampling": "sampled", "controller.period": 0.005}


def _cfg(**changes):
    """paper_waves.toml sampled at 200 Hz with a [tuning] table (its check runs only when present)."""
    return load_config(os.path.join(SWEEPS, "paper_waves.toml"), {**SAMPLED, "tuning.iterations": 1, **changes})


# ----------------------------------------------------------------------------- config

def test_defaults_and_round_trip():
    cfg = _cfg(**{"tuning.iterations": 3})
    tc = cfg.extra["tuning"]
    assert tc.free == tu.TUNABLE == ("eps", "beta", "ks") and tc.mode == "auto" and tc.iterations == 3
    assert tc.barrier and tc.fallback == "fd"
    again = load_config(cfg.to_dict())
    assert again.extra["tuning"] == tc
    cfg_ex = load_config(os.path.join(SWEEPS, "tune_nttc_waves.toml"))
    assert cfg_ex.controller.sampling == "sampled" and cfg_ex.extra["tuning"].mode == "auto"
    rc = load_config(os.path.join(SWEEPS, "tune_rc_waves.toml"))
    assert rc.controller.law == "rc" and rc.extra["tuning"].free == ("eps", "beta")


@pytest.mark.parametrize("changes, culprit", [
    ({"tuning.bogus": 1}, "tuning.bogus"),
    ({"tuning.free": ["beta", 3]}, "tuning.free"),
    ({"tuning.bounds": {"eps": [1.0, 0.5]}}, "tuning.bounds.eps"),
    ({"tuning.bounds": {"kd": [1.0, 2.0]}}, "tuning.bounds.kd"),            # not a free param
    ({"tuning.mode": "adjoint"}, "tuning.mode"),
    ({"tuning.w": [1.0, 1.0]}, "tuning.w"),
    ({"tuning.stability_margin": 1.0}, "tuning.stability_margin"),
    ({"controller.law": "rc"}, "tuning.free"),                      # ks has no effect under RC
    ({"controller.sampling": "continuous"}, "tuning"),              # R13: refuse a dt-dependent cost
    ({"tuning.beta": [10.0, 10.0, 1060.0]}, "tuning.beta[2]"),       # beyond margin * sampled bound
    ({"tuning.ks": [0.1, 0.3, 6.0]}, "tuning.ks[0]"),                # below ln(1+omega)/(R-sigma)
    ({"tuning.horizon": 1.0025}, "tuning.horizon"),
    ({"tuning.mode": "adjoint"}, "tuning.mode"),
    ({"tuning.fallback": "reverse"}, "tuning.fallback"),
    ({"tuning.barrier_margin": 1.5}, "tuning.barrier_margin"),
    ({"tuning.region_keeping": 2.0}, "tuning.region_keeping"),
])
def test_config_errors_name_the_key(changes, culprit):
    with pytest.raises(ConfigError) as e:
        _cfg(**changes)
    assert str(e.value).startswith(culprit), str(e.value)


def test_a_builtin_law_tunes_only_its_tunable_gains():
    """Names outside TUNABLE may be a user law's (given to jaxusv.tuning.run): refused once the law is known."""
    cfg = _cfg(**{"tuning.free": ["beta", "kp"]})
    with pytest.raises(ConfigError) as e:
        tu.problem(cfg)
    assert str(e.value).startswith("tuning.free: ") and "'kp'" in str(e.value) and "\n" not in str(e.value)


def test_bounds_narrow_the_box_of_a_builtin_gain():
    cfg = _cfg(**{"tuning.barrier": False, "tuning.bounds": {"eps": [1.0, 10.0], "beta": [[5, 5, 500], [20, 20, 1050]]}})
    sp = tu.problem(cfg).space
    np.testing.assert_allclose([sp.lo.eps, sp.hi.eps], [np.log(1.0 / 5.0), np.log(2.0)], rtol=1e-12)
    np.testing.assert_allclose(np.exp(sp.lo.beta) * [10.0, 10.0, 1000.0], [5.0, 5.0, 500.0], rtol=1e-12)
    np.testing.assert_allclose(sp.hi.beta[:2], np.log(2.0), rtol=1e-12)
    assert sp.hi.beta[2] <= np.log(1.05) + 1e-12  # the tighter of the bound and the R13 box
    with pytest.raises(ConfigError, match=r"^tuning.bounds.eps: the initial value \[?5"):
        tu.problem(_cfg(**{"tuning.barrier": False, "tuning.bounds": {"eps": [6.0, 10.0]}}))


def test_lag_allows_continuous_mode():
    cfg = _cfg(**{"controller.sampling": "continuous", "actuator.time_constant": [0.05, 0.05, 0.05]})
    assert tu.problem(cfg).settings.lag


# ----------------------------------------------------------------------------- size of a run

@pytest.mark.parametrize("changes, culprit", [
    # horizons of 1e7 s: 2e9 steps of 5 ms, the most an int32 step counter holds being 2.1e9
    ({"tuning.horizon": 1e7}, "tuning.horizon"),                  # ran for ever with no progress
    ({"tuning.iterations": 10**7}, "tuning.iterations"),
    ({"tuning.seeds_per_iteration": 10**6, "tuning.mode": "fd"}, "tuning.seeds_per_iteration"),
    ({"tuning.eval_trajectories": 10**6}, "tuning.eval_trajectories"),
    ({"tuning.eval_horizon": 1e7}, "tuning.eval_horizon"),
])
def test_a_run_that_cannot_finish_is_refused_with_its_estimate(changes, culprit):
    with pytest.raises(ConfigError) as e:
        _cfg(**{"tuning.iterations": 30, **changes})
    msg = str(e.value)
    assert e.value.key == culprit and msg.startswith(culprit + ":") and "\n" not in msg, msg
    assert "trajectory-steps" in msg and "tuning.max_steps = 1e+11" in msg
    longest = max([changes.get("tuning.horizon", 0.0), changes.get("tuning.eval_horizon", 0.0), 200.0])
    raised = _cfg(**{"tuning.iterations": 30, **changes, "tuning.max_steps": 1e30,  # the bound is the user's
                     "simulation.t_final": longest})  # a horizon longer than the scenario is refused
    assert tu.work.estimate(raised, raised.extra["tuning"]).total > 1e11


def test_a_reverse_pass_that_cannot_fit_is_refused(monkeypatch):
    cfg = _cfg(**{"tuning.mode": "reverse", "tuning.horizon": 10.0})
    w = tu.work.estimate(cfg, cfg.extra["tuning"])
    assert w.reverse_bytes > 0 and w.per_iteration == (1 + 1 + 1 + tu.Tuning.backtracks) * 8
    monkeypatch.setattr(tu.work, "physical_memory", lambda: w.reverse_bytes)  # half of it is the limit
    with pytest.raises(ConfigError, match="reverse pass of 8 trajectories x 2,000 steps") as e:
        _cfg(**{"tuning.mode": "reverse", "tuning.horizon": 10.0})
    assert e.value.key == "tuning.seeds_per_iteration"  # 8 is its default; 10 s is below the default horizon
    _cfg(**{"tuning.mode": "fd", "tuning.horizon": 10.0})  # no reverse pass: nothing stored


def test_cli_refuses_a_run_that_cannot_finish_before_writing(tmp_path, capsys):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.replace("[tuning]", "[tuning]\nhorizon = 1e9"))
    out = tmp_path / "run"
    assert cli.main(["tune", str(path), "--out", str(out), "--quiet"]) == cli.EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tuning.horizon" in err and "trajectory-steps" in err, err
    assert not out.exists() or not any(out.iterdir())


# ----------------------------------------------------------------------------- parametrisation

def test_constraints_hold_for_any_coordinates():
    cfg = _cfg(**{"tuning.barrier": False})
    pb = tu.problem(cfg)
    sp = pb.space
    np.testing.assert_array_equal(sp.z0.ks, 0.0)  # paper K_s sits on its bound
    assert sp.labels == ("eps", "beta_u", "beta_v", "beta_r", "ks_u", "ks_v", "ks_r")
    g0 = tu.gains_dict(sp, pb.base.gains, sp.z0)
    assert g0["beta"] == [10.0, 10.0, 1000.0] and g0["eps"] == 5.0 and sp.eps_max == np.inf
    assert g0["ks"] == list(sp.ks_min)  # exactly the bound, not one ulp below
    rng = np.random.default_rng(0)
    for v in rng.normal(0.0, 20.0, size=(200, sp.n)):
        g = tu.gains_dict(sp, pb.base.gains, tu.project(sp, tu.unflat(sp.z0, v)))
        assert all(b > 0 for b in g["beta"]) and g["eps"] > 0
        assert all(k >= km for k, km in zip(g["ks"], sp.ks_min))
        # R12 / R13 with the lightest perturbed vessel: beta/m_ii * period < 2, * dt < 2.78
        v, s = cfg.vessel.params(), pb.tc.perturbation  # added masses are negative: (1 - s) is the light corner
        m_min = np.array([v.m - v.Xudot * (1 - s), v.m - v.Yvdot * (1 - s), v.Iz - v.Nrdot * (1 - s)])
        assert max(np.array(g["beta"]) / m_min) * 0.005 < 2.0
    # the tuned fragment is a valid config with any projected z
    frag = tomllib.loads(tu.gains_fragment(tu.gains_dict(sp, pb.base.gains, tu.project(sp, tu.unflat(sp.z0, np.full(sp.n, 50.0))))))
    frag["controller"].update(sampling="sampled", period=0.005)
    assert load_config(frag).controller.beta[2] < 1064.0


def test_perturbations_and_disjoint_streams():
    pb = tu.problem(_cfg(**{"tuning.seeds_per_iteration": 4}))
    train = tu.training_samples(pb, 0)
    held = tu.samples(pb.base, pb.seed, tu.HELD_OUT_OFFSET + np.arange(4), pb.tc.perturbation)
    nominal = pb.base.vessel._asdict()
    for name, v in train.vessels._asdict().items():
        ratio = np.asarray(v) / nominal[name] if nominal[name] != 0 else np.ones(4)
        if name in ("m", "Iz", "xg"):
            np.testing.assert_array_equal(ratio, 1.0)
        else:
            assert np.all(np.abs(ratio - 1.0) <= 0.1 + 1e-12), name
    assert not np.allclose(train.vessels.Yvv, held.vessels.Yvv)
    again = tu.training_samples(pb, 0)  # deterministic
    np.testing.assert_array_equal(again.vessels.Yvv, train.vessels.Yvv)


# ----------------------------------------------------------------------------- optimiser loop

def _target(beta, eps, ks):
    return tu.flat(tu.coordinates(beta=np.asarray(beta, float), eps=np.float64(eps), ks=np.asarray(ks, float)))


def _z(h):
    """A history record's coordinates as a flat vector."""
    return tu.flat(tu.coordinates(**{k: np.asarray(v, float) for k, v in h["z"].items()}))


def _estimate(z, cost, grad, **extra):
    return {"cost": cost, "input": cost, "region": 0.0, "n_diverged": 0, "keep": 1.0, "grad": tu.unflat(z, grad),
            "estimator": "reverse", "pathwise_norm": None, "explosion_ratio": 0.0,
            "fallback_reason": None, "rollouts": 1, **extra}


@pytest.fixture
def fake(monkeypatch):
    """``fake(fn)``: the loop's estimator becomes ``fn(z) -> dict`` (see :func:`_estimate`), the region-keeping
    reference and final check report ``keep = 1`` and no divergence.  Returns the list of evaluated z (flat)."""
    def install(fn, check=None):
        calls = []

        def est(pb, z, smp, mode=None, iteration=0):
            calls.append(tu.flat(z))
            return fn(z)

        def chk(pb, zs, smp):
            return [check(z) if check else {"cost": 0.0, "input": 0.0, "region": 0.0, "n_diverged": 0, "keep": 1.0}
                    for z in zs]

        monkeypatch.setattr(tu.estimators, "evaluate_gradient", est)
        monkeypatch.setattr(tu.estimators, "check", chk)
        return calls
    return install


def _quadratic(target):
    """J = |z - target|^2 (no rollout); ``target`` flat, in ``Space.labels`` order."""
    def est(z):
        d = tu.flat(z) - target
        return _estimate(z, float(d @ d), 2 * d)
    return est


def _small(**changes):
    return tu.problem(_cfg(**{"tuning.seeds_per_iteration": 1, "tuning.learning_rate": 0.2,
                              "tuning.schedule": "constant", "tuning.clip_norm": 10.0, **changes}))


@pytest.mark.parametrize("opt", ["adam", "sgd"])
def test_projected_steps_respect_the_box(tmp_path, fake, opt):
    fake(_quadratic(target := _target([3.0, -1.0, 5.0], 0.5, [-2.0, 1.0, 9.0])))  # beyond the beta3 cap, K_s box
    pb = _small(**{"tuning.iterations": 40, "tuning.optimizer": opt, "tuning.clip_norm": 100.0, "tuning.barrier": False})
    res = tu.optimise(pb, tmp_path / "ck.npz")
    lo, hi = tu.flat(pb.space.lo), tu.flat(pb.space.hi)
    for z in [_z(h) for h in res.history] + [tu.flat(res.z)]:
        assert np.all(z <= hi) and np.all(z >= lo)
    clipped = np.clip(target, lo, hi)
    at_bound = clipped != target
    assert at_bound.sum() == 3
    np.testing.assert_array_equal(tu.flat(res.z)[at_bound], clipped[at_bound])  # pinned on the active bounds
    np.testing.assert_allclose(tu.flat(res.z), clipped, atol=1e-6 if opt == "sgd" else 0.3)
    assert res.status.startswith("done: 40 iterations; the gains moved")


def test_reach_several_decades_with_the_default_budget(tmp_path, fake):
    """eps from 5 to 1e-3 (8.5 in log-gain) with the default optimiser, schedule and iterations."""
    pb = tu.problem(_cfg(**{"tuning.barrier": False, "tuning.free": ["eps"], "tuning.iterations": tu.Tuning.iterations}))
    goal = np.log(1e-3 / 5.0)
    fake(_quadratic(np.array([goal])))
    res = tu.optimise(pb)
    assert res.gains["eps"] == pytest.approx(1e-3, rel=0.5)  # within a factor 1.5 of the target, 3.7 decades away


def test_resume_continues_exactly(tmp_path, fake):
    fake(_quadratic(_target([-0.5, -1 / 3, 0.0], -1 / 6, [1 / 6, 1 / 3, 0.5])))
    full = tu.optimise(_small(**{"tuning.iterations": 6}), tmp_path / "a.npz")
    tu.optimise(_small(**{"tuning.iterations": 3, "tuning.checkpoint_every": 2}), tmp_path / "b.npz")
    rest = tu.optimise(_small(**{"tuning.iterations": 6, "tuning.checkpoint_every": 2}), tmp_path / "b.npz",
                       resume=True)
    np.testing.assert_array_equal(tu.flat(rest.z), tu.flat(full.z))
    assert [h["cost"] for h in rest.history] == [h["cost"] for h in full.history]
    with pytest.raises(ConfigError, match="another config"):
        tu.optimise(_small(**{"tuning.iterations": 6, "tuning.learning_rate": 0.3}), tmp_path / "b.npz", resume=True)
    # a format-1 checkpoint (one flat z) is refused with a message
    with np.load(tmp_path / "b.npz") as d:
        old = {k: d[k] for k in d.files if not k.startswith("z.") and k != "format"}
    np.savez(tmp_path / "old.npz", z=np.zeros(7), **old)
    with pytest.raises(ConfigError, match="format 1"):
        tu.optimise(_small(**{"tuning.iterations": 6, "tuning.checkpoint_every": 2}), tmp_path / "old.npz",
                    resume=True)


def test_nonfinite_gradient_stops_and_keeps_last_good_gains(tmp_path, fake):
    good = _quadratic(_target([0.2, 0.2, 0.0], 0.2, [0.2, 0.2, 0.2]))
    calls = fake(lambda z: good(z) if len(calls) != 4 else _estimate(z, good(z)["cost"], np.full(7, np.nan)))
    with pytest.raises(tu.TuningStopped, match="non-finite gradient .* at iteration 3") as e:
        tu.optimise(_small(**{"tuning.iterations": 10}), tmp_path / "ck.npz")
    # kept: iteration 2's gains, the last accepted ones (iteration 3's evaluation failed)
    np.testing.assert_array_equal(tu.flat(e.value.z), calls[2])
    with np.load(tmp_path / "ck.npz") as d:  # the checkpoint retries iteration 3 on resume
        np.testing.assert_array_equal(np.concatenate([np.ravel(d[f"z.{n}"]) for n in tu.TUNABLE]), calls[3])
        assert int(d["iteration"]) == 3 and "non-finite" in str(d["status"])


def test_overflowing_gradient_norm_is_a_failure_not_done(tmp_path, fake):
    """Issue 14 item 2: finite gradients of 1e200 have an infinite norm; clipping then zeroes every update
    and the gains never move.  That must stop the run, not end it as "done"."""
    fake(lambda z: _estimate(z, 1.0, np.full(7, 1e200)))
    with pytest.raises(tu.TuningStopped, match="gradient norm overflowed") as e:
        tu.optimise(_small(**{"tuning.iterations": 3}))
    assert e.value.history[-1]["grad_norm"] == np.inf


def test_kept_gains_never_diverged(tmp_path, fake):
    """Issue 14 item 3: a step whose gains diverge (iteration 1) stops the run; the kept gains are
    iteration 0's, whose evaluation did not diverge -- not iteration 1's."""
    calls = fake(lambda z: _estimate(z, 1.0, np.ones(7), n_diverged=0 if len(calls) == 1 else 1))
    with pytest.raises(tu.TuningStopped, match=r"diverged trajectories \(1 of 1\) at iteration 1") as e:
        tu.optimise(_small(**{"tuning.iterations": 5}), tmp_path / "ck.npz")
    np.testing.assert_array_equal(tu.flat(e.value.z), calls[0])
    assert not np.array_equal(calls[1], calls[0])
    # diverged at iteration 0: the initial gains are kept
    fake(lambda z: _estimate(z, 1.0, np.ones(7), n_diverged=2))
    with pytest.raises(tu.TuningStopped, match="kept the initial gains") as e:
        tu.optimise(_small(**{"tuning.iterations": 5}))
    np.testing.assert_array_equal(tu.flat(e.value.z), calls[0])


def _region_problem(fake, step):
    """The cost pulls eps down without bound; below z_eps = -1 the ship would leave its region
    (keep 0.5 against the initial gains' 1.0)."""
    keep = lambda z: 1.0 if float(z.eps) > -1.0 else 0.5
    fake(lambda z: _estimate(z, float(np.exp(z.eps)), np.array([float(np.exp(z.eps))]), keep=keep(z)),
         check=lambda z: {"cost": 0.0, "input": 0.0, "region": 0.0, "n_diverged": 0, "keep": keep(z)})
    return _small(**{"tuning.iterations": 20, "tuning.free": ["eps"], "tuning.barrier": False,
                     "tuning.learning_rate": 0.3, "tuning.region_step": step})


def test_region_keeping_refuses_iterates_that_give_up_the_region(fake):
    """region_step = "refuse": iterates that give up the region are refused; the kept gains keep it."""
    pb = _region_problem(fake, "refuse")
    res = tu.optimise(pb)
    refused = [h for h in res.history if not h["accepted"]]
    assert refused and all(h["keep"] < h["keep_initial"] - pb.tc.region_keeping for h in refused)
    assert all(h["keep"] >= h["keep_initial"] - pb.tc.region_keeping for h in res.history if h["accepted"])
    assert -1.0 < float(res.z.eps) < -0.5  # pressed against the region limit, not beyond it
    off = tu.optimise(tu.problem(pb.cfg.updated({"tuning.region_keeping": 1.0})))
    assert float(off.z.eps) < -1.0  # the constraint is what held it


def test_backtracking_shortens_steps_until_the_region_is_kept(fake):
    """region_step = "backtrack" (the default): a step that would give up the region is halved until it keeps
    it, on the batch its gradient came from; no iterate is refused."""
    pb = _region_problem(fake, "backtrack")
    assert tu.Tuning().region_step == "backtrack"
    res = tu.optimise(pb)
    assert all(h["accepted"] for h in res.history)
    assert all(float(h["z"]["eps"]) > -1.0 for h in res.history) and float(res.z.eps) > -1.0
    fractions = [h["step_fraction"] for h in res.history]
    assert 1.0 in fractions and any(0.0 < f < 1.0 for f in fractions) and min(fractions) >= 0.0
    # each step length checked costs one forward batch (B = 1), counted in the budget random search gets
    assert all(h["rollouts"] >= 1 + 1 + 1 for h in res.history)
    # pressed against the region limit: within the shortest step tried (lr x 2^-backtracks) of it
    assert -1.0 < float(res.z.eps) < -1.0 + pb.tc.learning_rate * 0.5 ** pb.tc.backtracks


# ----------------------------------------------------------------------------- meaning of the cost

def test_cost_and_gradient_converge_when_dt_halves():
    """Sampled at 200 Hz, the cost and its gradient move by < 1 % from dt = 5 ms to 2.5 ms
    (same wave path: the wave force is held over 2 fine steps, as in convergence.py)."""
    ch = {"simulation.t_final": 2.0, "initial.eta": [-1.0, 0.5, 0.0], "tuning.seeds_per_iteration": 2}
    pb = tu.problem(_cfg(**ch))
    fine_cfg = _cfg(**ch, **{"simulation.dt": 0.0025})
    fine = tu.problem(fine_cfg, wave_hold=2)
    assert fine.settings.period_steps == 2 and fine.settings.n_steps == 2 * pb.settings.n_steps
    smp = tu.training_samples(pb, 0)
    a = tu.evaluate_gradient(pb, pb.space.z0, smp, "forward")
    b = tu.evaluate_gradient(fine, fine.space.z0, smp, "forward")
    a["grad"], b["grad"] = tu.flat(a["grad"]), tu.flat(b["grad"])
    assert abs(b["cost"] / a["cost"] - 1) < 0.01
    assert np.linalg.norm(b["grad"] - a["grad"]) < 0.01 * np.linalg.norm(a["grad"])
    np.testing.assert_allclose(b["grad"], a["grad"], rtol=0.01, atol=0.01 * np.abs(a["grad"]).max())


# ----------------------------------------------------------------------------- gradients inside the barrier

#: The Table 2 scenario as tuned (sweeps/tune_nttc_waves.toml: waves, sampled at 200 Hz, the paper's initial
#: state, eps started on the barrier) over the sweep's 60 s training horizon, one trajectory; K_s above its
#: bound so that every difference is central.  The cost is compilation (reverse, forward, fd: 49 s of CPU time,
#: 47 s wall on the shared 2-core machine; over 4 s instead of 60 s, 7 s less), so a shorter horizon would not help.
BARRIER_60S = {"tuning.seeds_per_iteration": 1, "tuning.ks": [0.3, 0.3, 6.0]}


def test_pathwise_and_fd_gradients_agree_inside_the_barrier():
    """Reverse and forward mode agree to round-off; central differences at h and h/4 (h = 1e-4 in log-gain)
    agree with them in every coordinate where the two quotients agree with each other (no jump of
    sign(delta_eta) or kink of a saturation straddled within +-h: tests/test_gradients.py)."""
    pb = tu.problem(load_config(os.path.join(SWEEPS, "tune_nttc_waves.toml"), BARRIER_60S))
    assert pb.settings.t_final == 60.0 and pb.settings.sampling == "sampled" and pb.settings.waves
    z = pb.space.z0
    assert pb.barrier is not None and float(pb.base.gains.eps) * np.exp(float(z.eps)) < pb.barrier.eps_max
    smp = tu.training_samples(pb, 0)
    grad = lambda p, mode: (lambda o: (o, tu.flat(o["grad"])))(tu.evaluate_gradient(p, z, smp, mode))
    fd_at = lambda h: grad(dataclasses.replace(pb, tc=dataclasses.replace(pb.tc, fd_step=h)), "fd")[1]
    (rev, r), (fwd, f) = grad(pb, "reverse"), grad(pb, "forward")
    assert rev["fallback_reason"] is None and rev["explosion_ratio"] < pb.tc.explosion_ratio  # nothing explodes
    assert rev["cost"] == pytest.approx(fwd["cost"], rel=1e-13)
    scale = np.abs(r).max()
    np.testing.assert_allclose(r, f, rtol=1e-10, atol=1e-12 * scale)
    q, q4 = fd_at(1e-4), fd_at(2.5e-5)
    smooth = np.isclose(q, q4, rtol=1e-4, atol=1e-6 * scale)
    assert smooth.sum() >= 4, (pb.space.labels, q, q4)  # measured: 4 of the 7 (eps, beta_r, ks_r straddle)
    np.testing.assert_allclose(q[smooth], r[smooth], rtol=1e-4, atol=1e-6 * scale)
    assert np.all(np.abs(r[smooth]) > 1e-8 * scale)  # real derivatives, not zeros on both sides


# ----------------------------------------------------------------------------- CLI

TINY = """
[simulation]
t_final = 1.0
dt = 0.005
record_every = 10
[trajectory]
kind = "line"
[initial]
eta = [-1.0, 0.5, 0.0]
[controller]
sampling = "sampled"
period = 0.005
[waves]
enabled = true
[tuning]
free = ["eps"]
mode = "fd"
iterations = 2
seeds_per_iteration = 2
eval_trajectories = 3
checkpoint_every = 1
"""


def test_cli_tune_end_to_end(tmp_path, capsys):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    out = tmp_path / "run"
    assert cli.main(["tune", str(path), "--out", str(out), "--quiet"]) == 0
    for f in ("config.json", "checkpoint.npz", "history.json", "tuned_gains.toml", "tuned_config.toml",
              "summary.json", "loss.png", "inputs.png"):
        assert (out / f).is_file(), f
    s = json.loads((out / "summary.json").read_text())
    history = json.loads((out / "history.json").read_text())
    # fd: 3 rollouts per sample, plus the initial gains on the same batch (region-keeping reference), plus
    # one batch per step length the backtracking step checked (f = 1, 1/2, ...; 0: all backtracks + 1 failed)
    assert [h["rollouts"] for h in history] == [2 * 3 + 2 + 2 * h["step_checks"] for h in history]
    assert all(h["step_checks"] >= 1 and (h["step_fraction"] == 0.5 ** (h["step_checks"] - 1) or
                                         h["step_fraction"] == 0.0) for h in history)
    assert [h["estimator"] for h in history] == ["fd"] * 2
    budget = sum(h["rollouts"] for h in history)
    assert s["iterations"] == 2 and s["rollouts"] == budget and s["random_search"]["candidates"] == budget // 2
    w = tu.work.estimate(load_config(path), load_config(path).extra["tuning"])  # the size estimate bounds it
    assert w.per_iteration == 2 * 3 + 2 + 2 * (tu.Tuning.backtracks + 1) and 2 * w.per_iteration >= budget
    assert w.training_steps == 200 and w.held_out == 3 * 3 * 200
    assert s["work_estimate"]["per_iteration"] == w.per_iteration and s["work_estimate"]["total"] == w.total
    # the paired difference and its Student-t interval, recomputed from the per-trajectory costs
    paired = s["held_out"]["paired"]["tuned"]["cost"]
    per = s["held_out"]["per_trajectory"]
    d = np.asarray(per["tuned"]["cost"]) - np.asarray(per["initial"]["cost"])
    half = scipy.stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
    assert paired["n"] == 3 and paired["diff"] == pytest.approx(d.mean(), rel=1e-12, abs=1e-15)
    np.testing.assert_allclose(paired["ci95"], [d.mean() - half, d.mean() + half], rtol=1e-6, atol=1e-12)
    # through the Monte Carlo engine, on its own seed stream; the same numbers in process on those samples
    ho = s["held_out"]
    assert ho["engine"] == "montecarlo" and ho["seed"] == tu.heldout.HELD_OUT_SEED
    assert ho["convergence"]["status"] == "not checked" and ho["convergence"]["integrator"] == "rk4"  # sampled: R13
    mc = montecarlo.load(out / "held_out").metrics["nttc"]
    assert mc["rms_tau"].shape == (3, 1, 1, 3, 3)  # (initial, tuned, random search) x level x perturbation x seed
    for g, name in enumerate(("initial", "tuned", "random_search")):
        np.testing.assert_array_equal(np.asarray(per[name]["rms_tau"]), mc["rms_tau"][g, 0, 0])
    # the fragment is accepted on its own and merged into the run's config
    frag = tomllib.loads((out / "tuned_gains.toml").read_text())
    assert set(frag["controller"]) == {"beta", "eps", "ks"}
    load_config(frag)
    tuned = load_config(out / "tuned_config.toml")
    assert tuned.controller.eps == frag["controller"]["eps"] and tuned.controller.sampling == "sampled"
    # a refused resume (another config) changes nothing in the directory, so a plain resume still works
    before = (out / "config.json").read_bytes()
    assert cli.main(["tune", "--resume", str(out), "--quiet", "--set", "controller.law=rc"]) == cli.EXIT_INPUT
    assert (out / "config.json").read_bytes() == before
    # resume of a finished run: no new iterations, same gains
    assert cli.main(["tune", "--resume", str(out), "--quiet"]) == 0
    assert tomllib.loads((out / "tuned_gains.toml").read_text()) == frag
    assert cli.main(["tune", str(path), "--quiet"]) == cli.EXIT_INPUT  # neither --out nor --resume


def test_cli_nan_stop_exit_status(tmp_path, fake, capsys):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.replace("iterations = 2", "iterations = 5"))
    seen = fake(lambda z: _estimate(z, 1.0, np.full(1, np.nan if len(seen) == 3 else 1.0)))
    out = tmp_path / "run"
    assert cli.main(["tune", str(path), "--out", str(out), "--quiet"]) == tu.EXIT_NONFINITE
    err = capsys.readouterr().err
    assert "non-finite gradient" in err and "at iteration 2" in err and "tuned_gains.toml" in err
    eps = tomllib.loads((out / "tuned_gains.toml").read_text())["controller"]["eps"]
    assert eps == pytest.approx(5.0 * np.exp(seen[1][0]), rel=1e-12)  # iteration 1's: the last accepted


# ----------------------------------------------------------------------------- a user law's params

import pid_law  # noqa: E402  (tests/pid_law.py: a PID with an integral state, as a user writes it)

#: A short sampled scenario for the PID (1 s, one trajectory per batch).
PID_RAW = {"simulation": {"t_final": 1.0, "dt": 0.005, "record_every": 10}, "trajectory": {"kind": "line"},
           "initial": {"eta": [-1.0, 0.5, 0.0]}, "controller": {"sampling": "sampled", "period": 0.005},
           "waves": {"enabled": True},
           "tuning": {"free": ["kd", "kp"], "iterations": 1, "seeds_per_iteration": 1, "eval_trajectories": 0,
                      "random_search": False}}


def _pid_cfg(**tuning):
    raw = {**PID_RAW, "tuning": {**PID_RAW["tuning"], **tuning}}
    return load_config(raw)


def test_user_law_params_are_freed_by_name():
    pb = tu.problem(_pid_cfg(bounds={"kd": [1.0, [20.0, 20.0, 5.0]]}), law=pid_law.LAW)
    sp = pb.space
    assert sp.free == ("kd", "kp") and sp.labels == ("kd_u", "kd_v", "kd_r", "kp_u", "kp_v", "kp_r")
    assert pb.barrier is None and sp.beta_bound is None and sp.linear == ()   # no model-derived bounds
    np.testing.assert_allclose(np.exp(sp.hi["kd"]) * [8.0, 8.0, 2.0], [20.0, 20.0, 5.0], rtol=1e-12)
    np.testing.assert_allclose(sp.hi["kp"], np.log(tu.GAIN_SPAN))  # log coordinates, a factor GAIN_SPAN
    g = tu.gains_dict(sp, pb.base.gains, tu.unflat(sp.z0, np.full(6, np.log(2.0))))
    np.testing.assert_allclose(g["kd"], [16.0, 16.0, 4.0]) and np.testing.assert_allclose(g["ki"], [0.1, 0.1, 0.05])
    # a param with a zero entry tunes linearly (g = g0 + z)
    shifted = pid_law.LAW.with_params(ki=np.array([0.0, 0.1, 0.05]))
    sp = tu.problem(_pid_cfg(free=["ki"]), law=shifted).space
    assert sp.linear == ("ki",)
    g = tu.gains_dict(sp, tu.problem(_pid_cfg(free=["ki"]), law=shifted).base.gains, tu.unflat(sp.z0, np.full(3, 0.5)))
    np.testing.assert_allclose(g["ki"], [0.5, 0.6, 0.55])


@pytest.mark.parametrize("changes, culprit", [
    ({"free": ["kd", "kx"]}, "tuning.free: law 'pid' has no param 'kx'; its params: kd, ki, kp"),
    ({"bounds": {"kd": [9.0, 20.0]}}, "tuning.bounds.kd: the initial value"),
    ({"bounds": {"kd": [[1.0, 1.0], 20.0]}}, "tuning.bounds.kd: [lo, hi] must be numbers or lists of 3"),
])
def test_user_law_bad_free_names_and_boxes_are_one_line(tmp_path, changes, culprit):
    with pytest.raises(ConfigError) as e:
        tu.run(_pid_cfg(**changes), law=pid_law.LAW, out=tmp_path / "run")
    assert str(e.value).startswith(culprit) and "\n" not in str(e.value), str(e.value)
    assert not (tmp_path / "run").exists()  # refused before anything is written


def test_estimators_work_on_a_user_law():
    """reverse and forward agree to round-off on the PID; central differences at h and h/4 agree with
    them; auto runs forward or reverse by the number of coordinates."""
    pb = tu.problem(_pid_cfg(free=["kd"]), law=pid_law.LAW)
    smp = tu.training_samples(pb, 0)
    z = pb.space.z0
    rev, fwd = (tu.evaluate_gradient(pb, z, smp, m) for m in ("reverse", "forward"))
    r, f = tu.flat(rev["grad"]), tu.flat(fwd["grad"])
    scale = np.abs(r).max()
    assert scale > 0 and rev["cost"] == pytest.approx(fwd["cost"], rel=1e-13)
    np.testing.assert_allclose(r, f, rtol=1e-10, atol=1e-12 * scale)
    fd = lambda h: tu.flat(tu.evaluate_gradient(dataclasses.replace(pb, tc=dataclasses.replace(pb.tc, fd_step=h)),
                                                z, smp, "fd")["grad"])
    q, q4 = fd(1e-4), fd(2.5e-5)
    np.testing.assert_allclose(q4, r, rtol=1e-4, atol=1e-6 * scale)
    np.testing.assert_allclose(q, q4, rtol=1e-3, atol=1e-6 * scale)
    auto = tu.evaluate_gradient(pb, z, smp, "auto")
    assert auto["estimator"] == "forward" and np.allclose(tu.flat(auto["grad"]), f, rtol=1e-12)


def test_tune_a_user_law_through_the_library(tmp_path):
    # forward mode: a fraction of reverse mode's compile; reverse mode on a user law is test_estimators_work_on_a_user_law's
    res = tu.run(_pid_cfg(iterations=2, eval_trajectories=2, random_search=True, mode="forward",
                          learning_rate=0.3), law=pid_law.LAW)
    assert set(res.params) == {"kp", "kd", "ki"} and res.params["ki"] == [0.1, 0.1, 0.05]  # ki is not free
    assert res.mode["law"] == "pid" and res.mode["law_origin"] == "python" and res.mode["estimators"] == {"forward": 2}
    rows = {r["gains"]: r for r in res.table()}
    assert set(rows) == {"initial", "tuned", "random_search"} and rows["tuned"]["n"] == 2
    assert res.convergence["status"] == "not checked" and res.held_out["engine"] == "in-process"
    assert np.isfinite(rows["tuned"]["cost"]) and len(rows["tuned"]["rms_tau_change"]) == 3
    assert res.random_search["rollouts"] == sum(h["rollouts"] for h in res.history) // 1
    assert not any(tmp_path.iterdir())  # no out: nothing written


def test_a_user_law_resume_refuses_another_law(tmp_path, fake):
    calls = fake(_quadratic(np.zeros(6)))
    cfg = _pid_cfg(iterations=2, checkpoint_every=1)
    tu.run(cfg, law=pid_law.LAW, out=tmp_path / "run")
    assert (tmp_path / "run" / "law.json").is_file() and len(calls) == 2
    for other, says in [(pid_law.LAW.with_params(ki=np.array([0.2, 0.2, 0.1])), "its code, params or state differ"),
                        (None, "give it again")]:
        with pytest.raises(ConfigError, match=says) as e:
            tu.run(cfg.updated({"tuning.iterations": 3}), law=other, out=tmp_path / "run", resume=True)
        assert "'pid'" in str(e.value)
    tu.run(cfg.updated({"tuning.iterations": 3}), law=pid_law.LAW, out=tmp_path / "run", resume=True)
    assert len(calls) == 3


def test_cli_tunes_a_law_named_in_toml_from_outside_the_repository(tmp_path):
    """controller.law = "mylaw:LAW", run from a directory outside the repository (the module imports from
    there; jaxusv from PYTHONPATH)."""
    import shutil
    import subprocess
    import sys

    from conftest import ROOT

    shutil.copy(os.path.join(ROOT, "tests", "pid_law.py"), tmp_path / "mylaw.py")
    text = (TINY.replace('[controller]\n', '[controller]\nlaw = "mylaw:LAW"\n')
            .replace('free = ["eps"]', 'free = ["kd", "kp"]\n[tuning.bounds]\nkd = [1.0, 50.0]')
            .replace("eval_trajectories = 3", "eval_trajectories = 0"))  # held-out runs: test_cli_tune_end_to_end
    tuning, bounds = text.split("[tuning.bounds]")
    bounds_line, rest = bounds.strip().split("\n", 1)
    (tmp_path / "pid.toml").write_text(tuning + rest + "\n[tuning.bounds]\n" + bounds_line + "\n")
    env = {**os.environ, "PYTHONPATH": ROOT}
    p = subprocess.run([sys.executable, "-m", "jaxusv", "tune", "pid.toml", "--out", "run", "--quiet"], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["mode"]["law"] == "pid" and s["mode"]["law_origin"] == "mylaw:LAW"
    frag = tomllib.loads((tmp_path / "run" / "tuned_gains.toml").read_text())
    assert set(frag["controller"]["params"]) == {"kp", "kd", "ki"}
    tuned = load_config(tmp_path / "run" / "tuned_config.toml")
    assert tuned.controller.law == "mylaw:LAW" and tuned.controller.params["kd"] == frag["controller"]["params"]["kd"]
    bad = subprocess.run([sys.executable, "-m", "jaxusv", "tune", "pid.toml", "--out", "bad", "--quiet",
                          "--set", 'tuning.free=["kx"]'], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "'kx'" in bad.stderr, bad.stderr
