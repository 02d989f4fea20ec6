"""Shared plumbing of the character generators (:mod:`rest_poses`, :mod:`pieces`, :mod:`remesh`).

A generator returns a new :class:`~hmc_usd.data.characters.Character` with the same rig
(joint names, parents) and its own vertices, faces, skin weights and pieces; this module
builds it, with the model's static structures (hierarchy level 1, graphs, ``A``/``A_inv``)
rebuilt for the new mesh when asked.  Numpy only.
"""

from __future__ import annotations

import numpy as np

from .characters import Character


def derived(base: Character, suffix: str, vertices, faces, weights, piece=None, piece_names=None,
            bind_world=None, rest_delta="keep", meta: dict | None = None, hierarchy: bool = True) -> Character:
    """A new character ``"{base.name}+{suffix}"`` on ``base``'s rig.

    Parameters
    ----------
    vertices : (V, 3) float, metres; faces : (F, 3) int; weights : (V, J) float, rows sum to 1
    piece : (V,) int or None (default: all 0); piece_names : list[str] or None (default ``base``'s,
        or ``piece_<i>`` when there are more pieces)
    bind_world : (J, 4, 4) or None (``base``'s); rest_delta : (J, 3, 3), None or "keep" (``base``'s)
    meta : merged into ``base.meta`` under ``"derived"`` (a list, one entry per generator applied)
    hierarchy : rebuild level 1, graphs and maps (``build_hierarchy(levels=1, ratio=0.6)``, as the
        cache does; ~0.5 s at 2500 vertices); False leaves them empty (for test-set export).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    w = np.asarray(weights, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or w.shape != (len(v), len(base.joint_names)):
        raise ValueError(f"derived {suffix}: bad shapes vertices {v.shape}, faces {f.shape}, weights {w.shape}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"derived {suffix}: face index out of range")
    piece = np.zeros(len(v), np.int16) if piece is None else np.asarray(piece, np.int16)
    n_pieces = int(piece.max()) + 1 if len(piece) else 1
    if piece_names is None:
        piece_names = list(base.piece_names) if n_pieces <= len(base.piece_names) else [f"piece_{i}" for i in range(n_pieces)]
    m = dict(base.meta)
    m["derived"] = list(base.meta.get("derived", [])) + [dict(meta or {}, name=suffix)]
    coarse_v, coarse_f = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    graphs, a_maps, a_inv = [], [], []
    if hierarchy:
        from hmc_usd.geometry.coarsen import build_hierarchy
        from hmc_usd.geometry.mesh import TriMesh

        hier = build_hierarchy(TriMesh(v, f), levels=1, ratio=0.6)
        coarse_v = hier.meshes[1].vertices.astype(np.float32)
        coarse_f = hier.meshes[1].faces.astype(np.int32)
        graphs, a_maps, a_inv = list(hier.graphs), list(hier.A), list(hier.A_inv)
    return Character(
        name=f"{base.name}+{suffix}",
        vertices=v.astype(np.float32),
        faces=f.astype(np.int32),
        weights=w.astype(np.float32),
        joint_names=list(base.joint_names),
        parents=np.asarray(base.parents, np.int64),
        bind_world=np.asarray(base.bind_world if bind_world is None else bind_world, np.float64),
        piece=piece,
        piece_names=list(piece_names),
        coarse_vertices=coarse_v,
        coarse_faces=coarse_f,
        graphs=graphs,
        A=a_maps,
        A_inv=a_inv,
        meta=m,
        rest_delta=base.rest_delta if isinstance(rest_delta, str) else rest_delta,
    )


def top_k_weights(weights, k: int = 4) -> np.ndarray:
    """(V, J) weights keeping each row's ``k`` largest, renormalised to sum 1 (as UsdSkel export writes them)."""
    w = np.asarray(weights, np.float64)
    if k >= w.shape[1]:
        return w / w.sum(1, keepdims=True)
    idx = np.argpartition(-w, k - 1, axis=1)[:, :k]
    out = np.zeros_like(w)
    rows = np.arange(len(w))[:, None]
    out[rows, idx] = w[rows, idx]
    return out / np.maximum(out.sum(1, keepdims=True), 1e-12)


def carry_weights(points, base: Character) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Skin weights and pieces of ``points`` from their nearest points on ``base``'s surface.

    Returns weights (Q, J) float64 (barycentric interpolation of the corners' weights, rows
    sum to 1), piece (Q,) int16 (the nearest face's first corner's piece) and the distance
    (Q,) to the surface, metres.
    """
    from hmc_usd.geometry.proximity import closest_points

    v = np.asarray(base.vertices, np.float64)
    f = np.asarray(base.faces, np.int64)
    fi, bary, _, dist = closest_points(v, f, np.asarray(points, np.float64))
    corners = f[fi]
    w = np.einsum("qc,qcj->qj", bary, np.asarray(base.weights, np.float64)[corners])
    w /= w.sum(1, keepdims=True)
    piece = np.asarray(base.piece)[corners[np.arange(len(fi)), np.argmax(bary, axis=1)]]
    return w, piece.astype(np.int16), dist
