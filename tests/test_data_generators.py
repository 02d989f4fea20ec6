"""Character generators: rest poses, rigid pieces, re-tessellations (on a cached Anny character).

Needs one character of the training cache (``hmc-usd data build``); skips when it is absent.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hmc_usd.data import pieces, remesh, rest_poses
from hmc_usd.data.characters import character_dir, load_character


@pytest.fixture(scope="module")
def ch():
    d = character_dir()
    paths = sorted(d.glob("human_*.npz")) if d.is_dir() else []
    if not paths:
        pytest.skip(f"no cached characters in {d} (run `hmc-usd data build`)")
    return load_character(paths[0])


def _poses(n=4, seed=0, j_count=31):
    rng = np.random.default_rng(seed)
    rv = rng.normal(size=(n, j_count, 3))
    rv *= np.radians(40) * rng.random((n, j_count, 1)) / np.linalg.norm(rv, axis=-1, keepdims=True)
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(n, j_count, 3, 3), rng.normal(size=(n, 3)) * 0.1


def _arm_raise(c, side="Left"):
    n = c.joint_names
    u = c.bind_world[n.index(f"{side}ForeArm"), :3, 3] - c.bind_world[n.index(f"{side}Arm"), :3, 3]
    return np.degrees(np.arccos(-u[1] / np.linalg.norm(u)))


def _edge_lengths(points, faces):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.linalg.norm(points[..., e[:, 0], :] - points[..., e[:, 1], :], axis=-1)


# ------------------------------------------------------------------ rest poses


@pytest.mark.parametrize("preset", ["T", "arms_forward", "legs_apart", "knees_bent", "T_bent"])
def test_rest_pose_same_motion_gives_the_canonical_joints(ch, preset):
    r = rest_poses.with_rest_pose(ch, preset, hierarchy=False)
    delta, root = _poses()
    w0, w1 = rest_poses.posed_world(ch, delta, root), rest_poses.posed_world(r, delta, root)
    np.testing.assert_allclose(w1, w0, atol=1e-9)
    # the delivered rest is the bind of the new rig: identity pose → its own rest vertices
    ident = np.broadcast_to(np.eye(3), (1, 31, 3, 3))
    np.testing.assert_allclose(rest_poses.posed_vertices(r, ident @ r.rest_delta, np.zeros((1, 3)))[0],
                               r.vertices, atol=1e-5)
    # posed by its own skinning it stays close to the canonical posed mesh (LBS blending only)
    p0, p1 = rest_poses.posed_vertices(ch, delta, root), rest_poses.posed_vertices(r, delta, root)
    d = np.linalg.norm(p0 - p1, axis=-1)
    assert d.mean() < 0.003 and d.max() < 0.06
    # a vertex skinned to one joint only is exact
    one = ch.weights.max(1) > 0.9999
    assert one.sum() > 50
    np.testing.assert_allclose(p1[:, one], p0[:, one], atol=2e-5)


def test_rest_pose_angles(ch):
    assert abs(_arm_raise(rest_poses.with_rest_pose(ch, "T", hierarchy=False)) - 90) < 1e-6
    af = rest_poses.with_rest_pose(ch, "arms_forward", hierarchy=False)
    n = af.joint_names
    u = af.bind_world[n.index("LeftForeArm"), :3, 3] - af.bind_world[n.index("LeftArm"), :3, 3]
    np.testing.assert_allclose(u / np.linalg.norm(u), [0, 0, 1], atol=1e-9)
    a = rest_poses.with_rest_pose(ch, "A", hierarchy=False)
    np.testing.assert_allclose(a.vertices, ch.vertices, atol=1e-6)
    np.testing.assert_allclose(a.bind_world, ch.bind_world, atol=1e-12)
    kb = rest_poses.with_rest_pose(ch, "knees_bent", hierarchy=False)
    i_foot = n.index("LeftFoot")
    np.testing.assert_allclose(kb.bind_world[i_foot, :3, :3], ch.bind_world[i_foot, :3, :3], atol=1e-9)  # flat
    assert kb.bind_world[n.index("LeftLeg"), 2, 3] > ch.bind_world[n.index("LeftLeg"), 2, 3] + 0.02  # knee forward
    with pytest.raises(ValueError):
        rest_poses.with_rest_pose(kb, "T")
    with pytest.raises(ValueError):
        rest_poses.with_rest_pose(ch, "Y")


def test_random_rest_poses_within_limits(ch):
    rng = np.random.default_rng(0)
    for _ in range(5):
        p = rest_poses.random_rest_pose(rng)
        r = rest_poses.with_rest_pose(ch, p, hierarchy=False)
        assert 20 - 1e-6 <= _arm_raise(r) <= 100 + 1e-6
        assert np.isfinite(r.vertices).all()


def test_rest_pose_character_round_trips(ch, tmp_path):
    from hmc_usd.data.characters import save_character

    r = rest_poses.with_rest_pose(ch, "T")
    assert len(r.graphs) == 2 and r.A[0].shape[1] == len(r.vertices)
    save_character(r, tmp_path / f"{r.name}.npz")
    back = load_character(tmp_path / f"{r.name}.npz")
    np.testing.assert_allclose(back.rest_delta, r.rest_delta)
    assert back.kind == ch.kind and back.seed == ch.seed


# ------------------------------------------------------------------ rigid pieces


def test_rigid_pieces_are_separate_and_rigid(ch):
    from hmc_usd.geometry.mesh import TriMesh

    rp = pieces.rigid_pieces(ch, np.random.default_rng(0), gap=0.01, boxes=0.3, props=["sword", "shield"],
                             plates=["chest", "shoulder_l"], hierarchy=False)
    assert len(rp.piece_names) == rp.piece.max() + 1
    assert {"prop:sword", "prop:shield", "plate:chest", "plate:shoulder_l"} <= set(rp.piece_names)
    assert any(n.startswith("box:") for n in rp.piece_names)
    # one-hot skinning, constant within a piece; no face crosses pieces
    assert np.all(rp.weights.max(1) == 1.0)
    j = rp.weights.argmax(1)
    for p in range(rp.piece.max() + 1):
        assert len(np.unique(j[rp.piece == p])) == 1
    assert np.all(rp.piece[rp.faces] == rp.piece[rp.faces[:, :1]])
    # every piece is its own connected component(s): no welded neighbour (gaps)
    comp = TriMesh(rp.vertices.astype(np.float64), rp.faces.astype(np.int64)).pieces
    assert len(np.unique(np.stack([comp, rp.piece], 1), axis=0)) == len(np.unique(comp))
    # the ground truth moves each piece rigidly
    delta, root = _poses()
    posed = rest_poses.posed_vertices(rp, delta, root)
    np.testing.assert_allclose(_edge_lengths(posed, rp.faces.astype(np.int64)),
                               np.broadcast_to(_edge_lengths(rp.vertices.astype(np.float64), rp.faces.astype(np.int64)),
                                               (len(delta), len(rp.faces) * 3)), rtol=1e-6, atol=1e-7)


def test_rigid_pieces_gap_and_caps(ch):
    from scipy.spatial import cKDTree

    closed = pieces.rigid_pieces(ch, gap=0.0, close=True, hierarchy=False)
    assert closed.meta["derived"][-1]["rigid"]["capped_loops"] > 10
    gapped = pieces.rigid_pieces(ch, gap=0.02, close=True, hierarchy=False)
    # nearest vertex of another piece: with a gap the minimum over the body grows
    def min_other(c):
        v = c.vertices.astype(np.float64)
        tree = cKDTree(v)
        d, idx = tree.query(v, k=8)
        other = c.piece[idx] != c.piece[:, None]
        return np.where(other, d, np.inf).min()
    assert min_other(closed) < 1e-6 < 1e-3 < min_other(gapped)
    boxed = pieces.rigid_pieces(ch, boxes=1.0, hierarchy=False)
    assert all(n.startswith("box:") for n in boxed.piece_names)
    with pytest.raises(ValueError):
        pieces.rigid_pieces(ch, props=["laser"], hierarchy=False)


def test_cap_holes_closes_an_open_box():
    v, f = pieces.box_mesh([0, 0, 0], [1, 1, 1], subdivisions=0)
    open_f = f[2:]  # drop the two triangles of one side
    nv, nf, n = pieces.cap_holes(v, open_f)
    assert n == 1 and len(nv) == 9
    e = np.sort(np.concatenate([nf[:, [0, 1]], nf[:, [1, 2]], nf[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert np.all(counts == 2)  # watertight
    # consistently oriented: each directed edge once
    d = np.concatenate([nf[:, [0, 1]], nf[:, [1, 2]], nf[:, [2, 0]]])
    assert len(np.unique(d, axis=0)) == len(d)


# ------------------------------------------------------------------ re-tessellation


def test_subdivide_weights_are_edge_means(ch):
    s = remesh.subdivide(ch, 1, hierarchy=False)
    assert len(s.faces) == 4 * len(ch.faces)
    from hmc_usd.data.derive import carry_weights

    w, _, dist = carry_weights(s.vertices, ch)
    assert dist.max() < 1e-5
    np.testing.assert_allclose(s.weights, w, atol=1e-5)


def test_lbs_of_a_surface_point_is_the_carried_weights(ch):
    """The ground truth of a re-tessellation: LBS with weights interpolated at the surface point."""
    sl = remesh.slide_project(ch, np.random.default_rng(0), 0.3, hierarchy=False)
    from hmc_usd.geometry.proximity import closest_points

    _, _, _, dist = closest_points(ch.vertices.astype(np.float64), ch.faces.astype(np.int64),
                                   sl.vertices.astype(np.float64))
    assert dist.max() < 1e-5
    assert np.abs(sl.vertices - ch.vertices).max() > 1e-3  # really moved
    np.testing.assert_allclose(sl.weights.sum(1), 1.0, atol=1e-5)


def test_facets_and_hard_edges(ch):
    fa = remesh.facets(ch, hierarchy=False)
    assert len(fa.vertices) == 3 * len(ch.faces)
    hard = remesh.split_hard_edges(ch, 35.0, hierarchy=False)
    assert len(ch.vertices) < len(hard.vertices) < 3 * len(ch.faces)
    # welding the split vertices gives back the original mesh's vertex count
    assert len(np.unique(np.round(hard.vertices, 6), axis=0)) == len(np.unique(np.round(ch.vertices, 6), axis=0))
    flat = remesh.split_hard_edges(ch, 0.0, hierarchy=False)  # every edge hard ⇒ facets
    assert len(flat.vertices) == 3 * len(ch.faces)
    smooth = remesh.split_hard_edges(ch, 180.0, hierarchy=False)  # no edge hard ⇒ unchanged count
    assert len(smooth.vertices) == len(ch.vertices)


def test_remesh_recipes_sizes(ch):
    rng = np.random.default_rng(0)
    low = remesh.remesh(ch, "lowpoly", rng, hierarchy=False)
    assert len(low.vertices) <= 1500
    lf = remesh.remesh(ch, "lowpoly_facets", rng, hierarchy=False)
    assert len(np.unique(np.round(lf.vertices, 6), axis=0)) <= 1500
    with pytest.raises(ValueError):
        remesh.remesh(ch, "voxel", rng)


@pytest.mark.slow
def test_dense_recipe(ch):
    d = remesh.remesh(ch, "dense", np.random.default_rng(0), hierarchy=False)
    assert len(d.vertices) >= 30000
    np.testing.assert_allclose(d.weights.sum(1), 1.0, atol=1e-5)
