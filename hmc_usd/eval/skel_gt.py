"""Ground truth from skeletons: UsdSkel characters posed with numpy LBS.

Used by the evaluation on real data (:mod:`hmc_usd.eval.real`), independent
of the retargeting pipeline's readers:

* :func:`load_skinned` reads a SkelRoot's skeleton, skinning weights and rest
  mesh through UsdSkel (``UsdSkel.Cache`` → ``SkinningQuery``), plus UsdSkel's
  own skinned frames (``ComputeSkinnedPoints``) as a reference.
* :func:`world_rotation_transfer` poses a *target* skeleton with a source's
  motion by world-space rotation changes relative to the bind pose:
  joint ``j`` of the target turns by ``ΔR_j(t) = R_world(t) · R_bind⁻¹`` of
  its matched source joint; bone vectors rotate with their parent's change;
  the root moves by the source root's displacement scaled by the ratio of
  the root joints' heights (hip heights: strides scale with leg length).
  (Copying *local* rotations is wrong when joint axes differ, as they do
  between CesiumMan and RiggedFigure; see ../shared/data/README.md.)
* :func:`skin` applies skinning transforms with :func:`hmc_usd.geometry.skinning.lbs`.

Everything is in the canonical frame (Y-up, metres), 4×4 column-vector.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import bad_input
from ..geometry.skinning import lbs


@dataclass(frozen=True)
class SkinnedCharacter:
    """A UsdSkel character, merged over its skinned meshes, in the canonical frame.

    Attributes
    ----------
    prim_path : str
        The SkelRoot.
    joint_names : list[str]
        Skeleton joint paths (``"Hips/Spine"``), length J, parents before children.
    parents : (J,) int64
        Parent index per joint, -1 for roots.
    bind : (J, 4, 4) float64
        Joint bind transforms (canonical frame).
    world : (T, J, 4, 4) float64
        Animated joint world transforms (canonical frame) at ``times``.
    times : (T,) float64
        USD time codes.
    rest_vertices : (V, 3) float64
        Bind-pose mesh (geomBindTransform applied), canonical frame.
    weights : (V, J) scipy.sparse.csr_matrix
        Joint influences in skeleton joint order.
    mesh_names : list[str]
        Mesh prim paths in merge order; ``mesh_ranges[i] = (start, count)``.
    mesh_ranges : list[tuple[int, int]]
    frames : (T, V, 3) float64
        UsdSkel's own skinned points at ``times`` (canonical frame): the reference.
    """

    prim_path: str
    joint_names: list
    parents: np.ndarray
    bind: np.ndarray
    world: np.ndarray
    times: np.ndarray
    rest_vertices: np.ndarray
    weights: sp.csr_matrix
    mesh_names: list
    mesh_ranges: list
    frames: np.ndarray

    def height(self) -> float:
        """Y extent of the bind-pose mesh (canonical units, metres)."""
        return float(np.ptp(self.rest_vertices[:, 1]))


def load_skinned(stage, skel_root: str, times=None) -> SkinnedCharacter:
    """Read a skinned character through UsdSkel.

    Parameters
    ----------
    stage : Usd.Stage
    skel_root : str
        Path of the SkelRoot prim (one skeleton bound).
    times : (T,) float, optional
        Time codes; default: the animation's joint-transform time samples.

    Returns
    -------
    SkinnedCharacter

    Raises
    ------
    BadInputError
        When the prim is not a SkelRoot with exactly one animated skeleton, or
        the skeleton moves rigidly over time (not supported here).
    """
    from pxr import Usd, UsdGeom, UsdSkel, Vt

    from ..usd.gf import gf_array_to_np
    from ..usd.stage import canonical_matrix, stage_label

    label = stage_label(stage)
    prim = stage.GetPrimAtPath(skel_root)
    if not prim or not prim.IsA(UsdSkel.Root):
        raise bad_input("not a SkelRoot", label, skel_root)
    root = UsdSkel.Root(prim)
    cache = UsdSkel.Cache()
    pred = Usd.TraverseInstanceProxies()
    cache.Populate(root, pred)
    bindings = [b for b in cache.ComputeSkelBindings(root, pred) if b.GetSkinningTargets()]
    if len(bindings) != 1:
        raise bad_input(f"expected one bound skeleton, found {len(bindings)}", label, skel_root)
    binding = bindings[0]
    skel_q = cache.GetSkelQuery(binding.GetSkeleton())
    anim_q = skel_q.GetAnimQuery()
    if times is None:
        times = anim_q.GetJointTransformTimeSamples() if anim_q else []
        if len(times) == 0:
            raise bad_input("skeleton has no animation", label, skel_root)
    times = np.asarray(times, dtype=np.float64).reshape(-1)

    skel_prim = binding.GetSkeleton().GetPrim()
    xf = UsdGeom.Xformable(skel_prim)
    if xf.TransformMightBeTimeVarying():
        raise bad_input("animated skeleton transforms are not supported by the ground-truth builder", label,
                        str(skel_prim.GetPath()))
    # Canonical ← skeleton space (static, checked above).
    to_c = canonical_matrix(stage) @ gf_array_to_np(xf.ComputeLocalToWorldTransform(Usd.TimeCode.Default()))[0]

    topo = skel_q.GetTopology()
    names = [str(j) for j in skel_q.GetJointOrder()]
    parents = np.array([topo.GetParent(i) for i in range(len(names))], dtype=np.int64)
    bind = to_c @ gf_array_to_np(binding.GetSkeleton().GetBindTransformsAttr().Get())
    world = np.stack(
        [to_c @ gf_array_to_np(skel_q.ComputeJointSkelTransforms(Usd.TimeCode(float(t)))) for t in times]
    )

    rest_chunks, w_blocks, frame_chunks, mesh_names, ranges = [], [], [], [], []
    start = 0
    for skin_q in binding.GetSkinningTargets():
        mprim = skin_q.GetPrim()
        if not mprim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(mprim)
        local = mesh.GetPointsAttr().Get(Usd.TimeCode.Default())
        if local is None:
            local = mesh.GetPointsAttr().Get(Usd.TimeCode(float(times[0])))
        pts = np.array(local, dtype=np.float64)
        n = len(pts)
        gbt = gf_array_to_np(skin_q.GetGeomBindTransform())[0]
        rest = pts @ (to_c @ gbt)[:3, :3].T + (to_c @ gbt)[:3, 3]

        # Influences, mapped from the mesh's own joint order to the skeleton's.
        idx, wts = skin_q.ComputeJointInfluences()
        k = skin_q.GetNumInfluencesPerComponent()
        idx = np.array(idx, dtype=np.int64).reshape(-1, k)
        wts = np.array(wts, dtype=np.float64).reshape(-1, k)
        if skin_q.IsRigidlyDeformed():
            idx, wts = np.repeat(idx, n, axis=0), np.repeat(wts, n, axis=0)
        mapper = skin_q.GetJointMapper()
        if mapper is not None and not mapper.IsIdentity():
            local_order = [str(j) for j in skin_q.GetJointOrder()]
            lut = np.array([names.index(j) for j in local_order], dtype=np.int64)
            idx = lut[idx]
        w = sp.csr_matrix((wts.ravel(), (np.repeat(np.arange(n), k), idx.ravel())), shape=(n, len(names)))
        w.sum_duplicates()

        # UsdSkel's own skinning: the reference frames.
        posed = np.empty((len(times), n, 3))
        for i, t in enumerate(times):
            tc = Usd.TimeCode(float(t))
            buf = Vt.Vec3fArray(mesh.GetPointsAttr().Get(tc) or local)
            skin_q.ComputeSkinnedPoints(skel_q.ComputeSkinningTransforms(tc), buf, tc)
            posed[i] = np.array(buf, dtype=np.float64) @ to_c[:3, :3].T + to_c[:3, 3]

        rest_chunks.append(rest)
        w_blocks.append(w)
        frame_chunks.append(posed)
        mesh_names.append(str(mprim.GetPath()))
        ranges.append((start, n))
        start += n
    if not rest_chunks:
        raise bad_input("SkelRoot has no skinned Mesh prims", label, skel_root)
    return SkinnedCharacter(
        prim_path=str(skel_root),
        joint_names=names,
        parents=parents,
        bind=bind,
        world=world,
        times=times,
        rest_vertices=np.concatenate(rest_chunks),
        weights=sp.vstack(w_blocks).tocsr(),
        mesh_names=mesh_names,
        mesh_ranges=ranges,
        frames=np.concatenate(frame_chunks, axis=1),
    )


def own_skinning(char: SkinnedCharacter) -> np.ndarray:
    """The character's own skinning transforms ``world(t) · bind⁻¹``: (T, J, 4, 4)."""
    return char.world @ np.linalg.inv(char.bind)[None]


def skin(char: SkinnedCharacter, skinning: np.ndarray) -> np.ndarray:
    """Numpy LBS of the character's bind-pose mesh: (T, J, 4, 4) → (T, V, 3) canonical."""
    return lbs(char.rest_vertices, char.weights, skinning)


def _leaf(name: str) -> str:
    return name.rsplit("/", 1)[-1]


def match_joints(source_names, source_parents, target_names, target_parents) -> np.ndarray:
    """Joint correspondence target → source.

    By leaf name first (ignoring case and a ``Skeleton_``-style prefix); when
    that does not match every target joint, by order, provided the two
    hierarchies are identical (same parent array).

    Returns
    -------
    (J_t,) int64
        Source joint index per target joint, -1 where unmatched.

    Raises
    ------
    ValueError
        When neither names nor topology give a correspondence.
    """

    def norm(n):
        return re.sub(r"^(skeleton|armature|mixamorig)[_:]", "", _leaf(n).lower())

    src = {norm(n): i for i, n in enumerate(source_names)}
    by_name = np.array([src.get(norm(n), -1) for n in target_names], dtype=np.int64)
    if (by_name >= 0).all() and len(set(by_name.tolist())) == len(by_name):
        return by_name
    if np.array_equal(np.asarray(source_parents), np.asarray(target_parents)):
        return np.arange(len(target_names), dtype=np.int64)
    if (by_name >= 0).sum() >= max(1, len(target_names) // 2):
        return by_name
    raise ValueError(
        f"cannot match joints: {int((by_name >= 0).sum())}/{len(target_names)} names match "
        "and the hierarchies differ"
    )


def _nearest_rotation(a: np.ndarray) -> np.ndarray:
    """Closest rotations (polar factor) of (..., 3, 3) matrices (removes scale, no reflection)."""
    u, _, vt = np.linalg.svd(a)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, -1] *= d[..., None]
    return u @ vt


def hip_height_ratio(source: SkinnedCharacter, target: SkinnedCharacter, joint_map=None) -> float:
    """Target / source height of the root joint above the rest mesh's lowest point.

    The root is the target's first root joint and its matched source joint;
    falls back to the mesh-height ratio when either root is not above the
    mesh's lowest point (e.g. a root joint at the feet).
    """
    if joint_map is None:
        joint_map = match_joints(source.joint_names, source.parents, target.joint_names, target.parents)
    roots = [j for j, p in enumerate(target.parents) if p < 0 and joint_map[j] >= 0]
    fallback = target.height() / source.height()
    if not roots:
        return fallback
    jt, js = roots[0], int(joint_map[roots[0]])
    ht = target.bind[jt, 1, 3] - target.rest_vertices[:, 1].min()
    hs = source.bind[js, 1, 3] - source.rest_vertices[:, 1].min()
    if ht <= 0.05 * target.height() or hs <= 0.05 * source.height():
        return fallback
    return float(ht / hs)


def world_rotation_transfer(
    source: SkinnedCharacter,
    target: SkinnedCharacter,
    joint_map: np.ndarray | None = None,
    root_scale: float | str = "hip",
) -> np.ndarray:
    """Skinning transforms that pose ``target``'s skeleton with ``source``'s motion.

    Parameters
    ----------
    source, target : SkinnedCharacter
    joint_map : (J_t,) int, optional
        Source joint per target joint (-1: inherit the parent's rotation
        change); default :func:`match_joints`.
    root_scale : float or "hip" or "height"
        Factor on the source root's displacement.  ``"hip"`` (default): the
        ratio of the root joints' bind heights above each rest mesh's lowest
        point (strides scale with leg length, as in the training data, see
        :func:`hip_height_ratio`); ``"height"``: the ratio of mesh heights.

    Returns
    -------
    (T, J_t, 4, 4) float64
        Rest → posed transforms of the target joints for :func:`skin`.
    """
    if joint_map is None:
        joint_map = match_joints(source.joint_names, source.parents, target.joint_names, target.parents)
    joint_map = np.asarray(joint_map, dtype=np.int64)
    if root_scale == "hip":
        root_scale = hip_height_ratio(source, target, joint_map)
    elif root_scale == "height":
        root_scale = target.height() / source.height()
    root_scale = float(root_scale)
    t_count = len(source.times)
    # World rotation change of every source joint relative to its bind pose.
    d_src = _nearest_rotation(source.world[:, :, :3, :3] @ np.linalg.inv(source.bind[:, :3, :3])[None])
    p_bind = target.bind[:, :3, 3]
    j_count = len(target.joint_names)
    rot = np.empty((t_count, j_count, 3, 3))
    pos = np.empty((t_count, j_count, 3))
    for j in range(j_count):  # UsdSkel orders parents before children
        par = int(target.parents[j])
        s = int(joint_map[j])
        if s >= 0:
            rot[:, j] = d_src[:, s]
        elif par >= 0:
            rot[:, j] = rot[:, par]
        else:
            rot[:, j] = np.eye(3)
        if par >= 0:
            pos[:, j] = pos[:, par] + rot[:, par] @ (p_bind[j] - p_bind[par])
        elif s >= 0 and source.parents[s] < 0:
            pos[:, j] = p_bind[j] + root_scale * (source.world[:, s, :3, 3] - source.bind[s, :3, 3])
        else:
            pos[:, j] = p_bind[j]
    out = np.zeros((t_count, j_count, 4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = pos - np.einsum("tjab,jb->tja", rot, p_bind)
    out[..., 3, 3] = 1.0
    return out
