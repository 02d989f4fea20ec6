"""Tests of hmc_usd.usd.write: the points layer, the UsdSkel rig layer, shots, atomicity.

The stages are built here with pxr (no dependence on the readers): a Z-up,
centimetre stage with a target Xform holding a non-uniformly scaled Mesh and
an instanced Mesh, so the canonical ↔ local conversion, un-instancing and the
rig's skeleton space are all exercised.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

from hmc_usd.errors import BadInputError
from hmc_usd.geometry.skinning import lbs
from hmc_usd.structures import MeshRange, MethodOutput, TargetCharacter
from hmc_usd.geometry.skinning import top_k_influences
from hmc_usd.usd.write import write_result

TARGET = "/World/Char"
BODY = "/World/Char/Body"
PROP = "/World/Char/Prop/Geo"  # an instance proxy on the input stage
TIMES = np.arange(1.0, 11.0)


def _canonical_from_world(up_axis: str, meters_per_unit: float) -> np.ndarray:
    """Independent reference of the canonical frame: rotate Z-up to Y-up, then scale to metres."""
    u = np.eye(4)
    if up_axis == "Z":
        u[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # −90° about X
    return np.diag([meters_per_unit] * 3 + [1.0]) @ u


def _cylinder(rings: int, around: int, radius: float, height: float):
    """(V, 3) points on a Z-up cylinder and its quad faces (counts, indices)."""
    a = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    z = np.linspace(0.0, height, rings)
    pts = np.array([[radius * np.cos(t) * (1 + 0.2 * np.sin(3 * h / height)), radius * np.sin(t), h] for h in z for t in a])
    idx = []
    for r in range(rings - 1):
        for i in range(around):
            j = (i + 1) % around
            idx += [r * around + i, r * around + j, (r + 1) * around + j, (r + 1) * around + i]
    return pts, [4] * ((rings - 1) * around), idx


def _box(size: float):
    c = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64) * size
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    return c, [4] * 6, [i for q in quads for i in q]


def _mesh(stage, path, pts, counts, idx, normals=False):
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(idx)
    mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32))))
    if normals:
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.tile(np.float32([0, 0, 1]), (len(pts), 1))))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    return mesh


@dataclass
class Case:
    input_path: Path
    stage: Usd.Stage
    target: TargetCharacter
    output: MethodOutput
    times: np.ndarray
    height: float
    u: np.ndarray


def build_input(path: Path, root_scale=None, up_axis: str = "Z") -> Path:
    """Write the input stage (Z-up, cm, 30 tcps) with a two-mesh target, one mesh instanced."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, up_axis)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetTimeCodesPerSecond(30)
    stage.SetFramesPerSecond(30)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(10)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    world.AddTranslateOp().Set(Gf.Vec3d(10, 0, 5))
    char = UsdGeom.Xform.Define(stage, TARGET)
    char.AddTranslateOp().Set(Gf.Vec3d(5, 2, 0))
    char.AddRotateZOp().Set(30.0)
    if root_scale is not None:  # non-uniform: the rig then skins in the canonical frame
        char.AddScaleOp().Set(Gf.Vec3f(*root_scale))
    body = _mesh(stage, BODY, *_cylinder(8, 10, 20.0, 170.0), normals=True)
    body.AddTranslateOp().Set(Gf.Vec3d(0, 0, 10))
    body.AddRotateXOp().Set(10.0)
    body.AddScaleOp().Set(Gf.Vec3f(1.0, 1.2, 1.0))
    proto = stage.CreateClassPrim("/Proto")
    _mesh(stage, "/Proto/Geo", *_box(15.0))
    prop = UsdGeom.Xform.Define(stage, "/World/Char/Prop")
    prop.GetPrim().GetReferences().AddInternalReference(proto.GetPath())
    prop.GetPrim().SetInstanceable(True)
    prop.AddTranslateOp().Set(Gf.Vec3d(25, 0, 120))
    prop.AddRotateYOp().Set(-20.0)
    stage.GetRootLayer().Save()
    return path


def random_rigid(rng, centroids: np.ndarray, t_count: int, angle: float, shift: float) -> np.ndarray:
    """(T, P, 4, 4) rigid transforms rotating each part about its centroid, plus a drift."""
    p_count = len(centroids)
    out = np.tile(np.eye(4), (t_count, p_count, 1, 1))
    axes = rng.normal(size=(p_count, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    drift = rng.normal(size=(p_count, 3)) * shift
    for t in range(t_count):
        s = (t + 1) / t_count
        for j in range(p_count):
            r = np.array(Gf.Matrix3d(Gf.Rotation(Gf.Vec3d(*axes[j]), angle * s)).GetTranspose())  # column form
            out[t, j, :3, :3] = r
            out[t, j, :3, 3] = centroids[j] - r @ centroids[j] + drift[j] * s
    return out


def build_case(tmp: Path, p_count: int = 6, seed: int = 0, root_scale=None, up_axis: str = "Z") -> Case:
    """The input stage on disk plus a hand-made TargetCharacter and MethodOutput."""
    input_path = build_input(tmp / "input.usda", root_scale, up_axis)
    stage = Usd.Stage.Open(str(input_path))
    u = _canonical_from_world(up_axis, 0.01)
    meshes, rest, start = [], [], 0
    for path in (BODY, PROP):
        prim = stage.GetPrimAtPath(path)
        world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())).T
        l2c = u @ world
        local = np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(), dtype=np.float64)
        rest.append(local @ l2c[:3, :3].T + l2c[:3, 3])
        meshes.append(MeshRange(path, start, len(local), local_to_canonical=l2c))
        start += len(local)
    rest = np.concatenate(rest)
    target = TargetCharacter(TARGET, rest, np.zeros((0, 3), np.int64), meshes, instance_roots=["/World/Char/Prop"])
    rng = np.random.default_rng(seed)
    centres = rest[rng.choice(len(rest), p_count, replace=False)]
    d2 = ((rest[:, None, :] - centres[None]) ** 2).sum(-1)
    w = np.exp(-d2 / (0.3 ** 2))
    w = (w / w.sum(1, keepdims=True)).astype(np.float32)
    xforms = random_rigid(rng, centres, len(TIMES), angle=25.0, shift=0.05)
    points = lbs(rest, w, xforms)
    output = MethodOutput(points, w, xforms, info={"method": "test"})
    height = float(np.ptp(rest, axis=0).max())  # the character's size (tolerances scale with it)
    return Case(input_path, stage, target, output, TIMES.copy(), height, u)


def write_case(case: Case, out: Path, **kw) -> dict:
    kw.setdefault("source_prim", "/World/Source")
    kw.setdefault("provenance", {"method": "test", "modelChecksum": "sha256:abc"})
    kw.setdefault("top_k", 4)  # fewer than the case's 6 parts: truncation is exercised
    return write_result(str(out), case.stage, case.target, case.output, case.times, **kw)


def canonical_points(stage: Usd.Stage, path: str, t: float, u: np.ndarray) -> np.ndarray:
    """World-space points of a composed Mesh at t, in the canonical frame, float64."""
    prim = stage.GetPrimAtPath(path)
    local = np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(Usd.TimeCode(t)), dtype=np.float64)
    world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(t)))
    w = local @ world[:3, :3] + world[3, :3]  # Gf is row-vector
    return w @ u[:3, :3].T + u[:3, 3]


def sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def validation_errors(stage) -> list:
    from pxr import UsdValidation

    ctx = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    errors = ctx.Validate(stage)
    return [e.GetMessage() for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error]


@pytest.fixture
def case(tmp_path) -> Case:
    return build_case(tmp_path)


# --------------------------------------------------------------------------- points layer


@pytest.mark.parametrize("ext", [".usdc", ".usda"])
def test_points_round_trip(case, tmp_path, ext):
    before = sha(case.input_path)
    info = write_case(case, tmp_path / f"out{ext}", shot_path=str(tmp_path / "shot.usda"))
    assert sha(case.input_path) == before
    assert info["result"] == str((tmp_path / f"out{ext}").resolve()) and info["rig"] is None
    shot = Usd.Stage.Open(info["shot"])
    assert UsdGeom.GetStageUpAxis(shot) == "Z" and UsdGeom.GetStageMetersPerUnit(shot) == 0.01
    tol = 1e-5 * case.height
    for m in case.target.meshes:
        prim = shot.GetPrimAtPath(m.prim_path)
        assert prim and not prim.IsInstanceProxy(), m.prim_path
        pts_attr = UsdGeom.Mesh(prim).GetPointsAttr()
        assert pts_attr.GetTimeSamples() == list(case.times)
        for ti, t in enumerate(case.times):
            got = canonical_points(shot, m.prim_path, t, case.u)
            want = case.output.points[ti, m.start : m.start + m.count]
            assert np.abs(got - want).max() < tol, (m.prim_path, t)
            ext_ref = UsdGeom.PointBased.ComputeExtent(pts_attr.Get(t))
            assert np.array_equal(np.array(UsdGeom.Mesh(prim).GetExtentAttr().Get(t)), np.array(ext_ref))
    # Stale authored normals are blocked (both their default and any weaker samples).
    assert UsdGeom.Mesh(shot.GetPrimAtPath(BODY)).GetNormalsAttr().Get(1) is None
    assert shot.GetPrimAtPath("/World/Char/Prop").IsInstanceable() is False


def test_layer_alone_is_only_overs(case, tmp_path):
    write_case(case, tmp_path / "out.usda")
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "out.usda"))
    specs = []
    layer.Traverse(layer.pseudoRoot.path, lambda p: specs.append(p) if p.IsPrimPath() else None)
    assert specs and all(layer.GetPrimAtPath(p).specifier == Sdf.SpecifierOver for p in specs)


def test_metadata_and_provenance(case, tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    import hmc_usd

    sub = tmp_path / "sub"
    sub.mkdir()
    (tmp_path / "shots").mkdir()
    info = write_case(case, sub / "out.usdc", shot_path=str(tmp_path / "shots" / "shot.usda"))
    inp = Sdf.Layer.FindOrOpen(str(case.input_path))
    for key in ("result", "shot"):
        layer = Sdf.Layer.FindOrOpen(info[key])
        assert layer.timeCodesPerSecond == inp.timeCodesPerSecond == 30
        assert layer.framesPerSecond == 30
        assert layer.startTimeCode == 1 and layer.endTimeCode == 10
        assert layer.pseudoRoot.GetInfo("upAxis") == "Z"
        assert layer.pseudoRoot.GetInfo("metersPerUnit") == 0.01
    shot = Sdf.Layer.FindOrOpen(info["shot"])
    assert list(shot.subLayerPaths) == ["../sub/out.usdc", "../input.usda"]
    assert shot.defaultPrim == "World"
    prov = Sdf.Layer.FindOrOpen(info["result"]).customLayerData["hmcUsd"]
    assert prov["version"] == hmc_usd.__version__
    assert prov["method"] == "test" and prov["modelChecksum"] == "sha256:abc"
    assert prov["sourcePrim"] == "/World/Source" and prov["targetPrim"] == TARGET
    assert list(prov["frameRange"]) == [1.0, 10.0] and prov["frameCount"] == 10
    assert prov["date"] == "2023-11-14T22:13:20Z"
    assert prov["topK"] == 4 and prov["parts"] == 6


@pytest.mark.parametrize("ext", [".usdc", ".usda"])
def test_deterministic_bytes(case, tmp_path, monkeypatch, ext):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    a = write_case(case, tmp_path / f"a{ext}", rig=True)
    b = write_case(case, tmp_path / f"b{ext}", rig=True)
    assert sha(a["result"]) == sha(b["result"])
    assert sha(a["rig"]) == sha(b["rig"])


def test_part_primvars_and_schema(case, tmp_path):
    info = write_case(case, tmp_path / "out.usdc", shot_path=str(tmp_path / "shot.usda"), top_k=3)
    shot = Usd.Stage.Open(info["shot"])
    w = case.output.part_weights.astype(np.float64)
    for m in case.target.meshes:
        prim = shot.GetPrimAtPath(m.prim_path)
        assert prim.HasAPI("HmcPartSkinningAPI")
        api = UsdGeom.PrimvarsAPI(prim)
        pi, pw = api.GetPrimvar("hmc:partIndices"), api.GetPrimvar("hmc:partWeights")
        assert pi.GetInterpolation() == pw.GetInterpolation() == UsdGeom.Tokens.vertex
        assert pi.GetElementSize() == pw.GetElementSize() == 3
        idx = np.array(pi.Get()).reshape(-1, 3)
        wts = np.array(pw.Get()).reshape(-1, 3)
        # Brute-force reference: per vertex, the 3 heaviest parts, renormalised.
        for i in range(m.count):
            row = w[m.start + i]
            best = sorted(range(len(row)), key=lambda j: (-row[j], j))[:3]
            assert list(idx[i]) == best
            np.testing.assert_allclose(wts[i], row[best] / row[best].sum(), rtol=1e-6)


def test_top_k_matches_usdskel():
    rng = np.random.default_rng(3)
    w = rng.random((50, 7))
    w /= w.sum(1, keepdims=True)
    idx, kept, trunc = top_k_influences(w, 4)
    ji = Vt.IntArray.FromNumpy(np.tile(np.arange(7, dtype=np.int32), 50))
    jw = Vt.FloatArray.FromNumpy(w.astype(np.float32).ravel())
    assert UsdSkel.SortInfluences(ji, jw, 7)
    assert UsdSkel.ResizeInfluences(ji, 7, 4) and UsdSkel.ResizeInfluences(jw, 7, 4)
    assert UsdSkel.NormalizeWeights(jw, 4)
    np.testing.assert_array_equal(idx, np.array(ji).reshape(50, 4))
    np.testing.assert_allclose(kept, np.array(jw).reshape(50, 4), rtol=1e-6)
    np.testing.assert_allclose(trunc, 1 - np.sort(w, 1)[:, -4:].sum(1), atol=1e-12)
    # Fewer parts than k: k shrinks, nothing is truncated.
    idx2, kept2, trunc2 = top_k_influences(w[:, :2] / w[:, :2].sum(1, keepdims=True), 4)
    assert idx2.shape == (50, 2) and np.all(trunc2 < 1e-12)


# --------------------------------------------------------------------------- rig layer


def skinned_canonical(stage, t: float, u: np.ndarray) -> dict:
    return skinned_canonical_at(stage, TARGET, t, u)


def skinned_canonical_at(stage, root_path: str, t: float, u: np.ndarray) -> dict:
    """UsdSkel's own skinning of every bound mesh at t → {mesh path: (n, 3) canonical points}.

    (``UsdSkel.BakeSkinning`` into the session layer is not usable as the
    reference here: it re-reads ``points`` after writing earlier frames, so
    from the second frame on it skins already-skinned points.)
    """
    root = UsdSkel.Root(stage.GetPrimAtPath(root_path))
    assert root, root_path
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    out = {}
    for binding in cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate):
        skel_q = cache.GetSkelQuery(binding.GetSkeleton())
        xforms = skel_q.ComputeSkinningTransforms(Usd.TimeCode(t))
        skel_world = np.array(UsdGeom.Xformable(binding.GetSkeleton().GetPrim()).ComputeLocalToWorldTransform(t))
        for skin_q in binding.GetSkinningTargets():
            prim = skin_q.GetPrim()
            pts = Vt.Vec3fArray(UsdGeom.Mesh(prim).GetPointsAttr().Get(Usd.TimeCode(t)))
            assert skin_q.ComputeSkinnedPoints(xforms, pts, Usd.TimeCode(t))
            w = np.array(pts, dtype=np.float64) @ skel_world[:3, :3] + skel_world[3, :3]
            out[str(prim.GetPath())] = w @ u[:3, :3].T + u[:3, 3]
    return out


def test_rig_layer_structure(case, tmp_path):
    info = write_case(case, tmp_path / "out.usdc", rig=True, shot_path=str(tmp_path / "shot.usda"))
    assert Path(info["rig"]).name == "out.rig.usdc" and Path(info["shot_rig"]).name == "shot.rig.usda"
    rig_shot = Usd.Stage.Open(info["shot_rig"])
    points_shot = Usd.Stage.Open(info["shot"])
    root = rig_shot.GetPrimAtPath(TARGET)
    assert root.IsA(UsdSkel.Root)
    skel = UsdSkel.Skeleton(rig_shot.GetPrimAtPath(TARGET + "/HmcSkeleton"))
    assert len(skel.GetJointsAttr().Get()) == 6
    for m in case.target.meshes:
        rp = rig_shot.GetPrimAtPath(m.prim_path)
        pp = points_shot.GetPrimAtPath(m.prim_path)
        # Never time-sampled points together with a skel binding on one mesh.
        assert UsdGeom.Mesh(rp).GetPointsAttr().GetNumTimeSamples() == 0
        assert UsdSkel.BindingAPI(rp).GetSkeletonRel().GetTargets() == [skel.GetPath()]
        assert rp.HasAPI(UsdSkel.BindingAPI) and rp.HasAPI("HmcPartSkinningAPI")
        assert not pp.HasAPI(UsdSkel.BindingAPI) and not pp.GetRelationship("skel:skeleton")
        assert UsdGeom.Mesh(pp).GetPointsAttr().GetNumTimeSamples() == len(TIMES)
    assert not points_shot.GetPrimAtPath(TARGET).IsA(UsdSkel.Root)


@pytest.mark.parametrize("p_count, root_scale", [(3, None), (6, None), (3, (1.0, 1.5, 0.8)), (6, (1.0, 1.5, 0.8))])
def test_rig_reproduces_points(tmp_path, p_count, root_scale):
    """UsdSkel's evaluation of the rig vs the points output.

    Bound: with w̃ the renormalised top-k weights and τ_i the truncated mass of
    vertex i, p_i − p̃_i = τ_i (mean_rest M_j v_i − mean_top M_j v_i), hence
    ‖p_i − p̃_i‖ ≤ τ_i · max_{j,l} ‖M_j v_i − M_l v_i‖; exact (float error) when P ≤ k.
    """
    case = build_case(tmp_path, p_count=p_count, seed=p_count, root_scale=root_scale)
    info = write_case(case, tmp_path / "out.usdc", rig=True, shot_path=str(tmp_path / "shot.usda"), top_k=4)
    stage = Usd.Stage.Open(info["shot_rig"])
    skel = UsdGeom.Xformable(stage.GetPrimAtPath(TARGET + "/HmcSkeleton"))
    # Similar root: skeleton in root space (no transform); sheared root: canonical-frame skeleton.
    assert bool(skel.GetOrderedXformOps()) == (root_scale is not None)
    rest = case.target.rest_vertices
    w = case.output.part_weights.astype(np.float64)
    _, _, trunc = top_k_influences(w, 4)
    float_tol = 1e-5 * case.height
    worst = 0.0
    for ti, t in enumerate(case.times):
        moved = np.einsum("pab,vb->vpa", case.output.part_transforms[ti, :, :3, :3], rest) + case.output.part_transforms[ti, :, :3, 3]
        diam = np.linalg.norm(moved[:, :, None] - moved[:, None, :], axis=-1).max(axis=(1, 2))
        bound = trunc * diam + float_tol
        skinned = skinned_canonical(stage, t, case.u)
        assert sorted(skinned) == sorted(m.prim_path for m in case.target.meshes)
        for m in case.target.meshes:
            got = skinned[m.prim_path]
            sl = slice(m.start, m.start + m.count)
            err = np.linalg.norm(got - case.output.points[ti, sl], axis=1)
            assert np.all(err <= bound[sl]), (m.prim_path, t, (err - bound[sl]).max())
            worst = max(worst, err.max())
    if p_count <= 4:
        assert worst < float_tol
    else:
        assert trunc.max() > 1e-3  # the case really truncates
    assert abs(info["rig_max_error"] - worst) < float_tol


@pytest.mark.parametrize("animated", ["root", "mesh"])
def test_rig_skeleton_space_is_read_at_the_rest_time(tmp_path, animated):
    """The rig's canonical → root transform K comes from the reader, at the rest time.

    Frames 5..10 of a stage whose range starts at 1 (the rest time).  An animated root
    cancels out of K (the mesh moves with it); an animated *mesh* transform does not:
    the writer used to compute K at ``times[0]`` (5) against ``local_to_canonical``
    read at 1, so the whole rig was off by the mesh's motion between the two.
    """
    from hmc_usd.usd.read_target import read_target

    path = build_input(tmp_path / "input.usda")
    layer = Sdf.Layer.FindOrOpen(str(path))
    stage = Usd.Stage.Open(layer)
    prim = stage.GetPrimAtPath(TARGET if animated == "root" else BODY)
    op = UsdGeom.Xformable(prim).GetOrderedXformOps()[0]  # the first translate
    start = op.Get()
    for t in (1.0, 10.0):
        op.Set(start + Gf.Vec3d(0.0, 40.0 * (t - 1.0) / 9.0, 0.0), Usd.TimeCode(t))
    layer.Save()
    stage = Usd.Stage.Open(str(path))
    target = read_target(stage, TARGET)
    times = TIMES[4:]
    rng = np.random.default_rng(1)
    rest = target.rest_vertices
    centres = rest[rng.choice(len(rest), 3, replace=False)]
    w = np.exp(-((rest[:, None, :] - centres[None]) ** 2).sum(-1) / 0.3 ** 2)
    w = (w / w.sum(1, keepdims=True)).astype(np.float32)
    xforms = random_rigid(rng, centres, len(times), angle=20.0, shift=0.05)
    output = MethodOutput(lbs(rest, w, xforms), w, xforms)
    info = write_result(str(tmp_path / "out.usdc"), stage, target, output, times, source_prim="/S", provenance={},
                        rig=True, shot_path=str(tmp_path / "shot.usda"))
    shot = Usd.Stage.Open(info["shot_rig"])
    u = _canonical_from_world("Z", 0.01)
    size = float(np.ptp(rest, axis=0).max())
    for ti, t in enumerate(times):
        # K · K⁻¹ from the skeleton's world at t: with the root animated the skeleton moves
        # with it, so compare in the root's rest-time frame.
        skinned = skinned_canonical(shot, t, u)
        root_t = np.array(UsdGeom.Xformable(shot.GetPrimAtPath(TARGET)).ComputeLocalToWorldTransform(t))
        root_1 = np.array(UsdGeom.Xformable(shot.GetPrimAtPath(TARGET)).ComputeLocalToWorldTransform(1.0))
        back = np.linalg.inv(root_t) @ root_1  # row-vector: undo the root's motion since the rest time
        for m in target.meshes:
            got = skinned[m.prim_path]
            world = (got - u[:3, 3]) @ np.linalg.inv(u[:3, :3]).T
            world = world @ back[:3, :3] + back[3, :3]
            got = world @ u[:3, :3].T + u[:3, 3]
            err = np.abs(got - output.points[ti, m.start : m.start + m.count]).max()
            assert err < 1e-5 * size, (animated, t, m.prim_path, err)


def test_write_context_is_captured_by_the_reader(tmp_path):
    """read_target captures what the writer needs (normals to block, K, rig-ability) at the rest
    time; the writer then uses that, not the live stage."""
    from hmc_usd.structures import AuthoredAttribute
    from hmc_usd.usd.read_target import read_target

    stage = Usd.Stage.Open(str(build_input(tmp_path / "input.usda")))
    target = read_target(stage, TARGET)
    ctx = target.write_context
    assert ctx.rest_time == 1.0 and ctx.can_hold_rig and len(ctx.meshes) == len(target.meshes) == 2
    body, prop = ctx.meshes
    assert body.stale_normals == (AuthoredAttribute("normals", "normal3f[]", False),) and prop.stale_normals == ()
    assert body.skinning_relationships == () and prop.rig_stale_attributes == ()
    root_world = np.array(UsdGeom.Xformable(stage.GetPrimAtPath(TARGET)).ComputeLocalToWorldTransform(1.0)).T
    np.testing.assert_allclose(ctx.canonical_to_root, np.linalg.inv(_canonical_from_world("Z", 0.01) @ root_world),
                               atol=1e-12)
    assert not read_target(stage, BODY).write_context.can_hold_rig
    # The live stage loses its normals after the read: the written layer still blocks them.
    stage.GetPrimAtPath(BODY).RemoveProperty("normals")
    n, v, t = len(target.rest_vertices), target.rest_vertices, np.tile(np.eye(4), (2, 1, 1, 1))
    out = MethodOutput(np.stack([v, v]), np.ones((n, 1), np.float32), t)
    info = write_result(str(tmp_path / "o.usda"), stage, target, out, TIMES[:2], source_prim="/S", provenance={})
    written = Sdf.Layer.FindOrOpen(info["result"])
    spec = written.GetAttributeAtPath(BODY + ".normals")
    assert spec is not None and spec.default == Sdf.ValueBlock()


def test_validation_clean(case, tmp_path):
    info = write_case(case, tmp_path / "out.usdc", rig=True, shot_path=str(tmp_path / "shot.usda"))
    base = validation_errors(Usd.Stage.Open(str(case.input_path)))
    assert base == []
    for key in ("shot", "shot_rig"):
        assert validation_errors(Usd.Stage.Open(info[key])) == [], key
    # Negative control: the validators do see a skel binding outside a SkelRoot.
    broken = Usd.Stage.Open(info["shot_rig"])
    Sdf.CreatePrimInLayer(broken.GetSessionLayer(), TARGET).typeName = "Xform"
    assert any("SkelRoot" in e for e in validation_errors(broken))


def test_rig_refused_for_mesh_target(case, tmp_path):
    t = case.target
    mesh_target = TargetCharacter(BODY, t.rest_vertices[: t.meshes[0].count], t.faces, [t.meshes[0]])
    out = MethodOutput(case.output.points[:, : t.meshes[0].count], case.output.part_weights[: t.meshes[0].count], case.output.part_transforms)
    with pytest.raises(BadInputError, match="SkelRoot"):
        write_result(str(tmp_path / "o.usdc"), case.stage, mesh_target, out, case.times, source_prim="/S", provenance={}, rig=True)
    # Points alone are fine for a Mesh target.
    write_result(str(tmp_path / "o.usdc"), case.stage, mesh_target, out, case.times, source_prim="/S", provenance={})


def test_rig_refused_for_a_singular_target_transform(tmp_path):
    """A zero-scaled target prim above a mesh that resets the xform stack: the points layer
    is written, a rig (whose skeleton would live in that space) is refused in one line."""
    from hmc_usd.usd.read_target import read_target

    stage = Usd.Stage.CreateNew(str(tmp_path / "in.usda"))
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(2)
    UsdGeom.Xform.Define(stage, "/Char").AddScaleOp().Set(Gf.Vec3f(0.0, 0.0, 0.0))
    mesh = _mesh(stage, "/Char/Body", *_box(1.0))
    mesh.SetResetXformStack(True)
    stage.GetRootLayer().Save()
    target = read_target(stage, "/Char")
    assert target.write_context.canonical_to_root is None and target.write_context.can_hold_rig
    v = target.rest_vertices
    out = MethodOutput(np.stack([v, v]), np.ones((len(v), 1), np.float32), np.tile(np.eye(4), (2, 1, 1, 1)))
    kw = dict(source_prim="/S", provenance={})
    with pytest.raises(BadInputError, match="invertible"):
        write_result(str(tmp_path / "o.usda"), stage, target, out, np.array([1.0, 2.0]), rig=True, **kw)
    write_result(str(tmp_path / "o.usda"), stage, target, out, np.array([1.0, 2.0]), **kw)


# --------------------------------------------------------------------------- safety


def test_unwritable_output(case, tmp_path):
    before = sha(case.input_path)
    listing = sorted(os.listdir(tmp_path))
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    with pytest.raises(BadInputError, match="afile"):
        write_case(case, blocker / "out.usdc")
    with pytest.raises(BadInputError, match="missing"):
        write_case(case, tmp_path / "missing" / "out.usdc")
    # A writable result but an unwritable shot: nothing at all is written.
    with pytest.raises(BadInputError, match="afile"):
        write_case(case, tmp_path / "out.usdc", shot_path=str(blocker / "shot.usda"))
    assert sorted(os.listdir(tmp_path)) == sorted(listing + ["afile"])
    if os.geteuid() != 0:  # root ignores directory permissions
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            with pytest.raises(BadInputError, match="ro"):
                write_case(case, ro / "out.usdc")
            assert os.listdir(ro) == []
        finally:
            ro.chmod(0o755)
    assert sha(case.input_path) == before


def test_refuses_to_overwrite_input(case, tmp_path):
    before = sha(case.input_path)
    with pytest.raises(BadInputError, match="input"):
        write_case(case, case.input_path)
    with pytest.raises(BadInputError, match="input"):
        write_case(case, tmp_path / "o.usdc", shot_path=str(case.input_path))
    assert sha(case.input_path) == before


def test_rewrite_same_path_reloads(case, tmp_path):
    out = tmp_path / "out.usdc"
    write_case(case, out)
    layer = Sdf.Layer.FindOrOpen(str(out))
    shifted = MethodOutput(case.output.points + 1.0, case.output.part_weights, case.output.part_transforms)
    write_result(str(out), case.stage, case.target, shifted, case.times, source_prim="/S", provenance={})
    attr = layer.GetAttributeAtPath(BODY + ".points")
    m = case.target.meshes[0]
    local = np.array(layer.QueryTimeSample(attr.path, 1.0))
    want = (shifted.points[0, : m.count] @ np.linalg.inv(m.local_to_canonical)[:3, :3].T) + np.linalg.inv(m.local_to_canonical)[:3, 3]
    np.testing.assert_allclose(local, want, atol=1e-3)


def test_shot_sublayers_resolve_through_a_symlinked_directory(case, tmp_path):
    """Studios reach shot folders through symlinks: the shot's relative sublayer paths must
    resolve from the path the shot is opened by (USD anchors them lexically)."""
    (tmp_path / "elsewhere" / "deeper" / "shots").mkdir(parents=True)
    (tmp_path / "show").mkdir()
    (tmp_path / "show" / "shots").symlink_to(tmp_path / "elsewhere" / "deeper" / "shots")
    (tmp_path / "show" / "cache").mkdir()
    shot = tmp_path / "show" / "shots" / "shot.usda"
    write_case(case, tmp_path / "show" / "cache" / "out.usdc", shot_path=str(shot))
    stage = Usd.Stage.Open(str(shot))
    stack = [os.path.realpath(lyr.realPath) for lyr in stage.GetLayerStack(includeSessionLayers=False)]
    assert os.path.realpath(tmp_path / "show" / "cache" / "out.usdc") in stack
    assert os.path.realpath(case.input_path) in stack
    assert stage.GetPrimAtPath(BODY).GetAttribute("points").GetNumTimeSamples() == len(case.times)


def test_bad_output_extension(case, tmp_path):
    with pytest.raises(BadInputError, match="must end in"):
        write_case(case, tmp_path / "out.abc")


# --------------------------------------------------------------------------- real data


@pytest.mark.real
def test_real_stage_rest_pose(shared_data, tmp_path):
    """The readers' output on a real shot, the rest-pose baseline, points + rig + shots."""
    from hmc_usd.methods.rest_pose import RestPose
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.read_target import read_target
    from hmc_usd.usd.stage import canonical_matrix

    path = shared_data / "stages" / "cesium_to_riggedfigure.usda"
    before = {p: sha(p) for p in [path, *sorted((shared_data / "real").glob("*.usda"))]}
    stage = Usd.Stage.Open(str(path))
    src = read_source(stage)
    tgt = read_target(stage, "/World/RiggedFigure_Target")
    out = RestPose().retarget(src.rest_vertices, src.faces, src.frames, tgt.rest_vertices, tgt.faces)
    info = write_result(
        str(tmp_path / "out.usdc"), stage, tgt, out, src.times, source_prim=src.prim_path,
        provenance={"method": "rest-pose"}, rig=True, shot_path=str(tmp_path / "shot.usda"),
    )
    assert {p: sha(p) for p in before} == before
    u = canonical_matrix(stage)
    size = float(np.ptp(tgt.rest_vertices, axis=0).max())
    for key in ("shot", "shot_rig"):
        shot = Usd.Stage.Open(info[key])
        assert validation_errors(shot) == [], key
        assert shot.GetTimeCodesPerSecond() == stage.GetTimeCodesPerSecond()
        for t in src.times[[0, len(src.times) // 2, -1]]:
            skinned = skinned_canonical_at(shot, tgt.prim_path, t, u) if key == "shot_rig" else None
            for m in tgt.meshes:
                got = skinned[m.prim_path] if skinned else canonical_points(shot, m.prim_path, t, u)
                assert np.abs(got - tgt.rest_vertices[m.start : m.start + m.count]).max() < 1e-5 * size, (key, t)
                assert shot.GetPrimAtPath(m.prim_path).HasAPI("HmcPartSkinningAPI")
    assert info["rig_max_error"] < 1e-5 * size  # one part: the rig is exact


@pytest.mark.real
@pytest.mark.parametrize("name", ["RiggedFigure", "CesiumMan"])
def test_rigged_target_is_read_in_bind_pose_and_unskinned(shared_data, tmp_path, name):
    """A target that UsdSkel skins (and animates): read upright in its bind pose, written
    so that its own skeleton never deforms our points a second time (points and rig shots).

    Reference: the unrigged ``_target`` copy of the same character (its bind pose).
    """
    from hmc_usd.methods.rest_pose import RestPose
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.read_target import read_target
    from hmc_usd.usd.stage import canonical_matrix

    real = shared_data / "real"
    source_name = "RiggedSimple"
    root = Sdf.Layer.CreateNew(str(tmp_path / "shot_in.usda"))
    root.subLayerPaths = [str(real / f"{name}.usda"), str(real / f"{source_name}.usda")]
    ref = Sdf.Layer.FindOrOpen(str(real / f"{source_name}.usda"))
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "framesPerSecond"):
        setattr(root, key, getattr(ref, key))
    root.defaultPrim = "World"
    stage = Usd.Stage.Open(root)
    ref_stage = Usd.Stage.Open(ref)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.GetStageUpAxis(ref_stage))
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.GetStageMetersPerUnit(ref_stage))
    root.Save()
    prim = f"/World/{name}"
    tgt = read_target(stage, prim)
    unrigged = read_target(Usd.Stage.Open(str(real / f"{name}_target.usda")), f"/World/{name}_Target")
    size = float(np.ptp(unrigged.rest_vertices, axis=0).max())
    assert np.abs(tgt.rest_vertices - unrigged.rest_vertices).max() < 1e-5 * size
    assert all(m.skel_bound for m in tgt.meshes)
    src = read_source(stage, f"/World/{source_name}")
    pick = np.arange(0, min(len(src.times), 36), 5)  # inside the target's own animation too
    times = src.times[pick]
    out = RestPose().retarget(src.rest_vertices, src.faces, src.frames[pick], tgt.rest_vertices, tgt.faces)
    info = write_result(
        str(tmp_path / "out.usdc"), stage, tgt, out, times, source_prim=src.prim_path,
        provenance={"method": "rest-pose"}, rig=True, shot_path=str(tmp_path / "shot.usda"),
    )
    u = canonical_matrix(stage)
    # The input's own skinning does move this mesh away from its bind pose (the test can fail).
    mesh0 = tgt.meshes[0]
    moved = max(np.abs(skinned_canonical_at(stage, prim, float(t), u)[mesh0.prim_path]
                       - tgt.rest_vertices[: mesh0.count]).max() for t in times)
    assert moved > 1e-2 * size
    for key in ("shot", "shot_rig"):
        shot = Usd.Stage.Open(info[key])
        assert validation_errors(shot) == [], key
        for t in times:
            skinned = skinned_canonical_at(shot, prim, float(t), u)
            for m in tgt.meshes:
                expect = tgt.rest_vertices[m.start : m.start + m.count]
                if key == "shot":
                    assert m.prim_path not in skinned  # UsdSkel no longer deforms it
                    got = canonical_points(shot, m.prim_path, float(t), u)
                else:
                    got = skinned[m.prim_path]  # skinned by our rig only
                assert np.abs(got - expect).max() < 1e-5 * size, (key, t, m.prim_path)


@pytest.mark.parametrize("extra", [dict(mesh_joint_order=True), dict(blend_shapes=True), dict(ancestor=True)])
def test_rigged_target_with_joint_order_or_blend_shapes(tmp_path, extra):
    """A skinned target whose mesh carries its own ``skel:joints`` order or blend shapes, or
    inherits a joint order and dual-quaternion skinning from its root: none of it may act on
    the written points (points shot) nor on our rig (rig shot)."""
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.read_target import read_target
    from hmc_usd.usd.stage import canonical_matrix

    from usd_fixtures import make_skinned_stage

    ancestor = extra.pop("ancestor", False)
    a = make_skinned_stage(tmp_path / "a.usda", **extra)
    root = Sdf.Layer.CreateNew(str(tmp_path / "in.usda"))
    lyr = Sdf.Layer.FindOrOpen(str(a))
    root.subLayerPaths = [str(a)]
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond"):
        setattr(root, key, getattr(lyr, key))
    root.defaultPrim = "World"
    other = Sdf.CreatePrimInLayer(root, "/World/Other")
    other.referenceList.Prepend(Sdf.Reference(str(a), "/World/Parent/Char"))
    if ancestor:  # inherited by the mesh: the input's skeleton order, reversed, and DQ skinning
        Sdf.AttributeSpec(other, "skel:joints", Sdf.ValueTypeNames.TokenArray, Sdf.VariabilityUniform).default = (
            Vt.TokenArray(["J0/J1/J2", "J0/J1", "J0"]))
        Sdf.AttributeSpec(other, "primvars:skel:skinningMethod", Sdf.ValueTypeNames.Token,
                          Sdf.VariabilityUniform).default = "dualQuaternion"
    root.Save()
    stage = Usd.Stage.Open(root.realPath)
    src = read_source(stage, "/World/Parent/Char")
    tgt = read_target(stage, "/World/Other")
    assert all(m.skel_bound for m in tgt.meshes)
    # Three parts by height, each moving its own way, so a re-mapped joint order shows.
    rest = tgt.rest_vertices
    h = (rest[:, 1] - rest[:, 1].min()) / np.ptp(rest[:, 1])
    weights = np.stack([np.clip(1 - 3 * abs(h - c), 0, None) + 1e-3 for c in (0.0, 0.5, 1.0)], axis=1)
    weights /= weights.sum(1, keepdims=True)
    xforms = np.tile(np.eye(4), (len(src.times), 3, 1, 1))
    for i in range(len(src.times)):
        xforms[i, :, :3, 3] = 0.05 * i * np.array([[1, 0, 0], [0, 0, 1], [-1, 0.5, 0]])
    out = MethodOutput(lbs(rest, weights, xforms), weights.astype(np.float32), xforms)
    info = write_result(str(tmp_path / "out.usda"), stage, tgt, out, src.times, source_prim=src.prim_path,
                        provenance={"method": "rest-pose"}, rig=True, shot_path=str(tmp_path / "shot.usda"))
    u = canonical_matrix(stage)
    assert np.ptp(out.points[:, :, 0], axis=0).max() > 0.1  # it moves
    for key in ("shot", "shot_rig"):
        shot = Usd.Stage.Open(info[key])
        for ti, t in enumerate(src.times):
            skinned = skinned_canonical_at(shot, "/World/Other", float(t), u)
            for m in tgt.meshes:
                got = canonical_points(shot, m.prim_path, float(t), u) if key == "shot" else skinned[m.prim_path]
                assert (m.prim_path in skinned) == (key == "shot_rig")
                if key == "shot_rig":
                    # A stale joint order that shares no name with our skeleton happens to be
                    # harmless; the rig must not depend on that.
                    cache = UsdSkel.Cache()
                    cache.Populate(UsdSkel.Root(shot.GetPrimAtPath("/World/Other")), Usd.PrimDefaultPredicate)
                    skin_q = cache.GetSkinningQuery(shot.GetPrimAtPath(m.prim_path))
                    assert list(skin_q.GetJointOrder()) == ["part_000", "part_001", "part_002"]
                    assert skin_q.GetSkinningMethod() == "classicLinear"
                assert UsdSkel.BindingAPI(shot.GetPrimAtPath(m.prim_path)).GetBlendShapesAttr().Get() is None
                np.testing.assert_allclose(got, out.points[ti, m.start : m.start + m.count], atol=1e-5, err_msg=key)
