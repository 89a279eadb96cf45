"""Bad input and faults: every refusal is one line naming the culprit, exit status 2, no
traceback, nothing left behind in ``--out``; output directories are claimed by one run.

The key sweep runs through ``load_config`` (validation only, nothing compiles); the
command-line cases run ``jaxusv.cli.main`` in-process (refusals happen before any
compilation) and a few in a subprocess where the process boundary is the point.
"""
import dataclasses
import errno
import json
import math
import os
import pickle
import shutil
import socket
import stat
import struct
import subprocess
import sys
import typing
import zipfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import jaxusv
from jaxusv import cli, io
from jaxusv.config import SECTIONS, ConfigError
from jaxusv.sections import load_config  # every section checked at load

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
    (["--set", "simulation.t_final=2e6", "--set", "simulation.dt=1e-3", "--set", "simulation.record_every=1"],
     "GiB"),
])
def test_cli_refusals_leave_nothing(tmp_path, capsys, argv, culprit):
    out = tmp_path / "out"
    code, err = _run(capsys, "simulate", WAVES, "--out", str(out), *argv)
    _assert_refused(code, err, culprit)
    assert not out.exists()


@pytest.mark.parametrize("where", ["before", "after"])
def test_traceback_flag_shows_the_traceback_and_keeps_the_exit_status(tmp_path, capsys, where):
    """--traceback (before or after the subcommand) prints the traceback instead of the one
    line; the exit status stays 2, that of bad input."""
    argv = ["simulate", WAVES, "--out", str(tmp_path / "o"), "--set", "controller.law=bogus"]
    argv = ["--traceback", *argv] if where == "before" else [*argv, "--traceback"]
    code, err = _run(capsys, *argv)
    assert code == 2
    assert "Traceback (most recent call last)" in err and "ConfigError: controller.law" in err
    assert not (tmp_path / "o").exists()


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
    (["convergence", WAVES, "--levels", "0"], "--levels"),
    (["convergence", WAVES, "--levels", "100"], "--levels"),
    (["convergence", WAVES, "--dt", "-1"], "--dt"),
    (["convergence", WAVES, "--fine-steps", "--dt", "0.001"], "--fine-steps sets the steps"),
])
def test_command_flags_are_refused_not_replaced(capsys, argv, culprit):
    code, err = _run(capsys, *argv)
    _assert_refused(code, err, culprit)


# --- reliability ---
# Integer keys that would wrap, chunk files that are not what they claim, writes over special
# files, and the small faults of the command line.  Each test reproduces a case of a sweep.

#: Integer keys and values past the fixed-width integer each one reaches (validate.INT32_MAX /
#: INT64_MAX): refused by validation, naming the key.
WRAPPING = [
    ("simulation.max_substeps", 2**31), ("simulation.max_substeps", 2**32 + 5),
    ("simulation.record_every", 2**31), ("simulation.seed", 2**63), ("simulation.seed", 2**64 + 3),
    ("montecarlo.seeds", 2**31), ("montecarlo.seed", 2**64), ("montecarlo.perturbations", 2**31),
    ("montecarlo.chunk_size", 2**31), ("montecarlo.lane", 2**64), ("montecarlo.record", 2**31),
    ("tuning.seed", 2**64), ("tuning.iterations", 2**64), ("tuning.seeds_per_iteration", 2**63),
    ("tuning.es_directions", 2**64), ("tuning.checkpoint_every", 2**70), ("tuning.eval_trajectories", 2**64),
]


@pytest.mark.parametrize("key,value", WRAPPING, ids=[f"{k}={v}" for k, v in WRAPPING])
def test_integer_keys_that_would_wrap_are_refused(key, value):
    with pytest.raises(ConfigError) as e:
        load_config(None, {key: value})
    msg = str(e.value)
    assert msg.startswith(key) and "must be <=" in msg and "\n" not in msg, msg


def test_integer_bounds_are_the_limits_themselves():
    """The largest value that fits is taken (and carried into the settings unchanged)."""
    from jaxusv.sim.scenario import settings
    from jaxusv.validate import INT32_MAX

    cfg = load_config(None, {"simulation.max_substeps": INT32_MAX, "simulation.seed": 2**63 - 1})
    assert settings(cfg, record=False).integrator.max_substeps == INT32_MAX
    with pytest.raises(ConfigError, match=r"^simulation\.t_final: the step counter t_final / dt = 2,147,483,648 is "
                                          r"more than an int32 holds"):
        load_config(None, {"simulation.t_final": 2**31 * 0.005, "simulation.record_every": 2**31 // 4096})
    load_config(None, {"simulation.t_final": (2**31 - 1) * 0.005, "simulation.record_every": 1})


def test_max_substeps_past_int32_is_refused_on_the_command_line(tmp_path, capsys):
    """The sweep's case: 2**31 ran with 0 accepted steps and the ship still (rc 0); 2**32 + 5 ran as 5."""
    for value in (2**31, 2**32 + 5):
        out = tmp_path / f"x{value}"
        code, err = _run(capsys, "simulate", "paper_waves", "--set", "simulation.t_final=0.5",
                         "--set", "simulation.record_every=10", "--set", 'simulation.integrator="adaptive"',
                         "--set", f"simulation.max_substeps={value}", "--out", str(out))
        _assert_refused(code, err, f"simulation.max_substeps: must be <= 2147483647 (it is counted in an int32), "
                                   f"got {value}")
        assert not out.exists()


@pytest.mark.parametrize("argv,culprit", [
    (["convergence", WAVES, "--seeds", str(2**31)], "--seeds: must be a whole number in [1, 2147483647]"),
    (["montecarlo", WAVES, "--out", "o", "--coordinator", "h:1", "--num-processes", str(2**40), "--process-id", "0"],
     "--num-processes: must lie in [1, 2147483647]"),
    (["reproduce", "--out", "o", "--seed", str(2**63)], "--seed: must lie in [0, 9223372036854775807]"),
    (["reproduce", "--out", "o", "--levels", "100"], "--levels: must lie in [1, 12]"),
    (["reproduce", "--out", "o", "--seeds", str(2**31)], "--seeds: must lie in [2, 2147483646]"),
    (["reproduce", "--out", "o", "--jobs", str(2**40)], "--jobs: must lie in [1, 256]"),
])
def test_integer_options_that_would_wrap_are_refused(tmp_path, capsys, monkeypatch, argv, culprit):
    import jax

    from jaxusv.cli import reproduce as paper_cli
    from jaxusv.sim import convergence

    def must_not_run(*a, **k):
        raise AssertionError("the command started its work")

    for owner, name in ((convergence, "_row"), (paper_cli, "run"), (paper_cli, "rewrite"),
                        (jax.distributed, "initialize")):
        monkeypatch.setattr(owner, name, must_not_run)
    monkeypatch.chdir(tmp_path)
    code, err = _run(capsys, *argv)
    _assert_refused(code, err, culprit)
    assert os.listdir(tmp_path) == []


def test_convergence_estimates_its_memory_and_refuses(capsys, monkeypatch):
    """--seeds 10**9 was killed by the OOM killer at 24 GB; it is refused before anything runs."""
    from jaxusv.sim import convergence

    def must_not_run(*a, **k):
        raise AssertionError("the study started")

    monkeypatch.setattr(convergence, "_row", must_not_run)
    code, err = _run(capsys, "convergence", WAVES, "--seeds", "1000000000", "--levels", "2")
    _assert_refused(code, err, "--seeds: 1,000,000,000 trajectories in one batch need ~")
    assert "GiB, more than half of this machine's" in err


def test_simulate_names_its_config_argument():
    for bad in (42, 3.5, [1, 2], b"paper"):
        with pytest.raises(ConfigError, match=r"^config: expected a Config, a TOML path"):
            jaxusv.simulate(bad)


# Monte Carlo chunk files ------------------------------------------------------

MC_CHANGES = {"simulation.t_final": 1.0, "montecarlo.laws": ["nttc"], "montecarlo.record": 0,
              "montecarlo.chunk_size": 8, "montecarlo.grid": {"beta": [[10.0, 10.0, 1000.0], [8.0, 8.0, 800.0]]}}
MC_SMALL = os.path.join(SWEEPS, "mc_small.toml")


@pytest.fixture(scope="module")
def mc_run(tmp_path_factory):
    """A 32-trajectory Monte Carlo in 4 chunk files, and its merged metrics."""
    from jaxusv import montecarlo as mc

    out = tmp_path_factory.mktemp("mc") / "run"
    mc.run(load_config(MC_SMALL, MC_CHANGES), out)
    io.release()
    with np.load(out / "results.npz") as z:
        merged = {k: z[k] for k in z.files}
    return out, merged


def _copy_run(mc_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(mc_run[0], out)
    (out / io.LOCK).unlink(missing_ok=True)
    return out


def _assert_merged_equal(out, merged):
    with np.load(out / "results.npz") as z:
        assert sorted(z.files) == sorted(merged)
        for k in merged:
            if k.endswith("max_nu_re"):
                np.testing.assert_allclose(z[k], merged[k], rtol=1e-14, err_msg=k)
            elif k != "meta":
                np.testing.assert_array_equal(z[k], merged[k], err_msg=k)


def _flip_byte(path, member="rms_tau.npy"):
    """Flip one bit in the middle of ``member``'s compressed bytes inside the npz (zip) file."""
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(member)
    data = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26: info.header_offset + 30])
    at = info.header_offset + 30 + name_len + extra_len + info.compress_size // 2
    data[at] ^= 0x01
    path.write_bytes(bytes(data))


def _rewrite_chunk(path, **changes):
    """The chunk file with some arrays replaced, everything else (identity, checksum) kept."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez_compressed(path, **arrays)


def _damage(kind, chunks):
    a, b = chunks / "nttc-00000.npz", chunks / "nttc-00001.npz"
    if kind == "swapped":
        tmp = chunks / "swap"
        a.rename(tmp), b.rename(a), tmp.rename(b)
    elif kind == "flipped byte":
        _flip_byte(b)
    elif kind == "truncated":
        b.write_bytes(b.read_bytes()[:200])
    elif kind == "edited data":  # a valid zip whose arrays are not the ones its checksum covers
        with np.load(b) as z:
            _rewrite_chunk(b, rms_tau=z["rms_tau"] * 0.5)
    elif kind == "other run":  # the same job's file from a run with another config
        with np.load(b) as z:
            _rewrite_chunk(b, fingerprint=np.array("0123456789abcdef"))
    return [a, b] if kind == "swapped" else [b]


DAMAGE = ["swapped", "flipped byte", "truncated", "edited data", "other run"]


@pytest.mark.parametrize("kind", DAMAGE)
def test_a_bad_chunk_is_never_merged(mc_run, tmp_path, kind):
    """Merging refuses it in one line naming the file (no BadZipFile traceback, nothing merged)."""
    from jaxusv import montecarlo as mc

    out = _copy_run(mc_run, tmp_path)
    (out / "results.npz").unlink()
    bad = _damage(kind, out / "chunks")
    plan = mc.make_plan(mc.config_from_manifest(out))
    with pytest.raises(io.OutputError) as e:
        mc.merge(out, plan)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(bad[0])) and f"--resume {out}" in msg, msg
    assert not (out / "results.npz").exists()


@pytest.mark.parametrize("kind", DAMAGE)
def test_resume_recomputes_a_bad_chunk(mc_run, tmp_path, capsys, kind):
    """The sweep's case: swapped rc-00000/rc-00001 resumed with rc 0 and four arrays wrong.
    Every bad chunk is recomputed, and the merged results are those of the intact run."""
    out = _copy_run(mc_run, tmp_path)
    bad = _damage(kind, out / "chunks")
    code, err = _run(capsys, "montecarlo", "--resume", str(out), "--quiet")
    assert code == 0, err
    _assert_merged_equal(out, mc_run[1])
    assert json.loads((out / "summary.json").read_text())["timing"]["jobs_computed_here"] == len(bad)


def test_rerun_into_an_interrupted_monte_carlo_suggests_resume(mc_run, tmp_path, capsys):
    """After kill -9 the rerun said only --force; --resume is what keeps the chunks already computed."""
    out = _copy_run(mc_run, tmp_path)
    (out / "summary.json").unlink()
    (out / io.LOCK).write_text("999999999")  # the lock of a process that no longer runs
    code, err = _run(capsys, "montecarlo", MC_SMALL, "--out", str(out))
    _assert_refused(code, err, f"--resume {out}")
    assert "--force" in err and "unfinished Monte Carlo run" in err
    assert sorted(p.name for p in (out / "chunks").iterdir()) == [f"nttc-0000{i}.npz" for i in range(4)]


def test_rerun_into_an_interrupted_tuning_suggests_resume(tmp_path):
    out = tmp_path / "tune"
    out.mkdir()
    (out / "checkpoint.npz").write_bytes(b"a checkpoint")
    with pytest.raises(io.OutputError, match=rf"use --force to overwrite, or --resume {out} to continue the run it "
                                             r"holds \(checkpoint\.npz\)"):
        io.prepare_dir(out)


# writes over special files ----------------------------------------------------

def _special(tmp_path, kind):
    path = tmp_path / kind
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "directory":
        path.mkdir()
    elif kind == "socket":
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(path))
        s.close()
    elif kind == "device":  # a character device like /dev/full (1, 7), made here (root) to be harmless
        try:
            os.mknod(path, 0o600 | stat.S_IFCHR, os.makedev(1, 7))
        except PermissionError:
            pytest.skip("creating a device node needs CAP_MKNOD")
    return path


def _mode(path):
    return stat.S_IFMT(os.lstat(path).st_mode)


@pytest.mark.parametrize("kind", ["fifo", "directory", "socket", "device"])
def test_atomic_writes_refuse_special_files(tmp_path, kind):
    """--json /dev/full turned the device into a regular file; a FIFO was replaced the same way."""
    path = _special(tmp_path, kind)
    before = _mode(path)
    for write in (lambda p: io.write_json(p, {"a": 1}), lambda p: io.write_npz(p, {"a": np.zeros(3)}),
                  lambda p: io.write_text(p, "x")):
        with pytest.raises(io.OutputError) as e:
            write(path)
        assert str(e.value).startswith(f"{path}: is a ") and "not a regular file" in str(e.value)
        assert _mode(path) == before
    assert sorted(os.listdir(tmp_path)) == [kind]  # no temporary file left either


def test_atomic_writes_follow_symbolic_links(tmp_path):
    """A link is kept and the file it points to replaced; a dangling link or one to a FIFO is refused."""
    target = tmp_path / "target.json"
    target.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    io.write_json(link, {"a": 1})
    assert link.is_symlink() and json.loads(target.read_text()) == {"a": 1}
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    with pytest.raises(io.OutputError, match="dangling symbolic link"):
        io.write_json(tmp_path / "dangling", {})
    assert not (tmp_path / "nowhere").exists()
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "to-fifo").symlink_to(tmp_path / "fifo")
    with pytest.raises(io.OutputError, match=r"is a FIFO \(named pipe\), not a regular file"):
        io.write_json(tmp_path / "to-fifo", {})
    assert stat.S_ISFIFO(os.lstat(tmp_path / "fifo").st_mode) and (tmp_path / "to-fifo").is_symlink()


def test_json_option_refuses_a_fifo_or_nothing_before_running(tmp_path, capsys, monkeypatch):
    """--json FIFO was replaced after the study; --json '' ran the study and wrote nothing."""
    from jaxusv.sim import convergence

    fifo = _special(tmp_path, "fifo")
    monkeypatch.setattr(convergence, "study", lambda *a, **k: pytest.fail("the study ran"))
    code, err = _run(capsys, "convergence", WAVES, "--levels", "2", "--json", str(fifo))
    _assert_refused(code, err, "is a FIFO (named pipe), not a regular file")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    code, err = _run(capsys, "convergence", WAVES, "--levels", "2", "--json", "")
    _assert_refused(code, err, "an empty file name")


def test_plot_refuses_an_out_that_is_not_a_directory(mc_run, tmp_path, capsys):
    path = tmp_path / "file"
    path.write_text("keep")
    code, err = _run(capsys, "plot", str(mc_run[0]), "--out", str(path))
    _assert_refused(code, err, "is a file, not a directory")
    assert path.read_text() == "keep"


# the command line's small faults ----------------------------------------------

@pytest.mark.parametrize("content", [b"", b"garbage", b"\xff\xfe", b"-5", b"12 34"])
def test_a_lock_file_without_a_pid_says_what_it_is(tmp_path, capsys, monkeypatch, content):
    """An empty or garbage lock blocked every run, --force included, as "another run is writing"."""
    monkeypatch.chdir(tmp_path)  # a short --out: the message names it three times within its 400 characters
    out = Path("out")
    out.mkdir()
    (out / io.LOCK).write_bytes(content)
    for force in ([], ["--force"]):
        code, err = _run(capsys, "simulate", WAVES, "--out", str(out), *force)
        _assert_refused(code, err, f"{io.LOCK} is a jaxusv lock file but holds")
        assert f"remove it: rm {out / io.LOCK}" in err
    (out / io.LOCK).unlink()
    assert io.prepare_dir(out) == out
    assert (out / io.LOCK).read_text() == str(os.getpid())
    io.release()


def test_empty_out_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for out in ("", "  "):
        code, err = _run(capsys, "simulate", WAVES, "--out", out, *sum((["--set", f"{k}={v}"] for k, v in SHORT.items()), []))
        _assert_refused(code, err, "--out: an empty path")
    assert os.listdir(tmp_path) == []


def test_plot_of_a_file_says_it_is_a_file(tmp_path, capsys):
    path = tmp_path / "summary.json"
    path.write_text("{}")
    code, err = _run(capsys, "plot", str(path))
    _assert_refused(code, err, f"{path}: is a file, not a run directory")


def test_plot_of_a_simulate_directory_without_xarray(tmp_path, capsys, monkeypatch):
    out = tmp_path / "sim"
    sets = sum((["--set", f"{k}={v}"] for k, v in SHORT.items()), [])
    assert cli.main(["simulate", WAVES, "--out", str(out), "--quiet", *sets]) == 0
    monkeypatch.setitem(sys.modules, "xarray", None)  # importing it raises ImportError
    code, err = _run(capsys, "plot", str(out), "--quiet")
    assert code == 0, err
    for name in ("path", "errors", "inputs"):
        assert (out / "plots" / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_unwritable_compilation_cache_is_one_warning_line(tmp_path, capsys, monkeypatch):
    import jax

    old = jax.config.jax_compilation_cache_dir
    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setenv(cli.CACHE_ENV, str(cache))
    real = cli.tempfile.mkstemp

    def read_only(*a, dir=None, **k):
        if dir is not None and os.path.samefile(dir, cache):
            raise PermissionError(errno.EROFS, "Read-only file system", str(dir))
        return real(*a, dir=dir, **k)

    monkeypatch.setattr(cli.tempfile, "mkstemp", read_only)
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        cli.use_compilation_cache()
        assert jax.config.jax_compilation_cache_dir is None  # runs uncached
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"jaxusv: warning: compilation cache {cache} is not writable "
                                                   "(read-only file system)"), err


def test_reproduce_rewrite_refuses_a_damaged_cache_and_ignored_options(tmp_path, capsys):
    runs = tmp_path / "runs"
    runs.mkdir()
    for data in (b"", b"\x80\x04garbage", b"not a pickle", pickle.dumps([1, 2])):
        (runs / "tasks.pkl").write_bytes(data)
        code, err = _run(capsys, "reproduce", "--out", str(tmp_path), "--rewrite")
        _assert_refused(code, err, str(runs / "tasks.pkl"))
    code, err = _run(capsys, "reproduce", "--out", str(tmp_path), "--rewrite", "--seeds", "5")
    _assert_refused(code, err, "--rewrite: redraws the reports")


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
