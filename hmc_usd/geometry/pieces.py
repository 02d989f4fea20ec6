"""Piece-aware skinning: the welded pieces of a mesh, and rigid motion for the pieces that should not bend.

A character built of separate pieces (a robot's plates, armour, props, eyes, a bolt) is one
mesh with several *welded connected pieces*: vertices at bit-identical positions are welded
first (UV and normal seams split them in USD and glTF), then faces connect the rest.  An LBS
rig that gives one such piece the weights of several parts stretches and shears it.  Here a
piece that is small against its part, or whose skinning is dominated by one part, gets **one
blended transform**: the piece's mean weight row blends the handles' transforms, and the blend
is projected onto the nearest rigid motion (polar decomposition of its linear part, keeping
where the blend takes the piece's centroid).  Each such piece becomes one extra handle with
weight 1 on all its vertices, so the output is still exactly an LBS rig (points = rig layer).

Inside a piece, :func:`tie_short_edges` gives the two ends of a near-degenerate edge (far
shorter than the mesh's typical edge: a sliver at a fingertip of a low-poly mesh) one weight
row, so the rig cannot tear them apart.

Piece strain (what this removes) is :func:`piece_strain`: per welded piece, the RMS relative
change of its edge lengths against the rest.

All functions are numpy; lengths in the mesh's own units (ratios are unit-free).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

__all__ = ["welded_pieces", "tie_short_edges", "PiecePlan", "plan_pieces", "rigid_blend", "apply_plan",
           "piece_strain"]

#: :func:`tie_short_edges`: an edge shorter than this times the mesh's median edge length ties its ends.
TIE_EDGE = 0.02


def welded_pieces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) int64 welded-piece label per vertex, ``0 .. n-1`` in order of each piece's lowest vertex.

    vertices (V, 3), faces (F, 3) int.  Vertices at bit-identical positions are one vertex;
    an unreferenced vertex is a piece of its own.
    """
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64) + 0.0)  # -0.0 == 0.0
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    if f.size and (f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v)):
        raise ValueError("faces must be (F, 3) indices into vertices")
    n = len(v)
    _, rep = np.unique(v.view([("", v.dtype)] * 3).ravel(), return_inverse=True)
    rep = rep.ravel().astype(np.int64)
    m = int(rep.max()) + 1 if n else 0
    fr = rep[f] if f.size else np.zeros((0, 3), np.int64)
    g = sp.csr_matrix((np.ones(2 * len(fr), np.int8), (np.r_[fr[:, 0], fr[:, 1]], np.r_[fr[:, 1], fr[:, 2]])),
                      shape=(m, m))
    _, lab = connected_components(g, directed=False)
    lab = lab[rep].astype(np.int64)
    first = np.full(lab.max() + 1 if n else 0, n, dtype=np.int64)
    np.minimum.at(first, lab, np.arange(n))
    order = np.argsort(first, kind="stable")
    remap = np.empty_like(order)
    remap[order] = np.arange(len(order))
    return remap[lab]


@dataclass
class PiecePlan:
    """Which welded pieces move rigidly, and with what blend.

    labels : (V,) welded piece of each vertex.
    rigid : (R,) labels of the rigid pieces.
    mean_weights : (R, H) each rigid piece's mean weight row (rows sum to 1).
    centroids : (R, 3) rest centroid of each rigid piece.
    dominance : (n_pieces,) share of each piece's weight held by its main part.
    size_ratio : (n_pieces,) piece extent / its main part's extent.
    """

    labels: np.ndarray
    rigid: np.ndarray
    mean_weights: np.ndarray
    centroids: np.ndarray
    dominance: np.ndarray
    size_ratio: np.ndarray

    @property
    def rigid_vertices(self) -> np.ndarray:
        """(V,) bool: vertices of the rigid pieces."""
        return np.isin(self.labels, self.rigid)


def tie_short_edges(vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray,
                    ratio: float = TIE_EDGE) -> np.ndarray:
    """Weights (V, H) with the vertices joined by short edges sharing one row: their mean.

    vertices (V, 3), faces (F, 3), weights (V, H) dense.  Vertices joined through edges shorter
    than ``ratio`` × the median edge length (of the edges longer than 0) form groups; every
    vertex of a group of two or more whose bounding box is itself that short (its diagonal
    under ``ratio`` × the median: one point at the mesh's resolution) gets the group's mean
    weight row; every other row is returned as it is (the same bits), so a long chain of short
    edges (a densely tessellated strap across a joint) is left to bend.  Weights lifted from a
    coarser mesh by closest points can give such one-point groups different parts (two fingers
    touching at a low-poly fingertip), and LBS then pulls the edge 100× its length (4.5 cm from
    0.25 mm on a 1.3 m character).  Raises ValueError when the shapes do not match.
    """
    vertices, faces, w = np.asarray(vertices, np.float64), np.asarray(faces, np.int64), np.asarray(weights)
    if w.ndim != 2 or len(w) != len(vertices):
        raise ValueError(f"weights must be ({len(vertices)}, H), got {w.shape}")
    if faces.size == 0:
        return w
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    length = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    positive = length[length > 0]
    if positive.size == 0:
        return w
    limit = ratio * float(np.median(positive))
    short = e[length < limit]
    if short.size == 0:
        return w
    n = len(vertices)
    graph = sp.coo_matrix((np.ones(len(short)), (short[:, 0], short[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    size = np.bincount(label)
    lo = np.full((len(size), 3), np.inf)
    hi = np.full((len(size), 3), -np.inf)
    np.minimum.at(lo, label, vertices)
    np.maximum.at(hi, label, vertices)
    small = np.linalg.norm(hi - lo, axis=1) < limit
    tied = np.flatnonzero((size[label] > 1) & small[label])
    if tied.size == 0:
        return w
    out = w.copy()
    groups, inverse = np.unique(label[tied], return_inverse=True)
    sums = np.zeros((len(groups), w.shape[1]), dtype=np.float64)
    np.add.at(sums, inverse, w[tied])
    out[tied] = (sums / size[groups][:, None])[inverse]
    return out


def _diag(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(0) - points.min(0))) if len(points) else 0.0


def plan_pieces(vertices: np.ndarray, faces: np.ndarray, weights, parts: int, *,
                dominance: float = 0.6, size: float = 0.5, max_share: float = 0.5,
                build_size: float = 0.5) -> PiecePlan:
    """Decide which welded pieces of a skinned mesh move rigidly.

    vertices (V, 3) rest; faces (F, 3); weights (V, H) dense or sparse, rows sum to 1; handle h
    belongs to part ``h % parts`` (the hierarchy's handles list every level's P parts in turn).

    A mesh with a body piece (one holding more than ``max_share`` of the vertices) keeps the
    body bending at its joints, and each other piece is rigid when its main part holds at least
    ``dominance`` of its weight, or its bounding-box diagonal is at most ``size`` × that of all
    vertices whose main part is the same (an eye, a bolt, a plate).  A mesh with no body piece
    is a build of pieces (a robot, an armour set): each piece is rigid unless its diagonal
    exceeds ``build_size`` × the mesh's height (a cable, a long cloth).  A mesh of one piece is
    left alone.
    """
    v = np.asarray(vertices, dtype=np.float64)
    w = weights.toarray() if sp.issparse(weights) else np.asarray(weights, dtype=np.float64)
    if w.shape[0] != len(v):
        raise ValueError(f"weights must have one row per vertex ({len(v)}), got {w.shape}")
    if parts < 1 or w.shape[1] % parts:
        raise ValueError(f"weights have {w.shape[1]} handles, not a multiple of parts = {parts}")
    labels = welded_pieces(v, faces)
    n = int(labels.max()) + 1 if len(v) else 0
    part_w = w.reshape(len(v), -1, parts).sum(1)  # (V, P)
    main_v = part_w.argmax(1)
    piece_mass = np.zeros((n, parts))
    np.add.at(piece_mass, labels, part_w)
    counts = np.bincount(labels, minlength=n)
    dom = piece_mass.max(1) / np.maximum(piece_mass.sum(1), 1e-12)
    main_p = piece_mass.argmax(1)
    part_diag = np.array([_diag(v[main_v == j]) for j in range(parts)])
    order = np.argsort(labels, kind="stable")
    bounds = np.r_[0, np.cumsum(counts)]
    piece_diag = np.array([_diag(v[order[bounds[i]:bounds[i + 1]]]) for i in range(n)])
    ratio = piece_diag / np.maximum(part_diag[main_p], 1e-12)
    body = counts > max_share * len(v)
    if body.any():
        rigid = ((dom >= dominance) | (ratio <= size)) & ~body
    else:
        height = float(np.ptp(v[:, 1])) if len(v) else 0.0
        rigid = piece_diag <= build_size * max(height, 1e-12)
    if n <= 1:
        rigid[:] = False
    ids = np.flatnonzero(rigid)
    sums = np.zeros((n, w.shape[1]))
    np.add.at(sums, labels, w)
    mean_w = sums[ids] / counts[ids, None]
    mean_w /= np.maximum(mean_w.sum(1, keepdims=True), 1e-12)
    cent = np.zeros((n, 3))
    np.add.at(cent, labels, v)
    cent = cent[ids] / counts[ids, None]
    return PiecePlan(labels, ids, mean_w, cent, dom, ratio)


def rigid_blend(transforms: np.ndarray, mean_weights: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """One rigid transform per piece and frame: the weight-blended transform made rigid.

    transforms (T, H, 4, 4) column-vector handle transforms; mean_weights (R, H); centroids (R, 3).
    The blend ``M = Σ_h w_h M_h`` keeps where it takes the centroid, ``c' = M c``; its linear
    part is replaced by the nearest rotation (polar decomposition, det +1).  Returns (T, R, 4, 4).
    """
    m = np.einsum("rh,thij->trij", np.asarray(mean_weights, np.float64), np.asarray(transforms, np.float64))
    a = m[..., :3, :3]
    u, _, vt = np.linalg.svd(a)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    rot = u @ vt
    c = np.asarray(centroids, np.float64)
    moved = np.einsum("trij,rj->tri", a, c) + m[..., :3, 3]
    out = np.zeros_like(m)
    out[..., :3, :3] = rot
    out[..., :3, 3] = moved - np.einsum("trij,rj->tri", rot, c)
    out[..., 3, 3] = 1.0
    return out


def apply_plan(weights, transforms: np.ndarray, plan: PiecePlan):
    """The rig with one extra handle per rigid piece.

    weights (V, H) dense or CSR, transforms (T, H, 4, 4) → (weights (V, H + R) CSR, transforms
    (T, H + R, 4, 4)); a rigid piece's vertices get weight 1 on its handle and 0 elsewhere.
    """
    w = sp.csr_matrix(weights, dtype=np.float64)
    r = len(plan.rigid)
    if r == 0:
        return w, np.asarray(transforms)
    v, h = w.shape
    extra = rigid_blend(transforms, plan.mean_weights, plan.centroids)
    handle_of = np.full(int(plan.labels.max()) + 1, -1, dtype=np.int64)
    handle_of[plan.rigid] = h + np.arange(r)
    hv = handle_of[plan.labels]
    keep = hv < 0
    w = sp.diags(keep.astype(np.float64)) @ w
    rows = np.flatnonzero(~keep)
    one = sp.csr_matrix((np.ones(len(rows)), (rows, hv[rows])), shape=(v, h + r))
    w = sp.hstack([w, sp.csr_matrix((v, r))], format="csr") + one
    w.eliminate_zeros()
    w.sort_indices()
    return w, np.concatenate([np.asarray(transforms, np.float64), extra], axis=1)


def piece_strain(rest: np.ndarray, frames: np.ndarray, faces: np.ndarray, labels: np.ndarray | None = None):
    """Per welded piece, the RMS relative change of its edge lengths against the rest, averaged over frames.

    rest (V, 3), frames (T, V, 3), faces (F, 3); labels (V,) as :func:`welded_pieces` (computed
    when None).  Returns (n_pieces,) float64; 0 for a piece that moves rigidly (or has no edge).
    """
    rest = np.asarray(rest, np.float64)
    frames = np.asarray(frames, np.float64)
    f = np.asarray(faces, np.int64)
    if labels is None:
        labels = welded_pieces(rest, f)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    l0 = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    ok = l0 > 0
    e, l0 = e[ok], l0[ok]
    lt = np.linalg.norm(frames[:, e[:, 0]] - frames[:, e[:, 1]], axis=2)  # (T, E)
    rel2 = ((lt - l0) / l0) ** 2
    n = int(labels.max()) + 1 if len(labels) else 0
    pe = labels[e[:, 0]]
    cnt = np.bincount(pe, minlength=n)
    out = np.zeros(n)
    for t in range(len(frames)):
        out += np.sqrt(np.bincount(pe, weights=rel2[t], minlength=n) / np.maximum(cnt, 1))
    return out / max(len(frames), 1)
