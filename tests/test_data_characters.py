"""Character cache, paired ground truth and the loader, on real Anny bodies (slow: builds two characters)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hmc_usd.data import splits

pytest.importorskip("anny")

HUMAN, STYLIZED = "human_0003", "stylized_0000"  # both train; stylized_0000 has cape + hat + skirt


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    from hmc_usd.data.characters import build_cache

    d = tmp_path_factory.mktemp("hmc_data")
    build_cache([HUMAN, STYLIZED], d, target_vertices=1200)
    return d


@pytest.fixture(scope="module")
def bank(cache):
    from hmc_usd.training.dataset import CharacterBank

    return CharacterBank([HUMAN, STYLIZED], cache, target_vertices=1200)


def _poses(n=3, seed=0, j_count=31):
    rng = np.random.default_rng(seed)
    rv = rng.normal(size=(n, j_count, 3))
    rv *= np.radians(50) * rng.random((n, j_count, 1)) / np.linalg.norm(rv, axis=-1, keepdims=True)
    delta = Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(n, j_count, 3, 3)
    return delta, rng.normal(size=(n, 3)) * 0.2


def _synthetic_pose_bank(joint_names, seed=0):
    from hmc_usd.data.poses import PoseBank

    clip_ids = [splits.clips("train", None)[0], splits.TEST_CLIPS[0]]
    delta, root = _poses(20, seed)
    clip = np.repeat([0, 1], 10).astype(np.int32)
    return PoseBank(delta.astype(np.float32), root.astype(np.float32), clip, np.tile(np.arange(10), 2).astype(np.int32),
                    clip_ids, list(joint_names), 30.0, {c: {"frames": 10} for c in clip_ids})


@pytest.mark.slow
def test_characters_are_small_and_weights_sum_to_one(bank, cache):
    from hmc_usd.data.characters import character_dir

    for name in (HUMAN, STYLIZED):
        ch = bank[name]
        assert 1000 < len(ch.vertices) < 1500
        np.testing.assert_allclose(ch.weights.astype(np.float64).sum(1), 1.0, atol=1e-5)
        assert (ch.weights >= 0).all()
        assert ch.faces.max() < len(ch.vertices)
        assert ch.A_inv[0].shape == (len(ch.vertices), len(ch.coarse_vertices))
        assert ch.graphs[0].shape == (len(ch.vertices),) * 2
        assert (character_dir(cache, 1200) / f"{name}.npz").stat().st_size < 400_000
    st = bank[STYLIZED]
    assert st.piece_names == ["body", "cape", "hat", "skirt"]
    assert set(np.unique(st.piece)) == {0, 1, 2, 3}
    assert abs(float(st.vertices[:, 1].min())) < 0.01  # grounded (QEM vertices sit a few mm off the surface)


@pytest.mark.slow
def test_build_is_deterministic(bank):
    from hmc_usd.data.characters import build_character

    again = build_character("stylized", 0, target_vertices=1200)
    ch = bank[STYLIZED]
    np.testing.assert_array_equal(again.vertices.astype(np.float32), ch.vertices)
    np.testing.assert_array_equal(again.faces, ch.faces)
    np.testing.assert_allclose(again.weights, ch.weights, atol=1e-7)


@pytest.mark.slow
def test_paired_ground_truth_equals_posing_the_target_rig(bank):
    """The loader's torch posing vs anny_chars.pose_world + skin (numpy LBS) on the cached rig."""
    from hmc_usd.data.anny_chars import pose_world, skin
    from hmc_usd.structures import SkinnedCharacter

    delta, root = _poses()
    for name in (HUMAN, STYLIZED):
        ch = bank[name]
        posed, g = bank.pose(name, delta, root)
        body = SkinnedCharacter(ch.vertices.astype(np.float64), ch.faces, ch.weights.astype(np.float64), ch.joint_names,
                        ch.parents, ch.bind_world, ch.bind_world[:, :3, 3])
        hips = ch.joint_names.index("Hips")
        world = pose_world(body, delta @ ch.bind_world[:, :3, :3], ch.bind_world[hips, :3, 3] + root * ch.bind_world[hips, 1, 3])
        ref = bank.norm[name].apply(skin(body, world))
        np.testing.assert_allclose(posed.numpy(), ref, atol=2e-5)


@pytest.mark.slow
def test_working_mesh_ground_truth_follows_the_full_resolution_rig():
    """Posing the working mesh ≈ posing the full Anny mesh (weights carried by the barycentric map)."""
    from hmc_usd.data.anny_chars import pose_world, skin
    from hmc_usd.data.characters import full_rig, reduce_rig
    from hmc_usd.geometry.coarsen import map_to_surface
    from hmc_usd.geometry.mesh import TriMesh
    from hmc_usd.structures import SkinnedCharacter

    rig = full_rig("human", 3)
    ch = reduce_rig(rig, HUMAN, 1200)
    delta, root = _poses(2, 5)
    rot = delta @ rig.bind_world[:, :3, :3]
    full_body = rig
    work_body = SkinnedCharacter(ch.vertices.astype(np.float64), ch.faces, ch.weights.astype(np.float64),
                                 ch.joint_names, ch.parents, ch.bind_world, rig.bone_tails)
    world = pose_world(full_body, rot, np.tile(rig.bind_world[0, :3, 3], (2, 1)))
    bary, _ = map_to_surface(ch.vertices.astype(np.float64), TriMesh(rig.rest_vertices, rig.faces))
    full_posed = skin(full_body, world)
    work_posed = skin(work_body, world)
    for t in range(2):
        err = np.linalg.norm(work_posed[t] - bary @ full_posed[t], axis=1)
        assert np.percentile(err, 99) < 0.01 and err.max() < 0.03  # metres


@pytest.mark.slow
def test_accessories_move_with_their_bones(bank):
    ch = bank[STYLIZED]
    hat = ch.piece == ch.piece_names.index("hat")
    head = ch.joint_names.index("Head")
    np.testing.assert_allclose(ch.weights[hat, head], 1.0, atol=1e-5)
    delta, root = _poses(2, 3)
    posed, g = bank.pose(STYLIZED, delta, root)
    rest = bank.rest[STYLIZED][hat].double()
    for t in range(2):
        m = g[t, head].double()
        np.testing.assert_allclose(posed[t][hat].double(), rest @ m[:3, :3].T + m[:3, 3], atol=1e-5)
    # The skirt follows the hips/legs: its weights live on Hips, LowerBack and the leg chains only.
    skirt = ch.piece == ch.piece_names.index("skirt")
    used = {ch.joint_names[j] for j in np.flatnonzero(ch.weights[skirt].max(0) > 0.01)}
    assert used and all(n in ("Hips", "LowerBack", "Spine") or "Leg" in n or "Hip" in n for n in used), used


@pytest.mark.slow
def test_loader_samples_and_determinism(bank):
    from hmc_usd.training.dataset import RetargetSamples

    pb = _synthetic_pose_bank(bank[HUMAN].joint_names)
    ds = RetargetSamples("train", bank=bank, pose_bank=pb, seed=3, poses_per_sample=2, random_fraction=0.3)
    a = ds.fixed(12)
    b = RetargetSamples("train", bank=bank, pose_bank=pb, seed=3, poses_per_sample=2, random_fraction=0.3).fixed(12)
    kinds = {s["kind"] for s in a}
    assert kinds <= {"paired", "self", "unpaired"} and "paired" in kinds
    for s, t in zip(a, b):
        assert (s["source"], s["target"], s["kind"]) == (t["source"], t["target"], t["kind"])
        torch.testing.assert_close(s["source_posed"], t["source_posed"])
        vs, vt = len(bank[s["source"]].vertices), len(bank[s["target"]].vertices)
        assert s["source_posed"].shape == (2, vs, 3) and s["source_rest"].shape == (vs, 3)
        assert s["target_rest"].shape == (vt, 3)
        if s["kind"] == "unpaired":
            assert s["target_posed"] is None and s["source"] != s["target"]
        else:
            assert s["target_posed"].shape == (2, vt, 3)
        if s["kind"] == "self":
            assert s["source"] == s["target"]
        if s["kind"] == "paired":
            assert s["source"] != s["target"]
            ref, _ = bank.pose(s["target"], *_pose_of(ds, s))
            torch.testing.assert_close(s["target_posed"], ref)
        # Normalised rest: height 1, centred.
        r = s["target_rest"]
        assert abs(float(r[:, 1].max() - r[:, 1].min()) - 1) < 1e-5
    # Only the split's clips are used: the test clip never appears in train samples.
    assert all(splits.TEST_CLIPS[0] not in (s["pose"]["clip"] if isinstance(s["pose"]["clip"], list) else [])
               for s in a)
    levels = bank.graph_levels(HUMAN)
    assert [lv.n_vertices for lv in levels] == [len(bank[HUMAN].vertices), len(bank[HUMAN].coarse_vertices)]


def _pose_of(ds, s):
    """Recover a sample's pose from its source transforms: delta_j = R_j B_jᵀ (world, un-normalised)."""
    src = ds.bank[s["source"]]
    g = ds.bank.norm[s["source"]].invert_transforms(s["source_transforms"].double().numpy())
    world = g @ src.bind_world[None]
    from hmc_usd.data.poses import motion_to_pose

    return motion_to_pose(world, src.bind_world, src.joint_names)


def test_splits_are_disjoint_and_fixed():
    tr, va, te = (set(splits.characters(s)) for s in splits.SPLITS)
    assert not (tr & va) and not (tr & te) and not (va & te)
    assert len(tr) == 256 and len(va) == 32 and len(te) == 32
    assert "human_0009" in te and "stylized_0018" in va and "human_0000" in tr
    clips = [f"cmu_classic/{c}" for c in ("02_02", "03_03", "10_01", "12_03")]
    assert splits.clips("test", clips) == ["cmu_classic/12_03"]
    assert splits.clips("val", clips) == ["cmu_classic/03_03"]
    assert set(splits.TEST_CLIPS).isdisjoint(splits.VAL_CLIPS)


@pytest.mark.slow
def test_deeper_hierarchy_keeps_the_cached_levels(bank):
    """k_levels=2 adds a level below the cached two, as inference's build_hierarchy step would make it
    (decimate the coarse level at 0.6; ε edges at 1 % of the working mesh's height)."""
    from hmc_usd.geometry.coarsen import decimate
    from hmc_usd.geometry.graph import mesh_graph
    from hmc_usd.geometry.mesh import TriMesh

    cached = bank.level_data(HUMAN)
    deep = bank.level_data(HUMAN, k_levels=2)
    assert len(cached) == 2 and len(deep) == 3
    assert len(bank.level_data(HUMAN, k_levels=1)) == 2  # not deeper than the cache: the cached levels
    for a, b in zip(cached, deep[:2]):
        np.testing.assert_array_equal(a.vertices, b.vertices)
        assert (a.graph != b.graph).nnz == 0
    ch = bank[HUMAN]
    coarse = TriMesh(ch.coarse_vertices.astype(np.float64), ch.coarse_faces.astype(np.int64))
    level2 = decimate(coarse.clean(merge_duplicates=False).mesh, 0.6)
    np.testing.assert_allclose(deep[2].vertices, bank.norm[HUMAN].apply(level2.vertices), atol=1e-6)
    height0 = TriMesh(ch.vertices.astype(np.float64), ch.faces.astype(np.int64)).height
    ref_graph = mesh_graph(level2, eps=0.01, scale=height0)
    assert deep[2].graph.shape == ref_graph.shape and abs(deep[2].graph - ref_graph).max() < 1e-12
    assert deep[1].a_inv.shape == (len(deep[1].vertices), len(deep[2].vertices))
    np.testing.assert_allclose(np.asarray(deep[1].a_inv.sum(1)).ravel(), 1.0, atol=1e-6)
    levels = bank.graph_levels(HUMAN, k_levels=2)
    assert [lv.n_vertices for lv in levels] == [len(d.vertices) for d in deep]
    assert bank.graph_levels(HUMAN, k_levels=1) is bank.graph_levels(HUMAN)
    # replacing the character drops every cached hierarchy of it, deeper ones included
    bank.add(ch)
    assert not any(k == HUMAN or (isinstance(k, tuple) and k[0] == HUMAN)
                   for cache in (bank._levels, bank._graph_levels) for k in cache)
