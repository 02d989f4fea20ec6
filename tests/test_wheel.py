"""The built wheel carries what a plain install needs (the full install runs in `make check-wheel`).

The wheel is built from a copy of the working tree (tracked and untracked, not ignored, files)
with the running interpreter's setuptools, offline (``--no-build-isolation``): about 10 s.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tomllib
import zipfile
from importlib import metadata
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _setuptools_version() -> tuple:
    try:
        return tuple(int(x) for x in metadata.version("setuptools").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return (0,)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    if _setuptools_version() < (77,):
        pytest.skip("building the wheel needs setuptools>=77 in this environment")
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    tmp = tmp_path_factory.mktemp("wheel")
    files = subprocess.run(["git", "ls-files", "-z", "-co", "--exclude-standard"], cwd=REPO, check=True,
                           capture_output=True).stdout.decode().split("\0")
    src = tmp / "src"
    for name in filter(None, files):
        path = REPO / name
        if path.is_file():  # (a tracked file deleted in the working tree is not)
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, src / name)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                        "-w", str(tmp / "dist"), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    (path,) = (tmp / "dist").glob("hmc_usd-*.whl")
    with zipfile.ZipFile(path) as zf:
        yield zf


def test_wheel_carries_configs_weights_schema_and_licence(wheel):
    names = set(wheel.namelist())
    configs = {p.name for p in (REPO / "configs").glob("*.json")}
    assert {n.removeprefix("hmc_usd/configs/") for n in names if n.startswith("hmc_usd/configs/")} \
        == configs | {"README.md"}
    assert "fine_tune_user.json" in configs
    for name in ("hmc_default.pt", "hmc_default.json", "hmc_builds.pt", "hmc_builds.json", "MODEL_CARD.md",
                 "rest_template.json", "humanoid_template.json"):
        assert f"hmc_usd/model/weights/{name}" in names, name
    for name in ("plugInfo.json", "generatedSchema.usda", "schema.usda"):
        assert f"hmc_usd/schemas/{name}" in names, name
    # the weights in the wheel are the ones their record names
    import hashlib

    record = json.loads(wheel.read("hmc_usd/model/weights/hmc_default.json"))
    assert hashlib.sha256(wheel.read("hmc_usd/model/weights/hmc_default.pt")).hexdigest() == record["sha256"]
    info = next(n for n in names if n.endswith(".dist-info/METADATA")).rsplit("/", 1)[0]
    meta = wheel.read(f"{info}/METADATA").decode()
    assert "License-Expression: Apache-2.0" in meta.splitlines()
    assert b"Apache License" in wheel.read(f"{info}/licenses/LICENSE")
    assert "hmc-usd = hmc_usd.cli.main:entry" in wheel.read(f"{info}/entry_points.txt").decode()


def test_wheel_carries_every_module(wheel):
    names = set(wheel.namelist())
    modules = {str(p.relative_to(REPO)) for p in (REPO / "hmc_usd").rglob("*.py") if "__pycache__" not in p.parts}
    assert modules - names == set()
    # nothing from outside the package (tests, scripts, benchmarks, shared data) is carried
    assert {n.split("/")[0] for n in names} == {"hmc_usd", next(n for n in names if ".dist-info/" in n).split("/")[0]}
    dependencies = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(d.startswith("matplotlib") for d in dependencies)  # the loss plot and previews
