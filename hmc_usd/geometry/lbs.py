"""Linear blend skinning with rigid part transforms (numpy).

``v'_i = Σ_j w_ij (M_j v_i)`` with ``M_j`` the rest → posed 4×4 transform of
part j (column-vector convention).  Equivalent to the paper's eq. 5 form
``Σ_j w_ij (R_j (v_i − c_j) + c_j + t_j)``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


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
    v = np.asarray(rest_vertices, dtype=np.float64)
    m = np.asarray(transforms, dtype=np.float64)
    single = m.ndim == 3
    if single:
        m = m[None]
    if m.ndim != 4 or m.shape[2:] != (4, 4):
        raise ValueError(f"transforms must be (T, P, 4, 4), got {m.shape}")
    t_count, p_count = m.shape[:2]
    if weights.shape != (len(v), p_count):
        raise ValueError(f"weights must be (V, P) = ({len(v)}, {p_count}), got {weights.shape}")
    w = weights.tocsr() if sp.issparse(weights) else np.asarray(weights, dtype=np.float64)
    # Blend the 3×4 matrices per vertex, then apply: (V, P) @ (P, 12) per frame.
    out = np.empty((t_count, len(v), 3))
    for t in range(t_count):
        blended = (w @ m[t, :, :3, :].reshape(p_count, 12)).reshape(len(v), 3, 4)
        out[t] = np.einsum("vab,vb->va", blended[:, :, :3], v) + blended[:, :, 3]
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
