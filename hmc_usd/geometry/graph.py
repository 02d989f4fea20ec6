"""The graph the network convolves over: 1-ring mesh edges plus ε-proximity edges between pieces.

A character is often several disconnected pieces (body, eyes, belt, watch).
Mesh edges alone leave them unconnected, so an accessory cannot "see" the
body it sits on.  Following the paper's ε-pairs (§3.2: non-edge vertex
pairs closer than ε), :func:`graph_edges` adds an edge between every two
vertices of *different* pieces closer than ``eps × scale``, where ``scale``
is the mesh height (Y extent) unless given — so ``eps=0.01`` is 1 % of the
character's height whatever its units.

:func:`mesh_graph` turns the edges into a ``(V, V)`` CSR matrix; the
default normalisation is the row-normalised mean with self loops,
``G = D⁻¹ (A + I)`` (``G[i, j] = 1 / (deg(i) + 1)`` for ``j`` in the
closed neighbourhood of ``i``), so ``G @ X`` averages each vertex with its
neighbours.  Output is deterministic: sorted indices, no randomness.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .mesh import TriMesh

__all__ = ["graph_edges", "mesh_graph", "proximity_edges"]


def proximity_edges(mesh: TriMesh, eps: float = 0.01, scale: float | None = None) -> np.ndarray:
    """(P, 2) int64: vertex pairs ``i < j`` from different pieces closer than ``eps * scale``.

    ``scale`` defaults to ``mesh.height``.  Sorted lexicographically.
    """
    if eps < 0:
        raise ValueError(f"eps must be >= 0, got {eps}")
    scale = mesh.height if scale is None else float(scale)
    if eps == 0 or mesh.n_pieces < 2:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = cKDTree(mesh.vertices).query_pairs(eps * scale, output_type="ndarray").astype(np.int64)
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[mesh.pieces[pairs[:, 0]] != mesh.pieces[pairs[:, 1]]]
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def graph_edges(mesh: TriMesh, eps: float = 0.01, scale: float | None = None) -> np.ndarray:
    """(E, 2) int64: undirected edges ``i < j`` — mesh 1-ring edges ∪ :func:`proximity_edges`.

    Sorted lexicographically, no duplicates, no self loops.  For message
    passing (e.g. EdgeConv) use both directions: ``np.r_[e, e[:, ::-1]]``.
    """
    e = np.concatenate([mesh.edges, proximity_edges(mesh, eps, scale)])
    if len(e) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    key = np.sort(e[:, 0] * np.int64(max(mesh.n_vertices, 1)) + e[:, 1])
    key = key[np.r_[True, key[1:] != key[:-1]]]
    n = np.int64(mesh.n_vertices)
    return np.stack([key // n, key % n], axis=1)


def mesh_graph(mesh: TriMesh, eps: float = 0.01, scale: float | None = None,
               normalization: str = "mean") -> sp.csr_matrix:
    """Adjacency of :func:`graph_edges` as a ``(V, V)`` float64 CSR matrix.

    Parameters
    ----------
    mesh : TriMesh
    eps : float
        Proximity threshold as a fraction of ``scale`` (default 1 %).
    scale : float or None
        Length ε is relative to; ``mesh.height`` by default.  Pass the level-0
        height to use one absolute ε across a hierarchy.
    normalization : {"mean", "symmetric", "none"}
        ``"mean"``: ``D⁻¹ (A + I)``, rows sum to 1 (default).
        ``"symmetric"``: ``D^-½ (A + I) D^-½`` (Kipf & Welling), symmetric.
        ``"none"``: the 0/1 adjacency ``A`` without self loops.
        ``D`` is the degree of ``A + I``.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (V, V), sorted indices.
    """
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"mesh_graph expects a TriMesh, got {type(mesh).__name__}")
    if normalization not in ("mean", "symmetric", "none"):
        raise ValueError(f"normalization must be 'mean', 'symmetric' or 'none', got {normalization!r}")
    n = mesh.n_vertices
    e = graph_edges(mesh, eps, scale)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    if normalization != "none":
        loop = np.arange(n, dtype=np.int64)
        rows, cols = np.concatenate([rows, loop]), np.concatenate([cols, loop])
    a = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    a.sort_indices()
    if normalization == "none":
        return a
    deg = np.asarray(a.sum(axis=1)).ravel()
    if normalization == "mean":
        a = sp.diags(1.0 / deg) @ a
    else:
        d = 1.0 / np.sqrt(deg)
        a = sp.diags(d) @ a @ sp.diags(d)
    a = sp.csr_matrix(a)
    a.sort_indices()
    return a
