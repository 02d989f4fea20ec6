"""Quality metrics (numpy): PMD, temporal jitter, piece strain, arm-bone direction error.

PMD (point-wise mesh Euclidean distance, the paper's Table 1 metric) is the
mean over target vertices (and frames) of ``‖pred − gt‖₂`` with the target
normalised to unit height.  Tables report it ×10⁻².  Here the normalisation
divides the distance by the target's height (the Y extent of its
ground-truth rest mesh), which is the same thing as scaling both meshes to
unit height first.

Jitter is the mean norm of the second time difference of the vertex
positions, ``‖p(t+1) − 2 p(t) + p(t−1)‖₂``; :func:`jitter_ratio` compares a
prediction's jitter to the ground truth's (1 = as smooth as the truth).

Piece strain (:func:`piece_strains`): per connected piece of the target (coincident vertices
welded first), the RMS relative change of its edge lengths against the rest, averaged over
frames; summarised over pieces by the mean and the 95th percentile.  A rigid piece moved
rigidly has 0 (the ground truth of a rigid multi-piece character).

Arm-bone direction error (:func:`arm_direction_errors`): the angle between the source's and the
result's upper-arm directions (shoulder → elbow), each through its own joints; the result's
joints regressed from its vertices with a fixed per-character regressor
(:mod:`hmc_usd.data.joint_regressor`); summarised by the median and the 95th percentile over
frames and both arms.
"""

from __future__ import annotations

import numpy as np


def _as_points(a, name: str) -> np.ndarray:
    """Coerce to (T, V, 3) float64 (a single (V, 3) mesh becomes T = 1)."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (T, V, 3) or (V, 3), got {np.shape(a)}")
    return arr


def mesh_height(rest_vertices) -> float:
    """Height of a mesh: the Y extent (canonical frame is Y-up) of ``(V, 3)`` vertices.

    Falls back to the largest extent for a mesh that is flat along Y, as
    :class:`hmc_usd.geometry.normalize.Normalization` does.
    """
    v = np.asarray(rest_vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0:
        raise ValueError("cannot measure the height of an empty mesh")
    extent = v.max(axis=0) - v.min(axis=0)
    h = float(extent[1])
    if not h > 1e-12 * max(1.0, float(np.abs(v).max())):
        h = float(extent.max())
    if not np.isfinite(h) or h <= 0:
        raise ValueError("mesh has zero extent; cannot normalise by its height")
    return h


def vertex_errors(pred, gt, height: float | None = None) -> np.ndarray:
    """Per-frame, per-vertex distance ``‖pred − gt‖₂ / height``.

    Parameters
    ----------
    pred, gt : (T, V, 3) or (V, 3) float
        Same shape; canonical frame (any unit, as long as both agree).
    height : float, optional
        The target's height in the same unit; default: the height of ``gt``'s
        first frame (pass the ground-truth *rest* height when you have it).

    Returns
    -------
    (T, V) float64
    """
    p = _as_points(pred, "pred")
    g = _as_points(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(
            f"pred and gt shapes differ: {p.shape} vs {g.shape} "
            f"({p.shape[1]} vs {g.shape[1]} vertices, {p.shape[0]} vs {g.shape[0]} frames)"
        )
    if p.shape[1] == 0:
        raise ValueError("pred and gt have no vertices")
    h = _height_or_default(height, g)
    return np.linalg.norm(p - g, axis=-1) / h


def _height_or_default(h, g) -> float:
    if h is None:
        return mesh_height(g[0])
    h = float(h)
    if not np.isfinite(h) or h <= 0:
        raise ValueError(f"height must be a positive number, got {h}")
    return h


def pmd(pred, gt, height: float | None = None) -> float:
    """Point-wise mesh distance, normalised by the target's height.

    Parameters
    ----------
    pred, gt : (T, V, 3) or (V, 3) float
        Predicted and ground-truth vertices, same shape and vertex order.
    height : float, optional
        Target height (ground-truth rest mesh's Y extent); default: from ``gt``'s first frame.

    Returns
    -------
    float
        Mean over frames and vertices of ``‖pred − gt‖₂ / height`` (multiply by 100 for tables).

    Raises
    ------
    ValueError
        On mismatched shapes (vertex or frame counts) or a non-positive height.
    """
    return float(vertex_errors(pred, gt, height).mean())


def jitter(points) -> float:
    """Mean second time difference norm of ``(T, V, 3)`` points (0 for T < 3).

    Units are those of ``points`` per frame²; divide by a height to compare characters.
    """
    p = _as_points(points, "points")
    if p.shape[0] < 3:
        return 0.0
    acc = p[2:] - 2.0 * p[1:-1] + p[:-2]
    return float(np.linalg.norm(acc, axis=-1).mean())


def jitter_ratio(pred, gt) -> float:
    """``jitter(pred) / jitter(gt)``; NaN when the ground truth does not move at all.

    Both must have the same shape (same frames and vertices).
    """
    p = _as_points(pred, "pred")
    g = _as_points(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred and gt shapes differ: {p.shape} vs {g.shape}")
    jg = jitter(g)
    if jg <= 0.0:
        return float("nan")
    return jitter(p) / jg


# ---------------------------------------------------------------- piece strain


def weld_pieces(rest, faces, tol: float | None = None) -> np.ndarray:
    """(V,) int64 connected-piece label of every vertex after welding coincident vertices.

    Vertices whose rest positions agree to ``tol`` (default ``1e-6`` × the mesh height) are one
    vertex (split normals / UV seams / flat-shaded facets as glTF writes them); pieces are the
    connected components of the welded faces.  A vertex in no face is its own piece.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(rest, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if tol is None:
        tol = 1e-6 * mesh_height(v)
    if not tol > 0:
        raise ValueError(f"weld tolerance must be positive, got {tol}")
    _, weld = np.unique(np.round(v / tol).astype(np.int64), axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    n = int(weld.max()) + 1
    wf = weld[f]
    rows = np.concatenate([wf[:, 0], wf[:, 1]])
    cols = np.concatenate([wf[:, 1], wf[:, 2]])
    g = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, label = connected_components(g, directed=False)
    return label[weld].astype(np.int64)


def _unique_edges(faces) -> np.ndarray:
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def _strain_edges(rest, faces, tol: float | None = None) -> tuple:
    """``(label (V,), edges (E, 2), rest lengths (E,))``: :func:`weld_pieces` and the unique edges of
    non-zero rest length, the ones :func:`piece_strains` measures."""
    v = np.asarray(rest, np.float64)
    label = weld_pieces(v, faces, tol)
    e = _unique_edges(faces)
    l0 = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    keep = l0 > 1e-12 * max(1.0, float(np.abs(v).max()))
    return label, e[keep], l0[keep]


def strained_pieces(rest, faces, tol: float | None = None) -> tuple:
    """``(label (V,), pieces (P,))``: every vertex's welded piece and the pieces :func:`piece_strains`
    lists, in its order (those with an edge of non-zero rest length)."""
    label, e, _ = _strain_edges(rest, faces, tol)
    return label, np.unique(label[e[:, 0]])


def piece_strains(points, rest, faces, tol: float | None = None) -> np.ndarray:
    """Per welded piece: the RMS relative change of its edge lengths against the rest, averaged over frames.

    Parameters
    ----------
    points : (T, V, 3) posed vertices (a result or a ground truth); rest : (V, 3); faces : (F, 3)
    tol : welding tolerance (:func:`weld_pieces`)

    Returns
    -------
    (P,) float64, one value per piece that has an edge of non-zero rest length (a fraction:
    0.01 = 1 % strain); pieces in label order.  A rigidly moving piece has 0.
    """
    p = _as_points(points, "points")
    v = np.asarray(rest, np.float64)
    if p.shape[1:] != v.shape:
        raise ValueError(f"points {p.shape} do not match the rest {v.shape}")
    label, e, l0 = _strain_edges(v, faces, tol)
    if len(e) == 0:
        return np.zeros(0)
    lt = np.linalg.norm(p[:, e[:, 0]] - p[:, e[:, 1]], axis=-1)  # (T, E)
    rel2 = ((lt - l0) / l0) ** 2
    piece = label[e[:, 0]]
    uniq, inv = np.unique(piece, return_inverse=True)
    counts = np.bincount(inv, minlength=len(uniq))
    per = np.stack([np.bincount(inv, rel2[t], minlength=len(uniq)) for t in range(len(p))]) / counts  # (T, P)
    return np.sqrt(per).mean(0)


def piece_strain_naive(points, rest, faces, tol: float | None = None) -> np.ndarray:
    """Loop twin of :func:`piece_strains` (for tests)."""
    p = _as_points(points, "points")
    v = np.asarray(rest, np.float64)
    label = weld_pieces(v, faces, tol)
    out = []
    for piece in np.unique(label):
        edges = set()
        for tri in np.asarray(faces, np.int64).reshape(-1, 3):
            if label[tri[0]] != piece:
                continue
            for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
                edges.add((min(a, b), max(a, b)))
        edges = [(a, b) for a, b in sorted(edges) if np.linalg.norm(v[a] - v[b]) > 1e-12 * max(1.0, np.abs(v).max())]
        if not edges:
            continue
        per_frame = []
        for t in range(len(p)):
            rel = [(np.linalg.norm(p[t, a] - p[t, b]) - np.linalg.norm(v[a] - v[b])) / np.linalg.norm(v[a] - v[b])
                   for a, b in edges]
            per_frame.append(np.sqrt(np.mean(np.square(rel))))
        out.append(np.mean(per_frame))
    return np.asarray(out)


def strain_summary(strains) -> dict:
    """``{"mean", "p95"}`` of per-piece strains (NaN when there are none)."""
    s = np.asarray(strains, np.float64)
    if s.size == 0:
        return {"mean": float("nan"), "p95": float("nan")}
    return {"mean": float(s.mean()), "p95": float(np.percentile(s, 95))}


# ---------------------------------------------------------------- arm-bone direction


def regress_joints(points, index, weight) -> np.ndarray:
    """(T, V, 3) points → (T, N, 3) joints with a fixed regressor ``index``/``weight`` (N, K)."""
    p = _as_points(points, "points")
    index = np.asarray(index, np.int64)
    if index.size and (index.min() < 0 or index.max() >= p.shape[1]):
        raise ValueError(f"joint regressor indexes vertex {index.max()}, the points have {p.shape[1]}")
    return np.einsum("nk,tnkc->tnc", np.asarray(weight, np.float64), p[:, index])


def _arm_units(joints) -> np.ndarray:
    j = np.asarray(joints, np.float64)
    if j.ndim != 3 or j.shape[1:] != (4, 3):
        raise ValueError(f"arm joints must be (T, 4, 3) (L shoulder, L elbow, R shoulder, R elbow), got {j.shape}")
    u = j[:, [1, 3]] - j[:, [0, 2]]
    n = np.linalg.norm(u, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("an upper arm has zero length")
    return u / n


def arm_direction_errors(source_joints, result_joints) -> np.ndarray:
    """(T, 2) degrees: angle between the source's and the result's upper-arm directions (shoulder → elbow).

    Both (T, 4, 3): left shoulder, left elbow, right shoulder, right elbow (each character's own joints;
    a result's regressed with :func:`regress_joints`).
    """
    a, b = _arm_units(source_joints), _arm_units(result_joints)
    if a.shape != b.shape:
        raise ValueError(f"source joints {a.shape} and result joints {b.shape} differ")
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


def arm_direction_errors_naive(source_joints, result_joints) -> np.ndarray:
    """Loop twin of :func:`arm_direction_errors` (for tests)."""
    out = np.zeros((len(source_joints), 2))
    for t in range(len(source_joints)):
        for arm, (s, e) in enumerate(((0, 1), (2, 3))):
            u = np.subtract(source_joints[t][e], source_joints[t][s])
            w = np.subtract(result_joints[t][e], result_joints[t][s])
            c = np.dot(u, w) / (np.linalg.norm(u) * np.linalg.norm(w))
            out[t, arm] = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    return out


def angle_summary(angles) -> dict:
    """``{"median", "p95"}`` in degrees over all frames and arms."""
    a = np.asarray(angles, np.float64).ravel()
    if a.size == 0:
        return {"median": float("nan"), "p95": float("nan")}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95))}
