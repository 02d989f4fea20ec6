"""Target reading: instancing, n-gons, leftHanded winding, multi-mesh ranges, errors."""

from __future__ import annotations

import numpy as np
import pytest

from hmc_usd.errors import BadInputError
from hmc_usd.usd import read_source as R
from hmc_usd.usd import stage as S
from hmc_usd.usd.gf import gf_to_np
from hmc_usd.usd.read_target import read_target

from conftest import real_stages
from usd_fixtures import make_bad_stage, make_skinned_stage, make_target_stage, prism_mesh, rot_x, rot_z, translate


def _tri_normals(v, f):
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # (F, 3), |n| = 2·area


def _newell_area(poly):
    """Area of a planar polygon (Newell's method), independent of any triangulation."""
    n = np.zeros(3)
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        n += np.cross(a, b)
    return 0.5 * np.linalg.norm(n)


def _signed_volume(v, f):
    return np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0


def _authored(stage, path):
    from pxr import UsdGeom

    return np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(path)).GetPointsAttr().Get(), dtype=np.float64)


def test_ngon_triangulation_preserves_area(tmp_path):
    st = S.open_stage(make_target_stage(tmp_path / "ngon.usda", "ngon"))
    tgt = read_target(st, "/World/Target")
    pts, counts, indices = prism_mesh(5, 3, radius=0.3)
    assert sorted(set(counts.tolist())) == [4, 5]
    # translated by (0.1, 0.2, 0.3)
    np.testing.assert_allclose(tgt.rest_vertices, pts + [0.1, 0.2, 0.3], atol=1e-6)
    # 10 quads → 20 triangles, 2 pentagons → 6
    assert tgt.faces.shape == (10 * 2 + 2 * 3, 3) and tgt.faces.dtype == np.int64
    faces, tri_to_face = R.triangulate(counts, indices)
    tri_area = 0.5 * np.linalg.norm(_tri_normals(tgt.rest_vertices, tgt.faces), axis=1)
    offsets = np.cumsum(counts) - counts
    for p, (o, c) in enumerate(zip(offsets, counts)):
        poly = tgt.rest_vertices[indices[o:o + c]]
        assert tri_area[tri_to_face == p].sum() == pytest.approx(_newell_area(poly), rel=1e-6)
    assert _signed_volume(tgt.rest_vertices, tgt.faces) > 0  # outward


def test_left_handed_winding_is_flipped(tmp_path):
    st = S.open_stage(make_target_stage(tmp_path / "lh.usda", "left_handed"))
    tgt = read_target(st, "/World/Target")
    v, f = tgt.rest_vertices, tgt.faces
    centre = v.mean(0)
    # a convex prism: every outward normal points away from the centre
    outward = np.einsum("ij,ij->i", _tri_normals(v, f), v[f].mean(1) - centre)
    assert np.all(outward > 0)
    # the same volume as the right-handed original
    pts, counts, indices = prism_mesh(6, 4)
    ref_faces, _ = R.triangulate(counts, indices)
    assert _signed_volume(v, f) == pytest.approx(_signed_volume(pts, ref_faces), rel=1e-6)


def test_multi_mesh_ranges_and_local_to_canonical(tmp_path):
    st = S.open_stage(make_target_stage(tmp_path / "multi.usda", "multi"))
    tgt = read_target(st, "/World/Target")
    assert [m.prim_path for m in tgt.meshes] == ["/World/Target/A", "/World/Target/Sub/B"]
    a, b = tgt.meshes
    assert (a.start, a.count, a.face_start) == (0, 30, 0)
    assert (b.start, b.count, b.face_start) == (30, 15, a.face_count)
    assert b.face_start + b.face_count == len(tgt.faces)
    assert tgt.faces[: a.face_count].max() < 30 and tgt.faces[a.face_count:].min() >= 30
    for m in tgt.meshes:
        local = _authored(st, m.prim_path)
        L = m.local_to_canonical
        world = tgt.rest_vertices[m.start:m.start + m.count]
        np.testing.assert_allclose(local @ L[:3, :3].T + L[:3, 3], world, atol=1e-9)
        # a writer inverts it
        inv = np.linalg.inv(L)
        np.testing.assert_allclose(world @ inv[:3, :3].T + inv[:3, 3], local, atol=1e-6)
    # Sub: translate(0.5, 0, 0) · rot_z(0.3) · scale 2, built independently here
    expect = np.diag([2.0, 2.0, 2.0, 1.0])
    expect = rot_z(0.3) @ expect
    expect[0, 3] += 0.5
    np.testing.assert_allclose(b.local_to_canonical, expect, atol=1e-12)
    assert tgt.instance_roots == []


def test_instanced_target(tmp_path):
    st = S.open_stage(make_target_stage(tmp_path / "inst.usda", "instanced"))
    tgt = read_target(st, "/World/Target")
    assert [m.prim_path for m in tgt.meshes] == ["/World/Target/Inst/Body", "/World/Target/Plain"]
    assert tgt.instance_roots == ["/World/Target/Inst"]
    pts, _, _ = prism_mesh(6, 5)
    np.testing.assert_allclose(tgt.rest_vertices[:30], pts + [0, 0, 0.4], atol=1e-6)
    # reading below the instance root also reports it
    sub = read_target(st, "/World/Target/Inst/Body")
    assert sub.instance_roots == ["/World/Target/Inst"] and len(sub.rest_vertices) == 30


def test_z_up_centimetre_target(tmp_path):
    st = S.open_stage(make_target_stage(tmp_path / "z.usda", "prism", up_axis="Z", meters_per_unit=0.01))
    tgt = read_target(st, "/World/Target/Body")
    pts, _, _ = prism_mesh(6, 5)
    np.testing.assert_allclose(tgt.rest_vertices, np.stack([pts[:, 0], pts[:, 2], -pts[:, 1]], 1) * 0.01, atol=1e-9)
    # the winding stays outward after the proper rotation
    assert _signed_volume(tgt.rest_vertices, tgt.faces) > 0


def test_skinned_target_reads_its_bind_pose(tmp_path):
    """A mesh UsdSkel skins, passed as the target: the same bind pose the source reader
    gives (geomBindTransform and the Skeleton's transform applied, the mesh's own ignored),
    flagged ``skel_bound``, with the mesh's own transform kept for writing back."""
    from pxr import UsdGeom

    path = make_skinned_stage(
        tmp_path / "rigged.usda",
        root_xform=rot_x(0.3),
        skel_xform=translate(0, 1, 0) @ np.diag([2.0, 2.0, 2.0, 1.0]),
        mesh_xform=translate(5, 5, 5),
        geom_bind=translate(0.1, 0.2, 0) @ rot_z(0.5),
    )
    from pxr import Gf, Usd, UsdSkel, Vt

    st = S.open_stage(path)
    src = R.read_source(st)
    tgt = read_target(st, src.prim_path)
    np.testing.assert_allclose(tgt.rest_vertices, src.rest_vertices, atol=1e-6)
    np.testing.assert_array_equal(tgt.faces, src.faces)
    (m,) = tgt.meshes
    # UsdSkel's own bind pose: skinning with identity joint transforms, in skeleton space.
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(st.GetPrimAtPath(src.prim_path))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    t = S.rest_time(st)
    n_joints = len(cache.GetSkelQuery(binding.GetSkeleton()).GetJointOrder())
    pts = Vt.Vec3fArray(UsdGeom.Mesh(st.GetPrimAtPath(m.prim_path)).GetPointsAttr().Get(t))
    assert binding.GetSkinningTargets()[0].ComputeSkinnedPoints(Vt.Matrix4dArray([Gf.Matrix4d(1)] * n_joints), pts, t)
    skel_world = gf_to_np(UsdGeom.Xformable(binding.GetSkeleton().GetPrim()).ComputeLocalToWorldTransform(t))
    ref = np.c_[np.asarray(pts, dtype=np.float64), np.ones(len(pts))] @ (S.canonical_matrix(st) @ skel_world).T
    np.testing.assert_allclose(tgt.rest_vertices, ref[:, :3], atol=1e-5)
    assert m.skel_bound
    own = gf_to_np(UsdGeom.Xformable(st.GetPrimAtPath(m.prim_path)).ComputeLocalToWorldTransform(S.rest_time(st)))
    np.testing.assert_allclose(m.local_to_canonical, S.canonical_matrix(st) @ own, atol=1e-12)
    # The unrigged reading of the same points would differ (the test can fail).
    assert np.abs(src.rest_vertices - (np.c_[R.points_at(UsdGeom.Mesh(st.GetPrimAtPath(m.prim_path)).GetPointsAttr(),
                                                         S.rest_time(st)), np.ones(m.count)] @ m.local_to_canonical.T)[:, :3]).max() > 0.1
    plain = read_target(S.open_stage(make_target_stage(tmp_path / "plain.usda")), "/World/Target")
    assert not any(r.skel_bound for r in plain.meshes)


def test_real_targets(shared_data):
    for src_path in real_stages():
        path = src_path.with_name(src_path.stem + "_target.usda")
        st = S.open_stage(path)
        tgt = read_target(st, f"/World/{src_path.stem}_Target")
        assert tgt.rest_vertices.dtype == np.float64 and np.isfinite(tgt.rest_vertices).all()
        assert tgt.faces.min() >= 0 and tgt.faces.max() < len(tgt.rest_vertices)
        assert tgt.meshes[-1].start + tgt.meshes[-1].count == len(tgt.rest_vertices)
        height = np.ptp(tgt.rest_vertices[:, 1])
        assert 0.5 < height < 20.0  # metres, Y up


@pytest.mark.parametrize(
    "kind, prim, pattern",
    [
        ("empty_mesh", "/World/Target", r"/World/Target/Body: .*empty"),
        ("nan_points", "/World/Target", r"/World/Target/Body: .*NaN"),
        ("not_mesh", "/World/Target", r"/World/Target: target is not a mesh"),
        ("not_mesh", "/World/Target/Box", r"/World/Target/Box: target is not a mesh \(Cube\)"),
        ("nan_points", "/World/Missing", r"/World/Missing: target prim not found"),
        ("nan_points", "World/Target", r"target prim not found"),
    ],
)
def test_bad_targets(tmp_path, kind, prim, pattern):
    path = make_bad_stage(tmp_path / f"{kind}.usda", kind)
    with pytest.raises(BadInputError, match=f"{kind}.usda:.*" if prim.startswith("/") else pattern) as err:
        read_target(S.open_stage(path), prim)
    assert len(str(err.value).splitlines()) == 1
    assert err.match(pattern)
