"""The simulate / convergence commands and the run-directory contract (docs/MODEL.md §9)."""
import json

import numpy as np
import pytest

from jaxusv import cli

REQUIRED = ("rms_tau", "max_abs_tau", "final_eta", "final_delta_eta", "in_region_fraction", "boundary_fraction",
            "first_entry_time", "tau_total_variation", "diverged")
SHORT = ["--set", "simulation.t_final=2.0", "--set", "simulation.record_every=10"]
#: The same with fixed-step RK4 (the default "auto" integrates continuous mode adaptively).
SHORT_RK4 = [*SHORT, "--set", "simulation.integrator=rk4"]


def test_simulate_writes_summary_and_trajectories(tmp_path, paper_waves_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["simulate", paper_waves_path, "--out", str(out), *SHORT, "--set", "controller.law=rc"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_trajectories"] == 1 and summary["config"]["controller"]["law"] == "rc"
    traj = summary["trajectories"][0]
    for k in REQUIRED:
        assert k in traj, k
    assert len(traj["rms_tau"]) == 3 and traj["diverged"] is False  # 2 s of the Table 2 approach stays finite
    assert summary["mode"] == {"sampling": "continuous", "dt": 0.005, "period": None, "precision": "float64", "law": "rc",
                               "law_origin": "builtin", "integrator": "adaptive", "pair": "dopri5", "rtol": 1e-10,
                               "atol": 1e-10, "max_substeps": 100_000}  # "auto" in continuous mode without lag (R15)
    conv = summary["convergence"]
    assert conv["status"] == "converged" and conv["steps_accepted"] > 400 and conv["intervals_capped"] == 0
    for k in ("package", "version", "jax", "numpy", "device", "seeds"):
        assert k in summary["provenance"]
    assert summary["config"]["controller"]["ks"] == pytest.approx([0.21340, 0.21340, 4.74081], rel=1e-4)
    data = np.load(out / "trajectories.npz")
    assert set(data.files) == {"t", "eta", "nu", "tau", "delta_eta", "theta_hat"}
    assert data["eta"].shape == (1, 41, 3) and data["theta_hat"].shape == (1, 41, 8) and data["t"].shape == (1, 41)
    np.testing.assert_allclose(data["eta"][0, -1], traj["final_eta"])
    printed = capsys.readouterr().out
    assert "rms_tau" in printed and "input metrics: converged (error-controlled dopri5" in printed


def test_refuses_to_overwrite_unless_forced(tmp_path, paper_waves_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("results")
    assert cli.main(["simulate", paper_waves_path, "--out", str(out), *SHORT_RK4]) == 2
    assert "--force" in capsys.readouterr().err and (out / "keep.txt").read_text() == "results"
    assert cli.main(["simulate", paper_waves_path, "--out", str(out), *SHORT_RK4, "--force", "--quiet"]) == 0
    assert (out / "summary.json").exists() and (out / "keep.txt").exists()


def test_bad_input_writes_nothing(tmp_path, paper_waves_path):
    out = tmp_path / "run"
    assert cli.main(["simulate", paper_waves_path, "--out", str(out), "--set", "controller.omega=[0.5, 2, 0.5]"]) == 2
    assert not out.exists()


def test_convergence_command_prints_every_level(tmp_path, paper_waves_path, capsys):
    js = tmp_path / "conv.json"
    rc = cli.main(["convergence", paper_waves_path, "--set", "simulation.t_final=0.5", "--levels", "3",
                   "--quiet", "--json", str(js)])
    assert rc == 0
    text = capsys.readouterr().out
    for dt in ("0.005", "0.0025", "0.00125"):
        assert f"dt={dt}" in text
    study = json.loads(js.read_text())
    assert [lv["dt"] for lv in study["levels"]] == [0.005, 0.0025, 0.00125]
    assert len(study["changes"]) == 2 and "rms_tau" in study["changes"][0]
    # continuous mode, default "auto": the adaptive run is the reference every level is compared with
    assert study["adaptive"]["integrator"] == "adaptive" and "adaptive dopri5 rtol=1e-10" in text
    assert all("rel_to_adaptive" in lv for lv in study["levels"])


def test_convergence_over_seeds_reports_means_and_paired_changes(tmp_path, capsys):
    """--seeds N: Monte Carlo means with CIs per level and the paired per-seed change between levels."""
    from jaxusv import stats

    js = tmp_path / "conv.json"
    rc = cli.main(["convergence", "paper_waves", "--set", "simulation.t_final=1.0", "--set", "controller.sampling=sampled",
                   "--set", "initial.eta=[0.5, 0.3, 0.05]", "--set", "waves.sigma=5.0",
                   "--set", "controller.tau_max=[1e3, 1e3, 1e3]",  # unsaturated: the seas tell apart
                   "--levels", "2", "--seeds", "4", "--quiet", "--json", str(js)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "over 4 wave seeds" in text and "change 0.005->0.0025" in text
    study = json.loads(js.read_text())
    a, b = study["levels"]
    assert study["seeds"] == 4 and study["adaptive"] is None  # sampled mode: fixed steps only
    x, y = np.asarray(a["per_seed"]["rms_tau"]), np.asarray(b["per_seed"]["rms_tau"])
    assert x.shape == (4, 3) and not np.allclose(x[0], x[1])  # four different seas
    np.testing.assert_allclose(a["rms_tau"]["mean"], x.mean(axis=0), rtol=1e-12)
    m, lo, hi = stats.mean_ci(y[:, 1] - x[:, 1])
    ch = study["changes"][0]["rms_tau"]
    np.testing.assert_allclose([ch["mean"][1], ch["half_width"][1]], [m, 0.5 * (hi - lo)], rtol=1e-10)
    np.testing.assert_allclose(ch["relative"][1], m / x[:, 1].mean(), rtol=1e-10)
    assert cli.main(["convergence", "paper_waves", "--seeds", "0"]) == 2
