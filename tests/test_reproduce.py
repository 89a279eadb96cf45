"""`jaxusv reproduce --quick` end to end, plus the pieces it is built from.

The end-to-end test runs the command in a fresh process (as CI and users do) once per
session; the other tests read its output directory.  Figure functions are tested on
synthetic series (no JAX).
"""
import json
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT, SWEEPS

from jaxusv.paper import figures as plots

from jaxusv import paper as reproduce
from jaxusv.config import load_config

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="session")
def quick_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "out"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "jaxusv", "reproduce", "--quick", "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    print(f"jaxusv reproduce --quick: {wall:.1f} s")
    return out


def test_quick_writes_every_output(quick_dir):
    for name in ("table2.md", "table2.json", "claims.md", "claims.json", "sensitivity.md", "sensitivity.json",
                 "README.md", "reproduce.json"):
        assert (quick_dir / name).stat().st_size > 0, name
    for name in reproduce.FIGURES:
        data = (quick_dir / "figures" / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000, name
    for mode in reproduce.MODES:
        assert (quick_dir / "figures" / f"mc_{mode}" / "rms_tau.png").exists()
    for run in ("calm_rc", "calm_nttc", "waves_rc", "waves_nttc"):
        summary = json.loads((quick_dir / "runs" / run / "summary.json").read_text())
        assert summary["config"]["controller"]["law"] == run.split("_")[1]
        with np.load(quick_dir / "runs" / run / "trajectories.npz") as z:
            assert z["eta"].shape[-1] == 3 and np.isfinite(z["eta"]).all()


def test_quick_table2(quick_dir):
    t2 = json.loads((quick_dir / "table2.json").read_text())
    assert t2["paper"] == {"rc": [6.41, 3.71, 1.26], "nttc": [4.65, 3.45, 1.14]}
    assert set(t2["modes"]) == {"converged", "continuous_rk4", "sampled"}
    q = reproduce.QUICK
    for mode, e in t2["modes"].items():
        assert e["engine"] == "jaxusv.montecarlo.run"
        assert e["changes"] == reproduce.MODES[mode]  # the integrator is named, never the default
        for law in ("rc", "nttc"):
            d = e["laws"][law]
            assert d["n_seeds"] == (q.converged_seeds if mode == "converged" else q.mc_seeds) and d["n_diverged"] == 0
            assert np.all(np.isfinite(d["single_seed"])) and np.all(np.isfinite(d["mc_rms_tau"]["mean"]))
            # Monte Carlo trajectory 0 has the single run's sea; vmapped arithmetic differs in the last
            # bits, which the saturated law amplifies (docs/development/architecture.md), so only close, not equal.
            np.testing.assert_allclose(d["mc_seed0_rms_tau"], d["single_seed"], rtol=0.05)
            assert d["mc_rms_tau"]["n"] == [d["n_seeds"] - d["n_diverged"]] * 3  # the CI is over the kept seeds
            if mode in reproduce.STUDY_MODES:
                assert [r["dt"] for r in d["study"]] == [0.005 / 2**j for j in range(q.levels)]
            else:
                assert d["study"] is None
        # NTTC - RC is paired over the same seas: the mean difference is the difference of the means
        p = e["paired_nttc_minus_rc"]
        assert p["n"] == e["laws"]["rc"]["n_seeds"]
        for qty, k in (("rms_tau", "mc_rms_tau"), ("tau_total_variation", "mc_tv")):
            diff = np.subtract(e["laws"]["nttc"][k]["mean"], e["laws"]["rc"][k]["mean"])
            np.testing.assert_allclose(p[qty]["mean"], diff, rtol=1e-9, atol=1e-12)
    # each mode's convergence status is the run's own: error-controlled, or fixed steps that the
    # fast-mode criterion (R15) flags in continuous mode, and that it cannot judge in sampled mode
    statuses = {m: {(e["laws"][l]["single_seed_status"], e["laws"][l]["mc_status"]) for l in ("rc", "nttc")}
                for m, e in t2["modes"].items()}
    assert statuses == {"converged": {("converged", "converged")},
                        "continuous_rk4": {("not converged", "not converged")},
                        "sampled": {("not checked", "not checked")}}
    conv = t2["modes"]["converged"]["laws"]["nttc"]["mc_convergence"]
    assert conv["integrator"] == "adaptive" and conv["intervals_capped"] == 0 and conv["steps_accepted"] > 0
    # converged and fixed-step continuous runs of the same sea differ by far more than run-to-run noise (R15)
    for law in ("rc", "nttc"):
        a, b = (np.asarray(t2["modes"][m]["laws"][law]["single_seed"]) for m in ("converged", "continuous_rk4"))
        assert np.max(np.abs(a / b - 1)) > 0.02
    md = (quick_dir / "table2.md").read_text()
    assert "6.41" in md and "Step-size study" in md and "Quick run" in md
    for e in t2["modes"].values():
        assert e["label"] in md
    assert "not converged: seed 0 off the converged run by" in md and "simulation.integrator = adaptive" in md


def test_quick_single_seed_matches_simulate(quick_dir):
    # table2's single-seed values are those of `jaxusv simulate` in each mode: the converged ones are
    # the waves figure runs (whose summary.json says how they were integrated), the fixed-step ones
    # the first level of the study, a separate run of the same config
    t2 = json.loads((quick_dir / "table2.json").read_text())
    for law in ("rc", "nttc"):
        s = json.loads((quick_dir / "runs" / f"waves_{law}" / "summary.json").read_text())
        assert s["convergence"]["status"] == "converged" and s["convergence"]["integrator"] == "adaptive"
        np.testing.assert_allclose(t2["modes"]["converged"]["laws"][law]["single_seed"],
                                   s["trajectories"][0]["rms_tau"], rtol=1e-12)
        calm = json.loads((quick_dir / "runs" / f"calm_{law}" / "summary.json").read_text())
        assert calm["convergence"]["integrator"] == "rk4" and calm["convergence"]["status"] == "not converged"


def test_quick_claims_and_sensitivity(quick_dir):
    cl = json.loads((quick_dir / "claims.json").read_text())
    ids = [c["id"] for c in cl["claims"]]
    assert ids == [f"C{i}" for i in range(1, 11)]
    allowed = {"holds", "does not hold", "partly", "not measurable in this run"}
    assert all(c["verdict"] in allowed and c["evidence"] for c in cl["claims"])
    assert {m["id"] for m in cl["mechanisms"]} >= {"M1", "M2", "M3", "M4", "M5"}
    text = (quick_dir / "claims.md").read_text()
    for i in ids:
        assert f"## {i}:" in text
    sj = json.loads((quick_dir / "sensitivity.json").read_text())
    keys = {a["key"] for a in sj["alternatives"]}
    assert {"phase_200", "yaw_printed", "ks_2x", "sigma3_05R", "theta_true", "q_dt",
            "skjetne2004"} <= keys
    assert set(sj["waves"]) == set(reproduce.SENSITIVITY_MODES)  # fixed-step only: converged costs ~100x
    for mode in reproduce.SENSITIVITY_MODES:
        assert "ks_2x" in sj["waves"][mode]["nttc"] and "ks_2x" not in sj["waves"][mode]["rc"]
        assert "phase_200" not in sj["waves"][mode]["rc"]  # curved part only: calm
    assert "phase_200" in sj["calm"]["rc"] and "yaw_printed" in sj["calm"]["nttc"]
    sens_md = (quick_dir / "sensitivity.md").read_text()
    assert "Which gap matters" in sens_md and "not converged" in sens_md
    # the reading of the paper: every Table 2 number is either reproduced or not, by the converged values
    c10 = next(c for c in cl["claims"] if c["id"] == "C10")
    rd = c10["reading"]
    assert len(rd["reproduced"]) + len(rd["not_reproduced"]) == 6
    t2 = json.loads((quick_dir / "table2.json").read_text())
    for law, dof, measured, paper, rel in rd["reproduced"] + rd["not_reproduced"]:
        i = ("τu", "τv", "τr").index(dof)
        assert measured == t2["modes"]["converged"]["laws"][law]["mc_rms_tau"]["mean"][i]
        assert paper == t2["paper"][law][i]
        assert (abs(rel) <= 0.02) == ([law, dof, measured, paper, rel] in rd["reproduced"])
    assert "Reading of the paper" in text


def test_quick_switching_equilibrium(quick_dir):
    # M1: with 2 x the R7 bound, NTTC's position components rest near ln(1+omega)/K_s = 0.95 m, inside the circle.
    sj = json.loads((quick_dir / "sensitivity.json").read_text())
    r = sj["waves"]["continuous_rk4"]["nttc"]["ks_2x"]["final_abs_delta_eta"]["mean"]
    assert r[0] == pytest.approx(0.95, rel=0.15) and r[1] == pytest.approx(0.95, rel=0.15)
    base = sj["waves"]["continuous_rk4"]["nttc"]["baseline"]["final_distance"]["mean"]
    assert base == pytest.approx(2.0, abs=0.02)  # at the R7 bound: on the circle


def test_scenarios_are_the_sweep_files(tmp_path, monkeypatch):
    for name, path in (("calm", "paper_calm.toml"), ("waves", "paper_waves.toml")):
        a = reproduce.scenario(name).to_dict()
        b = load_config(os.path.join(SWEEPS, path)).to_dict()
        assert a["simulation"].pop("record_every") < b["simulation"].pop("record_every")  # finer, for the figures
        mode = reproduce.MODES[reproduce.FIGURE_MODES[name]]  # the integration mode, named explicitly
        assert a["simulation"].pop("integrator") == mode["simulation.integrator"]
        b["simulation"].pop("integrator")
        assert a == b, name
    # the numbers are read from the file, not kept beside it
    edited = tmp_path / "paper_waves.toml"
    edited.write_text(open(os.path.join(SWEEPS, "paper_waves.toml")).read().replace("sigma = 0.5", "sigma = 0.7"))
    from jaxusv import examples

    monkeypatch.setattr(examples, "path", lambda name: edited)
    assert reproduce.scenario("waves").waves.sigma == 0.7


def test_prose_numbers_follow_the_config():
    """The closed-form numbers quoted in claims.md are those of the scenario's config."""
    import jax.numpy as jnp

    from jaxusv.model import trajectory
    from jaxusv.paper import mechanisms as mech

    calm = reproduce.scenario("calm", size=reproduce.FULL)
    tr = calm.trajectory
    p = trajectory.TrajectoryParams(*(jnp.float64(getattr(tr, f)) for f in trajectory.TrajectoryParams._fields))
    y0 = lambda t: float(trajectory.paper(p, jnp.float64(t), (0.0, 0.0, 0.0))[1])
    crests = mech.crest_times(calm)
    assert len(crests) == 6 and all(tr.t_switch < t <= calm.simulation.t_final for t in crests)
    assert all(abs(abs(y0(t)) - tr.amplitude) < 1e-9 for t in crests)  # |y0| = K_r at a crest
    assert mech.centre_jump(calm) == pytest.approx(y0(tr.t_switch + 1e-9) - y0(tr.t_switch), abs=1e-5)
    waves = reproduce.scenario("waves")
    eq = mech.switching_equilibrium(waves)
    ks, om = np.asarray(waves.controller.ks_resolved(waves.region)), np.asarray(waves.controller.omega)
    np.testing.assert_allclose(np.expm1(ks * eq) - om, 0.0, atol=1e-12)  # Eq. 15's bracket changes sign there
    w = waves.waves
    std = mech.wave_force_std(waves.updated({"waves.intensity": 4 * w.intensity}))
    assert std == pytest.approx(2 * mech.wave_force_std(waves))  # the force std grows as sqrt(q)
    assert mech.wave_force_std(waves.updated({"waves.intensity": 1 / (w.lambda_ * w.omega0)})) == pytest.approx(w.sigma)


def test_cli_rejects_bad_sizes(tmp_path):
    from jaxusv.cli import main

    assert main(["reproduce", "--quick", "--seeds", "1", "--out", str(tmp_path / "x")]) == 2
    assert main(["reproduce", "--quick", "--levels", "0", "--out", str(tmp_path / "y")]) == 2
    assert main(["reproduce", "--quick", "--converged-seeds", "1", "--out", str(tmp_path / "w")]) == 2
    (tmp_path / "z").mkdir()
    (tmp_path / "z" / "f").write_text("x")
    assert main(["reproduce", "--quick", "--out", str(tmp_path / "z")]) == 2  # non-empty without --force


def _synthetic(law="nttc", n=2001, t_final=200.0, curve=True):
    t = np.linspace(0.0, t_final, n)
    x0 = 0.4 * t
    y0 = np.where(t > 100, 10 * np.sin(0.05 * (t - 100)), 0.0) if curve else 0 * t
    d = np.stack([1.5 * np.cos(0.1 * t), 1.0 * np.sin(0.1 * t), 0.05 * np.sin(0.3 * t)], axis=1)
    eta0 = np.stack([x0, y0, np.arctan2(np.gradient(y0, t), 0.4)], axis=1)
    eta = eta0 + d
    nu = np.stack([0.4 + 0 * t, 0.01 * np.sin(t), 0.001 * np.cos(t)], axis=1)
    tau = np.stack([np.sin(t), np.cos(t), 0.1 * np.sin(3 * t)], axis=1)
    rec = {"t": t, "eta": eta, "nu": nu, "tau": tau, "delta_eta": d, "theta_hat": np.zeros((n, 8))}
    s = plots.series(rec)
    s.law = law
    return s, rec


def test_series_and_region_geometry():
    s, _ = _synthetic()
    np.testing.assert_allclose(s.eta0[:, :2], s.eta[:, :2] - s.delta_eta[:, :2])
    left, right, c = plots.region_edges(s)
    ok = np.isfinite(left[:, 0])
    np.testing.assert_allclose(np.hypot(*(left[ok] - c[ok]).T), s.radius)  # offset by R along the normal
    np.testing.assert_allclose(np.hypot(*(right[ok] - c[ok]).T), s.radius)
    # a jump of the centre (R3) is detected and not drawn across
    j = s.eta.copy()
    j[1000:, 1] += 90.0
    sj = plots.Series(s.t, j, s.nu, s.tau, s.delta_eta)
    jumps = plots.centre_jumps(sj)
    assert len(jumps) == 1 and jumps[0][0] == pytest.approx(s.t[1000])
    left, _, _ = plots.region_edges(sj)
    assert np.isnan(left[:, 0]).sum() == 1


def test_every_figure_function_renders(tmp_path):
    rc, rec_rc = _synthetic("rc")
    nt, rec_nt = _synthetic("nttc")
    figs = {
        "zoom": plots.trajectory_zooms(rc, "RC", zooms=((-5, 20), (50, 70), (500, 600))),
        "snap": plots.trajectory_snapshots(nt, "NTTC", times=(0, 10, 20, 80, 120, 200, 999)),
        "yaw": plots.yaw({"RC": rc, "NTTC": nt}),
        "err": plots.error({"RC": rc, "NTTC": nt}, 2),
        "vel": plots.velocities({"RC": rc, "NTTC": nt}),
        "inp": plots.inputs(rc, note="continuous law"),
        "pose": plots.pose_errors(nt),
        "rel": plots.relative_position({"NTTC": nt}, {"NTTC": (1.9, 1.9)}, t_from=10),
        "est": plots.estimates({"RC": rec_rc, "NTTC": rec_nt}, np.ones(8)),
    }
    for name, fig in figs.items():
        assert fig.axes, name
        for ax in fig.axes:
            assert ax.get_xlabel() or ax.get_ylabel() or name == "zoom", name
            # a reviewer reads them: tick labels, legends and annotations at 9 pt or more
            texts = ax.get_xticklabels() + ax.get_yticklabels() + ax.texts
            texts += ax.get_legend().get_texts() if ax.get_legend() else []
            assert min((t.get_fontsize() for t in texts), default=9) >= 9, name
        plots.save(fig, tmp_path / f"{name}.png", dpi=50)
        assert (tmp_path / f"{name}.png").read_bytes().startswith(PNG)
    # held (sampled) inputs are drawn as steps, continuous ones as lines
    assert {ln.get_drawstyle() for ax in figs["inp"].axes for ln in ax.get_lines()[:1]} == {"default"}
    held = plots.inputs(rc, held=True)
    assert {ln.get_drawstyle() for ax in held.axes for ln in ax.get_lines()[:1]} == {"steps-post"}
    # the empty zoom window says so instead of failing
    texts = [t.get_text() for ax in figs["zoom"].axes for t in ax.texts]
    assert any("no data" in t for t in texts)


def test_segment_stats_definitions():
    t = np.linspace(0, 10, 11)
    d = np.zeros((11, 3))
    d[:, 0] = [0.5, 1.95, 1.95, 2.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]  # R = 2: two boundary samples, one outside
    d[:, 2] = 0.0
    s = plots.Series(t, d.copy(), np.zeros((11, 3)), np.zeros((11, 3)), d)
    st = reproduce.segment_stats(s, 0.0, 10.0)
    assert st["n"] == 11 and st["inside"] == pytest.approx(10 / 11)
    assert st["boundary"] == pytest.approx(2 / 10)
    assert st["exits"] == 1
    assert math.isnan(reproduce.segment_stats(s, 20.0, 30.0).get("inside", math.nan))
