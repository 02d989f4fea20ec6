"""Reading the animated *source* character of a stage.

Two kinds of source are understood:

* **Skinned**: a ``SkelRoot`` whose skeleton has a bound ``SkelAnimation``.
  Posed points come from UsdSkel itself (``UsdSkel.Cache`` →
  ``ComputeSkelBindings`` → ``SkinningQuery.ComputeSkinnedPoints``), with
  blend shapes applied first (``UsdSkel.BlendShapeQuery``), then moved from
  skeleton space to world by the Skeleton prim's local-to-world at each time.
  The UsdSkel queries are those of :mod:`hmc_usd.usd.read_skel`, which also reads
  the same character as a rig (:func:`~hmc_usd.usd.read_skel.read_skinned`).
  Meshes under the SkelRoot that are not skinned follow their own transform;
  a mesh with blend shapes but no joint influences is deformed by its blend
  shapes and then follows its own transform (what ``UsdSkel.BakeSkinning``
  produces: its blend-shape motion is source motion, never a still result).
* **Point cache**: a ``Mesh`` with time-sampled ``points`` (or an ``Xform``
  holding several meshes): ``points(t)`` × mesh local-to-world(t).

All meshes of the character are merged (one vertex array, one face array)
with a :class:`~hmc_usd.structures.MeshRange` per mesh, and converted to the
canonical frame (:func:`hmc_usd.usd.stage.canonical_matrix`).

**Rest mesh of a skinned source** (our decision): the *bind pose*, i.e. the
authored points (at the rest time code, see :func:`stage.rest_time`) mapped by
``primvars:skel:geomBindTransform`` into skeleton space, then to world by the
Skeleton prim's local-to-world at the rest time.  This is exactly what
UsdSkel produces when the animation equals the bind transforms (and the
skeleton has not moved), and it does not depend on the selected frames.
Blend shapes are not applied to the rest mesh.  ``MeshRange.local_to_canonical``
is the transform that maps the mesh's authored points to ``rest_vertices``
(``C · L2W_skel · geomBind`` for skinned meshes, ``C · L2W_mesh`` otherwise).

Here: discovery (:func:`find_sources`), the point-cache and skinned readers and the point-cache
rest (:func:`point_cache_rest`).  The mesh-reading kit they share with the target and rig readers
(topology, points, checks, transforms) is :mod:`hmc_usd.usd.meshes`; the memory policy (refuse a
job that cannot fit before reading its frames) is :mod:`hmc_usd.usd.memory`.
"""

from __future__ import annotations

import numpy as np

from ..errors import bad_input
from ..structures import MeshRange, SourceAnimation
from . import read_skel
from . import stage as stage_mod
from .memory import check_sizes as _check_sizes
from .meshes import apply_transform as _apply
from .meshes import check_character, check_finite, check_joint_paths, mesh_topology, points_at, rest_mesh
from .meshes import mesh_prims as _mesh_prims
from .meshes import skel_root_ancestor as _skel_root_ancestor
from .meshes import triangulate  # noqa: F401  (public here before hmc_usd.usd.meshes held it)
from .meshes import local_to_world as _local_to_world
from .meshes import world_matrices as _world_matrices
from .meshes import xform_time_samples as _xform_time_samples

__all__ = ["find_sources", "read_source", "point_cache_rest", "triangulate", "mesh_topology"]



# --------------------------------------------------------------------------- discovery


def find_sources(stage) -> list:
    """Paths of the animated characters on the stage.

    A source is a ``SkelRoot`` with a bound SkelAnimation, or a ``Mesh`` with
    time-varying ``points`` that is not inside a SkelRoot.

    Returns
    -------
    list[str]  (traversal order)
    """
    from pxr import Usd, UsdGeom, UsdSkel

    cache = UsdSkel.Cache()
    found = []
    it = iter(Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies()))
    for prim in it:
        if prim.IsA(UsdSkel.Root):
            if read_skel.animated_bindings(cache, UsdSkel.Root(prim)):
                found.append(str(prim.GetPath()))
            it.PruneChildren()  # meshes in a SkelRoot belong to it
        elif prim.IsA(UsdGeom.Mesh) and UsdGeom.Mesh(prim).GetPointsAttr().ValueMightBeTimeVarying():
            found.append(str(prim.GetPath()))
    return found


# --------------------------------------------------------------------------- reading


def _related(a: str, b: str) -> bool:
    """Whether prim paths ``a`` and ``b`` are equal or one is an ancestor of the other."""
    a, b = a.rstrip("/") + "/", b.rstrip("/") + "/"
    return a.startswith(b) or b.startswith(a)


def read_source(stage, source: str | None = None, frames=None, exclude: str | None = None,
                rest_time=None, target_size: tuple | None = None) -> SourceAnimation:
    """Read the animated source character.

    Parameters
    ----------
    stage : Usd.Stage
    source : str, optional
        Prim path of a SkelRoot, a point-cached Mesh or an Xform of meshes.
        ``None`` → :func:`find_sources` must find exactly one.
    frames : str or (start, end, step), optional
        See :func:`hmc_usd.usd.stage.frame_times`.
    exclude : str, optional
        With ``source=None``: a prim path (the target) whose own animation is not a
        candidate when others exist — sources at, inside or above it are skipped,
        so an animated, rigged target next to one source needs no ``--source``.
    rest_time : float or "default", optional
        Point caches only (``--source-rest-time``): the time code whose points are the rest
        mesh, or ``"default"`` for the authored default ``points``.  ``None`` →
        :func:`point_cache_rest`.
    target_size : (prim path, vertex count), optional
        The target the frames will be retargeted onto: its output's memory is checked
        with the source's, once the frame count is known and before any frame is read.

    Returns
    -------
    SourceAnimation
        ``rest_vertices`` (V, 3), ``frames`` (T, V, 3), ``faces`` (F, 3), all
        float64/int64 in the canonical frame.

    Raises
    ------
    BadInputError
        No or several sources (when ``source`` is None), missing prim, no
        animation, empty mesh, NaN/inf points, frames out of range.
    """
    from pxr import UsdSkel

    label = stage_mod.stage_label(stage)
    if source is None:
        found = find_sources(stage)
        if exclude is not None:
            # Only to choose between candidates: a lone source that is the target
            # is left to the caller's clearer "target is the source" refusal.
            found = [p for p in found if not _related(p, str(exclude))] or found
        if not found:
            raise bad_input(
                "no animated source found (need a SkelRoot with a bound SkelAnimation "
                "or a Mesh with time-sampled points)",
                label,
            )
        if len(found) > 1:
            raise bad_input(
                f"several animated sources: {', '.join(found)}; choose one with --source", label
            )
        source = found[0]
    prim = stage.GetPrimAtPath(str(source)) if str(source).startswith("/") else None
    if prim is None or not prim.IsValid():
        raise bad_input("source prim not found", label, str(source))
    if prim.IsA(UsdSkel.Root):
        if rest_time is not None:
            raise bad_input("--source-rest-time applies to point-cache sources only; a skinned "
                            "source's rest is its bind pose", label, str(source))
        return _read_skinned_source(stage, prim, frames, label, target_size)
    root = _skel_root_ancestor(prim)
    if root is not None:
        raise bad_input(
            f"is inside SkelRoot {root.GetPath()}; use --source {root.GetPath()}", label, str(source)
        )
    return _read_point_cache(stage, prim, frames, label, rest_time, target_size)


def point_cache_rest(stage, mesh_prims, override=None):
    """Where a point-cache source's rest mesh is read: ``(points_time, xform_time, description)``.

    The rest is the authored default ``points`` of every mesh when each has one (what a
    layer written by ``hmc-usd retarget`` leaves under its time samples: the delivered
    mesh), else the first frame: the stage's start time code when a range is authored,
    else the earliest time sample.  Transforms are read at the first frame when they are
    animated (a time-sampled op has no value at the default time), else at the default.
    ``override`` (a time code, or ``"default"``) replaces the choice of points time.

    Raises BadInputError when ``override`` is ``"default"`` and a mesh has no default points.
    """
    from pxr import Usd, UsdGeom

    samples = []
    for m in mesh_prims:
        samples += list(UsdGeom.Mesh(m).GetPointsAttr().GetTimeSamples())
    if stage.HasAuthoredTimeCodeRange():
        first = float(stage.GetStartTimeCode())
    elif samples:
        first = float(min(samples))
    else:
        first = None
    first_tc = Usd.TimeCode(first) if first is not None else Usd.TimeCode.Default()
    animated_xform = any(_xform_time_samples(m) for m in mesh_prims)
    xform_tc = first_tc if animated_xform else Usd.TimeCode.Default()

    def has_default(m):
        return (UsdGeom.Mesh(m).GetPointsAttr().GetResolveInfo(Usd.TimeCode.Default()).GetSource()
                == Usd.ResolveInfoSourceDefault)

    if override is not None:
        if isinstance(override, str) and override.strip().lower() == "default":
            missing = [str(m.GetPath()) for m in mesh_prims if not has_default(m)]
            if missing:
                raise bad_input("--source-rest-time default: mesh has no authored default points",
                                stage_mod.stage_label(stage), missing[0])
            return Usd.TimeCode.Default(), xform_tc, "authored default points (--source-rest-time)"
        t = float(override)
        return Usd.TimeCode(t), Usd.TimeCode(t), f"time code {t:g} (--source-rest-time)"
    if mesh_prims and all(has_default(m) for m in mesh_prims):
        return Usd.TimeCode.Default(), xform_tc, "authored default points"
    return first_tc, first_tc, ("first frame" + (f" (time code {first:g})" if first is not None else ""))


def _finish(meshes_data, stage, prim_path, times, rest_chunks, frame_chunks, skeleton, rest_from="bind pose"):
    """Merge per-mesh arrays into a SourceAnimation."""
    ranges, faces, start, fstart = [], [], 0, 0
    for (path, local_to_c, f), rest in zip(meshes_data, rest_chunks):
        n = len(rest)
        ranges.append(MeshRange(path, start, n, fstart, len(f), local_to_c))
        faces.append(f + start)
        start += n
        fstart += len(f)
    rest = np.concatenate(rest_chunks, axis=0)  # (V, 3)
    faces = np.concatenate(faces, axis=0).astype(np.int64)
    frames = frame_chunks[0] if len(frame_chunks) == 1 else np.concatenate(frame_chunks, axis=1)
    check_character(rest, faces, ranges, stage_mod.stage_label(stage), prim_path, frames)
    return SourceAnimation(
        prim_path=prim_path,
        rest_vertices=rest,
        faces=faces,
        times=np.asarray(times, dtype=np.float64),
        frames=frames,
        meshes=ranges,
        skeleton=skeleton,
        time_codes_per_second=float(stage.GetTimeCodesPerSecond()),
        rest=rest_from,
    )


_SKIN_ATTRS = (
    "primvars:skel:jointIndices",
    "primvars:skel:jointWeights",
    "primvars:skel:geomBindTransform",
)


def _read_skinned_source(stage, prim, frames, label, target_size=None):
    """The skinned branch of :func:`read_source`, on the UsdSkel code of :mod:`hmc_usd.usd.read_skel`."""
    from pxr import Usd, UsdGeom, UsdSkel, Vt

    path = str(prim.GetPath())
    cache = UsdSkel.Cache()
    bindings = read_skel.animated_bindings(cache, UsdSkel.Root(prim), label)
    if not bindings:
        raise bad_input("SkelRoot has no SkelAnimation bound to its skeleton (no animation)", label, path)
    for _, skel_q in bindings:
        anim = UsdSkel.Animation(skel_q.GetAnimQuery().GetPrim())
        if anim:
            check_joint_paths(anim.GetJointsAttr().Get(), label, str(anim.GetPrim().GetPath()),
                              "the SkelAnimation's joints")
    canon = stage_mod.canonical_matrix(stage)
    t_rest = stage_mod.rest_time(stage)

    # Skinned meshes, keyed by path, in stage traversal order.  A mesh with blend
    # shapes but no joint influences is deformed by its blend shapes alone and then
    # follows its own transform, as UsdSkel.BakeSkinning does (``blend_only``).
    skinned, blend_only = {}, {}
    for binding, skel_q in bindings:
        for skin_q in binding.GetSkinningTargets():
            mprim = skin_q.GetPrim()
            if not mprim.IsA(UsdGeom.Mesh):
                continue
            if skin_q.HasJointInfluences():
                check_joint_paths(skin_q.GetJointOrder(), label, str(mprim.GetPath()), "the mesh's skel:joints")
                skinned[str(mprim.GetPath())] = (skin_q, skel_q)
            elif skin_q.HasBlendShapes():
                blend_only[str(mprim.GetPath())] = (skin_q, skel_q)
    mesh_prims = _mesh_prims(prim)
    if not mesh_prims:
        raise bad_input("SkelRoot has no Mesh prims", label, path)

    # Frame times: joints, blend-shape weights, influences, points and xforms.
    avail = []
    skel_prims = {}
    for _, skel_q in bindings:
        anim_q = skel_q.GetAnimQuery()
        avail += list(anim_q.GetJointTransformTimeSamples())
        avail += list(anim_q.GetBlendShapeWeightTimeSamples())
        sk = skel_q.GetSkeleton().GetPrim()
        skel_prims[str(sk.GetPath())] = sk
        avail += _xform_time_samples(sk)
    for m in mesh_prims:
        mp = str(m.GetPath())
        avail += list(UsdGeom.Mesh(m).GetPointsAttr().GetTimeSamples())
        if mp in skinned:
            # not SkinningQuery.GetTimeSamples(): it throws when geomBindTransform is unauthored
            for name in _SKIN_ATTRS:
                if m.HasAttribute(name):
                    avail += list(m.GetAttribute(name).GetTimeSamples())
        else:
            avail += _xform_time_samples(m)
    times = stage_mod.frame_times(stage, avail, frames)
    n_t = len(times)
    n_points = sum(len(UsdGeom.Mesh(m).GetPointsAttr().Get(t_rest) or []) for m in mesh_prims)
    _check_sizes(n_t, n_points, label, path, target_size)
    tcs = [Usd.TimeCode(float(t)) for t in times]

    rigid_prims = [m for m in mesh_prims if str(m.GetPath()) not in skinned]
    world = _world_matrices(list(skel_prims.values()) + rigid_prims, times)
    skel_rest_l2w = {k: _local_to_world(p, t_rest) for k, p in skel_prims.items()}

    # Skinning transforms and blend-shape weights once per skeleton per frame.
    per_skel = {}
    for _, skel_q in bindings:
        key = str(skel_q.GetSkeleton().GetPrim().GetPath())
        if key not in per_skel:
            anim_q = skel_q.GetAnimQuery()
            per_skel[key] = (
                [skel_q.ComputeSkinningTransforms(t) for t in tcs],
                [anim_q.ComputeBlendShapeWeights(t) for t in tcs],
            )

    meshes_data, rest_chunks, frame_chunks = [], [], []
    for m in mesh_prims:
        mp = str(m.GetPath())
        mesh = UsdGeom.Mesh(m)
        pts_attr = mesh.GetPointsAttr()
        rest_local = points_at(pts_attr, t_rest)
        if rest_local is None or len(rest_local) == 0:
            raise bad_input("mesh has no points (empty mesh)", label, mp)
        check_finite(rest_local, label, mp)
        faces, _ = mesh_topology(mesh, len(rest_local), t_rest, label)
        n = len(rest_local)
        if mp in skinned:
            skin_q, skel_q = skinned[mp]
            skel_key = str(skel_q.GetSkeleton().GetPrim().GetPath())
            xforms, bs_weights = per_skel[skel_key]
            local_to_c, rest = read_skel.bind_pose(skin_q, rest_local, t_rest, canon @ skel_rest_l2w[skel_key])
            base = pts_attr.Get(t_rest) if not pts_attr.ValueMightBeTimeVarying() else rest_local
            posed = read_skel.skinned_frames(skin_q, pts_attr, base, tcs, xforms, label, mp,
                                             read_skel.blend_shape_setup(skin_q, m), bs_weights)
            # skeleton space → world → canonical, all frames at once
            posed = _apply(canon @ world[skel_key], posed)
        else:
            local_to_c = canon @ _local_to_world(m, t_rest)
            rest = _apply(local_to_c, rest_local)
            blend, bs_weights = None, None
            posed = np.empty((n_t, n, 3))
            if mp in blend_only:
                skin_q, skel_q = blend_only[mp]
                blend = read_skel.blend_shape_setup(skin_q, m)
                bs_weights = per_skel[str(skel_q.GetSkeleton().GetPrim().GetPath())][1]
            for i, t in enumerate(tcs):
                if blend is not None:
                    pts = Vt.Vec3fArray(pts_attr.Get(t))  # copy: deformed in place
                    if len(pts) != n:
                        raise bad_input("point count changes over time", label, mp)
                    blend(pts, bs_weights[i])
                    posed[i] = np.asarray(pts, dtype=np.float64)
                    continue
                p = points_at(pts_attr, t)
                if p is None or len(p) != n:
                    raise bad_input("point count changes over time", label, mp)
                posed[i] = p
            posed = _apply(canon @ world[mp], posed)
        check_finite(posed, label, mp, "posed points")
        meshes_data.append((mp, local_to_c, faces))
        rest_chunks.append(rest)
        frame_chunks.append(posed)

    skel_q = bindings[0][1]
    key = str(skel_q.GetSkeleton().GetPrim().GetPath())
    skeleton = read_skel.skeleton(skel_q, tcs, canon @ skel_rest_l2w[key], canon @ world[key])
    return _finish(meshes_data, stage, path, times, rest_chunks, frame_chunks, skeleton)


def _read_point_cache(stage, prim, frames, label, rest_override=None, target_size=None):
    from pxr import Usd, UsdGeom

    path = str(prim.GetPath())
    mesh_prims = _mesh_prims(prim)
    if not mesh_prims:
        raise bad_input("source is not a Mesh and has no Mesh prims under it", label, path)
    canon = stage_mod.canonical_matrix(stage)
    t_rest, t_xform, rest_desc = point_cache_rest(stage, mesh_prims, rest_override)
    # validate every mesh first: an empty or broken mesh is the clearer error
    rests, avail = [], []
    for m in mesh_prims:
        mesh = UsdGeom.Mesh(m)
        rests.append(rest_mesh(mesh, t_rest, label))
        avail += list(mesh.GetPointsAttr().GetTimeSamples())
        avail += _xform_time_samples(m)
    if len(set(avail)) < 2:
        raise bad_input(
            "source has no animation (no time-sampled points or transforms)", label, path
        )
    times = stage_mod.frame_times(stage, avail, frames)
    _check_sizes(len(times), sum(len(r[0]) for r in rests), label, path, target_size)
    tcs = [Usd.TimeCode(float(t)) for t in times]
    world = _world_matrices(mesh_prims, times)
    meshes_data, rest_chunks, frame_chunks = [], [], []
    for m, (rest_local, faces) in zip(mesh_prims, rests):
        mp = str(m.GetPath())
        attr = UsdGeom.Mesh(m).GetPointsAttr()
        n = len(rest_local)
        posed = np.empty((len(tcs), n, 3))
        for i, t in enumerate(tcs):
            p = points_at(attr, t)
            if p is None or len(p) != n:
                raise bad_input(
                    f"point count changes over time (at {times[i]:g}: "
                    f"{0 if p is None else len(p)} != {n})",
                    label,
                    mp,
                )
            posed[i] = p
        posed = _apply(canon @ world[mp], posed)
        check_finite(posed, label, mp, "posed points")
        local_to_c = canon @ _local_to_world(m, t_xform)
        meshes_data.append((mp, local_to_c, faces))
        rest_chunks.append(_apply(local_to_c, rest_local))
        frame_chunks.append(posed)
    return _finish(meshes_data, stage, path, times, rest_chunks, frame_chunks, None, rest_from=rest_desc)
