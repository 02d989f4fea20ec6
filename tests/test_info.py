"""``stage_info`` and the ``hmc-usd info`` command."""

from __future__ import annotations

import json

from click.testing import CliRunner

from hmc_usd.cli.info import info_cmd
from hmc_usd.cli.main import main
from hmc_usd.usd import stage as S
from hmc_usd.usd.info import format_info, stage_info

from usd_fixtures import make_bad_stage, make_point_cache_stage, make_skinned_stage, make_target_stage, prism_mesh


def test_stage_info_skinned(tmp_path):
    path = make_skinned_stage(tmp_path / "s.usda", up_axis="Z", meters_per_unit=None, n_frames=12, start=5)
    info = stage_info(S.open_stage(path))
    assert info["up_axis"] == "Z"
    assert info["meters_per_unit"] == 0.01 and info["meters_per_unit_authored"] is False
    assert (info["start_time_code"], info["end_time_code"]) == (5.0, 16.0)
    assert info["time_codes_per_second"] == 24.0
    (char,) = info["skinned_characters"]
    pts, counts, _ = prism_mesh(6, 9)
    assert char["path"] == "/World/Parent/Char"
    assert char["joints"] == 3 and char["animation"] == "/World/Parent/Char/Skel/Anim"
    assert char["frame_range"] == [5.0, 16.0] and char["frames"] == 12
    assert char["vertices"] == len(pts) and char["triangles"] == int((counts - 2).sum())
    (mesh,) = info["meshes"]
    assert mesh["skel_root"] == "/World/Parent/Char" and mesh["faces"] == len(counts)
    assert info["point_caches"] == []
    json.dumps(info)  # serialisable


def test_stage_info_point_cache_and_instances(tmp_path):
    info = stage_info(S.open_stage(make_point_cache_stage(tmp_path / "pc.usda", n_meshes=2, n_frames=6)))
    assert [c["path"] for c in info["point_caches"]] == ["/World/Cache/Mesh0", "/World/Cache/Mesh1"]
    assert info["point_caches"][0]["frame_range"] == [0.0, 5.0]
    info = stage_info(S.open_stage(make_target_stage(tmp_path / "inst.usda", "instanced")))
    assert [m["instance_proxy"] for m in info["meshes"]] == [True, False]
    assert info["start_time_code"] is None and info["skinned_characters"] == []
    assert info["totals"]["meshes"] == 2
    assert "instance proxy" in format_info(info)


def test_stage_info_real(shared_data):
    info = stage_info(S.open_stage(shared_data / "real" / "CesiumMan.usda"))
    (char,) = info["skinned_characters"]
    assert char["joints"] == 19 and char["frame_range"] == [1.0, 60.0]
    assert char["vertices"] == 3273 and info["time_codes_per_second"] == 30.0


def test_info_cli_text_and_json(tmp_path):
    path = make_skinned_stage(tmp_path / "s.usda")
    runner = CliRunner()
    res = runner.invoke(info_cmd, [path])
    assert res.exit_code == 0, res.output
    assert "/World/Parent/Char" in res.output and "3 joints" in res.output
    res = runner.invoke(info_cmd, [path, "--json"])
    assert res.exit_code == 0
    data = json.loads(res.output)
    assert data["skinned_characters"][0]["frames"] == 10


def test_info_cli_bad_inputs_exit_2(tmp_path, capsys):
    assert main(["info", str(tmp_path / "missing.usda")]) == 2
    assert "missing.usda: file not found" in capsys.readouterr().err
    bad = make_bad_stage(tmp_path / "junk.usda", "not_usd")
    assert main(["info", bad]) == 2
    err = capsys.readouterr().err
    assert "junk.usda" in err and len(err.strip().splitlines()) == 1
