"""TriMesh: derived quantities vs naive loops; clean-up and orientation on broken meshes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st


from hmc_usd.geometry.mesh import TriMesh


def _sphere(sub=2):
    m = trimesh.creation.icosphere(sub)
    return TriMesh(m.vertices, m.faces)


def test_face_quantities_match_naive_loops():
    rng = np.random.default_rng(0)
    s = _sphere(2)
    m = TriMesh(s.vertices * rng.uniform(0.5, 2, 3), s.faces)
    for i, (a, b, c) in enumerate(m.faces):
        cr = np.cross(m.vertices[b] - m.vertices[a], m.vertices[c] - m.vertices[a])
        assert np.isclose(m.face_areas[i], 0.5 * np.linalg.norm(cr))
        assert np.allclose(m.face_normals[i], cr / np.linalg.norm(cr))
    # Area-weighted vertex normals, by a loop over faces.
    acc = np.zeros((m.n_vertices, 3))
    for i, face in enumerate(m.faces):
        for v in face:
            acc[v] += m.face_normals[i] * m.face_areas[i]
    ref = acc / np.linalg.norm(acc, axis=1, keepdims=True)
    np.testing.assert_allclose(m.vertex_normals, ref, atol=1e-12)
    # Outward on a sphere-like surface.
    assert np.all(np.einsum("ij,ij->i", m.vertex_normals, m.vertices) > 0)


def test_edges_pieces_bounds():
    s = _sphere(1)
    two = TriMesh(np.vstack([s.vertices, s.vertices + 5, [[9, 9, 9]]]),
                  np.vstack([s.faces, s.faces + s.n_vertices]))
    ref = {tuple(sorted((int(f[i]), int(f[(i + 1) % 3])))) for f in two.faces for i in range(3)}
    assert set(map(tuple, two.edges.tolist())) == ref and len(two.edges) == len(ref)
    assert np.all(two.edges[:, 0] < two.edges[:, 1])
    assert two.n_pieces == 3  # two spheres + an unreferenced vertex
    assert np.all(two.pieces[: s.n_vertices] == 0) and np.all(two.pieces[s.n_vertices:-1] == 1)
    assert two.pieces[-1] == 2
    np.testing.assert_allclose(two.bounds, [two.vertices.min(0), two.vertices.max(0)])
    assert two.adjacency.shape == (two.n_vertices,) * 2 and (two.adjacency != two.adjacency.T).nnz == 0


def test_arrays_are_read_only_copies():
    v = np.zeros((3, 3))
    v[1, 0] = v[2, 1] = 1
    m = TriMesh(v, [[0, 1, 2]])
    v[0, 0] = 7
    assert m.vertices[0, 0] == 0
    with pytest.raises(ValueError):
        m.vertices[0, 0] = 1
    assert m.faces.dtype == np.int64


def test_normalized_unit_height():
    s = _sphere(1)
    m = TriMesh(s.vertices * 3 + 1, s.faces)
    n, norm = m.normalized()
    assert np.isclose(n.bounds[1, 1] - n.bounds[0, 1], 1.0)
    np.testing.assert_allclose(norm.invert(n.vertices), m.vertices)
    assert np.isclose(m.height, 6.0)


@pytest.mark.parametrize(
    "v,f,match",
    [
        (np.zeros((3, 2)), [[0, 1, 2]], "vertices"),
        (np.zeros((3, 3)), [[0, 1, 3]], "outside"),
        (np.zeros((3, 3)), [[0, 1]], "triangles"),
        (np.full((3, 3), np.nan), [[0, 1, 2]], "NaN"),
        (np.zeros((3, 3)), [[0.5, 1, 2]], "integer"),
    ],
)
def test_bad_input(v, f, match):
    with pytest.raises(ValueError, match=match):
        TriMesh(v, f)


def test_clean_duplicates_unreferenced_degenerate():
    s = _sphere(1)
    # Split every face's corners into its own copies (a "triangle soup", like UV seams),
    # add unreferenced vertices, a zero-area face, a repeated-index face and a duplicate face.
    soup_v = s.vertices[s.faces].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    extra_v = np.array([[10.0, 0, 0], [5.0, 5, 0], [6.0, 5, 0], [7.0, 5, 0]])
    n = len(soup_v)
    v = np.vstack([soup_v, extra_v])
    f = np.vstack([soup_f, [[n + 1, n + 2, n + 3]], [[0, 0, 1]], soup_f[:1, ::-1]])
    m = TriMesh(v, f)
    res = m.clean()
    c = res.mesh
    assert c.n_vertices == s.n_vertices and c.n_faces == s.n_faces and c.n_pieces == 1
    assert res.vertex_map.shape == (m.n_vertices,)
    ok = res.vertex_map >= 0
    np.testing.assert_array_equal(c.vertices[res.vertex_map[ok]], m.vertices[ok])
    assert np.all(~ok[n:])  # the extra vertices are unreferenced after cleaning
    np.testing.assert_array_equal(res.face_map, np.arange(len(soup_f)))
    assert np.all(c.face_areas > 0)


def test_oriented_fixes_flipped_faces_and_keeps_good_meshes():
    s = _sphere(2)
    assert s.oriented() is s
    rng = np.random.default_rng(1)
    f = s.faces.copy()
    flip = rng.random(len(f)) < 0.3
    f[flip] = f[flip][:, ::-1]
    o = TriMesh(s.vertices, f).oriented()
    np.testing.assert_allclose(o.face_normals, s.face_normals, atol=1e-12)
    # Two pieces, one mostly inside-out: each piece keeps its own majority.
    g = np.vstack([s.faces, s.faces[:, ::-1] + s.n_vertices])
    g[0] = g[0, ::-1]
    two = TriMesh(np.vstack([s.vertices, s.vertices + 3]), g).oriented()
    np.testing.assert_allclose(two.face_normals[: s.n_faces], s.face_normals, atol=1e-12)
    np.testing.assert_allclose(two.face_normals[s.n_faces:], -s.face_normals, atol=1e-12)


def test_non_manifold_and_open_meshes():
    # Three triangles on one edge (non-manifold) + an open strip.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], float)
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    m = TriMesh(v, f)
    assert m.oriented().n_faces == 3
    assert m.clean().mesh.n_faces == 3
    assert np.all(np.isfinite(m.vertex_normals))


@st.composite
def broken_meshes(draw):
    n = draw(st.integers(3, 30))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    # Duplicate some vertices exactly, make some faces degenerate / repeated.
    dup = rng.integers(0, n, size=n // 3)
    v = np.vstack([v, v[dup]])
    f = rng.integers(0, len(v), size=(draw(st.integers(1, 40)), 3))
    return v, f


@settings(max_examples=40, deadline=None)
@given(broken_meshes())
def test_clean_properties(mesh):
    v, f = mesh
    m = TriMesh(v, f)
    res = m.clean()
    c = res.mesh
    assert np.all(np.isfinite(m.vertex_normals)) and np.all(np.isfinite(m.face_normals))
    # Every kept vertex maps to a cleaned vertex at the same place.
    ok = res.vertex_map >= 0
    np.testing.assert_array_equal(c.vertices[res.vertex_map[ok]], m.vertices[ok])
    if c.n_faces:
        assert np.all(c.face_areas > 0)
        used = np.zeros(c.n_vertices, bool)
        used[c.faces.ravel()] = True
        assert used.all()
        # Kept faces are the original faces, through the vertex map.
        np.testing.assert_array_equal(c.faces, res.vertex_map[m.faces[res.face_map]])
    o = m.oriented()
    np.testing.assert_allclose(o.face_areas, m.face_areas)


@pytest.mark.parametrize("dtype", [np.float64, np.int64])
def test_duplicate_representative_matches_dict_reference(dtype):
    from hmc_usd.geometry.mesh import _duplicate_representative

    rng = np.random.default_rng(7)
    base = rng.integers(-3, 4, size=(200, 3)).astype(dtype)
    rows = base[rng.integers(0, len(base), size=2000)]
    first = {}
    ref = np.array([first.setdefault(tuple(r), i) for i, r in enumerate(rows.tolist())])
    np.testing.assert_array_equal(_duplicate_representative(rows), ref)
