"""Labelled results: xarray / pandas views of Monte Carlo and single runs, the loader of a
``jaxusv simulate`` directory, and ``jaxusv plot`` on simulate, montecarlo and tune
directories.  Synthetic results (no compilation): the engine runs are tested in
test_montecarlo.py, which also plots a real Monte Carlo run."""
import json

import numpy as np
import pytest

from jaxusv import io
from jaxusv import montecarlo as mc
from jaxusv import plots as plot_cli
from jaxusv.cli import main
from jaxusv.config import load_config
from jaxusv.montecarlo import plots as mcp
from jaxusv.montecarlo.result import group_stats
from jaxusv.sim import results
from jaxusv.sim.metrics import Metrics
from jaxusv.sim.simulate import RECORD_FIELDS, Result

xr = pytest.importorskip("xarray")

SHAPE = (2, 3, 1, 4)  # gain sets, levels, perturbations, seeds
N_SAMPLES = 11
WIDTH = {"pose": 3, "dof": 3, "theta": 8, None: None}


def _metrics(rng, lead):
    out = {}
    for name in Metrics._fields:
        w = WIDTH[results.field(name).dim]
        out[name] = rng.normal(size=lead + ((w,) if w else ()))
    for name in ("diverged", "left_after_entry"):
        out[name] = rng.uniform(size=lead) < 0.3
    for name in ("steps_accepted", "steps_rejected", "intervals_capped"):
        out[name] = rng.integers(0, 100, size=lead).astype(np.int32)
    return out


def _records(rng, n):
    t = np.broadcast_to(np.linspace(0.0, 1.0, N_SAMPLES), (n, N_SAMPLES)).copy()
    rec = {"t": t}
    for name in RECORD_FIELDS[1:]:
        rec[name] = rng.normal(size=(n, N_SAMPLES, WIDTH[results.field(name).dim]))
    return rec


@pytest.fixture(scope="module")
def mc_run(tmp_path_factory):
    """A Monte Carlo result of two laws with 3 recorded trajectories each (files as merge writes them)."""
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("mc")
    metrics = {law: _metrics(rng, SHAPE) for law in ("rc", "nttc")}
    for law in metrics:
        metrics[law]["boundary_fraction"][1] = np.nan  # gain set 1 never inside
        idx = np.arange(3)
        io.write_npz(path / f"trajectories_{law}.npz",
                     {**_records(rng, 3), "index": idx, "index_axes": np.stack(np.unravel_index(idx, SHAPE), axis=1)})
    meta = {"axes": list(mc.AXES), "laws": ["rc", "nttc"], "shape": {k: list(SHAPE) for k in metrics},
            "gain_sets": {k: ["beta=[10.0, 10.0, 1000.0]", "beta=[8.0, 8.0, 800.0]"] for k in metrics},
            "levels": ["spread=0", "spread=0.1", "spread=0.2"], "seed": 7}
    groups = [{"law": law, "gain_set": g, "level": l, **group_stats(metrics[law], g, l)}
              for law in metrics for g in range(SHAPE[0]) for l in range(SHAPE[1])]
    summary = {"kind": "montecarlo", "groups": groups,
               "mode": {"sampling": "continuous", "dt": 0.005, "t_final": 1.0, "period": None,
                        "precision": "float64", "waves": True}}
    return mc.MonteCarloResult(path, summary, metrics, meta)


def test_montecarlo_coordinates_and_units(mc_run):
    ds = mc_run.to_xarray()
    assert ds["final_eta"].dims == ("law", *mc.AXES, "pose") and list(ds["pose"].values) == ["x", "y", "psi"]
    assert ds["rms_tau"].dims == ("law", *mc.AXES, "dof") and list(ds["dof"].values) == ["u", "v", "r"]
    assert ds["final_eta"].attrs["units"] == "m (x, y), rad (psi)"
    assert ds["rms_tau"].attrs["units"] == "N (u, v), N m (r)" and ds["first_entry_time"].attrs["units"] == "s"
    for name, var in ds.data_vars.items():
        assert var.attrs["units"] and var.attrs["long_name"], name
    assert ds.attrs["base_seed"] == 7 and ds.attrs["t_final"] == 1.0 and ds.attrs["laws"] == "rc,nttc"


def test_montecarlo_values_round_trip(mc_run):
    ds = mc_run.to_xarray()
    m = mc_run.metrics["nttc"]
    np.testing.assert_array_equal(ds["final_eta"].sel(law="nttc", pose="psi").values, m["final_eta"][..., 2])
    np.testing.assert_array_equal(ds["tau_total_variation"].sel(law="rc", dof="v").values,
                                  mc_run.metrics["rc"]["tau_total_variation"][..., 1])
    assert ds["diverged"].dtype == bool and ds["steps_accepted"].dtype == np.int32
    one = mc_run.to_xarray("rc")
    assert "law" not in one.dims and one.attrs["law"] == "rc"
    np.testing.assert_array_equal(one["in_region_fraction"].values, mc_run.metrics["rc"]["in_region_fraction"])


def test_montecarlo_records(mc_run):
    ds = mc_run.to_xarray("nttc")
    rec = mc_run.record("nttc")
    assert ds["eta"].dims == ("record", "time", "pose") and ds["theta_hat"].dims == ("record", "time", "theta")
    assert ds["nu"].attrs["units"] == "m/s (u, v), rad/s (r)" and ds["time"].attrs["units"] == "s"
    np.testing.assert_array_equal(ds["time"].values, rec["t"][0])
    np.testing.assert_array_equal(ds["tau"].sel(dof="r").values, rec["tau"][..., 2])
    assert list(ds["record_seed"].values) == [0, 1, 2] and list(ds["record_gain_set"].values) == [0, 0, 0]
    assert ds["theta"].values[1] == "Y_r"
    assert mc_run.to_xarray()["delta_eta"].dims == ("law", "record", "time", "pose")


def test_montecarlo_dataframe_is_tidy(mc_run):
    df = mc_run.to_dataframe()
    n = int(np.prod(SHAPE))
    assert len(df) == 2 * n and df[["law", *mc.AXES]].drop_duplicates().shape[0] == 2 * n
    assert {"rms_tau_u", "rms_tau_r", "final_eta_psi", "in_region_fraction", "gain_label", "level_label"} <= set(df)
    assert not any(c.startswith(("eta", "theta_hat")) for c in df)  # time series are not rows of this table
    row = df[(df.law == "nttc") & (df.gain_set == 1) & (df.level == 2) & (df.seed == 3)].iloc[0]
    m = mc_run.metrics["nttc"]
    assert row["final_eta_y"] == m["final_eta"][1, 2, 0, 3, 1] and row["gain_label"] == "beta=[8.0, 8.0, 800.0]"
    assert row["level_label"] == "spread=0.2" and row["diverged"] == m["diverged"][1, 2, 0, 3]
    assert len(mc_run.to_dataframe("rc")) == n and set(mc_run.to_dataframe("rc").law) == {"rc"}


# -----------------------------------------------------------------------------
# a single run
# -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    rng = np.random.default_rng(1)
    cfg = load_config(None, {"controller.sampling": "sampled", "simulation.t_final": 1.0})
    metrics = {k: v[None] for k, v in _metrics(rng, ()).items()}
    metrics["first_entry_time"] = np.array([np.nan])  # written as null
    res = Result(cfg, metrics, _records(rng, 1), [cfg.simulation.seed], 1.5, 1.0)
    path = tmp_path_factory.mktemp("sim") / "run"
    path.mkdir()
    io.write_run(path, res)
    return path, res


def test_simulate_directory_round_trip(sim_dir):
    path, res = sim_dir
    back = results.load(path)
    assert back.config.controller.sampling == "sampled" and back.seeds == res.seeds
    for name, values in res.metrics.items():
        np.testing.assert_array_equal(back.metrics[name], values, err_msg=name)
        assert back.metrics[name].dtype.kind == np.asarray(values).dtype.kind, name
    for name, values in res.record.items():
        np.testing.assert_array_equal(back.record[name], values, err_msg=name)


def test_simulate_to_xarray_and_dataframe(sim_dir):
    path, res = sim_dir
    ds = results.to_xarray(results.load(path))
    assert ds["eta"].dims == ("time", "pose") and ds["tau"].dims == ("time", "dof") and ds["rms_tau"].dims == ("dof",)
    assert list(ds["pose"].values) == ["x", "y", "psi"] and ds["delta_eta"].attrs["units"] == "m (x, y), rad (psi)"
    np.testing.assert_array_equal(ds["nu"].sel(dof="u").values, res.record["nu"][0, :, 0])
    assert np.isnan(ds["first_entry_time"].values) and ds.attrs["sampling"] == "sampled" and ds.attrs["period"] > 0
    df = results.to_dataframe(res)
    assert len(df) == N_SAMPLES and df["time"].tolist() == res.record["t"][0].tolist()
    assert {"eta_x", "eta_psi", "nu_r", "tau_u", "delta_eta_y", "theta_hat_N_r"} <= set(df)
    np.testing.assert_array_equal(df["eta_psi"].values, res.record["eta"][0, :, 2])


def test_every_metric_and_record_field_is_labelled():
    """A new metric or record field needs units and a long name in results.FIELDS."""
    for name in (*Metrics._fields, *RECORD_FIELDS):
        f = results.field(name)
        assert f.units and f.long_name and (f.dim is None or f.dim in results.COMPONENTS), name


def test_load_refuses_other_directories(tmp_path):
    with pytest.raises(io.OutputError, match="not a simulate run directory"):
        results.load(tmp_path)
    (tmp_path / "summary.json").write_text(json.dumps({"kind": "tune"}))
    with pytest.raises(io.OutputError, match="not the summary of a simulate run"):
        results.load(tmp_path)


# -----------------------------------------------------------------------------
# jaxusv plot
# -----------------------------------------------------------------------------

def _fonts(fig):
    for ax in fig.axes:
        for label in ax.get_xticklabels() + ax.get_yticklabels():
            yield label.get_fontsize()
        legend = ax.get_legend()
        for text in legend.get_texts() if legend else ():
            yield text.get_fontsize()


def test_montecarlo_figures_say_no_data_and_read_in_words(mc_run):
    figs = mcp.figures(mc_run)
    assert list(figs) == ["rms_tau", "in_region_fraction", "boundary_fraction", "region_keeping"]
    ax = figs["boundary_fraction"].axes[0]
    notes = [t for t in ax.texts if t.get_text().startswith("no data")]
    assert len(notes) == 2 * SHAPE[1]  # gain set 1 at every level, both laws
    assert not [t for t in figs["in_region_fraction"].axes[0].texts if t.get_text().startswith("no data")]
    ticks = [t.get_text() for t in ax.get_xticklabels()]
    assert ticks[0] == "RC\ngain set 0\nspread 0" and ticks[-1] == "NTTC\ngain set 1\nspread 0.2"
    assert figs["rms_tau"]._suptitle.get_text().startswith("RMS control input per trajectory")
    for name, fig in figs.items():
        assert min(_fonts(fig)) >= 9, name


def test_plot_formats(mc_run, tmp_path):
    mc_dir = tmp_path / "mc"  # results.npz and summary.json as store.merge writes them
    mc_dir.mkdir()
    arrays = {f"{law}.{k}": v for law, m in mc_run.metrics.items() for k, v in m.items()}
    meta = {**mc_run.meta, "metrics": list(Metrics._fields)}
    io.write_npz(mc_dir / "results.npz", {**arrays, "meta": np.array(json.dumps(meta))})
    io.write_json(mc_dir / "summary.json", mc_run.summary)
    svg = mcp.save(mcp.figures(mc_run)["region_keeping"], tmp_path / "keeping", "svg")
    assert svg.name == "keeping.svg" and svg.read_bytes().lstrip()[:5] in (b"<?xml", b"<svg ")
    assert main(["plot", str(mc_dir), "--format", "pdf", "--quiet"]) == 0
    assert (mc_dir / "plots" / "region_keeping.pdf").read_bytes()[:5] == b"%PDF-"


def test_plot_simulate_directory(sim_dir, tmp_path):
    path, _ = sim_dir
    assert plot_cli.kind_of(path) == "simulate"
    figs = plot_cli.simulate_figures(path)
    assert list(figs) == ["path", "errors", "inputs"]
    styles = {line.get_label(): line.get_linestyle() for line in figs["path"].axes[0].get_lines()}
    assert styles["ship"] != styles["region centre eta0"]
    assert figs["inputs"].axes[0].get_lines()[0].get_drawstyle() == "steps-post"  # sampled: held inputs
    for name, fig in figs.items():
        assert min(_fonts(fig)) >= 9, name
    assert main(["plot", str(path), "--out", str(tmp_path), "--quiet"]) == 0
    data = (tmp_path / "inputs.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_tune_directory(tmp_path):
    history = [{"iteration": i, "cost": 2.0 - 0.1 * i, "input": 1.5 - 0.1 * i, "region": 0.5, "grad_norm": 1.0 / (i + 1),
                "estimator": "reverse", "fallback_reason": None, "accepted": True, "rollouts": 4, "wall_s": 0.1}
               for i in range(5)]
    io.write_json(tmp_path / "history.json", history)
    io.write_json(tmp_path / "summary.json", {"kind": "tune", "status": "converged",
                                              "mode": {"law": "nttc", "sampling": "continuous", "gradient": "reverse"},
                                              "held_out": {"horizon": 2.0, "summary": {"initial": {"cost": 2.1},
                                                                                       "tuned": {"cost": 1.7}}}})
    assert plot_cli.kind_of(tmp_path) == "tune"
    assert main(["plot", str(tmp_path), "--quiet"]) == 0
    assert (tmp_path / "plots" / "loss.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("files, message", [
    ({}, "not a run directory of jaxusv simulate, montecarlo or tune"),
    ({"run.json": "{}"}, "not merged yet"),
    ({"summary.json": '{"kind": "bench"}'}, "kind 'bench' is none of simulate, montecarlo, tune"),
    ({"summary.json": "[1, 2"}, "unreadable"),
])
def test_plot_refuses_other_directories_in_one_line(tmp_path, capsys, files, message):
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    assert main(["plot", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxusv: error: ") and message in err and "\n" not in err
    assert main(["plot", str(tmp_path / "missing")]) == 2
    assert capsys.readouterr().err.strip().endswith("missing: no such directory")
