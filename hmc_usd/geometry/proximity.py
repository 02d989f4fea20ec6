"""Exact closest points on a triangle mesh and the sparse barycentric maps built from them.

:func:`closest_points` answers "which point of the surface is nearest to
each query?" *exactly* (up to float rounding): a k-d tree over face
centroids proposes candidate faces, the exact point–triangle distance is
computed for them, and the answer is only accepted once a bound proves
that no other face can be nearer.  The bound: for a face ``f`` with
centroid ``c_f`` and radius ``R_f = max |v - c_f|`` over its corners,
every point of ``f`` is at least ``|q - c_f| - R_f`` away from ``q``.  So
if the k-th nearest centroid is at ``d_k`` and ``d_k - R >= best`` (``R``
the largest radius among the faces not yet examined), the best candidate
is the true nearest face.  Faces are grouped by radius (powers of two) with
one tree per group, so a few huge triangles do not weaken the bound for the
many small ones; unproven queries retry with 4× the candidates until the
group is exhausted.

:func:`barycentric_matrix` turns (face, barycentric) pairs into the
``(Q, V)`` CSR matrix ``A`` with ``A @ vertices == points`` — the paper's
``A^(k)`` / ``A_inv^(k)`` maps (§3.2).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..errors import BadInputError

__all__ = ["closest_points", "closest_points_brute", "point_triangle", "barycentric_matrix"]

#: Queries processed per block (bounds peak memory to ~ chunk × candidates × 3 floats × a few).
_CHUNK = 1 << 15


def _check_inputs(vertices, faces, query):
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    q = np.asarray(query, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise BadInputError(f"vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise BadInputError(f"faces must have shape (F, 3), got {f.shape}")
    if len(f) == 0:
        raise BadInputError("mesh has no faces; closest points are undefined")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.asarray(f) == np.round(f)):
            raise BadInputError("faces must hold integer vertex indices")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise BadInputError(f"faces index vertices outside [0, {len(v)}): min {f.min()}, max {f.max()}")
    if q.ndim != 2 or q.shape[1] != 3:
        raise BadInputError(f"query must have shape (Q, 3), got {q.shape}")
    if not np.all(np.isfinite(v)) or not np.all(np.isfinite(q)):
        raise BadInputError("vertices and query points must be finite (found NaN or inf)")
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


def _face_data(v: np.ndarray, f: np.ndarray):
    """Per-face centroid, corner radius and unit plane (normal, offset) for the lower bounds."""
    tri = v[f]  # (F, 3, 3)
    centroid = tri.mean(axis=1)
    # Inflated by a relative epsilon so rounding cannot break the exactness proof.
    radius = np.sqrt(((tri - centroid[:, None, :]) ** 2).sum(axis=2)).max(axis=1) * (1.0 + 1e-9)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(n, axis=1)
    # Degenerate faces get a zero normal: their plane bound is 0 (no pruning from it).
    scale = np.abs(tri).max(axis=(1, 2)) + 1e-300
    ok = ln > 1e-12 * scale * scale
    n = np.where(ok[:, None], n / np.where(ok, ln, 1.0)[:, None], 0.0)
    offset = np.einsum("fi,fi->f", n, tri[:, 0])
    return centroid, radius, n, offset


def _groups(centroid: np.ndarray, radius: np.ndarray):
    """Split faces into radius classes (powers of two below the largest), one k-d tree each."""
    rmax = float(radius.max())
    if rmax <= 0.0:
        cls = np.zeros(len(radius), dtype=np.int64)
    else:
        # Class i holds radii in (rmax/2^(i+1), rmax/2^i]; everything below rmax/2^12 shares the last one.
        cls = np.floor(-np.log2(np.maximum(radius, rmax * 2.0**-13) / rmax)).astype(np.int64)
        cls = np.clip(cls, 0, 12)
    out = []
    for k in np.unique(cls):
        ids = np.flatnonzero(cls == k)
        out.append((ids, cKDTree(centroid[ids]), float(radius[ids].max()) + 1e-300))
    return out


def closest_points(vertices, faces, query, candidates: int = 4):
    """Exact nearest surface point of a triangle mesh for every query point.

    Parameters
    ----------
    vertices : (V, 3) float64
        Mesh vertices (any units).
    faces : (F, 3) int64
        Triangles indexing ``vertices``; degenerate triangles are allowed.
    query : (Q, 3) float64
        Points to project, same units.
    candidates : int
        Candidate faces tried first per query and radius class (grown 4× for
        queries the bound cannot settle).  Affects speed only, never the answer.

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
    v, f, q = _check_inputs(vertices, faces, query)
    candidates = max(1, int(candidates))
    nq = len(q)
    face_index = np.zeros(nq, dtype=np.int64)
    bary = np.zeros((nq, 3), dtype=np.float64)
    if nq == 0:
        return face_index, bary, np.zeros((0, 3)), np.zeros(0)
    fd = _face_data(v, f)
    groups = _groups(fd[0], fd[1])
    for start in range(0, nq, _CHUNK):
        sl = slice(start, min(start + _CHUNK, nq))
        fi, b = _closest_block(v, f, fd, q[sl], groups, candidates)
        face_index[sl] = fi
        bary[sl] = b
    points = np.einsum("qj,qjk->qk", bary, v[f[face_index]])
    distance = np.linalg.norm(q - points, axis=1)
    return face_index, bary, points, distance


def _closest_block(v, f, fd, q, groups, candidates):
    _, radius, normal, offset = fd
    n = len(q)
    best_d2 = np.full(n, np.inf)
    best_f = np.zeros(n, dtype=np.int64)
    best_b = np.zeros((n, 3))

    def update(rows, d2, b, face_ids):
        better = d2 < best_d2[rows]
        sel = rows[better]
        best_d2[sel] = d2[better]
        best_f[sel] = face_ids[better]
        best_b[sel] = b[better]

    def examine(rows, dist, face_ids):
        # rows (m,), dist/face_ids (m, k) sorted by centroid distance.  The nearest
        # centroid's face gives an upper bound; only faces whose lower bound
        # (centroid distance - radius, or distance to the face's plane) beats it
        # need the exact test.
        if not np.all(np.isfinite(best_d2[rows])):
            f0 = face_ids[:, 0]
            t0 = v[f[f0]]
            b0, d0 = point_triangle(q[rows], t0[:, 0], t0[:, 1], t0[:, 2])
            update(rows, d0, b0, f0)
        lb = np.maximum(
            dist - radius[face_ids],
            np.abs(np.einsum("mki,mi->mk", normal[face_ids], q[rows]) - offset[face_ids]),
        )
        mask = lb * lb < best_d2[rows][:, None]
        mi, mk = np.nonzero(mask)
        if len(mi) == 0:
            return
        fid = face_ids[mi, mk]
        t = v[f[fid]]
        b, d2 = point_triangle(q[rows[mi]], t[:, 0], t[:, 1], t[:, 2])
        # Per-row minimum through a dense (m, k) table (pairs are row-major from nonzero).
        table = np.full(mask.shape, np.inf)
        table[mi, mk] = d2
        slot = np.full(mask.shape, -1, dtype=np.int64)
        slot[mi, mk] = np.arange(len(mi))
        j = np.argmin(table, axis=1)
        r = np.arange(len(rows))
        has = np.isfinite(table[r, j])
        pick = slot[r, j][has]
        update(rows[has], d2[pick], b[pick], fid[pick])

    # First pass over every class gives each query a good upper bound.
    pending = []
    all_rows = np.arange(n)
    for ids, tree, rad in groups:
        k = min(candidates, len(ids))
        dist, idx = tree.query(q, k=k, workers=-1)
        dist = dist.reshape(n, k)
        idx = idx.reshape(n, k)
        examine(all_rows, dist, ids[idx])
        pending.append((ids, tree, rad, k, dist[:, -1]))
    # Then prove each answer per class, growing the candidate set where the bound fails:
    # a face not among the k nearest centroids is at least d_k - R away.
    for ids, tree, rad, k, dk in pending:
        rows = np.flatnonzero((k < len(ids)) & (dk - rad < np.sqrt(best_d2)))
        while len(rows):
            k = min(4 * k, len(ids))
            dist, idx = tree.query(q[rows], k=k, workers=-1)
            dist = dist.reshape(len(rows), k)
            idx = idx.reshape(len(rows), k)
            # Examine in slabs so (m, k) temporaries stay small even when k grows large.
            slab = max(1, (1 << 20) // k)
            for s in range(0, len(rows), slab):
                examine(rows[s:s + slab], dist[s:s + slab], ids[idx[s:s + slab]])
            if k >= len(ids):
                break
            keep = dist[:, -1] - rad < np.sqrt(best_d2[rows])
            rows = rows[keep]
    return best_f, best_b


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
        raise BadInputError(f"barycentric must have shape ({len(fi)}, 3), got {b.shape}")
    if len(fi) and (fi.min() < 0 or fi.max() >= len(f)):
        raise BadInputError(f"face_index outside [0, {len(f)})")
    s = b.sum(axis=1, keepdims=True)
    if np.any(~np.isfinite(b)) or np.any(s <= 0):
        raise BadInputError("barycentric rows must be finite with a positive sum")
    b = b / s
    cols = f[fi].reshape(-1)
    rows = np.repeat(np.arange(len(fi), dtype=np.int64), 3)
    a = sp.coo_matrix((b.reshape(-1), (rows, cols)), shape=(len(fi), int(n_vertices))).tocsr()
    a.sum_duplicates()
    a.sort_indices()
    return a
