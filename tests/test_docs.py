"""The documentation site: its generated references agree with the code, and it builds strictly.

The config reference is generated from the config dataclasses (``docs/hooks/gen_reference.py``);
here it is compared with what the config *parser* accepts, read from the parser's own
unknown-key messages, so a key the parser takes but the reference misses (or the reverse)
fails.  The strict build fails on a broken link, a missing anchor, a page left out of the
navigation or an API name mkdocstrings cannot find.
"""
import importlib.util
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from jaxusv import ConfigError
from jaxusv.sections import load_config  # every section checked at load

ROOT = Path(__file__).resolve().parents[1]
HOOKS = ROOT / "docs" / "hooks"


def _module(name):
    spec = importlib.util.spec_from_file_location(f"docs_{name}", HOOKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ref = _module("gen_reference")

#: A base config every documented default must load against: [tuning] refuses the
#: continuous law without a lag, so tuning keys are checked in sampled mode.
BASE = {"tuning": {"controller.sampling": "sampled"}}


def _refused(changes) -> str:
    with pytest.raises(ConfigError) as e:
        load_config(None, changes)
    return str(e.value)


def _parser_sections() -> list:
    msg = _refused({"no_such_section.key": 1})
    return [s.strip() for s in msg.split("allowed sections:")[1].split(",")]


def _parser_keys(section: str) -> set:
    msg = _refused({f"{section}.no_such_key": 1})
    m = re.search(r"allowed keys in \[" + re.escape(section) + r"\]: (.*)$", msg)
    assert m, msg
    return {k.strip() for k in m.group(1).split(",")}


def _reference_keys(section: str) -> set:
    from jaxusv.model.vessel import COEFFICIENTS

    keys = {e.key for e in ref.config_entries() if e.section == section}
    if "<coefficient>" in keys:  # one row stands for every vessel coefficient
        keys = (keys - {"<coefficient>"}) | set(COEFFICIENTS)
    return keys


def test_config_reference_has_every_section_the_parser_accepts():
    assert sorted(_parser_sections()) == sorted(ref.sections())


@pytest.mark.parametrize("section", sorted(ref.sections()))
def test_config_reference_has_exactly_the_keys_the_parser_accepts(section):
    assert _reference_keys(section) == _parser_keys(section)


def test_every_reference_entry_has_a_type_a_default_and_a_meaning():
    entries = ref.config_entries()
    assert ref.missing_help() == []
    for e in entries:
        assert e.type and e.default and len(e.meaning) > 10, e


@pytest.mark.parametrize("entry", [e for e in ref.config_entries() if e.default not in ("unset", "the preset's")],
                         ids=lambda e: f"{e.section}.{e.key}")
def test_every_documented_default_is_accepted_and_changes_nothing(entry):
    """The default as the reference writes it, read back as TOML, loads and equals the
    value the section has when the key is left out."""
    value = tomllib.loads(f"v = {entry.default}")["v"]
    base = BASE.get(entry.section, {})
    explicit = load_config(None, {**base, f"{entry.section}.{entry.key}": value}).to_dict()[entry.section]
    implicit = load_config(None, base).to_dict().get(entry.section)
    if implicit is None:  # [montecarlo] and [tuning] exist only when written: their defaults
        implicit = ref.sections()[entry.section]().to_dict()
    assert explicit == implicit


def test_cli_reference_has_every_subcommand_and_option():
    text = ref.cli_markdown()
    top = ref.parser()
    for name, _, sub in ref._subparsers(top):
        assert f"### `jaxusv {name}`" in text
        for action in sub._actions:
            for option in action.option_strings:
                if option not in ("-h", "--help"):
                    assert f"`{option}" in text, (name, option)


def test_site_builds_strictly(tmp_path):
    """``mkdocs build --strict``: warnings (broken links and anchors, missing API names) fail."""
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
                         cwd=ROOT, env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    config_page = (site / "reference" / "config" / "index.html").read_text()
    for e in ref.config_entries():
        assert f"{e.section}.{e.key}".replace("<", "&lt;").replace(">", "&gt;") in config_page, e
    for name in ("01_paper_reproduction", "02_monte_carlo", "03_gain_tuning"):
        assert (site / "examples" / name / "index.html").is_file()
    assert "jaxusv.simulate" in (site / "reference" / "api" / "index.html").read_text()


def test_readme_is_short_and_its_links_resolve():
    text = (ROOT / "README.md").read_text()
    assert len(text.encode()) <= 8192
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if not re.match(r"[a-z]+:", target):
            assert (ROOT / target).exists(), target


def test_ci_runs_the_readme_test_command_verbatim():
    readme = (ROOT / "README.md").read_text()
    command = readme.split("# 2. run the tests", 1)[1].split("\n", 2)[1].strip()
    assert command.startswith("pip install") and "pytest" in command, command
    assert command in (ROOT / ".ci" / "run").read_text().splitlines()
