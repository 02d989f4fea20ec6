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


def _result_layer(tmp_path, out_dir=None):
    """A target stage retargeted (rest-pose, fast) into a result layer, optionally in another folder."""
    from pxr import Sdf

    src = make_skinned_stage(tmp_path / "src.usda", n_frames=3, start=1.0)
    make_target_stage(tmp_path / "tgt.usda", "multi")
    shot = Sdf.Layer.CreateNew(str(tmp_path / "shot.usda"))
    shot.subLayerPaths = ["tgt.usda", "src.usda"]
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "upAxis", "metersPerUnit"):
        src_layer = Sdf.Layer.FindOrOpen(src)
        if src_layer.pseudoRoot.HasInfo(key):
            shot.pseudoRoot.SetInfo(key, src_layer.pseudoRoot.GetInfo(key))
    shot.Save()
    out_dir = out_dir or tmp_path
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / "res.hmc.usdc"
    assert main(["retarget", str(tmp_path / "shot.usda"), "-t", "/World/Target", "-o", str(out), "-m", "rest-pose",
                 "-q"]) == 0
    return out


def test_info_on_a_result_layer_composes_it_over_its_input(tmp_path, capsys):
    out = _result_layer(tmp_path, tmp_path / "elsewhere")
    alone = stage_info(S.open_stage(str(out)))
    assert alone["totals"]["meshes"] == 0  # overs only: why it needs its input
    assert main(["info", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["file"] == str(out) and data["composed_over"] == str(tmp_path / "shot.usda")
    assert data["totals"]["meshes"] >= 3 and data["skinned_characters"]
    animated = [m for m in data["meshes"] if m["path"].startswith("/World/Target/") and m["time_sampled"]]
    assert animated, data["meshes"]  # the result's points, over the input's meshes
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"composed over its input {tmp_path / 'shot.usda'}" in text


def test_info_on_a_result_layer_whose_input_is_gone_says_so(tmp_path, capsys):
    out = _result_layer(tmp_path)
    (tmp_path / "shot.usda").rename(tmp_path / "moved.usda")
    assert main(["info", str(out)]) == 0
    captured = capsys.readouterr()
    assert "meshes: 0" in captured.out
    warning = [line for line in captured.err.splitlines() if "warning" in line]
    assert len(warning) == 1 and "recorded input" in warning[0] and "shot.usda is missing" in warning[0]
    assert "--shot" in warning[0]
    # the shared function refuses it by name
    import pytest

    with pytest.raises(S.MissingInputError, match="res.hmc.usdc"):
        S.open_result_over_input(str(out))


def test_other_stages_open_as_they_are(tmp_path):
    path = make_skinned_stage(tmp_path / "s.usda")
    stage, over = S.open_result_over_input(path)
    assert over is None and S.recorded_input(path) is None
    assert stage.GetRootLayer().realPath == str((tmp_path / "s.usda").resolve())


def test_counts_are_pluralised(tmp_path):
    info = stage_info(S.open_stage(make_skinned_stage(tmp_path / "s.usda")))
    text = format_info(info)
    assert "1 meshes" not in text and "1 mesh," in text


def test_info_on_a_rig_layer_composes_it_too(tmp_path, capsys):
    from pxr import Sdf

    out = _result_layer(tmp_path)
    assert main(["retarget", str(tmp_path / "shot.usda"), "-t", "/World/Target", "-o", str(out), "-m", "rest-pose",
                 "-q", "--rig", "--overwrite"]) == 0
    rig = tmp_path / "res.hmc.rig.usdc"
    assert dict(Sdf.Layer.FindOrOpen(str(rig)).customLayerData)["hmcUsd"]["inputPath"] == "shot.usda"
    assert main(["info", str(rig), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["composed_over"] == str(tmp_path / "shot.usda")
    assert "/World/Target" in [c["path"] for c in data["skinned_characters"]]  # the rig's SkelRoot
