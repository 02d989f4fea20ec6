"""Builders of small USD test stages (shared by the reader, writer and CLI tests).

Every ``make_*`` function writes a ``.usda`` file at ``path`` (a ``tmp_path``
location) and returns that path as a ``str``; nothing here depends on
``../shared/data``.  Geometry is a closed n-gon *prism* standing on the XZ
plane along +Y (quads on the sides, n-gon caps, right-handed, outward
normals) so tests can reason about it exactly.

Matrices passed in are numpy (4, 4) **column-vector** transforms (the
project's convention) and are authored as a single ``xformOp:transform``.

Builders
--------
prism_mesh(...)              -> (points (N, 3), counts (P,), indices (sum counts,))
make_skinned_stage(path, ...)  a SkelRoot /World/Parent/Char with a joint chain, animation,
                             optional transforms, geomBindTransform, mesh-local joint
                             order, rigid binding, blend shapes, Z-up / centimetres
make_point_cache_stage(path, ...)  /World/Cache mesh(es) with time-sampled points
make_target_stage(path, kind)      unrigged targets: "prism", "ngon", "left_handed",
                             "multi", "instanced"
make_bad_stage(path, kind)   "no_animation", "empty_mesh", "nan_points", "not_mesh",
                             "nan_source", "not_usd"
bake_reference(stage, root_path, times) -> (T, V, 3) canonical points via UsdSkel.BakeSkinning
"""

from __future__ import annotations

import numpy as np


# --------------------------------------------------------------------------- geometry


def prism_mesh(n_sides: int = 6, n_rings: int = 5, radius: float = 0.1, height: float = 1.0):
    """A closed prism along +Y: ``n_rings`` rings of ``n_sides`` vertices.

    Returns
    -------
    points : (n_rings * n_sides, 3) float64
    counts : (P,) int64      quads for the sides, two ``n_sides``-gon caps
    indices : (sum(counts),) int64   right-handed (CCW seen from outside)
    """
    theta = 2 * np.pi * np.arange(n_sides) / n_sides
    ys = np.linspace(0.0, height, n_rings)
    # x = r cos θ, z = −r sin θ: θ grows clockwise seen from +Y
    ring = np.stack([radius * np.cos(theta), np.zeros(n_sides), -radius * np.sin(theta)], 1)
    points = np.concatenate([ring + [0.0, y, 0.0] for y in ys])
    faces = []
    for r in range(n_rings - 1):
        for k in range(n_sides):
            a, b = r * n_sides + k, r * n_sides + (k + 1) % n_sides
            faces.append([a, b, b + n_sides, a + n_sides])
    faces.append(list(range(n_sides))[::-1])  # bottom, seen from −Y
    faces.append(list(range((n_rings - 1) * n_sides, n_rings * n_sides)))  # top
    counts = np.array([len(f) for f in faces], dtype=np.int64)
    indices = np.array([i for f in faces for i in f], dtype=np.int64)
    return points, counts, indices


def _gf(m):
    from pxr import Gf

    return Gf.Matrix4d(np.asarray(m, dtype=np.float64).T.tolist())


def _set_xform(prim, matrix):
    from pxr import UsdGeom

    if matrix is not None:
        UsdGeom.Xformable(prim).AddTransformOp().Set(_gf(matrix))


def _new_stage(path, up_axis="Y", meters_per_unit=1.0, start=None, end=None, tcps=24.0):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up_axis == "Z" else UsdGeom.Tokens.y)
    if meters_per_unit is not None:  # None: leave unauthored (UsdGeom says 0.01)
        UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    if start is not None:
        stage.SetStartTimeCode(start)
        stage.SetEndTimeCode(end)
    stage.SetTimeCodesPerSecond(tcps)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    return stage


def _define_mesh(stage, path, points, counts, indices, left_handed=False):
    from pxr import UsdGeom, Vt

    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, dtype=np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in counts]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in indices]))
    mesh.CreateSubdivisionSchemeAttr("none")
    if left_handed:
        mesh.CreateOrientationAttr("leftHanded")
    return mesh


def rot_z(angle):
    """(4, 4) column-vector rotation about Z by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


def rot_x(angle):
    """(4, 4) column-vector rotation about X by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.eye(4)
    m[1:3, 1:3] = [[c, -s], [s, c]]
    return m


def translate(x, y, z):
    """(4, 4) column-vector translation."""
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


# --------------------------------------------------------------------------- skinned


def make_skinned_stage(
    path,
    *,
    n_sides=6,
    n_rings=9,
    n_joints=3,
    n_frames=10,
    start=1.0,
    up_axis="Y",
    meters_per_unit=1.0,
    parent_xform=None,
    root_xform=None,
    skel_xform=None,
    mesh_xform=None,
    geom_bind=None,
    mesh_joint_order=False,
    rigid=False,
    blend_shapes=False,
    animate_root=False,
    with_animation=True,
    height=1.0,
    instance_geom=False,
):
    """A skinned prism ``/World/Parent/Char/Geom/Body`` bound to a joint chain.

    Layout: ``/World/Parent`` (Xform, ``parent_xform``) → ``Char`` (SkelRoot,
    ``root_xform``, ``skel:skeleton`` bound here) → ``Skel`` (Skeleton,
    ``skel_xform``) → ``Skel/Anim`` (SkelAnimation), and ``Char/Geom/Body``
    (Mesh, ``mesh_xform`` which skinning ignores).  Joints ``J0``, ``J0/J1``, …
    sit along +Y at ``height * j / n_joints``; each vertex is weighted between
    its two nearest joints.  The animation translates the root along X and
    bends every other joint about Z, frames ``start … start + n_frames − 1``
    (also the stage's time range).

    Options
    -------
    geom_bind : (4, 4) column-vector, optional
        Authored as ``primvars:skel:geomBindTransform``; points are authored
        as ``inv(geom_bind) @ p_skel`` so the skinned result is unchanged.
    mesh_joint_order : bool
        The mesh gets its own ``skel:joints`` (reversed order) and remapped indices.
    rigid : bool
        Constant interpolation: the whole mesh follows joint 1 rigidly.
    blend_shapes : bool
        Two blend shapes on the mesh: ``bulge`` (all points, radial, with an
        inbetween at weight 0.5) and ``lift`` (top ring only, +Y, sparse);
        the animation lists them in the *other* order with animated weights.
    animate_root : bool
        Also time-sample a translation on the SkelRoot.
    with_animation : bool
        False → no SkelAnimation is bound (a "no animation" input).
    instance_geom : bool
        Move ``Body`` into a class prim ``/Proto`` and make ``Char/Geom`` an
        instanceable prim referencing it (the mesh is then an instance proxy;
        note ``UsdSkel.BakeSkinning`` cannot write to it).
    meters_per_unit : float or None
        None leaves it unauthored (centimetres by UsdGeom's fallback).
    up_axis : "Y" or "Z"
        With "Z" the chain is built along +Z (the stage's up) instead of +Y.

    Returns
    -------
    str : the file path (the stage is saved).
    """
    from pxr import Gf, Sdf, UsdGeom, UsdSkel, Vt

    end = start + n_frames - 1
    stage = _new_stage(path, up_axis, meters_per_unit, start, end)
    parent = UsdGeom.Xform.Define(stage, "/World/Parent")
    _set_xform(parent.GetPrim(), parent_xform)
    root = UsdSkel.Root.Define(stage, "/World/Parent/Char")
    _set_xform(root.GetPrim(), root_xform)
    if animate_root:
        op = UsdGeom.Xformable(root.GetPrim()).AddTranslateOp(opSuffix="anim")
        for f in range(n_frames):
            op.Set(Gf.Vec3d(0.0, 0.0, 0.05 * f), start + f)
    skel = UsdSkel.Skeleton.Define(stage, "/World/Parent/Char/Skel")
    _set_xform(skel.GetPrim(), skel_xform)

    # Geometry in skeleton space (chain along +Y, or +Z for a Z-up stage).
    pts, counts, indices = prism_mesh(n_sides, n_rings, 0.1 * height, height)
    up = np.eye(4) if up_axis == "Y" else rot_x(np.pi / 2)  # Y → Z
    pts = pts @ up[:3, :3].T
    axis = up[:3, 1]

    names = ["/".join(f"J{i}" for i in range(j + 1)) for j in range(n_joints)]
    seg = height / n_joints
    bind = [translate(*(axis * seg * j)) for j in range(n_joints)]
    local_rest = [bind[0]] + [translate(*(axis * seg)) for _ in range(1, n_joints)]
    skel.CreateJointsAttr(names)
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([_gf(m) for m in bind]))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([_gf(m) for m in local_rest]))

    UsdGeom.Xform.Define(stage, "/World/Parent/Char/Geom")  # typeless parents hide meshes from UsdSkel
    mesh_points = pts
    if geom_bind is not None:
        inv = np.linalg.inv(geom_bind)
        mesh_points = pts @ inv[:3, :3].T + inv[:3, 3]
    mesh = _define_mesh(stage, "/World/Parent/Char/Geom/Body", mesh_points, counts, indices)
    _set_xform(mesh.GetPrim(), mesh_xform)
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    if geom_bind is not None:
        binding.CreateGeomBindTransformAttr(_gf(geom_bind))
    if rigid:
        binding.CreateJointIndicesPrimvar(True, 1).Set(Vt.IntArray([1 % n_joints]))
        binding.CreateJointWeightsPrimvar(True, 1).Set(Vt.FloatArray([1.0]))
    else:
        h = pts @ axis / seg  # position along the chain in joint units
        j0 = np.clip(np.floor(h).astype(int), 0, n_joints - 1)
        j1 = np.minimum(j0 + 1, n_joints - 1)
        w1 = np.clip(h - j0, 0.0, 1.0)
        w1[j0 == j1] = 0.0
        ji = np.stack([j0, j1], 1)
        jw = np.stack([1.0 - w1, w1], 1)
        if mesh_joint_order:
            order = names[::-1]  # mesh-local joint k is skeleton joint n−1−k
            binding.CreateJointsAttr(order)
            ji = n_joints - 1 - ji
        binding.CreateJointIndicesPrimvar(False, 2).Set(Vt.IntArray(ji.ravel().tolist()))
        binding.CreateJointWeightsPrimvar(False, 2).Set(Vt.FloatArray(jw.ravel().tolist()))

    if blend_shapes:
        radial = pts.copy()
        radial -= np.outer(radial @ axis, axis)
        bulge = UsdSkel.BlendShape.Define(stage, mesh.GetPath().AppendChild("bulge"))
        bulge.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy((0.5 * radial).astype(np.float32)))
        bulge.CreateInbetween("half").SetOffsets(
            Vt.Vec3fArray.FromNumpy((0.1 * radial).astype(np.float32))
        )
        bulge.GetInbetween("half").SetWeight(0.5)
        lift = UsdSkel.BlendShape.Define(stage, mesh.GetPath().AppendChild("lift"))
        top = np.arange((n_rings - 1) * n_sides, n_rings * n_sides)
        lift.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.tile(0.2 * axis, (len(top), 1)).astype(np.float32)))
        lift.CreatePointIndicesAttr(Vt.IntArray(top.tolist()))
        binding.CreateBlendShapesAttr(["bulge", "lift"])
        binding.CreateBlendShapeTargetsRel().SetTargets([bulge.GetPath(), lift.GetPath()])

    UsdSkel.BindingAPI.Apply(root.GetPrim()).CreateSkeletonRel().SetTargets([skel.GetPath()])
    if with_animation:
        anim = UsdSkel.Animation.Define(stage, "/World/Parent/Char/Skel/Anim")
        anim.CreateJointsAttr(names)
        rot_axis = np.cross(axis, [1.0, 0.0, 0.0]) if up_axis == "Z" else np.array([0.0, 0.0, 1.0])
        for f in range(n_frames):
            t = start + f
            trans, rots = [], []
            for j in range(n_joints):
                tr = local_rest[j][:3, 3].copy()
                if j == 0:
                    tr += [0.03 * f, 0.0, 0.0]
                ang = 0.15 * f * (1 if j % 2 else 0.3) * (1 + 0.2 * j)
                q = Gf.Rotation(Gf.Vec3d(*rot_axis), np.degrees(ang)).GetQuat()
                trans.append(Gf.Vec3f(*tr))
                rots.append(Gf.Quatf(q))
            anim.CreateTranslationsAttr().Set(Vt.Vec3fArray(trans), t)
            anim.CreateRotationsAttr().Set(Vt.QuatfArray(rots), t)
            if blend_shapes:
                anim.CreateBlendShapeWeightsAttr().Set(
                    Vt.FloatArray([0.1 * f, 0.5 * np.sin(0.4 * f) + 0.3]), t
                )
        anim.CreateScalesAttr().Set(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * n_joints))
        if blend_shapes:
            anim.CreateBlendShapesAttr(["lift", "bulge"])
        UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets(
            [anim.GetPath()]
        )
    if instance_geom:
        layer = stage.GetRootLayer()
        proto = Sdf.CreatePrimInLayer(layer, "/Proto")
        proto.specifier = Sdf.SpecifierClass
        Sdf.CopySpec(layer, "/World/Parent/Char/Geom/Body", layer, "/Proto/Body")
        stage.RemovePrim("/World/Parent/Char/Geom/Body")
        geom = stage.GetPrimAtPath("/World/Parent/Char/Geom")
        geom.GetReferences().AddInternalReference("/Proto")
        geom.SetInstanceable(True)
    stage.GetRootLayer().Save()
    return str(path)


# --------------------------------------------------------------------------- point cache


def make_point_cache_stage(
    path, *, n_frames=8, start=0.0, n_meshes=1, up_axis="Y", meters_per_unit=1.0, xform=None,
    animate_xform=False,
):
    """Prisms ``/World/Cache/Mesh{i}`` with time-sampled (waving) points.

    ``xform`` goes on ``/World/Cache``; mesh i is offset by ``translate(0.5 i, 0, 0)``;
    ``animate_xform`` also time-samples a translation on ``/World/Cache``.
    """
    from pxr import Gf, UsdGeom, Vt

    stage = _new_stage(path, up_axis, meters_per_unit, start, start + n_frames - 1)
    group = UsdGeom.Xform.Define(stage, "/World/Cache")
    _set_xform(group.GetPrim(), xform)
    if animate_xform:
        op = group.AddTranslateOp(opSuffix="anim")
        for f in range(n_frames):
            op.Set(Gf.Vec3d(0.0, 0.02 * f, 0.0), start + f)
    pts, counts, indices = prism_mesh(5, 4)
    for i in range(n_meshes):
        mesh = _define_mesh(stage, f"/World/Cache/Mesh{i}", pts, counts, indices)
        _set_xform(mesh.GetPrim(), translate(0.5 * i, 0, 0))
        attr = mesh.GetPointsAttr()
        for f in range(n_frames):
            p = pts + np.stack([0.05 * np.sin(pts[:, 1] * 3 + f + i), 0 * pts[:, 1], 0 * pts[:, 1]], 1)
            attr.Set(Vt.Vec3fArray.FromNumpy(p.astype(np.float32)), start + f)
    stage.GetRootLayer().Save()
    return str(path)


# --------------------------------------------------------------------------- targets


def make_target_stage(path, kind="prism", *, up_axis="Y", meters_per_unit=1.0):
    """An unrigged target under ``/World/Target``.

    kind
    ----
    "prism"       one 6-sided prism mesh ``/World/Target/Body``.
    "ngon"        ``/World/Target/Body`` = pentagonal prism (quads + two pentagons), translated.
    "left_handed" ``/World/Target/Body`` = the prism with every polygon's winding
                  reversed and ``orientation = "leftHanded"`` (same surface, normals outward).
    "multi"       ``/World/Target/A`` (prism) and ``/World/Target/Sub/B`` (pentagonal
                  prism, under a rotated, scaled Xform).
    "instanced"   ``/World/Target/Inst`` is instanceable and references ``/Proto``
                  (a class prim holding ``Body``); ``/World/Target/Plain`` is a normal mesh.
    """
    from pxr import Sdf, UsdGeom

    stage = _new_stage(path, up_axis, meters_per_unit)
    target = UsdGeom.Xform.Define(stage, "/World/Target")
    if kind == "prism":
        _define_mesh(stage, "/World/Target/Body", *prism_mesh(6, 5))
    elif kind == "ngon":
        m = _define_mesh(stage, "/World/Target/Body", *prism_mesh(5, 3, radius=0.3))
        _set_xform(m.GetPrim(), translate(0.1, 0.2, 0.3))
    elif kind == "left_handed":
        pts, counts, indices = prism_mesh(6, 4)
        offs = np.cumsum(counts) - counts
        rev = np.concatenate([indices[o:o + c][::-1] for o, c in zip(offs, counts)])
        _define_mesh(stage, "/World/Target/Body", pts, counts, rev, left_handed=True)
    elif kind == "multi":
        _define_mesh(stage, "/World/Target/A", *prism_mesh(6, 5))
        sub = UsdGeom.Xform.Define(stage, "/World/Target/Sub")
        _set_xform(sub.GetPrim(), translate(0.5, 0, 0) @ rot_z(0.3) @ np.diag([2.0, 2.0, 2.0, 1.0]))
        _define_mesh(stage, "/World/Target/Sub/B", *prism_mesh(5, 3))
    elif kind == "instanced":
        proto = stage.CreateClassPrim("/Proto")
        _define_mesh(stage, "/Proto/Body", *prism_mesh(6, 5))
        inst = stage.DefinePrim("/World/Target/Inst", "Xform")
        inst.GetReferences().AddInternalReference(Sdf.Path("/Proto"))
        inst.SetInstanceable(True)
        _set_xform(inst, translate(0.0, 0.0, 0.4))
        _define_mesh(stage, "/World/Target/Plain", *prism_mesh(5, 3))
        del proto
    else:
        raise ValueError(f"unknown target kind {kind!r}")
    del target
    stage.GetRootLayer().Save()
    return str(path)


def make_bad_stage(path, kind):
    """Inputs that must be refused; the offending prim is named in each case.

    kind
    ----
    "no_animation"  skinned ``/World/Parent/Char`` without a SkelAnimation.
    "empty_mesh"    ``/World/Target/Body`` with no points/faces.
    "nan_points"    ``/World/Target/Body`` with a NaN point.
    "nan_source"    point-cache ``/World/Cache/Mesh0`` with a NaN at frame 2.
    "not_mesh"      ``/World/Target`` is an Xform holding only a Cube (no Mesh).
    "not_usd"       a text file that is not USD (written at ``path``).
    """
    from pxr import UsdGeom, Vt

    if kind == "no_animation":
        return make_skinned_stage(path, with_animation=False)
    if kind == "not_usd":
        with open(path, "w") as fh:
            fh.write("this is not a USD file\n")
        return str(path)
    if kind == "nan_source":
        make_point_cache_stage(path, n_frames=4)
        from pxr import Usd

        stage = Usd.Stage.Open(str(path))
        attr = stage.GetPrimAtPath("/World/Cache/Mesh0").GetAttribute("points")
        p = np.asarray(attr.Get(2.0)).copy()
        p[3, 1] = np.nan
        attr.Set(Vt.Vec3fArray.FromNumpy(p), 2.0)
        stage.GetRootLayer().Save()
        return str(path)
    stage = _new_stage(path)
    UsdGeom.Xform.Define(stage, "/World/Target")
    if kind == "empty_mesh":
        _define_mesh(stage, "/World/Target/Body", np.zeros((0, 3)), [], [])
    elif kind == "nan_points":
        pts, counts, indices = prism_mesh(6, 3)
        pts[2, 0] = np.nan
        _define_mesh(stage, "/World/Target/Body", pts, counts, indices)
    elif kind == "not_mesh":
        UsdGeom.Cube.Define(stage, "/World/Target/Box")
    else:
        raise ValueError(f"unknown bad kind {kind!r}")
    stage.GetRootLayer().Save()
    return str(path)


# --------------------------------------------------------------------------- references


def bake_reference(stage, root_path, times, mesh_paths=None):
    """Posed points of a SkelRoot by ``UsdSkel.BakeSkinning`` (independent reference).

    Bakes into an anonymous layer inserted in the session layer (the input
    files are untouched; the session sublayer is removed afterwards), then
    reads each mesh's baked ``points(t)`` × its local-to-world(t), converted
    to the canonical frame (metersPerUnit, upAxis) by an independent formula.

    Parameters
    ----------
    stage : Usd.Stage
    root_path : str
    times : (T,) float
    mesh_paths : list[str], optional
        Order of the meshes to concatenate (default: traversal order under root).

    Returns
    -------
    (T, V, 3) float64
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel

    times = np.asarray(times, dtype=np.float64)
    session = stage.GetSessionLayer()
    bake_layer = Sdf.Layer.CreateAnonymous("bake")
    # A sublayer whose timeCodesPerSecond differs from the stage's gets its samples
    # rescaled (anonymous layers default to 24): match the stage.
    bake_layer.timeCodesPerSecond = stage.GetTimeCodesPerSecond()
    session.subLayerPaths.append(bake_layer.identifier)
    try:
        with Usd.EditContext(stage, bake_layer):
            root = UsdSkel.Root(stage.GetPrimAtPath(root_path))
            ok = UsdSkel.BakeSkinning(root, Gf.Interval(float(times.min()), float(times.max())))
            assert ok, "BakeSkinning failed"
        if mesh_paths is None:
            mesh_paths = [
                str(p.GetPath())
                for p in Usd.PrimRange(stage.GetPrimAtPath(root_path), Usd.TraverseInstanceProxies())
                if p.IsA(UsdGeom.Mesh)
            ]
        mpu = (
            UsdGeom.GetStageMetersPerUnit(stage)
            if stage.HasAuthoredMetadata(UsdGeom.Tokens.metersPerUnit)
            else 0.01
        )
        z_up = UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
        out = []
        for t in times:
            chunks = []
            for mp in mesh_paths:
                mesh = UsdGeom.Mesh(stage.GetPrimAtPath(mp))
                p = np.asarray(mesh.GetPointsAttr().Get(t), dtype=np.float64)
                m = np.array(mesh.ComputeLocalToWorldTransform(t), dtype=np.float64)
                w = np.c_[p, np.ones(len(p))] @ m  # row-vector world points
                w = w[:, :3] * mpu
                if z_up:
                    w = np.stack([w[:, 0], w[:, 2], -w[:, 1]], 1)
                chunks.append(w)
            out.append(np.concatenate(chunks))
        return np.stack(out)
    finally:
        session.subLayerPaths.remove(bake_layer.identifier)
