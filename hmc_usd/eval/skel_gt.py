"""Ground truth from skeletons: UsdSkel characters posed with numpy LBS.

Used by the evaluation on real data (:mod:`hmc_usd.eval.real`), independent
of the retargeting pipeline's methods.  Characters are
:class:`~hmc_usd.structures.SkinnedCharacter` rigs read through UsdSkel by
:func:`hmc_usd.usd.read_skel.read_skinned` (weights, bind pose, joint world
transforms, and UsdSkel's own skinned frames as a reference); this module only
evaluates:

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

import numpy as np

from ..geometry.skinning import lbs
from ..structures import SkinnedCharacter
# The reader's old name here (training/user_data.py imports it from this module).


def own_skinning(char: SkinnedCharacter) -> np.ndarray:
    """The character's own skinning transforms ``world(t) · bind⁻¹``: (T, J, 4, 4)."""
    return char.world @ np.linalg.inv(char.bind_world)[None]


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
    ht = target.bind_world[jt, 1, 3] - target.rest_vertices[:, 1].min()
    hs = source.bind_world[js, 1, 3] - source.rest_vertices[:, 1].min()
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
    d_src = _nearest_rotation(source.world[:, :, :3, :3] @ np.linalg.inv(source.bind_world[:, :3, :3])[None])
    p_bind = target.bind_world[:, :3, 3]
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
            pos[:, j] = p_bind[j] + root_scale * (source.world[:, s, :3, 3] - source.bind_world[s, :3, 3])
        else:
            pos[:, j] = p_bind[j]
    out = np.zeros((t_count, j_count, 4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = pos - np.einsum("tjab,jb->tja", rot, p_bind)
    out[..., 3, 3] = 1.0
    return out
