"""Poses, mirroring, stylization and torch LBS on a small synthetic symmetric rig (no anny needed)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hmc_usd.data.anny_chars import pose_world
from hmc_usd.data.poses import forward_world
from hmc_usd.model.lbs import lbs as lbs_torch  # the torch LBS the sample streams pose with
from hmc_usd.data.poses import (
    JointLimits,
    delta_from_local,
    local_rotvecs,
    mirror_name,
    mirror_permutation,
    mirror_poses,
    motion_to_pose,
    pose_to_world,
    random_poses,
)
from hmc_usd.data.stylize import StyleParams, add_accessories, lathe, part_scale, proximity_weights, stylize, tube
from hmc_usd.geometry.skinning import lbs, lbs_naive
from hmc_usd.structures import SkinnedCharacter

NAMES = ["Hips", "LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg", "Spine1", "LeftArm", "RightArm", "Neck", "Head"]
PARENTS = np.array([-1, 0, 1, 0, 3, 0, 5, 5, 5, 8])
HEADS = np.array([
    [0, 1.0, 0], [0.1, 1.0, 0], [0.1, 0.55, 0], [-0.1, 1.0, 0], [-0.1, 0.55, 0],
    [0, 1.3, 0], [0.2, 1.45, 0], [-0.2, 1.45, 0], [0, 1.5, 0], [0, 1.6, 0],
])  # fmt: skip
TAILS = np.array([
    [0, 1.3, 0], [0.1, 0.55, 0], [0.1, 0.1, 0], [-0.1, 0.55, 0], [-0.1, 0.1, 0],
    [0, 1.5, 0], [0.6, 1.45, 0], [-0.6, 1.45, 0], [0, 1.6, 0], [0, 1.85, 0],
])  # fmt: skip


def _bone_frame(head, tail):
    """Rotation whose +Y column points head → tail (Blender bone convention), symmetric in x."""
    y = tail - head
    y = y / np.linalg.norm(y)
    ref = np.array([0.0, 0.0, 1.0])
    x = np.cross(y, ref)
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    return np.stack([x, y, z], 1)


def toy_rig() -> SkinnedCharacter:
    """Boxes along each bone, weighted to it (with a little blending to the parent)."""
    j_count = len(NAMES)
    bind = np.tile(np.eye(4), (j_count, 1, 1))
    for j in range(j_count):
        bind[j, :3, :3] = _bone_frame(HEADS[j], TAILS[j])
        bind[j, :3, 3] = HEADS[j]
    verts, faces, weights = [], [], []
    for j in range(j_count):
        k = np.linspace(0, 1, 6)
        path = HEADS[j][None] + k[:, None] * (TAILS[j] - HEADS[j])[None]
        v, f = tube(path, 0.04, 8)
        w = np.zeros((len(v), j_count))
        t = np.clip(((v - HEADS[j]) @ (TAILS[j] - HEADS[j])) / np.sum((TAILS[j] - HEADS[j]) ** 2), 0, 1)
        p = PARENTS[j]
        blend = np.where(t < 0.2, 0.5 * (1 - t / 0.2), 0.0) if p >= 0 else np.zeros(len(v))
        w[:, j] = 1 - blend
        if p >= 0:
            w[:, p] += blend
        faces.append(f + sum(len(x) for x in verts))
        verts.append(v)
        weights.append(w)
    return SkinnedCharacter(np.concatenate(verts), np.concatenate(faces), np.concatenate(weights), list(NAMES),
                            PARENTS.copy(), bind, TAILS.astype(float).copy())


def random_delta(rng, n, j_count, max_deg=60.0):
    rv = rng.normal(size=(n, j_count, 3))
    rv *= np.radians(max_deg) * rng.random((n, j_count, 1)) / np.linalg.norm(rv, axis=-1, keepdims=True)
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(n, j_count, 3, 3)


def test_mirror_names():
    assert mirror_name("LeftArm") == "RightArm"
    assert mirror_name("RHipJoint") == "LHipJoint"
    assert mirror_name("LThumb") == "RThumb"
    assert mirror_name("LowerBack") == "LowerBack"
    perm = mirror_permutation(NAMES)
    assert (perm[perm] == np.arange(len(NAMES))).all()
    assert NAMES[perm[NAMES.index("LeftLeg")]] == "RightLeg"


def test_pose_world_matches_anny_pose_world():
    rig = toy_rig()
    rng = np.random.default_rng(0)
    delta = random_delta(rng, 3, len(NAMES))
    root = rng.normal(size=(3, 3)) * 0.1
    w = pose_to_world(delta, root, rig.bind_world, rig.parents, rig.joint_names)
    hip_h = rig.bind_world[0, 1, 3]
    ref = pose_world(rig, delta @ rig.bind_world[:, :3, :3], rig.bind_world[0, :3, 3] + root * hip_h)
    np.testing.assert_allclose(w, ref, atol=1e-12)
    w2 = forward_world(delta, root, rig.bind_world, rig.parents, 0, hip_h)
    np.testing.assert_allclose(w2, ref, atol=1e-12)
    d2, r2 = motion_to_pose(w, rig.bind_world, rig.joint_names)
    np.testing.assert_allclose(d2, delta, atol=1e-12)
    np.testing.assert_allclose(r2, root, atol=1e-12)


def test_mirrored_poses_are_mirrored():
    rig = toy_rig()
    perm = mirror_permutation(rig.joint_names)
    rng = np.random.default_rng(1)
    delta = random_delta(rng, 4, len(NAMES))
    root = rng.normal(size=(4, 3)) * 0.1
    md, mr = mirror_poses(delta, root, perm)
    w = pose_to_world(delta, root, rig.bind_world, rig.parents, rig.joint_names)
    wm = pose_to_world(md, mr, rig.bind_world, rig.parents, rig.joint_names)
    heads = w[..., :3, 3] * np.array([-1, 1, 1])
    np.testing.assert_allclose(wm[:, perm][..., :3, 3], heads, atol=1e-12)
    # Skinned vertices too: the rig is symmetric, so the mirrored mesh is the mirror image.
    v = lbs(rig.rest_vertices, rig.weights, w @ np.linalg.inv(rig.bind_world))
    vm = lbs(rig.rest_vertices, rig.weights, wm @ np.linalg.inv(rig.bind_world))
    ref = v * np.array([-1, 1, 1])
    for t in range(4):
        d = np.linalg.norm(vm[t][:, None] - ref[t][None], axis=-1).min(1)
        assert d.max() < 1e-9
    # Mirroring twice is the identity.
    d2, r2 = mirror_poses(md, mr, perm)
    np.testing.assert_allclose(d2, delta, atol=1e-12)
    np.testing.assert_allclose(r2, root, atol=1e-12)


def test_local_rotvecs_roundtrip_and_random_poses_within_limits():
    rig = toy_rig()
    rng = np.random.default_rng(2)
    delta = random_delta(rng, 5, len(NAMES), 90)
    rv = local_rotvecs(delta, rig.bind_world, rig.parents)
    np.testing.assert_allclose(delta_from_local(rv, rig.bind_world, rig.parents), delta, atol=1e-10)
    lim = JointLimits(lo=np.full((len(NAMES), 3), -0.3), hi=np.full((len(NAMES), 3), 0.2))
    d, r = random_poses(rng, 50, lim, rig.bind_world, rig.parents, rig.joint_names)
    assert d.shape == (50, len(NAMES), 3, 3) and r.shape == (50, 3)
    got = local_rotvecs(d, rig.bind_world, rig.parents)[:, 1:]  # the root carries yaw/tilt
    assert got.min() >= -0.3 - 1e-9 and got.max() <= 0.2 + 1e-9
    np.testing.assert_allclose(np.linalg.det(d), 1.0, atol=1e-9)


def test_torch_lbs_of_poses_matches_naive():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(30, 3))
    w = rng.random((30, 4))
    w /= w.sum(1, keepdims=True)
    m = np.tile(np.eye(4), (2, 4, 1, 1))
    m[..., :3, :3] = random_delta(rng, 2, 4)
    m[..., :3, 3] = rng.normal(size=(2, 4, 3))
    got = lbs_torch(torch.tensor(v), torch.tensor(w), torch.tensor(m)).numpy()
    for t in range(2):
        np.testing.assert_allclose(got[t], lbs_naive(v, w, m[t:t + 1])[0], atol=1e-12)


def test_part_scale_keeps_a_valid_rig():
    rig = toy_rig()
    scales = np.ones((len(NAMES), 3))
    scales[NAMES.index("Head")] = 2.0
    scales[NAMES.index("LeftUpLeg"), 1] = scales[NAMES.index("RightUpLeg"), 1] = 1.5
    out = part_scale(rig, scales)
    # Rotations stay rigid, the thigh is 1.5× longer, the knee moved down by the extra length.
    np.testing.assert_allclose(out.bind_world[:, :3, :3], rig.bind_world[:, :3, :3])
    lk = NAMES.index("LeftLeg")
    np.testing.assert_allclose(out.bind_world[lk, :3, 3], [0.1, 1.0 - 1.5 * 0.45, 0.0], atol=1e-12)
    # A head vertex (weight 1 to Head) scales ×2 about the head joint.
    h = NAMES.index("Head")
    only_head = np.flatnonzero(rig.weights[:, h] == 1)
    np.testing.assert_allclose(out.rest_vertices[only_head] - out.bind_world[h, :3, 3],
                               2 * (rig.rest_vertices[only_head] - rig.bind_world[h, :3, 3]), atol=1e-12)
    # Posing the scaled rig at the bind pose gives its rest mesh back (bind is consistent).
    w = pose_to_world(np.tile(np.eye(3), (1, len(NAMES), 1, 1)), np.zeros((1, 3)), out.bind_world, out.parents, NAMES)
    np.testing.assert_allclose(w[0], out.bind_world, atol=1e-12)


def test_accessories_move_with_their_bones():
    rig = toy_rig()
    rng = np.random.default_rng(4)
    # The toy has no body piece dominated by "Spine1" slabs etc.; use the rigid ones and the skirt.
    v_hat, f_hat = lathe([(0, 1.8), (0.15, 1.8), (0.1, 1.95), (0, 1.95)], 12)
    assert f_hat.max() < len(v_hat)
    w_hat = proximity_weights(v_hat, rig.rest_vertices, rig.weights, k=4)
    np.testing.assert_allclose(w_hat.sum(1), 1.0)
    out = add_accessories(rig, ["tail"], rng)
    assert out.piece_names == ["body", "tail"]
    tail = out.piece_of_vertex == 1
    assert tail.sum() > 20
    np.testing.assert_allclose(out.weights[tail, 0], 1.0)  # tail → Hips, rigidly
    delta = random_delta(rng, 2, len(NAMES))
    w = pose_to_world(delta, np.zeros((2, 3)), out.bind_world, out.parents, NAMES)
    posed = lbs(out.rest_vertices, out.weights, w @ np.linalg.inv(out.bind_world))
    for t in range(2):
        g = w[t, 0] @ np.linalg.inv(out.bind_world[0])
        np.testing.assert_allclose(posed[t][tail], out.rest_vertices[tail] @ g[:3, :3].T + g[:3, 3], atol=1e-10)


def test_stylize_is_deterministic_and_grounded():
    rig = toy_rig()
    style = StyleParams(head=1.7, arm=0.8, leg=1.3, global_xyz=(1.1, 0.9, 1.0), accessories=("tail",), seed=5)
    a, b = stylize(rig, style), stylize(rig, style)
    np.testing.assert_array_equal(a.rest_vertices, b.rest_vertices)
    assert abs(a.rest_vertices[:, 1].min()) < 1e-12
    np.testing.assert_allclose(a.weights.sum(1), 1.0)


@pytest.mark.parametrize("profile", [[(0, 0), (1, 0), (1, 1), (0, 1)], [(1, 0), (2, 0), (2, 1), (1, 1)]])
def test_lathe_is_closed_and_outward(profile):
    from hmc_usd.geometry.mesh import TriMesh

    v, f = lathe(profile, 16)
    m = TriMesh(v, f)
    # Closed: every edge used by exactly two faces; outward: positive volume.
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).all()
    vol = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
    assert vol > 0 and m.n_pieces == 1
