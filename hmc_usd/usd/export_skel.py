"""Write skinned characters (UsdSkel) and unrigged meshes into a stage.

Used by ``scripts/make_sample_stages.py`` and by test-data export.  Inputs are
numpy arrays in the column-vector convention of :mod:`hmc_usd.structures`
(``p' = M[:3, :3] @ p + M[:3, 3]``); Gf matrices are row-vector, so every
matrix is transposed once, at the boundary (:mod:`hmc_usd.usd.gf`).

Layout written by :func:`export_skinned_character` under ``root_path``::

    root_path        SkelRoot (SkelBindingAPI: skel:skeleton)
      Skel           Skeleton (joints, bindTransforms, restTransforms;
                      SkelBindingAPI: skel:animationSource)
        Anim         SkelAnimation (time-sampled translations/rotations/scales)
      <mesh_name>    Mesh (SkelBindingAPI: jointIndices/jointWeights, top-k)
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt
from scipy.spatial.transform import Rotation

from ..geometry.skinning import top_k_influences
from .gf import np_to_gf_array

__all__ = [
    "export_skinned_character",
    "export_static_mesh",
    "set_stage_metadata",
    "local_from_world",
]


def _as_stage(stage_or_layer) -> Usd.Stage:
    if isinstance(stage_or_layer, Usd.Stage):
        return stage_or_layer
    if isinstance(stage_or_layer, Sdf.Layer):
        return Usd.Stage.Open(stage_or_layer)
    raise TypeError(f"expected a Usd.Stage or Sdf.Layer, got {type(stage_or_layer).__name__}")


def set_stage_metadata(stage: Usd.Stage, fps: float, start: float, end: float, default_prim: str | None = None) -> None:
    """Y-up, metres, ``timeCodesPerSecond = fps``, start/end codes, defaultPrim."""
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.SetStartTimeCode(float(start))
    stage.SetEndTimeCode(float(end))
    if default_prim:
        stage.SetDefaultPrim(stage.GetPrimAtPath(default_prim))


def local_from_world(parents: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Local joint transforms ``L_j = W_parent⁻¹ W_j`` (roots: ``L = W``).

    Parameters
    ----------
    parents : (J,) int, -1 for roots
    world : (..., J, 4, 4) float

    Returns
    -------
    (..., J, 4, 4) float64
    """
    w = np.asarray(world, dtype=np.float64)
    out = w.copy()
    for j, p in enumerate(np.asarray(parents)):
        if p >= 0:
            out[..., j, :, :] = np.linalg.inv(w[..., p, :, :]) @ w[..., j, :, :]
    return out


def _mesh(stage: Usd.Stage, path: str, vertices: np.ndarray, faces: np.ndarray) -> UsdGeom.Mesh:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise ValueError(f"{path}: vertices must be finite (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
        raise ValueError(f"{path}: faces must be (F, 3) indices into {len(v)} vertices")
    mesh = UsdGeom.Mesh.Define(stage, path)
    pts = Vt.Vec3fArray.FromNumpy(v.astype(np.float32))
    mesh.CreatePointsAttr(pts)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(f), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(f.reshape(-1).astype(np.int32)))
    # Polygonal body meshes: no subdivision surface in viewers.
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(pts))
    return mesh


def export_static_mesh(
    stage_or_layer,
    xform_path: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    mesh_name: str = "Body",
    translate=None,
) -> UsdGeom.Mesh:
    """Write an unrigged mesh: an Xform at ``xform_path`` holding one Mesh.

    Parameters
    ----------
    vertices : (V, 3) float, metres, in the Xform's local frame
    faces : (F, 3) int
    translate : (3,) float or None
        Authored as ``xformOp:translate`` on the Xform (the mesh itself keeps
        identity), so readers must apply the prim transform.

    Returns the Mesh schema object.
    """
    stage = _as_stage(stage_or_layer)
    xf = UsdGeom.Xform.Define(stage, xform_path)
    if translate is not None:
        xf.AddTranslateOp().Set(Gf.Vec3d(*map(float, translate)))
    return _mesh(stage, f"{xform_path}/{mesh_name}", vertices, faces)


def export_skinned_character(
    stage_or_layer,
    root_path: str,
    rest_vertices: np.ndarray,
    faces: np.ndarray,
    skin_weights: np.ndarray,
    joint_names: list,
    bind_world: np.ndarray,
    rest_local: np.ndarray,
    local_transforms: np.ndarray,
    times,
    k: int = 4,
    mesh_name: str = "Body",
    translate=None,
) -> dict:
    """Write a skinned, animated character as a UsdSkel rig.

    Parameters
    ----------
    stage_or_layer : Usd.Stage or Sdf.Layer
    root_path : str
        Path of the SkelRoot, e.g. ``"/World/Walker"``.
    rest_vertices : (V, 3) float, metres, skeleton space, bind pose
    faces : (F, 3) int
    skin_weights : (V, J) float; the top ``k`` per vertex are written renormalised
    joint_names : list[str], length J
        USD joint paths (``"Hips/LowerBack/Spine"``), parents before children.
    bind_world : (J, 4, 4) float, joint bind transforms in skeleton space
    rest_local : (J, 4, 4) float, joint rest transforms relative to the parent
    local_transforms : (T, J, 4, 4) float, animated local joint transforms
        (rotation + translation; scale must be 1)
    times : (T,) float, USD time codes
    k : int, influences kept per vertex
    translate : (3,) float or None, ``xformOp:translate`` on the SkelRoot

    Returns
    -------
    dict with the ``skel_root``, ``skeleton``, ``animation`` and ``mesh`` prims.
    """
    stage = _as_stage(stage_or_layer)
    names = [str(n) for n in joint_names]
    j_count = len(names)
    bind = np.asarray(bind_world, dtype=np.float64)
    rest = np.asarray(rest_local, dtype=np.float64)
    local = np.asarray(local_transforms, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    if bind.shape != (j_count, 4, 4) or rest.shape != (j_count, 4, 4):
        raise ValueError(f"{root_path}: bind_world and rest_local must be ({j_count}, 4, 4), got {bind.shape}, {rest.shape}")
    if local.ndim != 4 or local.shape[1:] != (j_count, 4, 4) or len(local) != len(times):
        raise ValueError(f"{root_path}: local_transforms must be (T={len(times)}, {j_count}, 4, 4), got {local.shape}")
    if np.asarray(skin_weights).shape != (len(rest_vertices), j_count):
        raise ValueError(f"{root_path}: skin_weights must be (V, J) = ({len(rest_vertices)}, {j_count})")
    topo = UsdSkel.Topology(Vt.TokenArray(names))
    ok, why = topo.Validate()
    if not ok:
        raise ValueError(f"{root_path}: bad joint paths: {why}")

    root = UsdSkel.Root.Define(stage, root_path)
    if translate is not None:
        root.AddTranslateOp().Set(Gf.Vec3d(*map(float, translate)))
    skel = UsdSkel.Skeleton.Define(stage, f"{root_path}/Skel")
    skel.CreateJointsAttr(Vt.TokenArray(names))
    skel.CreateJointNamesAttr(Vt.TokenArray([n.rsplit("/", 1)[-1] for n in names]))
    skel.CreateBindTransformsAttr(np_to_gf_array(bind))
    skel.CreateRestTransformsAttr(np_to_gf_array(rest))

    anim = UsdSkel.Animation.Define(stage, f"{root_path}/Skel/Anim")
    anim.CreateJointsAttr(Vt.TokenArray(names))
    tr_attr = anim.CreateTranslationsAttr()
    rot_attr = anim.CreateRotationsAttr()
    anim.CreateScalesAttr(Vt.Vec3hArray.FromNumpy(np.ones((j_count, 3), dtype=np.float16)))
    rot = local[..., :3, :3]
    scale = np.linalg.norm(rot, axis=-2)
    if np.abs(scale - 1.0).max() > 1e-4:
        raise ValueError(f"{root_path}: local transforms must be rigid (max scale error {np.abs(scale - 1).max():.2e})")
    quats = Rotation.from_matrix(rot.reshape(-1, 3, 3)).as_quat().reshape(len(times), j_count, 4)  # (x, y, z, w) = Gf layout
    for t, code in enumerate(times):
        tr_attr.Set(Vt.Vec3fArray.FromNumpy(local[t, :, :3, 3].astype(np.float32)), float(code))
        rot_attr.Set(Vt.QuatfArray.FromNumpy(quats[t].astype(np.float32)), float(code))

    mesh = _mesh(stage, f"{root_path}/{mesh_name}", rest_vertices, faces)
    idx, wts, _ = top_k_influences(skin_weights, k)
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateJointIndicesPrimvar(False, idx.shape[1]).Set(Vt.IntArray.FromNumpy(idx.reshape(-1)))
    binding.CreateJointWeightsPrimvar(False, idx.shape[1]).Set(Vt.FloatArray.FromNumpy(wts.reshape(-1)))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    UsdSkel.BindingAPI.Apply(root.GetPrim()).CreateSkeletonRel().SetTargets([skel.GetPath()])
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    return {"skel_root": root.GetPrim(), "skeleton": skel.GetPrim(), "animation": anim.GetPrim(), "mesh": mesh.GetPrim()}
