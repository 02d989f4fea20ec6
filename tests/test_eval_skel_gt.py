"""Ground-truth builder: world-rotation transfer, against UsdSkel and known answers."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from hmc_usd.eval.skel_gt import (
    hip_height_ratio,
    match_joints,
    own_skinning,
    skin,
    world_rotation_transfer,
)
from hmc_usd.structures import MeshRange, SkinnedCharacter


def _chain(bind_rot, world_rot_delta, t_count=4, root_shift=None):
    """A 3-joint chain along Y with given bind rotations and world rotation changes.

    bind_rot : (3, 3, 3) joint bind rotations (any axes: they must not matter)
    world_rot_delta : (T, 3, 3, 3) world rotation change per joint per frame
    """
    parents = np.array([-1, 0, 1])
    p_bind = np.array([[0.0, 1.0, 0.0], [0.0, 1.5, 0.0], [0.0, 2.0, 0.0]])
    bind = np.tile(np.eye(4), (3, 1, 1))
    bind[:, :3, :3] = bind_rot
    bind[:, :3, 3] = p_bind
    world = np.tile(np.eye(4), (t_count, 3, 1, 1))
    for t in range(t_count):
        pos = np.zeros((3, 3))
        for j in range(3):
            d = world_rot_delta[t, j]
            world[t, j, :3, :3] = d @ bind_rot[j]
            if parents[j] < 0:
                pos[j] = p_bind[j] + (root_shift[t] if root_shift is not None else 0.0)
            else:
                par = parents[j]
                pos[j] = pos[par] + world_rot_delta[t, par] @ (p_bind[j] - p_bind[par])
            world[t, j, :3, 3] = pos[j]
    rng = np.random.default_rng(0)
    v = rng.uniform([-0.2, 0.9, -0.2], [0.2, 2.2, 0.2], size=(60, 3))
    w = np.exp(-((v[:, 1:2] - p_bind[None, :, 1]) ** 2) / 0.05)
    w /= w.sum(1, keepdims=True)
    char = SkinnedCharacter(
        rest_vertices=v, faces=np.zeros((0, 3), np.int64), weights=sp.csr_matrix(w),
        joint_names=["a", "a/b", "a/b/c"], parents=parents, bind_world=bind, prim_path="/Chain",
        meshes=[MeshRange("/Chain/Body", 0, len(v))], times=np.arange(t_count, dtype=float), world=world,
        frames=np.zeros((t_count, len(v), 3)),
    )
    return char


def _random_rotations(shape, seed):
    n = int(np.prod(shape))
    return Rotation.random(n, random_state=seed).as_matrix().reshape(*shape, 3, 3)


def test_transfer_ignores_joint_axes():
    # Same skeleton and mesh, different joint bind axes: the transferred pose must
    # equal the source's own skinned pose (copying local rotations would not).
    deltas = _random_rotations((4, 3), seed=1) * 1.0
    src = _chain(_random_rotations((3,), seed=2), deltas, root_shift=np.linspace(0, 0.3, 4)[:, None] * [1, 0, 0])
    tgt_axes = _random_rotations((3,), seed=3)
    tgt = _chain(tgt_axes, np.tile(np.eye(3), (4, 3, 1, 1)))
    expected = skin(src, own_skinning(src))
    got = skin(tgt, world_rotation_transfer(src, tgt, root_scale=1.0))
    np.testing.assert_allclose(got, expected, atol=1e-12)

    # Control: copying *local* rotations onto the target's joints (world = parent · local)
    # moves the mesh differently, so the test can tell the two apart.
    naive = np.empty((4, 3, 3, 3))
    for j, par in enumerate(src.parents):
        local = src.world[:, j, :3, :3] if par < 0 else (
            np.swapaxes(src.world[:, par, :3, :3], -1, -2) @ src.world[:, j, :3, :3])
        naive[:, j] = local if par < 0 else naive[:, par] @ local
    naive_rot = naive @ np.linalg.inv(tgt.bind_world[:, :3, :3])[None]
    assert np.abs(naive_rot - world_rotation_transfer(src, tgt)[..., :3, :3]).max() > 0.1


def test_root_displacement_scales_with_height():
    src = _chain(np.tile(np.eye(3), (3, 1, 1)), np.tile(np.eye(3), (4, 3, 1, 1)),
                 root_shift=np.arange(4)[:, None] * [0.1, 0.0, 0.0])
    tgt = _chain(np.tile(np.eye(3), (3, 1, 1)), np.tile(np.eye(3), (4, 3, 1, 1)))
    m = world_rotation_transfer(src, tgt, root_scale=2.0)
    # No rotation anywhere: every joint translates by 2 × the source root's shift.
    np.testing.assert_allclose(m[:, :, :3, 3], np.arange(4)[:, None, None] * [0.2, 0.0, 0.0] * np.ones((1, 3, 1)),
                               atol=1e-12)


def test_default_root_scale_is_the_hip_height_ratio():
    shift = np.arange(4)[:, None] * [0.1, 0.0, 0.0]
    src = _chain(np.tile(np.eye(3), (3, 1, 1)), np.tile(np.eye(3), (4, 3, 1, 1)), root_shift=shift)
    tgt = _chain(np.tile(np.eye(3), (3, 1, 1)), np.tile(np.eye(3), (4, 3, 1, 1)))
    # "soles" 0.5 below the source's root joint (y = 1) and 0.75 below the target's
    src.rest_vertices[np.argmin(src.rest_vertices[:, 1]), 1] = floor_s = 0.5
    tgt.rest_vertices[np.argmin(tgt.rest_vertices[:, 1]), 1] = 0.25
    assert hip_height_ratio(src, tgt) == pytest.approx(1.5)
    m = world_rotation_transfer(src, tgt)
    np.testing.assert_allclose(m[:, 0, :3, 3], 1.5 * shift, atol=1e-12)
    by_height = world_rotation_transfer(src, tgt, root_scale="height")
    np.testing.assert_allclose(by_height[:, 0, :3, 3], tgt.height() / src.height() * shift, atol=1e-12)
    # a root at the soles cannot give a hip height: fall back to the height ratio
    src.bind_world[0, 1, 3] = floor_s
    assert hip_height_ratio(src, tgt) == pytest.approx(tgt.height() / src.height())


def test_match_joints_by_name_then_order():
    p = np.array([-1, 0, 1])
    assert match_joints(["Skeleton_hips", "Skeleton_hips/spine", "Skeleton_hips/spine/head"], p,
                        ["spine", "spine/hips", "spine/hips/head"], p).tolist() == [1, 0, 2]
    assert match_joints(["a", "a/b", "a/b/c"], p, ["x", "x/y", "x/y/z"], p).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="cannot match"):
        match_joints(["a", "a/b", "a/b/c"], p, ["x", "x/y", "x/z"], np.array([-1, 0, 0]))


def test_real_ground_truth_against_usdskel(shared_data):
    # Own skinning through numpy LBS equals UsdSkel's ComputeSkinnedPoints, and the
    # transfer onto the character itself reproduces its frames (bones barely stretch).
    from hmc_usd.usd.read_skel import read_skinned
    from hmc_usd.usd.stage import open_stage

    for name in ("CesiumMan", "RiggedFigure"):
        c = read_skinned(open_stage(str(shared_data / "real" / f"{name}.usda")), f"/World/{name}")
        h = c.height()
        assert np.abs(skin(c, own_skinning(c)) - c.frames).max() / h < 1e-5
        assert np.abs(skin(c, world_rotation_transfer(c, c)) - c.frames).max() / h < 5e-3
        assert np.linalg.norm(c.frames - c.rest_vertices, axis=-1).mean() / h > 0.01  # it does move
