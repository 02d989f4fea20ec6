"""The codeless HmcPartSkinningAPI schema: registered at import, committed files up to date."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
from pxr import Sdf, Usd, UsdGeom

import hmc_usd  # noqa: F401  (registers the schema)
from hmc_usd.usd.schema import PART_SKINNING_API, plugin_dir

REPO = Path(__file__).resolve().parents[1]


def _plug_info(path: Path) -> dict:
    text = "\n".join(line for line in path.read_text().splitlines() if not line.lstrip().startswith("#"))
    return json.loads(text)


def test_registered_with_properties():
    reg = Usd.SchemaRegistry()
    assert reg.IsAppliedAPISchema(PART_SKINNING_API)
    assert not reg.IsMultipleApplyAPISchema(PART_SKINNING_API)
    definition = reg.FindAppliedAPIPrimDefinition(PART_SKINNING_API)
    assert definition is not None
    assert sorted(definition.GetPropertyNames()) == ["primvars:hmc:partIndices", "primvars:hmc:partWeights"]
    assert definition.GetAttributeDefinition("primvars:hmc:partIndices").GetTypeName() == Sdf.ValueTypeNames.IntArray
    assert definition.GetAttributeDefinition("primvars:hmc:partWeights").GetTypeName() == Sdf.ValueTypeNames.FloatArray
    generated = (Path(plugin_dir()) / "generatedSchema.usda").read_text()
    assert "Top-k part skinning" in generated and "elementSize k" in generated


def test_apply_and_has_api():
    stage = Usd.Stage.CreateInMemory()
    prim = UsdGeom.Mesh.Define(stage, "/M").GetPrim()
    assert not prim.HasAPI(PART_SKINNING_API)
    assert prim.ApplyAPI(PART_SKINNING_API)
    assert prim.HasAPI(PART_SKINNING_API)
    # The schema's properties are now defined (fallback-less) on the prim.
    assert prim.GetAttribute("primvars:hmc:partIndices").IsDefined()
    assert prim.GetAttribute("primvars:hmc:partWeights").GetTypeName() == Sdf.ValueTypeNames.FloatArray


def test_plug_info_is_installable():
    info = _plug_info(Path(plugin_dir()) / "plugInfo.json")
    text = (Path(plugin_dir()) / "plugInfo.json").read_text()
    assert "@PLUG_INFO" not in text
    (plugin,) = info["Plugins"]
    assert plugin["Type"] == "resource" and plugin["Name"] == "hmcUsd"
    for key, value in plugin["Info"]["Types"].items():
        assert value["alias"]["UsdSchemaBase"] == PART_SKINNING_API
        assert key != PART_SKINNING_API  # USD ignores a type whose key equals its alias
    assert (Path(plugin_dir()) / "generatedSchema.usda").is_file()


@pytest.mark.skipif(importlib.util.find_spec("jinja2") is None, reason="jinja2 (dev extra) not installed")
def test_committed_files_match_regeneration(tmp_path):
    subprocess.run([sys.executable, str(REPO / "scripts" / "regen_schema.py"), str(tmp_path)], check=True, capture_output=True)
    for name in ("generatedSchema.usda", "plugInfo.json"):
        assert (tmp_path / name).read_text() == (REPO / "schemas" / name).read_text(), f"schemas/{name} is stale: run scripts/regen_schema.py"


def test_late_registration_is_reported():
    """A stage opened before `import hmc_usd` freezes USD's schema registry: the schema cannot
    register then, and the import says so (with the fix) instead of failing later in ApplyAPI."""
    code = ("from pxr import Usd; Usd.Stage.CreateInMemory().DefinePrim('/A', 'Mesh'); import hmc_usd")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "HmcPartSkinningAPI is not registered" in r.stderr and "PXR_PLUGINPATH_NAME=" in r.stderr
    r = subprocess.run([sys.executable, "-c", "import hmc_usd; from pxr import Usd; Usd.Stage.CreateInMemory()"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "not registered" not in r.stderr, r.stderr
