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


def test_an_application_section_loaded_without_its_class_is_checked_by_its_package():
    """jaxusv.load_config keeps [montecarlo] / [tuning] as written; the package that runs them checks them,
    with the message a load with every section gives."""
    import jaxusv
    from jaxusv import ConfigError, montecarlo, sections, tuning

    raw = {"simulation": {"t_final": 1.0}, "montecarlo": {"seeds": 0}, "tuning": {"bogus": 1}}
    cfg = jaxusv.load_config(raw)
    assert cfg.pending == ("montecarlo", "tuning") and cfg.extra == {}
    for check, culprit in ((montecarlo.make_plan, "montecarlo.seeds: must be >= 1"),
                           (tuning.section, "tuning.bogus: unknown key"),
                           (sections.load_config, "montecarlo.seeds: must be >= 1")):
        with pytest.raises(ConfigError) as e:
            check(raw if check is sections.load_config else cfg)
        assert str(e.value).startswith(culprit), str(e.value)


def test_an_unknown_section_is_refused_naming_it():
    import jaxusv
    from jaxusv import ConfigError

    for source in ({"montecarl": {"seeds": 2}}, {"tunning": {}}):
        with pytest.raises(ConfigError) as e:
            jaxusv.load_config(source)
        name = next(iter(source))
        assert str(e.value).startswith(f"[{name}]: unknown section; allowed sections: ") and "montecarlo, tuning" in str(e.value)


def test_a_long_error_line_keeps_its_head_and_its_remedy():
    """The command line cuts a long message in the middle, so the culprit (head) and the
    remedy (tail) both survive."""
    from jaxusv.cli import _one_line

    message = "out.lock: a lock file without a pid " + "x" * 600 + " remove it: rm /some/long/path/out.lock"
    line = _one_line(message)
    assert line.startswith("out.lock: a lock file without a pid")
    assert line.endswith("remove it: rm /some/long/path/out.lock")
    assert f"({len(message)} characters)" in line and len(line) < 460
    assert _one_line("short\n  message") == "short message"
