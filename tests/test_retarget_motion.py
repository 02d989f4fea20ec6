"""Anny bodies and CMU → Anny retargeting (need the optional `anny` package)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("anny")

from hmc_usd.data.anny_chars import PHENOTYPES, make_bodies, pose_world, skin  # noqa: E402
from hmc_usd.data.bvh import read_bvh  # noqa: E402
from hmc_usd.data.retarget_motion import (  # noqa: E402
    bone_direction_error,
    detect_name_map,
    motion_quality,
    retarget_clip,
)

pytestmark = pytest.mark.slow  # the first Anny model build takes ~100 s (then cached)


@pytest.fixture(scope="module")
def bodies():
    return dict(zip(PHENOTYPES, make_bodies(list(PHENOTYPES.values()))))


def test_bodies(bodies):
    man, child = bodies["average_man"], bodies["child"]
    assert man.rest_vertices.shape == (13718, 3) and man.faces.shape[1] == 3
    assert len(man.joint_names) == 31 and man.joint_names[0] == "Hips"
    np.testing.assert_allclose(man.weights.sum(1), 1.0, atol=1e-12)
    assert abs(man.rest_vertices[:, 1].min()) < 1e-9  # soles on y = 0
    assert child.height() < 0.8 * man.height()
    # Canonical frame: toes in front (+Z) of the heels, left side on +X.
    toe, foot = man.bind_world[man.index("LeftToeBase"), :3, 3], man.bind_world[man.index("LeftFoot"), :3, 3]
    assert toe[2] > foot[2] and toe[0] > 0
    # Outward-facing triangles: positive enclosed volume.
    v, f = man.rest_vertices, man.faces
    assert np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() > 0
    # Deterministic: built alone it is the same body as built in a batch of four, up to the rounding
    # of matrix products whose kernels depend on the batch's shape (2e-16 m on an AMD EPYC).
    again = make_bodies([PHENOTYPES["average_man"]])[0]
    np.testing.assert_allclose(again.rest_vertices, man.rest_vertices, rtol=0, atol=1e-12)


def test_bind_pose_round_trip(bodies):
    body = bodies["stocky"]
    rot = body.bind_world[None, :, :3, :3]
    world = pose_world(body, rot, body.bind_world[None, 0, :3, 3])
    np.testing.assert_allclose(world[0], body.bind_world, atol=1e-12)
    np.testing.assert_allclose(skin(body, world)[0], body.rest_vertices, atol=1e-10)


def test_cmu_walk_on_anny(bodies, shared_data):
    clip = read_bvh(shared_data / "motions" / "cmu_classic" / "12_03.bvh")
    assert set(detect_name_map(clip).values()) <= set(clip.joint_names)
    for name in ("average_man", "child"):
        body = bodies[name]
        motion = retarget_clip(clip, body, start=clip.frame_time, duration=4.0)
        assert motion.world.shape == (120, 31, 4, 4)
        # Every mapped bone points where the BVH bone points (exact transfer).
        err = bone_direction_error(clip, body, motion)
        assert len(err) >= 18 and max(err.values()) < 1e-4, err
        q = motion_quality(body, motion)
        lo, med, hi = q["min_height_per_frame"]
        assert abs(lo) < 1e-9 and med < 0.04 * body.height() and hi < 0.05 * body.height()
        assert q["knee_hyperextension_deg"] < 5
        assert q["hand_torso_min_dist"] > 0.1 * body.height()
        assert q["knee_gap_min_m"] > 0.05 * body.height()
        # Stride scales with the legs: the child travels less far.
        assert 1.5 < q["root_travel_m"] < 4.5


def test_other_cmu_skeletons_map(bodies, shared_data):
    body = bodies["average_man"]
    for stem in ("02_02", "10_01"):
        clip = read_bvh(shared_data / "motions" / "cmu_classic" / f"{stem}.bvh")
        motion = retarget_clip(clip, body, start=clip.frame_time, duration=1.0)
        err = bone_direction_error(clip, body, motion)
        assert len(err) >= 10 and max(err.values()) < 1e-4, (stem, err)
        assert np.isfinite(motion.world).all()
