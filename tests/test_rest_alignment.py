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


def _tiny_model(K=1):
    from hmc_usd.model.hmc import HMC, HMCConfig

    torch.manual_seed(3)
    cfg = HMCConfig(levels=K, widths=(8, 16, 16), hidden=16, code_dim=16, decoder_hidden=16, parts=6, part_embed=4,
                    translation="fk", part_parents=(-1, 0), rest_align=True)
    return HMC(cfg).eval()


def test_repose_rest_skins_every_level_with_the_part_motions():
    """Against a per-vertex loop: v' = Σ_h w_h G_{h mod P} v, with G rotating part 1 about its joint."""
    from hmc_usd.model.graph_tensors import build_levels
    from toy import toy_character

    model = _tiny_model()
    levels = build_levels([toy_character(((10, 9), (8, 7)), radius=0.15)])
    with torch.no_grad():
        enc = model.encode(levels)
        joints = model.joints_on(levels, enc)
        align = torch.eye(3).repeat(1, 2, 1, 1)
        align[0, 1] = torch.as_tensor(Rotation.from_rotvec([0, 0, 0.6]).as_matrix(), dtype=torch.float32)
        new, g = model.repose_rest(levels, enc, joints, align)
    q = joints[0].double().numpy()
    for k, lev in enumerate(levels):
        hw = enc.handle_weights[k].double().numpy()
        rest = lev.rest.double().numpy()
        gs = g[0].double().numpy()
        for i in range(0, len(rest), 7):
            want = sum(hw[i, h] * (gs[h % 6, :3, :3] @ rest[i] + gs[h % 6, :3, 3]) for h in range(hw.shape[1]))
            np.testing.assert_allclose(new.levels[k].rest[i].double().numpy(), want, atol=1e-5)
    # part 1 turns about its own joint point; part 0 (the root) stays
    np.testing.assert_allclose(g[0, 1, :3, :3].numpy() @ q[1] + g[0, 1, :3, 3].numpy(), q[1], atol=1e-5)
    np.testing.assert_allclose(g[0, 0].numpy(), np.eye(4), atol=1e-7)


def test_repose_by_identity_changes_nothing():
    from hmc_usd.model.graph_tensors import build_levels
    from toy import toy_character

    model = _tiny_model()
    levels = build_levels([toy_character(((10, 9), (8, 7)), radius=0.15)])
    with torch.no_grad():
        enc = model.encode(levels)
        new, g = model.repose_rest(levels, enc, model.joints_on(levels, enc), torch.eye(3).repeat(1, 2, 1, 1))
    for a, b in zip(enc.weights, new.weights):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    torch.testing.assert_close(g[0], torch.eye(4).repeat(6, 1, 1), atol=0, rtol=0)
