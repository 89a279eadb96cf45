"""Shared fixtures.  JIT compilation dominates small tests: tests reuse a few
Settings so ``jaxusv.sim.simulate.run_one``'s cache serves them (Settings hash by value)."""
import atexit
import os
import shutil
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")
# One persistent compilation cache per test session, not the user's: the process that starts
# first (pytest, or xdist's controller) makes it, and the xdist workers and the command-line
# runs in subprocesses inherit it through the environment, so a kernel compiled once in the
# session is loaded, not compiled, everywhere else.
if "JAXUSV_COMPILATION_CACHE" not in os.environ:
    os.environ["JAXUSV_COMPILATION_CACHE"] = tempfile.mkdtemp(prefix="jaxusv-test-cache-")
    atexit.register(shutil.rmtree, os.environ["JAXUSV_COMPILATION_CACHE"], ignore_errors=True)

from jaxusv import xla_flags  # noqa: E402

xla_flags.apply()  # what the command line sets, before JAX starts its backend

import jax  # noqa: E402

from jaxusv.cli import cache_dir  # noqa: E402

jax.config.update("jax_enable_x64", True)
CACHE = cache_dir()  # the command line's reading of $JAXUSV_COMPILATION_CACHE ("off": None)
if CACHE is not None:  # the test processes use it too, for every kernel however quick to compile
    jax.config.update("jax_compilation_cache_dir", str(CACHE))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

import pytest  # noqa: E402

import jaxusv  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SWEEPS = os.path.join(ROOT, "sweeps")

#: A short horizon most physics tests share (one compilation per law/mode), with fixed-step
#: RK4: the default integrator "auto" is adaptive in continuous mode (tests/test_adaptive.py).
SHORT = {"simulation.t_final": 2.0, "simulation.record_every": 10, "simulation.integrator": "rk4"}


@pytest.fixture(scope="session")
def paper_waves_path():
    return os.path.join(SWEEPS, "paper_waves.toml")


#: The modules that compile the most, dealt out first by the xdist workers (the tests dealt
#: out last decide when the run ends).
HEAVY_FIRST = ("test_user_law", "test_tuning", "test_notebooks", "test_gradients")


def pytest_collection_modifyitems(config, items):
    """With pytest-xdist (``--dist loadgroup``, in pyproject.toml), the tests that read one of
    their module's module- or session-scoped fixtures (a run or a build they all inspect) go
    to one worker, so the fixture is made once; every other test is dealt out on its own,
    those of :data:`HEAVY_FIRST` first."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    if os.environ.get("PYTEST_XDIST_WORKER"):  # every worker collects the same order
        rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
        items.sort(key=lambda it: rank.get(getattr(getattr(it, "module", None), "__name__", ""), len(rank)))
    for item in items:
        module = getattr(item, "module", None)
        defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
        if module is not None and any(d.scope != "function" and d.func.__module__ == module.__name__
                                      for name in item.fixturenames for d in defs.get(name, ())):
            item.add_marker(pytest.mark.xdist_group(module.__name__))
