"""Shared fixtures.  JIT compilation dominates small tests: tests reuse a few
Settings so ``jaxusv.sim.simulate.run_one``'s cache serves them (Settings hash by value)."""
import os
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")
# command-line runs in subprocesses share compiled kernels within a test session, not with the user's cache
os.environ.setdefault("JAXUSV_COMPILATION_CACHE", tempfile.mkdtemp(prefix="jaxusv-test-cache-"))

from jaxusv import xla_flags  # noqa: E402

xla_flags.apply()  # what the command line sets, before JAX starts its backend

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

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
