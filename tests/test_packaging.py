"""Packaging facts a fresh install relies on."""

import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def listed_packages(pyproject: Path) -> set:
    return set(tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["packages"])


def packaging_problems(package_dir: Path, listed: set, mapped=("hmc_usd.schemas",)) -> list[str]:
    """What a wheel built from ``listed`` (setuptools' explicit ``packages``) would get wrong.

    Every folder under ``package_dir`` holding a ``.py`` file is a package the wheel must carry:
    it needs an ``__init__.py`` (setuptools skips namespace folders) and its dotted name in the
    list (an explicit list installs nothing else).  A listed name must exist, except those
    ``mapped`` by ``package-dir`` from elsewhere.
    """
    root = package_dir.parent
    found = {
        ".".join(d.relative_to(root).parts): d
        for d in [package_dir, *sorted(p for p in package_dir.rglob("*") if p.is_dir())]
        if "__pycache__" not in d.parts and any(d.glob("*.py"))
    }
    out = [f"{name}: no __init__.py" for name, d in found.items() if not (d / "__init__.py").is_file()]
    out += [f"{name}: not in pyproject's packages" for name in sorted(set(found) - listed)]
    out += [f"{name}: listed, but no such package" for name in sorted(listed - set(found) - set(mapped))]
    return out


def test_every_package_is_listed_in_pyproject():
    listed = listed_packages(REPO / "pyproject.toml")
    assert packaging_problems(REPO / "hmc_usd", listed) == []
    assert "hmc_usd.schemas" in listed


def test_a_missing_package_is_caught(tmp_path):
    pkg = tmp_path / "hmc_usd"
    for d in ("", "usd", "training", "model", "model/nested"):
        (pkg / d).mkdir(parents=True, exist_ok=True)
        (pkg / d / "__init__.py").write_text("")
    (pkg / "model" / "weights").mkdir()  # data only: not a package
    (pkg / "model" / "weights" / "w.json").write_text("{}")
    (pkg / "loose").mkdir()
    (pkg / "loose" / "m.py").write_text("")  # a module folder without __init__.py
    full = {"hmc_usd", "hmc_usd.usd", "hmc_usd.training", "hmc_usd.model", "hmc_usd.model.nested", "hmc_usd.loose"}
    assert packaging_problems(pkg, full) == ["hmc_usd.loose: no __init__.py"]
    (pkg / "loose" / "__init__.py").write_text("")
    assert packaging_problems(pkg, full) == []
    assert packaging_problems(pkg, full - {"hmc_usd.training"}) == ["hmc_usd.training: not in pyproject's packages"]
    assert packaging_problems(pkg, full - {"hmc_usd.model.nested"}) == [
        "hmc_usd.model.nested: not in pyproject's packages"]
    assert packaging_problems(pkg, full | {"hmc_usd.gone"}) == ["hmc_usd.gone: listed, but no such package"]


@pytest.mark.parametrize("module", ["hmc_usd.training.loop", "hmc_usd.geometry.skinning", "hmc_usd.usd.gf"])
def test_moved_modules_are_in_listed_packages(module):
    assert module.rsplit(".", 1)[0] in listed_packages(REPO / "pyproject.toml")


def test_schema_package_resolves_to_schemas_dir():
    from hmc_usd.usd.schema import plugin_dir

    assert Path(plugin_dir()).resolve() == (REPO / "schemas").resolve()


def test_cli_help_does_not_import_torch():
    code = (
        "import sys; from hmc_usd.cli.main import main; rc = main(['--help']); "
        "assert 'torch' not in sys.modules, 'torch imported'; sys.exit(rc)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "retarget" in r.stdout


def test_methods_registry_names_importable_modules():
    from hmc_usd.methods import METHODS

    for name, spec in METHODS.items():
        module = spec.split(":")[0]
        if importlib.util.find_spec(module) is None:
            continue  # a method still being built is simply not offered
        assert hasattr(importlib.import_module(module), spec.split(":")[1]), name
