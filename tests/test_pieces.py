"""geometry.pieces against slow obvious twins, and rigid motion of rigid pieces."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.linalg import polar
from scipy.spatial.transform import Rotation

from hmc_usd.geometry.skinning import lbs
from hmc_usd.geometry.pieces import apply_plan, piece_strain, plan_pieces, rigid_blend, welded_pieces


def _box(center, size, split_seam=False):
    """A closed box as 12 triangles; ``split_seam``: every face its own vertices (glTF facets)."""
    c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * size / 2 + center
    q = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = np.array([t for a, b, cc, d in q for t in ((a, b, cc), (a, cc, d))])
    if split_seam:
        return c[f.reshape(-1)], np.arange(len(f) * 3).reshape(-1, 3)
    return c, f


def _join(parts):
    vs, fs, n = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def _union_find_pieces(v, f):
    parent = list(range(len(v)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(len(v)):
        for j in range(i):
            if np.array_equal(v[i] + 0.0, v[j] + 0.0):
                parent[find(i)] = find(j)
    for a, b, c in f:
        parent[find(a)] = find(b)
        parent[find(b)] = find(c)
    roots = [find(i) for i in range(len(v))]
    first = {}
    return np.array([first.setdefault(r, len(first)) for r in roots])


@pytest.mark.parametrize("split", [False, True])
def test_welded_pieces_match_a_union_find(split):
    v, f = _join([_box((0, 0, 0), 1.0, split), _box((3, 0, 0), 0.5, split), _box((0.25, 0, 0), 0.5, split)])
    lab = welded_pieces(v, f)
    np.testing.assert_array_equal(lab, _union_find_pieces(v, f))
    assert lab.max() == 2  # facets split as glTF does weld back into one piece each


def test_rigid_blend_matches_a_per_piece_polar_loop():
    rng = np.random.default_rng(1)
    T, H, R = 3, 5, 4
    m = np.zeros((T, H, 4, 4))
    m[..., :3, :3] = Rotation.random(T * H, random_state=2).as_matrix().reshape(T, H, 3, 3)
    m[..., :3, 3] = rng.normal(size=(T, H, 3))
    m[..., 3, 3] = 1
    w = rng.random((R, H))
    w /= w.sum(1, keepdims=True)
    c = rng.normal(size=(R, 3))
    out = rigid_blend(m, w, c)
    for t in range(T):
        for r in range(R):
            blend = sum(w[r, h] * m[t, h] for h in range(H))
            rot, _ = polar(blend[:3, :3])
            if np.linalg.det(rot) < 0:  # nearest rotation, not reflection
                u, _, vt = np.linalg.svd(blend[:3, :3])
                u[:, 2] *= -1
                rot = u @ vt
            np.testing.assert_allclose(out[t, r, :3, :3], rot, atol=1e-9)
            np.testing.assert_allclose(out[t, r, :3, :3] @ c[r] + out[t, r, :3, 3], blend[:3, :3] @ c[r] + blend[:3, 3],
                                       atol=1e-9)


def _two_part_rig(angle):
    """Handles 0 (fixed) and 1 (rotated by ``angle`` about z through the origin); P = 2, H = 2."""
    m = np.tile(np.eye(4), (1, 2, 1, 1))
    m[0, 1, :3, :3] = Rotation.from_rotvec([0, 0, angle]).as_matrix()
    return m


def test_a_small_piece_between_two_parts_moves_rigidly():
    body, bf = _box((0, 0, 0), 2.0)
    plate, pf = _box((1.2, 0, 0), 0.3)
    v, f = _join([(body, bf), (plate, pf)])
    w = np.zeros((len(v), 2))
    w[:, 0] = np.where(v[:, 0] < 0, 1.0, 0.1)
    w[:, 1] = 1 - w[:, 0]
    w[len(body):] = [[0.6, 0.4]] * len(plate)  # the plate blended across two parts: LBS shears it
    w[len(body):len(body) + 4] = [0.3, 0.7]
    m = _two_part_rig(1.0)
    before = piece_strain(v, lbs(v, w, m), f)
    plan = plan_pieces(v, f, w, parts=2, max_share=0.9)
    assert list(plan.rigid) == [1]  # the plate, not the body
    w2, m2 = apply_plan(w, m, plan)
    assert w2.shape == (len(v), 3) and m2.shape == (1, 3, 4, 4)
    np.testing.assert_allclose(np.asarray(w2.sum(1)).ravel(), 1.0)
    posed = lbs(v, w2.toarray(), m2)
    after = piece_strain(v, posed, f)
    assert before[1] > 0.01 and after[1] < 1e-12
    np.testing.assert_allclose(posed[:, :len(body)], lbs(v, w, m)[:, :len(body)])  # the body as before


def test_a_mesh_of_one_piece_is_left_alone():
    v, f = _box((0, 0, 0), 1.0)
    w = np.tile([0.5, 0.5], (len(v), 1))
    plan = plan_pieces(v, f, w, parts=2)
    assert len(plan.rigid) == 0
    w2, m2 = apply_plan(w, _two_part_rig(0.3), plan)
    np.testing.assert_allclose(w2.toarray(), w)


def test_piece_strain_matches_a_loop():
    rng = np.random.default_rng(3)
    v, f = _join([_box((0, 0, 0), 1.0), _box((3, 0, 0), 0.5)])
    frames = v[None] + 0.05 * rng.normal(size=(4,) + v.shape)
    lab = welded_pieces(v, f)
    got = piece_strain(v, frames, f)
    edges = {tuple(sorted((a, b))) for t in f for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    for p in range(lab.max() + 1):
        per_frame = []
        for fr in frames:
            rel = [(np.linalg.norm(fr[a] - fr[b]) - np.linalg.norm(v[a] - v[b])) / np.linalg.norm(v[a] - v[b])
                   for a, b in edges if lab[a] == p]
            per_frame.append(np.sqrt(np.mean(np.square(rel))))
        assert got[p] == pytest.approx(np.mean(per_frame), rel=1e-12)
    rigid = Rotation.from_rotvec([0.3, 0.2, 0.1]).apply(v) + 1.0
    np.testing.assert_allclose(piece_strain(v, rigid[None], f), 0.0, atol=1e-12)


def test_bad_shapes_raise_value_error():
    v, f = _box((0, 0, 0), 1.0)
    with pytest.raises(ValueError):
        welded_pieces(v[:, :2], f)
    with pytest.raises(ValueError):
        plan_pieces(v, f, np.ones((len(v), 3)) / 3, parts=2)


def test_a_build_of_pieces_moves_every_piece_rigidly():
    """No body piece: every piece of a stack of boxes is rigid, whatever its blended weights."""
    boxes = [_box((0, 0.3 * i, 0), 0.25) for i in range(6)]
    v, f = _join(boxes)
    w = np.zeros((len(v), 2))
    w[:, 1] = np.clip(v[:, 1] / 1.5, 0, 1)  # weights blend along the stack, inside every box too
    w[:, 0] = 1 - w[:, 1]
    plan = plan_pieces(v, f, w, parts=2)
    assert len(plan.rigid) == 6
    w2, m2 = apply_plan(w, _two_part_rig(0.8), plan)
    np.testing.assert_allclose(piece_strain(v, lbs(v, w2.toarray(), m2), f), 0.0, atol=1e-12)
    assert piece_strain(v, lbs(v, w, _two_part_rig(0.8)), f).max() > 0.01


def _tie_loop(v, f, w, ratio):
    """The slow twin of tie_short_edges: a union-find over the short edges, then each group's mean row."""
    edges = [(a, b) for tri in f for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0]))]
    lengths = [float(np.linalg.norm(v[a] - v[b])) for a, b in edges]
    limit = ratio * float(np.median([x for x in lengths if x > 0]))
    parent = list(range(len(v)))

    def find(i):
        while parent[i] != i:
            i = parent[i]
        return i

    for (a, b), x in zip(edges, lengths):
        if x < limit:
            parent[find(a)] = find(b)
    out = np.array(w, dtype=np.float64)
    roots = np.array([find(i) for i in range(len(v))])
    for r in set(roots.tolist()):
        members = np.flatnonzero(roots == r)
        extent = float(np.linalg.norm(v[members].max(0) - v[members].min(0)))
        if len(members) > 1 and extent < limit:
            out[members] = np.asarray(w)[members].mean(0)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("squeeze", [0.0, 0.001, 0.3])
def test_tie_short_edges_matches_a_union_find(seed, squeeze):
    """Boxes whose corners are pulled towards a neighbour (``squeeze``: 0 = onto it, a zero-length edge)."""
    from hmc_usd.geometry.pieces import TIE_EDGE, tie_short_edges

    rng = np.random.default_rng(seed)
    v, f = _join([_box((0, 0, 0), 1.0), _box((3, 0, 0), 0.5), _box((0.25, 2, 0), 0.7)])
    v = v.copy()
    for a, b in f[rng.choice(len(f), 4, replace=False)][:, :2]:
        v[a] = v[b] + squeeze * (v[a] - v[b])  # the edge a-b shrinks to `squeeze` of its length
    w = rng.random((len(v), 5))
    got = tie_short_edges(v, f, w)
    np.testing.assert_allclose(got, _tie_loop(v, f, w, TIE_EDGE), rtol=0, atol=1e-15)
    untouched = np.all(got == w, axis=1)
    if squeeze == 0.3:
        assert untouched.all()  # nothing is that short: every row the same bits
    else:
        assert not untouched.all()
    with pytest.raises(ValueError):
        tie_short_edges(v, f, w[:-1])


def test_two_ends_of_a_sliver_move_together():
    """A box corner 0.1 mm from its neighbour, the two lifted onto different parts: tied, LBS keeps them together."""
    from hmc_usd.geometry.pieces import tie_short_edges

    v, f = _box((0, 0, 0), 1.0)
    v = v.copy()
    a, b = f[0][:2]
    v[a] = v[b] + 1e-4 * (v[a] - v[b])
    w = np.zeros((len(v), 2))
    w[:, 0] = 1.0
    w[a] = (0.0, 1.0)
    m = np.tile(np.eye(4), (1, 2, 1, 1))
    m[0, 1, :3, 3] = (0.0, 0.5, 0.0)  # part 1 moves up
    before = lbs(v, sp.csr_matrix(w), m)[0]
    after = lbs(v, sp.csr_matrix(tie_short_edges(v, f, w)), m)[0]
    assert np.linalg.norm(before[a] - before[b]) > 0.4
    assert np.linalg.norm(after[a] - after[b]) < 1e-3


def test_a_long_chain_of_short_edges_is_not_tied():
    """A finely tessellated strap (every edge 1/100 of the mesh's median edge, 0.6 units long) keeps its weights."""
    from hmc_usd.geometry.pieces import TIE_EDGE, tie_short_edges

    box_v, box_f = _box((0, 0, 0), 1.0)
    parts = [(box_v + (0, 0, 2 * i), box_f) for i in range(20)]  # enough coarse edges to set the median
    x = np.linspace(0.0, 0.6, 61)
    strap_v = np.concatenate([np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1),
                              np.stack([x, np.full_like(x, 0.01), np.zeros_like(x)], 1)])
    n = len(x)
    strap_f = np.array([t for i in range(n - 1) for t in ((i, i + 1, n + i), (i + 1, n + i + 1, n + i))])
    v, f = _join(parts + [(strap_v + (5, 0, 0), strap_f)])
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    strap = e[:, 0] >= 20 * len(box_v)
    assert np.all(length[strap] < TIE_EDGE * np.median(length))  # every strap edge counts as short
    w = np.random.default_rng(0).random((len(v), 3))
    np.testing.assert_array_equal(tie_short_edges(v, f, w), w)
