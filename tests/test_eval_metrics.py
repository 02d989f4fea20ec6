"""PMD and jitter against hand computations and naive loops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmc_usd.eval.metrics import jitter, jitter_ratio, mesh_height, pmd, vertex_errors
from hmc_usd.methods import get_method


def _naive_pmd(pred, gt, h):
    total, n = 0.0, 0
    for t in range(len(pred)):
        for i in range(len(pred[t])):
            d = pred[t][i] - gt[t][i]
            total += math.sqrt(float(d @ d)) / h
            n += 1
    return total / n


def test_identical_meshes_have_zero_pmd():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(5, 40, 3))
    assert pmd(gt, gt.copy()) == 0.0
    assert pmd(gt[0], gt[0]) == 0.0


def test_pmd_matches_naive_loop():
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(4, 30, 3))
    pred = gt + rng.normal(scale=0.1, size=gt.shape)
    h = 1.7
    assert pmd(pred, gt, height=h) == pytest.approx(_naive_pmd(pred, gt, h), rel=1e-12)
    # Default height: Y extent of gt's first frame.
    h0 = gt[0, :, 1].max() - gt[0, :, 1].min()
    assert pmd(pred, gt) == pytest.approx(_naive_pmd(pred, gt, h0), rel=1e-12)


def test_pmd_invariant_to_vertex_order_with_correspondence():
    rng = np.random.default_rng(2)
    gt = rng.normal(size=(3, 50, 3))
    pred = gt + rng.normal(scale=0.05, size=gt.shape)
    perm = rng.permutation(50)
    assert pmd(pred[:, perm], gt[:, perm], height=2.0) == pytest.approx(pmd(pred, gt, height=2.0), rel=1e-12)
    # Without the correspondence applied to both, the number changes (the test can fail).
    assert pmd(pred[:, perm], gt, height=2.0) > 10 * pmd(pred, gt, height=2.0)


def test_pmd_is_scale_invariant_through_height():
    rng = np.random.default_rng(3)
    gt = rng.normal(size=(2, 20, 3))
    pred = gt + 0.01
    assert pmd(100 * pred, 100 * gt) == pytest.approx(pmd(pred, gt), rel=1e-12)


def test_rest_pose_baseline_hand_computation():
    # A 2-vertex "character" of height 2 (Y from 0 to 2); ground truth frames
    # move it by known offsets.  The rest-pose baseline predicts the rest mesh.
    rest = np.array([[0.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    gt = np.stack([rest, rest + [3.0, 0.0, 4.0], rest + [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    out = get_method("rest-pose").retarget(rest, np.zeros((0, 3), int), gt, rest, np.zeros((0, 3), int))
    # Distances: frame 0 → 0, 0; frame 1 → 5, 5; frame 2 → 0, 1.  Mean 11/6, over height 2.
    assert pmd(out.points, gt, height=mesh_height(rest)) == pytest.approx(11.0 / 6.0 / 2.0, rel=1e-12)
    np.testing.assert_allclose(vertex_errors(out.points, gt, 2.0), [[0, 0], [2.5, 2.5], [0, 0.5]])


@pytest.mark.parametrize(
    "pred_shape, gt_shape",
    [((3, 10, 3), (3, 11, 3)), ((2, 10, 3), (3, 10, 3)), ((10, 3), (11, 3)), ((3, 10, 2), (3, 10, 2))],
)
def test_mismatched_shapes_fail_loudly(pred_shape, gt_shape):
    with pytest.raises(ValueError, match="shape"):
        pmd(np.zeros(pred_shape), np.ones(gt_shape), height=1.0)


def test_bad_height_fails():
    with pytest.raises(ValueError, match="height"):
        pmd(np.zeros((4, 3)), np.zeros((4, 3)), height=0.0)
    with pytest.raises(ValueError, match="zero extent"):
        pmd(np.zeros((4, 3)), np.zeros((4, 3)))


def test_jitter_hand_computation():
    # One vertex at x = t² : second difference is 2 every frame.
    t = np.arange(6, dtype=float)
    p = np.zeros((6, 1, 3))
    p[:, 0, 0] = t**2
    assert jitter(p) == pytest.approx(2.0)
    # Linear motion has no jitter; fewer than 3 frames gives 0.
    q = np.zeros((6, 2, 3))
    q[:, :, 2] = t[:, None] * 0.3
    assert jitter(q) == pytest.approx(0.0, abs=1e-12)
    assert jitter(p[:2]) == 0.0


def test_jitter_ratio():
    rng = np.random.default_rng(4)
    gt = np.cumsum(rng.normal(size=(10, 5, 3)), axis=0)
    assert jitter_ratio(gt, gt) == pytest.approx(1.0)
    assert jitter_ratio(2 * gt, gt) == pytest.approx(2.0)
    assert math.isnan(jitter_ratio(gt, np.zeros_like(gt)))
    with pytest.raises(ValueError, match="shape"):
        jitter_ratio(gt[:, :4], gt)
