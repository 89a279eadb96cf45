"""The benchmark harness (`python -m benchmarks`, the repository's benchmarks/ folder) in its
reduced CI form, and the physics of its CPU peers.

The peers (benchmarks/numpy_peer.py, benchmarks/numba_peer.py) must do the same work
as the JAX rollout, so they are checked against ``jaxusv.simulate`` on the same config.

Tolerance of the peer checks (relative 1e-9 on states and input metrics): JAX and the
peers are float64 implementations of identical arithmetic; they differ only in the
order of operations, XLA's vs libm's transcendental functions (a few ulp) and, in the
Numba peer, FMA contraction -- per step about 1e-16 relative.  On the cases below
(2 s horizon, no near-zero sign switching of the NTTC term that could be resolved
differently) that grows to ~1e-13 at most (measured), so 1e-9 leaves four orders of
margin, while any real discrepancy -- a missing term, the law not evaluated at every
RK4 stage, metrics over the wrong steps (one step of 400 moves an RMS by ~2.5e-3) --
is at least 1e-5.  Counting metrics (in-region fraction) must agree to one step.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxusv
from jaxusv.model import waves as wv

ROOT = Path(__file__).resolve().parents[1]
# The harness is the repository's benchmarks/ folder, not part of the installed package: found from the
# repository root, put on the path here (and as the working directory of the subprocesses below).
sys.path.insert(0, str(ROOT))
from benchmarks import forward, hlo, machine, numba_peer, numpy_peer, report  # noqa: E402
from benchmarks import run as harness  # noqa: E402
from benchmarks.cli import main  # noqa: E402

RTOL = 1e-9
STATE_METRICS = ("final_eta", "final_delta_eta", "rms_tau", "max_abs_tau", "mean_potential")
CASES = [  # (law, initial eta): inside the region or close, no chaotic bang-bang
    ("nttc", [0.5, 0.3, 0.05]),
    ("rc", [0.5, 0.3, 0.05]),
    ("nttc", [-1.0, 0.3, -0.25]),
    ("rc", [-1.0, 0.3, -0.25]),
]


def _cfg(law, eta, waves=False, t_final=2.0):
    return jaxusv.load_config(None, {"simulation.t_final": t_final, "trajectory.kind": "line", "simulation.integrator": "rk4",
                                     "controller.law": law, "initial.eta": eta, "waves.enabled": waves})


def _compare(peer_metrics, jax_metrics, i=0, rtol=RTOL):
    for k in STATE_METRICS + ("tau_total_variation",):
        a = np.asarray(jax_metrics[k][0], float)
        b = np.asarray(peer_metrics[k][i], float)
        tol = rtol * 10 if k == "tau_total_variation" else rtol  # a sum of |differences|
        np.testing.assert_allclose(b, a, rtol=tol, atol=1e-12, err_msg=k)
    for k in ("in_region_fraction", "in_region_fraction_after_entry", "boundary_fraction"):
        a, b = float(jax_metrics[k][0]), float(peer_metrics[k][i])
        if np.isnan(a):
            assert np.isnan(b), k
        else:
            assert abs(a - b) <= 1.0 / 400 + 1e-12, (k, a, b)
    fe_a, fe_b = float(jax_metrics["first_entry_time"][0]), float(peer_metrics["first_entry_time"][i])
    assert (np.isnan(fe_a) and np.isnan(fe_b)) or abs(fe_a - fe_b) <= 0.005 + 1e-12
    assert bool(jax_metrics["diverged"][0]) == bool(peer_metrics["diverged"][i])


def _dof(x):
    """(N, 3) from an (N, 3) array or a sequence of 3 (N,) arrays (a jaxusv Vec)."""
    if isinstance(x, (jax.Array, np.ndarray)):
        return np.asarray(x)
    return np.stack([np.asarray(c) for c in x], axis=-1)


def _jax_noise(cfg, n_steps):
    """The standard normals the JAX rollout uses to advance the wave filters after step
    k (k = 0..N-1; the rollout draws index k + 1), taken from jaxusv.model.waves.step itself:
    from rest with A_d = 0 and chol = [[0, 0], [1, 0]] (or [[0, 0], [0, 1]]) the filter
    output K_w x2 (K_w = 1) is the first (second) normal of each DOF.
    Returns (1, N, 6), DOF-major [z_u1, z_u2, z_v1, z_v2, z_r1, z_r2] as the peers read it."""
    jnp = jax.numpy
    key = jaxusv.trajectory_key(cfg.simulation.seed, 0)
    x0 = wv.initial_state(jnp.float64)
    zs = []
    for chol in ([[0.0, 0.0], [1.0, 0.0]], [[0.0, 0.0], [0.0, 1.0]]):
        m = wv.WaveModel(jnp.zeros((2, 2)), jnp.asarray(chol), jnp.asarray(1.0))
        zs.append(_dof(jax.vmap(lambda k: wv.force(m, wv.step(m, x0, key, k + 1)))(jnp.arange(n_steps))))
    z = np.stack(zs, axis=-1)  # (N, 3 DOF, 2)
    return z.reshape(1, n_steps, 6)


# ----------------------------------------------------------------------------- the command

@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """`python -m benchmarks --quick --json FILE` run in this process (both peers when numba is installed)."""
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["--quick", "--quiet", "--json", str(out)])
    assert rc == 0
    return json.loads(out.read_text()), buf.getvalue()


def test_quick_structure(quick):
    res, table = quick
    sc, mc = res["scenario"], res["machine"]
    assert res["quick"] and sc["law"] == "nttc" and sc["waves"] and sc["trajectory"] == "line"
    assert sc["dt"] == 0.005 and sc["extrapolated"] and sc["full_n_steps"] == 40000
    assert mc["device"].startswith("cpu") and mc["cores"] >= 1 and mc["precision"] == "float64"
    (row,) = res["rows"]
    j = row["jax"]
    assert row["batch"] == harness.QUICK["batches"][0] and j["n_steps"] == sc["n_steps"]
    assert j["steps_per_s"] > 0 and j["compile_s"] > 0 and j["peak_rss_mb"] > 0
    assert len(j["wall_s"]) == res["repeats"] and j["diverged"] == 0
    assert res["numpy"]["available"] and res["numpy"]["extrapolated"] and res["numpy"]["steps_per_s"] > 0
    assert row["jax_over_numpy"] > 0
    if res["numba"]["available"]:
        assert row["numba"]["steps_per_s"] > 0 and row["jax_over_numba"] > 0
        assert row["numba"]["diverged"] == 0
    else:
        assert res["numba"]["why_not"] and "unavailable" in table
    rc = res["recompilation"]
    assert rc["settings_equal"] and rc["results_changed"]  # new numbers reached the kernel ...
    assert rc["traces"] == 0 and rc["backend_compiles"] == 0 and not rc["recompiled"]  # ... without a recompile
    rf = res["roofline"]
    assert rf["flops_per_step"] > 100 and rf["transcendentals_per_step"] > 0
    assert rf["hlo_step"]["found"] and rf["hlo_step"]["fusions"] > 0
    assert rf["peak_gflops"] > 0 and 0 < rf["fraction_of_peak"] < 1
    assert "gradient_skipped" in res and set(res["targets"]) >= {"compile_s", "no_recompilation"}
    for word in ("JAX steps/s", "Numba", "NumPy peer", "roofline", "EXTRAPOLATED", "targets"):
        assert word in table


def test_quick_has_both_peers(quick):
    pytest.importorskip("numba")
    res, table = quick
    assert res["numba"]["available"], res["numba"]["why_not"]
    assert "numba" in res["rows"][0] and "JAX/Numba" in table
    # the same workload: over the short horizon from 14 m away every input stays saturated in both
    row = res["rows"][0]
    np.testing.assert_allclose(row["numba"]["mean_rms_tau"], row["jax"]["mean_rms_tau"], rtol=1e-9)
    np.testing.assert_allclose(row["jax"]["mean_rms_tau"], jaxusv.load_config(None).controller.tau_max, rtol=1e-9)


def test_table_without_numba(quick):
    """The table still prints when the Numba peer is unavailable."""
    res = json.loads(json.dumps(quick[0]))
    res["numba"] = {"available": False, "why_not": "numba not importable (test)"}
    for r in res["rows"]:
        r.pop("numba", None)
        r.pop("jax_over_numba", None)
    text = report.format_table(res)
    assert "Numba peer unavailable: numba not importable (test)" in text


def test_plots_render(quick, tmp_path):
    """--plots: throughput against batch, and wall time against horizon when a sweep was run."""
    res = json.loads(json.dumps(quick[0]))
    res["horizon_sweep"] = {"batch": 32, "points": [{"t_final": 1.0, "jax_median_s": 0.1}, {"t_final": 2.0, "jax_median_s": 0.2}],
                            "jax": {"slope_s_per_s": 0.1, "intercept_s": 0.0, "r2": 1.0}}
    written = report.write_plots(res, tmp_path / "plots")
    assert [Path(p).name for p in written] == ["throughput_vs_batch.png", "wall_vs_horizon.png"]
    assert all(Path(p).read_bytes().startswith(b"\x89PNG") for p in written)


def test_compile_events_see_a_compile():
    """The recompilation probe is not blind: a new function traces and compiles, a cached call does neither."""
    f = jax.jit(lambda x, y: x * y + 1.0)
    with forward.compile_events() as first:
        jax.block_until_ready(f(np.float64(2.0), np.float64(3.0)))
    with forward.compile_events() as again:
        jax.block_until_ready(f(np.float64(5.0), np.float64(7.0)))  # new numbers, same shapes
    assert first["traces"] >= 1 and first["backend_compiles"] >= 1
    assert again == {"traces": 0, "backend_compiles": 0}


def test_cache_hits_seen(tmp_path):
    """A kernel loaded from the persistent compilation cache is reported as such (two fresh processes)."""
    code = ("import sys, jax, numpy as np; "
            "jax.config.update('jax_compilation_cache_dir', sys.argv[1]); "
            "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0); "
            "from benchmarks import forward; f = jax.jit(lambda x: jax.numpy.sin(x) * 3.0 + x)\n"
            "with forward.cache_hits() as hits:\n    f.lower(np.ones(5)).compile()\nprint(hits['n'])")
    run = lambda: subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=ROOT, capture_output=True,
                                 text=True, check=True).stdout.split()[-1]
    assert run() == "0" and int(run()) >= 1


def test_numba_peer_without_numba():
    code = ("import sys; sys.modules['numba'] = None; "
            "from benchmarks import numba_peer; ok, why = numba_peer.available(); print(ok, why)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.startswith("False") and "numba" in out


@pytest.mark.parametrize("argv,culprit", [
    (["--t-final", "nan"], "--t-final"),
    (["--numba-threads", "0"], "--numba-threads"),
    (["--batch", "0"], "--batch"),
    (["--repeats", "0"], "--repeats"),
    (["--horizons", "inf"], "--horizons"),
    (["--quick", "--batch", "64"], "--quick sets --batch"),
    (["--quick", "--t-final", "2"], "--quick sets --t-final"),
])
def test_options_are_refused_not_replaced(capsys, argv, culprit):
    """Options the benchmark cannot honour: one line naming the option, exit status 2, before any work."""
    code = main(argv)
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("jaxusv: error: ") and culprit in lines[0], lines


def test_peak_estimate():
    zen4 = {"vendor": "AuthenticAMD", "family": 25, "mhz": 2600.0, "cores": 2, "flags": ["avx512f", "avx2", "fma"]}
    skx = {"vendor": "GenuineIntel", "family": 6, "mhz": 2000.0, "cores": 4, "flags": ["avx512f", "avx2", "fma"]}
    assert machine.peak_flops(zen4, "float64")["flops_per_cycle_per_core"] == 16
    assert machine.peak_flops(zen4, "float32")["flops_per_cycle_per_core"] == 32
    assert machine.peak_flops(skx, "float64")["gflops"] == pytest.approx(4 * 2.0 * 32)


def test_hlo_stats_on_synthetic_text():
    text = """HloModule m

%inner (p: (s64[], f64[4])) -> (s64[], f64[4]) {
  %p = (s64[], f64[4]{0}) parameter(0)
  %f = f64[4]{0} fusion(%p), kind=kLoop, calls=%c
  ROOT %t = (s64[], f64[4]{0}) tuple(%p, %f)
}

%body (q: (s64[], f64[4])) -> (s64[], f64[4]) {
  %q = (s64[], f64[4]{0}) parameter(0)
  %a = f64[4]{0} fusion(%q), kind=kLoop, calls=%c
  %b = f64[4]{0} fusion(%a), kind=kLoop, calls=%c
  %d = f64[4]{0} dot(%a, %b), lhs_contracting_dims={0}
  %w = (s64[], f64[4]{0}) while(%q), condition=%cond, body=%inner, metadata={op_name="jit(f)/jit(_uniform)/while"}, backend_config={"known_trip_count":{"n":"5"}}
  ROOT %r = (s64[], f64[4]{0}) tuple(%q, %d)
}

ENTRY %main (x: f64[4]) -> f64[4] {
  %x = f64[4]{0} parameter(0)
  %w = (s64[], f64[4]{0}) while(%x), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"20"}}
  ROOT %g = f64[4]{0} get-tuple-element(%w), index=1
}
"""
    h = hlo.hlo_step_stats(text)
    assert h["body"] == "body" and h["trip_count"] == 20
    assert h["fusions"] == 2 and h["dots"] == 1
    assert h["nested_while"] == [{"trip_count": 5, "ops": 1, "fusions": 1, "op_name": "_uniform"}]
    assert h["ops_executed_per_step"] == 4 + 5


# ----------------------------------------------------------------------------- peer physics

def test_wave_discretisation_matches_jax():
    p = wv.WaveParams(0.5, 0.1, 0.8, 1.0)
    m = wv.discretise(jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x, jax.numpy.float64), p), 0.005)
    A_d, chol, K_w = numpy_peer.wave_model(0.5, 0.1, 0.8, 1.0, 0.005)
    np.testing.assert_allclose(A_d, np.asarray(m.A_d), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(chol, np.asarray(m.chol), rtol=1e-10, atol=1e-15)
    assert K_w == pytest.approx(float(m.gain), rel=1e-15)


@pytest.fixture(scope="module")
def jax_results():
    """jaxusv.simulate on every case (compiled once per law), and one with waves."""
    out = {(law, tuple(eta)): jaxusv.simulate(_cfg(law, eta), record=False).metrics for law, eta in CASES}
    cw = _cfg("nttc", [-1.0, 0.3, -0.25], waves=True)
    out["waves"] = (cw, jaxusv.simulate(cw, record=False).metrics)
    return out


@pytest.mark.parametrize("law,eta", CASES)
def test_numpy_peer_matches_jax(jax_results, law, eta):
    peer = numpy_peer.run(_cfg(law, eta), 1)
    _compare(peer["metrics"], jax_results[(law, tuple(eta))])
    assert peer["n_steps"] == 400 and peer["steps_per_s"] > 0


@pytest.mark.parametrize("law,eta", CASES)
def test_numba_peer_matches_jax(jax_results, law, eta):
    pytest.importorskip("numba")
    peer = numba_peer.run(_cfg(law, eta), 3)  # waves off: the three trajectories are identical
    for i in range(3):
        _compare(peer["metrics"], jax_results[(law, tuple(eta))], i)
    np.testing.assert_array_equal(peer["metrics"]["final_nu"][0], peer["metrics"]["final_nu"][2])


def test_peers_match_jax_with_waves(jax_results):
    """With JAX's own noise fed in, both peers reproduce the wave-disturbed run."""
    cfg, metrics = jax_results["waves"]
    noise = _jax_noise(cfg, 400)
    _compare(numpy_peer.run(cfg, 1, noise=noise)["metrics"], metrics)
    pytest.importorskip("numba")
    _compare(numba_peer.run(cfg, 1, noise=noise)["metrics"], metrics)


def test_numba_peer_noise_is_per_trajectory():
    """In-kernel noise: trajectory i is seeded seed + i, whatever the thread count."""
    numba = pytest.importorskip("numba")
    cfg = _cfg("nttc", [-10.0, -10.0, 0.0], waves=True, t_final=0.5)
    a = numba_peer.run(cfg, 4, seed=7, threads=1)["metrics"]
    b = numba_peer.run(cfg, 4, seed=7, threads=numba.config.NUMBA_NUM_THREADS)["metrics"]
    np.testing.assert_array_equal(a["final_eta"], b["final_eta"])
    assert not np.array_equal(a["final_eta"][0], a["final_eta"][1])


def test_numba_ziggurat_normals():
    """The Numba peer's in-kernel normals are standard normal (moments, tail, KS)."""
    pytest.importorskip("numba")
    from scipy import stats

    z = numba_peer.normals(400_000, 3)
    assert abs(z.mean()) < 5 * 400_000 ** -0.5 and abs(z.var() - 1) < 0.01
    assert abs(stats.kurtosis(z)) < 0.05
    assert stats.kstest(z, "norm").pvalue > 1e-4
    tail = np.mean(np.abs(z) > numba_peer.ZIG_R)  # the ziggurat's tail branch
    assert tail == pytest.approx(2 * stats.norm.sf(numba_peer.ZIG_R), rel=0.25)


def test_converged_mode_benchmark_prints_the_cost_ratio(capsys):
    """python -m benchmarks.converged: both integrators on the same seeds in one process, the
    step counts from the adaptive run's own counters, and the ratio of the wall times."""
    from benchmarks import converged

    res = converged.measure("rc", 2, 0.5, 1e-8, 1e-8, "dopri5", repeat=1)
    fixed, adapt = res["rows"].values()
    assert fixed["steps_accepted"] == 100 and fixed["steps_rejected"] == 0  # 0.5 s / 5 ms
    assert adapt["steps_accepted"] > 100 and 0 <= adapt["lockstep_waste"] < 1
    assert res["cost_ratio"] == pytest.approx(adapt["wall_s"] / fixed["wall_s"])
    # same scenario and seas, but the 5 ms run chatters on the fast mode (R15: +40 % / +135 % on
    # tau_v / tau_r over 200 s), so only the scale can agree: a check that both ran the same case
    np.testing.assert_allclose(adapt["rms_tau_mean"], fixed["rms_tau_mean"], rtol=0.5)
    assert "cost ratio (wall, adaptive / fixed step)" in converged.format_result(res)


def test_bench_times_the_fixed_step_kernel_only(tmp_path, capsys):
    """A config that leaves the integrator to "auto" is benchmarked on fixed steps (the peers'
    kernel); one that asks for the adaptive integrator, in the file or by --set, is refused in
    one line naming the key, not silently replaced."""
    path = tmp_path / "adaptive.toml"
    path.write_text('[simulation]\nintegrator = "adaptive"\n')
    for argv in ([str(path), "--quick", "--quiet"],
                 ["--quick", "--quiet", "--set", "simulation.integrator=adaptive"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "simulation.integrator" in err and "benchmarks.converged" in err


# ----------------------------------------------------------------------------- the converged peer

def test_dopri5_peer_draws_jaxusvs_normals():
    """The Numba Dopri5 peer computes the rollout's own wave normals (Threefry + Box-Muller)
    from each trajectory's key words, so both integrate the same trajectories."""
    pytest.importorskip("numba")
    from benchmarks import numba_dopri5 as nd
    from jaxusv.model import rng

    words = nd.key_words(0, 3)
    for b in range(3):
        for index in (1, 2, 12345):
            want = np.asarray(rng.normals(jaxusv.trajectory_key(0, b), index, 6))
            got = [z for j in range(3) for z in nd.normal_pair(np.uint64(words[b, 0]), np.uint64(words[b, 1]), index, j)]
            np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)


def test_converged_peer_comparison_at_a_tiny_size():
    """python -m benchmarks.converged at 0.2 s: jaxusv and the Numba Dopri5 peer on the same
    trajectories, single and batched, agree on the RMS inputs to the tolerance's level (the
    fast mode chatters, so ~1e-6, see benchmarks/converged.py) and on the step counts, and
    every figure of the table is printed."""
    pytest.importorskip("numba")
    from benchmarks import converged

    res = converged.compare("nttc", 0.2, seeds=(3,), horizons=(0.2,))
    single, batched = res["rows"]
    assert single["kind"] == "single" and batched["kind"] == "batched" and batched["seeds"] == 3
    for row in (single, batched):
        assert row["rms_agreement"] < 1e-4, row["rms_agreement"]
        j, nb = row["jaxusv"], row["numba"]
        assert j["steps_accepted"] == pytest.approx(nb["steps_accepted"], rel=0.1)
        assert j["evaluations"] > 6 * 40  # at least one attempt per 5 ms interval
        assert nb["lockstep_waste"] == 0 and 0 <= j["lockstep_waste"] < 1
        assert row["per_core_throughput_ratio"] > 0 and row["wall_ratio"] > 0
    # trajectory 0 alone and in a vmapped lane: the same step sequence up to the rounding of
    # scalar against vector code, which the chattering fast mode grows to ~1e-7
    np.testing.assert_allclose(single["jaxusv"]["rms_tau"][0], batched["jaxusv"]["rms_tau"][0], rtol=1e-5)
    text = converged.format_compare(res)
    for needle in ("single 1 x 0.2 s", "batched 3 x 0.2 s", "ns/eval", "lockstep", "RMS agreement",
                   "target single_vs_peer", "target batched_per_core_vs_peer", "AMD" if "AMD" in res["device"] else ""):
        assert needle in text, needle


def test_lane_sweep_prints_steps_per_second_for_both_integrators(capsys):
    """python -m benchmarks --lane-sweep W ...: RK4 and the adaptive integrator at each width
    (the GPU-readiness sweep), here at a tiny size on the CPU."""
    assert main(["--lane-sweep", "1", "2", "--lane-sweep-t-final", "0.05", "--repeats", "1", "--quiet"]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] in (["rk4"], ["adaptive"])]
    assert [(r[0], r[1]) for r in rows] == [("rk4", "1"), ("rk4", "2"), ("adaptive", "1"), ("adaptive", "2")]
    assert all(float(r[4]) > 0 for r in rows)  # steps/s
    assert all(r[5] == "-" for r in rows[:2]) and all(float(r[5]) > 0 for r in rows[2:])  # attempts/s
    assert main(["--lane-sweep", "0"]) == 2


def test_block_sweep_on_two_devices_keeps_the_bits(tmp_path):
    """python -m benchmarks --block-sweep: run_batch's blocks on 2 CPU devices (a shard_map
    of lax.map over vmaps) against one vmap of each device's share, the same metrics."""
    out = tmp_path / "blocks.json"
    flags = os.environ.get("XLA_FLAGS", "")
    env = {**os.environ, "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count=2".strip()}
    subprocess.run([sys.executable, "-m", "benchmarks", "--block-sweep", "8", "none", "--batch", "32",
                    "--t-final", "0.05", "--repeats", "1", "--no-numba", "--quiet", "--json", str(out)],
                   cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    pts = json.loads(out.read_text())["points"]
    assert [(q["lane"], q["devices"], q["per_device"]) for q in pts] == [(None, 2, 16), (8, 2, 16)]
    assert pts[1]["max_metric_difference"] == 0.0 and all(q["steps_per_s"] > 0 for q in pts)
