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
    list (an explicit list installs nothing else).  A folder of data files only (the shipped
    weights) must be listed too: setuptools installs an unlisted one through its parent's
    package data, with ~40 lines of "importable package absent from `packages`" warnings on
    every build.  A listed name must exist, except those ``mapped`` by ``package-dir`` from
    elsewhere.
    """
    root = package_dir.parent
    folders = [package_dir, *sorted(p for p in package_dir.rglob("*") if p.is_dir() and "__pycache__" not in p.parts)]
    found = {".".join(d.relative_to(root).parts): d for d in folders if any(d.glob("*.py"))}
    data = {
        ".".join(d.relative_to(root).parts): d
        for d in folders
        if not any(d.glob("*.py")) and any(f.is_file() for f in d.iterdir())
    }
    out = [f"{name}: no __init__.py" for name, d in found.items() if not (d / "__init__.py").is_file()]
    out += [f"{name}: not in pyproject's packages" for name in sorted(set(found) - listed)]
    out += [f"{name}: data folder not in pyproject's packages" for name in sorted(set(data) - listed)]
    out += [f"{name}: listed, but no such package" for name in sorted(listed - set(found) - set(data) - set(mapped))]
    return out


def mapped_packages(pyproject: Path) -> tuple:
    """Packages that ``package-dir`` installs from another folder (schemas/, configs/)."""
    dirs = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["package-dir"]
    return tuple(name for name, folder in dirs.items() if folder != name.replace(".", "/"))


def test_every_package_is_listed_in_pyproject():
    listed = listed_packages(REPO / "pyproject.toml")
    mapped = mapped_packages(REPO / "pyproject.toml")
    assert set(mapped) == {"hmc_usd.schemas", "hmc_usd.configs"}
    assert packaging_problems(REPO / "hmc_usd", listed, mapped) == []
    assert {"hmc_usd.schemas", "hmc_usd.configs"} <= listed


def test_a_missing_package_is_caught(tmp_path):
    pkg = tmp_path / "hmc_usd"
    for d in ("", "usd", "training", "model", "model/nested"):
        (pkg / d).mkdir(parents=True, exist_ok=True)
        (pkg / d / "__init__.py").write_text("")
    (pkg / "model" / "weights").mkdir()  # data only: listed, or setuptools warns on every build
    (pkg / "model" / "weights" / "w.json").write_text("{}")
    (pkg / "loose").mkdir()
    (pkg / "loose" / "m.py").write_text("")  # a module folder without __init__.py
    full = {"hmc_usd", "hmc_usd.usd", "hmc_usd.training", "hmc_usd.model", "hmc_usd.model.nested", "hmc_usd.loose",
            "hmc_usd.model.weights"}
    assert packaging_problems(pkg, full) == ["hmc_usd.loose: no __init__.py"]
    (pkg / "loose" / "__init__.py").write_text("")
    assert packaging_problems(pkg, full) == []
    assert packaging_problems(pkg, full - {"hmc_usd.training"}) == ["hmc_usd.training: not in pyproject's packages"]
    assert packaging_problems(pkg, full - {"hmc_usd.model.nested"}) == [
        "hmc_usd.model.nested: not in pyproject's packages"]
    assert packaging_problems(pkg, full | {"hmc_usd.gone"}) == ["hmc_usd.gone: listed, but no such package"]
    assert packaging_problems(pkg, full - {"hmc_usd.model.weights"}) == [
        "hmc_usd.model.weights: data folder not in pyproject's packages"]


@pytest.mark.parametrize("module", ["hmc_usd.training.loop", "hmc_usd.geometry.skinning", "hmc_usd.usd.gf"])
def test_moved_modules_are_in_listed_packages(module):
    assert module.rsplit(".", 1)[0] in listed_packages(REPO / "pyproject.toml")


def test_weights_are_package_data_of_their_own_package():
    """The shipped weights install as hmc_usd.model.weights' data (no setuptools warning)."""
    tool = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "hmc_usd.model.weights" in tool["packages"]
    patterns = tool["package-data"]["hmc_usd.model.weights"]
    weights = REPO / "hmc_usd" / "model" / "weights"
    shipped = {f.name for f in weights.iterdir() if f.is_file()}
    covered = {f.name for pattern in patterns for f in weights.glob(pattern)}
    assert shipped == covered, sorted(shipped - covered)
    assert not any(p.startswith("weights/") for p in tool["package-data"].get("hmc_usd.model", []))


@pytest.mark.slow
def test_wheel_builds_without_package_warnings(tmp_path):
    """A build prints no setuptools "importable package absent from `packages`" warnings (the
    weights folder used to give ~40 lines of them on every build)."""
    r = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-v", "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "w"),
         str(REPO)], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout + r.stderr
    assert "absent from the `packages` configuration" not in out, out[out.find("absent from") - 300:][:1200]
    assert "Package would be ignored" not in out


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


def test_license_is_an_spdx_expression_with_its_file():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert project["license"] == "Apache-2.0"
    assert project["license-files"] == ["LICENSE"]
    text = (REPO / "LICENSE").read_text()
    assert "Apache License" in text and "Version 2.0, January 2004" in text


def test_retarget_is_the_api_function_and_import_stays_light():
    """help(hmc_usd.retarget) shows the real signature and docstring; `import hmc_usd` still
    does not import the api (scipy) until hmc_usd.retarget is first used."""
    import inspect

    import hmc_usd
    import hmc_usd.api

    assert hmc_usd.retarget is hmc_usd.api.retarget and hmc_usd.Result is hmc_usd.api.Result
    assert list(inspect.signature(hmc_usd.retarget).parameters)[:3] == ["stage", "target", "source"]
    assert "Parameters" in hmc_usd.retarget.__doc__
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        hmc_usd.nope  # noqa: B018
    code = ("import sys, hmc_usd; assert 'hmc_usd.api' not in sys.modules; hmc_usd.retarget; "
            "assert 'hmc_usd.api' in sys.modules")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_config_names_and_init_default(tmp_path, monkeypatch):
    """`hmc-usd train --config NAME` / `--init default` resolve without the repository's paths."""
    from hmc_usd.cli.train import resolve_config, resolve_init, shipped_configs
    from hmc_usd.errors import BadInputError
    from hmc_usd.model import checkpoint

    monkeypatch.chdir(tmp_path)  # not the repository: names, not paths
    want = (REPO / "configs" / "fine_tune_user.json").resolve()
    for value in ("fine_tune_user", "fine_tune_user.json", "configs/fine_tune_user.json"):
        assert resolve_config(value).resolve() == want, value
    assert {"fine_tune_user", "hmc_default", "hmc_joint_fit"} <= set(shipped_configs())
    own = tmp_path / "fine_tune_user.json"  # an existing file wins over the shipped name
    own.write_text("{}")
    assert resolve_config("fine_tune_user.json") == Path("fine_tune_user.json")
    with pytest.raises(BadInputError, match="nor a shipped config .*fine_tune_user"):
        resolve_config("nope")
    with pytest.raises(BadInputError, match="nor a shipped config"):
        resolve_config("elsewhere/hmc_default.json")  # a path that is not there stays a path
    assert resolve_init("default") == checkpoint.default_paths()[0]
    with pytest.raises(BadInputError, match="no such checkpoint file"):
        resolve_init("nope.pt")
    weights, record = tmp_path / "w.pt", tmp_path / "w.json"
    weights.write_bytes(b"not the shipped weights")
    record.write_text('{"sha256": "0"}')
    monkeypatch.setattr(checkpoint, "default_paths", lambda: (weights, record))
    with pytest.raises(BadInputError, match="does not match its recorded SHA-256"):
        resolve_init("default")


def test_loss_plot_is_skipped_without_matplotlib(tmp_path, monkeypatch):
    from hmc_usd.training.loop import _plot

    (tmp_path / "log.csv").write_text("step,total\n1,0.5\n2,0.4\n")
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    _plot(tmp_path)
    assert not (tmp_path / "loss.png").exists()
