"""Write the measured tables of ``docs/results/`` from runs, each stamped with where it came from.

Every table this script writes states the date (UTC), the commit (and whether the tree had
uncommitted changes), the machine (CPU model, core count, load average before and after), the
integration mode and convergence status of every column, and the exact commands that
produced it.  It rewrites only the part of a page between ``<!-- run: NAME -->`` and
``<!-- end run: NAME -->``, and saves the numbers it read as ``docs/results/data/NAME.json``.

    python docs/scripts/results.py table2 [--t-final 200] [--seeds 64] [--converged-seeds 0]
    python docs/scripts/results.py tuning [--sweeps SWEEP ...] [--set tuning.iterations=5 ...]
    python docs/scripts/results.py bench [--t-final 2] [--repeats 3] [--batches 256 1024]
    python docs/scripts/results.py render table2|tuning|bench     # re-render from the saved data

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
    """Where and when a table was measured (saved with its numbers, so a page can be re-rendered)."""

    def __init__(self, work: Path | None = None):
        self.date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        self.commit = _git("rev-parse", "--short", "HEAD") or "unknown"
        self.uncommitted = _git("diff", "--name-only", "HEAD").splitlines()  # tracked files that differ
        self.machine = f"{cpu_model()}, {os.cpu_count()} cores"
        self.load_start = load()
        self.load_end = None
        self.commands: list[str] = []
        self.work = str(work) if work else None
        self.started = datetime.datetime.now(datetime.timezone.utc)
        self.wall_s = None

    def finish(self):
        self.load_end = load()
        self.wall_s = (datetime.datetime.now(datetime.timezone.utc) - self.started).total_seconds()

    def command(self, text: str) -> None:
        self.commands.append(text.replace(self.work, "$WORK") if self.work else text)

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("date", "commit", "uncommitted", "machine", "load_start", "load_end",
                                              "wall_s", "commands")}


def stamp_markdown(p: dict) -> str:
    """The provenance paragraph of a table, from :meth:`Stamp.as_dict`."""
    changed = p.get("uncommitted") or []
    tree = ""
    if changed:
        shown = ", ".join(f"`{c}`" for c in changed[:6]) + (", ..." if len(changed) > 6 else "")
        tree = f" with uncommitted changes to {shown}"
    cmds = "\n".join(f"    {c}" for c in p["commands"])
    return (f"Measured {p['date']} at commit `{p['commit']}`{tree}, on {p['machine']} (load average "
            f"{p['load_start']} at the start, {p['load_end']} at the end: the machine is shared, so wall times are "
            f"noisy), in {p['wall_s']:.0f} s. Commands (`$WORK` is a scratch directory):\n\n{cmds}\n")


def run(stamp: Stamp, args: list[str]) -> None:
    """``python -m jaxusv ARGS`` from the repository root, recorded in ``stamp``."""
    stamp.command("python -m jaxusv " + " ".join(shlex.quote(a) for a in args))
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


def save(name: str, stamp: Stamp, data: dict) -> dict:
    """Write ``docs/results/data/NAME.json``: the numbers a table shows and their provenance."""
    out = RESULTS / "data" / f"{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    data = {"provenance": stamp.as_dict(), **data}
    out.write_text(json.dumps(data, indent=1, allow_nan=False, default=lambda x: None) + "\n")
    return data


def saved(name: str) -> dict:
    return json.loads((RESULTS / "data" / f"{name}.json").read_text())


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
    stamp = Stamp(args.work)
    work = Path(args.work or tempfile.mkdtemp(prefix="jaxusv-table2-"))
    work.mkdir(parents=True, exist_ok=True)
    stamp.work = str(work)
    horizon = ["simulation.t_final=" + repr(float(args.t_final))]
    data = {"t_final": args.t_final, "columns": {}}
    for name, changes in MODES.items():
        seed0 = {}
        for law in LAWS:
            out = work / f"{name.split()[0]}-{law}"
            run(stamp, ["simulate", SWEEP, "--out", str(out), "--force", "--quiet",
                        *_sets(horizon + changes + [f"controller.law={law}"])])
            s = json.loads((out / "summary.json").read_text())
            seed0[law] = {"rms_tau": s["trajectories"][0]["rms_tau"], "mode": s["mode"],
                          "convergence": s["convergence"], "provenance": s["provenance"]}
        data["columns"][f"{name}, seed 0"] = seed0
        n = args.converged_seeds if name == "converged" else args.seeds
        if n:
            out = work / f"{name.split()[0]}-mc"
            run(stamp, ["montecarlo", SWEEP, "--out", str(out), "--force",
                        *_sets(horizon + changes + [f"montecarlo.seeds={n}", 'montecarlo.laws=["rc","nttc"]'])])
            s = json.loads((out / "summary.json").read_text())
            groups = {g["law"]: {"mean": g["metrics"]["rms_tau"]["mean"], "ci95_low": g["metrics"]["rms_tau"]["ci95_low"],
                                 "ci95_high": g["metrics"]["rms_tau"]["ci95_high"], "n": g["n"],
                                 "n_diverged": g["n_diverged"]} for g in s["groups"]}
            data["columns"][f"{name}, Monte Carlo n = {n}"] = {"groups": groups, "mode": s["mode"],
                                                               "convergence": s["convergence"]}
    stamp.finish()
    render_table2(save("table2", stamp, data))


def render_table2(data: dict) -> None:
    """The Table 2 section of ``docs/results/table2.md`` from its saved data."""
    from jaxusv.paper.scenarios import PAPER_TABLE2

    columns, device = [], {}
    for name, col in data["columns"].items():
        if "groups" in col:  # a Monte Carlo column
            cells = {}
            for law, g in col["groups"].items():
                half = max((hi - lo) / 2 for lo, hi in zip(g["ci95_low"], g["ci95_high"]))
                cells[law] = f"{three(g['mean'])} (± {half:.3f})"
            conv = col["convergence"].get("nttc", col["convergence"])
            label = _mode_label({**col["mode"], "integrator": conv.get("integrator")}, conv)
        else:
            cells = {law: three(col[law]["rms_tau"]) for law in LAWS}
            label = _mode_label(col["nttc"]["mode"], col["nttc"]["convergence"])
            device = device or col["nttc"]["provenance"]
        columns.append((name, label, cells))
    t_final = data["t_final"]
    lines = [f"RMS {' / '.join(DOF)} (N, N, N m), waves, straight line, {t_final:g} s.", ""]
    if t_final != 200.0:
        lines = [f"!!! warning \"Short run\"\n    {t_final:g} s instead of the paper's 200 s: these numbers show "
                 "the pipeline, not the paper's scenario.", ""] + lines
    lines += ["| | paper | " + " | ".join(c[0] for c in columns) + " |",
              "|---|---|" + "---|" * len(columns),
              "| integration | as printed | " + " | ".join(c[1] for c in columns) + " |"]
    for law in LAWS:
        lines.append(f"| {law.upper()} | {three(PAPER_TABLE2[law], 2)} | "
                     + " | ".join(c[2].get(law, "n/a") for c in columns) + " |")
    lines += ["", "Monte Carlo cells are means over wave seeds 0 … n−1 with the largest 95 % CI half-width of the "
              "three. *converged*: the adaptive integrator finished every hold interval within its tolerances; "
              "*not converged*: fixed 5 ms steps cannot follow the continuous law's fast mode, so the input metrics "
              "are the step's; *not checked*: the sampled law, whose run does not check convergence (halving dt "
              "moves its Monte Carlo means by less than their CIs: [step-size convergence](convergence.md)). "
              f"JAX {device.get('jax', '?')} on {device.get('device', '?')} ({device.get('n_devices', '?')} devices).",
              "", stamp_markdown(data["provenance"])]
    write_section(RESULTS / "table2.md", "table2", "\n".join(lines))
    print(f"results: wrote {RESULTS / 'table2.md'}")


def render(args) -> None:
    """Re-render a page's section from its saved data (after a change of layout, not of numbers)."""
    {"table2": render_table2, "tuning": render_tuning, "bench": render_bench}[args.name](saved(args.name))


# -- tuning -------------------------------------------------------------------------------------

def _pct(p) -> str:
    """A paired difference of ``evaluation.paired`` ({"pct", "pct_ci95"}) as '−12.3 % [−14.0, −10.6]'."""
    if not isinstance(p, dict) or p.get("pct") is None:
        return "n/a"
    f = lambda x: f"{x:+.1f}".replace("-", "−")
    lo, hi = p["pct_ci95"]
    return f"{f(p['pct'])} % [{f(lo)}, {f(hi)}]"


def tuning(args) -> None:
    stamp = Stamp(args.work)
    work = Path(args.work or tempfile.mkdtemp(prefix="jaxusv-tuning-"))
    work.mkdir(parents=True, exist_ok=True)
    stamp.work = str(work)
    runs = {}
    for sweep in args.sweeps:
        out = work / Path(sweep).stem
        run(stamp, ["tune", sweep, "--out", str(out), "--force", *_sets(args.changes)])
        s = json.loads((out / "summary.json").read_text())
        held = s.get("held_out") or {}
        runs[Path(sweep).stem] = {
            **{k: s.get(k) for k in ("status", "mode", "iterations", "rollouts", "initial_gains", "tuned_gains",
                                     "timing", "convergence")},
            "tuning": s["config"].get("tuning", {}),
            "held_out": {"n": held.get("n"), "horizon": held.get("horizon"), "summary": held.get("summary", {}),
                         "paired": held.get("paired", {})}}
    stamp.finish()
    render_tuning(save("tuning", stamp, {"runs": runs}))


def render_tuning(data: dict) -> None:
    """The tuning section of ``docs/results/tuning.md``: one column per sweep."""
    fields = {}
    for name, r in data["runs"].items():
        m, tun, held = r["mode"], r["tuning"], r["held_out"]
        mode = m["sampling"] + (f" {1 / m['period']:g} Hz" if m.get("period") else "")
        if any(m.get("lag") or []):
            mode += f", lag T = {m['lag']} s"
        conv = (r.get("convergence") or {}).get("status") or "not checked"
        summ, paired = held.get("summary", {}), held.get("paired", {})
        fields[f"`{name}`"] = {
            "law": m["law"].upper(),
            "gradient mode (estimators used)": m["gradient"] + " (" + ", ".join(
                f"{k} {v}" for k, v in m["estimators"].items()) + ")",
            "training: iterations × samples, horizon": f"{r['iterations']} × {tun.get('seeds_per_iteration')}, "
                                                      f"{m['horizon']:g} s",
            "held-out trajectories × horizon": f"{held.get('n') or 0} × {held.get('horizon') or 0:g} s",
            "integration": f"{mode}, RK4 at {m['dt'] * 1e3:g} ms: **{conv}**",
            "status": r.get("status", "?"),
            "held-out cost, tuned vs initial": _pct(paired.get("tuned", {}).get("cost")),
            "held-out cost, random search vs initial": _pct(paired.get("random_search", {}).get("cost")),
            "in-region fraction after entry, initial / tuned": " / ".join(
                _num(summ.get(k, {}).get("in_region_fraction_after_entry")) for k in ("initial", "tuned")),
            "entered the region, initial / tuned": " / ".join(
                f"{summ[k]['entered']} of {held.get('n')}" if k in summ else "n/a" for k in ("initial", "tuned")),
        }
    names = list(fields)
    changed = sorted({c for cmd in data["provenance"]["commands"] for c in shlex.split(cmd)[1:]
                      if "=" in c and c.startswith("tuning.")})
    lines = []
    if changed:
        lines += ['!!! warning "Shortened run"', "    The sweeps ran with " + ", ".join(f"`{c}`" for c in changed)
                  + ", not their own settings: these numbers show the pipeline at a size this machine affords, "
                  "not the tuning result of the full sweeps (that one is below, archived).", ""]
    lines += ["| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for row in fields[names[0]]:
        lines.append(f"| {row} | " + " | ".join(fields[n][row] for n in names) + " |")
    lines += ["", "Costs are paired relative differences over the held-out trajectories with 95 % CIs; *initial* is "
              "the sweep's configured gains; n/a: no trajectory entered the region. *not checked*: the sampled "
              "law, whose run does not check convergence (halving dt moves its Monte Carlo means by less than "
              "their CIs: [step-size convergence](convergence.md)).", "", stamp_markdown(data["provenance"])]
    write_section(RESULTS / "tuning.md", "tuning", "\n".join(lines))
    print(f"results: wrote {RESULTS / 'tuning.md'}")


# -- benchmarks ---------------------------------------------------------------------------------

def bench(args) -> None:
    stamp = Stamp(args.work)
    work = Path(args.work or tempfile.mkdtemp(prefix="jaxusv-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    stamp.work = str(work)
    out = work / "bench.json"
    opts = ["--batch", *map(str, args.batches), "--t-final", repr(float(args.t_final)), "--repeats", str(args.repeats),
            "--no-grad", "--no-roofline", "--quiet", "--json", str(out)]
    stamp.command("python -m benchmarks " + " ".join(shlex.quote(o) for o in opts))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "benchmarks", *opts], cwd=ROOT, env=env, capture_output=True,
                          text=True)
    if done.returncode != 0:
        raise SystemExit(f"results: the benchmark failed ({done.returncode}): {done.stderr.strip()[-400:]}")
    stamp.finish()
    render_bench(save("bench", stamp, {"t_final": args.t_final, "repeats": args.repeats,
                                       "benchmark": json.loads(out.read_text()), "report": done.stdout.strip()}))


def render_bench(data: dict) -> None:
    b = data["benchmark"]
    sc = b.get("scenario", {})
    lines = [f"Table 2 workload ({sc.get('law', '?')}, {sc.get('sampling', '?')}, waves, dt = {sc.get('dt', 0):g} s), "
             f"timed over {data['t_final']:g} s, median of {data['repeats']}, compile excluded. Integration: "
             "fixed-step RK4, the kernel the peers share; in continuous mode its input metrics are **not "
             "converged**, which a throughput figure does not need.", "",
             "| batch | JAX steps/s | Numba steps/s | JAX/Numba | JAX/NumPy | JAX compile s |", "|---|---|---|---|---|---|"]
    for r in b.get("rows", []):
        j, n = r.get("jax", {}), r.get("numba", {})
        lines.append(f"| {r.get('batch')} | {_fmt(j.get('steps_per_s'))} | {_fmt(n.get('steps_per_s'))} | "
                     f"{_fmt(r.get('jax_over_numba'))} | {_fmt(r.get('jax_over_numpy'))} | {_fmt(j.get('compile_s'))} |")
    lines += ["", '??? note "The benchmark\'s own report"', "    ```text",
              *("    " + line for line in data["report"].splitlines()), "    ```", "", stamp_markdown(data["provenance"])]
    write_section(RESULTS / "benchmarks.md", "bench", "\n".join(lines))
    print(f"results: wrote {RESULTS / 'benchmarks.md'}")


def _num(x, digits=2) -> str:
    """A number, or "n/a" for a missing or NaN one (JSON writes NaN as null)."""
    return "n/a" if x is None or x != x else f"{x:.{digits}f}"


def _fmt(x) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        return f"{x:.3g}".replace("e+0", "e").replace("e+", "e")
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
    p = sub.add_parser("tuning", help="held-out results of `jaxusv tune` on the tuning sweeps")
    p.add_argument("--sweeps", nargs="+", default=["sweeps/tune_nttc_waves.toml", "sweeps/tune_rc_waves.toml"])
    p.add_argument("--set", dest="changes", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="a change applied to every sweep (repeatable), e.g. tuning.iterations=5")
    p.set_defaults(fn=tuning)
    p = sub.add_parser("bench", help="throughput against the NumPy and Numba peers")
    p.add_argument("--t-final", type=float, default=2.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batches", type=int, nargs="+", default=[256, 1024])
    p.set_defaults(fn=bench)
    p = sub.add_parser("render", help="re-render a page's section from docs/results/data/NAME.json")
    p.add_argument("name", choices=("table2", "tuning", "bench"))
    p.set_defaults(fn=render)
    args = ap.parse_args(argv)
    args.fn(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
