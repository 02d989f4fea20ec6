"""Gf / Vt matrices ↔ numpy, the one place the row-vector ↔ column-vector transpose happens.

Gf matrices are row-vector (``p' = p @ M``); every numpy matrix in hmc_usd is
column-vector (``p' = M[:3, :3] @ p + M[:3, 3]``, :mod:`hmc_usd.structures`), so each
conversion is a transpose of the last two axes.  pxr is imported only by the
functions that build Gf / Vt values.
"""

from __future__ import annotations

import numpy as np


def gf_to_np(matrix) -> np.ndarray:
    """Gf.Matrix4d (row-vector) → (4, 4) float64 column-vector matrix."""
    return np.array(matrix, dtype=np.float64).reshape(4, 4).T


def gf_array_to_np(matrices) -> np.ndarray:
    """Vt.Matrix4dArray, a sequence of Gf.Matrix4d, or one of them → (N, 4, 4) float64 column-vector matrices."""
    m = np.array(matrices, dtype=np.float64).reshape(-1, 4, 4)
    return np.ascontiguousarray(m.transpose(0, 2, 1))


def gf_rows(m: np.ndarray) -> np.ndarray:
    """Column-vector matrices (..., 4, 4) → the same in Gf's row-vector layout (float64, contiguous)."""
    return np.ascontiguousarray(np.swapaxes(np.asarray(m, dtype=np.float64), -1, -2))


def np_to_gf(m: np.ndarray):
    """(4, 4) column-vector matrix → Gf.Matrix4d."""
    from pxr import Gf

    return Gf.Matrix4d(*gf_rows(m).ravel().tolist())


def np_to_gf_array(m: np.ndarray):
    """(N, 4, 4) column-vector matrices → Vt.Matrix4dArray."""
    from pxr import Vt

    return Vt.Matrix4dArray.FromNumpy(gf_rows(m))
