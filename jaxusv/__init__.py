"""jaxusv: RC and NTTC region tracking of the CyberShip II USV, simulated with JAX.

Quick start::

    import jaxusv
    cfg = jaxusv.load_config("sweeps/paper_waves.toml", {"controller.law": "rc"})
    res = jaxusv.simulate(cfg)
    res.metrics["rms_tau"], res.record["eta"].shape

Importing jaxusv changes no JAX setting.  float64 (the default precision) needs JAX's
64-bit mode, and the rollout is fastest with one XLA CPU option; a notebook sets both
before its first JAX computation (the ``jaxusv`` command line does this itself)::

    import jaxusv.xla_flags; jaxusv.xla_flags.apply()   # optional: 2.5x faster on CPU
    import jax; jax.config.update("jax_enable_x64", True)
"""
__version__ = "0.1.0"

from .config import Config, ConfigError, load_config
from .laws import NTTC, RC
from .model.law import Law, LawContext
from .sim.integrators import RK4, Adaptive
from .sim.simulate import Result, simulate, trajectory_key

__all__ = ["Config", "ConfigError", "load_config", "simulate", "Result", "trajectory_key", "Law", "LawContext",
           "RC", "NTTC", "RK4", "Adaptive", "__version__"]
