"""``hmc-usd coarsen``: variants per level + lifted mesh, on synthetic and real stages."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hmc_usd.cli.main import main

from usd_fixtures import make_target_stage

pxr = pytest.importorskip("pxr")


def _mesh_in_variant(stage, prim_path, variant):
    from pxr import UsdGeom

    prim = stage.GetPrimAtPath(prim_path)
    prim.GetVariantSets().GetVariantSet("hmcCoarsen").SetVariantSelection(variant)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"{prim_path}/Mesh"))
    pts = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
    idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    assert np.all(counts == 3)
    return pts, idx, mesh


def test_coarsen_multi_mesh_target(tmp_path, capsys):
    from pxr import Usd, UsdGeom

    from hmc_usd.usd.read_target import read_target

    src = make_target_stage(tmp_path / "t.usda", kind="multi")
    out = tmp_path / "out.usda"
    rc = main(["coarsen", str(src), "--prim", "/World/Target", "--levels", "2", "--ratio", "0.6",
               "-o", str(out), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["variants"] == ["level0", "level1", "level2", "lifted"]
    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    vset = stage.GetPrimAtPath("/World/Target").GetVariantSets().GetVariantSet("hmcCoarsen")
    assert vset.GetVariantNames() == summary["variants"]
    # level0 is the merged target in the canonical frame; counts decrease level by level.
    tc = read_target(Usd.Stage.Open(str(src)), "/World/Target")
    p0, f0, _ = _mesh_in_variant(stage, "/World/Target", "level0")
    np.testing.assert_allclose(p0, tc.rest_vertices, atol=1e-6)
    np.testing.assert_array_equal(f0, tc.faces)
    sizes = [len(_mesh_in_variant(stage, "/World/Target", f"level{k}")[0]) for k in range(3)]
    assert sizes == summary["vertices"] and sizes[0] > sizes[1] > sizes[2]
    pl, fl, mesh = _mesh_in_variant(stage, "/World/Target", "lifted")
    np.testing.assert_array_equal(fl, tc.faces)
    err = np.asarray(UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar("hmc:liftError").Get())
    np.testing.assert_allclose(err, np.linalg.norm(pl - tc.rest_vertices, axis=1), atol=1e-5)


def test_coarsen_errors(tmp_path, capsys):
    src = make_target_stage(tmp_path / "t.usda")
    assert main(["coarsen", str(src), "--prim", "/World/Missing", "-o", str(tmp_path / "o.usda")]) == 2
    assert "target prim not found" in capsys.readouterr().err
    missing = tmp_path / "nope.usda"
    assert main(["coarsen", str(missing), "--prim", "/World/Target", "-o", str(tmp_path / "o.usda")]) == 2
    assert main(["coarsen", str(src), "--prim", "/World/Target", "-o", str(tmp_path / "o.txt")]) == 2
    assert main(["coarsen", str(src), "--prim", "/World/Target", "--ratio", "0", "-o", str(tmp_path / "o.usda")]) == 2


@pytest.mark.real
def test_coarsen_real_character(shared_data, tmp_path, capsys):
    out = tmp_path / "cm.usda"
    rc = main(["coarsen", str(shared_data / "real" / "CesiumMan_target.usda"), "--prim", "/World/CesiumMan_Target",
               "-o", str(out), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert len(s["vertices"]) == 4 and s["chamfer_pct_height"] < 0.1 and s["hausdorff_pct_height"] < 0.6


def test_coarsen_refuses_to_overwrite_the_input(tmp_path, capsys):
    """-o naming the input stage (or one of its sublayers) must fail with exit 2 and leave it untouched."""
    src = make_target_stage(tmp_path / "t.usda")
    shot = tmp_path / "shot.usda"
    shot.write_text('#usda 1.0\n(\n    subLayers = [@t.usda@]\n)\n')
    before = {p: p.read_bytes() for p in (tmp_path / "t.usda", shot)}
    for stage, out in ((src, src), (shot, shot), (shot, tmp_path / "t.usda")):
        assert main(["coarsen", str(stage), "--prim", "/World/Target", "-o", str(out)]) == 2
        assert "--overwrite" in capsys.readouterr().err
        # Even with --overwrite, the input (or one of its layers) is never the output.
        assert main(["coarsen", str(stage), "--prim", "/World/Target", "-o", str(out), "--overwrite"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "input" in err and str(out) in err
    assert {p: p.read_bytes() for p in before} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shot.usda", "t.usda"]

