"""Reading the unrigged *target* character: every Mesh under one prim, merged.

Rest points are the authored points at the rest time code
(:func:`hmc_usd.usd.stage.rest_time`: the stage's start time code, else the
default time) × the mesh's local-to-world at that time × the canonical
matrix.  Each :class:`~hmc_usd.structures.MeshRange` keeps that combined
``local_to_canonical`` transform so a writer can map results back to the
mesh's own space with its inverse.  Meshes inside instances are read through
instance proxies; the instanceable ancestors are listed in
``TargetCharacter.instance_roots`` (a writer has to un-instance them).

**A rigged target** (our decision): a mesh that UsdSkel skins (a skinning
target of a SkelRoot at or above it) is read in its *bind pose*, as a source
is: authored points × ``primvars:skel:geomBindTransform`` × the Skeleton's
local-to-world at the rest time × the canonical matrix.  Its raw points alone
are in whatever space the geomBindTransform maps from (glTF conversions: Z-up,
so the character would lie on its back).  Its ``MeshRange.skel_bound`` is set
and its ``local_to_canonical`` is the mesh's own transform: the writer switches
the input's skinning off on that mesh, after which that transform is what
places the written points (otherwise UsdSkel would deform them a second time).

**What the writer needs** from the input stage is captured here too, at the
same rest time (:func:`read_write_context`, kept as
``TargetCharacter.write_context``): the authored normals and UsdSkel
properties the written layers must block, the canonical → target-root
transform of the rig's skeleton space, and whether the target can become a
SkelRoot.  The writer then never queries the live stage about the target.
"""

from __future__ import annotations

import numpy as np

from ..errors import bad_input
from ..structures import AuthoredAttribute, MeshRange, MeshWriteContext, TargetCharacter, WriteContext
from . import stage as stage_mod
from .gf import gf_to_np
from .meshes import check_character, check_finite, check_joint_paths, rest_mesh
from .meshes import mesh_prims as _mesh_prims


def _instance_roots(prim) -> list:
    """Instanceable prims on the path from ``prim`` up to the stage root
    (instances above the target prim count: the writer must break them too)."""
    roots = []
    p = prim
    while p and not p.IsPseudoRoot():
        if p.IsInstance():
            roots.append(str(p.GetPath()))
        p = p.GetParent()
    return roots[::-1]


def _skel_bindings(meshes, label=None) -> dict:
    """UsdSkel skinning of the target's meshes: ``{mesh path: (skinning query, Skeleton prim)}``.

    Only meshes that UsdSkel would deform (joint influences or blend shapes,
    under a SkelRoot, bound to a Skeleton) are listed.
    """
    from pxr import UsdSkel

    from .read_skel import skel_bindings

    roots = {}
    for m in meshes:
        root = UsdSkel.Root.Find(m)
        if root:
            roots.setdefault(str(root.GetPrim().GetPath()), root)
    out = {}
    if not roots:
        return out
    cache = UsdSkel.Cache()
    for root in roots.values():
        for binding, _ in skel_bindings(cache, root, label):
            skel = binding.GetSkeleton().GetPrim()
            for skin_q in binding.GetSkinningTargets():
                if skin_q.HasJointInfluences() or skin_q.HasBlendShapes():
                    out[str(skin_q.GetPrim().GetPath())] = (skin_q, skel)
    return out


def _check_invertible(matrix: np.ndarray, label, prim_path) -> None:
    """Refuse a singular (zero-scale) or non-finite mesh transform: results are written
    in the mesh's own space through its inverse."""
    m = np.asarray(matrix[:3, :3], dtype=np.float64)
    if not np.all(np.isfinite(matrix)):
        raise bad_input("mesh transform contains NaN or inf", label, prim_path)
    scale = np.abs(m).max()
    if scale == 0 or abs(np.linalg.det(m)) <= 1e-12 * scale**3:
        raise bad_input("mesh transform is singular (a zero scale); results cannot be written in its space",
                        label, prim_path)


#: UsdSkel properties of an input mesh that make UsdSkel deform it (``skel:skeleton`` is
#: inherited, so it is only cleared on the mesh itself).
_SKIN_ATTRS = ("primvars:skel:jointIndices", "primvars:skel:jointWeights", "skel:joints", "skel:blendShapes")
_SKIN_RELS = ("skel:skeleton", "skel:blendShapeTargets")
#: What the rig layer must still clear after authoring its own binding (influences, skeleton,
#: joint order, skinning method): the input's blend shapes would add shape, its dual-quaternion
#: blend weights would mix into our linear blend.
_RIG_STALE_ATTRS = ("skel:blendShapes", "primvars:skel:skinningBlendWeights")
_RIG_STALE_RELS = ("skel:blendShapeTargets",)
_NORMALS = ("normals", "primvars:normals")


def _authored_attrs(prim, names) -> tuple:
    """Those of ``names`` that ``prim`` authors (a value or time samples), as AuthoredAttribute."""
    from pxr import Sdf

    out = []
    for name in names:
        attr = prim.GetAttribute(name) if prim else None
        if attr and (attr.HasAuthoredValue() or attr.GetNumTimeSamples() > 0):
            out.append(AuthoredAttribute(name, str(attr.GetTypeName()),
                                         attr.GetVariability() == Sdf.VariabilityUniform))
    return tuple(out)


def _authored_rels(prim, names) -> list:
    return [name for name in names if (rel := prim.GetRelationship(name)) and rel.HasAuthoredTargets()]


def _mesh_write_context(prim, skel_bound: bool) -> MeshWriteContext:
    """The input's normals and skinning on one target mesh that the written layers switch off."""
    if not prim:
        return MeshWriteContext()
    skin_attrs, skin_rels = (), ()
    if skel_bound:
        skin_attrs = _authored_attrs(prim, _SKIN_ATTRS)
        rels = _authored_rels(prim, _SKIN_RELS)
        if "skel:skeleton" not in rels:
            rels.append("skel:skeleton")  # an empty list here also stops the one inherited from the SkelRoot
        skin_rels = tuple(rels)
    return MeshWriteContext(
        stale_normals=_authored_attrs(prim, _NORMALS),
        skinning_attributes=skin_attrs,
        skinning_relationships=skin_rels,
        rig_stale_attributes=_authored_attrs(prim, _RIG_STALE_ATTRS),
        rig_stale_relationships=tuple(_authored_rels(prim, _RIG_STALE_RELS)),
    )


def can_hold_rig(prim) -> bool:
    """Whether ``prim`` can become the rig's SkelRoot: it exists and is neither a Mesh nor the pseudo-root."""
    from pxr import UsdGeom

    return bool(prim) and not prim.IsA(UsdGeom.Mesh) and not prim.IsPseudoRoot()


def read_write_context(stage, prim_path: str, meshes: list, time=None) -> WriteContext:
    """Capture what the writer needs from ``stage`` about the target at ``prim_path``.

    Parameters
    ----------
    stage : Usd.Stage
    prim_path : str
        The target prim.
    meshes : list[MeshRange]
        The target's meshes (``local_to_canonical`` read at ``time``).
    time : Usd.TimeCode, optional
        Default :func:`hmc_usd.usd.stage.rest_time`, the time the reader reads rest
        points and transforms at.

    Returns
    -------
    WriteContext
        ``canonical_to_root`` (4, 4) float64 is ``(mesh → root) · (canonical → mesh)`` for
        the first mesh, all at ``time`` (a target prim that is not Xformable counts as
        world space, as the writer always did); None when the target prim's transform
        is singular (no rig can be written in its space).
    """
    from pxr import UsdGeom

    t = stage_mod.rest_time(stage) if time is None else time
    xf_cache = UsdGeom.XformCache(t)

    def world(path: str) -> np.ndarray:
        prim = stage.GetPrimAtPath(path)
        if not prim or not prim.IsA(UsdGeom.Xformable):
            return np.eye(4)
        return gf_to_np(xf_cache.GetLocalToWorldTransform(prim))

    root = stage.GetPrimAtPath(prim_path)
    m0 = meshes[0]
    try:
        mesh_to_root = np.linalg.inv(world(prim_path)) @ world(m0.prim_path)
        canon_to_root = mesh_to_root @ np.linalg.inv(np.asarray(m0.local_to_canonical, dtype=np.float64))
    except np.linalg.LinAlgError:  # a zero-scaled root above a mesh that resets the xform stack
        canon_to_root = None
    return WriteContext(
        rest_time=None if t.IsDefault() else float(t.GetValue()),
        canonical_to_root=canon_to_root,
        can_hold_rig=can_hold_rig(root),
        meshes=tuple(_mesh_write_context(stage.GetPrimAtPath(m.prim_path), m.skel_bound) for m in meshes),
    )


def read_target(stage, target: str) -> TargetCharacter:
    """Read and merge every Mesh at or under ``target``.

    Parameters
    ----------
    stage : Usd.Stage
    target : str
        Prim path (``--target``).

    Returns
    -------
    TargetCharacter
        ``rest_vertices`` (V, 3) float64 canonical frame (bind pose for meshes
        UsdSkel skins), ``faces`` (F, 3) int64 fan-triangulated and
        right-handed, one MeshRange per mesh in traversal order,
        ``instance_roots`` sorted by traversal order, ``write_context``
        (:func:`read_write_context`) at the rest time.

    Raises
    ------
    BadInputError
        Missing prim, no Mesh under it, empty mesh, NaN/inf points, bad topology.
    """
    from pxr import UsdGeom

    label = stage_mod.stage_label(stage)
    target = str(target)
    prim = stage.GetPrimAtPath(target) if target.startswith("/") else None
    if prim is None or not prim.IsValid():
        raise bad_input("target prim not found", label, target)
    meshes = _mesh_prims(prim)
    if not meshes:
        kind = prim.GetTypeName() or "typeless prim"
        raise bad_input(f"target is not a mesh ({kind}) and has no Mesh prims under it", label, target)
    canon = stage_mod.canonical_matrix(stage)
    t_rest = stage_mod.rest_time(stage)
    xf_cache = UsdGeom.XformCache(t_rest)
    skinned = _skel_bindings(meshes, label)

    ranges, rest_chunks, face_chunks, roots = [], [], [], []
    start = fstart = 0
    for m in meshes:
        mp = str(m.GetPath())
        mesh = UsdGeom.Mesh(m)
        local, faces = rest_mesh(mesh, t_rest, label)
        local_to_c = canon @ gf_to_np(xf_cache.GetLocalToWorldTransform(m))
        _check_invertible(local_to_c, label, mp)
        rest_to_c = local_to_c
        if mp in skinned:
            skin_q, skel = skinned[mp]
            if skin_q.HasJointInfluences():
                geom_bind = gf_to_np(skin_q.GetGeomBindTransform(t_rest))
                rest_to_c = canon @ gf_to_np(xf_cache.GetLocalToWorldTransform(skel)) @ geom_bind
        world = local @ rest_to_c[:3, :3].T + rest_to_c[:3, 3]
        check_finite(world, label, mp, "world-space points")
        ranges.append(MeshRange(mp, start, len(local), fstart, len(faces), local_to_c, skel_bound=mp in skinned))
        rest_chunks.append(world)
        face_chunks.append(faces + start)
        start += len(local)
        fstart += len(faces)
        if m.IsInstanceProxy():
            for r in _instance_roots(m):
                if r not in roots:
                    roots.append(r)
    rest = np.concatenate(rest_chunks)
    faces = np.concatenate(face_chunks).astype(np.int64)
    check_character(rest, faces, ranges, label, target)
    return TargetCharacter(
        prim_path=target,
        rest_vertices=rest,
        faces=faces,
        meshes=ranges,
        instance_roots=roots,
        write_context=read_write_context(stage, target, ranges, t_rest),
    )
