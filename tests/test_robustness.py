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


# --- non-finite under every integrator ---
# A law whose outputs turn non-finite is a diverged trajectory under every integrator, frozen at
# its last finite state.  RK4 (and the sampled mode, which steps RK4) sees it in the next state;
# the adaptive loop rejects a non-finite attempt and shrinks the step, so it must say so when it
# runs out of step instead of leaving the state untouched and reporting nothing.

def _damping_law(ctx, t, eta, nu, theta_hat):
    return 1.0 - 5.0 * nu, jnp.zeros(8)


NONFINITE_LAWS = {
    "tau NaN from the start": lambda ctx, t, eta, nu, th: (jnp.full(3, jnp.nan), jnp.zeros(8)),
    "tau NaN after 0.2 s": lambda ctx, t, eta, nu, th: (
        jnp.where(t > 0.2, jnp.nan, _damping_law(ctx, t, eta, nu, th)[0]), jnp.zeros(8)),
    "theta_hat_dot inf after 0.2 s": lambda ctx, t, eta, nu, th: (
        _damping_law(ctx, t, eta, nu, th)[0], jnp.where(t > 0.2, jnp.inf, 0.0) * jnp.ones(8)),
}
NONFINITE = {"simulation.t_final": 0.5, "simulation.record_every": 10, "simulation.integrator": "adaptive"}


@pytest.mark.parametrize("pair,law", [("dopri5", name) for name in NONFINITE_LAWS]
                         + [("bosh3", "tau NaN after 0.2 s")])
def test_adaptive_flags_a_law_that_turns_non_finite(pair, law):
    r = jaxusv.simulate(None, changes={**NONFINITE, "simulation.pair": pair}, law_fn=NONFINITE_LAWS[law])
    assert bool(r.metrics["diverged"][0]), (pair, law)
    for name in ("final_eta", "rms_tau", "max_abs_tau"):  # frozen at the last finite state
        assert np.all(np.isfinite(r.metrics[name])), (name, r.metrics[name])
    if "after" in law:  # the 0.2 s before the law failed were integrated
        assert int(r.metrics["steps_accepted"][0]) > 0 and float(r.metrics["rms_tau"][0].max()) > 0


def test_adaptive_and_rk4_agree_on_a_law_that_turns_nan():
    """The same law, the same verdict, whichever integrator ran it."""
    law = NONFINITE_LAWS["tau NaN after 0.2 s"]
    verdicts = {integ: bool(jaxusv.simulate(None, changes={**NONFINITE, "simulation.integrator": integ},
                                            law_fn=law).metrics["diverged"][0]) for integ in ("rk4", "adaptive")}
    assert verdicts == {"rk4": True, "adaptive": True}, verdicts
