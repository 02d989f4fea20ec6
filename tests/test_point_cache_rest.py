"""A point-cache source's rest: its authored default points, else its first frame; --source-rest-time.

A layer written by ``hmc-usd retarget`` leaves the target's delivered points as the default under
its time samples, so a retarget of a retarget starts from the right rest."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hmc_usd.errors import BadInputError
from hmc_usd.usd.info import format_info, stage_info
from hmc_usd.usd.read_source import read_source
from hmc_usd.usd.stage import open_stage

from usd_fixtures import make_point_cache_stage, make_skinned_stage

REPO = Path(__file__).resolve().parents[1]


def _points(stage, path, time=None):
    from pxr import Usd, UsdGeom

    attr = UsdGeom.Mesh(stage.GetPrimAtPath(path)).GetPointsAttr()
    return np.asarray(attr.Get(Usd.TimeCode.Default() if time is None else time), dtype=np.float64)


def test_default_points_are_the_rest(tmp_path):
    stage = open_stage(make_point_cache_stage(tmp_path / "c.usda", n_frames=6, start=1.0))
    src = read_source(stage, "/World/Cache/Mesh0")
    np.testing.assert_allclose(src.rest_vertices, _points(stage, "/World/Cache/Mesh0"), atol=1e-6)
    assert not np.allclose(src.rest_vertices, src.frames[0], atol=1e-4)  # the first frame is waved
    assert src.rest == "authored default points"


def test_without_default_points_the_first_frame_is_the_rest(tmp_path):
    path = make_point_cache_stage(tmp_path / "c.usda", n_frames=6, start=1.0)
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(path)
    UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cache/Mesh0")).GetPointsAttr().ClearDefault()
    src = read_source(stage, "/World/Cache/Mesh0")
    np.testing.assert_allclose(src.rest_vertices, src.frames[0], atol=1e-12)
    assert src.rest == "first frame (time code 1)"


def test_source_rest_time_overrides(tmp_path):
    stage = open_stage(make_point_cache_stage(tmp_path / "c.usda", n_frames=6, start=1.0))
    src = read_source(stage, "/World/Cache/Mesh0", rest_time=3.0)
    np.testing.assert_allclose(src.rest_vertices, src.frames[2], atol=1e-12)
    assert "3" in src.rest and "--source-rest-time" in src.rest
    again = read_source(stage, "/World/Cache/Mesh0", rest_time="default")
    np.testing.assert_allclose(again.rest_vertices, _points(stage, "/World/Cache/Mesh0"), atol=1e-6)


def test_bad_source_rest_time(tmp_path):
    path = make_point_cache_stage(tmp_path / "c.usda", n_frames=4, start=1.0)
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(path)
    UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cache/Mesh0")).GetPointsAttr().ClearDefault()
    with pytest.raises(BadInputError, match="no authored default points"):
        read_source(stage, "/World/Cache/Mesh0", rest_time="default")
    skinned = open_stage(make_skinned_stage(tmp_path / "s.usda"))
    with pytest.raises(BadInputError, match="point-cache sources only"):
        read_source(skinned, rest_time=2.0)


def test_info_says_which_rest(tmp_path):
    stage = open_stage(make_point_cache_stage(tmp_path / "c.usda", n_frames=4, start=1.0))
    info = stage_info(stage)
    assert {c["rest"] for c in info["point_caches"]} == {"authored default points"}
    assert "rest: authored default points" in format_info(info)


@pytest.mark.slow
def test_a_retarget_of_a_retarget_starts_from_the_delivered_rest(tmp_path):
    """S → T written as a layer, then T's result read back as a point-cache source: its rest is T's
    delivered mesh (not the first retargeted frame) and its frames are the written points."""
    from hmc_usd.api import retarget
    from hmc_usd.usd.read_target import read_target

    stage_path = REPO / "sample_stages" / "walk_to_tall.usda"
    first = retarget(str(stage_path), target="/World/Tall", frames="1:6", method="nn-transfer")
    first.write(tmp_path / "tall.usdc", shot_path=tmp_path / "shot.usda")
    shot = open_stage(str(tmp_path / "shot.usda"))
    src = read_source(shot, "/World/Tall")
    assert src.rest == "authored default points"
    delivered = read_target(open_stage(str(stage_path)), "/World/Tall")
    np.testing.assert_allclose(src.rest_vertices, delivered.rest_vertices, atol=1e-5)
    np.testing.assert_allclose(src.frames, first.points, atol=1e-4)
