"""export_skel: the written UsdSkel rig skins (per UsdSkel) like our numpy LBS."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdSkel
from scipy.spatial.transform import Rotation

from hmc_usd.data.bvh import forward_kinematics
from hmc_usd.geometry.skinning import lbs, top_k_influences
from hmc_usd.usd.export_skel import (
    export_skinned_character,
    export_static_mesh,
    local_from_world,
    set_stage_metadata,
)

PARENTS = np.array([-1, 0, 1, 1])
NAMES = ["Root", "Root/Spine", "Root/Spine/ArmL", "Root/Spine/ArmR"]


def _rig(rng):
    """A 4-joint chain, bind joints at non-trivial orientations, and a point cloud mesh."""
    bind_local = np.tile(np.eye(4), (4, 1, 1))
    bind_local[:, :3, :3] = Rotation.random(4, random_state=1).as_matrix()
    bind_local[:, :3, 3] = [[0.1, 0.9, 0.0], [0.0, 0.3, 0.0], [0.2, 0.2, 0.0], [-0.2, 0.2, 0.0]]
    bind_world = forward_kinematics(PARENTS, bind_local)
    v = rng.normal(size=(60, 3)) * [0.3, 0.6, 0.2] + [0, 1, 0]
    faces = np.array([[i, i + 1, i + 2] for i in range(58)])
    w = rng.random((60, 4)) ** 3
    w[:, 3] *= 0.01  # a small 4th influence that top-3 drops
    w /= w.sum(1, keepdims=True)
    return bind_local, bind_world, v, faces, w


def _anim(bind_local, t_count, rng):
    local = np.repeat(bind_local[None], t_count, axis=0).copy()
    d = Rotation.random(t_count * 4, random_state=2).as_matrix().reshape(t_count, 4, 3, 3)
    local[:, :, :3, :3] = d @ bind_local[None, :, :3, :3]
    local[:, 0, :3, 3] += rng.normal(size=(t_count, 3)) * 0.2
    return local


def _usd_skinned(stage, root_path, times):
    """World-space skinned points per time via UsdSkel queries (independent of our LBS)."""
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath(root_path))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    skel_q = cache.GetSkelQuery(binding.GetSkeleton())
    (skin_q,) = binding.GetSkinningTargets()
    xf = UsdGeom.Xformable(binding.GetSkeleton().GetPrim())
    out = []
    for t in times:
        pts = skin_q.GetPrim().GetAttribute("points").Get(t)
        assert skin_q.ComputeSkinnedPoints(skel_q.ComputeSkinningTransforms(t), pts, t)
        m = np.array(xf.ComputeLocalToWorldTransform(t))
        p = np.array(pts, dtype=np.float64)
        out.append(p @ m[:3, :3] + m[3, :3])
    return np.array(out)


@pytest.mark.parametrize("k", [3, 4])
def test_skinned_points_match_numpy_lbs(tmp_path, k):
    rng = np.random.default_rng(0)
    bind_local, bind_world, v, faces, w = _rig(rng)
    times = np.arange(1.0, 6.0)
    local = _anim(bind_local, len(times), rng)
    stage = Usd.Stage.CreateNew(str(tmp_path / "c.usda"))
    UsdGeom.Xform.Define(stage, "/World")
    export_skinned_character(stage, "/World/Char", v, faces, w, NAMES, bind_world, bind_local, local, times, k=k,
                             translate=(1.5, 0.0, -0.5))
    set_stage_metadata(stage, 30, 1, 5, "/World")
    stage.Save()

    stage = Usd.Stage.Open(str(tmp_path / "c.usda"))
    got = _usd_skinned(stage, "/World/Char", times)
    idx, wk, _ = top_k_influences(w, k)
    dense = np.zeros_like(w)
    np.put_along_axis(dense, idx, wk, axis=1)
    world = forward_kinematics(PARENTS, local)
    expect = lbs(v, dense, world @ np.linalg.inv(bind_world)[None]) + [1.5, 0.0, -0.5]
    np.testing.assert_allclose(got, expect, atol=2e-5)
    if k == 3:
        # Dropping the 4th influence changes the result: the comparison can fail.
        full = lbs(v, w, world @ np.linalg.inv(bind_world)[None]) + [1.5, 0.0, -0.5]
        assert np.abs(got - full).max() > 1e-4

    # BakeSkinning (UsdSkel's reference path) agrees too, in mesh-local points.
    assert UsdSkel.BakeSkinning(stage.Traverse(), Gf.Interval(1, 5))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Char/Body"))
    for i, t in enumerate(times):
        m = np.array(mesh.ComputeLocalToWorldTransform(t))
        p = np.array(mesh.GetPointsAttr().Get(t), dtype=np.float64) @ m[:3, :3] + m[3, :3]
        np.testing.assert_allclose(p, expect[i], atol=2e-5)


def test_metadata_and_static_mesh(tmp_path):
    rng = np.random.default_rng(1)
    _, _, v, faces, _ = _rig(rng)
    stage = Usd.Stage.CreateNew(str(tmp_path / "s.usda"))
    UsdGeom.Xform.Define(stage, "/World")
    export_static_mesh(stage, "/World/Tall", v, faces, translate=(2.0, 0.0, 0.0))
    set_stage_metadata(stage, 30, 0, 119, "/World")
    stage.Save()
    stage = Usd.Stage.Open(str(tmp_path / "s.usda"))
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 30 and stage.GetEndTimeCode() == 119
    assert stage.GetDefaultPrim().GetPath() == "/World"
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Tall/Body"))
    assert not mesh.GetPrim().HasAPI(UsdSkel.BindingAPI)
    m = np.array(mesh.ComputeLocalToWorldTransform(0))
    p = np.array(mesh.GetPointsAttr().Get(), dtype=np.float64) @ m[:3, :3] + m[3, :3]
    np.testing.assert_allclose(p, v + [2, 0, 0], atol=1e-6)
    assert list(mesh.GetFaceVertexIndicesAttr().Get()) == faces.reshape(-1).tolist()


def test_local_from_world_inverts_fk():
    rng = np.random.default_rng(3)
    bind_local, bind_world, *_ = _rig(rng)
    np.testing.assert_allclose(local_from_world(PARENTS, bind_world), bind_local, atol=1e-12)
