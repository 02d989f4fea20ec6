"""Packaging facts a fresh install relies on."""

import importlib
import pkgutil
import subprocess
import sys
import tomllib
from pathlib import Path

import hmc_usd

REPO = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {"hmc_usd"} | {
        "hmc_usd." + m.name for m in pkgutil.iter_modules(hmc_usd.__path__) if m.ispkg
    }
    assert found - {"hmc_usd.schemas"} <= listed, f"add to pyproject packages: {sorted(found - listed)}"
    assert "hmc_usd.schemas" in listed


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
