"""Streamed rig outputs (``MethodOutput(points=None, rest_vertices=...)``) equal materialised ones.

The writer skins a streamed output a chunk of frames at a time; these tests
check that the frames it gets are the rig's LBS (against the naive loop), that
the layers written from a streamed output are byte-identical to those written
from the same points held in memory, and that writing never builds (T, V, 3).
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

import hmc_usd.usd.write as write_mod
from hmc_usd.api import retarget
from hmc_usd.errors import HmcError
from hmc_usd.geometry.skinning import lbs, lbs_naive
from hmc_usd.structures import MeshRange, MethodOutput, TargetCharacter
from hmc_usd.usd.write import write_result
from test_write import build_case, random_rigid, sha
from usd_fixtures import make_skinned_stage, make_target_stage

DATE = {"method": "test", "date": "2026-01-01T00:00:00Z"}


def _rig(rng, v_count=40, p_count=5, t_count=7):
    rest = rng.normal(size=(v_count, 3))
    w = rng.random((v_count, p_count)) * (rng.random((v_count, p_count)) < 0.6)
    w[:, 0] += 1e-3  # every row has mass
    w = (w / w.sum(1, keepdims=True)).astype(np.float32)
    xf = random_rigid(rng, rest[:p_count], t_count, angle=30.0, shift=0.2)
    return rest, w, xf


@pytest.mark.parametrize("block_rows", [2048, 7])
def test_frame_points_are_the_rigs_lbs(monkeypatch, block_rows):
    import hmc_usd.geometry.skinning as lbs_mod

    monkeypatch.setattr(lbs_mod, "BLOCK_ROWS", block_rows)  # 7: ragged row blocks
    rng = np.random.default_rng(1)
    rest, w, xf = _rig(rng)
    out = MethodOutput(None, w, xf, rest_vertices=rest)
    assert out.streamed and out.frame_count == 7 and out.vertex_count == 40
    ref = lbs_naive(rest, w.astype(np.float64), xf)
    np.testing.assert_allclose(out.frame_points(2, 5), ref[2:5], atol=1e-12)
    assert out.streamed, "reading a few frames must not materialise the rest"
    np.testing.assert_allclose(out.points, ref, atol=1e-12)
    assert not out.streamed and out.points is out.points  # materialised once, then kept
    # A materialised output slices what it holds.
    held = MethodOutput(ref, w, xf)
    np.testing.assert_array_equal(held.frame_points(1, 3), ref[1:3])


def test_method_output_needs_points_or_rest():
    rng = np.random.default_rng(2)
    _, w, xf = _rig(rng)
    with pytest.raises(ValueError, match="rest_vertices"):
        MethodOutput(None, w, xf)


@pytest.mark.parametrize("rig", [False, True])
@pytest.mark.parametrize("ext", [".usda", ".usdc"])
def test_streamed_write_equals_materialised(tmp_path, monkeypatch, rig, ext):
    case = build_case(tmp_path)
    w, xf = case.output.part_weights, case.output.part_transforms
    v_count = len(case.target.rest_vertices)
    # Chunks of 2 frames over an odd frame count: chunk boundaries are exercised.
    monkeypatch.setattr(write_mod, "_CHUNK_VALUES", 2 * 3 * v_count)
    assert len(write_mod._frame_chunks(len(case.times), v_count)) > 1
    streamed = MethodOutput(None, w, xf, rest_vertices=case.target.rest_vertices)
    a = write_result(str(tmp_path / f"a{ext}"), case.stage, case.target, streamed, case.times,
                     source_prim="/S", provenance=DATE, rig=rig)
    assert streamed.streamed, "the writer must not materialise a streamed output"
    held = MethodOutput(streamed.frame_points(0, len(case.times)), w, xf)
    b = write_result(str(tmp_path / f"b{ext}"), case.stage, case.target, held, case.times,
                     source_prim="/S", provenance=DATE, rig=rig)
    keys = ("result", "rig") if rig else ("result",)
    for key in keys:
        assert sha(a[key]) == sha(b[key]), key
    if rig:
        assert a["rig_max_error"] == pytest.approx(b["rig_max_error"], abs=1e-12)
    assert set(a["timings"]) >= {"skin", "export"}
    # And what was written is the rig's LBS (independent of the writer: UsdGeom reads it back).
    layer = Sdf.Layer.FindOrOpen(a["result"])
    stage = Usd.Stage.Open(layer)
    m = case.target.meshes[0]
    ref = lbs_naive(case.target.rest_vertices[m.start:m.start + m.count], w[m.start:m.start + m.count], xf[-1:])[0]
    got = np.array(UsdGeom.Mesh(stage.GetPrimAtPath(m.prim_path)).GetPointsAttr().Get(float(case.times[-1])))
    l2c = m.local_to_canonical
    np.testing.assert_allclose(got @ l2c[:3, :3].T + l2c[:3, 3], ref, atol=1e-5 * case.height)


def test_streamed_overflow_is_refused_and_nothing_written(tmp_path):
    case = build_case(tmp_path)
    xf = case.output.part_transforms.copy()
    xf[3, :, :3, 3] = 1e39  # finite in float64, inf as float32 points
    bad = MethodOutput(None, case.output.part_weights, xf, rest_vertices=case.target.rest_vertices)
    with pytest.raises(HmcError, match="non-finite"):
        write_result(str(tmp_path / "bad.usdc"), case.stage, case.target, bad, case.times,
                     source_prim="/S", provenance=DATE)
    assert not list(tmp_path.glob("*bad*"))


def test_streamed_write_holds_one_chunk(tmp_path, monkeypatch):
    """Python-side peak memory while writing does not grow with T and stays far below (T, V, 3) float64."""
    v_count, p_count = 20000, 8
    rng = np.random.default_rng(3)
    rest = rng.normal(size=(v_count, 3))
    w = np.zeros((v_count, p_count), np.float32)
    w[np.arange(v_count), rng.integers(0, p_count, v_count)] = 1.0
    path = tmp_path / "in.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.Xform.Define(stage, "/W")
    UsdGeom.Xform.Define(stage, "/W/T")
    UsdGeom.Mesh.Define(stage, "/W/T/M").GetPointsAttr().Set(rest.astype(np.float32))
    stage.GetRootLayer().Save()
    target = TargetCharacter("/W/T", rest, np.zeros((0, 3), np.int64), [MeshRange("/W/T/M", 0, v_count)])
    monkeypatch.setattr(write_mod, "_CHUNK_VALUES", 4 * 3 * v_count)  # 4 frames per chunk

    def peak_writing(t_count):
        xf = random_rigid(rng, rest[:p_count], t_count, angle=20.0, shift=0.1)
        out = MethodOutput(None, w, xf, rest_vertices=rest)
        times = np.arange(1.0, t_count + 1.0)
        tracemalloc.start()
        try:
            write_result(str(tmp_path / f"o{t_count}.usdc"), stage, target, out, times, source_prim="/S",
                         provenance=DATE)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert out.streamed
        written = Usd.Stage.Open(str(tmp_path / f"o{t_count}.usdc"))  # held: prims die with their stage
        got = np.array(UsdGeom.Mesh(written.GetPrimAtPath("/W/T/M")).GetPointsAttr().Get(times[-1]))
        np.testing.assert_allclose(got, lbs(rest, w, xf[-1]), atol=1e-5)
        return peak

    short, long = peak_writing(8), peak_writing(120)
    full = 120 * v_count * 3 * 8
    assert long < short + 0.05 * full, f"peak grew from {short / 2**20:.1f} to {long / 2**20:.1f} MB with T"
    assert long < 0.25 * full, f"peak {long / 2**20:.1f} MB vs (T, V, 3) {full / 2**20:.1f} MB"


def test_api_streams_nn_transfer_and_reports_timings(tmp_path):
    src = make_skinned_stage(tmp_path / "src.usda", n_frames=5, start=1.0)
    tgt = make_target_stage(tmp_path / "tgt.usda", "multi")
    shot = Sdf.Layer.CreateNew(str(tmp_path / "shot.usda"))
    shot.subLayerPaths = ["tgt.usda", "src.usda"]
    shot.Save()
    result = retarget(str(tmp_path / "shot.usda"), target="/World/Target", method="nn-transfer")
    assert result.output.streamed
    assert "timings" not in result.provenance  # run-dependent: never recorded in the layer
    assert {"read", "method", "setup", "frames"} <= set(result.timings)
    assert result.timings["setup"] + result.timings["frames"] <= result.timings["method"] + 1e-6
    written = result.write(tmp_path / "out.usdc", rig=True)
    assert result.output.streamed, "writing must not materialise the points"
    assert {"write", "skin", "export"} <= set(result.timings)
    assert written["rig_max_error"] < 1e-3
    np.testing.assert_allclose(result.frame_points(3, 5), result.points[3:5], atol=0)
    np.testing.assert_allclose(result.points, lbs(result.target.rest_vertices, result.part_weights.astype(np.float64),
                                                  result.part_transforms), atol=1e-9)
