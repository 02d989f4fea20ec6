"""Reading the unrigged *target* character: every Mesh under one prim, merged.

Rest points are the authored points at the rest time code
(:func:`hmc_usd.usd.stage.rest_time`: the stage's start time code, else the
default time) × the mesh's local-to-world at that time × the canonical
matrix.  Each :class:`~hmc_usd.structures.MeshRange` keeps that combined
``local_to_canonical`` transform so a writer can map results back to the
mesh's own space with its inverse.  Meshes inside instances are read through
instance proxies; the instanceable ancestors are listed in
``TargetCharacter.instance_roots`` (a writer has to un-instance them).
"""

from __future__ import annotations

import numpy as np

from ..errors import bad_input
from ..structures import MeshRange, TargetCharacter
from . import stage as stage_mod
from .read_source import _mesh_prims, check_finite, rest_mesh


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
        ``rest_vertices`` (V, 3) float64 canonical frame, ``faces`` (F, 3)
        int64 fan-triangulated and right-handed, one MeshRange per mesh in
        traversal order, ``instance_roots`` sorted by traversal order.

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

    ranges, rest_chunks, face_chunks, roots = [], [], [], []
    start = fstart = 0
    for m in meshes:
        mp = str(m.GetPath())
        mesh = UsdGeom.Mesh(m)
        local, faces = rest_mesh(mesh, t_rest, label)
        local_to_c = canon @ stage_mod.gf_to_np(xf_cache.GetLocalToWorldTransform(m))
        world = local @ local_to_c[:3, :3].T + local_to_c[:3, 3]
        check_finite(world, label, mp, "world-space points")
        ranges.append(MeshRange(mp, start, len(local), fstart, len(faces), local_to_c))
        rest_chunks.append(world)
        face_chunks.append(faces + start)
        start += len(local)
        fstart += len(faces)
        if m.IsInstanceProxy():
            for r in _instance_roots(m):
                if r not in roots:
                    roots.append(r)
    return TargetCharacter(
        prim_path=target,
        rest_vertices=np.concatenate(rest_chunks),
        faces=np.concatenate(face_chunks).astype(np.int64),
        meshes=ranges,
        instance_roots=roots,
    )
