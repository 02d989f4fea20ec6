"""Tests of hmc_usd.geometry.detail (detail transfer) against slow, obvious references."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from hmc_usd.geometry.detail import (
    DetailTransfer,
    blended_quaternions,
    dominant_parts,
    part_correspondence,
    quaternions,
    rotate,
    row_argmax,
    source_detail,
    surface_correspondence,
)
from hmc_usd.geometry.proximity import point_triangle
from hmc_usd.geometry.skinning import lbs
from hmc_usd.structures import MethodOutput


def _rig(rng, v_count=60, h=5, t_count=4):
    rest = rng.normal(size=(v_count, 3))
    w = rng.random((v_count, h)) ** 4
    w /= w.sum(1, keepdims=True)
    m = np.tile(np.eye(4), (t_count, h, 1, 1))
    m[:, :, :3, :3] = Rotation.random(t_count * h, random_state=rng).as_matrix().reshape(t_count, h, 3, 3)
    m[:, :, :3, 3] = rng.normal(size=(t_count, h, 3))
    return rest, w, m


def test_quaternion_rotation_matches_matrices():
    rng = np.random.default_rng(0)
    r = Rotation.random(50, random_state=rng).as_matrix()
    v = rng.normal(size=(50, 3))
    q = quaternions(r)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(rotate(q, v), np.einsum("nab,nb->na", r, v), atol=1e-12)
    np.testing.assert_allclose(rotate(q, v, inverse=True), np.einsum("nba,nb->na", r, v), atol=1e-12)


def test_blended_quaternions_naive_loop_and_limits():
    rng = np.random.default_rng(1)
    _, w, m = _rig(rng)
    q = quaternions(m[..., :3, :3])
    got = blended_quaternions(sp.csr_matrix(w), q)
    ref = np.zeros_like(got)
    for t in range(len(q)):
        for i in range(len(w)):
            dom = q[t, np.argmax(w[i])]
            s = sum(w[i, j] * q[t, j] * (1 if q[t, j] @ dom >= 0 else -1) for j in range(q.shape[1]))
            ref[t, i] = s / np.linalg.norm(s)
    np.testing.assert_allclose(got, ref, atol=1e-12)
    # one-hot weights give the handle's own rotation; equal halves of two z-rotations their mean angle
    onehot = np.eye(q.shape[1])[rng.integers(0, q.shape[1], 30)]
    np.testing.assert_allclose(blended_quaternions(onehot, q), q[:, onehot.argmax(1)], atol=1e-12)
    two = quaternions(Rotation.from_euler("z", [[0.2], [1.0]]).as_matrix())[None]
    mid = blended_quaternions(np.array([[0.5, 0.5]]), two)[0, 0]
    np.testing.assert_allclose(Rotation.from_quat(np.r_[mid[1:], mid[0]]).as_euler("xyz")[2], 0.6, atol=1e-12)


def test_dominant_parts_folds_levels():
    rng = np.random.default_rng(2)
    parts, levels = 4, 3
    w = rng.random((40, parts * levels))
    got = dominant_parts(sp.csr_matrix(w), parts)
    ref = [int(np.argmax([sum(w[i, k * parts + p] for k in range(levels)) for p in range(parts)])) for i in range(40)]
    assert got.tolist() == ref


def test_part_correspondence_brute_force():
    rng = np.random.default_rng(3)
    xs, xt = rng.normal(size=(80, 3)), rng.normal(size=(50, 3))
    ps, pt = rng.integers(0, 4, 80), rng.integers(0, 5, 50)  # part 4: no source vertex has it
    index, dist = part_correspondence(xt, pt, xs, ps)
    for i in range(len(xt)):
        pool = np.flatnonzero(ps == pt[i]) if (ps == pt[i]).any() else np.arange(len(xs))
        d = np.linalg.norm(xs[pool] - xt[i], axis=1)
        assert index[i] == pool[np.argmin(d)] and np.isclose(dist[i], d.min())


def _surface_correspondence_slow(xt, pt, xs, fs, ps):
    """The obvious twin of surface_correspondence: every target vertex against every face its part may use."""
    corners, bary, dist = np.zeros((len(xt), 3), np.int64), np.zeros((len(xt), 3)), np.zeros(len(xt))
    for i, q in enumerate(xt):
        faces = np.array([f for f in fs if pt[i] in ps[f]] if pt[i] in ps else list(fs))
        b, d2 = point_triangle(q[None], xs[faces[:, 0]], xs[faces[:, 1]], xs[faces[:, 2]])  # every face
        j = int(np.argmin(d2))
        dist[i], corners[i], bary[i] = np.sqrt(d2[j]), faces[j], b[j]
    return corners, bary, dist


@pytest.mark.parametrize("subdivisions", [0, 1, 2])
@pytest.mark.parametrize("parts", [1, 3, 7])
@pytest.mark.parametrize("spread", [0.0, 0.05, 0.5])
def test_surface_correspondence_against_the_slow_twin(subdivisions, parts, spread):
    """Over mesh sizes, part counts (one with a part no source vertex has) and how far the targets
    lie off the surface: the same distances and the same closest points as the per-face loop."""
    import trimesh

    rng = np.random.default_rng(subdivisions * 100 + parts * 10 + int(spread * 100))
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    xs = np.asarray(m.vertices) * [0.4, 1.0, 0.3] + rng.normal(0, 0.02, (len(m.vertices), 3))
    fs = np.asarray(m.faces, np.int64)
    ps = rng.integers(0, parts, len(xs))
    xt = xs[rng.integers(0, len(xs), 40)] + rng.normal(0, spread + 1e-3, (40, 3))
    pt = rng.integers(0, parts + 1, 40)  # part `parts`: no source vertex has it
    corners, bary, dist = surface_correspondence(xt, pt, xs, fs, ps)
    c2, b2, d2 = _surface_correspondence_slow(xt, pt, xs, fs, ps)
    np.testing.assert_allclose(dist, d2, atol=1e-9)
    np.testing.assert_allclose(np.einsum("vk,vkd->vd", bary, xs[corners]), np.einsum("vk,vkd->vd", b2, xs[c2]),
                               atol=1e-7)
    assert np.all(bary >= 0) and np.allclose(bary.sum(1), 1.0)
    # each target vertex's face is one its part may use
    for i in range(len(xt)):
        assert pt[i] not in ps or pt[i] in ps[corners[i]]
    # a target vertex on the source surface finds itself there: distance 0, the same point
    on = np.einsum("vk,vkd->vd", rng.dirichlet(np.ones(3), len(fs)), xs[fs])
    c3, b3, d3 = surface_correspondence(on, np.zeros(len(on), np.int64), xs, fs, np.zeros(len(xs), np.int64))
    np.testing.assert_allclose(d3, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.einsum("vk,vkd->vd", b3, xs[c3]), on, atol=1e-9)


@pytest.mark.parametrize("k", [1, 3])
@pytest.mark.parametrize("chunk", [(0, 4), (1, 3)])
def test_barycentric_detail_transfer_against_a_naive_loop(k, chunk):
    """DetailTransfer with (V_t, k) rows and barycentric weights: per vertex and frame the weighted sum
    of its rows' detail, re-posed by its one handle's rotation, scaled by gain and scale."""
    rng = np.random.default_rng(11 + k)
    rest_s, w_s, m_s = _rig(rng, v_count=30)
    frames = lbs(rest_s, w_s, m_s) + 0.05 * rng.normal(size=(len(m_s), 30, 3))
    local = source_detail(rest_s, frames, w_s, m_s)
    v_t, h = 25, w_s.shape[1]
    w_t = np.eye(h)[rng.integers(0, h, v_t)]
    m_t = m_s.copy()
    m_t[:, :, :3, :3] = Rotation.random(len(m_s) * h, random_state=rng).as_matrix().reshape(len(m_s), h, 3, 3)
    index = rng.integers(0, 30, (v_t, k))
    bary = rng.dirichlet(np.ones(k), v_t)
    gain = rng.random(v_t)
    gain[:3] = 0.0  # skipped vertices
    detail = DetailTransfer(local, index, gain, w_t, m_t, 1.5, barycentric=bary)
    a, b = chunk
    got = detail(a, b)
    expect = np.zeros_like(got)
    for t in range(a, b):
        for i in range(v_t):
            d = sum(bary[i, j] * local[index[i, j], t].astype(np.float64) for j in range(k))
            expect[t - a, i] = 1.5 * gain[i] * m_t[t, np.argmax(w_t[i]), :3, :3] @ d
    np.testing.assert_allclose(got, expect, atol=1e-5)
    full = detail(0, len(m_s))
    assert np.isclose(detail.magnitude(), np.linalg.norm(full, axis=-1).max(), rtol=1e-5)
    with pytest.raises(ValueError, match="barycentric"):
        DetailTransfer(local, index, gain, w_t, m_t, 1.0, barycentric=bary[:, :1] if k > 1 else None) \
            if k > 1 else DetailTransfer(local, np.c_[index, index], gain, w_t, m_t, 1.0)


def test_source_onto_itself_is_exact():
    """Detail of the source re-posed by the same rig gives the source frames back."""
    rng = np.random.default_rng(4)
    rest, w, m = _rig(rng)
    frames = lbs(rest, w, m) + 0.05 * rng.normal(size=(len(m), len(rest), 3))  # motion no rig holds
    local = source_detail(rest, frames, w, m)
    assert local.shape == (len(rest), len(m), 3)  # vertex-major
    detail = DetailTransfer(local, np.arange(len(rest)), np.ones(len(rest)), sp.csr_matrix(w), m, 1.0)
    np.testing.assert_allclose(lbs(rest, w, m) + detail(0, len(m)), frames, atol=1e-5)  # float32 detail
    out = MethodOutput(None, w.astype(np.float32), m, rest_vertices=rest, detail=detail)
    np.testing.assert_allclose(out.frame_points(1, 3), frames[1:3], atol=1e-5)
    np.testing.assert_allclose(out.points, frames, atol=1e-5)
    assert np.isclose(detail.magnitude(), np.linalg.norm(frames - lbs(rest, w, m), axis=-1).max(), rtol=1e-5)


def test_detail_transfer_naive_loop_with_a_matching():
    """Random matches into a larger source, a subset of its rows, gains: against a per-vertex loop
    with the blended rotations written out as matrices (polar factor of sum_j w_j R_j for a
    blend of nearby rotations is close to the quaternion blend; here one handle per vertex)."""
    rng = np.random.default_rng(7)
    rest_s, w_s, m_s = _rig(rng, v_count=90)
    frames = lbs(rest_s, w_s, m_s) + 0.05 * rng.normal(size=(len(m_s), 90, 3))
    v_t, h = 40, w_s.shape[1]
    w_t = np.eye(h)[rng.integers(0, h, v_t)]  # one handle per target vertex: its rotation is exact
    m_t = m_s.copy()
    m_t[:, :, :3, :3] = Rotation.random(len(m_s) * h, random_state=rng).as_matrix().reshape(len(m_s), h, 3, 3)
    match = rng.integers(0, 90, v_t)
    gain = rng.random(v_t)
    rows, index = np.unique(match, return_inverse=True)
    local = source_detail(rest_s, frames, w_s, m_s, rows)
    full = source_detail(rest_s, frames, w_s, m_s)
    np.testing.assert_allclose(local, full[rows])
    got = DetailTransfer(local, index, gain, w_t, m_t, 2.5)(0, len(m_s))
    q_s = blended_quaternions(w_s, quaternions(m_s[..., :3, :3]))
    for t in range(len(m_s)):
        for i in range(v_t):
            j = match[i]
            r_s = Rotation.from_quat(np.r_[q_s[t, j, 1:], q_s[t, j, 0]]).as_matrix()
            d = r_s.T @ (frames[t, j] - lbs(rest_s, w_s, m_s)[t, j])
            expect = 2.5 * gain[i] * m_t[t, np.argmax(w_t[i]), :3, :3] @ d
            np.testing.assert_allclose(got[t, i], expect, atol=1e-5)


def test_detail_follows_the_target_rotation_and_scale():
    """A target posed like the source but turned by G_t (per frame, in world) and s times larger:
    its rig S G_t M S⁻¹ with the detail gives S G_t frames — the detail turns with the parts."""
    rng = np.random.default_rng(5)
    rest, w, m = _rig(rng)
    frames = lbs(rest, w, m) + 0.05 * rng.normal(size=(len(m), len(rest), 3))
    g = np.tile(np.eye(4), (len(m), 1, 1))
    g[:, :3, :3] = Rotation.random(len(m), random_state=rng).as_matrix()
    s = 1.7
    scale = np.diag([s, s, s, 1.0])
    m_t = scale @ g[:, None] @ m @ np.linalg.inv(scale)
    gain = rng.random(len(rest))
    detail = DetailTransfer(source_detail(rest, frames, w, m), np.arange(len(rest)), gain, w, m_t, s)
    expect = lbs(rest, w, m) + gain[None, :, None] * (frames - lbs(rest, w, m))
    expect = s * np.einsum("tab,tvb->tva", g[:, :3, :3], expect)
    np.testing.assert_allclose(lbs(s * rest, w, m_t) + detail(0, len(m)), expect, atol=1e-5)


def test_detail_needs_a_streamed_output():
    rng = np.random.default_rng(6)
    rest, w, m = _rig(rng)
    with pytest.raises(ValueError, match="streamed"):
        MethodOutput(lbs(rest, w, m), w, m, detail=lambda a, b: 0)
    with pytest.raises(ValueError, match="frames"):
        DetailTransfer(np.zeros((len(rest), 2, 3)), np.arange(len(rest)), np.ones(len(rest)), w, m, 1.0)


def test_row_argmax_is_scipys_argmax_side_effect_included():
    """The vectorised row argmax against scipy's (a Python loop over rows): ties, empty, all-zero,
    negative and NaN rows, unsorted indices, duplicates; and the same in-place sort of the input's
    indices (later sparse products accumulate in that order)."""
    rng = np.random.default_rng(3)
    for trial in range(200):
        v, h = int(rng.integers(1, 40)), int(rng.integers(1, 10))
        d = rng.random((v, h))
        d[rng.random((v, h)) < rng.random()] = 0.0
        if trial % 3 == 0:
            d[rng.random((v, h)) < 0.3] *= -1.0
        if trial % 5 == 0:
            d = np.round(d, 1)  # ties
        if trial % 7 == 0:
            d[rng.integers(v), rng.integers(h)] = np.nan
        coo = sp.coo_matrix(d)
        perm = rng.permutation(coo.nnz)  # rows' entries out of column order
        rows, cols, vals = coo.row[perm], coo.col[perm], coo.data[perm]
        if trial % 4 == 0 and len(perm):  # a duplicate entry
            rows, cols, vals = np.r_[rows, rows[0]], np.r_[cols, cols[0]], np.r_[vals, 0.25]
        order = np.argsort(rows, kind="stable")
        indptr = np.r_[0, np.cumsum(np.bincount(rows, minlength=v))]
        mats = [sp.csr_matrix((vals[order], cols[order], indptr), shape=(v, h)) for _ in range(2)]
        want = np.asarray(mats[0].argmax(axis=1)).ravel()
        got = row_argmax(mats[1])
        assert got.dtype == np.int64 and np.array_equal(got, want), trial
        assert np.array_equal(mats[0].indices, mats[1].indices) and np.array_equal(mats[0].indptr, mats[1].indptr)
        assert np.array_equal(mats[0].data, mats[1].data, equal_nan=True)
    assert np.array_equal(row_argmax(np.array([[0.1, 0.7, 0.7], [0.5, 0.2, 0.3]])), [1, 0])


def test_source_detail_row_by_row_whatever_other_rows():
    """Each row of source_detail is the same bits whichever other rows are asked for: the targets of
    one source share one pass over the union of their rows (HMCMethod._source_detail)."""
    from hmc_usd.geometry.skinning import top_k_rows

    rng = np.random.default_rng(11)
    rest, w, m = _rig(rng, v_count=3000, h=12, t_count=6)
    w = top_k_rows(w, 4)  # stored in top-k order, as the method's are
    frames = lbs(rest, w, m) + 0.01 * rng.normal(size=(len(m), len(rest), 3))
    a = np.unique(rng.integers(0, len(rest), 700))
    b = np.unique(rng.integers(0, len(rest), 1900))
    union = np.union1d(a, b)
    both = source_detail(rest, frames, w, m, union)
    for rows in (a, b):
        assert np.array_equal(both[np.searchsorted(union, rows)], source_detail(rest, frames, w, m, rows))


def test_quaternions_convert_rotations_directly_and_anything_else_as_scipy_does():
    from scipy.spatial.transform import Rotation

    r = Rotation.random(50, random_state=3).as_matrix()
    want = Rotation.from_matrix(r).as_quat()[:, [3, 0, 1, 2]]
    want[want[:, 0] < 0] *= -1
    np.testing.assert_allclose(quaternions(r.astype(np.float32).astype(np.float64)), want, atol=1e-6)
    # a scaled or sheared matrix is not taken for a rotation: scipy's orthogonalisation still applies
    bent = r.copy()
    bent[:10] *= 1.3
    bent[10:20, :, 0] += 0.2
    ref = Rotation.from_matrix(bent[:20]).as_quat()[:, [3, 0, 1, 2]]
    ref[ref[:, 0] < 0] *= -1
    np.testing.assert_allclose(quaternions(bent)[:20], ref, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(quaternions(bent), axis=-1), 1.0, atol=1e-12)


@pytest.mark.parametrize("shape", ["box", "faceted sphere"])
def test_split_vertex_repick_finds_each_copy_of_a_hard_edged_mesh(shape):
    """Every corner of a flat-shaded mesh is stored once per face; projected onto itself, closest points
    land on any of the coincident copies, the re-pick on the copy whose normal is the query's own."""
    import trimesh

    from hmc_usd.geometry.mesh import TriMesh
    from hmc_usd.geometry.proximity import closest_points, split_vertex_repick

    m = trimesh.creation.box() if shape == "box" else trimesh.creation.icosphere(subdivisions=1)
    v, f = np.asarray(m.vertices, np.float64)[m.faces].reshape(-1, 3), np.arange(3 * len(m.faces)).reshape(-1, 3)
    normals = TriMesh(v, f).vertex_normals
    face, bary, _, dist = closest_points(v, f, v)
    assert np.allclose(dist, 0.0)
    picked = f[face][np.arange(len(v)), np.argmax(bary, axis=1)]
    assert (picked != np.arange(len(v))).any()  # ties go to other copies: the case being fixed
    assert (np.einsum("vd,vd->v", normals[picked], normals) < 0.99).any()
    face, bary = split_vertex_repick(face, bary, v, f, normals)
    picked = f[face][np.arange(len(v)), np.argmax(bary, axis=1)]
    np.testing.assert_allclose(bary.max(axis=1), 1.0)
    np.testing.assert_allclose(v[picked], v)
    # the copy facing the query's way (on a box's side two coplanar triangles' copies both do)
    np.testing.assert_allclose(np.einsum("vd,vd->v", normals[picked], normals), 1.0, atol=1e-9)
    if shape == "faceted sphere":  # every face its own normal: each query finds itself
        np.testing.assert_array_equal(picked, np.arange(len(v)))
    # a query on a face's interior or on a welded vertex is left alone
    inner = v[f].mean(1)
    fi, b, _, _ = closest_points(v, f, inner)
    fi2, b2 = split_vertex_repick(fi, b, v, f, TriMesh(v, f).face_normals)
    np.testing.assert_array_equal(fi2, fi)
    np.testing.assert_array_equal(b2, b)
