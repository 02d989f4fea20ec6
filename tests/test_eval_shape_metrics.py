"""Piece strain and arm-bone direction error: vectorised against loop twins, and on cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hmc_usd.eval import metrics


def _two_boxes(gap=0.1):
    from hmc_usd.data.pieces import box_mesh

    va, fa = box_mesh([0, 0, 0], [1, 1, 1], subdivisions=1)
    vb, fb = box_mesh([1 + gap, 0, 0], [2 + gap, 1, 1], subdivisions=1)
    return np.concatenate([va, vb]), np.concatenate([fa, fb + len(va)]), len(va)


def test_piece_strain_rigid_motion_is_zero_and_stretch_is_known():
    v, f, na = _two_boxes()
    rng = np.random.default_rng(0)
    frames = []
    for t in range(4):
        rot = Rotation.random(random_state=t).as_matrix()
        p = v @ rot.T + rng.normal(size=3)
        p[na:] = v[na:] * np.array([1.0 + 0.1 * t, 1.0, 1.0])  # second box stretched along x by 10 % per frame
        frames.append(p)
    frames = np.stack(frames)
    s = metrics.piece_strains(frames, v, f)
    assert s.shape == (2,)
    assert s[0] < 1e-12
    # edges along x stretch by k, others by less: the RMS over edges, mean over frames — compare with the twin
    np.testing.assert_allclose(s, metrics.piece_strain_naive(frames, v, f), rtol=1e-10, atol=1e-14)
    assert 0.0 < s[1] < 0.15
    # a uniform scale by 1 + e strains every edge by exactly e
    s2 = metrics.piece_strains(v[None] * 1.05, v, f)
    np.testing.assert_allclose(s2, [0.05, 0.05], atol=1e-12)
    summ = metrics.strain_summary(s2)
    assert summ["mean"] == pytest.approx(0.05) and summ["p95"] == pytest.approx(0.05)


def test_piece_strain_welds_coincident_vertices():
    v, f, na = _two_boxes(gap=0.0)
    # facets: every face its own vertices; welding gives back connected boxes (touching boxes share
    # positions on the x = 1 face, so with gap 0 they weld into one piece)
    fv = v[f.reshape(-1)]
    ff = np.arange(len(fv)).reshape(-1, 3)
    assert len(np.unique(metrics.weld_pieces(fv, ff))) == 1
    v2, f2, _ = _two_boxes(gap=0.05)
    fv2 = v2[f2.reshape(-1)]
    lab = metrics.weld_pieces(fv2, np.arange(len(fv2)).reshape(-1, 3))
    assert len(np.unique(lab)) == 2
    rng = np.random.default_rng(1)
    pts = fv2[None] + rng.normal(scale=0.01, size=(3, *fv2.shape))
    np.testing.assert_allclose(metrics.piece_strains(pts, fv2, np.arange(len(fv2)).reshape(-1, 3)),
                               metrics.piece_strain_naive(pts, fv2, np.arange(len(fv2)).reshape(-1, 3)), rtol=1e-10)
    with pytest.raises(ValueError):
        metrics.piece_strains(pts[:, :-1], fv2, np.arange(len(fv2)).reshape(-1, 3))


def test_arm_direction_errors_known_angles_and_twin():
    t = 5
    src = np.zeros((t, 4, 3))
    src[:, 1] = [0, -1, 0]           # left upper arm hanging down
    src[:, 2] = [1, 0, 0]
    src[:, 3] = [1, -1, 0]           # right too
    res = src.copy()
    ang = np.radians(np.arange(t) * 20.0)
    res[:, 1] = np.stack([np.sin(ang), -np.cos(ang), np.zeros(t)], 1) * 0.5  # rotated by 0, 20, ... 80°, shorter
    res = res + np.array([3.0, 0.0, 0.0])  # translation does not matter
    e = metrics.arm_direction_errors(src, res)
    np.testing.assert_allclose(e[:, 0], np.arange(t) * 20.0, atol=1e-9)
    np.testing.assert_allclose(e[:, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(e, metrics.arm_direction_errors_naive(src, res), atol=1e-7)
    s = metrics.angle_summary(e)
    assert s["median"] == pytest.approx(np.median(e))
    with pytest.raises(ValueError):
        metrics.arm_direction_errors(src[:, :3], res[:, :3])


def test_regressed_joints_follow_rigid_pieces():
    """A joint regressor on a rigid two-piece limb is exact under any rigid motion of each piece about the joint."""
    from hmc_usd.data.joint_regressor import joint_regressor
    from hmc_usd.data.pieces import box_mesh

    upper, fu = box_mesh([-0.05, -0.3, -0.05], [0.05, 0.0, 0.05], 2)  # parent bone: from y = 0 down to the joint
    lower, fl = box_mesh([-0.05, -0.6, -0.05], [0.05, -0.31, 0.05], 2)
    v = np.concatenate([upper, lower])
    w = np.zeros((len(v), 2))
    w[: len(upper), 0] = 1
    w[len(upper):, 1] = 1
    bind = np.stack([np.eye(4), np.eye(4)])
    bind[1, :3, 3] = [0, -0.3, 0]
    idx, wt = joint_regressor(v, w, bind, np.array([-1, 0]), ["P", "C"], joints=("C",), k=12)
    np.testing.assert_allclose(metrics.regress_joints(v[None], idx, wt)[0, 0], [0, -0.3, 0], atol=1e-6)
    rot = Rotation.from_euler("z", 70, degrees=True).as_matrix()
    posed = v.copy()
    posed[len(upper):] = (v[len(upper):] - [0, -0.3, 0]) @ rot.T + [0, -0.3, 0]  # elbow bent 70°
    np.testing.assert_allclose(metrics.regress_joints(posed[None], idx, wt)[0, 0], [0, -0.3, 0], atol=1e-6)
