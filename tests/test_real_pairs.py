"""hmc_usd.training.real_pairs: the absolute transfer points every target limb where the source's points."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hmc_usd.data.poses import forward_world
from hmc_usd.eval.limbs import BONES
from hmc_usd.training.real_pairs import RigMap, _min_rotation, absolute_transfer
from test_limbs import SCHEMES, _humanoid


def _bind(pos):
    b = np.repeat(np.eye(4)[None], len(pos), axis=0)
    b[:, :3, 3] = pos
    return b


def _a_pose(pos, idx, degrees=45.0):
    """The same skeleton with its arms lowered ``degrees`` (an A pose), lengths kept."""
    out = pos.copy()
    for side, sign in (("l", 1), ("r", -1)):
        r = Rotation.from_euler("z", -sign * degrees, degrees=True).as_matrix()
        pivot = pos[idx[f"arm_{side}"]]
        for j in (idx[f"fore_{side}"], idx[f"hand_{side}"]):
            out[j] = pivot + r @ (pos[j] - pivot)
    return out


def _directions(world, rig: RigMap):
    d = np.stack([world[:, rig.bones[b][1], :3, 3] - world[:, rig.bones[b][0], :3, 3] for b in BONES], axis=1)
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    return np.einsum("ij,pbj->pbi", rig.frame.T, d)


def test_min_rotation_against_scipy_grid():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 3))
    b = rng.normal(size=(50, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    b[0] = a[0]
    b[1] = -a[1]
    r = _min_rotation(a, b)
    np.testing.assert_allclose(np.einsum("pij,pj->pi", r, a), b, atol=1e-9)
    np.testing.assert_allclose(r @ np.transpose(r, (0, 2, 1)), np.repeat(np.eye(3)[None], 50, 0), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)
    ang = np.degrees(Rotation.from_matrix(r[2:]).magnitude())  # the smallest: the angle between them
    np.testing.assert_allclose(ang, np.degrees(np.arccos(np.sum(a[2:] * b[2:], 1))), atol=1e-6)


@pytest.mark.parametrize("src_scheme,tgt_scheme", [("mixamo", "kaykit"), ("unreal", "quaternius")])
def test_target_limbs_point_where_the_source_limbs_point_across_rests(src_scheme, tgt_scheme):
    s_names, s_par, s_pos, s_idx = _humanoid(SCHEMES[src_scheme])
    t_names, t_par, t_pos, _ = _humanoid(SCHEMES[tgt_scheme])
    s_pos = _a_pose(s_pos, s_idx)  # the source is A-posed, the target T-posed
    t_pos = t_pos * [1.3, 0.8, 1.0]  # and of other proportions
    src, tgt = RigMap(s_names, s_par, _bind(s_pos)), RigMap(t_names, t_par, _bind(t_pos))
    rng = np.random.default_rng(1)
    delta = Rotation.from_rotvec(rng.normal(scale=0.5, size=(6 * len(s_names), 3))).as_matrix().reshape(6, -1, 3, 3)
    root = np.zeros((6, 3))
    ws = forward_world(delta, root, _bind(s_pos), s_par, 0, 1.0)
    td = absolute_transfer(delta, src, tgt, len(t_names))
    wt = forward_world(td, root, _bind(t_pos), t_par, 0, 1.0)
    np.testing.assert_allclose(_directions(wt, tgt), _directions(ws, src), atol=1e-9)
    # the relative transfer (the same changes) keeps the rest difference: the arms stay 45° off
    wr = forward_world(delta, root, _bind(t_pos), t_par, 0, 1.0)
    cos = np.sum(_directions(wr, tgt) * _directions(ws, src), axis=2)
    k = BONES.index("upper_arm_l")
    np.testing.assert_allclose(np.degrees(np.arccos(np.clip(cos[:, k], -1, 1))), 45.0, atol=1e-6)


def test_roles_cover_every_joint_once():
    names, parents, pos, idx = _humanoid(SCHEMES["mixamo"])
    rig = RigMap(names, parents, _bind(pos))
    assert rig.roles.shape == (len(names), len(BONES) + 1)
    np.testing.assert_array_equal(rig.roles.sum(1), 1.0)
    assert rig.roles[idx["hand_l"], BONES.index("forearm_l")] == 1.0  # the hand follows its forearm
    assert rig.roles[idx["clav_l"], len(BONES)] == 1.0  # the clavicle is torso
