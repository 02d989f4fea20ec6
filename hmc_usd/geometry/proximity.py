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


def _workers(n: int) -> int:
    """k-d tree threads: all cores for big queries only (thread start-up dominates small ones)."""
    return -1 if n >= _CHUNK else 1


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


def closest_points(vertices, faces, query, candidates: int = 4, seeded: bool | None = None):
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
    seeded : bool or None
        Try a short precomputed face list of each query's nearest mesh vertex
        first and accept it where a bound proves no other face is nearer (see
        :func:`_seeded`); the rest go through the k-d tree search.  It pays
        off when there are many more queries than mesh vertices (lifting a
        1M-vertex mesh onto a 5k working mesh); ``None`` (default) uses it
        when ``Q >= 4 V``.  Affects speed only, never the answer.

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
    # Fast path: the faces around each query's nearest vertex, proven by a clearance bound.
    rest = np.arange(nq)
    if seeded is None:
        seeded = nq >= 4 * len(v)
    if seeded:
        done, fi, b = _seeded(v, f, fd, groups, q)
        face_index[done] = fi[done]
        bary[done] = b[done]
        rest = np.flatnonzero(~done)
    for start in range(0, len(rest), _CHUNK):
        sl = rest[start:start + _CHUNK]
        fi, b = _closest_block(v, f, fd, q[sl], groups, candidates)
        face_index[sl] = fi
        bary[sl] = b
    points = np.einsum("qj,qjk->qk", bary, v[f[face_index]])
    distance = np.linalg.norm(q - points, axis=1)
    return face_index, bary, points, distance


#: Faces whose corner angle is this close to 0 or π (sin² below it) are left to the robust kernel.
_SLIVER = 1e-8


def _fast_table(v: np.ndarray, f: np.ndarray):
    """(17, F) float64 per-face constants for :func:`_fast_d2` and (F,) bool "too thin for it".

    Rows: a (3), ab (3), ac (3), unit normal (3), G00 = ab·ab, G01 = ab·ac,
    G11 = ac·ac, 1 / det G, Gbc = |c - b|².  Stored row-wise so a gather
    ``tab[:, faces]`` gives contiguous 1-D operands.
    """
    a = v[f[:, 0]]
    ab = v[f[:, 1]] - a
    ac = v[f[:, 2]] - a
    g00 = np.einsum("fi,fi->f", ab, ab)
    g01 = np.einsum("fi,fi->f", ab, ac)
    g11 = np.einsum("fi,fi->f", ac, ac)
    det = g00 * g11 - g01 * g01
    thin = ~(det > _SLIVER * g00 * g11)
    n = np.cross(ab, ac)
    n /= np.where(thin, 1.0, np.sqrt(np.maximum(det, 1e-300)))[:, None]  # |ab × ac|² = det G
    inv = np.where(thin, 0.0, 1.0 / np.where(thin, 1.0, det))
    gbc = g00 - 2 * g01 + g11
    # Thin faces get harmless placeholders (their results are never used) so nothing divides by 0.
    g00, g11, gbc = (np.where(thin, 1.0, x) for x in (g00, g11, gbc))
    tab = np.concatenate([a.T, ab.T, ac.T, n.T, np.stack([g00, g01, g11, inv, gbc])], axis=0)
    return np.ascontiguousarray(tab), thin


def _fast_d2(t: np.ndarray, q: np.ndarray, want_bary: bool = False):
    """Squared distance from points ``q`` (3, m) to the triangles of table columns ``t`` (17, m).

    Pythagoras: height over the plane² + in-plane distance² from the
    projection to the triangle (0 inside, else the nearest of the three
    clamped edge projections), all from dot products with the precomputed
    edge Gram matrix — a fraction of :func:`point_triangle`'s work.  Valid
    for faces :func:`_fast_table` does not flag thin.  With ``want_bary``
    also returns the (m, 3) barycentric weights of the closest point.
    """
    ux, uy, uz = q[0] - t[0], q[1] - t[1], q[2] - t[2]
    d1 = ux * t[3] + uy * t[4] + uz * t[5]
    d2 = ux * t[6] + uy * t[7] + uz * t[8]
    h = ux * t[9] + uy * t[10] + uz * t[11]
    g00, g01, g11, inv, gbc = t[12], t[13], t[14], t[15], t[16]
    s = (g11 * d1 - g01 * d2) * inv
    w = (g00 * d2 - g01 * d1) * inv
    inside = (s >= 0) & (w >= 0) & (s + w <= 1)
    pp = s * d1 + w * d2  # |projection - a|²
    lab = np.clip(d1 / g00, 0.0, 1.0)
    eab = pp - lab * (2 * d1 - lab * g00)
    lac = np.clip(d2 / g11, 0.0, 1.0)
    eac = pp - lac * (2 * d2 - lac * g11)
    pb = (d2 - d1) - (g01 - g00)  # (projection - b) · (c - b)
    lbc = np.clip(pb / gbc, 0.0, 1.0)
    ebc = pp - 2 * d1 + g00 - lbc * (2 * pb - lbc * gbc)
    edge = np.minimum(np.minimum(eab, eac), ebc)
    out = h * h + np.where(inside, 0.0, np.maximum(edge, 0.0))
    if not want_bary:
        return out
    z = np.zeros_like(s)
    bary = np.where(inside[:, None], np.stack([1 - s - w, s, w], 1), np.stack([1 - lab, lab, z], 1))
    use_ac = ~inside & (eac < eab) & (eac <= ebc)
    use_bc = ~inside & (ebc < eab) & (ebc < eac)
    bary = np.where(use_ac[:, None], np.stack([1 - lac, z, lac], 1), bary)
    bary = np.where(use_bc[:, None], np.stack([z, 1 - lbc, lbc], 1), bary)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    return out, bary


def _unique_inverse(a: np.ndarray):
    """``np.unique(a, return_inverse=True)`` for int arrays via one sort (np.unique is slow in numpy 2.4)."""
    order = np.argsort(a, kind="stable")
    s = a[order]
    new = np.r_[True, s[1:] != s[:-1]]
    inv = np.empty(len(a), dtype=np.int64)
    inv[order] = np.cumsum(new) - 1
    return s[new], inv


#: Nearest face centroids listed per radius class for each seed vertex.
_SEED_K = 32
#: Faces of a seed's list tried first for every query (its 1-ring, typically).
_SEED_FIRST = 6


def _seed_lists(v, fd, groups, tab, thin, seeds):
    """Per seed vertex: its nearest faces sorted by distance, and a bound for all the others.

    Returns ``faces (S, K)`` int64, ``dist (S, K)`` float64 — lower bounds on
    the distance from ``v[seeds]`` to those faces (exact, up to rounding;
    the centroid bound for thin faces), ascending — and ``beyond (S,)``, a
    lower bound on the distance to every face not listed (``d_k - R`` per
    radius class, ``inf`` where a class is listed entirely).
    """
    radius = fd[1]
    p = v[seeds]
    ns = len(seeds)
    beyond = np.full(ns, np.inf)
    all_f, all_d = [], []
    for ids, tree, rad in groups:
        k = min(_SEED_K, len(ids))
        dist, idx = tree.query(p, k=k, workers=_workers(len(p)))
        dist = dist.reshape(ns, k)
        fid = ids[idx.reshape(ns, k)]
        if k < len(ids):
            beyond = np.minimum(beyond, dist[:, -1] - rad)
        fl = fid.reshape(-1)
        rows = np.repeat(np.arange(ns), k)
        d2 = _fast_d2(tab[:, fl], p[rows].T)
        lb = np.where(thin[fl], dist.reshape(-1) - radius[fl], np.sqrt(np.maximum(d2, 0.0)))
        all_f.append(fid)
        all_d.append(lb.reshape(ns, k))
    faces = np.concatenate(all_f, axis=1)
    dist = np.concatenate(all_d, axis=1)
    order = np.argsort(dist, axis=1, kind="stable")
    return np.take_along_axis(faces, order, 1), np.take_along_axis(dist, order, 1), beyond


def _seeded(v, f, fd, groups, q):
    """Closest faces proven from a short, precomputed face list of each query's nearest vertex.

    For query ``q`` with nearest vertex ``w`` at distance ``r``: every face
    ``g`` has ``|q - g| >= |p_w - g| - r`` (triangle inequality).  So after
    testing the first faces of ``w``'s list (its 1-ring, best distance
    ``b``), only listed faces with ``|p_w - g| <= b + r`` can be nearer;
    they are tested too, and the answer is proven if the bound on the
    unlisted faces also exceeds ``b + r`` (margin: 1e-9 of the mesh size,
    for rounding).  Queries whose proof fails, or that would need a thin
    face, are returned unsettled for the k-d tree search.

    Returns ``(done (Q,) bool, face_index (Q,), barycentric (Q, 3))``.
    """
    nq, nv = len(q), len(v)
    tab, thin = _fast_table(v, f)
    used = np.zeros(nv, dtype=bool)
    used[f.reshape(-1)] = True
    used = np.flatnonzero(used)
    scale = float(np.ptp(v[used], axis=0).max())
    margin = 1e-9 * scale + 1e-300
    dist_w, wi = cKDTree(v[used]).query(q, k=1, workers=_workers(len(q)))
    useeds, inv_seed = _unique_inverse(used[wi])
    lf, ld, beyond = _seed_lists(v, fd, groups, tab, thin, useeds)
    m0 = min(_SEED_FIRST, lf.shape[1])
    done = np.zeros(nq, dtype=bool)
    best_f = np.zeros(nq, dtype=np.int64)
    best_b = np.zeros((nq, 3))
    qt = q.T
    for start in range(0, nq, _CHUNK):
        sl = slice(start, min(start + _CHUNK, nq))
        n = sl.stop - sl.start
        us = inv_seed[sl]
        r = dist_w[sl]
        qs = qt[:, sl]
        f0 = lf[us, :m0]  # (n, m0)
        d2 = _fast_d2(tab[:, f0.reshape(-1)], np.repeat(qs, m0, axis=1)).reshape(n, m0)
        j = np.argmin(d2, axis=1)
        ar = np.arange(n)
        bd2 = d2[ar, j]
        bf = f0[ar, j]
        bad = thin[f0].any(axis=1)
        # Listed faces that the triangle inequality cannot rule out.
        reach = np.sqrt(bd2) + r + margin
        extra = ld[us, m0:] <= reach[:, None]
        ei, ek = np.nonzero(extra)
        if len(ei):
            ef = lf[us[ei], m0 + ek]
            e2 = _fast_d2(tab[:, ef], qs[:, ei])
            bad[ei[thin[ef]]] = True
            # Per-row minimum of the extras (nonzero lists them row by row) and its first face.
            starts = np.flatnonzero(np.r_[True, ei[1:] != ei[:-1]])
            rr = ei[starts]
            mn = np.minimum.reduceat(e2, starts)
            hit = np.flatnonzero(e2 <= mn[np.cumsum(np.r_[True, ei[1:] != ei[:-1]]) - 1])
            first = hit[np.r_[True, ei[hit][1:] != ei[hit][:-1]]]
            better = mn < bd2[rr]
            bd2[rr[better]] = mn[better]
            bf[rr[better]] = ef[first][better]
            # A row needing every listed face cannot be settled by the list.
            bad[ei[ek == lf.shape[1] - m0 - 1]] = True
        ok = ~bad & (beyond[us] - r - np.sqrt(bd2) > margin)
        _, b = _fast_d2(tab[:, bf], qs, want_bary=True)
        done[sl] = ok
        best_f[sl] = bf
        best_b[sl] = b
    return done, best_f, best_b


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
        dist, idx = tree.query(q, k=k, workers=_workers(len(q)))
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
            dist, idx = tree.query(q[rows], k=k, workers=_workers(len(rows)))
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
