"""``nn-transfer``: the non-learned baseline — nearest-surface transfer of part-wise rigid motion.

1. Source and target are normalised to unit height from their own rest
   meshes (:class:`~hmc_usd.geometry.normalize.Normalization`); every source
   frame uses the source's rest normalisation.
2. Every target rest vertex gets its nearest point on the source rest surface
   (:func:`~hmc_usd.geometry.proximity.closest_points`).  Where the normals
   disagree (the nearest point lies on a facing limb), the nearest source
   face with a compatible normal among a few candidates is taken instead.
3. The source surface is cut into P parts: farthest-point seeds, a geodesic
   Voronoi partition over the mesh graph (seams welded, loose pieces bridged
   to the body), two Lloyd steps.  Each part's soft membership is 1 inside
   its cell and falls smoothly to 0 at geodesic distance ``blend`` outside.
4. Per frame, each part's rigid transform (source rest → source posed, in
   normalised space) is the weighted Kabsch fit over its members.
5. Target part weights are the barycentric interpolation of the source
   memberships at the correspondences, diffused a little over the target's
   own surface (``smooth``) and cut to the top ``influences`` per vertex.  The normalised-space transforms are conjugated with the target's
   normalisation, so translations transfer in proportion to height and

       points == lbs(target_rest, part_weights, part_transforms)

   holds exactly (the output is a rig, usable by ``--rig``).

For a target vertex ``v`` with correspondence ``c(v)`` on the source, part
``p`` moves it to ``M_p c(v) + R_p (v − c(v))``: the posed source point
plus the rotated offset — nearest-surface displacement transfer.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from ..errors import BadInputError
from ..geometry.kabsch import rigid_to_matrix, rotation_from_covariance
from ..geometry.normalize import Normalization
from ..geometry.proximity import closest_points, point_triangle
from ..geometry.skinning import top_k_rows
from ..structures import MethodOutput
from .base import Method, Progress, option_flag, option_number

#: Positions closer than this (normalised units) are the same point (UV / normal seams).
_WELD = 1e-6
#: Source values per chunk of frames (source vertices × frames) — bounds the fits' memory.
_CHUNK_VALUES = 1 << 21


class NNTransfer(Method):
    """Nearest-surface transfer of per-part rigid motion (see the module docstring).

    Parameters
    ----------
    parts : int
        Number of source parts P (capped at one per 16 source vertices).
    blend : float
        Geodesic width, in unit-height units, over which a part's membership
        falls off outside its cell (0 gives hard parts).
    influences : int
        Parts kept per target vertex.
    normal_check : bool
        Re-pick correspondences whose source normal opposes the target's.
    lloyd_steps : int
        Re-centring iterations of the geodesic partition.
    smooth : float
        Approximate radius, in unit-height units, of the diffusion applied to
        the target weights over the target's own surface (0: none).
    """

    name = "nn-transfer"

    def __init__(
        self,
        parts: int = 48,
        blend: float = 0.05,
        influences: int = 8,
        normal_check: bool = True,
        lloyd_steps: int = 2,
        smooth: float = 0.03,
    ):
        m = self.name
        self.parts = option_number(parts, "parts", m, 1, integer=True)
        self.blend = option_number(blend, "blend", m, 0)
        self.influences = option_number(influences, "influences", m, 1, integer=True)
        self.normal_check = option_flag(normal_check, "normal_check", m)
        self.lloyd_steps = option_number(lloyd_steps, "lloyd_steps", m, 0, integer=True)
        self.smooth = option_number(smooth, "smooth", m, 0)

    def describe(self) -> dict:
        return {
            "method": self.name,
            "parts": self.parts,
            "blend": self.blend,
            "influences": self.influences,
            "normal_check": self.normal_check,
            "lloyd_steps": self.lloyd_steps,
            "smooth": self.smooth,
        }

    # ------------------------------------------------------------------ setup

    def fit(self, source_rest, source_faces, target_rest, target_faces):
        """Everything that does not depend on the frames.

        Returns
        -------
        dict with
            ``source_norm``, ``target_norm`` : Normalization
            ``labels`` : (Vs,) int64 — hard part of each source vertex
            ``membership`` : (Vs, P) CSR float64 — soft source memberships (1 inside the cell)
            ``part_weights`` : (Vt, P) float32 — target skinning, rows sum to 1
            ``face_index``, ``barycentric`` : (Vt,), (Vt, 3) — correspondences on the source
            ``flipped`` : int — correspondences re-picked by the normal check
        """
        xs, fs = _check_mesh(source_rest, source_faces, "source")
        xt, ft = _check_mesh(target_rest, target_faces, "target")
        ns, nt = Normalization.fit(xs), Normalization.fit(xt)
        xs_n, xt_n = ns.apply(xs), nt.apply(xt)

        face, bary, _, _ = closest_points(xs_n, fs, xt_n)
        flipped = 0
        if self.normal_check:
            face, bary, flipped = _normal_repick(xs_n, fs, xt_n, ft, face, bary)

        graph = _surface_graph(xs_n, fs)
        # At least ~16 source vertices per part keeps every fit well conditioned.
        p_count = max(1, min(self.parts, len(xs) // 16))
        labels = _geodesic_parts(xs_n, graph, p_count, self.lloyd_steps)
        p_count = int(labels.max()) + 1
        membership = _soft_membership(graph, labels, p_count, self.blend)

        # Target weights: barycentric interpolation of the source memberships.
        a = sp.csr_matrix(
            (bary.ravel(), (np.repeat(np.arange(len(xt)), 3), fs[face].ravel())), shape=(len(xt), len(xs))
        )
        w = (a @ membership).toarray()
        w /= w.sum(axis=1, keepdims=True)
        # Nearest-surface correspondences jump where the target's shape differs
        # (one target patch split between two source limbs); smoothing on the
        # target's own surface keeps those jumps from tearing it.
        w = _smooth_weights(_surface_graph(xt_n, ft), w, self.smooth)
        w = top_k_rows(w, self.influences).toarray()
        w32 = _round_rows_to_one(w)
        return {
            "source_norm": ns,
            "target_norm": nt,
            "labels": labels,
            "membership": membership,
            "part_weights": w32,
            "face_index": face,
            "barycentric": bary,
            "flipped": int(flipped),
        }

    # ---------------------------------------------------------------- retarget

    def retarget(
        self,
        source_rest,
        source_faces,
        source_frames,
        target_rest,
        target_faces,
        progress: Progress | None = None,
    ) -> MethodOutput:
        """See :meth:`Method.retarget`; part_weights are (Vt, P) float32 with P = ``parts`` (or fewer).

        The output is streamed (``points=None``, ``rest_vertices`` = the target rest):
        ``out.points`` materialises ``lbs(target_rest, part_weights, part_transforms)``.
        ``info["timings"]`` holds ``setup`` (correspondences, parts, weights) and
        ``frames`` (per-frame part fits) in seconds.
        """
        frames = np.asarray(source_frames, dtype=np.float64)
        xs = np.asarray(source_rest, dtype=np.float64)
        if frames.ndim != 3 or frames.shape[1:] != xs.shape:
            raise BadInputError(f"source_frames must have shape (T, {len(xs)}, 3), got {frames.shape}")
        if not np.all(np.isfinite(frames)):
            raise BadInputError("source frames contain NaN or inf")
        t0 = time.perf_counter()
        setup = self.fit(xs, source_faces, target_rest, target_faces)
        ns, nt = setup["source_norm"], setup["target_norm"]
        xt = np.asarray(target_rest, dtype=np.float64)
        w32 = setup["part_weights"]
        fitter = _PartFitter(ns.apply(xs), setup["membership"])
        t1 = time.perf_counter()

        # Only the part transforms are computed per frame: the points are exactly
        # lbs(xt, w32, transforms), which MethodOutput skins a chunk of frames at a
        # time when asked (the writer streams them), so (T, Vt, 3) is never held.
        t_count, p_count = len(frames), w32.shape[1]
        transforms = np.empty((t_count, p_count, 4, 4))
        chunk = max(1, min(t_count, _CHUNK_VALUES // len(xs)))
        for start in range(0, t_count, chunk):
            sl = slice(start, min(start + chunk, t_count))
            m_norm = fitter.transforms(ns.apply(frames[sl]))  # (Tc, P, 4, 4), normalised space
            transforms[sl] = nt.invert_transforms(m_norm)
            if progress:
                progress(sl.stop, t_count)
        if t_count == 0 and progress:
            progress(0, 0)
        info = self.describe()
        info.update(parts=p_count, flipped_correspondences=setup["flipped"])
        info["timings"] = {"setup": t1 - t0, "frames": time.perf_counter() - t1}
        return MethodOutput(None, w32, transforms, info, rest_vertices=xt)


# ====================================================================== helpers


def _check_mesh(vertices, faces, what):
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise BadInputError(f"{what} rest vertices must have shape (V, 3) with V > 0, got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise BadInputError(f"{what} faces must have shape (F, 3) with F > 0, got {f.shape}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise BadInputError(f"{what} faces index vertices outside [0, {len(v)})")
    if not np.all(np.isfinite(v)):
        raise BadInputError(f"{what} rest vertices contain NaN or inf")
    return v, f


def _face_normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n  # area-weighted (length = 2 × area)


def _vertex_normals(v, f):
    """(V, 3) unit area-weighted vertex normals (zero for isolated vertices)."""
    fn = _face_normals(v, f)
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(ln > 0, n / np.where(ln > 0, ln, 1.0), 0.0)


def _normal_repick(xs, fs, xt, ft, face, bary, candidates: int = 32):
    """Replace correspondences whose source face normal opposes the target vertex normal.

    Among the ``candidates`` source faces with the nearest centroids, the
    nearest one whose normal is within 90° of the target's wins; if none is,
    the original nearest point stays.  Returns ``(face, bary, count_changed)``.
    """
    fn = _face_normals(xs, fs)
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    nt = _vertex_normals(xt, ft)
    bad = np.flatnonzero(np.einsum("qi,qi->q", fn[face], nt) < 0.0)
    if len(bad) == 0:
        return face, bary, 0
    k = min(candidates, len(fs))
    tree = cKDTree(xs[fs].mean(axis=1))
    _, cand = tree.query(xt[bad], k=k)
    cand = cand.reshape(len(bad), k)
    tri = xs[fs[cand]]  # (B, k, 3, 3)
    b, d2 = point_triangle(xt[bad][:, None, :], tri[:, :, 0], tri[:, :, 1], tri[:, :, 2])
    ok = np.einsum("bki,bi->bk", fn[cand], nt[bad]) >= 0.0
    d2 = np.where(ok, d2, np.inf)
    best = d2.argmin(axis=1)
    found = np.isfinite(d2[np.arange(len(bad)), best])
    rows = bad[found]
    face = face.copy()
    bary = bary.copy()
    face[rows] = cand[found, best[found]]
    bary[rows] = b[found, best[found]]
    return face, bary, int(found.sum())


def _surface_graph(v, f) -> sp.csr_matrix:
    """Symmetric (V, V) edge-length graph: mesh edges, welded seams, loose pieces bridged.

    Meshes split at UV seams or made of several pieces would otherwise leave
    geodesics undefined; each piece not connected to the largest one gets one
    edge from its vertex nearest to the largest piece.
    """
    n = len(v)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    # Weld coincident vertices (split normals/UVs): zero-length seam edges.
    key = np.round(v / _WELD).astype(np.int64)
    order = np.lexsort(key.T[::-1])
    same = np.all(key[order[1:]] == key[order[:-1]], axis=1)
    # Link each vertex to the previous one of its run of equal positions.
    e = np.concatenate([e, np.c_[order[1:][same], order[:-1][same]]])
    g = _edge_matrix(v, e, n)
    n_comp, comp = connected_components(g, directed=False)
    if n_comp > 1:
        sizes = np.bincount(comp)
        main = int(sizes.argmax())
        main_ids = np.flatnonzero(comp == main)
        tree = cKDTree(v[main_ids])
        others = np.flatnonzero(comp != main)
        dist, idx = tree.query(v[others])
        # Shortest link per loose piece.
        order = np.lexsort((dist, comp[others]))
        _, start = np.unique(comp[others][order], return_index=True)
        pick = order[start]
        bridges = np.c_[others[pick], main_ids[idx[pick]]]
        g = _edge_matrix(v, np.concatenate([e, bridges]), n)
    return g


def _edge_matrix(v, e, n):
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    # One entry per undirected edge (a 1-D key: np.unique(axis=0) is ~40x slower).
    e = np.unique(e[:, 0] * np.int64(n) + e[:, 1])
    e = np.c_[e // n, e % n]
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    # csgraph ignores zero entries: keep seam edges as tiny positive lengths.
    length = np.maximum(length, 1e-12)
    return sp.csr_matrix((np.r_[length, length], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))


def _farthest_points(v, count):
    """Indices of ``count`` farthest-point samples (Euclidean), starting at the vertex farthest from the centroid."""
    first = int(np.argmax(((v - v.mean(0)) ** 2).sum(1)))
    seeds = [first]
    d = ((v - v[first]) ** 2).sum(1)
    for _ in range(count - 1):
        nxt = int(np.argmax(d))
        if d[nxt] <= 0:
            break  # fewer distinct positions than parts
        seeds.append(nxt)
        d = np.minimum(d, ((v - v[nxt]) ** 2).sum(1))
    return np.asarray(seeds)


def _geodesic_parts(v, graph, count, lloyd_steps):
    """(V,) int64 part labels, 0..P-1: geodesic Voronoi cells of FPS seeds, Lloyd-refined."""
    seeds = _farthest_points(v, count)
    labels = _voronoi(v, graph, seeds)
    for _ in range(lloyd_steps):
        new = seeds.copy()
        for p in range(len(seeds)):
            ids = np.flatnonzero(labels == p)
            if len(ids):
                new[p] = ids[np.argmin(((v[ids] - v[ids].mean(0)) ** 2).sum(1))]
        if np.array_equal(new, seeds):
            break
        seeds = new
        labels = _voronoi(v, graph, seeds)
    # Drop empty cells so labels stay contiguous.
    _, labels = np.unique(labels, return_inverse=True)
    return labels.astype(np.int64)


def _voronoi(v, graph, seeds):
    dist, _, src = dijkstra(graph, directed=False, indices=seeds, min_only=True, return_predecessors=True)
    pos = np.full(len(v), -1, dtype=np.int64)
    pos[seeds] = np.arange(len(seeds))
    labels = np.where(src >= 0, pos[np.maximum(src, 0)], -1)
    lost = labels < 0
    if np.any(lost):
        # Unreachable (should not happen after bridging): nearest seed in space.
        labels[lost] = cKDTree(v[seeds]).query(v[lost])[1]
    return labels


def _soft_membership(graph, labels, count, blend) -> sp.csr_matrix:
    """(V, P) CSR: 1 inside the cell, smoothstep falloff to 0 at geodesic distance ``blend`` outside."""
    n = len(labels)
    rows, cols, vals = [np.arange(n)], [labels], [np.ones(n)]
    if blend > 0:
        for p in range(count):
            ids = np.flatnonzero(labels == p)
            d = dijkstra(graph, directed=False, indices=ids, min_only=True, limit=blend)
            near = np.flatnonzero(np.isfinite(d) & (labels != p))
            x = d[near] / blend
            rows.append(near)
            cols.append(np.full(len(near), p))
            vals.append(1.0 - x * x * (3.0 - 2.0 * x))
    m = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, count))
    m.eliminate_zeros()
    return m


def _round_rows_to_one(w):
    """float32 copy of row-stochastic ``w`` whose rows sum to 1 as closely as float32 allows.

    The rounding residual goes to each row's largest entry, so the translation
    part of the blend (``Σ_j w_ij t_j``) is not shrunk by float32 rounding.
    """
    w32 = w.astype(np.float32)
    rows = np.arange(len(w))
    top = w32.argmax(axis=1)
    residual = 1.0 - w32.astype(np.float64).sum(axis=1)
    w32[rows, top] = (w32[rows, top].astype(np.float64) + residual).astype(np.float32)
    return w32


def _smooth_weights(graph, w, radius, max_steps: int = 64):
    """Diffuse dense (V, P) weights over ``graph``: ``w ← (w + mean of neighbours) / 2``, repeated.

    About ``2 (radius / h)²`` steps (``h`` the median edge length) reach
    ``radius``; capped at ``max_steps`` so dense meshes stay cheap (they then
    get a smaller radius).  Rows keep summing to 1.
    """
    if radius <= 0 or graph.nnz == 0:
        return w
    real = graph.data[graph.data > 1e-9]
    h = float(np.median(real)) if len(real) else radius
    steps = int(np.clip(np.ceil(2.0 * (radius / h) ** 2), 1, max_steps))
    a = graph.copy()
    a.data[:] = 1.0
    deg = np.asarray(a.sum(axis=1)).ravel()
    a = sp.diags(1.0 / np.maximum(deg, 1.0)) @ a
    isolated = deg == 0
    for _ in range(steps):
        nxt = 0.5 * (w + a @ w)
        nxt[isolated] = w[isolated]
        w = nxt
    return w


class _PartFitter:
    """Weighted Kabsch of every part for many frames with two sparse products.

    With part weights ``w_vp`` and rest centroid ``c_p``, the cross-covariance
    is ``H_p = Σ_v w_vp (x_v − c_p) y_vᵀ`` (the posed centroid drops out since
    ``Σ_v w_vp (x_v − c_p) = 0``), so ``H`` for all parts and frames is one
    fixed (3P, V) sparse matrix times the (V, 3T) posed vertices.
    """

    def __init__(self, rest, membership):
        w = sp.csc_matrix(membership)  # (V, P)
        self.mass = np.asarray(w.sum(axis=0)).ravel()  # (P,)
        self.wt = sp.csr_matrix(w.T / self.mass[:, None])  # (P, V), rows sum to 1
        self.c_rest = self.wt @ rest  # (P, 3)
        coo = w.tocoo()
        v, p, val = coo.row, coo.col, coo.data
        off = rest[v] - self.c_rest[p]  # (nnz, 3)
        p_count = w.shape[1]
        self.p_count = p_count
        self.a = sp.csr_matrix(
            ((val[:, None] * off).ravel(), ((3 * p[:, None] + np.arange(3)).ravel(), np.repeat(v, 3))),
            shape=(3 * p_count, len(rest)),
        )

    def transforms(self, posed):
        """(Tc, V, 3) posed vertices → (Tc, P, 4, 4) rest → posed rigid transforms."""
        tc, nv, _ = posed.shape
        y = np.ascontiguousarray(posed.transpose(1, 0, 2)).reshape(nv, tc * 3)
        h = (self.a @ y).reshape(self.p_count, 3, tc, 3).transpose(2, 0, 1, 3)  # (Tc, P, 3, 3)
        c_posed = (self.wt @ y).reshape(self.p_count, tc, 3).transpose(1, 0, 2)  # (Tc, P, 3)
        r = rotation_from_covariance(h)
        t = c_posed - np.einsum("tpab,pb->tpa", r, self.c_rest)
        return rigid_to_matrix(r, t)
