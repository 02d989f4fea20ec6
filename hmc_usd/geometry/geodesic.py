"""Graph-geodesic shape descriptors of a mesh: where each vertex sits on the body, whatever its proportions.

A vertex's position in the unit-height frame tells a network which part it is on only for bodies
proportioned like the training ones (a chibi's hips are at a fifth of its height, an Anny body's at
half).  Distances along the surface graph do not move with a rest pose and scale with the body's own
limbs, so they carry what position does not:

* :func:`joined_graph` — a level's graph (mesh edges plus the proximity edges that join touching
  pieces) with every edge weighted by its length, and each piece that still touches nothing joined
  to the nearest vertex of another by one edge (Borůvka: the shortest joins first), so that a
  character built of loose pieces (a chibi's hands, a robot's plates) has one graph;
* :func:`graph_distances` — shortest-path distances over :func:`joined_graph`;
* :func:`geodesic_features` — per vertex, ``(V, 3)``: its distance from the body's geodesic centre
  (the vertex whose mean distance to a farthest-point sample of the graph is least), that distance
  divided by the largest one (0 at the centre, 1 at the farthest tip), and its mean distance to the
  sample divided by the centre's (the average geodesic distance, 1 at the centre, largest at the tips).

Units: unit heights (the model's normalised frame) for the first feature; the others are ratios.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

#: Size of the farthest-point sample the centre and the mean distances are measured against.
SAMPLES = 12


def _weighted(vertices: np.ndarray, graph) -> sp.csr_matrix:
    """The graph's off-diagonal pattern with each edge weighted by its Euclidean length."""
    g = sp.coo_matrix(graph)
    keep = g.row != g.col
    r, c = g.row[keep], g.col[keep]
    length = np.linalg.norm(vertices[r] - vertices[c], axis=1)
    length = np.maximum(length, 1e-9)  # coincident vertices stay joined
    return sp.csr_matrix((length, (r, c)), shape=g.shape)


def joined_graph(vertices: np.ndarray, graph) -> sp.csr_matrix:
    """``(V, V)`` CSR: ``graph``'s edges weighted by length, plus one edge from each connected piece to
    the nearest vertex of another piece, round after round, until the graph is connected.

    vertices : (V, 3) float; graph : (V, V) scipy sparse (its pattern; the diagonal ignored).
    """
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=np.float64)
    w = _weighted(v, graph).tolil()
    while True:
        count, label = connected_components(w.tocsr(), directed=False)
        if count <= 1:
            return w.tocsr()
        joins = {}
        for c in range(count):
            inside = np.flatnonzero(label == c)
            outside = np.flatnonzero(label != c)
            dist, idx = cKDTree(v[outside]).query(v[inside])
            k = int(np.argmin(dist))
            a, b = int(inside[k]), int(outside[idx[k]])
            joins[tuple(sorted((a, b)))] = max(float(dist[k]), 1e-9)
        for (a, b), d in joins.items():
            w[a, b] = w[b, a] = d


def graph_distances(vertices: np.ndarray, graph, sources) -> np.ndarray:
    """``(len(sources), V)`` shortest-path lengths from each source vertex over :func:`joined_graph`.

    vertices : (V, 3) float; graph : (V, V) scipy sparse (any weights, only its pattern is used;
    the diagonal ignored); sources : vertex indices.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    if graph.shape != (len(v), len(v)):
        raise ValueError(f"graph must be ({len(v)}, {len(v)}), got {graph.shape}")
    src = np.atleast_1d(np.asarray(sources, dtype=np.int64))
    if src.size and (src.min() < 0 or src.max() >= len(v)):
        raise ValueError(f"sources must index the {len(v)} vertices")
    return dijkstra(joined_graph(v, graph), directed=False, indices=src)


def geodesic_features(vertices: np.ndarray, graph, samples: int = SAMPLES) -> np.ndarray:
    """``(V, 3)`` float32: distance from the geodesic centre (unit heights when ``vertices`` are), that
    distance over its maximum, and the mean distance to a farthest-point sample over the centre's.

    vertices : (V, 3) float; graph : (V, V) scipy sparse adjacency.  Deterministic: the sample
    starts at the vertex nearest the vertices' mean.
    """
    v = np.asarray(vertices, dtype=np.float64)
    n = len(v)
    if n == 0:
        raise ValueError("no vertices")
    if graph.shape != (n, n):
        raise ValueError(f"graph must be ({n}, {n}), got {graph.shape}")
    w = joined_graph(v, graph)
    start = int(np.argmin(np.linalg.norm(v - v.mean(0), axis=1)))
    picks, rows = [start], []
    far = np.full(n, np.inf)
    for _ in range(max(1, min(samples, n))):
        d = dijkstra(w, directed=False, indices=picks[-1])
        rows.append(d)
        far = np.minimum(far, d)
        nxt = int(np.argmax(far))
        if far[nxt] <= 0:
            break
        picks.append(nxt)
    mean = np.mean(rows, axis=0)
    centre = int(np.argmin(mean))
    d = dijkstra(w, directed=False, indices=centre)
    top = d.max()
    return np.stack([d, d / top if top > 0 else d, mean / max(mean[centre], 1e-12)], axis=1).astype(np.float32)
