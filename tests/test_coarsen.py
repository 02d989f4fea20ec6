"""Coarsening: per-piece QEM, A / A_inv maps, working resolution, lift-back on real characters."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st


from hmc_usd.geometry.coarsen import build_hierarchy, decimate, working_mesh
from hmc_usd.geometry.mesh import TriMesh
from hmc_usd.geometry.proximity import closest_points


def _check_map(a, rows, cols):
    assert a.format == "csr" and a.shape == (rows, cols)
    assert np.all(np.diff(a.indptr) <= 3) and np.all(np.diff(a.indptr) >= 1)
    assert np.all(a.data >= 0)
    np.testing.assert_allclose(np.asarray(a.sum(axis=1)).ravel(), 1.0, atol=1e-12)


def _multi_piece():
    """A body, a small accessory, a single-triangle piece and an open disc."""
    body = trimesh.creation.icosphere(4)
    acc = trimesh.creation.icosphere(2)
    tri_v = np.array([[2.0, 0, 0], [2.1, 0, 0], [2.0, 0.1, 0]])
    grid = trimesh.creation.box().subdivide().subdivide()  # closed, then open it
    gf = grid.faces[grid.face_normals[:, 2] < 0.5]  # drop the top: open boundary
    parts = [
        (body.vertices, body.faces),
        (acc.vertices * 0.2 + [0, 0, 1.3], acc.faces),
        (tri_v, np.array([[0, 1, 2]])),
        (grid.vertices * 0.5 + [0, -2, 0], gf),
    ]
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return TriMesh(np.vstack(vs), np.vstack(fs))


def test_decimate_keeps_every_piece():
    m = _multi_piece().clean().mesh
    c = decimate(m, 0.6)
    assert c.n_pieces == m.n_pieces == 4
    assert c.n_faces < m.n_faces
    # The single triangle survives as is.
    assert np.any(np.all(np.isclose(c.vertices, [2.1, 0, 0]), axis=1))
    # Body is close to 60 % of its faces.
    sizes = np.bincount(c.face_pieces)
    assert abs(sizes[0] / np.bincount(m.face_pieces)[0] - 0.6) < 0.02


def test_hierarchy_maps():
    m = _multi_piece()
    h = build_hierarchy(m, levels=3, ratio=0.6)
    assert h.levels == 3 and len(h.meshes) == 4 and len(h.graphs) == 4
    assert h.meshes[0] is m
    for k in range(3):
        vk, vk1 = h.meshes[k].n_vertices, h.meshes[k + 1].n_vertices
        assert vk1 < vk
        _check_map(h.A[k], vk1, vk)
        _check_map(h.A_inv[k], vk, vk1)
        assert h.graphs[k].shape == (vk, vk)
        assert h.meshes[k + 1].n_pieces == 4
        # A[k] points lie on the fine surface, A_inv[k] points on the coarse one (exact maps).
        fine, coarse = h.meshes[k], h.meshes[k + 1]
        p = h.A[k] @ fine.vertices
        d = closest_points(fine.vertices, fine.faces, p)[3]
        assert d.max() < 1e-9
        q = h.A_inv[k] @ coarse.vertices
        _, _, ref, _ = closest_points(coarse.vertices, coarse.faces, fine.vertices)
        np.testing.assert_allclose(q, ref, atol=1e-12)
        # Coarse vertices are near the fine surface.
        assert np.linalg.norm(p - coarse.vertices, axis=1).max() < 0.05 * m.height
    lifted = h.lift(h.meshes[-1].vertices)
    assert lifted.shape == m.vertices.shape
    pooled = h.pool(m.vertices)
    assert pooled.shape == h.meshes[-1].vertices.shape


def test_snap_makes_pooling_consistent():
    m = TriMesh(trimesh.creation.icosphere(3).vertices, trimesh.creation.icosphere(3).faces)
    h = build_hierarchy(m, levels=2, ratio=0.5, snap=True)
    for k in range(2):
        np.testing.assert_allclose(h.A[k] @ h.meshes[k].vertices, h.meshes[k + 1].vertices, atol=1e-12)


def test_levels_zero_and_bad_args():
    m = _multi_piece()
    h = build_hierarchy(m, levels=0)
    assert h.levels == 0 and len(h.graphs) == 1 and np.array_equal(h.lift(m.vertices), m.vertices)
    with pytest.raises(ValueError):
        build_hierarchy(m, ratio=0.0)
    with pytest.raises(ValueError):
        build_hierarchy(m, levels=-1)
    with pytest.raises(ValueError):
        build_hierarchy(TriMesh(np.zeros((3, 3)), np.zeros((0, 3), int)))
    with pytest.raises(ValueError, match="degenerate"):
        working_mesh(TriMesh(np.zeros((3, 3)), [[0, 1, 2]]))


def test_working_mesh_recovers_full_resolution():
    full = trimesh.creation.icosphere(5)  # 10k vertices
    # Seam-like duplicates and an unreferenced vertex must map too.
    v = np.vstack([full.vertices, full.vertices[:5], [[0.0, 0.0, 1.0]]])
    m = TriMesh(v, full.faces)
    w = working_mesh(m, target_vertices=1000)
    assert 800 <= w.mesh.n_vertices <= 1200
    _check_map(w.lift, m.n_vertices, w.mesh.n_vertices)
    rec = w.lift @ w.mesh.vertices
    err = np.linalg.norm(rec - v, axis=1)
    assert err.max() < 0.02 * m.height
    np.testing.assert_allclose(rec + w.residual, v, atol=1e-12)
    # Small meshes are only cleaned.
    small = working_mesh(m, target_vertices=10**6)
    assert small.mesh.n_vertices == full.vertices.shape[0]
    assert small.distance.max() < 1e-12


def test_working_mesh_densifies_low_poly_meshes_without_moving_the_surface():
    m = _multi_piece()  # pieces of 12 to ~2.6k vertices, an open boundary, seams after cleaning
    clean = m.clean().mesh
    w = working_mesh(m, target_vertices=12 * clean.n_vertices, densify=True)
    # midpoint rounds until one more would pass the target (~4× each)
    assert 3 * clean.n_vertices <= w.mesh.n_vertices <= 12 * clean.n_vertices
    # flat subdivision: every working vertex lies on the original surface, nothing is lost
    _, _, _, d = closest_points(clean.vertices, clean.faces, w.mesh.vertices)
    assert d.max() < 1e-9
    used = np.unique(m.faces)  # the open disc's dropped top leaves unreferenced vertices (kept by residual)
    np.testing.assert_allclose((w.lift @ w.mesh.vertices)[used], m.vertices[used], atol=1e-9)
    np.testing.assert_allclose(w.lift @ w.mesh.vertices + w.residual, m.vertices, atol=1e-12)
    # shared midpoints: no cracks, the pieces stay the pieces
    assert w.mesh.pieces.max() == clean.pieces.max()
    # without densify (the default), or when the mesh is near the target size, only cleaning happens
    assert working_mesh(m, target_vertices=12 * clean.n_vertices).mesh.n_vertices == clean.n_vertices
    assert working_mesh(m, target_vertices=2 * clean.n_vertices, densify=True).mesh.n_vertices == clean.n_vertices


@st.composite
def messy_meshes(draw):
    """Several icosphere pieces with flipped faces, duplicates, degenerate faces, junk vertices."""
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    n_pieces = draw(st.integers(1, 4))
    vs, fs, off = [], [], 0
    for _ in range(n_pieces):
        kind = draw(st.sampled_from(["sphere", "triangle", "open"]))
        if kind == "sphere":
            s = trimesh.creation.icosphere(draw(st.integers(0, 2)))
            v, f = s.vertices * rng.uniform(0.1, 1), s.faces.copy()
        elif kind == "triangle":
            v, f = rng.normal(size=(3, 3)), np.array([[0, 1, 2]])
        else:
            s = trimesh.creation.icosphere(1)
            keep = s.triangles_center[:, 2] < 0.3
            v, f = s.vertices, s.faces[keep]
        v = v + rng.normal(size=3) * 2
        flip = rng.random(len(f)) < 0.2
        f[flip] = f[flip][:, ::-1]
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    v, f = np.vstack(vs), np.vstack(fs)
    dup = rng.integers(0, len(v), size=3)
    v = np.vstack([v, v[dup], rng.normal(size=(2, 3))])
    f = np.vstack([f, [[f[0, 0], f[0, 0], f[0, 1]]], [[len(v) - 5, len(v) - 4, len(v) - 3]]])
    return TriMesh(v, f)


@settings(max_examples=15, deadline=None)
@given(messy_meshes(), st.sampled_from([0.3, 0.6, 0.9]))
def test_messy_meshes_keep_valid_maps(m, ratio):
    clean = m.clean().mesh
    h = build_hierarchy(m, levels=2, ratio=ratio)
    for k in range(2):
        _check_map(h.A[k], h.meshes[k + 1].n_vertices, h.meshes[k].n_vertices)
        _check_map(h.A_inv[k], h.meshes[k].n_vertices, h.meshes[k + 1].n_vertices)
        # Every piece of the (cleaned) finer level has coarse faces: nothing dropped.
        fine = clean if k == 0 else h.meshes[k].clean(merge_duplicates=False).mesh
        src = h.info["source_pieces"][k]
        assert len(src) == h.meshes[k + 1].n_faces
        assert set(src.tolist()) == set(fine.face_pieces.tolist())
        assert h.meshes[k + 1].n_pieces >= fine.n_pieces
        np.testing.assert_allclose(np.asarray(h.graphs[k].sum(axis=1)).ravel(), 1.0)
    assert np.all(np.isfinite(h.lift(h.meshes[-1].vertices)))
    w = working_mesh(m, target_vertices=20)
    _check_map(w.lift, m.n_vertices, w.mesh.n_vertices)
    assert w.mesh.n_pieces >= clean.n_pieces


# --------------------------------------------------------------------------- real characters
#: Lift-back error bounds per character, in % of height, set from measurements
#: (K=3, r=0.6, measured Chamfer / Hausdorff: CesiumMan 0.029 / 0.209,
#: RiggedSimple 0.006 / 0.128, RiggedFigure 1.67 / 20.7 — that figure has only
#: 130 distinct vertices, so level 3 keeps 30 and its hands/feet collapse).
REAL_BOUNDS = {
    "CesiumMan": (0.1, 0.6),
    "RiggedSimple": (0.03, 0.4),
    "RiggedFigure": (2.5, 25.0),
}


def _chamfer_hausdorff(a: TriMesh, b: TriMesh):
    """Symmetric vertex-to-surface distances: (mean of the two means, max of the two maxima)."""
    d_ab = closest_points(b.vertices, b.faces, a.vertices)[3]
    d_ba = closest_points(a.vertices, a.faces, b.vertices)[3]
    return 0.5 * (d_ab.mean() + d_ba.mean()), max(d_ab.max(), d_ba.max())


@pytest.mark.real
@pytest.mark.parametrize("name", sorted(REAL_BOUNDS))
def test_real_characters_lift_back(shared_data, name):
    pytest.importorskip("pxr")
    from pxr import Usd

    from hmc_usd.usd.read_target import read_target

    stage = Usd.Stage.Open(str(shared_data / "real" / f"{name}_target.usda"))
    tc = read_target(stage, f"/World/{name}_Target")
    m = TriMesh(tc.rest_vertices, tc.faces)
    h = build_hierarchy(m, levels=3, ratio=0.6)
    clean = m.clean().mesh
    # ≈ 0.6 of the (distinct) vertices per level; every piece kept.
    assert 0.45 < h.meshes[1].n_vertices / clean.n_vertices < 0.75
    for k in range(3):
        _check_map(h.A[k], h.meshes[k + 1].n_vertices, h.meshes[k].n_vertices)
        _check_map(h.A_inv[k], h.meshes[k].n_vertices, h.meshes[k + 1].n_vertices)
    lifted = TriMesh(h.lift(h.meshes[-1].vertices), m.faces)
    chamfer, hausdorff = _chamfer_hausdorff(m, lifted)
    height = m.height
    c_pct, h_pct = 100 * chamfer / height, 100 * hausdorff / height
    print(f"{name}: V={m.n_vertices} levels={[x.n_vertices for x in h.meshes]} "
          f"chamfer={c_pct:.3f}% hausdorff={h_pct:.3f}% of height")
    c_max, h_max = REAL_BOUNDS[name]
    assert c_pct <= c_max and h_pct <= h_max
    # The working mesh of a real character recovers every original vertex.
    w = working_mesh(m, target_vertices=500)
    _check_map(w.lift, m.n_vertices, w.mesh.n_vertices)
    assert np.all(w.distance / height < 0.05)


def _flat_ring(rings=10, segments=20, height=0.017, radius=0.225):
    """An open cylinder far wider than tall: a plate of sliver triangles (QEM's flip test stalls on it)."""
    y = np.linspace(0.0, height, rings)
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    v = np.stack([np.repeat(radius * np.cos(a)[None], rings, 0), np.repeat(y[:, None], segments, 1),
                  np.repeat(radius * np.sin(a)[None], rings, 0)], -1).reshape(-1, 3)
    f = []
    for r in range(rings - 1):
        for s in range(segments):
            i, j = r * segments + s, r * segments + (s + 1) % segments
            f += [[i, j, i + segments], [j, j + segments, i + segments]]
    return TriMesh(v, np.asarray(f))


def test_thin_pieces_are_decimated_too():
    ring = _flat_ring()
    coarse = decimate(ring, 0.3)
    target = round(ring.n_faces * 0.3)
    assert coarse.n_faces <= 1.5 * target  # plain QEM leaves all 360 faces here
    # the coarse ring stays on the plate: within its height of the original surface
    from hmc_usd.geometry.proximity import closest_points

    d = closest_points(ring.vertices, ring.faces, coarse.vertices)[3]
    assert d.max() < 0.017
    # twenty of them (a stack of plates) reach the working size asked for
    plates = TriMesh(np.concatenate([ring.vertices + (0, 0.02 * i, 0) for i in range(20)]),
                     np.concatenate([ring.faces + ring.n_vertices * i for i in range(20)]))
    assert working_mesh(plates, target_vertices=1200).mesh.n_vertices <= 1.5 * 1200


def _aspect_loop(points, faces):
    """The slow twin of median_aspect: per triangle, its longest edge over the altitude onto that edge."""
    out = []
    for f in faces:
        p = points[f]
        edges = [(p[(k + 1) % 3] - p[k], p[(k + 2) % 3]) for k in range(3)]
        best = None
        for e, apex in edges:
            length = float(np.linalg.norm(e))
            if best is None or length > best[0]:
                # the apex's distance from the edge's line
                start = p[[k for k in range(3) if np.array_equal(p[(k + 1) % 3] - p[k], e)][0]]
                t = np.dot(apex - start, e) / length ** 2
                best = (length, float(np.linalg.norm(apex - (start + t * e))))
        out.append(best[0] / best[1] if best[1] > 0 else np.inf)
    return float(np.median(out))


@pytest.mark.parametrize("shape", ["equilateral", "ring", "sphere", "noisy"])
def test_median_aspect_against_a_loop(shape):
    from hmc_usd.geometry.coarsen import median_aspect

    rng = np.random.default_rng(3)
    if shape == "equilateral":
        m = TriMesh(np.array([[0.0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]]), np.array([[0, 1, 2]]))
    elif shape == "ring":
        m = _flat_ring()
    elif shape == "sphere":
        s = trimesh.creation.icosphere(subdivisions=2)
        m = TriMesh(np.asarray(s.vertices), np.asarray(s.faces))
    else:
        s = trimesh.creation.icosphere(subdivisions=1)
        m = TriMesh(np.asarray(s.vertices) + rng.normal(0, 0.05, (len(s.vertices), 3)), np.asarray(s.faces))
    got = median_aspect(m.vertices, m.faces)
    assert got == pytest.approx(_aspect_loop(m.vertices, m.faces), rel=1e-9)
    if shape == "equilateral":
        assert got == pytest.approx(2 / np.sqrt(3))


def test_a_strip_of_slivers_is_decimated_stretched_first(monkeypatch):
    """A piece of slivers skips the plain QEM that would stall on it, and gets what the stretched QEM gives
    after it; a piece of good triangles gets the plain QEM's result, as before."""
    import fast_simplification

    from hmc_usd.geometry import coarsen

    ring = _flat_ring(segments=60, height=0.004)
    pts = np.array(ring.vertices)  # writable: fast-simplification refuses read-only arrays
    assert coarsen.median_aspect(ring.vertices, ring.faces) > coarsen.SLIVER_ASPECT
    calls = []
    real = fast_simplification.simplify
    monkeypatch.setattr(fast_simplification, "simplify", lambda *a, **k: calls.append(np.ptp(a[0], 0)) or real(*a, **k))
    coarse = decimate(ring, 0.3)
    assert len(calls) == 1, "a sliver strip needs no plain attempt"
    assert calls[0].min() > 0.99 * calls[0].max()  # the stretched piece: a cube
    assert coarse.n_faces <= 1.5 * round(ring.n_faces * 0.3)
    # the stretched result is the one the plain-then-stretched order ended with
    target = max(int(round(ring.n_faces * 0.3)), coarsen.MIN_PIECE_FACES)
    plain = real(pts, ring.faces.astype(np.int32), target_count=target, agg=7.0)
    assert len(plain[1]) > coarsen.STALLED * target  # it stalls
    ext = np.ptp(pts, 0)
    p, f = coarsen._qem(pts, ring.faces, target, 7.0, ext.max() / np.maximum(ext, 1e-3 * ext.max()))
    expect = TriMesh(p, f).clean(merge_duplicates=False).mesh
    np.testing.assert_array_equal(coarse.vertices, expect.vertices)
    np.testing.assert_array_equal(coarse.faces, expect.faces)
    # good triangles: one plain attempt (an ellipsoid three times longer than wide, not stretched)
    calls.clear()
    s = trimesh.creation.icosphere(subdivisions=3)
    egg = TriMesh(np.asarray(s.vertices) * (3.0, 1.0, 1.0), np.asarray(s.faces))
    decimate(egg, 0.3)
    assert len(calls) == 1 and calls[0].max() == pytest.approx(3 * calls[0].min())
