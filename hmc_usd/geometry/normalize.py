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

    @classmethod
    def fit_standing(cls, rest_vertices: np.ndarray, faces: np.ndarray, slab: float = 0.1) -> "Normalization":
        """:meth:`fit`, centred in x and z on the character's feet instead of its bounding box.

        A bounding box is centred on the body only when the character is symmetric: a crossbow in
        one hand or a shield on the arm moves it by up to a fifth of the height, and a network that
        reads positions then skins the body as if it stood off-centre.  What a standing character
        puts on the ground is its feet, under its mid-plane: the centre here is the area centroid
        (x, z) of the faces whose centroids lie in the lowest ``slab`` of the height (on the
        real-character library at bind, within 0.005 of the height of the limb joints' mid-plane
        in x).  ``faces`` (F, 3) int; falls back to :meth:`fit` when the slab holds no area.
        """
        base = cls.fit(rest_vertices)
        v = np.asarray(rest_vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if not 0.0 < slab <= 1.0:
            raise ValueError(f"slab must be in (0, 1], got {slab}")
        if len(f) == 0:
            return base
        tri = v[f]
        cent = tri.mean(axis=1)
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        low = (cent[:, 1] < v[:, 1].min() + slab * base.scale) & np.isfinite(area)
        total = float(area[low].sum())
        if total <= 0.0:
            return base
        feet = (cent[low] * area[low, None]).sum(axis=0) / total
        center = base.center.copy()
        center[[0, 2]] = feet[[0, 2]]
        return cls(center=center, scale=base.scale)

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
