"""Write a coarsening hierarchy as USD variants so a TD can inspect it (the paper's Fig. 5).

The output stage holds one prim at the target's path with a variant set
``hmcCoarsen``: ``level0`` … ``levelK`` (the meshes of
:func:`~hmc_usd.geometry.coarsen.build_hierarchy`) and ``lifted`` (level K
carried back to level 0 through the ``A_inv`` chain, on the original
topology, with a per-vertex ``primvars:hmc:liftError`` in metres).  Points
are in the canonical frame (Y-up, metres; the stage says so), merged over
every Mesh under the target.  Select a variant in any DCC / usdview to flip
between them.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import BadInputError, HmcError, bad_input, user_data
from .stage import stage_label
from .atomic import AtomicFiles

VARIANT_SET = "hmcCoarsen"


def _surface_distance(src, dst):
    from ..geometry.proximity import closest_points

    return closest_points(dst.vertices, dst.faces, src.vertices)[3]


def lift_errors(original, lifted) -> dict:
    """Chamfer / Hausdorff (symmetric vertex-to-surface) between two TriMeshes, in % of height."""
    d1 = _surface_distance(original, lifted)
    d2 = _surface_distance(lifted, original)
    h = original.height
    return {
        "chamfer_pct_height": float(50.0 * (d1.mean() + d2.mean()) / h),
        "hausdorff_pct_height": float(100.0 * max(d1.max(), d2.max()) / h),
    }


def _define_mesh(stage, path: str, vertices: np.ndarray, faces: np.ndarray, extra: dict | None = None):
    from pxr import Sdf, UsdGeom, Vt

    mesh = UsdGeom.Mesh.Define(stage, path)
    pts = np.asarray(vertices, dtype=np.float32)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(faces, dtype=np.int32).reshape(-1)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateExtentAttr([tuple(map(float, pts.min(0))), tuple(map(float, pts.max(0)))])
    for name, values in (extra or {}).items():
        pv = UsdGeom.PrimvarsAPI(mesh.GetPrim()).CreatePrimvar(
            name, Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex
        )
        pv.Set(Vt.FloatArray.FromNumpy(np.asarray(values, dtype=np.float32)))
    return mesh


def write_coarsen_variants(stage, prim_path: str, out_path, levels: int = 3, ratio: float = 0.6,
                           eps: float = 0.01) -> dict:
    """Coarsen the target at ``prim_path`` and write every level + the lifted mesh as variants.

    Parameters
    ----------
    stage : Usd.Stage
        The input stage (read only).
    prim_path : str
        Target prim; every Mesh under it is merged (:func:`~hmc_usd.usd.read_target.read_target`).
    out_path : str or Path
        ``.usda`` / ``.usdc`` / ``.usd`` file to create (replaced atomically if it
        exists; never one of the input stage's layers).
    levels, ratio, eps
        See :func:`~hmc_usd.geometry.coarsen.build_hierarchy`.

    Returns
    -------
    dict
        ``prim``, ``output``, ``vertices`` (per level), ``faces`` (per level),
        ``chamfer_pct_height``, ``hausdorff_pct_height`` of the lifted mesh.
    """
    from pxr import Sdf, Usd, UsdGeom

    from ..geometry.coarsen import build_hierarchy
    from ..geometry.mesh import TriMesh
    from .read_target import read_target

    out_path = Path(out_path)
    if out_path.suffix not in (".usda", ".usdc", ".usd"):
        raise BadInputError(f"{out_path}: output must end in .usda, .usdc or .usd")
    # The output is replaced wholesale: never one of the layers the input is made of.
    used = {os.path.realpath(lyr.realPath) for lyr in stage.GetUsedLayers() if lyr.realPath}
    if os.path.realpath(out_path) in used:
        raise bad_input("refusing to overwrite a layer of the input stage", str(out_path))
    target = read_target(stage, prim_path)
    with user_data(stage_label(stage), prim_path):
        mesh = TriMesh(target.rest_vertices, target.faces)
        if mesh.clean().mesh.n_faces == 0:
            raise bad_input("target has only degenerate faces; nothing to coarsen", stage_label(stage), prim_path)
        h = build_hierarchy(mesh, levels=levels, ratio=ratio, eps=eps)
        lifted_pts = h.lift(h.meshes[-1].vertices)
        lifted = TriMesh(lifted_pts, mesh.faces)
        errors = lift_errors(mesh, lifted)

    # Built in memory and exported to a temporary file renamed over the output: a
    # failure leaves any previous output as it was, and no layer open in this
    # process is cleared behind its owner's back.
    out = Usd.Stage.CreateInMemory(out_path.suffix)
    UsdGeom.SetStageUpAxis(out, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(out, 1.0)
    path = Sdf.Path(prim_path)
    # Ancestors as plain Xforms so the copy sits at the same path as the original.
    for anc in reversed(path.GetParentPath().GetPrefixes()):
        UsdGeom.Xform.Define(out, anc)
    root = UsdGeom.Xform.Define(out, path).GetPrim()
    out.SetDefaultPrim(out.GetPrimAtPath(path.GetPrefixes()[0]))
    root.SetCustomDataByKey("hmc:coarsen", {
        "levels": int(levels), "ratio": float(ratio), "eps": float(eps), "source": str(prim_path),
        "chamfer_pct_height": errors["chamfer_pct_height"],
        "hausdorff_pct_height": errors["hausdorff_pct_height"],
    })
    vset = root.GetVariantSets().AddVariantSet(VARIANT_SET)
    names = [f"level{k}" for k in range(len(h.meshes))] + ["lifted"]
    for name in names:
        vset.AddVariant(name)
    for k, m in enumerate(h.meshes):
        vset.SetVariantSelection(f"level{k}")
        with vset.GetVariantEditContext():
            _define_mesh(out, str(path.AppendChild("Mesh")), m.vertices, m.faces)
    vset.SetVariantSelection("lifted")
    with vset.GetVariantEditContext():
        err = np.linalg.norm(lifted_pts - mesh.vertices, axis=1)
        _define_mesh(out, str(path.AppendChild("Mesh")), lifted_pts, mesh.faces, {"hmc:liftError": err})
    vset.SetVariantSelection(f"level{len(h.meshes) - 1}")
    with AtomicFiles([out_path]) as files:
        if not out.GetRootLayer().Export(files.temps[0]):
            raise HmcError(f"{out_path}: USD failed to export the layer")
        files.commit()
    lyr = Sdf.Layer.Find(str(out_path.resolve()))
    if lyr is not None:  # a copy already open in this process would be stale
        lyr.Reload(force=True)
    return {
        "prim": str(prim_path),
        "output": str(out_path),
        "variants": names,
        "vertices": [m.n_vertices for m in h.meshes],
        "faces": [m.n_faces for m in h.meshes],
        **errors,
    }
