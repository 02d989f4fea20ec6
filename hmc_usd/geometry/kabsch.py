"""Weighted Kabsch: the best rigid transform between two weighted point sets.

Minimises ``Σ_i w_i ‖R src_i + t − dst_i‖²`` over rotations ``R`` (det = +1,
never a reflection) and translations ``t``; batched over any leading axes so
one call fits every part of every frame.

:func:`rotation_from_covariance` is the SVD step alone, for callers that
assemble the weighted cross-covariances themselves (e.g. with a sparse
matrix product, see :mod:`hmc_usd.methods.nn_transfer`).
"""

from __future__ import annotations

import numpy as np


def rotation_from_covariance(covariance: np.ndarray) -> np.ndarray:
    """Rotation maximising ``trace(R H)`` for cross-covariances ``H = Σ w (src−c_s)(dst−c_d)ᵀ``.

    Parameters
    ----------
    covariance : (..., 3, 3) float
        ``H[a, b] = Σ_i w_i (src_i − c_src)[a] (dst_i − c_dst)[b]``.

    Returns
    -------
    R : (..., 3, 3) float64
        Proper rotations (det = +1).  ``H = 0`` (no weight) gives the identity.
    """
    h = np.asarray(covariance, dtype=np.float64)
    if h.shape[-2:] != (3, 3):
        raise ValueError(f"covariance must have shape (..., 3, 3), got {h.shape}")
    u, _, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, -1, -2)
    ut = np.swapaxes(u, -1, -2)
    # Reflection fix: flip the axis of the smallest singular value when V Uᵀ is improper.
    d = np.where(np.linalg.det(v @ ut) < 0.0, -1.0, 1.0)
    v = v.copy()
    v[..., :, 2] *= d[..., None]
    return v @ ut


def weighted_kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None):
    """Best rigid ``(R, t)`` with ``R src + t ≈ dst`` in the weighted least-squares sense.

    Parameters
    ----------
    src, dst : (..., N, 3) float
        Corresponding points (leading axes broadcast together).
    weights : (..., N) float, optional
        Non-negative weights; ``None`` means all ones.  A batch entry whose
        weights sum to 0 gets the identity.

    Returns
    -------
    R : (..., 3, 3) float64
        Rotations, det = +1.
    t : (..., 3) float64
        Translations.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape[-1] != 3 or dst.shape[-1] != 3 or src.ndim < 2 or dst.ndim < 2:
        raise ValueError(f"src and dst must have shape (..., N, 3), got {src.shape} and {dst.shape}")
    if src.shape[-2] != dst.shape[-2]:
        raise ValueError(f"src and dst must have the same N, got {src.shape} and {dst.shape}")
    if weights is None:
        w = np.ones(src.shape[-2])
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape[-1:] != src.shape[-2:-1]:
            raise ValueError(f"weights must have shape (..., {src.shape[-2]}), got {w.shape}")
        if np.any(w < 0):
            raise ValueError("weights must be non-negative")
    total = w.sum(axis=-1)
    # Guarded division: zero total weight → zero centroid and H = 0 → identity.
    safe = np.where(total > 0, total, 1.0)[..., None]
    c_src = np.einsum("...n,...na->...a", w, src) / safe
    c_dst = np.einsum("...n,...na->...a", w, dst) / safe
    h = np.einsum("...n,...na,...nb->...ab", w, src - c_src[..., None, :], dst - c_dst[..., None, :])
    r = rotation_from_covariance(h)
    t = c_dst - np.einsum("...ab,...b->...a", r, c_src)
    return r, t


def kabsch_naive(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None):
    """Slow reference for :func:`weighted_kabsch`: one plain SVD per batch entry (same shapes)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(src.shape[-2]) if weights is None else np.asarray(weights, dtype=np.float64)
    batch = np.broadcast_shapes(src.shape[:-2], dst.shape[:-2], w.shape[:-1])
    src = np.broadcast_to(src, batch + src.shape[-2:])
    dst = np.broadcast_to(dst, batch + dst.shape[-2:])
    w = np.broadcast_to(w, batch + w.shape[-1:])
    r_out = np.empty(batch + (3, 3))
    t_out = np.empty(batch + (3,))
    for idx in np.ndindex(*batch):
        x, y, wi = src[idx], dst[idx], w[idx]
        if wi.sum() <= 0:
            r_out[idx], t_out[idx] = np.eye(3), np.zeros(3)
            continue
        cx = (wi[:, None] * x).sum(0) / wi.sum()
        cy = (wi[:, None] * y).sum(0) / wi.sum()
        h = np.zeros((3, 3))
        for i in range(len(x)):
            h += wi[i] * np.outer(x[i] - cx, y[i] - cy)
        u, _, vt = np.linalg.svd(h)
        d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
        r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
        r_out[idx], t_out[idx] = r, cy - r @ cx
    return r_out, t_out


def rigid_to_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Pack ``(..., 3, 3)`` rotations and ``(..., 3)`` translations into ``(..., 4, 4)`` float64 (column-vector)."""
    r = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    if r.shape[-2:] != (3, 3) or t.shape[-1:] != (3,):
        raise ValueError(f"need (..., 3, 3) rotations and (..., 3) translations, got {r.shape} and {t.shape}")
    batch = np.broadcast_shapes(r.shape[:-2], t.shape[:-1])
    m = np.zeros(batch + (4, 4))
    m[..., :3, :3] = r
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m
