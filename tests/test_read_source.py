"""Source reading against independent references (UsdSkel.BakeSkinning, numpy LBS, naive loops)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hmc_usd.errors import BadInputError
from hmc_usd.usd import read_source as R
from hmc_usd.usd import stage as S

from conftest import real_stages
from usd_fixtures import (
    bake_reference,
    make_bad_stage,
    make_point_cache_stage,
    make_skinned_stage,
    make_target_stage,
    rot_x,
    rot_z,
    translate,
)

# --------------------------------------------------------------------------- triangulate


def _triangulate_naive(counts, indices, left_handed):
    faces, owner, o = [], [], 0
    for f, c in enumerate(counts):
        poly = list(indices[o:o + c])
        o += c
        for k in range(1, c - 1):
            tri = [poly[0], poly[k], poly[k + 1]]
            faces.append([tri[0], tri[2], tri[1]] if left_handed else tri)
            owner.append(f)
    return np.array(faces, dtype=np.int64).reshape(-1, 3), np.array(owner, dtype=np.int64)


@pytest.mark.parametrize("left_handed", [False, True])
def test_triangulate_matches_naive_loop(left_handed):
    rng = np.random.default_rng(0)
    counts = rng.integers(0, 8, size=200)  # includes degenerate 0/1/2-gons
    indices = rng.integers(0, 1000, size=counts.sum())
    faces, owner = R.triangulate(counts, indices, left_handed)
    ref_faces, ref_owner = _triangulate_naive(counts, indices, left_handed)
    assert faces.dtype == np.int64 and owner.dtype == np.int64
    np.testing.assert_array_equal(faces, ref_faces)
    np.testing.assert_array_equal(owner, ref_owner)


def test_triangulate_empty_and_bad_counts():
    faces, owner = R.triangulate([], [])
    assert faces.shape == (0, 3) and owner.shape == (0,)
    with pytest.raises(ValueError, match="sum to 4"):
        R.triangulate([4], [0, 1, 2])


# --------------------------------------------------------------------------- stage helpers


def test_canonical_matrix_z_up_centimetres(tmp_path):
    st = S.open_stage(make_skinned_stage(tmp_path / "z.usda", up_axis="Z", meters_per_unit=None))
    c = S.canonical_matrix(st)
    # 100 units up (Z) = 1 m up (Y); +Y (depth) goes to −Z
    np.testing.assert_allclose(c[:3, :3] @ [0, 0, 100], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(c[:3, :3] @ [0, 100, 0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(c[:3, :3] @ [100, 0, 0], [1, 0, 0], atol=1e-12)
    st = S.open_stage(make_skinned_stage(tmp_path / "y.usda", meters_per_unit=1.0))
    np.testing.assert_array_equal(S.canonical_matrix(st), np.eye(4))


def test_parse_frames():
    assert S.parse_frames("1:10") == (1.0, 10.0, 1.0)
    assert S.parse_frames("0:5:0.5") == (0.0, 5.0, 0.5)
    assert S.parse_frames("7") == (7.0, 7.0, 1.0)
    for bad in ["", "a:b", "5:1", "1:5:0", "1:5:-1", "1:2:3:4"]:
        with pytest.raises(BadInputError):
            S.parse_frames(bad)


def test_frame_times(tmp_path):
    st = S.open_stage(make_skinned_stage(tmp_path / "s.usda", n_frames=10, start=1.0))  # stage 1..10
    np.testing.assert_array_equal(S.frame_times(st, np.arange(1, 11)), np.arange(1, 11))
    # animation shorter than the stage range: clamp to it
    np.testing.assert_array_equal(S.frame_times(st, [3, 4, 5, 6]), [3, 4, 5, 6])
    # no overlap: trust the animation
    np.testing.assert_array_equal(S.frame_times(st, [20, 22]), [20, 21, 22])
    np.testing.assert_array_equal(S.frame_times(st, np.arange(1, 11), "2:8:3"), [2, 5, 8])
    with pytest.raises(BadInputError, match="outside"):
        S.frame_times(st, np.arange(1, 11), "0:5")
    with pytest.raises(BadInputError, match="outside"):
        S.frame_times(st, np.arange(1, 11), "5:40")


def test_frame_times_tuples(tmp_path):
    """The API documents frames as (start, end[, step]): both tuple forms work, others are bad input."""
    st = S.open_stage(make_skinned_stage(tmp_path / "s.usda", n_frames=10, start=1.0))
    np.testing.assert_array_equal(S.frame_times(st, np.arange(1, 11), (2, 5)), [2, 3, 4, 5])
    np.testing.assert_array_equal(S.frame_times(st, np.arange(1, 11), (2, 8, 3)), [2, 5, 8])
    for bad in [(1,), (1, 2, 3, 4), ("a", "b")]:
        with pytest.raises(BadInputError, match="frames"):
            S.frame_times(st, np.arange(1, 11), bad)


def test_open_stage_errors(tmp_path):
    with pytest.raises(BadInputError, match="missing.usda: file not found"):
        S.open_stage(tmp_path / "missing.usda")
    bad = make_bad_stage(tmp_path / "junk.usda", "not_usd")
    with pytest.raises(BadInputError, match="junk.usda"):
        S.open_stage(bad)
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    with pytest.raises(BadInputError, match="notes.txt"):
        S.open_stage(txt)


# --------------------------------------------------------------------------- skinned vs BakeSkinning

FIXTURE_CASES = {
    "plain": {},
    "transforms": dict(
        parent_xform=translate(1, 2, 3) @ rot_z(0.4),
        root_xform=rot_x(0.3),
        skel_xform=translate(0, 1, 0) @ np.diag([2.0, 2.0, 2.0, 1.0]),
        mesh_xform=translate(5, 5, 5),  # ignored by skinning
        animate_root=True,
    ),
    "geom_bind": dict(geom_bind=translate(0.1, 0.2, 0) @ rot_z(0.5)),
    "mesh_joint_order": dict(mesh_joint_order=True),
    "rigid": dict(rigid=True),
    "blend_shapes": dict(blend_shapes=True),
    "z_up_cm": dict(up_axis="Z", meters_per_unit=None, height=100.0),
    "tcps30": {},
}


@pytest.mark.parametrize("case", sorted(FIXTURE_CASES))
def test_skinned_fixture_matches_bake_skinning(tmp_path, case):
    path = make_skinned_stage(tmp_path / f"{case}.usda", **FIXTURE_CASES[case])
    st = S.open_stage(path)
    if case == "tcps30":
        st.SetTimeCodesPerSecond(30.0)  # the bake layer must follow the stage's rate
    src = R.read_source(st)
    assert src.prim_path == "/World/Parent/Char"
    assert src.frames.shape == (10, len(src.rest_vertices), 3) and src.frames.dtype == np.float64
    np.testing.assert_array_equal(src.times, np.arange(1, 11))
    ref = bake_reference(st, src.prim_path, src.times, [m.prim_path for m in src.meshes])
    scale = np.abs(ref).max()
    np.testing.assert_allclose(src.frames, ref, atol=1e-6 * scale)
    assert np.abs(src.frames[-1] - src.frames[0]).max() > 0.01 * scale  # it really moves
    # frame 1 of the fixture animation is the bind pose (and the root has not moved yet):
    # the rest mesh must be what UsdSkel produces for it (blend shapes are on at frame 1)
    if case != "blend_shapes":
        np.testing.assert_allclose(src.rest_vertices, src.frames[0], atol=1e-6 * scale)
    # skeleton side info: at the bind pose, joint world transforms equal the bind transforms
    sk = src.skeleton
    assert sk.joint_names == ["J0", "J0/J1", "J0/J1/J2"]
    np.testing.assert_array_equal(sk.parents, [-1, 0, 1])
    assert sk.world.shape == (10, 3, 4, 4)
    np.testing.assert_allclose(sk.world[0], sk.bind_world, atol=1e-6 * max(1.0, scale))
    assert src.time_codes_per_second == st.GetTimeCodesPerSecond()


def test_instanced_skinned_mesh(tmp_path):
    """A skinned mesh reached through an instance proxy reads like the plain one
    (BakeSkinning cannot write into instances, so the plain stage's bake is the reference)."""
    inst = S.open_stage(make_skinned_stage(tmp_path / "inst.usda", instance_geom=True))
    src = R.read_source(inst)
    assert inst.GetPrimAtPath(src.meshes[0].prim_path).IsInstanceProxy()
    plain = S.open_stage(make_skinned_stage(tmp_path / "plain.usda"))
    ref = bake_reference(plain, "/World/Parent/Char", src.times)
    np.testing.assert_allclose(src.frames, ref, atol=1e-6)
    assert np.abs(src.frames[-1] - src.frames[0]).max() > 0.1


def test_z_up_cm_is_y_up_metres(tmp_path):
    st = S.open_stage(make_skinned_stage(tmp_path / "z.usda", up_axis="Z", meters_per_unit=None, height=100.0))
    src = R.read_source(st)
    # the 100 cm chain stands along +Z in the file: 1 m along +Y in the canonical frame
    ext = src.rest_vertices.max(0) - src.rest_vertices.min(0)
    np.testing.assert_allclose(ext, [0.2, 1.0, 0.2 * np.cos(np.pi / 6)], rtol=1e-5)
    np.testing.assert_allclose(src.skeleton.bind_world[2, :3, 3], [0, 2 / 3, 0], atol=1e-6)


def test_blend_shapes_manual_reference(tmp_path):
    """Frame 1: no joint motion, weights lift=0, bulge=0.3 → rest + 0.3/0.5 · inbetween(0.1·radial)."""
    st = S.open_stage(make_skinned_stage(tmp_path / "bs.usda", blend_shapes=True))
    src = R.read_source(st, frames="1:1")
    rest = src.rest_vertices
    radial = rest * [1.0, 0.0, 1.0]
    np.testing.assert_allclose(src.frames[0], rest + 0.3 / 0.5 * 0.1 * radial, atol=1e-6)
    # frame 3: lift weight 0.2 moves only the top ring up by 0.2·0.2 on top of the bulge
    src3 = R.read_source(st, frames="3:3")
    no_bs = R.read_source(S.open_stage(make_skinned_stage(tmp_path / "nobs.usda")), frames="3:3")
    moved = np.abs(src3.frames[0] - no_bs.frames[0]).max(1) > 1e-6
    assert moved.all()  # bulge weight is non-zero at frame 3


@pytest.mark.parametrize("path", real_stages(), ids=lambda p: p.stem)
def test_real_stage_matches_bake_skinning_and_numpy_lbs(path):
    st = S.open_stage(path)
    src = R.read_source(st)
    idx = np.unique(np.linspace(0, len(src.times) - 1, 4).astype(int))
    ref = bake_reference(st, src.prim_path, src.times[idx], [m.prim_path for m in src.meshes])
    np.testing.assert_allclose(src.frames[idx], ref, atol=1e-5)
    # an independent numpy LBS from UsdSkel's influences and skinning transforms
    from pxr import Usd, UsdGeom, UsdSkel

    cache = UsdSkel.Cache()
    root = UsdSkel.Root(st.GetPrimAtPath(src.prim_path))
    cache.Populate(root, Usd.TraverseInstanceProxies())
    t = float(src.times[idx[-1]])
    for binding in cache.ComputeSkelBindings(root, Usd.TraverseInstanceProxies()):
        skel_q = cache.GetSkelQuery(binding.GetSkeleton())
        xf = np.array(skel_q.ComputeSkinningTransforms(t)).reshape(-1, 4, 4)  # row-vector
        skel_w = np.array(UsdGeom.Xformable(skel_q.GetPrim()).ComputeLocalToWorldTransform(t))
        for q in binding.GetSkinningTargets():
            mp = str(q.GetPrim().GetPath())
            rng = next(m for m in src.meshes if m.prim_path == mp)
            ji, jw = q.ComputeJointInfluences(t)
            k = q.GetNumInfluencesPerComponent()
            ji, jw = np.asarray(ji).reshape(-1, k), np.asarray(jw, dtype=np.float64).reshape(-1, k)
            mapper = q.GetJointMapper()
            if mapper is not None and not mapper.IsIdentity():
                order = [str(j) for j in q.GetJointOrder()]
                skel_order = [str(j) for j in skel_q.GetJointOrder()]
                ji = np.array([skel_order.index(order[i]) for i in ji.ravel()]).reshape(ji.shape)
            pts = np.asarray(UsdGeom.Mesh(q.GetPrim()).GetPointsAttr().Get(t), dtype=np.float64)
            p = np.c_[pts, np.ones(len(pts))] @ np.array(q.GetGeomBindTransform(t))
            if q.IsRigidlyDeformed():
                ji, jw = np.repeat(ji, len(p), 0), np.repeat(jw, len(p), 0)
            posed = np.einsum("vk,vkj->vj", jw, np.einsum("vi,vkij->vkj", p, xf[ji])) @ skel_w
            c = S.canonical_matrix(st)
            expect = posed[:, :3] @ c[:3, :3].T + c[:3, 3]
            got = src.frames[idx[-1], rng.start:rng.start + rng.count]
            np.testing.assert_allclose(got, expect, atol=1e-5)


def test_real_rest_equals_target_copy(shared_data):
    """The shared *_target stages hold the bind pose: our rest mesh must match them."""
    from hmc_usd.usd.read_target import read_target

    for path in real_stages():
        src = R.read_source(S.open_stage(path))
        tgt_path = path.with_name(path.stem + "_target.usda")
        tgt = read_target(S.open_stage(tgt_path), f"/World/{path.stem}_Target")
        np.testing.assert_allclose(src.rest_vertices, tgt.rest_vertices, atol=1e-6)
        np.testing.assert_array_equal(src.faces, tgt.faces)


def test_source_auto_pick_skips_an_animated_target(tmp_path):
    """Two animated SkelRoots: ambiguous alone; with the other one excluded (the target),
    the remaining one is the source."""
    from pxr import Sdf

    a = make_skinned_stage(tmp_path / "a.usda")
    root = Sdf.Layer.CreateNew(str(tmp_path / "two.usda"))
    lyr = Sdf.Layer.FindOrOpen(str(a))
    root.subLayerPaths = [str(a)]
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond"):
        setattr(root, key, getattr(lyr, key))
    # A second, identical character under another name (an internal reference of the first).
    char = "/World/Parent/Char"
    spec = Sdf.CreatePrimInLayer(root, "/World/Other")
    spec.referenceList.Prepend(Sdf.Reference(str(a), char))
    root.Save()
    st = S.open_stage(tmp_path / "two.usda")
    assert R.find_sources(st) == [char, "/World/Other"]
    with pytest.raises(BadInputError, match="several animated sources"):
        R.read_source(st)
    assert R.read_source(st, exclude="/World/Other").prim_path == char
    assert R.read_source(st, exclude="/World/Parent").prim_path == "/World/Other"  # above a source
    assert R.read_source(st, exclude=char + "/Geom").prim_path == "/World/Other"  # inside a source
    # The target as the only source is still read (the caller refuses target == source).
    assert R.read_source(S.open_stage(a), exclude=char).prim_path == char


# --------------------------------------------------------------------------- point caches


def _manual_point_cache(st, mesh_paths, times):
    from pxr import UsdGeom

    out = []
    for t in times:
        chunk = []
        for mp in mesh_paths:
            mesh = UsdGeom.Mesh(st.GetPrimAtPath(mp))
            p = np.asarray(mesh.GetPointsAttr().Get(t), dtype=np.float64)
            m = np.array(mesh.ComputeLocalToWorldTransform(t))
            chunk.append((np.c_[p, np.ones(len(p))] @ m)[:, :3])
        out.append(np.concatenate(chunk))
    return np.stack(out)


def test_point_cache_single_mesh(tmp_path):
    xf = translate(0.3, 0, 0) @ rot_z(0.2)
    st = S.open_stage(make_point_cache_stage(tmp_path / "pc.usda", n_frames=8, xform=xf, animate_xform=True))
    assert R.find_sources(st) == ["/World/Cache/Mesh0"]
    src = R.read_source(st)
    np.testing.assert_array_equal(src.times, np.arange(8))
    assert src.skeleton is None
    np.testing.assert_allclose(src.frames, _manual_point_cache(st, ["/World/Cache/Mesh0"], src.times), atol=1e-6)
    # the rest: the authored default points, under the (animated) transform of the first frame
    from pxr import Usd, UsdGeom

    mesh = UsdGeom.Mesh(st.GetPrimAtPath("/World/Cache/Mesh0"))
    p = np.asarray(mesh.GetPointsAttr().Get(Usd.TimeCode.Default()), dtype=np.float64)
    m = np.array(mesh.ComputeLocalToWorldTransform(Usd.TimeCode(0.0)))
    np.testing.assert_allclose(src.rest_vertices, (np.c_[p, np.ones(len(p))] @ m)[:, :3], atol=1e-6)
    assert src.rest == "authored default points"


def test_point_cache_xform_of_meshes_and_z_up(tmp_path):
    st = S.open_stage(
        make_point_cache_stage(tmp_path / "pc2.usda", n_meshes=2, up_axis="Z", meters_per_unit=0.01)
    )
    with pytest.raises(BadInputError, match=r"/World/Cache/Mesh0, /World/Cache/Mesh1.*--source"):
        R.read_source(st)
    src = R.read_source(st, "/World/Cache", frames="2:5")
    np.testing.assert_array_equal(src.times, [2, 3, 4, 5])
    assert [m.prim_path for m in src.meshes] == ["/World/Cache/Mesh0", "/World/Cache/Mesh1"]
    assert src.meshes[1].start == src.meshes[0].count
    assert src.meshes[1].face_start == src.meshes[0].face_count
    ref = _manual_point_cache(st, ["/World/Cache/Mesh0", "/World/Cache/Mesh1"], src.times)
    ref = np.stack([ref[..., 0], ref[..., 2], -ref[..., 1]], -1) * 0.01
    np.testing.assert_allclose(src.frames, ref, atol=1e-8)
    # local_to_canonical maps the authored (default) points onto the rest mesh
    from pxr import Usd, UsdGeom

    for m in src.meshes:
        attr = UsdGeom.Mesh(st.GetPrimAtPath(m.prim_path)).GetPointsAttr()
        pts = np.asarray(attr.Get(Usd.TimeCode.Default()), dtype=float)
        L = m.local_to_canonical
        np.testing.assert_allclose(
            pts @ L[:3, :3].T + L[:3, 3], src.rest_vertices[m.start:m.start + m.count], atol=1e-9
        )


# --------------------------------------------------------------------------- bad inputs


def test_no_animation(tmp_path):
    st = S.open_stage(make_bad_stage(tmp_path / "na.usda", "no_animation"))
    assert R.find_sources(st) == []
    with pytest.raises(BadInputError, match="no animated source"):
        R.read_source(st)
    with pytest.raises(BadInputError, match=r"/World/Parent/Char: .*no animation"):
        R.read_source(st, "/World/Parent/Char")


def test_static_mesh_is_not_an_animation(tmp_path):
    st = S.open_stage(make_target_stage(tmp_path / "static.usda", "prism"))
    with pytest.raises(BadInputError, match="no animation"):
        R.read_source(st, "/World/Target")


def test_nan_source_points(tmp_path):
    st = S.open_stage(make_bad_stage(tmp_path / "nan.usda", "nan_source"))
    with pytest.raises(BadInputError, match=r"nan.usda:/World/Cache/Mesh0: .*NaN"):
        R.read_source(st)


def test_empty_source_mesh(tmp_path):
    st = S.open_stage(make_bad_stage(tmp_path / "e.usda", "empty_mesh"))
    with pytest.raises(BadInputError, match=r"/World/Target/Body: .*empty"):
        R.read_source(st, "/World/Target")


def test_missing_source_prim_and_frames_out_of_range(tmp_path):
    st = S.open_stage(make_skinned_stage(tmp_path / "s.usda"))
    with pytest.raises(BadInputError, match=r"s.usda:/World/Nope: source prim not found"):
        R.read_source(st, "/World/Nope")
    with pytest.raises(BadInputError, match="use --source /World/Parent/Char"):
        R.read_source(st, "/World/Parent/Char/Geom/Body")
    with pytest.raises(BadInputError, match="outside"):
        R.read_source(st, frames="1:500")


# --------------------------------------------------------------------------- speed


@pytest.mark.slow
def test_read_speed_20k_vertices_120_frames(tmp_path):
    path = make_skinned_stage(
        tmp_path / "big.usda", n_sides=100, n_rings=200, n_joints=20, n_frames=120,
        animate_root=True, up_axis="Z", meters_per_unit=None,  # per-frame transforms + unit change
    )
    st = S.open_stage(path)
    R.read_source(st, frames="1:2")  # warm caches
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        src = R.read_source(st)
        best = min(best, time.perf_counter() - t0)
    assert src.frames.shape == (120, 20000, 3)
    # measured ~0.19 s on the shared 2-core machine; the goal is "well under 0.5 s"
    assert best < 0.5, f"reading took {best:.3f} s"
