"""Small synthetic characters for tests, benchmarks and smoke runs (numpy/scipy only).

A "character" is a closed tube along +Y (radius per character), built at
several resolutions; the hierarchy maps ``A_inv`` / ``A`` between levels are
inverse-distance weights on the 3 nearest vertices of the other level (rows
sum to 1) — a stand-in for the geometry layer's barycentric maps.  A pose
bends the upper half about a joint at mid-height with a smooth two-bone
skinning, so a source and a target of different proportions have an exact
"same pose" ground truth.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from hmc_usd.model.graph_tensors import LevelData


def tube(n_around: int, n_height: int, radius: float = 0.15, height: float = 1.0):
    """Capped tube centred at the origin along Y: vertices (V, 3) float64, faces (F, 3) int64."""
    ang = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    ys = np.linspace(-height / 2, height / 2, n_height)
    ring = np.stack([radius * np.cos(ang), np.zeros_like(ang), radius * np.sin(ang)], 1)
    verts = np.concatenate([ring + [0, y, 0] for y in ys])
    idx = np.arange(n_around * n_height).reshape(n_height, n_around)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    bottom, top = len(verts), len(verts) + 1
    verts = np.concatenate([verts, [[0, ys[0], 0], [0, ys[-1], 0]]])
    cap_b = np.stack([np.full(n_around, bottom), idx[0], np.roll(idx[0], -1)], 1)
    cap_t = np.stack([np.full(n_around, top), np.roll(idx[-1], -1), idx[-1]], 1)
    return verts, np.concatenate([faces, cap_b, cap_t]).astype(np.int64)


def face_graph(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """1-ring adjacency (V, V) of triangles."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return ((g + g.T) > 0).astype(np.float64).tocsr()


def knn_map(points: np.ndarray, onto: np.ndarray, k: int = 3) -> sp.csr_matrix:
    """(len(points), len(onto)) rows = inverse-distance weights on the k nearest of ``onto`` (sum 1)."""
    dist, idx = cKDTree(onto).query(points, k=k)
    w = 1.0 / (dist + 1e-6)
    w /= w.sum(1, keepdims=True)
    rows = np.repeat(np.arange(len(points)), k)
    return sp.csr_matrix((w.ravel(), (rows, idx.ravel())), shape=(len(points), len(onto)))


def toy_character(resolutions=((40, 50), (30, 40)), radius: float = 0.15, height: float = 1.0) -> list:
    """One character's hierarchy (finest first) as ``list[LevelData]``; one (n_around, n_height) per level."""
    meshes = [tube(na, nh, radius, height) for na, nh in resolutions]
    out = []
    for k, (v, f) in enumerate(meshes):
        if k + 1 < len(meshes):
            vc = meshes[k + 1][0]
            out.append(LevelData(v, f, face_graph(f, len(v)), a_inv=knn_map(v, vc), a=knn_map(vc, v)))
        else:
            out.append(LevelData(v, f, face_graph(f, len(v))))
    return out


def bend(vertices: np.ndarray, angle: float, axis: str = "z", joint_y: float = 0.0, sharpness: float = 20.0) -> np.ndarray:
    """Bend the part above ``joint_y`` by ``angle`` radians about ``axis`` through (0, joint_y, 0).

    vertices : (V, 3) → (V, 3); two-bone LBS with sigmoid weights along Y.
    """
    v = np.asarray(vertices, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    r = {"z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]])}[axis]
    pivot = np.array([0.0, joint_y, 0.0])
    moved = (v - pivot) @ r.T + pivot
    w = 1.0 / (1.0 + np.exp(-sharpness * (v[:, 1] - joint_y)))
    return (1 - w)[:, None] * v + w[:, None] * moved
