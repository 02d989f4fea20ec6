"""Exact closest points vs brute force over every face; barycentric CSR maps."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st


from hmc_usd.geometry.proximity import (
    barycentric_matrix,
    closest_points,
    closest_points_brute,
    point_triangle,
)


def _naive_point_triangle(p, a, b, c, n=60):
    """Dense sampling of the triangle: an upper bound that converges to the true distance."""
    s, t = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    keep = s + t <= 1
    s, t = s[keep], t[keep]
    pts = a + s[:, None] * (b - a) + t[:, None] * (c - a)
    return np.sqrt(((pts - p) ** 2).sum(1)).min()


def test_point_triangle_regions_match_dense_sampling():
    rng = np.random.default_rng(1)
    a, b, c = rng.normal(size=(3, 3))
    q = rng.normal(size=(200, 3)) * 2
    bary, d2 = point_triangle(q, a[None], b[None], c[None])
    for i in range(len(q)):
        ref = _naive_point_triangle(q[i], a, b, c)
        assert np.sqrt(d2[i]) <= ref + 1e-12
        assert np.sqrt(d2[i]) >= ref - 0.05 * np.linalg.norm(b - a)
    pts = bary @ np.stack([a, b, c])
    assert np.allclose(((pts - q) ** 2).sum(1), d2)
    assert np.all(bary >= 0) and np.allclose(bary.sum(1), 1)


def test_point_triangle_degenerate():
    a = np.array([[0.0, 0, 0]])
    b = np.array([[1.0, 0, 0]])
    q = np.array([[0.5, 1.0, 0.0], [2.0, 0.0, 0.0]])
    # Collinear triangle and a point-triangle: no NaN, distance to the segment / point.
    bary, d2 = point_triangle(q, a, b, (a + b) / 2)
    assert np.allclose(d2, [1.0, 1.0])
    bary, d2 = point_triangle(q, a, a, a)
    assert np.all(np.isfinite(bary)) and np.allclose(d2, [1.25, 4.0])


def _mixed_mesh():
    m = trimesh.creation.icosphere(3)
    v = m.vertices * np.array([1.0, 2.0, 0.5])
    f = m.faces
    # A huge triangle next to many small ones stresses the radius bound.
    n = len(v)
    v = np.vstack([v, [[3, 0, 0], [3, 3, 0], [3, 0, 3]], [[0, 0, 0]] * 3])
    f = np.vstack([f, [[n, n + 1, n + 2], [n + 3, n + 4, n + 5]]])  # + a zero-area face
    return v, f


@pytest.mark.parametrize("seed", [0, 1])
def test_matches_brute_force(seed):
    v, f = _mixed_mesh()
    rng = np.random.default_rng(seed)
    q = np.vstack([rng.normal(size=(600, 3)) * 1.5, v[:200] + rng.normal(size=(200, 3)) * 1e-3])
    fi, b, p, d = closest_points(v, f, q)
    rfi, rb, rp, rd = closest_points_brute(v, f, q)
    assert fi.dtype == np.int64 and b.shape == (len(q), 3) and p.shape == (len(q), 3)
    np.testing.assert_allclose(d, rd, rtol=0, atol=1e-12)
    # The reported point is on the reported face and at the reported distance.
    np.testing.assert_allclose(np.einsum("qj,qjk->qk", b, v[f[fi]]), p, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q - p, axis=1), d, atol=1e-12)
    assert np.all(b >= 0) and np.allclose(b.sum(1), 1)


def test_dense_mesh_to_coarse_matches_brute_force():
    fine = trimesh.creation.icosphere(4)
    coarse = trimesh.creation.icosphere(2)
    q = fine.vertices * 1.01
    _, _, _, d = closest_points(coarse.vertices, coarse.faces, q)
    _, _, _, rd = closest_points_brute(coarse.vertices, coarse.faces, q)
    np.testing.assert_allclose(d, rd, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_faces=st.integers(1, 40),
    scale=st.sampled_from([1e-3, 1.0, 1e3]),
)
def test_random_soups_match_brute_force(seed, n_faces, scale):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(3 * n_faces, 3)) * scale
    # Some faces share vertices, some are degenerate.
    f = rng.integers(0, len(v), size=(n_faces, 3))
    q = rng.normal(size=(50, 3)) * scale * 1.5
    _, b, p, d = closest_points(v, f, q)
    _, _, _, rd = closest_points_brute(v, f, q)
    np.testing.assert_allclose(d, rd, rtol=1e-9, atol=1e-12 * scale)
    assert np.all(np.isfinite(b)) and np.allclose(b.sum(1), 1)


def test_barycentric_matrix():
    v, f = _mixed_mesh()
    q = np.random.default_rng(5).normal(size=(300, 3))
    fi, b, p, _ = closest_points(v, f, q)
    a = barycentric_matrix(fi, b, f, len(v))
    assert a.shape == (len(q), len(v)) and a.format == "csr"
    assert np.all(np.diff(a.indptr) <= 3)
    np.testing.assert_allclose(np.asarray(a.sum(axis=1)).ravel(), 1.0)
    np.testing.assert_allclose(a @ v, p, atol=1e-12)
    # Repeated corner: weights are summed into one column.
    a1 = barycentric_matrix([0], [[0.2, 0.3, 0.5]], [[4, 4, 1]], 5)
    assert a1.nnz == 2 and np.isclose(a1[0, 4], 0.5)


def test_bad_inputs():
    v, f = _mixed_mesh()
    with pytest.raises(ValueError, match="faces"):
        closest_points(v, f[:0], v[:3])
    with pytest.raises(ValueError, match="outside"):
        closest_points(v, f + len(v), v[:3])
    with pytest.raises(ValueError, match="finite"):
        closest_points(v, f, np.full((1, 3), np.nan))
    with pytest.raises(ValueError, match="query"):
        closest_points(v, f, v[:, :2])
    fi, b, p, d = closest_points(v, f, np.zeros((0, 3)))
    assert fi.shape == (0,) and b.shape == (0, 3)



def test_many_queries_onto_a_coarse_mesh_match_brute_force():
    """The working-mesh lift: many queries near a coarse surface, plus far points."""
    coarse = trimesh.creation.icosphere(2)
    v = coarse.vertices * np.array([1.0, 1.5, 0.7])
    f = coarse.faces
    rng = np.random.default_rng(3)
    fine = trimesh.creation.icosphere(4).vertices * np.array([1.0, 1.5, 0.7])
    q = np.vstack([fine * (1 + 0.01 * rng.standard_normal((len(fine), 1))), rng.normal(size=(300, 3)) * 2])
    fi, b, p, d = closest_points(v, f, q)
    rfi, _, _, rd = closest_points_brute(v, f, q)
    np.testing.assert_allclose(d, rd, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("qj,qjk->qk", b, v[f[fi]]), p, atol=1e-12)
    assert np.all(b >= 0) and np.allclose(b.sum(1), 1)
    # another face than brute force's only where both are equally near (a shared edge or corner)
    other = fi != rfi
    tri = v[f[rfi[other]]]
    _, d2_ref = point_triangle(q[other], tri[:, 0], tri[:, 1], tri[:, 2])
    np.testing.assert_allclose(np.sqrt(d2_ref), d[other], rtol=0, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_faces=st.integers(1, 40), scale=st.sampled_from([1e-3, 1.0, 1e3]))
def test_queries_near_vertices_of_random_soups_match_brute_force(seed, n_faces, scale):
    """Soups with shared, thin and degenerate faces, queried near their vertices (many ties)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(3 * n_faces, 3)) * scale
    f = rng.integers(0, len(v), size=(n_faces, 3))
    q = np.vstack([v + rng.normal(size=v.shape) * 0.05 * scale, rng.normal(size=(20, 3)) * scale])
    _, b, p, d = closest_points(v, f, q)
    _, _, _, rd = closest_points_brute(v, f, q)
    np.testing.assert_allclose(d, rd, rtol=1e-9, atol=1e-12 * scale)
    assert np.all(np.isfinite(b)) and np.allclose(b.sum(1), 1)
