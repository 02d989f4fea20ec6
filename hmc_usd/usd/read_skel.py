"""Reading UsdSkel characters: the one place the UsdSkel queries are made.

Two readers stand on these functions:

* :func:`read_skinned` (here) returns the rig, a :class:`~hmc_usd.structures.SkinnedCharacter`:
  the skinned meshes of a SkelRoot merged (in skinning-target order), their bind pose, joint
  weights in skeleton joint order, the skeleton's bind and animated world transforms and
  UsdSkel's own skinned points.  The evaluation's ground truth (:mod:`hmc_usd.eval.real`) and
  the user-library training data read characters with it.
* :func:`hmc_usd.usd.read_source.read_source` (the skinned branch) returns the animation,
  a :class:`~hmc_usd.structures.SourceAnimation`, of every mesh under the SkelRoot (blend
  shapes applied, unskinned meshes following their own transform), with the joints as a
  :class:`~hmc_usd.structures.Skeleton` (:func:`skeleton`).

What both share, and so is written once below:

* the bindings (``UsdSkel.Cache`` → ``Populate`` → ``ComputeSkelBindings``, instance proxies
  included) with duplicated joint paths refused (:func:`skel_bindings`);
* the joint order and parents of the skeleton (``SkelQuery.GetJointOrder`` /
  ``GetTopology``), bind transforms (``bindTransforms``, the skeleton's own transform when
  missing) and per-frame joint world transforms (``ComputeJointSkelTransforms``)
  (:func:`joint_topology`, :func:`bind_world`, :func:`joint_world`);
* the bind pose of a skinned mesh: authored points mapped by ``geomBindTransform`` into
  skeleton space, then by the Skeleton prim's local-to-world into the canonical frame
  (:func:`bind_pose`);
* UsdSkel's skinned points per frame (``ComputeSkinnedPoints``, after blend shapes)
  (:func:`skinned_frames`), in skeleton space;
* the mesh's influences, mapped from its own ``skel:joints`` order to the skeleton's
  (:func:`joint_weights`).

The two readers differ where their callers need it: which time the rest points and
``geomBindTransform`` are read at (the evaluation reads the default time, the retarget
the stage's rest time), and :func:`read_skinned` refuses a skeleton that moves rigidly over
time.  Everything returned is in the canonical frame (:func:`hmc_usd.usd.stage.canonical_matrix`),
4×4 column-vector.
"""

from __future__ import annotations

import numpy as np

from ..errors import bad_input
from ..structures import MeshRange, Skeleton, SkinnedCharacter
from . import stage as stage_mod
from .gf import gf_array_to_np, gf_to_np
from .meshes import apply_transform as _apply
from .meshes import check_finite, check_joint_paths, mesh_topology

__all__ = ["read_skinned", "skel_bindings", "animated_bindings", "skeleton"]


def skel_bindings(cache, root, label=None) -> list:
    """``(binding, skel_query)`` of every skeleton bound under a SkelRoot (instance proxies included).

    Raises BadInputError on a Skeleton with a duplicated joint path: UsdSkel drops such a
    skeleton (invalid topology) or binds one of the two joints; refusing it by name beats
    "no animation" or skinning to the wrong joint.
    """
    from pxr import Usd

    if label is None:
        label = stage_mod.stage_label(root.GetPrim().GetStage())
    pred = Usd.TraverseInstanceProxies()
    cache.Populate(root, pred)
    out = []
    for binding in cache.ComputeSkelBindings(root, pred):
        skel = binding.GetSkeleton()
        check_joint_paths(skel.GetJointsAttr().Get(), label, str(skel.GetPrim().GetPath()), "the Skeleton's joints")
        out.append((binding, cache.GetSkelQuery(skel)))
    return out


def animated_bindings(cache, root, label=None) -> list:
    """:func:`skel_bindings` whose skeleton has a SkelAnimation bound."""
    return [(b, q) for b, q in skel_bindings(cache, root, label) if q and q.GetAnimQuery()]


def joint_topology(skel_q) -> tuple[list, np.ndarray]:
    """Joint paths (skeleton order, parents before children) and (J,) int64 parent indices (-1: root)."""
    names = [str(j) for j in skel_q.GetJointOrder()]
    parents = np.asarray(skel_q.GetTopology().GetParentIndices(), dtype=np.int64)
    return names, parents


def bind_world(skel, to_c: np.ndarray, j_count: int) -> np.ndarray:
    """(J, 4, 4) joint bind transforms, canonical frame: ``to_c · bindTransforms``.

    ``to_c`` (4, 4) maps skeleton space to the canonical frame.  Without authored (or with
    mis-sized) ``bindTransforms`` every joint binds at the skeleton's own transform.
    """
    bind = skel.GetBindTransformsAttr().Get()
    if bind is not None and len(bind) == j_count:
        return to_c @ gf_array_to_np(bind)
    return np.tile(to_c, (j_count, 1, 1))


def joint_world(skel_q, tcs, to_c: np.ndarray) -> np.ndarray:
    """(T, J, 4, 4) animated joint world transforms at the time codes ``tcs``, canonical frame.

    ``to_c`` : (T, 4, 4) skeleton space → canonical per frame (the Skeleton prim may move).
    """
    per_frame = np.stack([gf_array_to_np(skel_q.ComputeJointSkelTransforms(t)) for t in tcs])  # (T, J, 4, 4)
    return np.asarray(to_c)[:, None] @ per_frame


def skeleton(skel_q, tcs, rest_to_c: np.ndarray, world_to_c: np.ndarray) -> Skeleton:
    """The joints of a skinned source: names, parents, bind (``rest_to_c``, (4, 4)) and
    per-frame world transforms (``world_to_c``, (T, 4, 4)), canonical frame."""
    names, parents = joint_topology(skel_q)
    bind = bind_world(skel_q.GetSkeleton(), rest_to_c, len(names))
    return Skeleton(joint_names=names, parents=parents, bind_world=bind, world=joint_world(skel_q, tcs, world_to_c))


def bind_pose(skin_q, points: np.ndarray, time, to_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A skinned mesh's bind pose: ``(local_to_canonical (4, 4), rest (N, 3) float64)``.

    ``points`` (N, 3) are the mesh's authored points; ``local_to_canonical = to_c ·
    geomBindTransform(time)`` with ``to_c`` the skeleton space → canonical map.
    """
    local_to_c = to_c @ gf_to_np(skin_q.GetGeomBindTransform(time))
    return local_to_c, _apply(local_to_c, points)


def blend_shape_setup(skin_q, mesh_prim):
    """A function ``apply(points: Vt.Vec3fArray, anim_weights)`` deforming points
    in place by the mesh's blend shapes, or None when it has none."""
    from pxr import UsdSkel

    if not skin_q.HasBlendShapes():
        return None
    bs_query = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(mesh_prim))
    if not bs_query or bs_query.GetNumBlendShapes() == 0:
        return None
    mapper = skin_q.GetBlendShapeMapper()
    point_indices = bs_query.ComputeBlendShapePointIndices()
    offsets = bs_query.ComputeSubShapePointOffsets()

    def apply(points, anim_weights):
        if anim_weights is None or len(anim_weights) == 0:
            return
        weights = mapper.Remap(anim_weights) if mapper is not None else anim_weights
        sub_w, bs_idx, sub_idx = bs_query.ComputeSubShapeWeights(weights)
        bs_query.ComputeDeformedPoints(sub_w, bs_idx, sub_idx, point_indices, offsets, points)

    return apply


def skinned_frames(skin_q, points_attr, base, tcs, xforms, label, prim_path, blend=None, bs_weights=None):
    """UsdSkel's skinned points of one mesh per frame: (T, N, 3) float64, *skeleton space*.

    Parameters
    ----------
    skin_q : UsdSkel.SkinningQuery
    points_attr : the mesh's ``points``; read per frame when it may vary over time
    base : Vt.Vec3fArray
        The points used at every frame when ``points`` does not vary; N is its length.
    tcs : list of Usd.TimeCode
    xforms : list of skinning transforms per frame (``SkelQuery.ComputeSkinningTransforms``)
    blend, bs_weights : optional :func:`blend_shape_setup` and per-frame blend-shape weights,
        applied before skinning (``ComputeSkinnedPoints`` does not).

    Raises BadInputError when the point count changes or UsdSkel cannot skin a frame.
    """
    from pxr import Vt

    varying = points_attr.ValueMightBeTimeVarying()
    n = len(base)
    posed = np.empty((len(tcs), n, 3))
    for i, t in enumerate(tcs):
        pts = Vt.Vec3fArray(points_attr.Get(t) if varying else base)  # copy: deformed in place
        if len(pts) != n:
            raise bad_input(f"point count changes over time ({len(pts)} != {n})", label, prim_path)
        if blend is not None:
            blend(pts, bs_weights[i])
        if not skin_q.ComputeSkinnedPoints(xforms[i], pts, t):
            raise bad_input(f"UsdSkel could not skin the mesh at time {t.GetValue():g}", label, prim_path)
        posed[i] = np.asarray(pts, dtype=np.float64)
    return posed


def joint_weights(skin_q, n: int, joint_names: list) -> "scipy.sparse.csr_matrix":
    """(N, J) float64 CSR influences of a skinned mesh, columns in the skeleton's joint order.

    Constant (rigid) influences are repeated for every point; the mesh's own ``skel:joints``
    order is mapped to ``joint_names``; duplicated (vertex, joint) entries are summed.
    """
    import scipy.sparse as sp

    idx, wts = skin_q.ComputeJointInfluences()
    k = skin_q.GetNumInfluencesPerComponent()
    idx = np.array(idx, dtype=np.int64).reshape(-1, k)
    wts = np.array(wts, dtype=np.float64).reshape(-1, k)
    if skin_q.IsRigidlyDeformed():
        idx, wts = np.repeat(idx, n, axis=0), np.repeat(wts, n, axis=0)
    mapper = skin_q.GetJointMapper()
    if mapper is not None and not mapper.IsIdentity():
        local_order = [str(j) for j in skin_q.GetJointOrder()]
        lut = np.array([joint_names.index(j) for j in local_order], dtype=np.int64)
        idx = lut[idx]
    w = sp.csr_matrix((wts.ravel(), (np.repeat(np.arange(n), k), idx.ravel())), shape=(n, len(joint_names)))
    w.sum_duplicates()
    return w


def read_skinned(stage, skel_root: str, times=None) -> SkinnedCharacter:
    """Read a skinned character through UsdSkel, as a rig.

    Parameters
    ----------
    stage : Usd.Stage
    skel_root : str
        Path of the SkelRoot prim (one skeleton bound to meshes).
    times : (T,) float, optional
        Time codes; default: the animation's joint-transform time samples.

    Returns
    -------
    SkinnedCharacter
        Over the SkelRoot's skinned Mesh prims in skinning-target order: ``rest_vertices``
        (V, 3) the bind pose (default-time points, or those at ``times[0]`` when no default
        is authored, through ``geomBindTransform``), ``faces`` (F, 3), ``weights`` (V, J) CSR,
        ``joint_names`` (UsdSkel paths), ``parents``, ``bind_world``, ``meshes``, ``times``,
        ``world`` (T, J, 4, 4) and UsdSkel's own skinned ``frames`` (T, V, 3); canonical frame.

    Raises
    ------
    BadInputError
        When the prim is not a SkelRoot with exactly one skeleton bound to meshes, the
        skeleton has no animation (and no ``times`` are given) or moves rigidly over time
        (not supported here), or a mesh or joint list is invalid.
    """
    from pxr import Usd, UsdGeom, UsdSkel

    label = stage_mod.stage_label(stage)
    prim = stage.GetPrimAtPath(skel_root)
    if not prim or not prim.IsA(UsdSkel.Root):
        raise bad_input("not a SkelRoot", label, skel_root)
    cache = UsdSkel.Cache()
    bindings = [(b, q) for b, q in skel_bindings(cache, UsdSkel.Root(prim), label) if b.GetSkinningTargets()]
    if len(bindings) != 1:
        raise bad_input(f"expected one bound skeleton, found {len(bindings)}", label, skel_root)
    binding, skel_q = bindings[0]
    anim_q = skel_q.GetAnimQuery()
    if times is None:
        times = anim_q.GetJointTransformTimeSamples() if anim_q else []
        if len(times) == 0:
            raise bad_input("skeleton has no animation", label, skel_root)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    tcs = [Usd.TimeCode(float(t)) for t in times]

    skel_prim = binding.GetSkeleton().GetPrim()
    xf = UsdGeom.Xformable(skel_prim)
    if xf.TransformMightBeTimeVarying():
        raise bad_input("animated skeleton transforms are not supported by the ground-truth builder", label,
                        str(skel_prim.GetPath()))
    # Canonical ← skeleton space (static, checked above).
    to_c = stage_mod.canonical_matrix(stage) @ gf_to_np(xf.ComputeLocalToWorldTransform(Usd.TimeCode.Default()))

    names, parents = joint_topology(skel_q)
    bind = bind_world(binding.GetSkeleton(), to_c, len(names))
    world = joint_world(skel_q, tcs, np.broadcast_to(to_c, (len(tcs), 4, 4)))
    xforms = [skel_q.ComputeSkinningTransforms(t) for t in tcs]

    rest_chunks, face_chunks, w_blocks, frame_chunks, ranges = [], [], [], [], []
    start = fstart = 0
    for skin_q in binding.GetSkinningTargets():
        mprim = skin_q.GetPrim()
        if not mprim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(mprim)
        mp = str(mprim.GetPath())
        if skin_q.HasJointInfluences():
            check_joint_paths(skin_q.GetJointOrder(), label, mp, "the mesh's skel:joints")
        local = mesh.GetPointsAttr().Get(Usd.TimeCode.Default())
        if local is None:
            local = mesh.GetPointsAttr().Get(tcs[0])
        if local is None or len(local) == 0:
            raise bad_input("mesh has no points (empty mesh)", label, mp)
        pts = np.array(local, dtype=np.float64)
        check_finite(pts, label, mp)
        n = len(pts)
        faces, _ = mesh_topology(mesh, n, Usd.TimeCode.Default(), label)
        local_to_c, rest = bind_pose(skin_q, pts, Usd.TimeCode.Default(), to_c)
        # UsdSkel's own skinning: the reference frames.
        posed = _apply(to_c, skinned_frames(skin_q, mesh.GetPointsAttr(), local, tcs, xforms, label, mp))

        rest_chunks.append(rest)
        face_chunks.append(faces + start)
        w_blocks.append(joint_weights(skin_q, n, names))
        frame_chunks.append(posed)
        ranges.append(MeshRange(mp, start, n, fstart, len(faces), local_to_c))
        start += n
        fstart += len(faces)
    if not rest_chunks:
        raise bad_input("SkelRoot has no skinned Mesh prims", label, skel_root)
    import scipy.sparse as sp

    return SkinnedCharacter(
        rest_vertices=np.concatenate(rest_chunks),
        faces=np.concatenate(face_chunks).astype(np.int64),
        weights=sp.vstack(w_blocks).tocsr(),
        joint_names=names,
        parents=parents,
        bind_world=bind,
        prim_path=str(skel_root),
        meshes=ranges,
        times=times,
        world=world,
        frames=np.concatenate(frame_chunks, axis=1),
    )
