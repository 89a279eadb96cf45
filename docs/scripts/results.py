"""Write the measured tables of ``docs/results/`` from runs, each stamped with where it came from.

Every table this script writes states the date (UTC), the commit (and whether the tree had
uncommitted changes), the machine (CPU model, core count, load average before and after), the
integration mode and convergence status of every column, and the exact commands that
produced it.  It rewrites only the part of a page between ``<!-- run: NAME -->`` and
``<!-- end run: NAME -->``, and saves the numbers it read as ``docs/results/data/NAME.json``.

    python docs/scripts/results.py table2 [--t-final 200] [--seeds 64] [--converged-seeds 0]
    python docs/scripts/results.py tuning RUN_DIR [RUN_DIR ...]   # directories of `jaxusv tune`
    python docs/scripts/results.py bench [--t-final 2] [--repeats 3] [--batches 256 1024]

Run it from the repository root; ``--work DIR`` keeps the run directories (default: a
temporary folder).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"
SWEEP = "sweeps/paper_waves.toml"
LAWS = ("rc", "nttc")
DOF = ("τu", "τv", "τr")


# -- provenance ---------------------------------------------------------------------------------

def _git(*args) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout.strip()


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load() -> str:
    try:
        return "{:.1f}".format(os.getloadavg()[0])
    except OSError:
        return "n/a"


class Stamp:
    """Where and when a table was measured."""

    def __init__(self):
        self.date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        self.commit = _git("rev-parse", "--short", "HEAD") or "unknown"
        # code that can change a result: everything but the documentation itself
        self.dirty = bool(_git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!docs", ":!README.md",
                               ":!CHANGELOG.md"))
        self.machine = f"{cpu_model()}, {os.cpu_count()} cores"
        self.load_start = load()
        self.load_end = None
        self.commands: list[str] = []
        self.started = datetime.datetime.now(datetime.timezone.utc)
        self.wall_s = None

    def finish(self):
        self.load_end = load()
        self.wall_s = (datetime.datetime.now(datetime.timezone.utc) - self.started).total_seconds()

    def markdown(self) -> str:
        tree = " with uncommitted changes to the code" if self.dirty else ""
        cmds = "\n".join(f"    {c}" for c in self.commands)
        return (f"Measured {self.date} at commit `{self.commit}`{tree}, on {self.machine} "
                f"(load average {self.load_start} at the start, {self.load_end} at the end; the machine "
                f"is shared, so wall times are noisy), in {self.wall_s:.0f} s. Commands:\n\n{cmds}\n")

    def as_dict(self) -> dict:
        return {"date": self.date, "commit": self.commit, "dirty": self.dirty, "machine": self.machine,
                "load_start": self.load_start, "load_end": self.load_end, "wall_s": self.wall_s,
                "commands": self.commands}


def run(stamp: Stamp, args: list[str]) -> None:
    """``python -m jaxusv ARGS`` from the repository root, recorded in ``stamp``."""
    stamp.commands.append("python -m jaxusv " + " ".join(shlex.quote(a) for a in args))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "jaxusv", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True)
    if done.returncode != 0:
        raise SystemExit(f"results: `jaxusv {' '.join(args)}` failed ({done.returncode}): "
                         f"{(done.stderr or done.stdout).strip().splitlines()[-1:]}")


def write_section(page: Path, name: str, text: str) -> None:
    """Replace the marked section ``name`` of ``page`` with ``text``."""
    begin, end = f"<!-- run: {name} -->", f"<!-- end run: {name} -->"
    body = page.read_text()
    if begin not in body or end not in body:
        raise SystemExit(f"results: {page} has no {begin} ... {end} section")
    head, rest = body.split(begin, 1)
    _, tail = rest.split(end, 1)
    page.write_text(f"{head}{begin}\n{text.strip()}\n{end}{tail}")


def save(name: str, stamp: Stamp, data: dict) -> None:
    out = RESULTS / "data" / f"{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"provenance": stamp.as_dict(), **data}, indent=1, allow_nan=False,
                              default=lambda x: None) + "\n")


def three(values, digits=3) -> str:
    return " / ".join(f"{v:.{digits}f}" for v in values)


# -- Table 2 ------------------------------------------------------------------------------------

#: column -> the --set changes that select its integration mode on the Table 2 scenario
MODES = {
    "converged": [],  # simulation.integrator = "auto": adaptive Dormand-Prince 5(4) for the continuous law
    "fixed step 5 ms": ["simulation.integrator=rk4"],
    "sampled 200 Hz": ["controller.sampling=sampled", "controller.period=0.005"],
}


def _sets(changes: list[str]) -> list[str]:
    return [a for c in changes for a in ("--set", c)]


def _mode_label(summary_mode: dict, convergence: dict) -> str:
    integ = summary_mode.get("integrator") or convergence.get("integrator")
    return f"{summary_mode.get('sampling')}, {integ}, dt = {summary_mode.get('dt'):g} s: **{convergence.get('status')}**"


def table2(args) -> None:
    from jaxusv.paper.scenarios import PAPER_TABLE2

    stamp = Stamp()
    work = Path(args.work or tempfile.mkdtemp(prefix="jaxusv-table2-"))
    horizon = ["simulation.t_final=" + repr(float(args.t_final))]
    columns, data = [], {"t_final": args.t_final, "columns": {}}
    for name, changes in MODES.items():
        seed0 = {}
        for law in LAWS:
            out = work / f"{name.split()[0]}-{law}"
            run(stamp, ["simulate", SWEEP, "--out", str(out), "--force", "--quiet",
                        *_sets(horizon + changes + [f"controller.law={law}"])])
            s = json.loads((out / "summary.json").read_text())
            seed0[law] = {"rms_tau": s["trajectories"][0]["rms_tau"], "mode": s["mode"],
                          "convergence": s["convergence"], "provenance": s["provenance"]}
        label = _mode_label(seed0["nttc"]["mode"], seed0["nttc"]["convergence"])
        columns.append((f"{name}, seed 0", label, {law: three(seed0[law]["rms_tau"]) for law in LAWS}))
        data["columns"][f"{name}, seed 0"] = seed0
        n = args.converged_seeds if name == "converged" else args.seeds
        if n:
            out = work / f"{name.split()[0]}-mc"
            run(stamp, ["montecarlo", SWEEP, "--out", str(out), "--force",
                        *_sets(horizon + changes + [f"montecarlo.seeds={n}", 'montecarlo.laws=["rc","nttc"]'])])
            s = json.loads((out / "summary.json").read_text())
            cells, groups = {}, {}
            for g in s["groups"]:
                m = g["metrics"]["rms_tau"]
                half = [(hi - lo) / 2 for lo, hi in zip(m["ci95_low"], m["ci95_high"])]
                cells[g["law"]] = f"{three(m['mean'])} (± {max(half):.3f})"
                groups[g["law"]] = {"mean": m["mean"], "ci95_low": m["ci95_low"], "ci95_high": m["ci95_high"],
                                    "n": g["n"], "n_diverged": g["n_diverged"]}
            conv = s["convergence"]["nttc"] if "nttc" in s["convergence"] else s["convergence"]
            label = _mode_label(s["mode"] | {"integrator": conv.get("integrator")}, conv)
            columns.append((f"{name}, Monte Carlo n = {n}", label, cells))
            data["columns"][f"{name}, Monte Carlo n = {n}"] = {"groups": groups, "mode": s["mode"],
                                                               "convergence": s["convergence"]}
    stamp.finish()
    device = data["columns"][next(iter(data["columns"]))]
    device = device["nttc"]["provenance"] if "nttc" in device else {}
    lines = [f"RMS {' / '.join(DOF)} (N, N, N m), waves, straight line, {args.t_final:g} s.", ""]
    lines += ["| | paper | " + " | ".join(c[0] for c in columns) + " |",
              "|---|---|" + "---|" * len(columns),
              "| integration | as printed | " + " | ".join(c[1] for c in columns) + " |"]
    for law in LAWS:
        lines.append(f"| {law.upper()} | {three(PAPER_TABLE2[law], 2)} | " + " | ".join(c[2][law] for c in columns) + " |")
    lines += ["", "Monte Carlo cells are means with the largest 95 % CI half-width of the three. "
              f"JAX {device.get('jax', '?')} on {device.get('device', '?')} "
              f"({device.get('n_devices', '?')} devices).", "", stamp.markdown()]
    if args.t_final != 200.0:
        lines.insert(0, f"!!! warning \"Short run\"\n    {args.t_final:g} s instead of the paper's 200 s: these "
                        "numbers show the pipeline, not the paper's scenario.\n")
    write_section(RESULTS / "table2.md", "table2", "\n".join(lines))
    save("table2", stamp, data)
    print(f"results: wrote {RESULTS / 'table2.md'} ({stamp.wall_s:.0f} s)")


# -- tuning -------------------------------------------------------------------------------------

def _pct(p) -> str:
    """A paired difference of ``evaluation.paired`` ({"pct", "pct_ci95"}) as '−12.3 % [−14.0, −10.6]'."""
    if not isinstance(p, dict) or p.get("pct") is None:
        return "n/a"
    f = lambda x: f"{x:+.1f}".replace("-", "−")
    lo, hi = p["pct_ci95"]
    return f"{f(p['pct'])} % [{f(lo)}, {f(hi)}]"


def tuning(args) -> None:
    stamp = Stamp()
    rows, data = [], {}
    for run_dir in map(Path, args.runs):
        s = json.loads((run_dir / "summary.json").read_text())
        cfg, m = s["config"], s["mode"]
        tun = cfg.get("tuning", {})
        stamp.commands.append(f"jaxusv tune ... --out {run_dir.name}  (config in {run_dir.name}/summary.json)")
        mode = m["sampling"] + (f" {1 / m['period']:g} Hz" if m.get("period") else "")
        if any(m.get("lag") or []):
            mode += f", lag T = {m['lag']} s"
        conv = s.get("convergence", {}).get("status") or (
            "not checked by the run (a physical mode: see step-size convergence)")
        held = s.get("held_out") or {}
        paired = held.get("paired", {})
        summ = held.get("summary", {})
        rows.append([
            run_dir.name, m["law"], m["gradient"] + " (" + ", ".join(f"{k} {v}" for k, v in m["estimators"].items()) + ")",
            f"{s['iterations']} × {tun.get('seeds_per_iteration')}, {m['horizon']:g} s",
            f"{held.get('n', 0)} × {held.get('horizon', 0):g} s",
            f"{mode}, RK4 at {m['dt'] * 1e3:g} ms: {conv}",
            s.get("status", "?"),
            _pct(paired.get("tuned", {}).get("cost")),
            _pct(paired.get("random_search", {}).get("cost")),
            " / ".join(f"{summ[k]['in_region_fraction_after_entry']:.2f}" if k in summ else "n/a"
                       for k in ("initial", "tuned")),
        ])
        data[run_dir.name] = {k: s.get(k) for k in ("status", "mode", "iterations", "rollouts", "initial_gains",
                                                    "tuned_gains", "timing", "config")}
        data[run_dir.name]["held_out"] = {"n": held.get("n"), "horizon": held.get("horizon"), "summary": summ,
                                          "paired": paired}
    stamp.finish()
    lines = ["| run | law | gradient mode (estimators used) | training: iterations × samples, horizon | held-out | "
             "integration | status | held-out cost, tuned vs initial | random search vs initial | "
             "in-region after entry, initial / tuned |", "|---|---|---|---|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    lines += ["", "Costs are paired relative differences over the held-out trajectories, with 95 % CIs; "
              "\"initial\" is the configured gains.", "", stamp.markdown()]
    write_section(RESULTS / "tuning.md", "tuning", "\n".join(lines))
    save("tuning", stamp, {"runs": data})
    print(f"results: wrote {RESULTS / 'tuning.md'}")


# -- benchmarks ---------------------------------------------------------------------------------

def bench(args) -> None:
    stamp = Stamp()
    work = Path(args.work or tempfile.mkdtemp(prefix="jaxusv-bench-"))
    out = work / "bench.json"
    opts = ["--batch", *map(str, args.batches), "--t-final", repr(float(args.t_final)), "--repeats", str(args.repeats),
            "--no-grad", "--no-roofline", "--quiet", "--json", str(out)]
    stamp.commands.append("python -m benchmarks " + " ".join(shlex.quote(o) for o in opts[:-2]) + " --json FILE")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "benchmarks", *opts], cwd=ROOT, env=env, capture_output=True,
                          text=True)
    if done.returncode != 0:
        raise SystemExit(f"results: the benchmark failed ({done.returncode}): {done.stderr.strip()[-400:]}")
    stamp.finish()
    b = json.loads(out.read_text())
    sc = b.get("scenario", {})
    lines = [f"Table 2 workload ({sc.get('law', '?')}, {sc.get('sampling', '?')}, waves, dt = {sc.get('dt', 0):g} s), "
             f"timed over {args.t_final:g} s, median of {args.repeats}, compile excluded. Integration: fixed-step "
             "RK4, the kernel the peers share; its input metrics are **not converged** in continuous mode, "
             "which a throughput figure does not need.", "",
             "| batch | JAX steps/s | Numba steps/s | JAX/Numba | JAX/NumPy | JAX compile s |", "|---|---|---|---|---|---|"]
    for r in b.get("rows", []):
        j, n = r.get("jax", {}), r.get("numba", {})
        lines.append(f"| {r.get('batch')} | {_fmt(j.get('steps_per_s'))} | {_fmt(n.get('steps_per_s'))} | "
                     f"{_fmt(r.get('jax_over_numba'))} | {_fmt(r.get('jax_over_numpy'))} | {_fmt(j.get('compile_s'))} |")
    lines += ["", '??? note "The benchmark\'s own report"', "    ```text",
              *("    " + line for line in done.stdout.strip().splitlines()), "    ```", "", stamp.markdown()]
    write_section(RESULTS / "benchmarks.md", "bench", "\n".join(lines))
    save("bench", stamp, {"benchmark": b})
    print(f"results: wrote {RESULTS / 'benchmarks.md'}")


def _fmt(x) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        return f"{x:.3g}" if abs(x) < 1e4 else f"{x:.3g}".replace("e+0", "e").replace("e+", "e")
    return str(x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="results.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", help="keep the run directories here")
    sub = ap.add_subparsers(dest="table", required=True)
    p = sub.add_parser("table2", help="Table 2: seed 0 in each integration mode, Monte Carlo means")
    p.add_argument("--t-final", type=float, default=200.0)
    p.add_argument("--seeds", type=int, default=64, help="Monte Carlo seeds of the fixed-step and sampled columns")
    p.add_argument("--converged-seeds", type=int, default=0, help="Monte Carlo seeds of the converged column")
    p.set_defaults(fn=table2)
    p = sub.add_parser("tuning", help="the held-out table of `jaxusv tune` run directories")
    p.add_argument("runs", nargs="+")
    p.set_defaults(fn=tuning)
    p = sub.add_parser("bench", help="throughput against the NumPy and Numba peers")
    p.add_argument("--t-final", type=float, default=2.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batches", type=int, nargs="+", default=[256, 1024])
    p.set_defaults(fn=bench)
    args = ap.parse_args(argv)
    args.fn(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
