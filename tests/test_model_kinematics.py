"""Part kinematics and the joint LBS fit, against naive loops and exact articulated motions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hmc_usd.model.graph_tensors import build_levels
from hmc_usd.model.kinematics import check_parents, forward_kinematics, joint_points, pivot_displacement
from hmc_usd.model.part_transforms import lbs_fit, weighted_kabsch
from toy import toy_character

PARENTS = (-1, 0, 1, 0, 3)  # a root with two chains of two


def _packed(n=2):
    return build_levels([toy_character(((10, 9),), radius=0.15 + 0.05 * i) for i in range(n)])[0]


def _soft_weights(rest, parts, rng):
    logits = torch.as_tensor(rng.normal(size=(len(rest), parts)) * 2.0, dtype=torch.float64)
    return torch.softmax(logits, dim=1)


def _check_joint_points_loop(q, lev, rest, w, g=None):
    """Reference, per character in numpy: overlap (× exp(g − max g)) weighted means; a root = its kids' mean."""
    seg = lev.seg_id.numpy()
    for s in range(lev.n_segments):
        v, ws = rest.numpy()[seg == s], w.numpy()[seg == s]
        for j, p in enumerate(PARENTS):
            if p >= 0:
                a = ws[:, j] * ws[:, p]
                if g is not None:
                    gs = g.numpy()[seg == s, j]
                    a = a * np.exp(gs - gs.max())
                np.testing.assert_allclose(q[s, j].numpy(), (a[:, None] * v).sum(0) / a.sum(), atol=1e-9)
        kids = [j for j, p in enumerate(PARENTS) if p == 0]
        np.testing.assert_allclose(q[s, 0].numpy(), q[s, kids].mean(0).numpy(), atol=1e-12)


def test_joint_points_match_a_loop():
    rng = np.random.default_rng(0)
    lev = _packed(2)
    rest = lev.rest.double()
    w = _soft_weights(rest, 6, rng)
    _check_joint_points_loop(joint_points(rest, w, lev, PARENTS, eps=0.0), lev, rest, w)
    # parts that never overlap their parent: the joint falls back to the mean of the two centroids
    hard = torch.nn.functional.one_hot(torch.arange(len(rest)) % 6, 6).double()
    q = joint_points(rest, hard, lev, PARENTS)
    cent = (lev.segment_weights(hard).T @ rest / lev.segment_weights(hard).sum(0)[:, None]).reshape(2, 6, 3)
    torch.testing.assert_close(q[:, 1], 0.5 * (cent[:, 1] + cent[:, 0]), atol=1e-6, rtol=0)


def test_joint_regressor_logits_reweight_the_overlap_per_character():
    """g = 0 is the plain estimate; otherwise each character's overlap is scaled by exp(g) (a loop)."""
    rng = np.random.default_rng(4)
    lev = _packed(2)
    rest = lev.rest.double()
    w = _soft_weights(rest, 6, rng)
    plain = joint_points(rest, w, lev, PARENTS, eps=0.0)
    torch.testing.assert_close(joint_points(rest, w, lev, PARENTS, eps=0.0, logits=torch.zeros(len(rest), 5,
                                                                                               dtype=torch.float64)),
                               plain, atol=1e-12, rtol=0)
    g = torch.as_tensor(rng.normal(size=(len(rest), 5)) * 3.0)
    g[lev.seg_id == 1] += 500.0  # a huge per-character offset must not overflow or leak across characters
    _check_joint_points_loop(joint_points(rest, w, lev, PARENTS, eps=0.0, logits=g), lev, rest, w, g)


def _fk_loop(rot, cent, joints, parents, travel):
    """Reference: one character, one frame, numpy."""
    posed = {}
    for j, p in enumerate(parents):
        qp = joints[j] + travel if p < 0 else posed[p] + rot[p] @ (joints[j] - cent[p])
        posed[j] = qp + rot[j] @ (cent[j] - joints[j])
    return np.stack([posed[j] for j in range(len(parents))])


def test_forward_kinematics_matches_a_loop():
    rng = np.random.default_rng(1)
    B, S, P = 3, 2, 6
    rot = Rotation.random(B * S * P, random_state=rng).as_matrix().reshape(B, S, P, 3, 3)
    cent = rng.normal(size=(S, P, 3))
    joints = rng.normal(size=(S, len(PARENTS), 3))
    travel = rng.normal(size=(B, S, 3))
    got = forward_kinematics(*(torch.as_tensor(x) for x in (rot, cent, joints)), PARENTS, torch.as_tensor(travel))
    assert got.shape == (B, S, len(PARENTS), 3)
    for b in range(B):
        for s in range(S):
            np.testing.assert_allclose(got[b, s].numpy(), _fk_loop(rot[b, s], cent[s], joints[s], PARENTS, travel[b, s]),
                                       atol=1e-12)


def test_forward_kinematics_reproduces_an_articulated_motion():
    """Rigid pieces hinged at known joints: FK from the rotations alone gives every posed centroid."""
    rng = np.random.default_rng(2)
    joints = np.array([[0, 0, 0], [0, 1.0, 0], [0, 2.0, 0], [1.0, 0, 0], [2.0, 0.5, 0]])
    cent = joints + rng.normal(scale=0.3, size=joints.shape)  # centroids anywhere in each piece
    world = Rotation.random(5, random_state=rng).as_matrix()  # world rotation of each piece
    travel = rng.normal(size=3)
    # ground truth: each joint follows its parent's rigid motion; each piece rotates about its joint
    pos = {}
    for j, p in enumerate(PARENTS):
        pos[j] = joints[j] + travel if p < 0 else pos[p] + world[p] @ (joints[j] - joints[p])
    truth = np.stack([pos[j] + world[j] @ (cent[j] - joints[j]) for j in range(5)])
    got = forward_kinematics(torch.as_tensor(world)[None, None], torch.as_tensor(cent)[None],
                             torch.as_tensor(joints)[None], PARENTS, torch.as_tensor(travel)[None, None])
    np.testing.assert_allclose(got[0, 0].numpy(), truth, atol=1e-12)
    # and the root's pivot moves by the travel under the root's own motion
    posed_c = torch.as_tensor(truth)[None, None]
    d = pivot_displacement(torch.as_tensor(world)[None, None], torch.as_tensor(cent)[None], posed_c,
                           torch.as_tensor(joints)[None], 0)
    np.testing.assert_allclose(d[0, 0].numpy(), travel, atol=1e-12)


def test_check_parents():
    assert check_parents([-1, 0, 0], 4) == (-1, 0, 0)
    with pytest.raises(ValueError, match="parents must come first"):
        check_parents([-1, 2, 0], 4)
    with pytest.raises(ValueError, match="model has 2 parts"):
        check_parents([-1, 0, 0], 2)
    with pytest.raises(ValueError, match="empty"):
        check_parents([], 2)


def _lbs(rest, w, rot, trans):
    """rest (N,3), w (N,Q), rot (B,Q,3,3), trans (B,Q,3) in v ↦ R v + T form → (B,N,3)."""
    return torch.einsum("nq,bqij,nj->bni", w, rot, rest) + torch.einsum("nq,bqi->bni", w, trans)


@pytest.mark.parametrize("segments", [1, 2])
def test_lbs_fit_beats_kabsch_on_soft_weights_and_equals_it_on_hard_ones(segments):
    rng = np.random.default_rng(3)
    lev = _packed(segments)
    rest = lev.rest.double()
    P = 4
    # smooth soft weights along the tube's height (like skinning), per segment the same
    y = rest[:, 1:2]
    centres = torch.linspace(-0.4, 0.4, P, dtype=torch.float64)[None]
    w = torch.softmax(-((y - centres) ** 2) / 0.02, dim=1)
    Q = segments * P
    rot = torch.as_tensor(Rotation.random(2 * Q, random_state=rng).as_matrix().reshape(2, Q, 3, 3) * 1.0)
    # moderate rotations: blend the random ones towards identity
    rot = torch.as_tensor(np.stack([Rotation.from_rotvec(0.5 * Rotation.from_matrix(r).as_rotvec()).as_matrix()
                                    for r in rot.reshape(-1, 3, 3).numpy()]).reshape(2, Q, 3, 3))
    trans = torch.as_tensor(rng.normal(scale=0.1, size=(2, Q, 3)))
    ws = lev.segment_weights(w)
    posed = _lbs(rest, ws, rot, trans)

    def recon(r, c_rest, c_posed):
        r = r.reshape(2, Q, 3, 3)
        t = c_posed.reshape(2, Q, 3) - (r @ c_rest.reshape(Q, 3, 1))[..., 0]
        return _lbs(rest, ws, r, t)

    k_err = (recon(*weighted_kabsch(rest, posed, w, lev)) - posed).norm(dim=-1).mean()
    fit = lbs_fit(rest, posed, w, lev, ridge=1e-6)
    f_err = (recon(*fit) - posed).norm(dim=-1).mean()
    assert f_err < 0.2 * k_err, (float(f_err), float(k_err))
    dets = torch.linalg.det(fit[0])
    torch.testing.assert_close(dets, torch.ones_like(dets), atol=1e-9, rtol=0)
    # hard (one-hot) weights: every part is a rigid piece, both fits are exact
    hard = torch.nn.functional.one_hot(w.argmax(1), P).double()
    posed_h = _lbs(rest, lev.segment_weights(hard), rot, trans)
    hard_c = (lev.segment_weights(hard).T @ rest) / lev.segment_weights(hard).sum(0)[:, None]
    true_c = (rot @ hard_c[..., None])[..., 0] + trans  # image of each rest centroid
    for fitter in (weighted_kabsch, lbs_fit):
        r, c0, c1 = fitter(rest, posed_h, hard, lev)
        torch.testing.assert_close(r.reshape(2, Q, 3, 3), rot, atol=1e-6, rtol=0)
        torch.testing.assert_close(c1.reshape(2, Q, 3), true_c, atol=1e-6, rtol=0)


def _soft_case(segments=1, seed=4):
    rng = np.random.default_rng(seed)
    lev = _packed(segments)
    rest = lev.rest.double()
    centres = torch.linspace(-0.4, 0.4, 4, dtype=torch.float64)[None]
    w = torch.softmax(-((rest[:, 1:2] - centres) ** 2) / 0.02, dim=1)
    q = 4 * segments
    rot = torch.as_tensor(np.stack([Rotation.from_rotvec(v).as_matrix() for v in rng.normal(scale=0.4, size=(q, 3))]))
    posed = _lbs(rest, lev.segment_weights(w), rot[None], torch.as_tensor(rng.normal(scale=0.1, size=(1, q, 3))))
    return lev, rest, w, posed


@pytest.mark.parametrize("ridge", [None, 1e-4])
def test_lbs_fit_is_origin_free_and_a_weak_ridge_is_near_exact(ridge):
    lev, rest, w, posed = _soft_case()
    kw = {} if ridge is None else {"ridge": ridge}
    r, c0, c1 = lbs_fit(rest, posed, w, lev, **kw)
    shift = torch.tensor([5.0, -3.0, 2.0], dtype=torch.float64)
    r2, c02, c12 = lbs_fit(rest + shift, posed + shift, w, lev, **kw)
    torch.testing.assert_close(r2, r, atol=1e-5, rtol=0)  # roundoff of a far-off origin only
    torch.testing.assert_close(c12 - shift, c1, atol=1e-5, rtol=0)
    ws = lev.segment_weights(w)
    t = c1.reshape(1, 4, 3) - (r.reshape(1, 4, 3, 3) @ c0.reshape(4, 3, 1))[..., 0]
    err = float((_lbs(rest, ws, r.reshape(1, 4, 3, 3), t) - posed).norm(dim=-1).mean())
    rk, _, ck = weighted_kabsch(rest, posed, w, lev)
    tk = ck.reshape(1, 4, 3) - (rk.reshape(1, 4, 3, 3) @ c0.reshape(4, 3, 1))[..., 0]
    err_k = float((_lbs(rest, ws, rk.reshape(1, 4, 3, 3), tk) - posed).norm(dim=-1).mean())
    assert err < err_k
    if ridge is not None:
        assert err < 1e-3 * float(np.ptp(rest[:, 1].numpy()))


def test_lbs_fit_of_a_character_does_not_depend_on_its_pack_mates():
    lev2, rest2, w2, posed2 = _soft_case(segments=2)
    seg = lev2.seg_id
    alone = build_levels([toy_character(((10, 9),), radius=0.15)])[0]
    assert torch.equal(alone.rest.double(), rest2[seg == 0])
    r_pack, _, c_pack = lbs_fit(rest2, posed2, w2, lev2)
    r_one, _, c_one = lbs_fit(rest2[seg == 0], posed2[:, seg == 0], w2[seg == 0], alone)
    torch.testing.assert_close(r_pack[:, :1], r_one, atol=1e-8, rtol=0)
    torch.testing.assert_close(c_pack[:, :1], c_one, atol=1e-8, rtol=0)


def test_lbs_fit_falls_back_to_kabsch_where_parts_blend_too_much():
    lev, rest, w, posed = _soft_case()
    flat = torch.full_like(w, 0.25) + 0.01 * w  # every vertex in every part about equally
    r, c0, c1 = lbs_fit(rest, posed, flat / flat.sum(1, keepdim=True), lev)
    rk, _, ck = weighted_kabsch(rest, posed, flat / flat.sum(1, keepdim=True), lev)
    ws = lev.segment_weights(flat / flat.sum(1, keepdim=True))

    def err(rot, cen):
        t = cen.reshape(1, 4, 3) - (rot.reshape(1, 4, 3, 3) @ c0.reshape(4, 3, 1))[..., 0]
        return float((_lbs(rest, ws, rot.reshape(1, 4, 3, 3), t) - posed).norm(dim=-1).mean())
    assert err(r, c1) <= err(rk, ck) + 1e-12


def test_lbs_fit_leaves_empty_parts_at_kabsch():
    lev, rest, w, posed = _soft_case()
    w = torch.cat([w, torch.zeros(len(w), 1, dtype=w.dtype)], dim=1)  # a fifth part nobody uses
    r, c0, c1 = lbs_fit(rest, posed, w, lev)
    assert torch.isfinite(r).all() and torch.isfinite(c1).all()
    torch.testing.assert_close(r[0, 0, 4], torch.eye(3, dtype=r.dtype), atol=0, rtol=0)
