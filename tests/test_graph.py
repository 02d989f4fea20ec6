"""Mesh graph: 1-ring + ε-proximity edges between pieces, normalisation, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh


from hmc_usd.geometry.graph import graph_edges, mesh_graph, proximity_edges
from hmc_usd.geometry.mesh import TriMesh


def _body_and_watch(gap=0.005):
    body = trimesh.creation.icosphere(2)  # radius 1, height 2
    watch = trimesh.creation.icosphere(1)
    wv = watch.vertices * 0.1 + np.array([0.0, 0.0, 1.1 + gap])
    v = np.vstack([body.vertices, wv])
    f = np.vstack([body.faces, watch.faces + len(body.vertices)])
    return TriMesh(v, f), len(body.vertices)


def test_proximity_edges_brute_force():
    m, nb = _body_and_watch()
    eps = 0.02
    r = eps * m.height
    d = np.linalg.norm(m.vertices[:, None] - m.vertices[None], axis=2)
    ref = {(i, j) for i in range(m.n_vertices) for j in range(i + 1, m.n_vertices)
           if d[i, j] < r and m.pieces[i] != m.pieces[j]}
    got = proximity_edges(m, eps)
    assert len(ref) > 0
    assert set(map(tuple, got.tolist())) == ref
    assert np.all(got[:, 0] < nb) and np.all(got[:, 1] >= nb)


def test_graph_structure_and_mean_normalisation():
    m, _ = _body_and_watch()
    e = graph_edges(m, eps=0.02)
    assert set(map(tuple, m.edges.tolist())) <= set(map(tuple, e.tolist()))
    g = mesh_graph(m, eps=0.02)
    assert g.shape == (m.n_vertices, m.n_vertices) and g.format == "csr" and g.has_sorted_indices
    np.testing.assert_allclose(np.asarray(g.sum(axis=1)).ravel(), 1.0)
    deg = np.bincount(e.ravel(), minlength=m.n_vertices) + 1
    np.testing.assert_allclose(g.diagonal(), 1.0 / deg)
    # Same pattern both ways (undirected), ε edges connect the two pieces.
    assert ((g > 0) != (g > 0).T).nnz == 0
    from scipy.sparse.csgraph import connected_components

    assert connected_components(g, directed=False)[0] == 1
    assert connected_components(mesh_graph(m, eps=0.0), directed=False)[0] == 2


def test_symmetric_and_none():
    m, _ = _body_and_watch()
    s = mesh_graph(m, normalization="symmetric")
    assert abs(s - s.T).max() < 1e-15
    a = mesh_graph(m, normalization="none")
    assert a.diagonal().sum() == 0 and set(np.unique(a.data)) == {1.0}
    with pytest.raises(ValueError):
        mesh_graph(m, normalization="max")


def test_eps_is_relative_to_height():
    m, _ = _body_and_watch()
    big = TriMesh(m.vertices * 100.0, m.faces)
    assert (mesh_graph(m, 0.02) != mesh_graph(big, 0.02)).nnz == 0


def test_deterministic():
    m, _ = _body_and_watch()
    g1, g2 = mesh_graph(m), mesh_graph(TriMesh(m.vertices.copy(), m.faces.copy()))
    np.testing.assert_array_equal(g1.indptr, g2.indptr)
    np.testing.assert_array_equal(g1.indices, g2.indices)
    np.testing.assert_array_equal(g1.data, g2.data)
