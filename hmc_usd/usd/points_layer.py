"""The mesh ``over``s of the written layers: time-sampled points, part skinning, blocks.

Every function authors into an Sdf layer of ``over``s (never the input).  The
*points* layer gets all of it; the rig layer (:mod:`hmc_usd.usd.rig_layer`)
shares the part skinning, normal blocks, un-instancing and skinning clears.
Results arrive in the canonical frame (:mod:`hmc_usd.structures`) and are
written in each mesh's own space through ``MeshRange.local_to_canonical``'s
inverse; what the input authors that must be switched off comes from the
reader's :class:`~hmc_usd.structures.WriteContext`.
"""

from __future__ import annotations

import numpy as np

from ..errors import HmcError
from ..structures import WriteContext
from .schema import PART_SKINNING_API


def apply_affine(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``m`` (4, 4) column-vector affine applied to points (..., 3)."""
    out = p @ m[:3, :3].T
    out += m[:3, 3]  # in place: one temporary less per frame
    return out


def extent(p: np.ndarray) -> np.ndarray:
    """(2, 3) [min, max] of points (N, 3), same dtype.

    ``p.min(axis=0)`` on (N, 3) runs a 3-wide inner loop (~0.5 ms per 20k points);
    reducing (N/16, 48) blocks first is ~7× faster and exact (min/max do not round).
    """
    n = len(p) - len(p) % 16
    lo = p[:n].reshape(-1, 48).min(axis=0).reshape(16, 3).min(axis=0) if n else None
    hi = p[:n].reshape(-1, 48).max(axis=0).reshape(16, 3).max(axis=0) if n else None
    if n < len(p):
        rest_lo, rest_hi = p[n:].min(axis=0), p[n:].max(axis=0)
        lo = rest_lo if lo is None else np.minimum(lo, rest_lo)
        hi = rest_hi if hi is None else np.maximum(hi, rest_hi)
    return np.stack([lo, hi])


def author_influences(spec, indices_name: str, weights_name: str, indices: np.ndarray, weights: np.ndarray,
                      k: int) -> None:
    """Author a top-k influence pair on a prim spec.

    ``indices`` (n, k) int and ``weights`` (n, k) float become an int[] and a float[]
    primvar, vertex interpolation, elementSize k.
    """
    from pxr import Sdf, Vt

    for name, vtype, values in (
        (indices_name, Sdf.ValueTypeNames.IntArray, Vt.IntArray.FromNumpy(np.ascontiguousarray(indices.ravel()))),
        (weights_name, Sdf.ValueTypeNames.FloatArray, Vt.FloatArray.FromNumpy(np.ascontiguousarray(weights.ravel()))),
    ):
        attr = Sdf.AttributeSpec(spec, name, vtype)
        attr.SetInfo("interpolation", "vertex")
        attr.SetInfo("elementSize", k)
        attr.default = values


def _block(spec, attrs) -> None:
    """A value block on each :class:`~hmc_usd.structures.AuthoredAttribute`, declared as the input does."""
    from pxr import Sdf

    for a in attrs:
        variability = Sdf.VariabilityUniform if a.uniform else Sdf.VariabilityVarying
        Sdf.AttributeSpec(spec, a.name, Sdf.ValueTypeNames.Find(a.type_name), variability).default = Sdf.ValueBlock()


def author_part_skinning(layer, target, context: WriteContext, indices: np.ndarray, kept: np.ndarray) -> None:
    """Part-skinning primvars, the schema, normal blocks and un-instancing (both layers).

    ``indices`` (V, k) int32 and ``kept`` (V, k) float32 are the top-k part influences
    (:func:`~hmc_usd.geometry.skinning.top_k_influences`) of the merged target.
    """
    from pxr import Sdf

    k = indices.shape[1]
    for root in sorted(set(target.instance_roots)):
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(root))
        spec.SetInfo("instanceable", False)
    for m, mesh_ctx in zip(target.meshes, context.meshes):
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(m.prim_path))
        spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=[PART_SKINNING_API]))
        sl = slice(m.start, m.start + m.count)
        author_influences(spec, "primvars:hmc:partIndices", "primvars:hmc:partWeights", indices[sl], kept[sl], k)
        _block(spec, mesh_ctx.stale_normals)


def author_unskinned(layer, target, context: WriteContext, rig: bool) -> None:
    """Block the input's stale skinning on every target mesh.

    Points layer (``rig=False``): everything UsdSkel would deform a ``skel_bound`` mesh
    with (its points are final; skinning them again would deform them twice).  Rig
    layer: what our own binding does not replace (see :class:`~hmc_usd.structures.MeshWriteContext`).
    """
    from pxr import Sdf

    for m, mesh_ctx in zip(target.meshes, context.meshes):
        if rig:
            attrs, rels = mesh_ctx.rig_stale_attributes, mesh_ctx.rig_stale_relationships
        else:
            attrs, rels = mesh_ctx.skinning_attributes, mesh_ctx.skinning_relationships
        if not attrs and not rels:
            continue
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(m.prim_path))
        _block(spec, attrs)
        for name in rels:
            Sdf.RelationshipSpec(spec, name, False).targetPathList.ClearEditsAndMakeExplicit()


def points_specs(layer, target) -> list:
    """Create the time-sampled ``points`` / ``extent`` specs of every mesh (samples come later).

    Returns
    -------
    list of (points path, extent path, canonical → mesh-local (4, 4) float64), one per mesh.
    """
    from pxr import Sdf

    out = []
    for m in target.meshes:
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(m.prim_path))
        pts_attr = Sdf.AttributeSpec(spec, "points", Sdf.ValueTypeNames.Point3fArray)
        ext_attr = Sdf.AttributeSpec(spec, "extent", Sdf.ValueTypeNames.Float3Array)
        out.append((pts_attr.path, ext_attr.path, np.linalg.inv(np.asarray(m.local_to_canonical, dtype=np.float64))))
    return out


def author_points(layer, specs, target, times: np.ndarray, points: np.ndarray) -> None:
    """Time samples of mesh-local float32 points and extents for a chunk of frames.

    ``specs`` from :func:`points_specs`; ``times`` (Tc,) and ``points`` (Tc, V, 3)
    float64 canonical frame; one frame is converted at a time so the float32 copies
    stay small.  Raises HmcError on non-finite points.
    """
    from pxr import Vt

    for (pts_path, ext_path, inv), m in zip(specs, target.meshes):
        sl = slice(m.start, m.start + m.count)
        identity = np.array_equal(inv, np.eye(4))
        for t, frame in zip(times, points):
            q = frame[sl] if identity else apply_affine(inv, frame[sl])
            with np.errstate(over="ignore"):  # overflow becomes inf, refused just below
                p = np.ascontiguousarray(q, dtype=np.float32)
            ext = extent(p)
            # min/max propagate NaN and ±inf (also float32 overflow): a free finiteness check.
            if not np.isfinite(ext).all():
                raise HmcError(f"{m.prim_path}: points at time {float(t)} are non-finite")
            layer.SetTimeSample(pts_path, float(t), Vt.Vec3fArray.FromNumpy(p))
            layer.SetTimeSample(ext_path, float(t), Vt.Vec3fArray.FromNumpy(ext))
