"""Packaging: the example sweeps ship as package data and resolve by bare name after a
non-editable install; metadata and the self-contained model doc agree."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
import yaml

from jaxusv import examples
from jaxusv.config import ConfigError

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SWEEPS = sorted(p.stem for p in (ROOT / "sweeps").glob("*.toml"))


# -- the resolver, in the source checkout ---------------------------------------------

def test_bare_names_resolve_to_the_shipped_files():
    assert examples.names() == SWEEPS and "paper_waves" in SWEEPS
    for name in SWEEPS:
        for given in (name, f"{name}.toml"):
            got = examples.resolve(given)
            assert Path(got).read_bytes() == (ROOT / "sweeps" / f"{name}.toml").read_bytes()


def test_an_existing_file_wins_over_a_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper_waves.toml").write_text("[simulation]\nt_final = 1.0\n")
    assert examples.resolve("paper_waves.toml") == "paper_waves.toml"
    assert examples.resolve(str(ROOT / "sweeps" / "paper_calm.toml")) == str(ROOT / "sweeps" / "paper_calm.toml")
    assert examples.resolve("sweeps/missing.toml") == "sweeps/missing.toml"  # a path: load_config reports it


def test_an_unknown_bare_name_is_a_config_error_naming_it_and_listing_the_examples():
    with pytest.raises(ConfigError) as e:
        examples.resolve("paper_wave")
    assert e.value.key == "paper_wave"
    assert str(e.value).startswith("paper_wave: ") and "paper_waves" in str(e.value) and "\n" not in str(e.value)


def test_every_shipped_sweep_has_a_one_line_description():
    for name in SWEEPS:
        assert examples.description(ROOT / "sweeps" / f"{name}.toml"), name


# -- pyproject: what setuptools will package ------------------------------------------

def test_every_subpackage_and_the_sweeps_are_packaged():
    tool = PYPROJECT["tool"]["setuptools"]
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "jaxusv").rglob("__init__.py")}
    assert found <= set(tool["packages"]), f"add to [tool.setuptools] packages: {sorted(found - set(tool['packages']))}"
    assert tool["package-dir"]["jaxusv.sweeps"] == "sweeps"
    assert "*.toml" in PYPROJECT["tool"]["setuptools"]["package-data"]["jaxusv.sweeps"]


def test_license_and_citation_agree_with_the_metadata():
    project = PYPROJECT["project"]
    assert project["license"]["text"] == "MIT" and (ROOT / "LICENSE").read_text().startswith("MIT License")
    assert "License :: OSI Approved :: MIT License" in project["classifiers"]
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["version"] == project["version"] and cff["license"] == "MIT"
    (paper,) = cff["references"]
    assert paper["doi"] in (ROOT / "docs" / "MODEL.md").read_text()
    assert paper["doi"] in project["urls"]["Paper"]


def test_model_doc_is_self_contained_and_has_every_section_and_resolution():
    text = (ROOT / "docs" / "MODEL.md").read_text()
    assert not re.search(r"SPEC|shared/", text)
    for n in range(1, 11):
        assert re.search(rf"^## §{n} ", text, re.M), f"§{n}"
    for k in range(1, 16):
        assert re.search(rf"^### R{k} — ", text, re.M), f"R{k}"
    for name in ("paper_calm", "paper_waves"):
        assert not re.search(r"SPEC|shared/", (ROOT / "sweeps" / f"{name}.toml").read_text())


# -- a real, non-editable install, used from another directory -----------------------

@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A wheel built from a copy of the tree, unpacked into a fresh folder (no editable
    finder, no source tree on the path): what ``pip install <clone>`` gives."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "build")
    for name in ("jaxusv", "sweeps"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp / "dist"), str(src)], check=True, capture_output=True)
    (wheel,) = (tmp / "dist").glob("jaxusv-*.whl")
    site = tmp / "site"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    return wheel, site, tmp / "elsewhere"


def _run_installed(site: Path, cwd: Path, code: str) -> subprocess.CompletedProcess:
    cwd.mkdir(exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # -S: no site-packages, so the editable install of the checkout cannot shadow the wheel;
    # the dependencies come from this interpreter's site-packages, appended after the wheel.
    deps = [p for p in sys.path if p.endswith("site-packages")]
    prelude = f"import sys; sys.path[:0] = [{str(site)!r}]; sys.path += {deps!r}\n"
    return subprocess.run([sys.executable, "-S", "-c", prelude + code], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_the_wheel_ships_every_sweep(installed):
    wheel, _, _ = installed
    with zipfile.ZipFile(wheel) as z:
        shipped = sorted(Path(n).stem for n in z.namelist() if n.startswith("jaxusv/sweeps/") and n.endswith(".toml"))
    assert shipped == SWEEPS


def test_after_install_a_bare_name_resolves_and_jaxusv_sweeps_lists_them(installed):
    _, site, elsewhere = installed
    code = ("import jaxusv, jaxusv.examples as ex\n"
            "assert jaxusv.__file__.startswith(sys.path[0]), jaxusv.__file__\n"
            "print('RESOLVED', ex.resolve('paper_waves'))\n"
            "from jaxusv.cli import main\n"
            "sys.exit(main(['sweeps']))\n")
    run = _run_installed(site, elsewhere, code)
    assert run.returncode == 0, run.stderr
    resolved = Path(re.search(r"^RESOLVED (.+)$", run.stdout, re.M).group(1))
    assert resolved == site / "jaxusv" / "sweeps" / "paper_waves.toml"
    assert resolved.read_bytes() == (ROOT / "sweeps" / "paper_waves.toml").read_bytes()
    listed = [line.split()[0] for line in run.stdout.splitlines()[1:] if line and not line.startswith("(")]
    assert listed == SWEEPS


def test_load_config_takes_a_bare_name():
    from jaxusv.config import load_config

    assert load_config("paper_waves") == load_config(ROOT / "sweeps" / "paper_waves.toml")
