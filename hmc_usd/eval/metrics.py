"""Quality metrics (numpy): PMD and temporal jitter.

PMD (point-wise mesh Euclidean distance, the paper's Table 1 metric) is the
mean over target vertices (and frames) of ``‖pred − gt‖₂`` with the target
normalised to unit height.  Tables report it ×10⁻².  Here the normalisation
divides the distance by the target's height (the Y extent of its
ground-truth rest mesh), which is the same thing as scaling both meshes to
unit height first.

Jitter is the mean norm of the second time difference of the vertex
positions, ``‖p(t+1) − 2 p(t) + p(t−1)‖₂``; :func:`jitter_ratio` compares a
prediction's jitter to the ground truth's (1 = as smooth as the truth).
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
