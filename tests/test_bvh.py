"""BVH reader and forward kinematics against a hand-computed frame."""

from __future__ import annotations

import numpy as np
import pytest

from hmc_usd.data.bvh import clip_world, parse_bvh, read_bvh, rest_world
from hmc_usd.errors import BadInputError

# root --(0,1,0)--> mid --(0,0,2)--> tip --End Site (1,0,0)
TINY = """HIERARCHY
ROOT root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT mid
  {
    OFFSET 0 1 0
    CHANNELS 3 Xrotation Zrotation Yrotation
    JOINT tip
    {
      OFFSET 0 0 2
      CHANNELS 2 Xrotation Yrotation
      End Site
      {
        OFFSET 1 0 0
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 90 0 0   90 0 0   90 90
0 0 0 0 0 0    0 0 0    0 0
"""


def test_hierarchy_and_channels():
    clip = parse_bvh(TINY)
    assert clip.joint_names == ["root", "mid", "tip"]
    assert clip.parents.tolist() == [-1, 0, 1]
    assert clip.rotation_orders == ["ZXY", "XZY", "XY"]
    assert clip.frame_time == 0.5 and clip.frame_count == 2
    np.testing.assert_allclose(clip.offsets, [[0, 0, 0], [0, 1, 0], [0, 0, 2]])
    np.testing.assert_allclose(clip.end_sites[2], [1, 0, 0])
    np.testing.assert_allclose(clip.root_translations[0], [1, 2, 3])


def test_forward_kinematics_hand_computed():
    clip = parse_bvh(TINY)
    world = clip_world(clip)
    # Frame 0 by hand: root at (1,2,3) turned 90° about Z (x→y, y→−x).
    # mid = root + Rz·(0,1,0) = (0,2,3); tip = mid + Rz·Rx·(0,0,2) = (2,2,3).
    np.testing.assert_allclose(world[0, :, :3, 3], [[1, 2, 3], [0, 2, 3], [2, 2, 3]], atol=1e-12)
    # End Site through tip's rotation Rz·Rx·Rx·Ry (listed order): (1,0,0) → (0,0,1).
    end = world[0, 2] @ np.array([1.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(end[:3], [2, 2, 4], atol=1e-12)
    # Frame 1 is all zeros: the rest pose.
    np.testing.assert_allclose(world[1], rest_world(clip), atol=1e-12)
    np.testing.assert_allclose(world[1, :, :3, 3], [[0, 0, 0], [0, 1, 0], [0, 1, 2]])


def test_rotation_order_matters():
    swapped = TINY.replace("CHANNELS 2 Xrotation Yrotation", "CHANNELS 2 Yrotation Xrotation")
    world = clip_world(parse_bvh(swapped))
    # Now tip's rotation is Rz·Rx·Ry·Rx: (1,0,0) → (−1,0,0).
    end = world[0, 2] @ np.array([1.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(end[:3], [1, 2, 3], atol=1e-12)


def test_rotations_are_orthonormal():
    clip = parse_bvh(TINY)
    r = clip.rotations
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)


@pytest.mark.parametrize(
    "bad",
    [
        TINY.replace("Frames: 2", "Frames: 3"),
        TINY.replace("OFFSET 0 1 0", "OFFSET 0 one 0"),
        TINY.replace("HIERARCHY", "HIERARCH"),
        TINY.replace("Xrotation Zrotation Yrotation", "Xrotation Qrotation Yrotation"),
    ],
)
def test_malformed(bad):
    with pytest.raises(BadInputError, match="BVH"):
        parse_bvh(bad, "x.bvh")


def test_missing_file(tmp_path):
    with pytest.raises(BadInputError, match="cannot read"):
        read_bvh(tmp_path / "nope.bvh")


def test_cmu_clips_parse(shared_data):
    for path in sorted((shared_data / "motions" / "cmu_classic").glob("*.bvh")):
        clip = read_bvh(path)
        assert clip.frame_count > 100
        assert np.isfinite(clip.rotations).all()
        world = clip_world(clip, slice(0, 5))
        assert np.isfinite(world).all()
