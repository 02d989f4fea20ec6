"""Unit-height normalisation of a character (SfPT's convention) and its inverse."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np



@dataclass(frozen=True)
class Normalization:
    """``p_norm = (p - center) / scale``: bounding-box centre at the origin, height (Y extent) 1.

    Attributes
    ----------
    center : (3,) float64
        Bounding-box centre of the rest vertices, in the input units.
    scale : float
        Y extent of the rest vertices (the character's height), input units.
    """

    center: np.ndarray
    scale: float

    @classmethod
    def fit(cls, rest_vertices: np.ndarray) -> "Normalization":
        """Fit to rest vertices ``(V, 3)``; raises if the mesh has no height."""
        v = np.asarray(rest_vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ValueError(f"rest vertices must have shape (V, 3) with V > 0, got {v.shape}")
        lo, hi = v.min(axis=0), v.max(axis=0)
        scale = float(hi[1] - lo[1])
        if not np.isfinite(scale) or scale <= 1e-12 * max(1.0, float(np.abs(v).max())):
            # Flat along Y: fall back to the largest extent so the map stays invertible.
            scale = float((hi - lo).max())
        if not np.isfinite(scale) or scale <= 0:
            raise ValueError("mesh has zero extent; cannot normalise it")
        return cls(center=(lo + hi) / 2.0, scale=scale)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map ``(..., 3)`` points to normalised space."""
        return (np.asarray(points, dtype=np.float64) - self.center) / self.scale

    def invert(self, points: np.ndarray) -> np.ndarray:
        """Map ``(..., 3)`` normalised points back to the input units."""
        return np.asarray(points, dtype=np.float64) * self.scale + self.center

    def apply_transforms(self, transforms: np.ndarray) -> np.ndarray:
        """Conjugate rigid transforms ``(..., 4, 4)`` from input space to normalised space."""
        return self.matrix() @ np.asarray(transforms, dtype=np.float64) @ self.inverse_matrix()

    def invert_transforms(self, transforms: np.ndarray) -> np.ndarray:
        """Conjugate rigid transforms ``(..., 4, 4)`` from normalised space to input space."""
        return self.inverse_matrix() @ np.asarray(transforms, dtype=np.float64) @ self.matrix()

    def matrix(self) -> np.ndarray:
        """(4, 4) input → normalised."""
        m = np.eye(4) / self.scale
        m[3, 3] = 1.0
        m[:3, 3] = -self.center / self.scale
        return m

    def inverse_matrix(self) -> np.ndarray:
        """(4, 4) normalised → input."""
        m = np.eye(4) * self.scale
        m[3, 3] = 1.0
        m[:3, 3] = self.center
        return m
