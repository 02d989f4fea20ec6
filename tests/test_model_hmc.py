"""HMC hierarchy: shapes, gradients to every level, ablations, losses, a tiny overfit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from hmc_usd.model.graph_tensors import build_levels
from hmc_usd.model.hmc import HMC, HMCConfig
from hmc_usd.model.lbs import lbs
from hmc_usd.model.losses import (
    LossWeights,
    cycle_loss,
    edge_length_loss,
    hmc_loss,
    joint_pair_loss,
    level_weights,
    skinning_gt_kl,
    skinning_level_kl,
    skinning_pair_kl,
)
from toy import bend, toy_character

RES = [(10, 9), (8, 7), (6, 5)]
TINY = dict(widths=(8, 16, 16), hidden=16, code_dim=16, decoder_hidden=16, parts=6, part_embed=4)


def _pair(levels, packed=1):
    res = RES[: levels + 1]
    src = build_levels([toy_character(res, radius=0.15 + 0.02 * i) for i in range(packed)])
    tgt = build_levels([toy_character(res, radius=0.22 + 0.02 * i, height=0.8) for i in range(packed)])
    return src, tgt


def _bent(levels, angle):
    return torch.from_numpy(bend(levels[0].rest.double().numpy(), angle)).float()


def _joints(levels):
    out = []
    for lev in levels:
        w = torch.sigmoid(20 * lev.rest[:, 1:2])
        out.append(torch.cat([1 - w, w], 1))
    return out


@pytest.mark.parametrize("K", [0, 1, 2])
@pytest.mark.parametrize("packed", [1, 2])
def test_hierarchy_shapes_and_gradients_reach_every_level(K, packed):
    torch.manual_seed(K)
    src, tgt = _pair(K, packed)
    model = HMC(HMCConfig(levels=K, **TINY))
    assert len(model.layers) == K + 1
    poses = torch.stack([_bent(src, 0.4), _bent(src, -0.7), _bent(src, 0.1)])
    out = model(src, poses, tgt)
    P = TINY["parts"]
    assert len(out.levels) == K + 1
    for k, o in enumerate(out.levels):
        n = tgt[k].n_vertices
        assert o.vertices.shape == (3, n, 3)
        assert o.weights.shape == (n, P)
        assert o.transforms.shape == (3, packed, P, 4, 4)
        assert o.handle_weights.shape == (n, P * (K + 1 - k))
        assert o.handle_transforms.shape == (3, packed, P * (K + 1 - k), 4, 4)
        torch.testing.assert_close(o.handle_weights.sum(1), torch.ones(n), atol=1e-5, rtol=0)
    # the level-0 output is exactly one flat LBS with P(K+1) handles (the UsdSkel rig)
    w, m = out.final_handles()
    assert w.shape == (tgt[0].n_vertices, P * (K + 1))
    assert m.shape == ((3, P * (K + 1), 4, 4) if packed == 1 else (3, packed, P * (K + 1), 4, 4))
    torch.testing.assert_close(lbs(tgt[0].rest, w, m, tgt[0]), out.levels[0].vertices, atol=1e-5, rtol=0)
    gt = torch.stack([_bent(tgt, 0.4), _bent(tgt, -0.7), _bent(tgt, 0.1)])
    # The decoders' last layers start at zero (identity motion), which blocks gradients to the
    # encoders on the very first step only; perturb them as after one optimiser step.
    with torch.no_grad():
        for layer in model.layers:
            layer.dec.mlp[-1].weight.normal_(0.0, 0.01)
    se, te = model.encode(src), model.encode(tgt)
    loss, terms = hmc_loss(model, model.retarget(se, poses, te), se, te, gt, 0.3)
    loss.backward()
    for k, layer in enumerate(model.layers):
        for name, p in layer.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), f"level {k} {name}"
            assert p.grad.abs().sum() > 0, f"no gradient reaches level {k} {name}"


@pytest.mark.parametrize("cfg", [dict(hr=False), dict(refine=False), dict(source_residual=False), dict(levels=0)])
def test_ablation_configs_run(cfg):
    torch.manual_seed(0)
    K = cfg.get("levels", 2)
    c = HMCConfig(**{"levels": K, **TINY, **cfg})
    model = HMC(c)
    src, tgt = _pair(K)
    poses = _bent(src, 0.5)[None]
    out = model(src, poses, tgt)
    assert [o.vertices.shape for o in out.levels] == [(1, lev.n_vertices, 3) for lev in tgt]
    if cfg.get("hr") is False:
        assert len(model.layers) == 1
        # w/o HR: finer outputs are the coarse result lifted by A_inv
        for k in range(K):
            torch.testing.assert_close(out.levels[k].vertices, tgt[k].a_inv @ out.levels[k + 1].vertices)
        assert out.levels[0].weights is None and out.levels[0].handle_weights.shape[1] == c.parts
    if cfg.get("refine") is False:
        k = 0
        own = lbs(tgt[k].rest, out.levels[k].weights, out.levels[k].transforms, tgt[k])
        expect = (1 - c.r) * own + c.r * (tgt[k].a_inv @ out.levels[k + 1].vertices)
        torch.testing.assert_close(out.levels[k].vertices, expect)
    se, te = model.encode(src), model.encode(tgt)
    loss, _ = hmc_loss(model, model.retarget(se, poses, te), se, te, _bent(tgt, 0.5)[None], 0.5)
    loss.backward()
    assert all(p.grad is not None for p in model.parameters())
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_target_encoding_reused_and_frames_batched():
    """Per-frame results do not depend on how frames are batched (target encoded once)."""
    torch.manual_seed(1)
    src, tgt = _pair(1)
    model = HMC(HMCConfig(levels=1, **TINY)).eval()
    poses = torch.stack([_bent(src, a) for a in np.linspace(-1, 1, 6)])
    with torch.no_grad():
        se, te = model.encode(src), model.encode(tgt)
        whole = model.retarget(se, poses, te).levels[0].vertices
        parts = torch.cat([model.retarget(se, poses[i : i + 2], te).levels[0].vertices for i in range(0, 6, 2)])
    torch.testing.assert_close(whole, parts, atol=1e-5, rtol=0)


@pytest.mark.parametrize("cfg", [dict(levels=1), dict(levels=1, hr=False), dict(levels=0)])
def test_an_encoding_without_codes_gets_the_same_codes_later(cfg):
    """encode(codes=False) then with_codes is encode: the same skinning, joints and codes, bit for bit."""
    torch.manual_seed(2)
    src, _ = _pair(cfg["levels"])
    model = HMC(HMCConfig(**cfg, **TINY)).eval()
    with torch.no_grad():
        full, bare = model.encode(src), model.encode(src, codes=False)
        assert all(c is None for c in bare.rest_codes)
        model.with_codes(bare)
    for a, b in zip(full.rest_codes, bare.rest_codes):
        assert (a is None) == (b is None)
        if a is not None:
            assert torch.equal(a, b)
    for a, b in zip(full.weights, bare.weights):
        assert (a is None and b is None) or torch.equal(a, b)


def test_untrained_model_copies_source_part_motion():
    """Zero-initialised decoder + source residual: a rigid source motion transfers exactly."""
    torch.manual_seed(2)
    src, tgt = _pair(1)
    model = HMC(HMCConfig(levels=1, **TINY))
    shift = torch.tensor([0.1, -0.2, 0.05])
    with torch.no_grad():
        out = model(src, (src[0].rest + shift)[None], tgt)
    torch.testing.assert_close(out.levels[0].vertices[0], tgt[0].rest + shift, atol=1e-4, rtol=0)


TREE = (-1, 0, 1, 0, 3)  # 5 of TINY's 6 parts form a tree, part 5 stays free


def _with(model, **changes):
    """Same weights, other weightless settings."""
    other = HMC(HMCConfig.from_dict({**model.config.to_dict(), **changes}))
    other.load_state_dict(model.state_dict())
    return other.eval()


@pytest.mark.parametrize("K", [0, 1])
def test_fk_and_hip_travel_keep_reconstruction_exact(K):
    """S = T: the FK shift and the travel correction vanish, so rec. equals the plain decoder's."""
    torch.manual_seed(5)
    src, _ = _pair(K, packed=2)
    base = HMC(HMCConfig(levels=K, **TINY)).eval()
    with torch.no_grad():
        for layer in base.layers:
            layer.dec.mlp[-1].weight.normal_(0.0, 0.02)
    poses = torch.stack([_bent(src, 0.7), _bent(src, -0.4)])
    with torch.no_grad():
        ref = base(src, poses, src).levels[0].vertices
        for cfg in (dict(root_travel="hip"), dict(translation="fk", part_parents=TREE),
                    dict(translation="fk", part_parents=TREE, root_travel="hip")):
            got = _with(base, **cfg)(src, poses, src).levels[0].vertices
            torch.testing.assert_close(got, ref, atol=1e-5, rtol=0)
        # the same with the joint LBS fit of the source motion, which reconstructs better than Kabsch
        ref_lbs = _with(base, source_fit="lbs")(src, poses, src).levels[0].vertices
        got = _with(base, source_fit="lbs", translation="fk", part_parents=TREE, root_travel="hip")(src, poses, src)
        torch.testing.assert_close(got.levels[0].vertices, ref_lbs, atol=1e-5, rtol=0)
    # zero-init decoder: the output is the source fit's own LBS, never worse than Kabsch's (an untrained
    # predictor's blended parts fall back to it; peaked ones fit better, see test_model_kinematics)
    untrained = HMC(HMCConfig(levels=K, **TINY)).eval()
    with torch.no_grad():
        errs = {f: float((_with(untrained, source_fit=f)(src, poses, src).levels[0].vertices - poses).norm(dim=-1).mean())
                for f in ("kabsch", "lbs")}
    assert errs["lbs"] <= errs["kabsch"] + 1e-6, errs


@pytest.mark.parametrize("cfg", [dict(root_travel="hip"), dict(root_travel="hip", translation="fk", part_parents=TREE)])
def test_hip_travel_scales_root_motion_by_the_root_heights(cfg):
    """An untrained model copies a rigid shift s; with hip travel the target moves by ρ s."""
    torch.manual_seed(6)
    src, tgt = _pair(1)
    model = HMC(HMCConfig(levels=1, **TINY, **cfg)).eval()
    shift = torch.tensor([0.1, -0.05, 0.2])
    with torch.no_grad():
        se, te = model.encode(src), model.encode(tgt)
        out = model.retarget(se, (src[0].rest + shift)[None], te)
    # ρ from scratch: the root's height above the lowest vertex, on each rest mesh at the coarsest level
    def root_height(levels, enc):
        lev, w = levels[-1], enc.weights[-1]
        if cfg.get("translation") == "fk":
            kids = [j for j, p in enumerate(TREE) if p == 0]
            pts = [(w[:, j] * w[:, 0]) @ lev.rest / (w[:, j] * w[:, 0]).sum() for j in kids]
            top = torch.stack(pts).mean(0)
        else:
            top = w[:, 0] @ lev.rest / w[:, 0].sum()
        return float(top[1] - lev.rest[:, 1].min())
    rho = root_height(tgt, te) / root_height(src, se)
    assert abs(rho - 1.0) > 0.05  # the toy pair differs in proportions
    assert float(te.root_height[0] / se.root_height[0]) == pytest.approx(rho, rel=1e-4)
    torch.testing.assert_close(out.levels[0].vertices[0], tgt[0].rest + rho * shift, atol=1e-4, rtol=0)


def test_fk_moves_children_through_the_targets_own_joints():
    """Same bend on a source and a longer target: FK carries the upper part further than copying does."""
    torch.manual_seed(7)
    res = RES[:1]
    src = build_levels([toy_character(res, radius=0.15, height=1.0)])
    tgt = build_levels([toy_character(res, radius=0.15, height=1.6)])
    # two hard parts split at mid-height (a hinge), so the tree (-1, 0) is exact
    def hard(levels):
        y = levels[0].rest[:, 1]
        return torch.nn.functional.one_hot((y > 0).long(), 2).float()
    cfg = dict(TINY, parts=2)
    plain = HMC(HMCConfig(levels=0, **cfg)).eval()
    fk = _with(plain, translation="fk", part_parents=(-1, 0))
    gt = _bent(tgt, 0.8)[None]
    errs = {}
    for name, m in (("copy", plain), ("fk", fk)):
        for layer in m.layers:
            layer.skinning = lambda level, rest=None, _h=hard: _h([level])  # ground-truth parts
        with torch.no_grad():
            out = m(src, _bent(src, 0.8)[None], tgt)
        errs[name] = float((out.levels[0].vertices - gt).norm(dim=-1).mean())
    assert errs["fk"] < 0.5 * errs["copy"], errs


def test_fk_shift_ignores_a_joint_error_both_characters_share():
    """The premise of joint_pair_loss: FK(target joints) − FK(source joints) with the same rotations
    does not see a joint offset common to both characters (exactly, with copied root travel)."""
    torch.manual_seed(11)
    src, tgt = _pair(1)
    model = _with(HMC(HMCConfig(levels=1, **TINY)).eval(), translation="fk", part_parents=(-1, 0, 1))
    pose = _bent(src, 0.7)[None]
    bias = torch.tensor([[0.03, -0.05, 0.02], [-0.04, 0.01, 0.06], [0.02, 0.03, -0.05]])
    with torch.no_grad():
        se, te = model.encode(src), model.encode(tgt)
        base = model.retarget(se, pose, te).levels[0].vertices

        def moved(enc, b):
            return dataclasses.replace(enc, joints=[q + b for q in enc.joints])

        shared = model.retarget(moved(se, bias), pose, moved(te, bias)).levels[0].vertices
        target_only = model.retarget(se, pose, moved(te, bias)).levels[0].vertices
    assert (shared - base).abs().max() < 1e-5
    assert (target_only - base).norm(dim=-1).mean() > 1e-3


def test_joint_pair_loss_against_a_loop():
    gen = torch.Generator().manual_seed(5)
    qs, js, qt, jt = (torch.randn(2, 4, 3, generator=gen) for _ in range(4))
    ref = np.mean([np.linalg.norm((qt[s, j] - jt[s, j]) - (qs[s, j] - js[s, j]))
                   for s in range(2) for j in range(4)])
    assert abs(float(joint_pair_loss(qs, js, qt, jt)) - ref) < 1e-6
    bias = torch.randn(2, 4, 3, generator=gen)
    assert float(joint_pair_loss(js + bias, js, jt + bias, jt)) < 1e-6  # a shared error costs nothing
    with pytest.raises(ValueError, match="joint points"):
        joint_pair_loss(qs, js, qt[:, :3], jt)


def test_sharpened_rotation_fit_finds_the_rigid_cores_rotation():
    """Soft weights across a hinge bias the Kabsch rotation towards the parent's; w^p fits the core."""
    torch.manual_seed(8)
    lev = build_levels([toy_character(RES[:1], radius=0.15)])[0]
    y = lev.rest[:, 1:2]
    w = torch.cat([1 - torch.sigmoid(12 * y), torch.sigmoid(12 * y)], 1)  # wide blend zone at y = 0
    angle = 0.9
    c, s = np.cos(angle), np.sin(angle)
    rot = torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float32)  # the upper part turns about the hinge at the origin
    posed = (w[:, :1] * lev.rest + w[:, 1:] * (lev.rest @ rot.T))[None]  # exact two-bone LBS
    errs = {}
    for p in (1.0, 4.0):
        layer = HMC(HMCConfig(levels=0, **dict(TINY, parts=2), rotation_sharpness=p)).layers[0]
        r, t, _ = layer.source_motion(lev, posed, w)
        errs[p] = float(torch.linalg.matrix_norm(r[0, 0, 1] - rot))
        if p == 1.0:
            t_plain = t
        else:
            torch.testing.assert_close(t, t_plain)  # centroid motion is not sharpened
    assert errs[4.0] < 0.5 * errs[1.0], errs


def test_joint_head_reaches_the_encodings_joint_points():
    """A non-zero joint head changes enc.joints exactly as joint_points(..., logits=head(level))."""
    from hmc_usd.model.kinematics import joint_points

    torch.manual_seed(9)
    src, _ = _pair(1, packed=2)
    model = HMC(HMCConfig(levels=1, translation="fk", part_parents=TREE, joint_regressor=True, **TINY)).eval()
    with torch.no_grad():
        plain = [q.clone() for q in model.encode(src).joints]
        for layer in model.layers:
            layer.joint_head.mlp[-1].weight.normal_(0.0, 0.5)
        enc = model.encode(src)
    for k in range(2):
        assert (enc.joints[k] - plain[k]).abs().max() > 1e-4
        with torch.no_grad():
            ref = joint_points(src[k].rest, enc.weights[k], src[k], TREE, logits=model.layer(k).joint_logits(src[k]))
        torch.testing.assert_close(enc.joints[k], ref)


def test_coarsest_joint_source_gives_every_level_the_coarse_joints():
    """joint_source="coarsest": every level's FK runs through the coarsest level's own joint estimate;
    S = T still reconstructs exactly as without FK."""
    torch.manual_seed(10)
    src, tgt = _pair(1, packed=2)
    own = HMC(HMCConfig(levels=1, translation="fk", part_parents=TREE, joint_regressor=True, **TINY)).eval()
    with torch.no_grad():
        for layer in own.layers:
            layer.joint_head.mlp[-1].weight.normal_(0.0, 0.5)
            layer.dec.mlp[-1].weight.normal_(0.0, 0.02)
    shared = _with(own, joint_source="coarsest")
    poses = torch.stack([_bent(src, 0.6), _bent(src, -0.3)])
    with torch.no_grad():
        mine, theirs = own.encode(tgt), shared.encode(tgt)
        torch.testing.assert_close(theirs.joints[0], mine.joints[1])
        torch.testing.assert_close(theirs.joints[1], mine.joints[1])
        assert (mine.joints[0] - mine.joints[1]).abs().max() > 1e-4  # so the test can tell them apart
        a, b = own(src, poses, tgt).levels[0].vertices, shared(src, poses, tgt).levels[0].vertices
        assert (a - b).abs().max() > 1e-5
        plain = _with(own, translation="decoder")(src, poses, src).levels[0].vertices
        torch.testing.assert_close(shared(src, poses, src).levels[0].vertices, plain, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="joint_source must be"):
        HMC(HMCConfig(joint_source="finest", **TINY))


def test_translation_settings_are_validated():
    with pytest.raises(ValueError, match="needs part_parents"):
        HMC(HMCConfig(translation="fk", **TINY))
    with pytest.raises(ValueError, match="translation must be"):
        HMC(HMCConfig(translation="kinematic", **TINY))
    with pytest.raises(ValueError, match="root_travel must be"):
        HMC(HMCConfig(root_travel="feet", **TINY))
    with pytest.raises(ValueError, match="source_fit must be"):
        HMC(HMCConfig(source_fit="svd", **TINY))
    with pytest.raises(ValueError, match="parents must come first"):
        HMC(HMCConfig(translation="fk", part_parents=(0, -1), **TINY))
    with pytest.raises(ValueError, match="joint_regressor needs part_parents"):
        HMC(HMCConfig(joint_regressor=True, **TINY))
    with pytest.raises(ValueError, match="rotation_sharpness must be > 0"):
        HMC(HMCConfig(rotation_sharpness=0.0, **TINY))
    with pytest.raises(ValueError, match="applies to source_fit='kabsch' only"):
        HMC(HMCConfig(rotation_sharpness=2.0, source_fit="lbs", **TINY))
    cfg = HMCConfig(translation="fk", part_parents=TREE, joint_regressor=True, rotation_sharpness=4.0, **TINY)
    assert HMCConfig.from_dict(cfg.to_dict()) == HMC(cfg).config


def test_level_weights_schedule():
    assert level_weights(0.0, 0) == [1.0]
    np.testing.assert_allclose(level_weights(0.0, 1), [0.4, 0.6])
    np.testing.assert_allclose(level_weights(1.0, 1), [0.6, 0.4])
    np.testing.assert_allclose(level_weights(0.5, 2), [0.5, 0.25, 0.25])
    np.testing.assert_allclose(level_weights(0.9, 1, varied=False), [0.5, 0.5])
    assert abs(sum(level_weights(0.37, 3)) - 1) < 1e-12


def test_skinning_losses_are_zero_for_consistent_weights_and_positive_otherwise():
    src, tgt = _pair(1)
    # hard two-joint skinning (lower / upper half)
    js = [torch.nn.functional.one_hot((lev.rest[:, 1] > 0).long(), 2).float() for lev in src]
    jt = [torch.nn.functional.one_hot((lev.rest[:, 1] > 0).long(), 2).float() for lev in tgt]
    # weights equal to the joint skinning are consistent across characters
    assert skinning_pair_kl(js[0], src[0], jt[0], tgt[0], js[0], jt[0]) < 1e-6
    assert skinning_gt_kl(jt[0], tgt[0], jt[0]) < 1e-6
    flipped = jt[0].flip(1)
    assert skinning_pair_kl(js[0], src[0], flipped, tgt[0], js[0], jt[0]) > 0.5
    lifted = tgt[0].a_inv @ jt[1]
    assert skinning_level_kl(lifted, tgt[0], jt[1]) < 1e-6
    assert skinning_pair_kl(js[0], src[0], jt[0], tgt[0]) < 0.05  # part-mass fallback: similar halves
    assert skinning_level_kl(flipped, tgt[0], jt[1]) > 0.5


def test_edge_length_loss_zero_for_rigid_motion():
    _, tgt = _pair(0)
    r = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(0)))[0]
    moved = (tgt[0].rest @ r.T + 1.0)[None]
    assert edge_length_loss(moved, tgt[0]) < 1e-5
    assert edge_length_loss(tgt[0].rest[None] * 1.1, tgt[0]) > 1e-3


def test_cycle_loss_runs_and_backpropagates():
    torch.manual_seed(3)
    src, tgt = _pair(1)
    model = HMC(HMCConfig(levels=1, **TINY))
    se, te = model.encode(src), model.encode(tgt)
    loss = cycle_loss(model, se, model.pose_pyramid(src, _bent(src, 0.6)[None]), te)
    loss.backward()
    assert torch.isfinite(loss) and model.layers[0].dec.mlp[-1].weight.grad.abs().sum() > 0


@pytest.mark.slow
def test_tiny_model_overfits_one_pair():
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny ops: one thread is faster on a shared 2-core machine
    try:
        src, tgt = _pair(1)
        pose, gt = _bent(src, 1.0)[None], _bent(tgt, 1.0)[None]
        js, jt = _joints(src), _joints(tgt)
        model = HMC(HMCConfig(levels=1, widths=(16, 32, 32), hidden=32, code_dim=32, decoder_hidden=64, parts=8,
                              part_embed=8, source_residual=False))
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        weights = LossWeights(rigidity=0.0, skinning=0.1)
        history = []
        for it in range(200):
            se, te = model.encode(src), model.encode(tgt)
            loss, terms = hmc_loss(model, model.retarget(se, pose, te), se, te, gt, it / 200, weights, js, jt)
            opt.zero_grad()
            loss.backward()
            opt.step()
            history.append((loss.item(), terms["vert0"].item()))
    finally:
        torch.set_num_threads(threads)
    first, last = history[0], min(history[-10:])
    assert first[0] / last[0] > 10, (first, last)
    assert first[1] / last[1] > 3, (first, last)


def test_config_roundtrip_and_unknown_keys():
    c = HMCConfig(levels=2, widths=(8, 8, 8), refine=False)
    assert HMCConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="unknown"):
        HMCConfig.from_dict({"levels": 1, "bogus": 3})
    with pytest.raises(ValueError, match="levels"):
        HMC(HMCConfig(levels=1, **TINY))(*_pair(0)[:1], torch.zeros(1, 1, 3), _pair(0)[1])


def test_default_model_is_small_enough_to_ship():
    n = HMC(HMCConfig()).n_parameters()
    assert n * 4 < 20 * 2**20, n  # float32 checkpoint under 20 MB


def test_source_work_shared_between_targets_gives_the_same_result():
    """retarget(work=source_work(...)) is the plain retarget, for the target and for the source itself."""
    torch.manual_seed(0)
    model = HMC(HMCConfig(levels=1, **TINY)).eval()
    src_levels, tgt_levels = _pair(1)
    pose = torch.stack([_bent(src_levels, 0.3), _bent(src_levels, -0.5)])
    with torch.no_grad():
        src, tgt = model.encode(src_levels), model.encode(tgt_levels)
        work = model.source_work(src, pose)
        for target in (tgt, src):
            a = model.retarget(src, pose, target).levels[0]
            b = model.retarget(src, pose, target, work=work).levels[0]
            assert torch.equal(a.vertices, b.vertices) and torch.equal(a.handle_transforms, b.handle_transforms)


@pytest.mark.parametrize("rest_align", [False, True])
def test_rig_only_retarget_with_a_precomputed_alignment_gives_the_same_rig(rest_align):
    """retarget(align=pair_alignment(...), vertices=False) is the plain retarget's rig, without the vertices."""
    torch.manual_seed(1)
    model = HMC(HMCConfig(levels=1, translation="fk", part_parents=TREE, joint_regressor=True,
                          rest_align=rest_align, **TINY)).eval()
    src_levels, tgt_levels = _pair(1)
    pose = torch.stack([_bent(src_levels, 0.4), _bent(src_levels, -0.2)])
    with torch.no_grad():
        src, tgt = model.encode(src_levels), model.encode(tgt_levels)
        align = model.pair_alignment(src, tgt)
        assert (align is None) != rest_align
        full = model.retarget(src, pose, tgt)
        rig = model.retarget(src, pose, tgt, align=align, vertices=False)
        for a, b in zip(full.final_handles(), rig.final_handles()):
            assert torch.equal(a, b)
        assert all(lev.vertices is None for lev in rig.levels)
        assert all(lev.vertices is not None for lev in full.levels)
        if rest_align:  # another alignment (30° about z) changes the rig: the argument is used
            c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
            turn = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=align.dtype)
            other = model.retarget(src, pose, tgt, align=turn.expand_as(align).clone(), vertices=False)
            assert not torch.equal(other.final_handles()[1], full.final_handles()[1])
        with pytest.raises(ValueError, match="align"):
            model.retarget(src, pose, tgt, align="never")
