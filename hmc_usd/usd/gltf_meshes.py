"""The meshes of an imported glTF character (:mod:`hmc_usd.usd.from_gltf`): points, faces, skinning."""

from __future__ import annotations

import numpy as np

__all__ = ["author_meshes", "gf_matrices"]


def gf_matrices(ms: np.ndarray):
    """``(J, 4, 4)`` column-vector matrices as a ``Vt.Matrix4dArray`` (USD's row-vector form)."""
    from pxr import Gf, Vt

    return Vt.Matrix4dArray([Gf.Matrix4d(*m.T.ravel().tolist()) for m in ms])  # row-vector USD form


def author_meshes(stage, parent: str, plan, skinned: bool):
    """Author every piece of ``plan`` as a Mesh under ``parent``: skinned (mesh-space points, joint
    influences, ``geomBindTransform``) or, for the unrigged copy, in the bind pose."""
    from pxr import Gf, UsdGeom, UsdSkel, Vt

    if not stage.GetPrimAtPath(parent):
        UsdGeom.Scope.Define(stage, parent)
    for i, piece in enumerate(plan.char.pieces):
        mesh = UsdGeom.Mesh.Define(stage, f"{parent}/{plan.piece_names[i]}")
        pts = piece.points if skinned else plan.bind_points(i)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(pts, dtype=np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(piece.faces), 3, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(piece.faces.astype(np.int32).ravel()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        bp = plan.bind_points(i)
        mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*bp.min(axis=0).tolist()), Gf.Vec3f(*bp.max(axis=0).tolist())]))
        prim = mesh.GetPrim()
        prim.SetCustomDataByKey("gltf:node", plan.char.nodes[piece.node].name)
        if not skinned:
            continue
        api = UsdSkel.BindingAPI.Apply(prim)
        idx, w = plan.piece_joint[i], plan.piece_weights[i]
        rigid = piece.skin is None
        api.CreateJointIndicesPrimvar(rigid, idx.shape[1]).Set(Vt.IntArray.FromNumpy(idx.astype(np.int32).ravel()))
        api.CreateJointWeightsPrimvar(rigid, w.shape[1]).Set(Vt.FloatArray.FromNumpy(w.astype(np.float32).ravel()))
        api.CreateGeomBindTransformAttr(Gf.Matrix4d(*plan.piece_geom_bind[i].T.ravel().tolist()))
