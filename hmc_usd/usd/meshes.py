"""The mesh-reading kit shared by every reader of a stage (sources, targets, UsdSkel rigs).

Topology (:func:`triangulate`, :func:`mesh_topology`), points (:func:`points_at`,
:func:`rest_mesh`), the checks that refuse unusable geometry by name (:func:`check_finite`,
:func:`check_character`, :func:`check_joint_paths`), column-vector transforms
(:func:`apply_transform`, :func:`world_matrices`, :func:`local_to_world`) and prim walks
(:func:`mesh_prims`, :func:`xform_time_samples`, :func:`skel_root_ancestor`).
Imports no other reader: :mod:`~hmc_usd.usd.read_source`, :mod:`~hmc_usd.usd.read_skel` and
:mod:`~hmc_usd.usd.read_target` all stand on it.
"""

from __future__ import annotations

import numpy as np

from ..errors import bad_input
from .gf import gf_to_np

__all__ = ["triangulate", "mesh_topology", "points_at", "check_finite", "check_character", "MAX_EXTENT_RATIO",
           "check_joint_paths", "rest_mesh", "apply_transform", "xform_time_samples", "mesh_prims",
           "skel_root_ancestor", "world_matrices", "local_to_world"]


def triangulate(face_vertex_counts, face_vertex_indices, left_handed: bool = False):
    """Fan-triangulate polygons.

    Polygon ``(v0, v1, …, vn-1)`` becomes ``(v0, vi, vi+1)`` for i = 1 … n−2.
    Faces with fewer than 3 vertices produce no triangle.

    Parameters
    ----------
    face_vertex_counts : (P,) int
        Vertices per polygon.
    face_vertex_indices : (sum(counts),) int
        Concatenated polygon vertex indices.
    left_handed : bool
        ``orientation = "leftHanded"``: the winding is flipped so the result
        is right-handed (counter-clockwise = outward normal).

    Returns
    -------
    faces : (F, 3) int64
    tri_to_face : (F,) int64
        Index of the source polygon of each triangle.

    Raises
    ------
    ValueError
        Negative counts, or counts that do not add up to the index count.
    """
    counts = np.asarray(face_vertex_counts, dtype=np.int64).ravel()
    indices = np.asarray(face_vertex_indices, dtype=np.int64).ravel()
    if np.any(counts < 0):
        raise ValueError("faceVertexCounts has negative entries")
    if counts.sum() != indices.size:
        raise ValueError(
            f"faceVertexCounts sum to {int(counts.sum())} but there are {indices.size} faceVertexIndices"
        )
    offsets = np.cumsum(counts) - counts  # first index of each polygon
    n_tri = np.maximum(counts - 2, 0)
    tri_to_face = np.repeat(np.arange(counts.size, dtype=np.int64), n_tri)
    # k = 0 … n−3 inside each polygon
    k = np.arange(tri_to_face.size, dtype=np.int64) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    base = offsets[tri_to_face]
    second, third = (2, 1) if left_handed else (1, 2)
    faces = np.stack(
        [indices[base], indices[base + k + second], indices[base + k + third]], axis=1
    )
    return faces.reshape(-1, 3), tri_to_face


def mesh_topology(mesh, n_points: int, time, label: str | None = None):
    """Triangles of a UsdGeom.Mesh, validated against its point count.

    Parameters
    ----------
    mesh : UsdGeom.Mesh
    n_points : int
    time : Usd.TimeCode
    label : str, optional
        File name for error messages.

    Returns
    -------
    faces : (F, 3) int64  (local vertex indices, right-handed, holes dropped)
    tri_to_face : (F,) int64
    """
    path = str(mesh.GetPath())
    counts = mesh.GetFaceVertexCountsAttr().Get(time)
    indices = mesh.GetFaceVertexIndicesAttr().Get(time)
    counts = np.asarray(counts if counts is not None else [], dtype=np.int64)
    indices = np.asarray(indices if indices is not None else [], dtype=np.int64)
    left = mesh.GetOrientationAttr().Get(time) == "leftHanded"
    try:
        faces, tri_to_face = triangulate(counts, indices, left_handed=left)
    except ValueError as exc:
        raise bad_input(f"invalid mesh topology: {exc}", label, path) from None
    holes = mesh.GetHoleIndicesAttr().Get(time)
    if holes is not None and len(holes):
        keep = ~np.isin(tri_to_face, np.asarray(holes, dtype=np.int64))
        faces, tri_to_face = faces[keep], tri_to_face[keep]
    if faces.size and faces.min() < 0:
        raise bad_input(f"faceVertexIndices has a negative index ({int(faces.min())})", label, path)
    if faces.size and faces.max() >= n_points:
        raise bad_input(
            f"faceVertexIndices out of range [0, {n_points}) (max {int(faces.max())})", label, path
        )
    if len(faces) == 0:
        raise bad_input("mesh has no faces (empty mesh)", label, path)
    return faces, tri_to_face


def points_at(attr, time):
    """``points`` at ``time`` as (N, 3) float64; falls back to the earliest sample
    when nothing is authored at the default time. ``None`` when unauthored."""
    from pxr import Usd

    value = attr.Get(time)
    if value is None and time.IsDefault():
        value = attr.Get(Usd.TimeCode.EarliestTime())
    if value is None:
        return None
    return np.asarray(value, dtype=np.float64).reshape(-1, 3)


def check_finite(points: np.ndarray, label, prim_path, what="points") -> None:
    """Refuse NaN/inf positions with a message naming the prim."""
    if not np.all(np.isfinite(points)):
        raise bad_input(f"{what} contain NaN or inf", label, prim_path)


#: Points farther than this many times the character's median extent from its
#: median point are bad input (a stray 3.4e38, a unit mix-up of 10^6), not motion.
MAX_EXTENT_RATIO = 1e6


def _mesh_of_vertex(ranges, vertex: int) -> str | None:
    for r in ranges:
        if r.start <= vertex < r.start + r.count:
            return r.prim_path
    return None


def check_character(rest: np.ndarray, faces: np.ndarray, ranges, label, prim_path, frames=None) -> None:
    """Refuse a character whose geometry cannot be retargeted, naming the prim.

    Parameters
    ----------
    rest : (V, 3) float64, canonical frame
    faces : (F, 3) int64
    ranges : list of MeshRange (to name the mesh holding an offending vertex)
    frames : (T, V, 3) float64, optional
        Posed points, held to the same bound as the rest points.

    Raises
    ------
    BadInputError
        Zero extent (every point at one place), no face of non-zero area, or a point
        farther than :data:`MAX_EXTENT_RATIO` × the median extent (the median distance
        of the vertices from their median point) from that median point.
    """
    center = np.median(rest, axis=0)
    dist = np.linalg.norm(rest - center, axis=1)
    if not np.any(rest != rest[:1]):
        raise bad_input("mesh has zero extent (every point is at the same place)", label, prim_path)
    scale = float(np.median(dist))
    if scale <= 0.0:  # more than half the points coincide: the spread of the rest
        scale = float(np.median(dist[dist > 0]))
    limit = MAX_EXTENT_RATIO * scale
    for what, pts in (("points", rest), ("posed points", frames)):
        if pts is None:
            continue
        pts = pts.reshape(-1, len(rest), 3)
        # Cheap first (two contiguous reductions): every coordinate is within
        # ``a`` of the centre's, so every point within sqrt(3) a of it.
        a = max(float(pts.max()) - float(center.min()), float(center.max()) - float(pts.min()))
        if np.sqrt(3.0) * a <= limit:
            continue
        d = np.zeros(len(rest))
        for frame in pts:
            np.maximum(d, np.linalg.norm(frame - center, axis=-1), out=d)  # NaN propagates
        if np.all(d <= limit):
            continue
        v = int(np.argmax(np.where(np.isfinite(d), d, np.inf)))
        raise bad_input(
            f"{what} of vertex {v - _range_start(ranges, v)} are absurdly far ({d[v]:.3g} m) from the "
            f"character (over {MAX_EXTENT_RATIO:g} x its median extent {scale:.3g} m): bad input, not motion",
            label, _mesh_of_vertex(ranges, v) or prim_path)
    e1 = rest[faces[:, 1]] - rest[faces[:, 0]]
    e2 = rest[faces[:, 2]] - rest[faces[:, 0]]
    area2 = np.linalg.norm(np.cross(e1, e2), axis=1)
    if not np.any(area2 > 1e-12 * max(scale, 1e-300) ** 2):
        raise bad_input("mesh has no non-degenerate faces (every triangle has zero area)", label, prim_path)


def _range_start(ranges, vertex: int) -> int:
    for r in ranges:
        if r.start <= vertex < r.start + r.count:
            return r.start
    return 0


def check_joint_paths(joints, label, prim_path, what="skel:joints") -> None:
    """Refuse duplicated joint paths (UsdSkel would silently bind to one of them)."""
    seen = set()
    for j in joints or []:
        j = str(j)
        if j in seen:
            raise bad_input(f"duplicate joint path {j!r} in {what}", label, prim_path)
        seen.add(j)


def rest_mesh(mesh, time, label):
    """A Mesh's authored points at ``time`` and its triangles, validated.

    Returns ``(points (N, 3) float64, faces (F, 3) int64)``; an empty mesh or
    non-finite points raise :class:`BadInputError` naming the prim.
    """
    mp = str(mesh.GetPath())
    points = points_at(mesh.GetPointsAttr(), time)
    if points is None or len(points) == 0:
        raise bad_input("mesh has no points (empty mesh)", label, mp)
    check_finite(points, label, mp)
    faces, _ = mesh_topology(mesh, len(points), time, label)
    return points, faces


def apply_transform(matrices: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Column-vector transforms: (4, 4) @ (N, 3) or (T, 4, 4) @ (T, N, 3).

    May return ``points`` itself when the transform is the identity.
    """
    m = np.asarray(matrices, dtype=np.float64)
    if m.ndim == 3 and np.all(m == m[:1]):  # static transform: one big matmul
        m = m[0]
    if m.ndim == 2:
        if np.array_equal(m, np.eye(4)):
            return points
        return points @ m[:3, :3].T + m[:3, 3]
    out = np.matmul(points, m[:, :3, :3].transpose(0, 2, 1))
    out += m[:, None, :3, 3]
    return out


def xform_time_samples(prim) -> list:
    """Time samples of the transforms of ``prim`` and all its ancestors."""
    from pxr import UsdGeom

    times = []
    p = prim
    while p and not p.IsPseudoRoot():
        xf = UsdGeom.Xformable(p)
        if xf:
            times.extend(xf.GetTimeSamples())
        p = p.GetParent()
    return times


def mesh_prims(prim):
    """Every Mesh at or under ``prim`` (instance proxies included), in traversal order."""
    from pxr import Usd, UsdGeom

    return [
        p for p in Usd.PrimRange(prim, Usd.TraverseInstanceProxies()) if p.IsA(UsdGeom.Mesh)
    ]


def skel_root_ancestor(prim):
    from pxr import UsdSkel

    p = prim
    while p and not p.IsPseudoRoot():
        if p.IsA(UsdSkel.Root):
            return p
        p = p.GetParent()
    return None


def world_matrices(prims, times) -> dict:
    """Local-to-world (column-vector, (T, 4, 4)) of each prim at each time."""
    from pxr import Usd, UsdGeom

    cache = UsdGeom.XformCache()
    out = {str(p.GetPath()): np.empty((len(times), 4, 4)) for p in prims}
    for i, t in enumerate(times):
        cache.SetTime(Usd.TimeCode(float(t)))
        for p in prims:
            out[str(p.GetPath())][i] = gf_to_np(cache.GetLocalToWorldTransform(p))
    return out


def local_to_world(prim, time) -> np.ndarray:
    from pxr import UsdGeom

    return gf_to_np(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))
