"""A summary of what a stage holds, for ``hmc-usd info``.

Cheap: nothing is skinned, only metadata, counts and time samples are read.
"""

from __future__ import annotations

import numpy as np

from . import stage as stage_mod


def plural(n: int, word: str, many: str | None = None) -> str:
    """``1 mesh``, ``2 meshes``: ``many`` for the plural when it is not ``word + "s"``."""
    return f"{n} {word if n == 1 else (many or word + 's')}"


def _range(times):
    t = sorted(set(float(x) for x in times))
    return [t[0], t[-1]] if t else None


def _mesh_counts(prim, time):
    """(vertices, polygons, triangles) of a Mesh at ``time``."""
    from pxr import UsdGeom

    mesh = UsdGeom.Mesh(prim)
    pts = mesh.GetPointsAttr().Get(time)
    counts = mesh.GetFaceVertexCountsAttr().Get(time)
    c = np.asarray(counts if counts is not None else [], dtype=np.int64)
    return (0 if pts is None else len(pts)), int(c.size), int(np.maximum(c - 2, 0).sum())


def stage_info(stage, composed_over: str | None = None) -> dict:
    """Describe a stage.

    ``composed_over``: the input a result layer was composed over
    (:func:`~hmc_usd.usd.stage.open_result_over_input`), recorded as ``composed_over``.

    Returns
    -------
    dict (JSON-serialisable) with keys
        ``file``, ``composed_over`` (None unless a result layer was composed over its input), ``up_axis``, ``meters_per_unit`` (0.01 when unauthored, with
        ``meters_per_unit_authored``), ``time_codes_per_second``,
        ``start_time_code`` / ``end_time_code`` (None when no range is authored),
        ``default_prim``, ``skinned_characters`` (path, skeleton, joints,
        animation, frame_range, meshes, vertices, triangles),
        ``point_caches`` (path, vertices, frame_range, rest: where the rest mesh of the cache
        as a source is read, see :func:`~hmc_usd.usd.read_source.point_cache_rest`), ``meshes`` (every Mesh:
        path, vertices, faces, triangles, time_sampled, instance_proxy,
        skel_root), ``totals`` (meshes, vertices, triangles).
    """
    from pxr import Usd, UsdGeom, UsdSkel

    t_rest = stage_mod.rest_time(stage)
    has_range = stage.HasAuthoredTimeCodeRange()
    info = {
        "file": stage_mod.stage_label(stage),
        "composed_over": composed_over,
        "up_axis": stage_mod.up_axis(stage),
        "meters_per_unit": stage_mod.meters_per_unit(stage),
        "meters_per_unit_authored": bool(stage.HasAuthoredMetadata(UsdGeom.Tokens.metersPerUnit)),
        "time_codes_per_second": float(stage.GetTimeCodesPerSecond()),
        "start_time_code": float(stage.GetStartTimeCode()) if has_range else None,
        "end_time_code": float(stage.GetEndTimeCode()) if has_range else None,
        "default_prim": str(stage.GetDefaultPrim().GetPath()) if stage.GetDefaultPrim() else None,
    }
    meshes, skinned, caches = [], [], []
    cache = UsdSkel.Cache()
    pred = Usd.TraverseInstanceProxies()
    current_root = None
    for prim in Usd.PrimRange.Stage(stage, pred):
        if prim.IsA(UsdSkel.Root):
            current_root = str(prim.GetPath())
            root = UsdSkel.Root(prim)
            cache.Populate(root, pred)
            for binding in cache.ComputeSkelBindings(root, pred):
                skel_q = cache.GetSkelQuery(binding.GetSkeleton())
                anim_q = skel_q.GetAnimQuery() if skel_q else None
                times = []
                if anim_q:
                    times = list(anim_q.GetJointTransformTimeSamples()) + list(
                        anim_q.GetBlendShapeWeightTimeSamples()
                    )
                targets = [
                    q.GetPrim() for q in binding.GetSkinningTargets() if q.GetPrim().IsA(UsdGeom.Mesh)
                ]
                counts = [_mesh_counts(p, t_rest) for p in targets]
                skinned.append(
                    {
                        "path": current_root,
                        "skeleton": str(binding.GetSkeleton().GetPrim().GetPath()),
                        "joints": len(skel_q.GetJointOrder()) if skel_q else 0,
                        "animation": str(anim_q.GetPrim().GetPath()) if anim_q else None,
                        "frame_range": _range(times),
                        "frames": len(set(times)),
                        "meshes": [str(p.GetPath()) for p in targets],
                        "vertices": sum(c[0] for c in counts),
                        "triangles": sum(c[2] for c in counts),
                    }
                )
        if prim.IsA(UsdGeom.Mesh):
            path = str(prim.GetPath())
            inside = current_root if current_root and path.startswith(current_root + "/") else None
            attr = UsdGeom.Mesh(prim).GetPointsAttr()
            v, f, tri = _mesh_counts(prim, t_rest)
            sampled = attr.ValueMightBeTimeVarying()
            meshes.append(
                {
                    "path": path,
                    "vertices": v,
                    "faces": f,
                    "triangles": tri,
                    "time_sampled": bool(sampled),
                    "instance_proxy": bool(prim.IsInstanceProxy()),
                    "skel_root": inside,
                }
            )
            if sampled and inside is None:
                from .read_source import point_cache_rest

                times = attr.GetTimeSamples()
                caches.append(
                    {"path": path, "vertices": v, "frame_range": _range(times), "frames": len(times),
                     "rest": point_cache_rest(stage, [prim])[2]}
                )
    info["skinned_characters"] = skinned
    info["point_caches"] = caches
    info["meshes"] = meshes
    info["totals"] = {
        "meshes": len(meshes),
        "vertices": sum(m["vertices"] for m in meshes),
        "triangles": sum(m["triangles"] for m in meshes),
    }
    return info


def format_info(info: dict) -> str:
    """Human-readable multi-line text for :func:`stage_info`'s dict."""

    def rng(r):
        return "static" if not r else f"{r[0]:g}..{r[1]:g}"

    mpu = info["meters_per_unit"]
    lines = [
        f"{info['file']}",
    ]
    if info.get("composed_over"):
        lines.append(f"  a result layer (overs only), shown composed over its input {info['composed_over']}")
    lines += [
        f"  up axis {info['up_axis']}, {mpu:g} m/unit"
        + ("" if info["meters_per_unit_authored"] else " (unauthored: UsdGeom default)")
        + f", {info['time_codes_per_second']:g} time codes/s",
    ]
    if info["start_time_code"] is not None:
        lines.append(f"  time codes {info['start_time_code']:g}..{info['end_time_code']:g}")
    if info["default_prim"]:
        lines.append(f"  default prim {info['default_prim']}")
    lines.append(f"  skinned characters: {len(info['skinned_characters'])}")
    for c in info["skinned_characters"]:
        anim = c["animation"] or "no animation"
        lines.append(
            f"    {c['path']}  skeleton {c['skeleton']} ({c['joints']} joints), {anim}, "
            f"frames {rng(c['frame_range'])}, {plural(len(c['meshes']), 'mesh', 'meshes')}, "
            f"{plural(c['vertices'], 'vertex', 'vertices')}, {plural(c['triangles'], 'triangle')}"
        )
    lines.append(f"  point caches: {len(info['point_caches'])}")
    for c in info["point_caches"]:
        lines.append(f"    {c['path']}  {plural(c['vertices'], 'vertex', 'vertices')}, frames {rng(c['frame_range'])}, rest: {c['rest']}")
    t = info["totals"]
    lines.append(f"  meshes: {t['meshes']} ({plural(t['vertices'], 'vertex', 'vertices')}, "
                 f"{plural(t['triangles'], 'triangle')})")
    for m in info["meshes"]:
        flags = [
            f
            for f, on in (
                ("time-sampled", m["time_sampled"]),
                ("instance proxy", m["instance_proxy"]),
                (f"in {m['skel_root']}", m["skel_root"]),
            )
            if on
        ]
        extra = f"  [{', '.join(flags)}]" if flags else ""
        lines.append(f"    {m['path']}  {m['vertices']} v, {m['faces']} faces, {m['triangles']} tris{extra}")
    return "\n".join(lines)
