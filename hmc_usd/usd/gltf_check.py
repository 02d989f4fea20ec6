"""Does an imported character pose as its glTF file does?  UsdSkel's skinning against :mod:`hmc_usd.gltf`'s.

``hmc-usd import --check`` and ``benchmarks/import_library.py``.
"""

from __future__ import annotations

import numpy as np

from .. import gltf as G
from .from_gltf import plan_import

__all__ = ["check_import"]


def _usd_posed(stage, root_path: str, frames) -> list:
    """UsdSkel's skinned points of every mesh under ``root_path`` in the world, per frame of ``frames``:
    ``[{prim path: (n, 3)}, ...]`` (the skeleton bindings resolved once, for the clip bound now)."""
    from pxr import Usd, UsdGeom, UsdSkel, Vt

    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath(root_path))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    bindings = [(cache.GetSkelQuery(b.GetSkeleton()), UsdGeom.Xformable(b.GetSkeleton().GetPrim()),
                 list(b.GetSkinningTargets())) for b in cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)]
    out = []
    for frame in frames:
        t = Usd.TimeCode(frame)
        posed = {}
        for q, skel_xf, targets in bindings:
            xf = q.ComputeSkinningTransforms(t)
            to_world = np.array(skel_xf.ComputeLocalToWorldTransform(t))
            for sq in targets:
                prim = sq.GetPrim()
                pts = Vt.Vec3fArray(prim.GetAttribute("points").Get(t))
                if not sq.ComputeSkinnedPoints(xf, pts, t):
                    raise RuntimeError(f"UsdSkel could not skin {prim.GetPath()}")
                p = np.asarray(pts, dtype=np.float64)  # skeleton space → world (row vectors)
                posed[str(prim.GetPath())] = p @ to_world[:3, :3] + to_world[3, :3]
        out.append(posed)
    return out


def check_import(src, usd_path, frames_per_clip: int = 3, fps: float | None = None) -> dict:
    """Largest distance between UsdSkel's skinning of ``usd_path`` and the glTF file's own, per clip.

    ``frames_per_clip`` frames of every clip (first, last and evenly between; for a file with
    no clip, the rest pose).  Returns ``{"height": h, "clips": {name: max_err}, "max": e,
    "max_rel": e / h}`` with distances in the file's units and ``h`` the bind pose's height
    (its largest extent).
    """
    from pxr import Usd

    char = G.read_gltf(src)
    stage = Usd.Stage.Open(str(usd_path))
    root = next(p for p in stage.GetPrimAtPath("/World").GetChildren() if p.GetTypeName() == "SkelRoot")
    data = root.GetCustomData()
    fps = fps or float(data.get("fps", 30.0))
    plan = plan_import(char, fps=fps, name=root.GetName())
    mesh_paths = [f"{root.GetPath()}/Geom/{nm}" for nm in plan.piece_names]
    bind = np.concatenate([plan.bind_points(i) for i in range(len(char.pieces))])
    height = float(np.ptp(bind, axis=0).max())
    vset = root.GetVariantSets().GetVariantSet("clip")
    result = {}
    todo = [(None, None, [0.0])]
    if char.clips:
        todo = []
        for nm in data.get("clipOrder", []):
            c = int(data["clips"][nm]["gltfIndex"])
            frames = G.clip_frames(char.clips[c], fps)
            pick = np.unique(np.linspace(0, len(frames) - 1, frames_per_clip).round().astype(int))
            todo.append((nm, char.clips[c], [float(frames[k]) for k in pick]))
    for nm, clip, frames in todo:
        if nm is not None:
            vset.SetVariantSelection(nm)
        worst = 0.0
        for f, got in zip(frames, _usd_posed(stage, str(root.GetPath()), frames)):
            ref = G.posed_points(char, clip, f / fps)
            for path, r in zip(mesh_paths, ref):
                worst = max(worst, float(np.max(np.linalg.norm(got[path] - r, axis=1))) if len(r) else 0.0)
        result[nm or "(rest)"] = worst
    e = max(result.values())
    return {"height": height, "clips": result, "max": e, "max_rel": e / height if height > 0 else float("inf"),
            "frames": sum(len(f) for _, _, f in todo)}
