"""Skinning maths (numpy): top-k influences and linear blend skinning with rigid part transforms.

* Top-k: :func:`top_k_order` selects the ``k`` largest weights of every vertex (the one
  selection); :func:`top_k_influences` gives them as the (V, K) index / weight pairs a layer
  authors, :func:`top_k_rows` as a renormalised sparse (V, P) matrix, and
  :func:`influence_matrix` turns index / weight pairs back into that matrix.
  :data:`DEFAULT_TOP_K` is the number of influences the API and CLI keep.
* LBS: ``v'_i = Σ_j w_ij (M_j v_i)`` with ``M_j`` the rest → posed 4×4 transform of
  part j (column-vector convention).  Equivalent to the paper's eq. 5 form
  ``Σ_j w_ij (R_j (v_i − c_j) + c_j + t_j)``.  :class:`Skinning` builds the product once
  for many frames; :func:`lbs` is the one-call form.  (The differentiable torch LBS of the
  network is :func:`hmc_usd.model.lbs.lbs`.)
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

#: Vertex rows per block of the skinning product (keeps each block's result in cache).
BLOCK_ROWS = 2048

#: Influences kept per vertex when a result is written (``hmc-usd retarget --top-k``, ``Result.write``).
DEFAULT_TOP_K = 8


# --------------------------------------------------------------------------- top-k influences


def _weights_2d(weights) -> np.ndarray:
    w = np.asarray(weights.toarray() if sp.issparse(weights) else weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] == 0:
        raise ValueError(f"weights must be (V, P) with P >= 1, got {w.shape}")
    return w


def top_k_order(weights, k: int) -> np.ndarray:
    """The ``k`` largest weights of every vertex: their part indices, (V, K) int64, K = min(k, P).

    Sorted by decreasing weight; equal weights keep part order (lower index first), so the
    selection is deterministic.
    """
    w = _weights_2d(weights)
    if int(k) < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    return np.argsort(-w, axis=1, kind="stable")[:, : min(int(k), w.shape[1])]


def top_k_influences(weights, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep the ``k`` largest part weights of every vertex and renormalise them (what a layer authors).

    Parameters
    ----------
    weights : (V, P) float
        Non-negative part weights, rows with a positive sum.
    k : int
        Influences kept per vertex; clipped to P.

    Returns
    -------
    indices : (V, K) int32
        Part indices sorted by decreasing weight (ties: lower index first);
        slots whose weight is 0 hold index 0.
    kept : (V, K) float32
        Weights of those parts, each row summing to 1.
    truncated : (V,) float64
        Weight mass dropped per vertex, ``1 - sum(top-k) / sum(all)``.

    Raises
    ------
    ValueError
        A vertex whose kept weights sum to 0 (it has no positive weight).
    """
    w = _weights_2d(weights)
    order = top_k_order(w, k)
    kept = np.take_along_axis(w, order, axis=1)
    total = w.sum(axis=1)
    kept_sum = kept.sum(axis=1)
    if np.any(kept_sum <= 0.0):
        bad = int(np.argmax(kept_sum <= 0.0))
        raise ValueError(f"vertex {bad} has no positive weight (its part weights sum to 0)")
    truncated = np.clip(1.0 - kept_sum / total, 0.0, 1.0)
    kept = kept / kept_sum[:, None]
    indices = np.where(kept > 0.0, order, 0).astype(np.int32)
    return indices, kept.astype(np.float32), truncated


def top_k_rows(weights, k: int) -> sp.csr_matrix:
    """Keep the ``k`` largest weights of every row of ``weights`` (V, P), renormalised: CSR (V, P) float64.

    Negative weights count as 0; a row with nothing positive among its kept weights gets
    ``1 / K`` on each of them.  Row entries are stored in :func:`top_k_order`'s order.
    """
    w = _weights_2d(weights)
    order = top_k_order(w, k)
    v_count, k = order.shape
    vals = np.take_along_axis(w, order, axis=1).clip(min=0.0)
    s = vals.sum(axis=1, keepdims=True)
    vals = np.where(s > 0, vals / np.where(s > 0, s, 1.0), 1.0 / k)
    return sp.csr_matrix((vals.ravel(), order.ravel(), np.arange(0, v_count * k + 1, k)), shape=w.shape)


def influence_matrix(indices: np.ndarray, weights: np.ndarray, p_count: int) -> sp.csr_matrix:
    """Index / weight pairs (V, K) (e.g. :func:`top_k_influences`) → the (V, P) float64 CSR weights they mean.

    Repeated indices of a vertex add up (the zero-weight slots that hold index 0).
    """
    indices = np.asarray(indices)
    v_count, k = indices.shape
    return sp.csr_matrix(
        (np.asarray(weights).ravel().astype(np.float64), (np.repeat(np.arange(v_count), k), indices.ravel())),
        shape=(v_count, int(p_count)),
    )


# --------------------------------------------------------------------------- linear blend skinning


class Skinning:
    """LBS of fixed rest vertices and weights, applied to any number of frames.

    LBS is linear in the transforms: ``v'_ia = Σ_jb S[i, 4j+b] M_jab`` with the
    sparse ``S[i, 4j + b] = w_ij · [v_i, 1]_b`` (V, 4P), built once; a chunk of
    Tc frames is then one sparse × dense product ``S @ (4P, 3·Tc)`` — a few
    times faster than blending the matrices frame by frame.

    Parameters
    ----------
    rest_vertices : (V, 3) float
    weights : (V, P) float array or scipy sparse matrix
        Rows should sum to 1 (not enforced).
    """

    def __init__(self, rest_vertices, weights):
        v = np.asarray(rest_vertices, dtype=np.float64)
        w = sp.csr_matrix(weights, dtype=np.float64)
        if w.shape[0] != len(v):
            raise ValueError(f"weights must be (V, P) with V = {len(v)}, got {w.shape}")
        self.weights = w
        v_count, p_count = w.shape
        rows = np.repeat(np.arange(v_count), np.diff(w.indptr))
        vh = np.concatenate([v, np.ones((v_count, 1))], axis=1)
        data = (w.data[:, None] * vh[rows]).ravel()
        cols = (w.indices[:, None].astype(np.int64) * 4 + np.arange(4)).ravel()
        self.matrix = sp.csr_matrix((data, cols, w.indptr.astype(np.int64) * 4), shape=(v_count, 4 * p_count))

    @property
    def shape(self) -> tuple:
        """(V, P)."""
        return self.weights.shape

    def __call__(self, transforms: np.ndarray) -> np.ndarray:
        """Skin with ``transforms`` (T, P, 4, 4): returns (T, V, 3) float64."""
        m = np.asarray(transforms, dtype=np.float64)
        if m.ndim != 4 or m.shape[2:] != (4, 4):
            raise ValueError(f"transforms must be (T, P, 4, 4), got {m.shape}")
        t_count, p_count = m.shape[:2]
        v_count = self.shape[0]
        if self.shape[1] != p_count:
            raise ValueError(f"weights must be (V, P) = ({v_count}, {p_count}), got {self.shape}")
        # (Tc, P, 3, 4) → (P, 4, Tc, 3) → (4P, 3Tc): column t·3 + a holds M_t[:, a, :]ᵀ.
        rhs = np.ascontiguousarray(m[:, :, :3, :].transpose(1, 3, 0, 2)).reshape(4 * p_count, 3 * t_count)
        s = self.matrix
        out = np.empty((t_count, v_count, 3))
        for r0 in range(0, v_count, BLOCK_ROWS):
            r1 = min(r0 + BLOCK_ROWS, v_count)
            p0, p1 = s.indptr[r0], s.indptr[r1]
            block = sp.csr_matrix((s.data[p0:p1], s.indices[p0:p1], s.indptr[r0:r1 + 1] - p0),
                                  shape=(r1 - r0, s.shape[1]), copy=False)
            out[:, r0:r1] = (block @ rhs).reshape(r1 - r0, t_count, 3).transpose(1, 0, 2)
        return out


def lbs(rest_vertices: np.ndarray, weights, transforms: np.ndarray) -> np.ndarray:
    """Skin rest vertices with per-part transforms.

    Parameters
    ----------
    rest_vertices : (V, 3) float
    weights : (V, P) float array or scipy sparse matrix
        Rows should sum to 1 (not enforced).
    transforms : (T, P, 4, 4) or (P, 4, 4) float
        Rest → posed transform of each part.

    Returns
    -------
    posed : (T, V, 3) float64, or (V, 3) when ``transforms`` is (P, 4, 4).
    """
    m = np.asarray(transforms, dtype=np.float64)
    single = m.ndim == 3
    if m.ndim not in (3, 4) or m.shape[-2:] != (4, 4):
        raise ValueError(f"transforms must be (T, P, 4, 4), got {m.shape}")
    v = np.asarray(rest_vertices, dtype=np.float64)
    if weights.shape != (len(v), m.shape[-3]):
        raise ValueError(f"weights must be (V, P) = ({len(v)}, {m.shape[-3]}), got {weights.shape}")
    out = Skinning(v, weights)(m[None] if single else m)
    return out[0] if single else out


def lbs_naive(rest_vertices: np.ndarray, weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """Slow reference for :func:`lbs`: a loop over frames, vertices and parts."""
    v = np.asarray(rest_vertices, dtype=np.float64)
    w = np.asarray(weights.todense() if sp.issparse(weights) else weights, dtype=np.float64)
    m = np.asarray(transforms, dtype=np.float64)
    out = np.zeros((m.shape[0], len(v), 3))
    for t in range(m.shape[0]):
        for i in range(len(v)):
            for j in range(m.shape[1]):
                if w[i, j] != 0.0:
                    out[t, i] += w[i, j] * (m[t, j, :3, :3] @ v[i] + m[t, j, :3, 3])
    return out
