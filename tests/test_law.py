"""The Law type: a user law's params and state of any shape through every integration mode,
named from a config ("module:attribute", [controller.params]), swept by a Monte Carlo grid,
and every bad input refused in one line."""
import json
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxusv
from jaxusv import cli, montecarlo
from jaxusv.config import load_config
from jaxusv.model.law import LawError, from_components, get_param, set_param, to_components
from jaxusv.sim.scenario import build
from jaxusv.sim.simulate import run_one, trajectory_key

SHORT = {"simulation.t_final": 1.0, "simulation.record_every": 20, "simulation.integrator": "rk4",
         "trajectory.kind": "line", "initial.eta": [-1.0, -0.5, 0.05]}


def _J(psi):
    c, s = jnp.cos(psi), jnp.sin(psi)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pid(params, ctx, t, eta, nu, z):
    """PID on the body-frame position error; z: its integral (3,)."""
    d = eta - ctx.eta0(t, eta)
    d = d.at[2].set(jnp.arctan2(jnp.sin(d[2]), jnp.cos(d[2])))
    e = _J(eta[2]).T @ d
    tau = -(params["kp"] * e + params["kd"] * nu + params["ki"] * z)
    return jnp.clip(tau, -ctx.tau_max, ctx.tau_max), e


PID = jaxusv.Law("pid", pid, params={"kp": jnp.array([4.0, 4.0, 2.0]), "kd": jnp.array([8.0, 8.0, 2.0]),
                                     "ki": jnp.array([0.1, 0.1, 0.05])}, state=jnp.zeros(3))


#: A law with a state of several leaves and shapes whose rate is known: z_dot = c (constant) and
#: w_dot = -w, so z(t) = z0 + c t and w(t) = w0 exp(-t) whatever the plant does.
C = np.array([[1.0, -2.0], [0.5, 3.0]])


def drift(params, ctx, t, eta, nu, z):
    tau = -params["kd"] * nu - (eta - ctx.eta0(t, eta))
    return tau, {"z": jnp.asarray(C) * params["scale"], "w": -z["w"]}


DRIFT = jaxusv.Law("drift", drift, params={"kd": jnp.array([5.0, 5.0, 1.0]), "scale": 1.0},
                   state={"z": jnp.ones((2, 2)), "w": jnp.array(2.0)})
NONE = jaxusv.Law("damper", lambda p, ctx, t, eta, nu, z: (-p["kd"] * nu, None), params={"kd": jnp.ones(3)})

MODES = {
    "rk4": {},
    "adaptive": {"simulation.integrator": "adaptive", "simulation.rtol": 1e-9, "simulation.atol": 1e-9},
    "sampled": {"controller.sampling": "sampled", "controller.period": 0.005},
    "lag": {"actuator.time_constant": [0.1, 0.1, 0.05]},
}


@pytest.mark.parametrize("mode", list(MODES))
def test_a_state_of_any_shape_is_integrated_in_every_mode(mode):
    res = jaxusv.simulate(None, changes={**SHORT, **MODES[mode]}, law=DRIFT)
    t = res.record["t"][0]
    rec = res.record["theta_hat"][0]  # the law's state flattened in leaf order: w, then z (2, 2) row-major
    assert rec.shape == (len(t), 5)
    np.testing.assert_allclose(rec[:, 1:], 1.0 + t[:, None] * C.ravel(), rtol=1e-12, atol=1e-12)
    if mode == "sampled":  # z_dot is held with the law's output over each period h: w_k+1 = (1 - h) w_k
        h = MODES[mode]["controller.period"]
        np.testing.assert_allclose(rec[:, 0], 2.0 * (1.0 - h) ** np.round(t / h), rtol=1e-12)
    else:
        np.testing.assert_allclose(rec[:, 0], 2.0 * np.exp(-t), rtol=1e-8)
    assert np.isfinite(res.metrics["rms_tau"]).all() and res.metrics["rms_tau"][0, 0] > 0
    ds = res.to_xarray()
    assert ds["theta_hat"].dims == ("time", "state") and ds["theta_hat"].shape == (len(t), 5)


def test_a_law_without_state_and_the_final_state_as_a_pytree():
    res = jaxusv.simulate(None, changes=SHORT, law=NONE)
    assert res.record["theta_hat"].shape == (1, len(res.record["t"][0]), 0)
    s, p = build(load_config(None, SHORT), law=DRIFT, record=False)
    final = run_one(s, p, trajectory_key(0, 0)).final.plant.theta_hat
    assert set(final) == {"z", "w"} and final["z"].shape == (2, 2)
    np.testing.assert_allclose(final["z"], 1.0 + s.t_final * C, rtol=1e-12)


def test_components_round_trip():
    tree = {"a": jnp.arange(6.0).reshape(2, 3), "b": jnp.array(1.5), "c": jnp.arange(3.0)}
    back = from_components(to_components(tree), tree)
    for k in tree:
        np.testing.assert_array_equal(back[k], tree[k])


def test_params_are_traced_leaves_of_Params():
    s, p = build(load_config(None, SHORT), law=PID, record=False)
    assert s.law == PID.with_params(kd=[1.0, 2.0, 3.0])  # one compiled program for any values
    np.testing.assert_array_equal(get_param(p.gains, "kd"), [8.0, 8.0, 2.0])

    def cost(kd):
        m = jaxusv.sim.rollout.rollout(s, p._replace(gains=set_param(p.gains, "kd", kd)), jax.random.key(0)).metrics
        return jnp.sum(m.rms_tau ** 2)
    kd = jnp.array([8.0, 8.0, 2.0])
    g = jax.jit(jax.grad(cost))(kd)
    h, cost = 1e-4, jax.jit(cost)  # one compiled forward program for the six differences
    for i in range(3):
        e = jnp.zeros(3).at[i].set(h)
        fd = (cost(kd + e) - cost(kd - e)) / (2 * h)
        np.testing.assert_allclose(g[i], fd, rtol=1e-5, atol=1e-9)


# --------------------------------------------------------------------------- refusals in one line

@pytest.mark.parametrize("law, message", [
    (jaxusv.Law("bad", lambda p, c, t, e, n, z: (jnp.zeros(2), z), params={"k": 1.0}, state=jnp.zeros(3)),
     r"^law 'bad': tau must be a \(3,\) float array, got \(2,\)"),
    (jaxusv.Law("bad", lambda p, c, t, e, n, z: (jnp.zeros(3), jnp.zeros(2)), params={"k": 1.0}, state=jnp.zeros(3)),
     r"^law 'bad': z_dot must have the state's shapes \(\(3,\) float64\) as floats, got \(2,\)"),
    (jaxusv.Law("bad", lambda p, c, t, e, n, z: (jnp.zeros(3), (z, z)), params={"k": 1.0}, state=jnp.zeros(3)),
     r"^law 'bad': z_dot must have the structure of the state"),
    (jaxusv.Law("bad", lambda p, c, t, e, n, z: (p["nope"], z), params={"k": 1.0}, state=jnp.zeros(3)),
     r"^law 'bad': calling fn\(params, ctx, .*failed: KeyError"),
])
def test_a_bad_law_is_refused_before_anything_compiles(law, message):
    with pytest.raises(LawError, match=message) as e:
        jaxusv.simulate(None, changes=SHORT, law=law)
    assert "\n" not in str(e.value)


def test_bad_law_values_are_refused():
    with pytest.raises(LawError, match=r"^law 'pid' has no param 'kx'; its params: kd, ki, kp$"):
        PID.with_params(kx=1.0)
    with pytest.raises(LawError, match=r"^law 'pid': param 'kd' must be finite numbers of shape \(3,\), got \(2,\)"):
        PID.with_params(kd=[1.0, 2.0])
    with pytest.raises(LawError, match="params must be a dict or a NamedTuple"):
        jaxusv.Law("x", pid, params=jnp.ones(3))
    with pytest.raises(LawError, match="name must be"):
        jaxusv.Law("a/b", pid, params={"k": 1.0})


# --------------------------------------------------------------------------- named in a config

def _module(tmp_path, name, body):
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(body))
    return tmp_path


PID_MODULE = """
    import jax.numpy as jnp
    import jaxusv

    def pid(params, ctx, t, eta, nu, z):
        d = eta - ctx.eta0(t, eta)
        c, s = jnp.cos(eta[2]), jnp.sin(eta[2])
        e = jnp.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], jnp.arctan2(jnp.sin(d[2]), jnp.cos(d[2]))])
        tau = -(params["kp"] * e + params["kd"] * nu + params["ki"] * z)
        return jnp.clip(tau, -ctx.tau_max, ctx.tau_max), e

    LAW = jaxusv.Law("pid", pid, params={"kp": jnp.array([4.0, 4.0, 2.0]), "kd": jnp.array([8.0, 8.0, 2.0]),
                                         "ki": jnp.array([0.1, 0.1, 0.05])}, state=jnp.zeros(3))
    NOT_A_LAW = 3
"""


def _toml(tmp_path, law, extra=""):
    path = tmp_path / "run.toml"
    path.write_text(textwrap.dedent(f"""
        [simulation]
        t_final = 1.0
        record_every = 20
        integrator = "rk4"
        [trajectory]
        kind = "line"
        [controller]
        law = "{law}"
    """) + textwrap.dedent(extra))
    return path


def test_a_law_named_in_a_config_runs_through_the_command_line(tmp_path, monkeypatch):
    monkeypatch.chdir(_module(tmp_path, "mylaw_cli", PID_MODULE))
    path = _toml(tmp_path, "mylaw_cli:LAW", "[controller.params]\nkd = [6.0, 6.0, 2.0]\n")
    assert cli.main(["simulate", str(path), "--out", str(tmp_path / "out")]) == 0
    mode = json.loads((tmp_path / "out" / "summary.json").read_text())["mode"]
    assert (mode["law"], mode["law_origin"], mode["integrator"]) == ("pid", "mylaw_cli:LAW", "rk4")
    direct = jaxusv.simulate(None, changes=SHORT | {"initial.eta": [-10.0, -10.0, 0.0]},
                             law=PID.with_params(kd=[6.0, 6.0, 2.0]))
    with np.load(tmp_path / "out" / "trajectories.npz") as z:
        np.testing.assert_allclose(z["eta"], direct.record["eta"], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("law, extra, culprit", [
    ("no_such_module_x:LAW", "", "controller.law: module 'no_such_module_x' does not import (ModuleNotFoundError"),
    ("mylaw_bad:NOT_A_LAW", "", "controller.law: mylaw_bad:NOT_A_LAW is a int, not a jaxusv.Law"),
    ("mylaw_bad:MISSING", "", "controller.law: module 'mylaw_bad' has no attribute 'MISSING'"),
    ("mylaw_bad:LAW", "[controller.params]\nkd = [1.0, 2.0]\n",
     "controller.params.kd: law 'pid': param 'kd' must be finite numbers of shape (3,), got (2,)"),
    ("mylaw_bad:LAW", "[controller.params]\nkx = 1.0\n", "controller.params.kx: law 'pid' has no param 'kx'"),
    ("mylaw_bad:LAW", "[montecarlo.grid]\nkx = [1.0]\n", "montecarlo.grid.kx: law 'pid' has no param 'kx'"),
    ("rc", "[controller.params]\nkd = 1.0\n", "controller.params: the built-in law 'rc' takes its gains"),
])
def test_a_bad_law_in_a_config_is_one_line_exit_2(tmp_path, monkeypatch, capsys, law, extra, culprit):
    monkeypatch.chdir(_module(tmp_path, "mylaw_bad", PID_MODULE))
    path = _toml(tmp_path, law, extra)
    command = "montecarlo" if "montecarlo" in extra else "simulate"
    assert cli.main([command, str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and culprit in err, err


# --------------------------------------------------------------------------- Monte Carlo over a law's params

def test_a_grid_over_a_user_law_param_equals_simulate_runs(tmp_path):
    kds = [[6.0, 6.0, 2.0], [10.0, 10.0, 2.0]]
    cfg = load_config(None, {**SHORT, "waves.enabled": True, "montecarlo.seeds": 2, "montecarlo.lane": 2,
                             "montecarlo.grid": {"kd": kds}})
    res = montecarlo.run(cfg, tmp_path / "mc", law=PID)
    m = res.metrics["pid"]
    assert m["rms_tau"].shape == (2, 1, 1, 2, 3)
    assert [g["overrides"] for g in res.summary["gain_sets"]["pid"]] == [{"kd": kd} for kd in kds]
    assert not np.allclose(m["rms_tau"][0], m["rms_tau"][1])
    for g, kd in enumerate(kds):
        for seed in range(2):
            one = jaxusv.simulate(cfg.updated({"simulation.seed": 0}), law=PID.with_params(kd=kd), record=False)
            if seed:  # trajectory `seed` of the run draws its waves from fold_in(key(0), seed)
                s, p = build(cfg, law=PID.with_params(kd=kd), record=False)
                one_m = run_one(s, p, trajectory_key(0, seed)).metrics._asdict()
            else:
                one_m = {k: v[0] for k, v in one.metrics.items()}
            for name, v in one_m.items():
                if name != "max_nu_re":
                    np.testing.assert_array_equal(m[name][g, 0, 0, seed], np.asarray(v), err_msg=f"{name} {g} {seed}")
