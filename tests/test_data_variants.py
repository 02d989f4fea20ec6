"""RetargetSamples with character variants (random rest poses, rigid builds, re-tessellations).

Uses two cached training characters (``hmc-usd data build``); skips when they are absent.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hmc_usd.data import splits
from hmc_usd.data.characters import character_dir


def _synthetic_pose_bank(joint_names, seed=0):
    from hmc_usd.data.poses import PoseBank

    rng = np.random.default_rng(seed)
    rv = rng.normal(size=(20, 31, 3))
    rv *= np.radians(40) * rng.random((20, 31, 1)) / np.linalg.norm(rv, axis=-1, keepdims=True)
    delta = Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(20, 31, 3, 3)
    clip_ids = [splits.clips("train", None)[0], splits.TEST_CLIPS[0]]
    return PoseBank(delta.astype(np.float32), (rng.normal(size=(20, 3)) * 0.1).astype(np.float32),
                    np.repeat([0, 1], 10).astype(np.int32), np.tile(np.arange(10), 2).astype(np.int32),
                    clip_ids, list(joint_names), 30.0, {c: {"frames": 10} for c in clip_ids})


@pytest.fixture(scope="module")
def bank():
    from hmc_usd.training.dataset import CharacterBank

    names = [n for n in splits.characters("train", "human")[:2] if (character_dir() / f"{n}.npz").is_file()]
    if len(names) < 2:
        pytest.skip(f"needs two cached training humans in {character_dir()}")
    return CharacterBank(names)


def _ds(bank, **kw):
    from hmc_usd.training.dataset import RetargetSamples

    pb = _synthetic_pose_bank(bank[bank.names[0]].joint_names)
    return RetargetSamples("train", kinds=("paired",), bank=bank, pose_bank=pb, random_fraction=0.0, seed=3, **kw)


def test_without_variants_samples_are_unchanged(bank):
    a = _ds(bank).fixed(6)
    b = _ds(bank, variants=()).fixed(6)
    c = _ds(bank, variants=("rigid",), variant_weights=(0.0,)).fixed(6)  # asked for, never drawn
    for x, y in zip(a, b):
        assert x["source"] == y["source"] and x["target"] == y["target"]
        assert torch.equal(x["source_posed"], y["source_posed"]) and torch.equal(x["target_posed"], y["target_posed"])
    assert all("+" not in s["source"] + s["target"] for s in a + c)


def test_variants_are_drawn_and_posed_with_their_ground_truth(bank):
    from hmc_usd.data.rest_poses import posed_world

    ds = _ds(bank, variants=("rest_pose", "rigid"), variant_weights=(0.5, 0.5), variant_versions=2)
    samples = ds.fixed(6)
    names = {s["source"] for s in samples} | {s["target"] for s in samples}
    assert any("+rest_pose" in n for n in names) and any("+rigid" in n for n in names)
    assert set(bank.names) == set(splits.characters("train", "human")[:2])  # variants are not listed
    for s in samples:
        for side in ("source", "target"):
            name = s[side]
            ch = bank[name]
            assert s[f"{side}_rest"].shape[0] == len(ch.vertices)
            assert len(bank.graph_levels(name)) == 2
            if "+rigid" in name:
                # one bone per piece: every edge keeps its rest length (normalised space)
                f = ch.faces.astype(np.int64)
                rest = s[f"{side}_rest"].double().numpy()
                posed = s[f"{side}_posed"].double().numpy()
                e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
                l0 = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
                lt = np.linalg.norm(posed[:, e[:, 0]] - posed[:, e[:, 1]], axis=-1)
                np.testing.assert_allclose(lt, np.broadcast_to(l0, lt.shape), rtol=1e-3, atol=1e-5)
    # a rest-posed variant takes the same world joints as its canonical character
    name = next(n for n in names if "+rest_pose" in n)
    base = name.split("+")[0]
    d = ds.poses.bank.delta[:3].astype(np.float64)
    r = ds.poses.bank.root[:3].astype(np.float64)
    np.testing.assert_allclose(posed_world(bank[name], d, r), posed_world(bank[base], d, r), atol=1e-9)
    # the bank poses it with its own bind (own_delta): its LBS of the same joint rotations
    from hmc_usd.data.rest_poses import posed_vertices

    posed, _ = bank.pose(name, d, r)
    want = bank.norm[name].apply(posed_vertices(bank[name], d, r).reshape(-1, 3)).reshape(posed.shape)
    np.testing.assert_allclose(posed.numpy(), want, atol=1e-4)


def test_remesh_variant_is_a_working_mesh(bank):
    n = bank.names[0]
    key = bank.variant(n, "remesh", 0)
    ch = bank[key]
    assert key == f"{n}+remesh0" and bank.variant(n, "remesh", 0) == key  # cached
    assert 200 < len(ch.vertices) <= len(bank[n].vertices) * 1.05
    np.testing.assert_allclose(ch.weights.sum(1), 1.0, atol=1e-5)
    with pytest.raises(ValueError):
        bank.variant(n, "voxel", 0)
    with pytest.raises(ValueError):
        _ds(bank, variants=("voxel",))


def test_train_config_variants_reach_the_training_and_validation_samples():
    from hmc_usd.training.loop import TrainConfig, _variant_args

    cfg = TrainConfig.from_dict({"variants": ["rigid", "remesh"], "variant_weights": [0.3, 0.2],
                                 "variant_versions": 2})
    assert cfg.variants == ("rigid", "remesh") and cfg.variant_weights == (0.3, 0.2)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg  # round-trips through config.json
    assert _variant_args(cfg) == {"variants": ("rigid", "remesh"), "variant_weights": (0.3, 0.2),
                                  "variant_versions": 2, "variant_kinds": None}
    kinds = TrainConfig.from_dict({"variants": ["rest_pose"], "variant_kinds": {"rest_pose": ["rest"]}})
    assert _variant_args(kinds)["variant_kinds"] == {"rest_pose": ("rest",)}
    assert _variant_args(TrainConfig()) == {}  # no variants: RetargetSamples gets no new keywords
    assert _variant_args(TrainConfig(variants=("rigid",)))["variant_weights"] is None  # its default, 0.2


def test_variant_kinds_limit_where_a_variant_is_drawn(bank):
    from hmc_usd.training.dataset import RetargetSamples

    pb = _synthetic_pose_bank(bank[bank.names[0]].joint_names)
    common = dict(bank=bank, pose_bank=pb, random_fraction=0.0, seed=5, kinds=("paired", "rest"),
                  kind_weights=(0.5, 0.5), variants=("rest_pose",), variant_weights=(1.0,), variant_versions=1)
    every = RetargetSamples("train", **common).fixed(12)
    limited = RetargetSamples("train", variant_kinds={"rest_pose": ("rest",)}, **common).fixed(12)
    assert {s["kind"] for s in every} == {"paired", "rest"}
    for a, b in zip(every, limited):
        assert a["kind"] == b["kind"]  # the same stream of kinds and pairs
        assert "+rest_pose" in a["source"] and "+rest_pose" in a["target"]
        assert ("+rest_pose" in b["source"]) == (b["kind"] == "rest")
        assert b["source"].split("+")[0] == a["source"].split("+")[0]
    with pytest.raises(ValueError, match="not drawn"):
        RetargetSamples("train", variant_kinds={"rigid": ("rest",)}, **common)
