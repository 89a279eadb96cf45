"""The import edges of the package point one way: what importing a layer loads.

Each check imports in a fresh interpreter (``sys.modules`` of this process holds whatever the
other tests imported) and lists the modules of the layers above it that came along."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

#: The layers above the config: the application packages, the command line, and the repository's harness.
ABOVE_CONFIG = ("jaxusv.montecarlo", "jaxusv.tuning", "jaxusv.paper", "jaxusv.cli", "benchmarks")


def loaded(statement: str, prefixes) -> list:
    """The modules named by ``prefixes`` (or inside them) that ``statement`` loads in a fresh interpreter."""
    code = (f"import sys, json\n{statement}\nprefixes = {tuple(prefixes)!r}\n"
            "print(json.dumps(sorted(m for m in sys.modules if any(m == p or m.startswith(p + '.') for p in prefixes))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.parametrize("statement", ["import jaxusv", "import jaxusv.config", "import jaxusv.examples"])
def test_the_config_layer_loads_no_application_package(statement):
    assert loaded(statement, ABOVE_CONFIG) == []


def test_the_installed_package_never_imports_the_benchmark_harness():
    statement = "import jaxusv, jaxusv.cli, jaxusv.montecarlo, jaxusv.tuning, jaxusv.paper, jaxusv.plots"
    assert loaded(statement, ("benchmarks",)) == []
