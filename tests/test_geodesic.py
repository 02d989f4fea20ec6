"""Graph-geodesic features (hmc_usd.geometry.geodesic) against slow, obvious twins."""

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from hmc_usd.geometry import geodesic as G


def _graph(faces, n):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))


def _floyd(vertices, graph):
    """All-pairs shortest paths by Floyd–Warshall over a dense matrix (the slow twin)."""
    n = len(vertices)
    d = np.full((n, n), np.inf)
    np.fill_diagonal(d, 0.0)
    g = sp.coo_matrix(graph)
    for a, b in zip(g.row, g.col):
        if a != b:
            d[a, b] = d[b, a] = max(np.linalg.norm(vertices[a] - vertices[b]), 1e-9)
    for k in range(n):
        d = np.minimum(d, d[:, k:k + 1] + d[k:k + 1, :])
    return d


def _pieces(seed, count, gap):
    """``count`` icospheres in a row, ``gap`` apart (surface to surface), as one mesh with no shared edge."""
    rng = np.random.default_rng(seed)
    vs, fs, off = [], [], 0
    for i in range(count):
        s = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
        v = s.vertices + [i * (1.0 + gap), 0, 0] + rng.normal(scale=0.01, size=s.vertices.shape)
        vs.append(v)
        fs.append(s.faces + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


@pytest.mark.parametrize("count,gap,seed", [(1, 0.0, 0), (2, 0.1, 1), (3, 0.3, 2), (4, 0.05, 3)])
def test_distances_match_floyd_warshall_on_the_joined_graph(count, gap, seed):
    v, f = _pieces(seed, count, gap)
    g = _graph(f, len(v))
    joined = G.joined_graph(v, g)
    slow = _floyd(v, joined)
    assert np.isfinite(slow).all()  # joined: one graph
    fast = G.graph_distances(v, g, np.arange(len(v)))
    np.testing.assert_allclose(fast, slow, rtol=1e-9, atol=1e-12)
    # the joins are the shortest gaps: exactly count - 1 edges more than the mesh's own
    added = (joined.nnz - G._weighted(v, g).nnz) // 2
    assert added == count - 1


def test_joins_take_the_nearest_vertices():
    v, f = _pieces(0, 2, 0.2)
    g = _graph(f, len(v))
    joined = sp.coo_matrix(G.joined_graph(v, g) - G._weighted(v, g))
    (a, b) = sorted({tuple(sorted(x)) for x in zip(joined.row, joined.col) if joined.data[0] != 0})[0]
    n = len(v) // 2
    d = np.linalg.norm(v[:n, None] - v[None, n:], axis=-1)
    assert np.isclose(np.linalg.norm(v[a] - v[b]), d.min())


def _features_twins(v, g, samples):
    """geodesic_features from the Floyd–Warshall matrix: the same sample and ratios, one array per
    vertex tied for the centre (a piece and its mirror image tie exactly)."""
    d = _floyd(v, G.joined_graph(v, g))
    picks = [int(np.argmin(np.linalg.norm(v - v.mean(0), axis=1)))]
    far = d[picks[0]].copy()
    while len(picks) < min(samples, len(v)):
        nxt = int(np.argmax(far))
        if far[nxt] <= 0:
            break
        picks.append(nxt)
        far = np.minimum(far, d[nxt])
    mean = d[picks].mean(0)
    ties = np.flatnonzero(mean <= mean.min() * (1 + 1e-9) + 1e-12)
    return [np.stack([d[c], d[c] / d[c].max(), mean / max(mean[c], 1e-12)], 1) for c in ties]


@pytest.mark.parametrize("count,samples", [(1, 1), (1, 4), (2, 6), (3, 12)])
def test_features_match_their_twin(count, samples):
    v, f = _pieces(count, count, 0.15)
    g = _graph(f, len(v))
    got = G.geodesic_features(v, g, samples)
    assert any(np.allclose(got, twin, rtol=1e-5, atol=1e-6) for twin in _features_twins(v, g, samples))


def test_features_do_not_move_with_a_bend():
    """A capsule bent at its middle keeps each vertex's geodesic place (up to the folded inner side
    and which vertex of the middle ring is the centre); its height does not."""
    m = trimesh.creation.capsule(height=2.0, radius=0.2, count=[16, 16])
    v = np.asarray(m.vertices, dtype=np.float64)
    g = _graph(np.asarray(m.faces), len(v))
    bent = v.copy()
    top = bent[:, 2] > 0
    angle = np.radians(60)
    r = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    bent[top] = bent[top] @ r.T
    a, b = G.geodesic_features(v, g), G.geodesic_features(bent, g)
    assert np.abs(a[:, 1] - b[:, 1]).mean() < 0.1
    assert np.abs(v[:, 2] - bent[:, 2]).mean() / np.ptp(v[:, 2]) > 0.1


def test_bad_input_raises_value_error():
    v, f = _pieces(0, 1, 0.0)
    with pytest.raises(ValueError, match="graph must be"):
        G.geodesic_features(v, _graph(f, len(v) + 1))
    with pytest.raises(ValueError, match="vertices must be"):
        G.graph_distances(v[:, :2], _graph(f, len(v)), [0])
    with pytest.raises(ValueError, match="sources"):
        G.graph_distances(v, _graph(f, len(v)), [len(v)])
