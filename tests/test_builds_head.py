"""The shipped heads: skinning and joint heads for builds of pieces and for re-posing rests, beside the default model."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

torch = pytest.importorskip("torch")

from hmc_usd.model.checkpoint import HEAD_PARTS, HEADS, load_default, load_head  # noqa: E402


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=3)
    return np.asarray(m.vertices) * (0.4, 1.0, 0.3), np.asarray(m.faces, dtype=np.int64)


def _build():
    """Eight separate boxes stacked into a figure: a build of pieces (none with half the vertices)."""
    verts, faces = [], []
    for i in range(8):
        b = trimesh.creation.box(extents=(0.3, 0.2, 0.2))
        b = b.subdivide().subdivide()
        verts.append(np.asarray(b.vertices) + (0.35 * (i % 2), 0.22 * (i // 2), 0.0))
        faces.append(np.asarray(b.faces) + sum(len(v) for v in verts[:-1]))
    return np.concatenate(verts), np.concatenate(faces).astype(np.int64)


@pytest.mark.parametrize("kind", sorted(HEADS))
def test_the_shipped_head_replaces_only_skinning_and_joint_heads(kind):
    model, _ = load_default()
    got = load_head(model, kind)
    assert got is not None, f"{HEADS[kind]}.pt missing or trained from other weights than hmc_default.pt"
    head, meta = got
    assert head.config is model.config and meta["sha256"]
    mine, theirs = model.state_dict(), head.state_dict()
    changed = {k.split(".")[2] for k in mine if not torch.equal(mine[k], theirs[k])}
    assert changed == set(HEAD_PARTS)


@pytest.mark.parametrize("kind", sorted(HEADS))
def test_a_head_from_other_weights_is_not_used(kind):
    model, _ = load_default()
    with torch.no_grad():
        next(p for n, p in model.named_parameters() if ".dec." in n).add_(1e-3)  # other decoder weights
    assert load_head(model, kind) is None


def test_an_unknown_head_is_refused():
    model, _ = load_default()
    with pytest.raises(ValueError, match="unknown head"):
        load_head(model, "quadrupeds")


def test_builds_get_the_head_and_other_characters_the_default():
    from hmc_usd.methods.hmc import HMCMethod

    m = HMCMethod()
    assert m.builds_model is not None and m.describe()["buildsModelChecksum"]
    build, smooth = _build(), _sphere()
    assert m._is_build(*build) and not m._is_build(*smooth)
    assert m._model_for(m._is_build(*build)) is m.builds_model
    assert m._model_for(m._is_build(*smooth)) is m.model
    # the build's skinning is the head's, the smooth character's the default model's
    lv_b, lv_s = m._prepared(*build)[3], m._prepared(*smooth)[3]
    with torch.no_grad():
        assert torch.equal(m._encoded(*build).weights[0], m.builds_model.encode(lv_b).weights[0])
        assert not torch.equal(m._encoded(*build).weights[0], m.model.encode(lv_b).weights[0])
        assert torch.equal(m._encoded(*smooth).weights[0], m.model.encode(lv_s).weights[0])


def test_builds_off_and_other_checkpoints_use_one_network(tmp_path):
    from hmc_usd.errors import BadInputError
    from hmc_usd.methods.hmc import HMCMethod
    from hmc_usd.model.checkpoint import default_paths, save_checkpoint

    off = HMCMethod(builds=False, rest_head=False)
    assert off.builds_model is None and off.describe()["buildsModelChecksum"] == ""
    assert off.rest_model is None and off.describe()["restModelChecksum"] == ""
    # the shipped file named as a checkpoint is the shipped weights: the heads go with it
    named = HMCMethod(checkpoint=str(default_paths()[0]), repose=True)
    assert named.builds_model is not None and named.rest_model is not None
    # the rest head re-poses rests: only with repose=true (off by default)
    assert HMCMethod().rest_model is None and HMCMethod().describe()["restModelChecksum"] == ""
    with pytest.raises(BadInputError, match="needs repose=true"):
        HMCMethod(rest_head=True)
    # the rest head re-poses rests: without rest_align it has nothing to do
    assert HMCMethod(rest_align=False, repose=True).rest_model is None
    model, _ = load_default()
    with torch.no_grad():
        next(p for n, p in model.named_parameters() if ".skin." in n).add_(1e-3)  # a fine-tune of the user's
    mine = tmp_path / "mine.pt"
    save_checkpoint(mine, model, meta={"working_vertices": 2500, "ratio": 0.6, "eps": 0.01})
    theirs = HMCMethod(checkpoint=str(mine))
    assert theirs.builds_model is None and theirs.rest_model is None  # its own heads are never replaced
    with pytest.raises(BadInputError, match="builds needs the shipped weights"):
        HMCMethod(checkpoint=str(mine), builds=True)
    with pytest.raises(BadInputError, match="rest_head needs the shipped weights"):
        HMCMethod(checkpoint=str(mine), rest_head="true")


def test_batch_resume_expects_the_checksums_the_method_records(tmp_path):
    from hmc_usd.batching import Job, expected_checksums
    from hmc_usd.methods.hmc import HMCMethod

    def job(**opts):
        return Job(stage="s.usda", target="/T", method="hmc", options=tuple(opts.items()), output=str(tmp_path / "o.usdc"))

    keys = ("modelChecksum", "buildsModelChecksum", "restModelChecksum", "jointRefinementChecksum")
    for opts in ({}, {"builds": False}, {"builds": "false"}, {"builds": 0}, {"rest_head": "no"},
                 {"builds": "0", "rest_head": False}, {"rest_align": "false"}, {"translation": "decoder"},
                 {"joint_refinement": "false"}, {"joint_refinement": True}):
        desc = HMCMethod(**opts).describe()
        assert expected_checksums(job(**opts)) == {k: desc[k] for k in keys}, opts


def test_both_characters_of_a_pair_take_the_builds_head_when_either_is_a_build():
    from hmc_usd.methods.hmc import HMCMethod

    m = HMCMethod(fallback=False, copy=False)  # smooth → smooth would take the copy route
    build, smooth = _build(), _sphere()
    frames = np.stack([smooth[0], smooth[0] + (0.02, 0.0, 0.0), smooth[0] * (1.0, 1.05, 1.0)])
    outs = m.retarget_many(smooth[0], smooth[1], frames, [build, smooth, build])
    assert [o.info["heads"] for o in outs] == ["builds head", "default heads", "builds head"]
    # the smooth source, paired with the build, is encoded by the builds head; alone by the default
    lv = m._prepared(*smooth)[3]
    with torch.no_grad():
        assert torch.equal(m._encoded(*smooth, True).weights[0], m.builds_model.encode(lv).weights[0])
        assert torch.equal(m._encoded(*smooth).weights[0], m.model.encode(lv).weights[0])
    # grouping by heads changes nothing per pair: each output is what retarget gives for it alone
    for out, target in zip(outs, [build, smooth, build]):
        alone = HMCMethod(fallback=False, copy=False).retarget(smooth[0], smooth[1], frames, *target)
        assert alone.info["heads"] == out.info["heads"]
        np.testing.assert_array_equal(out.part_transforms, alone.part_transforms)
        np.testing.assert_array_equal(out.part_weights, alone.part_weights)
    # a build source takes the builds head onto a smooth target too
    assert m.retarget(build[0], build[1], np.stack([build[0]] * 2), *smooth).info["heads"] == "builds head"
    # without a builds head every pair takes the default heads
    off = HMCMethod(fallback=False, builds=False)
    assert off.retarget(smooth[0], smooth[1], frames, *build).info["heads"] == "default heads"
