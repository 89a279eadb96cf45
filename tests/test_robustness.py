"""Bad input and faults: every refusal is one line naming the culprit, exit status 2, no
traceback, nothing left behind in ``--out``; output directories are claimed by one run.

The key sweep runs through ``load_config`` (validation only, nothing compiles); the
command-line cases run ``jaxusv.cli.main`` in-process (refusals happen before any
compilation) and a few in a subprocess where the process boundary is the point.
"""
import dataclasses
import errno
import math
import os
import subprocess
import sys
import typing

import jax.numpy as jnp
import numpy as np
import pytest

import jaxusv
from jaxusv import cli, io
from jaxusv.config import SECTIONS, ConfigError, load_config

from conftest import SHORT, SWEEPS

WAVES = os.path.join(SWEEPS, "paper_waves.toml")


# ---------------------------------------------------------------------------
# every config key x bad values


def _keys():
    """(section, key, field) for every key of every built-in section."""
    for name, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            if f.name == "overrides":
                continue
            yield name, f.metadata.get("key", f.name), f, typing.get_type_hints(cls)[f.name]


def _bad_values(f, hint):
    meta = f.metadata
    if "len" in meta:
        n = meta["len"]
        out = {"too short": [1.0] * (n - 1), "too long": [1.0] * (n + 1), "nan entry": [math.nan] * n,
               "inf entry": [math.inf] * n, "text": "bogus", "nested": [[1.0]] * n, "table": {"a": 1}}
        if meta.get("positive") or meta.get("nonnegative"):
            out["negative entry"] = [-1.0] * n
        return out
    if hint is bool:
        return {"text": "yes", "number": 1, "list": [True]}
    if hint is str:
        return {"unknown choice": "bogus", "number": 3, "list": ["nttc"]}
    out = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf, "text": "1.0", "list": [1.0], "bool": True,
           "table": {"a": 1}}
    if hint is int:
        out["fraction"] = 2.5
    if meta.get("positive"):
        out["zero"] = 0
    if meta.get("positive") or meta.get("nonnegative"):
        out["negative"] = -1
    if "maximum" in meta:
        out["too large"] = meta["maximum"] * 2
    return out


CASES = [(f"{s}.{k}", label, v) for s, k, f, hint in _keys() for label, v in _bad_values(f, hint).items()]


@pytest.mark.parametrize("dotted,label,value", CASES, ids=[f"{d}-{l}" for d, l, _ in CASES])
def test_every_key_refuses_bad_values_naming_it(dotted, label, value):
    with pytest.raises(ConfigError) as e:
        load_config(None, {dotted: value})
    msg = str(e.value)
    assert msg.startswith(dotted), msg
    assert e.value.key is not None and e.value.key.startswith(dotted)
    assert "\n" not in msg and len(msg) < 400


def test_unknown_keys_and_sections_name_themselves():
    for raw, culprit in [({"controller": {"bogus": 1}}, "controller.bogus"), ({"bogus": {}}, "[bogus]"),
                         ({"controller": 3}, "[controller]")]:
        with pytest.raises(ConfigError, match=r"^" + culprit.replace("[", r"\[").replace("]", r"\]")):
            load_config(raw)


def test_numpy_values_are_accepted_like_python_numbers():
    a = load_config(None, {"controller.beta": np.array([11.0, 12.0, 900.0]), "simulation.seed": np.int64(7),
                           "controller.eps": np.float32(2.5)})
    b = load_config(None, {"controller.beta": [11.0, 12.0, 900.0], "simulation.seed": 7, "controller.eps": 2.5})
    assert a == b and a.to_dict() == b.to_dict()


def test_long_values_are_not_echoed_in_full():
    with pytest.raises(ConfigError) as e:
        load_config(None, {"controller.law": "x" * 100_000})
    assert len(str(e.value)) < 300 and "100002 characters" in str(e.value)


def test_record_every_must_divide_the_step_count():
    # 1 s at 5 ms is 200 steps: 30 would label the state of t = 1.0 as t = 0.9, 1000 the final state as t = 0
    for every in (30, 1000, 7):
        with pytest.raises(ConfigError, match=r"^simulation\.record_every: .*divide the 200 steps"):
            load_config(None, {"simulation.t_final": 1.0, "simulation.record_every": every})
    load_config(None, {"simulation.t_final": 1.0, "simulation.record_every": 40})


def test_recorded_samples_lie_on_their_labelled_times():
    res = jaxusv.simulate(WAVES, changes=SHORT)
    t, every, dt = res.record["t"][0], SHORT["simulation.record_every"], res.config.simulation.dt
    np.testing.assert_allclose(t, np.arange(len(t)) * every * dt, rtol=0, atol=1e-12)
    assert t[-1] == pytest.approx(SHORT["simulation.t_final"])
    # the last sample is the final state
    from jaxusv.sim.scenario import build
    from jaxusv.sim.simulate import run_one, trajectory_key

    s, p = build(res.config)
    final = run_one(s, p, trajectory_key(res.config.simulation.seed, 0)).final
    np.testing.assert_array_equal(res.record["eta"][0, -1], np.asarray(final.plant.eta))


# ---------------------------------------------------------------------------
# files and the command line


def _run(capsys, *argv):
    code = cli.main(list(argv))
    err = capsys.readouterr().err
    return code, err


def _assert_refused(code, err, culprit):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxusv: error: "), err
    assert culprit in lines[0], err
    assert "Traceback" not in err


def _file(path, data: bytes):
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("make,culprit", [
    (lambda d: d, "is a directory"),
    (lambda d: _file(d / "c.toml", b"\xff\xfe[simulation]\n"), "not UTF-8"),
    (lambda d: _file(d / "c.toml", b"[simulation\n"), "invalid TOML"),
    (lambda d: d / "missing.toml", "no such config file"),
], ids=["directory", "not-utf8", "bad-toml", "missing"])
def test_config_file_faults(tmp_path, capsys, make, culprit):
    path = make(tmp_path)
    code, err = _run(capsys, "simulate", str(path), "--out", str(tmp_path / "out"))
    _assert_refused(code, err, culprit)
    assert not (tmp_path / "out").exists()


def test_unreadable_config_file(tmp_path, capsys, monkeypatch):
    path = tmp_path / "c.toml"
    path.write_text("[simulation]\n")
    real = type(path).read_bytes

    def deny(self):
        if self == path:
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(type(path), "read_bytes", deny)  # root reads any file: simulate the denial
    code, err = _run(capsys, "simulate", str(path), "--out", str(tmp_path / "out"))
    _assert_refused(code, err, "cannot read (permission denied)")


def test_byte_order_mark_is_accepted(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf[controller]\nlaw = \"rc\"\n")
    assert load_config(path).controller.law == "rc"


@pytest.mark.parametrize("argv,culprit", [
    (["--set", "simulation.seed=1e30"], "simulation.seed"),
    (["--set", "simulation.seed=99999999999999999999"], "simulation.seed"),
    (["--set", "controller.law=rc", "--set", "controller.law=nttc"], "controller.law: given twice"),
    (["--set", "nodot=1"], "--set"),
    (["--set", "simulation.t_final=1.0001"], "simulation.t_final"),
    (["--set", "simulation.record_every=30", "--set", "simulation.t_final=1"], "simulation.record_every"),
    (["--set", "simulation.t_final=1e7", "--set", "simulation.dt=1e-3", "--set", "simulation.record_every=1"],
     "GiB"),
])
def test_cli_refusals_leave_nothing(tmp_path, capsys, argv, culprit):
    out = tmp_path / "out"
    code, err = _run(capsys, "simulate", WAVES, "--out", str(out), *argv)
    _assert_refused(code, err, culprit)
    assert not out.exists()


def test_traceback_flag_after_the_subcommand(tmp_path):
    with pytest.raises(ConfigError):
        cli.main(["simulate", WAVES, "--out", str(tmp_path / "o"), "--set", "controller.law=bogus", "--traceback"])


@pytest.mark.parametrize("make,culprit", [
    (lambda d: _file(d / "f", b"x") / "out", "is not a directory"),
    (lambda d: _file(d / "f", b"x"), "exists and is not a directory"),
    (lambda d: os.symlink(d / "nowhere", d / "link") or d / "link", "dangling symbolic link"),
], ids=["under-a-file", "is-a-file", "dangling-link"])
def test_out_directory_faults(tmp_path, capsys, make, culprit):
    out = make(tmp_path)
    code, err = _run(capsys, "simulate", WAVES, "--out", str(out), "--set", "simulation.t_final=2.0",
                     "--set", "simulation.record_every=10")
    _assert_refused(code, err, culprit)


def test_unwritable_and_full_disk(tmp_path, monkeypatch):
    def refuse(code):
        def f(*a, **k):
            raise OSError(code, os.strerror(code))
        return f

    monkeypatch.setattr(io.os, "open", refuse(errno.EROFS))
    with pytest.raises(io.OutputError, match=r"cannot write there \(read-only file system\)"):
        io.prepare_dir(tmp_path / "ro")
    monkeypatch.undo()
    monkeypatch.setattr(io.tempfile, "mkstemp", refuse(errno.ENOSPC))
    with pytest.raises(io.OutputError, match=r"x\.json: cannot write \(disk full\)"):
        io.write_json(tmp_path / "x.json", {"a": 1})
    monkeypatch.undo()
    # a write that fails half way leaves neither the file nor its temporary
    def fail(f):
        f.write(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(io.OutputError, match="disk full"):
        io.atomic_write(tmp_path / "y.bin", fail)
    assert sorted(os.listdir(tmp_path)) == []


def test_written_files_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        io.write_json(tmp_path / "a.json", {"a": 1})
        os.umask(0o027)
        io.write_json(tmp_path / "b.json", {"a": 1})
    finally:
        os.umask(old)
    assert oct(os.stat(tmp_path / "a.json").st_mode & 0o777) == oct(0o644)
    assert oct(os.stat(tmp_path / "b.json").st_mode & 0o777) == oct(0o640)


# ---------------------------------------------------------------------------
# concurrent writers

HOLD = """
import sys, time
from jaxusv import io
io.prepare_dir(sys.argv[1])
print("claimed", flush=True)
time.sleep(float(sys.argv[2]))
"""


def test_two_writers_cannot_share_an_out_directory(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out), "30"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "claimed"
        for force in (False, True):  # --force does not take a directory another live run writes to
            with pytest.raises(io.OutputError, match=rf"another jaxusv run \(pid {holder.pid}\) is writing there"):
                io.prepare_dir(out, force=force)
    finally:
        holder.kill()
        holder.wait()
    # killed with -9: its lock is stale, and the (otherwise empty) directory can be claimed
    assert (out / io.LOCK).exists()
    assert io.prepare_dir(out) == out
    io.release()
    assert out.is_dir() and os.listdir(out) == []  # the holder created it: release leaves it


def test_release_keeps_directories_it_did_not_create(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    io.prepare_dir(out)
    io.release()
    assert out.is_dir() and os.listdir(out) == []


# ---------------------------------------------------------------------------
# first-use latency


def test_command_line_keeps_compiled_kernels_between_runs(tmp_path):
    cache = tmp_path / "cache"
    env = {**os.environ, "JAXUSV_COMPILATION_CACHE": str(cache)}
    argv = [sys.executable, "-m", "jaxusv", "simulate", WAVES, "--out", str(tmp_path / "a"), "--quiet",
            "--set", "simulation.t_final=2.0", "--set", "simulation.record_every=10", "--set", "simulation.integrator=rk4"]
    subprocess.run(argv, env=env, check=True, capture_output=True)
    assert any(p.name.startswith("jit_run_one") for p in cache.iterdir())
    off = tmp_path / "off"
    env = {**env, "JAXUSV_COMPILATION_CACHE": "off", "XDG_CACHE_HOME": str(off)}
    subprocess.run(argv[:6] + [str(tmp_path / "b")] + argv[7:], env=env, check=True, capture_output=True)
    assert not (off / "jaxusv").exists()  # (other tools, e.g. matplotlib, may cache there)


# ---------------------------------------------------------------------------
# flags of the other commands: refused, never silently replaced


@pytest.mark.parametrize("argv,culprit", [
    (["bench", "--t-final", "nan"], "--t-final"),
    (["bench", "--numba-threads", "0"], "--numba-threads"),
    (["bench", "--batch", "0"], "--batch"),
    (["bench", "--repeats", "0"], "--repeats"),
    (["bench", "--horizons", "inf"], "--horizons"),
    (["bench", "--quick", "--batch", "64"], "--quick sets --batch"),
    (["bench", "--quick", "--t-final", "2"], "--quick sets --t-final"),
    (["convergence", WAVES, "--levels", "0"], "--levels"),
    (["convergence", WAVES, "--levels", "100"], "--levels"),
    (["convergence", WAVES, "--dt", "-1"], "--dt"),
    (["convergence", WAVES, "--r15", "--dt", "0.001"], "--r15 sets the steps"),
])
def test_command_flags_are_refused_not_replaced(capsys, argv, culprit):
    code, err = _run(capsys, *argv)
    _assert_refused(code, err, culprit)


# ---------------------------------------------------------------------------
# Python API: a user trajectory is checked once, before anything compiles

BAD_TRAJECTORIES = {
    "(2,)": lambda p, t, e: jnp.zeros(2), "(4,)": lambda p, t, e: jnp.zeros(4),
    "(3, 1)": lambda p, t, e: jnp.zeros((3, 1)), "(1, 3)": lambda p, t, e: jnp.zeros((1, 3)),
    "scalar": lambda p, t, e: t, "ints": lambda p, t, e: (0, 0, 0),
}


@pytest.mark.parametrize("name", list(BAD_TRAJECTORIES))
def test_user_trajectory_with_wrong_output_is_named(name):
    with pytest.raises(TypeError, match=r"^trajectory_fn: must return"):
        jaxusv.simulate(None, changes=SHORT, trajectory_fn=BAD_TRAJECTORIES[name])


def test_user_trajectory_that_fails_says_how_it_was_called():
    with pytest.raises(TypeError, match=r"^trajectory_fn: calling it as fn\(TrajectoryParams, t: \(\) float64"):
        jaxusv.simulate(None, changes=SHORT, trajectory_fn=lambda p, t, e: p.no_such_field)


# --- tuning robustness ---
# jaxusv tune: resume against a changed config or a damaged run directory, a missing [tuning]
# section, seeds beyond the held-out stream, horizons beyond the scenario.  The run directories
# are real ``jaxusv tune`` runs with the estimator replaced by a fake (no rollout compiles).

TUNE_TINY = """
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
[tuning]
free = ["eps"]
mode = "fd"
iterations = 3
seeds_per_iteration = 1
eval_trajectories = 0
random_search = false
checkpoint_every = 1
"""


@pytest.fixture
def fake_tuner(monkeypatch):
    """The tuning loop's estimator and forward check become a quadratic in the coordinates (no rollout)."""
    from jaxusv import tuning as tu

    def est(pb, z, smp, mode=None, iteration=0):
        v = tu.flat(z) + 1.0
        return {"cost": float(v @ v), "input": float(v @ v), "region": 0.0, "n_diverged": 0, "keep": 1.0,
                "grad": tu.unflat(z, 2 * v), "estimator": "fd", "pathwise_norm": None, "explosion_ratio": None,
                "fallback_reason": None, "rollouts": 1}

    def chk(pb, zs, smp):
        return [{"cost": 0.0, "input": 0.0, "region": 0.0, "n_diverged": 0, "keep": 1.0} for _ in zs]

    monkeypatch.setattr(tu.estimators, "evaluate_gradient", est)
    monkeypatch.setattr(tu.estimators, "check", chk)


def _tune_run(tmp_path, capsys, text=TUNE_TINY):
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    out = tmp_path / "run"
    code, err = _run(capsys, "tune", str(path), "--out", str(out), "--quiet")
    assert code == 0, err
    return path, out


def _snapshot(out):
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file() and not p.name.startswith(".")}


def test_tune_resume_with_another_config_file_is_refused(tmp_path, capsys, fake_tuner):
    """A 3-iteration run resumed with a 60-iteration config ran 60 iterations into the old directory."""
    import json

    path, out = _tune_run(tmp_path, capsys)
    before = _snapshot(out)
    longer = tmp_path / "longer.toml"
    longer.write_text(TUNE_TINY.replace("iterations = 3", "iterations = 60"))
    code, err = _run(capsys, "tune", str(longer), "--resume", str(out), "--quiet")
    _assert_refused(code, err, "not the config of the run written there")
    assert _snapshot(out) == before
    # without its checkpoint the run directory still names its config
    (out / "checkpoint.npz").unlink()
    code, err = _run(capsys, "tune", "--resume", str(out), "--quiet", "--set", "tuning.learning_rate=0.3")
    _assert_refused(code, err, "another config")
    assert json.loads((out / "config.json").read_text()) == json.loads(before["config.json"])
    # the run's own file, and an explicit extension, resume
    (tmp_path / "b").mkdir()
    path2, out2 = _tune_run(tmp_path / "b", capsys)
    code, err = _run(capsys, "tune", str(path2), "--resume", str(out2), "--quiet")
    assert code == 0, err
    code, err = _run(capsys, "tune", "--resume", str(out2), "--quiet", "--set", "tuning.iterations=5")
    assert code == 0, err
    assert len(json.loads((out2 / "history.json").read_text())) == 5


def test_tune_library_resume_checks_the_recorded_config(tmp_path, capsys, fake_tuner):
    from jaxusv import tuning as tu

    path, out = _tune_run(tmp_path, capsys)
    (out / "checkpoint.npz").unlink()
    with pytest.raises(ConfigError, match="another config"):
        tu.run(load_config(path, {"tuning.fd_step": 0.01}), out=out, resume=True)


def test_tune_without_a_tuning_section_runs_its_checks(tmp_path, capsys):
    """Without [tuning], the defaults are checked like a written section: continuous mode is refused."""
    out = tmp_path / "Y"
    code, err = _run(capsys, "tune", WAVES, "--out", str(out), "--quiet")
    _assert_refused(code, err, "tuning: the input metrics of the continuous-mode loop depend on dt")
    assert not out.exists()
    code, err = _run(capsys, "tune", WAVES, "--out", str(out), "--quiet", "--set", "controller.sampling=\"sampled\"",
                     "--set", "controller.period=0.005", "--set", "controller.beta=[10.0, 10.0, 1060.0]")
    _assert_refused(code, err, "controller.beta[2]")  # the default free gains' box, as with a written section
    assert not out.exists()
    from jaxusv import tuning as tu

    with pytest.raises(ConfigError, match="continuous-mode"):
        tu.section(load_config(WAVES))


@pytest.mark.parametrize("seed", [2**63, 2**64 + 3, 2**63 - 2**40])
def test_tune_seed_beyond_the_held_out_stream_is_refused(tmp_path, capsys, seed):
    path = tmp_path / "tiny.toml"
    path.write_text(TUNE_TINY)
    out = tmp_path / "run"
    code, err = _run(capsys, "tune", str(path), "--out", str(out), "--quiet", "--set", f"tuning.seed={seed}")
    _assert_refused(code, err, "tuning.seed")
    assert not out.exists()


def test_tune_seeds_above_int32_draw_their_own_vessels():
    import tomllib

    from jaxusv import tuning as tu

    pb = tu.problem(load_config(tomllib.loads(TUNE_TINY)))
    a = tu.perturbed_vessels(pb.base, 2**31 + 5, [0, 1], 0.1)
    b = tu.perturbed_vessels(pb.base, 5, [0, 1], 0.1)
    assert np.all(np.isfinite(a.Yvv)) and not np.allclose(a.Yvv, b.Yvv)


@pytest.mark.parametrize("damage", ["garbage", "list", "truncated", "not-a-config"])
def test_tune_resume_with_a_corrupt_config_json_names_it(tmp_path, capsys, fake_tuner, damage):
    path, out = _tune_run(tmp_path, capsys)
    text = (out / "config.json").read_text()
    (out / "config.json").write_text({"garbage": "{\x00 not json", "list": "[1, 2]", "truncated": text[: len(text) // 2],
                                      "not-a-config": '{"simulation": {"dt": -1}}'}[damage])
    before = _snapshot(out)
    code, err = _run(capsys, "tune", "--resume", str(out), "--quiet")
    _assert_refused(code, err, "config.json")
    assert _snapshot(out) == before


@pytest.mark.parametrize("damage", ["flipped", "truncated", "garbage", "history"])
def test_tune_resume_with_a_corrupt_checkpoint_names_it(tmp_path, capsys, fake_tuner, damage):
    path, out = _tune_run(tmp_path, capsys)
    ck = out / "checkpoint.npz"
    data = bytearray(ck.read_bytes())
    if damage == "flipped":  # inside a member's data: a CRC or decompression error, not a torn zip
        for i in range(len(data) // 3, len(data) // 3 + 64):
            data[i] ^= 0xFF
    elif damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "garbage":
        data = bytearray(b"not a checkpoint at all" * 10)
    if damage == "history":
        with np.load(ck) as d:
            arrays = {k: d[k] for k in d.files}
        arrays["history"] = np.asarray("{not json")
        np.savez(ck, **arrays)
    else:
        ck.write_bytes(bytes(data))
    code, err = _run(capsys, "tune", "--resume", str(out), "--quiet", "--set", "tuning.iterations=4")
    _assert_refused(code, err, "checkpoint.npz")


@pytest.mark.parametrize("changes, culprit", [
    ({"tuning.max_steps": 1}, "tuning.max_steps"),
    ({"tuning.horizon": 2.0}, "tuning.horizon"),
    ({"tuning.eval_horizon": 2.0, "tuning.eval_trajectories": 2}, "tuning.eval_horizon"),
])
def test_tune_sizes_name_their_own_key(tmp_path, capsys, changes, culprit):
    path = tmp_path / "tiny.toml"
    path.write_text(TUNE_TINY)
    out = tmp_path / "run"
    argv = [a for k, v in changes.items() for a in ("--set", f"{k}={v}")]
    code, err = _run(capsys, "tune", str(path), "--out", str(out), "--quiet", *argv)
    _assert_refused(code, err, culprit)
    assert err.split("jaxusv: error: ")[1].startswith(culprit), err
    assert not out.exists()


# --- law fingerprint on resume ---
# A Monte Carlo run of a user law records the law (name, origin, code, params, state): resuming it
# with the law's code changed, or with the law gone, is refused in one line that names the law.

LAW_MODULE = """
import jax.numpy as jnp
import jaxusv

GAIN = {gain}


def damper(params, ctx, t, eta, nu, z):
    return -GAIN * params["kd"] * nu, None


LAW = jaxusv.Law("damper", damper, params={{"kd": jnp.array([5.0, 5.0, 1.0])}})
"""


def test_resume_refuses_a_changed_or_missing_user_law(tmp_path, monkeypatch, capsys):
    import importlib

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "dont_write_bytecode", True)  # an edited module is read again, not its .pyc

    def write_law(gain):
        (tmp_path / "fp_law.py").write_text(LAW_MODULE.format(gain=gain))
        sys.modules.pop("fp_law", None)
        importlib.invalidate_caches()

    write_law(1.0)
    cfg = tmp_path / "run.toml"
    cfg.write_text('[simulation]\nt_final = 0.5\nrecord_every = 10\nintegrator = "rk4"\n'
                   '[controller]\nlaw = "fp_law:LAW"\n[montecarlo]\nseeds = 2\nlane = 1\nchunk_size = 1\n')
    out = tmp_path / "mc"
    assert cli.main(["montecarlo", str(cfg), "--out", str(out), "--quiet"]) == 0
    write_law(2.0)  # a number the law reads by global name is part of its code
    code, err = _run(capsys, "montecarlo", "--resume", str(out), "--quiet")
    _assert_refused(code, err, "the law 'damper' (fp_law:LAW) differs")
    assert "its code" in err
    (tmp_path / "fp_law.py").unlink()
    sys.modules.pop("fp_law", None)
    code, err = _run(capsys, "montecarlo", "--resume", str(out), "--quiet")
    _assert_refused(code, err, "controller.law: module 'fp_law' does not import")
    write_law(1.0)
    assert cli.main(["montecarlo", "--resume", str(out), "--quiet"]) == 0
