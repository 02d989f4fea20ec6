"""nn-transfer: exactness on rigid sources, rig consistency, scaling, normal check, real CesiumMan."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hmc_usd.geometry.skinning import lbs
from hmc_usd.methods import get_method
from hmc_usd.methods.nn_transfer import NNTransfer
from hmc_usd.methods.rest_pose import RestPose


def _tube(rings=41, around=24, radius=0.08, length=1.0):
    """Closed-ish cylinder along +Y: (rings × around, 3) vertices, quads split into triangles."""
    y = np.linspace(0.0, length, rings)
    a = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    v = np.stack(np.broadcast_arrays(radius * np.cos(a)[None], y[:, None], radius * np.sin(a)[None]), -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(rings - 1), np.arange(around), indexing="ij")
    p00, p01 = i * around + j, i * around + (j + 1) % around
    p10, p11 = p00 + around, p01 + around
    f = np.concatenate([np.stack([p00, p10, p11], -1).reshape(-1, 3), np.stack([p00, p11, p01], -1).reshape(-1, 3)])
    return v, f.astype(np.int64)


def _rigid_frames(v, count, seed=0):
    rng = np.random.default_rng(seed)
    r = Rotation.random(count, random_state=rng).as_matrix()
    t = rng.normal(scale=0.5, size=(count, 3))
    return np.einsum("tab,vb->tva", r, v) + t[:, None, :]


def _hinge_frames(v, count):
    """Upper half rotates about the Z axis through (0, 0.5, 0); lower half fixed; whole thing translates."""
    out = np.empty((count, len(v), 3))
    upper = v[:, 1] > 0.5
    for k, angle in enumerate(np.linspace(0.0, np.pi / 3, count)):
        r = Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()
        p = v.copy()
        p[upper] = (v[upper] - [0, 0.5, 0]) @ r.T + [0, 0.5, 0]
        out[k] = p + [0.1 * k, 0.0, 0.0]
    return out


def test_registered_and_describe():
    m = get_method("nn-transfer", parts=12)
    assert isinstance(m, NNTransfer) and m.name == "nn-transfer"
    assert m.describe()["parts"] == 12


def test_self_retarget_rigid_source_is_exact():
    v, f = _tube()
    frames = _rigid_frames(v, 7)
    out = NNTransfer(parts=16).retarget(v, f, frames, v, f)
    np.testing.assert_allclose(out.points, frames, atol=1e-9)


def test_output_contract_and_rig_consistency():
    v, f = _tube()
    frames = _hinge_frames(v, 9)
    # A different target: the tube bent slightly and made thicker.
    target = v * [1.3, 1.0, 1.3] + [0.0, 0.0, 0.05 * np.sin(3 * v[:, 1]).mean()]
    calls = []
    method = NNTransfer(parts=10, influences=4)
    out = method.retarget(v, f, frames, target, f, progress=lambda d, t: calls.append((d, t)))
    p = out.part_weights.shape[1]
    assert out.points.shape == (9, len(v), 3) and out.points.dtype == np.float64
    assert out.part_weights.shape == (len(v), p) and out.part_weights.dtype == np.float32
    assert out.part_transforms.shape == (9, p, 4, 4) and out.part_transforms.dtype == np.float64
    np.testing.assert_allclose(out.part_weights.sum(axis=1), 1.0, atol=1e-6)
    assert (out.part_weights >= 0).all() and ((out.part_weights > 0).sum(axis=1) <= 4).all()
    # The rig reproduces the points (independent LBS implementation).
    np.testing.assert_allclose(out.points, lbs(target, out.part_weights, out.part_transforms), atol=1e-12)
    # Transforms are rigid in the caller's frame.
    r = out.part_transforms[..., :3, :3]
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)
    np.testing.assert_allclose(out.part_transforms[..., 3, :], np.broadcast_to([0, 0, 0, 1.0], (9, p, 4)))
    assert calls and calls[-1] == (9, 9) and all(a[0] <= b[0] for a, b in zip(calls, calls[1:]))


def test_self_retarget_piecewise_rigid_is_close():
    v, f = _tube()
    frames = _hinge_frames(v, 6)
    out = NNTransfer(parts=16).retarget(v, f, frames, v, f)
    err = np.linalg.norm(out.points - frames, axis=-1)  # tube height is 1
    # Measured: mean 1.7e-3, max 4.4e-2 (at the crease, where the source itself tears).
    assert err.mean() < 3e-3
    assert err.max() < 7e-2
    rest = RestPose().retarget(v, f, frames, v, f).points
    assert np.linalg.norm(rest - frames, axis=-1).mean() > 30 * err.mean()
    # Without target-side diffusion, parts are compact: far from the hinge every vertex
    # moves exactly, up to float32 rounding of the weights.
    hard = NNTransfer(parts=16, smooth=0.0).retarget(v, f, frames, v, f)
    far = np.abs(v[:, 1] - 0.5) > 0.25
    assert np.linalg.norm(hard.points - frames, axis=-1)[:, far].max() < 1e-7


def test_scaled_target_moves_scaled():
    v, f = _tube()
    frames = _hinge_frames(v, 5)
    method = NNTransfer(parts=12)
    base = method.retarget(v, f, frames, v, f).points
    scaled = method.retarget(v, f, frames, 2.5 * v + [1.0, -2.0, 3.0], f).points
    # Tolerance: float32 part weights sum to 1 within ~3e-8, times coordinates of a few units.
    np.testing.assert_allclose(scaled, 2.5 * base + [1.0, -2.0, 3.0], atol=1e-6)
    # Translation (0.1 per frame in source height units) becomes 0.25 per frame on the target.
    np.testing.assert_allclose(scaled[:, 0, 0] - scaled[0, 0, 0], 0.25 * np.arange(5), atol=1e-6)


def _plate(z, flip, n=6):
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.full(n * n, z)], -1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return v, (f[:, ::-1] if flip else f)


def _join(*meshes):
    vs, fs, off = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def test_normal_check_avoids_facing_surface():
    # Source: plate A (z=0, normal +z) facing plate B (z=0.1, normal −z), like two facing limbs.
    # Target: a thickened copy of A at z=0.06 — nearest to B, but it belongs to A.
    anchors = (_plate(-1.0, False, 2), _plate(1.0, False, 2))  # same bounding box for both characters
    sv, sf = _join(_plate(0.0, False), _plate(0.1, True), *anchors)
    tv, tf = _join(_plate(0.06, False), *anchors)
    n_plate_faces = 50
    plate = slice(0, 36)
    on = NNTransfer(parts=4).fit(sv, sf, tv, tf)
    off = NNTransfer(parts=4, normal_check=False).fit(sv, sf, tv, tf)
    assert (off["face_index"][plate] >= n_plate_faces).all()  # plain nearest snaps to B
    assert (on["face_index"][plate] < n_plate_faces).all()  # normal check keeps A
    assert on["flipped"] == 36


def test_bad_inputs():
    v, f = _tube(rings=5, around=6)
    with pytest.raises(Exception, match=r"source_frames must have shape"):
        NNTransfer().retarget(v, f, np.zeros((2, 3, 3)), v, f)
    with pytest.raises(Exception, match="parts must be"):
        NNTransfer(parts=0)


# ------------------------------------------------------------------ real data


def _load_cesium_self(shared_data):
    """Source rest/faces/frames and target rest/faces from the cesium_self stage, via UsdSkel itself."""
    from pxr import Gf, Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(str(shared_data / "stages" / "cesium_self.usda"))
    root = "/World/CesiumMan"
    src = UsdGeom.Mesh(stage.GetPrimAtPath(root + "/Geom/Cesium_Man"))
    tgt = UsdGeom.Mesh(stage.GetPrimAtPath("/World/CesiumMan_Target/Cesium_Man"))

    def world(mesh, t):  # Gf matrices are row-vector
        p = np.asarray(mesh.GetPointsAttr().Get(t), dtype=np.float64)
        m = np.asarray(mesh.ComputeLocalToWorldTransform(t), dtype=np.float64)
        return p @ m[:3, :3] + m[3, :3]

    def triangles(mesh):
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
        idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
        out, o = [], 0
        for n in counts:
            out += [(idx[o], idx[o + k], idx[o + k + 1]) for k in range(1, n - 1)]
            o += n
        return np.asarray(out, dtype=np.int64)

    # Bind pose: points × geomBindTransform × Skeleton local-to-world.
    g = np.asarray(UsdSkel.BindingAPI(src.GetPrim()).GetGeomBindTransformAttr().Get(), dtype=np.float64)
    sk = np.asarray(
        UsdGeom.Xformable(stage.GetPrimAtPath(root + "/Skeleton")).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    )
    p = np.asarray(src.GetPointsAttr().Get(), dtype=np.float64)
    src_rest = (p @ g[:3, :3] + g[3, :3]) @ sk[:3, :3] + sk[3, :3]
    tgt_rest = world(tgt, Usd.TimeCode.Default())
    times = np.arange(stage.GetStartTimeCode(), stage.GetEndTimeCode() + 1)
    UsdSkel.BakeSkinning(UsdSkel.Root(stage.GetPrimAtPath(root)), Gf.Interval(times[0], times[-1]))
    frames = np.stack([world(src, float(t)) for t in times])
    return src_rest, triangles(src), frames, tgt_rest, triangles(tgt)


def test_cesium_self_retarget_beats_rest_pose(shared_data):
    s, sf, frames, t, tf = _load_cesium_self(shared_data)
    np.testing.assert_allclose(s, t, atol=1e-6)  # the target is a static copy of the bind pose
    height = np.ptp(t[:, 1])

    def pmd(points):
        return np.linalg.norm(points - frames, axis=-1).mean() / height

    out = NNTransfer().retarget(s, sf, frames, t, tf)
    rest = pmd(RestPose().retarget(s, sf, frames, t, tf).points)
    ours = pmd(out.points)
    # Measured: rest-pose 0.0907, nn-transfer 0.0018 (60 frames, 48 parts; 0.0015 with smooth=0).
    assert rest > 0.05
    assert ours < 0.003
    assert ours < rest / 20
    np.testing.assert_allclose(out.points, lbs(t, out.part_weights, out.part_transforms), atol=1e-9)


@pytest.mark.parametrize(
    "stage, source, target",
    [
        ("cesium_to_riggedfigure", "/World/CesiumMan", "/World/RiggedFigure_Target"),
        ("riggedfigure_to_cesium", "/World/RiggedFigure", "/World/CesiumMan_Target"),
    ],
)
def test_cross_character_moves_without_tearing(shared_data, stage, source, target):
    from pxr import Usd

    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.read_target import read_target

    st = Usd.Stage.Open(str(shared_data / "stages" / f"{stage}.usda"))
    src, tgt = read_source(st, source), read_target(st, target)
    out = NNTransfer().retarget(src.rest_vertices, src.faces, src.frames, tgt.rest_vertices, tgt.faces)
    assert np.isfinite(out.points).all()
    np.testing.assert_allclose(out.points, lbs(tgt.rest_vertices, out.part_weights, out.part_transforms), atol=1e-9)

    def moved(rest, frames):
        return np.linalg.norm(frames - rest, axis=-1).mean() / np.ptp(rest[:, 1])

    # The target moves about as much as the source (measured ratios 1.46 and 0.91).
    ratio = moved(tgt.rest_vertices, out.points) / moved(src.rest_vertices, src.frames)
    assert 0.5 < ratio < 2.5
    # Mean relative edge-length change stays small (measured 0.043 and 0.056).
    e = np.concatenate([tgt.faces[:, [0, 1]], tgt.faces[:, [1, 2]], tgt.faces[:, [2, 0]]])
    l0 = np.linalg.norm(np.diff(tgt.rest_vertices[e], axis=1)[:, 0], axis=-1)
    lt = np.linalg.norm(np.diff(out.points[:, e], axis=2)[:, :, 0], axis=-1)
    keep = l0 > 1e-6 * np.ptp(tgt.rest_vertices[:, 1])
    assert np.abs(lt[:, keep] / l0[keep] - 1).mean() < 0.1
