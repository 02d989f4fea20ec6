"""The committed sample stages open, the source skins plausibly, targets are unrigged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdSkel

SAMPLES = Path(__file__).resolve().parents[1] / "sample_stages"
STAGES = {
    "walk_to_tall.usda": ["/World/Tall", "/World/Stocky", "/World/Child"],
    "walk_self.usda": ["/World/Walker_Target"],
}


def _world_points(prim, t):
    mesh = UsdGeom.Mesh(prim)
    m = np.array(mesh.ComputeLocalToWorldTransform(t))
    p = np.array(mesh.GetPointsAttr().Get(t), dtype=np.float64)
    return p @ m[:3, :3] + m[3, :3]


def _skinned_frames(stage, root_path):
    """World-space skinned points per time code through UsdSkel's own queries."""
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath(root_path))
    assert root, f"{root_path} is not a SkelRoot"
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    skel_q = cache.GetSkelQuery(binding.GetSkeleton())
    assert skel_q.GetAnimQuery(), "no bound SkelAnimation"
    (skin_q,) = binding.GetSkinningTargets()
    xf = UsdGeom.Xformable(binding.GetSkeleton().GetPrim())
    times = np.arange(stage.GetStartTimeCode(), stage.GetEndTimeCode() + 1)
    frames = []
    for t in times:
        pts = skin_q.GetPrim().GetAttribute("points").Get(t)
        assert skin_q.ComputeSkinnedPoints(skel_q.ComputeSkinningTransforms(t), pts, t)
        m = np.array(xf.ComputeLocalToWorldTransform(t))
        frames.append(np.array(pts, dtype=np.float64) @ m[:3, :3] + m[3, :3])
    return times, np.array(frames)


@pytest.fixture(scope="module", params=sorted(STAGES))
def sample(request):
    path = SAMPLES / request.param
    if not path.is_file():
        pytest.fail(f"missing {path}: run scripts/make_sample_stages.py")
    return request.param, Usd.Stage.Open(str(path))


def test_metadata(sample):
    _, stage = sample
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 30.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1.0, 120.0)
    assert stage.GetDefaultPrim().GetPath() == "/World"
    # Sublayers carry the same rate, so USD does not rescale their samples.
    for layer in stage.GetLayerStack(includeSessionLayers=False):
        assert layer.timeCodesPerSecond == 30.0, layer.identifier


def test_source_skins_to_a_grounded_walk(sample):
    _, stage = sample
    times, frames = _skinned_frames(stage, "/World/Walker")
    assert frames.shape == (120, 13718, 3)
    assert np.isfinite(frames).all()
    lowest = frames[..., 1].min(axis=1)
    assert lowest.min() > -0.005  # never through the floor
    assert abs(lowest.min()) < 0.005  # and touching it
    assert np.median(lowest) < 0.05  # a foot near the ground on most frames
    height = np.ptp(frames[0, :, 1])
    assert 1.5 < height < 2.0
    # It walks: the pelvis region travels a few metres along +Z.
    travel = frames[-1].mean(0) - frames[0].mean(0)
    assert travel[2] > 2.0 and abs(travel[0]) < 0.5
    # Frames differ (animation is bound, not the rest pose repeated).
    assert np.abs(frames[60] - frames[0]).max() > 0.2


def test_targets_exist_and_are_unrigged(sample):
    name, stage = sample
    for path in STAGES[name]:
        prim = stage.GetPrimAtPath(path)
        assert prim and prim.IsA(UsdGeom.Xform), path
        meshes = [p for p in Usd.PrimRange(prim) if p.IsA(UsdGeom.Mesh)]
        assert len(meshes) == 1, path
        mesh = meshes[0]
        assert not mesh.HasAPI(UsdSkel.BindingAPI)
        assert not mesh.GetAttribute("points").ValueMightBeTimeVarying()
        assert not UsdSkel.Root.Find(mesh)  # not under a SkelRoot
        p = _world_points(mesh, 1)
        assert np.isfinite(p).all() and len(p) > 1000
        assert abs(p[:, 1].min()) < 0.01  # standing on the ground in bind pose


def test_targets_have_different_proportions():
    stage = Usd.Stage.Open(str(SAMPLES / "walk_to_tall.usda"))
    heights = {}
    for path in STAGES["walk_to_tall.usda"]:
        mesh = next(p for p in Usd.PrimRange(stage.GetPrimAtPath(path)) if p.IsA(UsdGeom.Mesh))
        p = _world_points(mesh, 1)
        heights[path] = np.ptp(p[:, 1])
        # Side by side: no target overlaps the walker's start position at x = 0.
        assert p[:, 0].min() > 0.5, path
    assert heights["/World/Tall"] > 2.0 > 1.6 > heights["/World/Stocky"] > heights["/World/Child"]


def test_self_target_matches_source_rest():
    stage = Usd.Stage.Open(str(SAMPLES / "walk_self.usda"))
    target = _world_points(stage.GetPrimAtPath("/World/Walker_Target/Body"), 1)
    source_mesh = stage.GetPrimAtPath("/World/Walker/Body")
    rest = np.array(source_mesh.GetAttribute("points").Get(), dtype=np.float64)
    np.testing.assert_allclose(target, rest, atol=1e-6)
    faces_t = stage.GetPrimAtPath("/World/Walker_Target/Body").GetAttribute("faceVertexIndices").Get()
    assert list(faces_t) == list(source_mesh.GetAttribute("faceVertexIndices").Get())


def test_folder_is_small():
    total = sum(p.stat().st_size for p in SAMPLES.rglob("*") if p.is_file())
    assert total < 8e6, f"sample_stages is {total / 1e6:.1f} MB"
