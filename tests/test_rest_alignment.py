"""Rest-pose alignment (model.kinematics.rest_alignment): a target delivered in another rest pose
takes the source's pose.  Checked against rotations built by hand on a small joint tree."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hmc_usd.model.kinematics import axis_angle_matrix, matrix_axis_angle, rest_alignment

# root 0 with a spine (1 → 2) and two arms (3 → 4 → 5, 6 → 7 → 8)
PARENTS = (-1, 0, 1, 1, 3, 4, 1, 6, 7)
REST = np.array([
    [0, 0, 0], [0, 0.3, 0], [0, 0.6, 0],
    [0.15, 0.5, 0], [0.3, 0.45, 0], [0.45, 0.4, 0],
    [-0.15, 0.5, 0], [-0.3, 0.45, 0], [-0.45, 0.4, 0],
], dtype=np.float64)


def _rotate_chain(joints, start, rotation):
    """Rotate joint ``start``'s descendants about it (a different rest pose of that limb)."""
    out = joints.copy()
    pivot = joints[start]
    desc = [start]
    for j, p in enumerate(PARENTS):
        if p in desc:
            desc.append(j)
    for j in desc[1:]:
        out[j] = pivot + rotation.apply(joints[j] - pivot)
    return out


def _t(x):
    return torch.as_tensor(np.asarray(x)[None], dtype=torch.float64)


def test_same_rest_is_identity():
    d = rest_alignment(_t(REST), _t(REST), PARENTS)
    np.testing.assert_allclose(d[0].numpy(), np.broadcast_to(np.eye(3), (9, 3, 3)), atol=1e-12)


@pytest.mark.parametrize("deg", [20.0, 45.0, 90.0, 170.0])
def test_a_raised_arm_is_turned_onto_the_source_bone(deg):
    raised = _rotate_chain(REST, 3, Rotation.from_rotvec([0, 0, math.radians(deg)]))
    d = rest_alignment(_t(REST), _t(raised), PARENTS)[0].numpy()  # source REST, target raised
    for j, child in ((3, 4), (4, 5)):
        bt = raised[child] - raised[j]
        bs = REST[child] - REST[j]
        np.testing.assert_allclose(d[j] @ (bt / np.linalg.norm(bt)), bs / np.linalg.norm(bs), atol=1e-9)
        assert np.linalg.det(d[j]) == pytest.approx(1.0)
    np.testing.assert_allclose(d[5], d[4], atol=1e-12)  # a leaf follows its parent
    for j in (0, 1, 2, 6, 7, 8):  # the rest of the body untouched
        np.testing.assert_allclose(d[j], np.eye(3), atol=1e-9)


def test_a_part_with_several_children_takes_their_best_fit_rotation():
    r = Rotation.from_rotvec([0.1, 0.5, -0.2])
    turned = _rotate_chain(REST, 1, r)  # the chest and everything above it
    d = rest_alignment(_t(REST), _t(turned), PARENTS)[0].numpy()
    np.testing.assert_allclose(d[1], r.inv().as_matrix(), atol=1e-9)  # joint 1 has three children


def test_dead_zone_keeps_small_differences_and_fades_in():
    lo, hi = math.radians(5.0), math.radians(15.0)
    for deg, expect in ((3.0, 0.0), (10.0, 10.0 * 0.5), (30.0, 30.0)):
        bent = _rotate_chain(REST, 3, Rotation.from_rotvec([0, 0, math.radians(deg)]))
        d = rest_alignment(_t(REST), _t(bent), PARENTS, (lo, hi))[0]
        _, theta = matrix_axis_angle(d[3])
        assert math.degrees(float(theta)) == pytest.approx(expect, abs=1e-6)


def test_axis_angle_round_trip_near_zero_and_pi():
    rng = np.random.default_rng(0)
    for theta in (0.0, 1e-4, 0.7, 2.5, math.pi - 1e-7, math.pi):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        m = axis_angle_matrix(torch.tensor(axis), torch.tensor(theta, dtype=torch.float64))
        np.testing.assert_allclose(m.numpy(), Rotation.from_rotvec(axis * theta).as_matrix(), atol=1e-9)
        a, t = matrix_axis_angle(m)
        np.testing.assert_allclose(axis_angle_matrix(a, t).numpy(), m.numpy(), atol=1e-6)


def test_shapes_are_checked():
    with pytest.raises(ValueError):
        rest_alignment(_t(REST), _t(REST[:5]), PARENTS)


def test_short_bones_do_not_steer():
    raised = _rotate_chain(REST, 3, Rotation.from_rotvec([0, 0, math.radians(40.0)]))
    # bones 3 → 4 and 4 → 5 are ~0.16 long: ignored at min_length 0.2, so the arm inherits the chest's D
    d = rest_alignment(_t(REST), _t(raised), PARENTS, min_length=0.2)[0].numpy()
    np.testing.assert_allclose(d[3], d[1], atol=1e-9)
    np.testing.assert_allclose(d[4], d[1], atol=1e-9)
