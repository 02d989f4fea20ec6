"""The UsdSkel rig layer: the target root as a SkelRoot, a Skeleton of one root joint per part.

The skeleton lives in the target root's space (no transform on the Skeleton
prim, which is how DCCs such as Blender expect it): with K the canonical →
root transform (``WriteContext.canonical_to_root``, read at the rest time),
joint j binds at ``K c_j`` (c_j the part centroid), its skinning transform is
``K M_j K^-1`` and each ``geomBindTransform`` is ``K · local_to_canonical``.
K is a similarity whenever the root's world transform is (rotation, uniform
scale, translation), so the conjugated part transforms stay rigid; otherwise
the skeleton space falls back to the canonical frame itself (K carried as the
Skeleton prim's transform).  Target transforms are assumed static
(``MeshRange.local_to_canonical`` is applied at every frame).

The mesh ``over``s it shares with the points layer (part skinning, normal
blocks, skinning clears) come from :mod:`hmc_usd.usd.points_layer`.
"""

from __future__ import annotations

import numpy as np

from ..errors import HmcError
from .gf import np_to_gf, np_to_gf_array
from .points_layer import apply_affine, author_influences, extent
from .schema import PART_SKINNING_API

#: Name of the Skeleton prim created under the target root (rig layer).
SKELETON_NAME = "HmcSkeleton"
#: Name of the SkelAnimation prim, a child of the Skeleton.
ANIMATION_NAME = "HmcAnimation"


def part_centroids(rest_vertices: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted centroid of every part, ``c_j = W_j^T V / |W_j|_1``.

    Parameters
    ----------
    rest_vertices : (V, 3) float
    weights : (V, P) float

    Returns
    -------
    centroids : (P, 3) float64; a part with no weight gets the mesh centroid.
    """
    v = np.asarray(rest_vertices, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    mass = w.sum(axis=0)
    c = (w.T @ v) / np.where(mass > 0.0, mass, 1.0)[:, None]
    c[mass <= 0.0] = v.mean(axis=0)
    return c


def is_similarity(m: np.ndarray, tol: float = 1e-9) -> bool:
    """Whether the affine (4, 4) ``m`` is rotation × uniform scale (+ translation)."""
    a = m[:3, :3]
    gram = a.T @ a
    s2 = np.trace(gram) / 3.0
    return bool(s2 > 0.0 and np.abs(gram - s2 * np.eye(3)).max() <= tol * s2 and np.linalg.det(a) > 0.0)


def author_rig(layer, target, canon_to_root: np.ndarray, weights: np.ndarray, xforms: np.ndarray,
               times: np.ndarray, indices: np.ndarray, kept: np.ndarray):
    """UsdSkel rig: SkelRoot, Skeleton (+SkelAnimation) in root space, mesh bindings.

    Parameters
    ----------
    layer : Sdf.Layer
    target : TargetCharacter
    canon_to_root : (4, 4) float64
        K, canonical frame → the target root's space (``WriteContext.canonical_to_root``).
    weights : (V, P) float64
    xforms : (T, P, 4, 4) float64
        Part transforms, column-vector, canonical frame.
    times : (T,) float64
    indices, kept : (V, k) int32, (V, k) float32
        Top-k part influences.

    Returns
    -------
    Sdf.Path of the SkelRoot's ``extent``: its per-frame values need the points, which
    :func:`author_root_extents` adds chunk by chunk.
    """
    from pxr import Sdf, UsdSkel, Vt

    root_path = Sdf.Path(target.prim_path)
    p_count = weights.shape[1]
    k = indices.shape[1]
    rest = np.asarray(target.rest_vertices, dtype=np.float64)

    if is_similarity(canon_to_root):
        skel_from_canon, skel_xform = canon_to_root, None
    else:  # conjugating by K would shear the parts: skin in the canonical frame instead
        skel_from_canon, skel_xform = np.eye(4), canon_to_root
    canon_from_skel = np.linalg.inv(skel_from_canon)

    root_spec = Sdf.CreatePrimInLayer(layer, root_path)
    root_spec.typeName = "SkelRoot"
    ext_attr = Sdf.AttributeSpec(root_spec, "extent", Sdf.ValueTypeNames.Float3Array)

    joints = Vt.TokenArray([f"part_{j:03d}" for j in range(p_count)])
    centroids = part_centroids(rest, weights)
    bind = np.tile(np.eye(4), (p_count, 1, 1))
    bind[:, :3, 3] = apply_affine(skel_from_canon, centroids)

    skel_spec = Sdf.PrimSpec(root_spec, SKELETON_NAME, Sdf.SpecifierDef, "Skeleton")
    skel_path = skel_spec.path
    anim_spec = Sdf.PrimSpec(skel_spec, ANIMATION_NAME, Sdf.SpecifierDef, "SkelAnimation")
    skel_spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["SkelBindingAPI"]))
    uniform = Sdf.VariabilityUniform
    Sdf.AttributeSpec(skel_spec, "joints", Sdf.ValueTypeNames.TokenArray, uniform).default = joints
    bind_vt = np_to_gf_array(bind)
    Sdf.AttributeSpec(skel_spec, "bindTransforms", Sdf.ValueTypeNames.Matrix4dArray, uniform).default = bind_vt
    Sdf.AttributeSpec(skel_spec, "restTransforms", Sdf.ValueTypeNames.Matrix4dArray, uniform).default = bind_vt
    rel = Sdf.RelationshipSpec(skel_spec, "skel:animationSource", False)
    rel.targetPathList.explicitItems = [anim_spec.path]
    if skel_xform is not None:
        Sdf.AttributeSpec(skel_spec, "xformOp:transform", Sdf.ValueTypeNames.Matrix4d).default = np_to_gf(skel_xform)
        Sdf.AttributeSpec(skel_spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, uniform).default = Vt.TokenArray(
            ["xformOp:transform"]
        )

    # Joints are roots, so local = skeleton space: J_j(t) = K M_j(t) K^-1 · Bind_j, which
    # makes the skinning transform J_j · Bind_j^-1 the part transform in skeleton space.
    Sdf.AttributeSpec(anim_spec, "joints", Sdf.ValueTypeNames.TokenArray, uniform).default = joints
    tr_attr = Sdf.AttributeSpec(anim_spec, "translations", Sdf.ValueTypeNames.Float3Array)
    rot_attr = Sdf.AttributeSpec(anim_spec, "rotations", Sdf.ValueTypeNames.QuatfArray)
    sc_attr = Sdf.AttributeSpec(anim_spec, "scales", Sdf.ValueTypeNames.Half3Array)
    local = skel_from_canon @ xforms @ canon_from_skel @ bind[None]
    for t, frame in zip(times, local):
        decomposed = UsdSkel.DecomposeTransforms(np_to_gf_array(frame))
        if not decomposed:
            raise HmcError(f"part transforms at time {t} cannot be decomposed into translate/rotate/scale")
        translations, rotations, scales = decomposed
        layer.SetTimeSample(tr_attr.path, float(t), translations)
        layer.SetTimeSample(rot_attr.path, float(t), rotations)
        layer.SetTimeSample(sc_attr.path, float(t), scales)

    for m in target.meshes:
        spec = Sdf.CreatePrimInLayer(layer, Sdf.Path(m.prim_path))
        # Prepended after author_part_skinning's list op is replaced: keep both schemas.
        spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["SkelBindingAPI", PART_SKINNING_API]))
        sl = slice(m.start, m.start + m.count)
        l2c = np.asarray(m.local_to_canonical, dtype=np.float64)
        rest_local = apply_affine(np.linalg.inv(l2c), rest[sl]).astype(np.float32)
        # The rest points as the untimed value: skinning reads points(t) as its rest,
        # and this also overrides any time samples the input may carry.
        Sdf.AttributeSpec(spec, "points", Sdf.ValueTypeNames.Point3fArray).default = Vt.Vec3fArray.FromNumpy(rest_local)
        Sdf.AttributeSpec(spec, "extent", Sdf.ValueTypeNames.Float3Array).default = Vt.Vec3fArray.FromNumpy(
            np.stack([rest_local.min(axis=0), rest_local.max(axis=0)])
        )
        srel = Sdf.RelationshipSpec(spec, "skel:skeleton", False)
        srel.targetPathList.explicitItems = [skel_path]
        author_influences(spec, "primvars:skel:jointIndices", "primvars:skel:jointWeights", indices[sl], kept[sl], k)
        # Always authored: skel:joints and the skinning method are inherited, so an input's
        # mesh-local joint order (on the mesh or any ancestor) would re-map our indices, and a
        # dualQuaternion method would not be the linear blend the points layer shows.
        Sdf.AttributeSpec(spec, "skel:joints", Sdf.ValueTypeNames.TokenArray, uniform).default = joints
        Sdf.AttributeSpec(spec, "primvars:skel:skinningMethod", Sdf.ValueTypeNames.Token, uniform).default = "classicLinear"
        Sdf.AttributeSpec(spec, "primvars:skel:geomBindTransform", Sdf.ValueTypeNames.Matrix4d).default = np_to_gf(
            skel_from_canon @ l2c
        )
    return ext_attr.path


def author_root_extents(layer, ext_path, canon_to_root: np.ndarray, times: np.ndarray, points: np.ndarray) -> None:
    """The SkelRoot's per-frame extent (root space) for a chunk: (Tc,) times, (Tc, V, 3) canonical points."""
    from pxr import Vt

    for t, p in zip(times, points):
        ext = extent(apply_affine(canon_to_root, p)).astype(np.float32)
        layer.SetTimeSample(ext_path, float(t), Vt.Vec3fArray.FromNumpy(ext))
