"""Exact closest points on a triangle mesh and the sparse barycentric maps built from them.

:func:`closest_points` answers "which point of the surface is nearest to each
query?" exactly (up to float rounding) with libigl's AABB tree
(``igl.point_mesh_squared_distance``); the barycentric coordinates of each
answer on its face come from :func:`point_triangle`, the exact point–triangle
kernel (robust to degenerate triangles) that :func:`closest_points_brute`, the
test reference, applies to every face.

:func:`barycentric_matrix` turns (face, barycentric) pairs into the
``(Q, V)`` CSR matrix ``A`` with ``A @ vertices == points`` — the paper's
``A^(k)`` / ``A_inv^(k)`` maps (§3.2).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


__all__ = ["closest_points", "closest_points_brute", "point_triangle", "barycentric_matrix", "split_vertex_repick"]


def _check_inputs(vertices, faces, query):
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    q = np.asarray(query, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    if len(f) == 0:
        raise ValueError("mesh has no faces; closest points are undefined")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.asarray(f) == np.round(f)):
            raise ValueError("faces must hold integer vertex indices")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces index vertices outside [0, {len(v)}): min {f.min()}, max {f.max()}")
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"query must have shape (Q, 3), got {q.shape}")
    if not np.all(np.isfinite(v)) or not np.all(np.isfinite(q)):
        raise ValueError("vertices and query points must be finite (found NaN or inf)")
    return v, f, q


def point_triangle(q: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Exact closest point on triangles ``(a, b, c)`` to points ``q`` (broadcast over leading axes).

    Robust to degenerate (zero-area, zero-length-edge) triangles: the answer
    is the best of the interior projection (only where the triangle has
    area and the projection falls inside) and the three clamped edge
    projections.

    Parameters
    ----------
    q, a, b, c : (..., 3) float64

    Returns
    -------
    bary : (..., 3) float64
        Weights of ``a, b, c`` (non-negative, sum 1); the point is ``bary @ [a, b, c]``.
    d2 : (...,) float64
        Squared distance to the closest point.
    """
    ab = b - a
    ac = c - a
    aq = q - a
    n = np.cross(ab, ac)
    nn = np.einsum("...i,...i->...", n, n)
    # Interior: project onto the plane, barycentrics from sub-triangle areas.
    ok = nn > 0.0
    safe = np.where(ok, nn, 1.0)
    h = np.einsum("...i,...i->...", n, aq) / safe
    p = q - h[..., None] * n
    w_b = np.einsum("...i,...i->...", n, np.cross(p - a, ac)) / safe
    w_c = np.einsum("...i,...i->...", n, np.cross(ab, p - a)) / safe
    w_a = 1.0 - w_b - w_c
    inside = ok & (w_a >= 0) & (w_b >= 0) & (w_c >= 0)
    best = np.where(inside, h * h * nn, np.inf)
    bary = np.stack([w_a, w_b, w_c], axis=-1)

    # Edges: clamped projection onto each segment.
    def seg(p0, p1):
        e = p1 - p0
        ee = np.einsum("...i,...i->...", e, e)
        t = np.einsum("...i,...i->...", q - p0, e) / np.where(ee > 0, ee, 1.0)
        t = np.clip(np.where(ee > 0, t, 0.0), 0.0, 1.0)
        r = q - (p0 + t[..., None] * e)
        return t, np.einsum("...i,...i->...", r, r)

    zeros = np.zeros_like(best)
    for (t, d2), weights in (
        (seg(a, b), lambda t: (1.0 - t, t, zeros)),
        (seg(a, c), lambda t: (1.0 - t, zeros, t)),
        (seg(b, c), lambda t: (zeros, 1.0 - t, t)),
    ):
        better = d2 < best
        if np.any(better):
            best = np.where(better, d2, best)
            bary = np.where(better[..., None], np.stack(weights(t), axis=-1), bary)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=-1, keepdims=True)
    return bary, best


def closest_points(vertices, faces, query):
    """Exact nearest surface point of a triangle mesh for every query point.

    Parameters
    ----------
    vertices : (V, 3) float64
        Mesh vertices (any units).
    faces : (F, 3) int64
        Triangles indexing ``vertices``; degenerate triangles are allowed.
    query : (Q, 3) float64
        Points to project, same units.

    Returns
    -------
    face_index : (Q,) int64
        Index of the nearest face.  Ties (a point nearest to a shared edge or
        vertex) go to one of the tied faces; deterministic for a given input.
    barycentric : (Q, 3) float64
        Weights of ``faces[face_index]``'s corners, non-negative, rows sum to 1.
    points : (Q, 3) float64
        The closest points, ``sum_j barycentric[:, j] * vertices[faces[face_index, j]]``.
    distance : (Q,) float64
        Euclidean distance from query to ``points``, input units.
    """
    import igl

    v, f, q = _check_inputs(vertices, faces, query)
    if len(q) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    _, face_index, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(q), np.ascontiguousarray(v),
                                                      np.ascontiguousarray(f))
    face_index = np.asarray(face_index, dtype=np.int64)
    tri = v[f[face_index]]  # (Q, 3, 3)
    bary, _ = point_triangle(q, tri[:, 0], tri[:, 1], tri[:, 2])
    points = np.einsum("qj,qjk->qk", bary, tri)
    distance = np.linalg.norm(q - points, axis=1)
    return face_index, bary, points, distance


def closest_points_brute(vertices, faces, query):
    """Reference for tests: the same answer as :func:`closest_points` by checking every face.

    ``O(Q × F)`` time; use on small meshes only.  Returns ``(face_index, barycentric, points, distance)``.
    """
    v, f, q = _check_inputs(vertices, faces, query)
    tri = v[f]
    fi = np.zeros(len(q), dtype=np.int64)
    bb = np.zeros((len(q), 3))
    for i, p in enumerate(q):
        b, d2 = point_triangle(p[None, :], tri[:, 0], tri[:, 1], tri[:, 2])
        j = int(np.argmin(d2))
        fi[i], bb[i] = j, b[j]
    pts = np.einsum("qj,qjk->qk", bb, v[f[fi]])
    return fi, bb, pts, np.linalg.norm(q - pts, axis=1)


def barycentric_matrix(face_index, barycentric, faces, n_vertices: int) -> sp.csr_matrix:
    """Sparse map ``A`` with ``A @ vertices == points`` for the given surface points.

    Parameters
    ----------
    face_index : (Q,) int64
        Face of each point (e.g. from :func:`closest_points`).
    barycentric : (Q, 3) float64
        Weights of that face's corners.
    faces : (F, 3) int64
    n_vertices : int
        V, the number of columns.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (Q, V), float64
        Three non-zeros per row (fewer only if a face repeats a vertex, in
        which case the weights are summed), each row summing to 1.  Columns
        are sorted within each row.
    """
    fi = np.asarray(face_index, dtype=np.int64).reshape(-1)
    b = np.asarray(barycentric, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if b.shape != (len(fi), 3):
        raise ValueError(f"barycentric must have shape ({len(fi)}, 3), got {b.shape}")
    if len(fi) and (fi.min() < 0 or fi.max() >= len(f)):
        raise ValueError(f"face_index outside [0, {len(f)})")
    s = b.sum(axis=1, keepdims=True)
    if np.any(~np.isfinite(b)) or np.any(s <= 0):
        raise ValueError("barycentric rows must be finite with a positive sum")
    b = b / s
    cols = f[fi].reshape(-1)
    rows = np.repeat(np.arange(len(fi), dtype=np.int64), 3)
    a = sp.coo_matrix((b.reshape(-1), (rows, cols)), shape=(len(fi), int(n_vertices))).tocsr()
    a.sum_duplicates()
    a.sort_indices()
    return a


def split_vertex_repick(face_index, barycentric, vertices, faces, query_normals, tol: float = 1e-9):
    """Closest points that fall on a vertex split into coincident copies: the copy whose normal agrees.

    A mesh with hard edges stores a corner once per face group (same position, other normals),
    and its own skinning may move the copies apart (RiggedSimple's cap).  Closest points cannot
    tell them apart (every copy is at distance 0); the query point's own normal can.  For every
    query whose closest point is (within ``tol`` of the largest barycentric weight) a vertex of
    ``vertices`` that has coincident copies (within ``tol``), the copy whose area-weighted vertex
    normal is nearest ``query_normals`` wins, as a point ``(1, 0, 0)`` on one of its faces.

    Parameters
    ----------
    face_index, barycentric : (Q,), (Q, 3)
        From :func:`closest_points` on ``vertices`` / ``faces``.
    query_normals : (Q, 3) float
        Unit normals of the query points (e.g. the target's vertex normals).

    Returns
    -------
    face_index, barycentric : copies of the inputs with those queries re-picked.
    """
    from .mesh import TriMesh

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    fi = np.array(face_index, dtype=np.int64)
    b = np.array(barycentric, dtype=np.float64)
    if not len(fi):
        return fi, b
    scale = max(float(np.abs(v).max()), 1.0)
    _, group, counts = np.unique(np.round(v / (tol * scale)), axis=0, return_inverse=True, return_counts=True)
    group = group.reshape(-1)
    split = counts[group] > 1  # (V,) vertices with a coincident copy
    k = np.argmax(b, axis=1)
    corner = f[fi, k]
    todo = np.flatnonzero((b[np.arange(len(b)), k] >= 1.0 - tol) & split[corner])
    if not len(todo):
        return fi, b
    normals = TriMesh(v, f).vertex_normals
    # one face of every vertex, and where it sits in it
    owner = np.full(len(v), -1, np.int64)
    slot = np.zeros(len(v), np.int64)
    for j in range(3):
        owner[f[:, j]] = np.arange(len(f))
        slot[f[:, j]] = j
    members = {}
    for i in np.flatnonzero(split):
        members.setdefault(group[i], []).append(i)
    qn = np.asarray(query_normals, np.float64)
    for q in todo:
        cand = [c for c in members[group[corner[q]]] if owner[c] >= 0]
        best = cand[int(np.argmax(normals[cand] @ qn[q]))]
        fi[q] = owner[best]
        b[q] = 0.0
        b[q, slot[best]] = 1.0
    return fi, b
