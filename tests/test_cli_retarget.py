"""`hmc-usd retarget` end to end: exit codes, one-line errors, nothing written on bad input."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

from hmc_usd.cli.main import main
from usd_fixtures import make_bad_stage, make_skinned_stage, make_target_stage


def _shot(tmp_path: Path, *layers: str, name="shot.usda") -> str:
    """A root layer sublayering the given layers (strongest first), like the shared stages."""
    layer = Sdf.Layer.CreateNew(str(tmp_path / name))
    layer.subLayerPaths = [str(Path(p).name) for p in layers]
    src = Sdf.Layer.FindOrOpen(layers[-1])
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "upAxis", "metersPerUnit"):
        if src.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, src.pseudoRoot.GetInfo(key))
    layer.Save()
    return str(tmp_path / name)


def _digest(paths) -> dict:
    return {p: hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths}


@pytest.fixture
def good_shot(tmp_path):
    src = make_skinned_stage(tmp_path / "src.usda", n_frames=6, start=1.0)
    tgt = make_target_stage(tmp_path / "tgt.usda", "multi")
    return _shot(tmp_path, tgt, src), [src, tgt]


def run(args, capsys):
    rc = main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_retarget_writes_layers_and_json(good_shot, tmp_path, capsys):
    shot, inputs = good_shot
    before = _digest(inputs + [shot])
    out = tmp_path / "res.hmc.usdc"
    composed = tmp_path / "composed.usda"
    rc, stdout, err = run(["retarget", shot, "--target", "/World/Target", "-o", out, "--shot", composed,
                           "--rig", "--json", "--method", "nn-transfer"], capsys)
    assert rc == 0, err
    summary = json.loads(stdout)
    assert summary["frame_count"] == 6 and summary["target_meshes"] >= 2
    assert summary["method"] == "nn-transfer"
    for key in ("result", "rig", "shot", "shot_rig"):
        assert Path(summary["written"][key]).is_file()
    assert _digest(inputs + [shot]) == before, "inputs must be byte-identical"
    # The composed shot animates every target mesh at every frame.
    stage = Usd.Stage.Open(str(composed))
    meshes = [p for p in Usd.PrimRange(stage.GetPrimAtPath("/World/Target")) if p.IsA(UsdGeom.Mesh)]
    assert meshes
    for prim in meshes:
        attr = UsdGeom.Mesh(prim).GetPointsAttr()
        assert attr.GetTimeSamples() == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
        assert not np.allclose(np.asarray(attr.Get(1.0)), np.asarray(attr.Get(6.0)))


def test_default_output_next_to_input_and_overwrite_guard(good_shot, tmp_path, capsys):
    shot, _ = good_shot
    rc, _, err = run(["retarget", shot, "-t", "/World/Target", "-q", "-m", "rest-pose"], capsys)
    assert rc == 0, err
    assert (tmp_path / "shot.hmc.usdc").is_file()
    rc, _, err = run(["retarget", shot, "-t", "/World/Target", "-q", "-m", "rest-pose"], capsys)
    assert rc == 2 and "--overwrite" in err
    rc, _, err = run(["retarget", shot, "-t", "/World/Target", "-q", "-m", "rest-pose", "--overwrite"], capsys)
    assert rc == 0, err


def test_default_output_keeps_a_versioned_stem(good_shot, tmp_path, capsys):
    """shot.v002.usda -> shot.v002.hmc.usdc (the help's <stem>): two versions never share a result."""
    shot, _ = good_shot
    versioned = tmp_path / "shot.v002.usda"
    versioned.write_bytes(Path(shot).read_bytes())
    rc, _, err = run(["retarget", versioned, "-t", "/World/Target", "-q", "-m", "rest-pose"], capsys)
    assert rc == 0, err
    assert (tmp_path / "shot.v002.hmc.usdc").is_file() and not (tmp_path / "shot.hmc.usdc").exists()


def _bad_target_shot(tmp_path, kind):
    src = make_skinned_stage(tmp_path / "src.usda", n_frames=4)
    bad = make_bad_stage(tmp_path / "bad.usda", kind)
    return _shot(tmp_path, bad, src)


@pytest.mark.parametrize(
    "case, expect",
    [
        ("missing_prim", "/World/Nope"),
        ("not_mesh", "/World/Target"),
        ("empty_mesh", "/World/Target/Body"),
        ("nan_points", "/World/Target/Body"),
        ("no_animation", "no animated source"),
        ("unreadable", "missing.usda"),
        ("not_usd", "junk.usda"),
        ("frames_out_of_range", "frames"),
        ("output_not_writable", "does not exist"),
        ("bad_method", "unknown method"),
        ("bad_frames_syntax", "frames"),
        ("rig_on_mesh_target", "shot.usda:/World/Target/Body: a rig needs"),
        ("target_is_source", "shot.usda:/World/Parent/Char: target is (inside) the source"),
        ("target_holds_source", "shot.usda:/World: target holds meshes of the source character"),
    ],
)
def test_bad_inputs_exit_2_one_line_nothing_written(case, expect, tmp_path, capsys):
    target = "/World/Target"
    extra = []
    out = tmp_path / "out.hmc.usdc"
    if case in ("not_mesh", "empty_mesh", "nan_points"):
        stage = _bad_target_shot(tmp_path, case)
    elif case == "no_animation":
        src = make_bad_stage(tmp_path / "src.usda", "no_animation")
        stage = _shot(tmp_path, make_target_stage(tmp_path / "tgt.usda"), src)
    elif case == "unreadable":
        stage = tmp_path / "missing.usda"
    elif case == "not_usd":
        stage = make_bad_stage(tmp_path / "junk.usda", "not_usd")
    else:
        src = make_skinned_stage(tmp_path / "src.usda", n_frames=4)
        stage = _shot(tmp_path, make_target_stage(tmp_path / "tgt.usda"), src)
        if case == "missing_prim":
            target = "/World/Nope"
        elif case == "frames_out_of_range":
            extra = ["--frames", "500:600"]
        elif case == "bad_frames_syntax":
            extra = ["--frames", "a:b"]
        elif case == "output_not_writable":
            out = tmp_path / "no" / "such" / "dir" / "out.usdc"
        elif case == "bad_method":
            extra = ["--method", "magic"]
        elif case == "target_is_source":
            target = "/World/Parent/Char"
        elif case == "target_holds_source":
            target = "/World"
        elif case == "rig_on_mesh_target":
            target, extra = "/World/Target/Body", ["--rig", "-m", "rest-pose"]
    before = set(tmp_path.rglob("*"))
    rc, stdout, err = run(["retarget", stage, "--target", target, "-o", out, "-q", *extra], capsys)
    assert rc == 2, (rc, err)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert expect in lines[0], lines[0]
    assert set(tmp_path.rglob("*")) == before, "nothing may be written on bad input"


def test_source_discovery_error_lists_candidates(tmp_path, capsys):
    a = make_skinned_stage(tmp_path / "a.usda", n_frames=3)
    # A second, independent animated character: a point cache next to the SkelRoot.
    from usd_fixtures import make_point_cache_stage

    b = make_point_cache_stage(tmp_path / "b.usda", n_frames=3, start=1.0)
    tgt = make_target_stage(tmp_path / "t.usda")
    shot = _shot(tmp_path, tgt, b, a)
    rc, _, err = run(["retarget", shot, "-t", "/World/Target", "-q"], capsys)
    assert rc == 2 and "--source" in err, err


def test_info_command_json(good_shot, capsys):
    shot, _ = good_shot
    rc, stdout, err = run(["info", shot, "--json"], capsys)
    assert rc == 0, err
    info = json.loads(stdout)
    assert info["up_axis"] == "Y"
    assert [c["path"] for c in info["skinned_characters"]] == ["/World/Parent/Char"]
    assert {"/World/Target/A", "/World/Target/Sub/B"} <= {m["path"] for m in info["meshes"]}


def test_read_only_directory_refused_even_for_root(good_shot, tmp_path, capsys):
    import os

    shot, _ = good_shot
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o555)
    try:
        rc, _, err = run(["retarget", shot, "-t", "/World/Target", "-o", ro / "x.usdc", "-q", "-m", "rest-pose"],
                         capsys)
    finally:
        os.chmod(ro, 0o755)
    assert rc == 2 and "not writable" in err
    assert list(ro.iterdir()) == []


def test_unexpected_errors_are_one_line(monkeypatch, good_shot, capsys):
    import hmc_usd.api

    def boom(*a, **k):
        raise RuntimeError("kaboom\nsecond line")

    monkeypatch.setattr(hmc_usd.api, "retarget", boom)
    monkeypatch.delenv("HMC_USD_DEBUG", raising=False)
    shot, _ = good_shot
    rc, _, err = run(["retarget", shot, "-t", "/World/Target", "-q", "--overwrite"], capsys)
    assert rc == 1
    assert err.strip().splitlines() == ["hmc-usd: internal error: RuntimeError: kaboom (HMC_USD_DEBUG=1 shows the traceback)"]


def test_rig_on_a_mesh_target_is_refused_before_computing(good_shot, tmp_path, capsys, monkeypatch):
    import hmc_usd.methods.rest_pose as rp

    called = []
    monkeypatch.setattr(rp.RestPose, "retarget", lambda *a, **k: called.append(1))
    shot, _ = good_shot
    stage = Usd.Stage.Open(shot)
    mesh = next(str(p.GetPath()) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh) and p.GetPath().HasPrefix("/World/Target"))
    rc, _, err = run(["retarget", shot, "-t", mesh, "--rig", "-q", "-m", "rest-pose", "-o", tmp_path / "r.usdc"], capsys)
    assert rc == 2 and "rig needs a target prim above its meshes" in err
    assert not called and not (tmp_path / "r.usdc").exists()


def _tiny_checkpoint(tmp_path):
    """A 6-part untrained checkpoint of the user's (``tmp_path/mine.pt``)."""
    torch = pytest.importorskip("torch")
    from hmc_usd.model.checkpoint import save_checkpoint
    from hmc_usd.model.hmc import HMC, HMCConfig

    torch.manual_seed(0)
    ckpt = tmp_path / "mine.pt"
    save_checkpoint(ckpt, HMC(HMCConfig(levels=0, parts=6, code_dim=16, widths=(16, 16, 16), hidden=32,
                                        decoder_hidden=32, part_embed=4)),
                    meta={"working_vertices": 300, "ratio": 0.6, "eps": 0.01, "name": "mine"})
    return ckpt


def test_weights_option_uses_the_given_checkpoint(good_shot, tmp_path, capsys):
    from hmc_usd.model.checkpoint import sha256

    ckpt = _tiny_checkpoint(tmp_path)
    shot, _ = good_shot
    out = tmp_path / "mine.hmc.usdc"
    rc, stdout, err = run(["retarget", shot, "-t", "/World/Target", "-o", out, "--weights", ckpt, "--json"], capsys)
    assert rc == 0, err
    assert json.loads(stdout)["parts"] == 6  # the tiny model's handles, not the shipped 80
    layer = Sdf.Layer.FindOrOpen(str(out))
    assert sha256(ckpt) in json.dumps(dict(layer.customLayerData), default=str)
    # errors: another method, a missing file (one line, exit 2, nothing written)
    for args, msg in ((["--method", "nn-transfer", "--weights", ckpt], "--weights is for --method hmc"),
                      (["--weights", tmp_path / "nope.pt"], "no such checkpoint file")):
        o = tmp_path / "x.usdc"
        rc, _, err = run(["retarget", shot, "-t", "/World/Target", "-o", o, *args], capsys)
        assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1 and not o.exists()


def test_weights_from_the_environment(good_shot, tmp_path, capsys, monkeypatch):
    """$HMC_USD_WEIGHTS stands in for --weights (hmc only: the other methods ignore it)."""
    ckpt = _tiny_checkpoint(tmp_path)
    shot, _ = good_shot
    monkeypatch.setenv("HMC_USD_WEIGHTS", str(ckpt))
    rc, stdout, err = run(["retarget", shot, "-t", "/World/Target", "-o", tmp_path / "a.usdc", "--json"], capsys)
    assert rc == 0, err
    assert json.loads(stdout)["parts"] == 6 and json.loads(stdout)["weights"] == str(ckpt)
    rc, stdout, err = run(["retarget", shot, "-t", "/World/Target", "-o", tmp_path / "b.usdc", "-m", "nn-transfer",
                           "--json"], capsys)
    assert rc == 0, err
    assert json.loads(stdout)["weights"] is None
    monkeypatch.setenv("HMC_USD_WEIGHTS", str(tmp_path / "nope.pt"))
    o = tmp_path / "x.usdc"
    rc, _, err = run(["retarget", shot, "-t", "/World/Target", "-o", o], capsys)
    assert rc == 2 and "no such checkpoint file ($HMC_USD_WEIGHTS)" in err and not o.exists()


def test_detail_option(good_shot, tmp_path, capsys):
    """hmc's detail transfer is on by default and recorded; --no-detail makes points and rig agree."""
    pytest.importorskip("torch")
    shot, _ = good_shot
    summaries = {}
    for flag in ("--detail", "--no-detail"):
        out = tmp_path / f"{flag[2:]}.hmc.usdc"
        rc, stdout, err = run(["retarget", shot, "-t", "/World/Target", "-o", out, "--rig", "--json", flag], capsys)
        assert rc == 0, err
        summaries[flag] = json.loads(stdout)
        layer = Sdf.Layer.FindOrOpen(str(out))
        assert dict(layer.customLayerData)["hmcUsd"]["detail"] is (flag == "--detail")
    # The fixture's prisms have no two feet: the CLI's hmc falls back to nn-transfer (no detail) on them, so
    # the rig's distance from the points is measured on hmc's own path (the fallback off, in Python).
    import hmc_usd

    height = 1.0  # the fixture's target is about a metre tall
    err = {}
    for detail in (True, False):
        result = hmc_usd.retarget(shot, "/World/Target", method_options={"detail": detail, "fallback": False})
        assert result.output.info["route"]["path"] == "hmc"
        err[detail] = result.write(tmp_path / f"api_{detail}.usdc", rig=True)["rig_max_error"]
    assert err[False] < 1e-4 * height < err[True], err
    o = tmp_path / "x.usdc"
    rc, _, err = run(["retarget", shot, "-t", "/World/Target", "-o", o, "-m", "nn-transfer", "--no-detail"], capsys)
    assert rc == 2 and "--detail / --no-detail are for --method hmc" in err and not o.exists()


@pytest.mark.parametrize("heads, said", [("builds head", True), ("default heads", False), (None, False)])
def test_summary_says_when_the_builds_head_skinned_the_pair(heads, said):
    from types import SimpleNamespace

    from hmc_usd.cli.retarget import _summary

    info = {"heads": heads} if heads else {}
    result = SimpleNamespace(source=SimpleNamespace(prim_path="/World/Source"),
                             target=SimpleNamespace(prim_path="/World/Robot", meshes=[0]), method="hmc",
                             times=np.arange(1.0, 4.0), vertex_count=10, part_weights=np.zeros((10, 40)),
                             timings={}, output=SimpleNamespace(info=info, detail=None))
    summary, lines = _summary("shot.usda", "out.usdc", None, False, None, result, {"result": "out.usdc"}, 1.0)
    assert any("builds head" in n["text"] for n in summary.get("notes", ())) is said, summary
    assert all(n["level"] == "info" for n in summary.get("notes", ()))  # nothing to do about it: no warning
    assert (summary.get("heads") == "builds head") is said


# --------------------------------------------------------------------------- issue 26: order, notes, -v, paths


@pytest.mark.parametrize("args, said", [
    (["-t", "/World/Targt"], "/World/Targt: target prim not found; did you mean /World/Target?"),
    (["-t", "/World/Target", "--method", "hmcc"], "unknown method 'hmcc' (did you mean hmc?)"),
    (["-t", "/World/Target", "-s", "/World/Nope"], "/World/Nope: source prim not found"),
])
def test_the_request_is_checked_before_the_outputs(good_shot, tmp_path, capsys, args, said):
    """A typo on a second run is named as such, not as "output exists"."""
    shot, _ = good_shot
    out = tmp_path / "res.hmc.usdc"
    out.write_bytes(b"an earlier result")
    rc, stdout, err = run(["retarget", shot, "-o", out, *args], capsys)
    assert rc == 2 and said in err and "exists" not in err, err
    assert len(err.strip().splitlines()) == 1 and out.read_bytes() == b"an earlier result"


def test_without_shot_the_summary_says_how_to_view_the_result(good_shot, tmp_path, capsys):
    shot, _ = good_shot
    out = tmp_path / "res.hmc.usdc"
    rc, stdout, err = run(["retarget", shot, "-t", "/World/Target", "-o", out, "-m", "rest-pose"], capsys)
    assert rc == 0, err
    assert f"hmc-usd preview {out}" in stdout and "--shot" in stdout, stdout
    rc, stdout, err = run(["retarget", shot, "-t", "/World/Target", "-o", out, "-m", "rest-pose", "--overwrite",
                           "--shot", tmp_path / "s.usda"], capsys)
    assert rc == 0 and "view it" not in stdout, stdout


def test_verbose_after_the_command_name(good_shot, tmp_path, capsys):
    shot, _ = good_shot
    args = [shot, "-t", "/World/Target", "-o", tmp_path / "res.hmc.usdc", "-m", "rest-pose", "--overwrite"]
    for argv in (["-v", "retarget", *args], ["retarget", *args, "-v"]):
        rc, _, err = run(argv, capsys)
        assert rc == 0 and "hmc-usd: info: total:" in err, (argv, err)
    rc, _, err = run(["retarget", *args], capsys)
    assert rc == 0 and "info:" not in err, err
    rc, stdout, _ = run(["retarget", "--help"], capsys)
    assert "-v, --verbose" in stdout


@pytest.mark.parametrize("absolute", [False, True])
def test_absolute_paths(good_shot, tmp_path, capsys, absolute):
    import os

    shot, _ = good_shot
    out_dir = tmp_path / "deep" / "er"
    out_dir.mkdir(parents=True)
    args = ["retarget", shot, "-t", "/World/Target", "-o", out_dir / "res.hmc.usdc", "--shot", out_dir / "s.usda",
            "-m", "rest-pose"] + (["--absolute-paths"] if absolute else [])
    rc, _, err = run(args, capsys)
    assert rc == 0, err
    shot_layer = Sdf.Layer.FindOrOpen(str(out_dir / "s.usda"))
    subs = list(shot_layer.subLayerPaths)
    recorded = dict(Sdf.Layer.FindOrOpen(str(out_dir / "res.hmc.usdc")).customLayerData)["hmcUsd"]["inputPath"]
    for ref in (subs[1], recorded):
        assert os.path.isabs(ref) is absolute, ref
        assert os.path.normpath(os.path.join(out_dir, ref)) == os.path.normpath(shot)
    assert (subs[1] == os.path.abspath(shot)) if absolute else subs[1].startswith("../../")


def _info(**kw):
    from hmc_usd.cli.retarget import status_notes

    return status_notes(kw, "out.usdc")


def test_status_notes_have_a_level_and_advice():
    fell = _info(fallback="nn-transfer", fallbackReason="target not humanoid")
    assert [n["level"] for n in fell] == ["warning"] and "hmc-usd preview out.usdc" in fell[0]["text"]
    assert "--method nn-transfer" in fell[0]["text"]
    rest = _info(sourceRest="as delivered", targetRest="not trusted")
    assert [n["level"] for n in rest] == ["info"]
    assert "target's rest" in rest[0]["text"] and "hmc-usd preview" in rest[0]["text"]
    refined = _info(jointRefinement="not used: the source is outside its range")
    assert [n["level"] for n in refined] == ["info"] and "nothing to do" in refined[0]["text"]
    copied = _info(route={"path": "copy", "reason": "the target is on the source's surface"}, heads="none (copy)")
    assert [n["level"] for n in copied] == ["info"] and "copied" in copied[0]["text"]
    assert _info(sourceRest="as delivered", targetRest="as delivered", jointRefinement="refined",
                 fallback="none", route={"path": "hmc"}) == []


def test_notes_are_logged_warning_only_when_it_matters(good_shot, tmp_path, capsys, monkeypatch):
    """An info note is seen with -v only; a fallback is a warning, also without -v."""
    from hmc_usd.methods.rest_pose import RestPose

    real = RestPose.retarget_many
    info = {}

    def with_info(self, *a, **kw):
        outs = real(self, *a, **kw)
        for o in outs:
            o.info = dict(o.info or {}, **info)
        return outs

    monkeypatch.setattr(RestPose, "retarget_many", with_info)
    shot, _ = good_shot
    args = ["retarget", shot, "-t", "/World/Target", "-o", tmp_path / "r.usdc", "-m", "rest-pose", "--overwrite"]
    info.update(jointRefinement="not used: the source is outside its range")
    rc, stdout, err = run(args, capsys)
    assert rc == 0 and "joint points" not in err + stdout, err
    rc, _, err = run(args + ["-v"], capsys)
    assert rc == 0 and "hmc-usd: info: " in err and "joint points not refined" in err, err
    info.update(fallback="nn-transfer", fallbackReason="target not humanoid")
    rc, stdout, err = run(args + ["--json"], capsys)
    assert rc == 0 and "hmc-usd: warning: " in err and "fell back to nn-transfer" in err, err
    assert [n["level"] for n in json.loads(stdout)["notes"]] == ["warning", "info"]


def test_method_options_on_the_command_line(good_shot, tmp_path, capsys):
    """-O KEY=VALUE passes a method option (as eval's NAME:key=value), recorded in the layer; a bad one is
    one line, exit 2, nothing written."""
    pytest.importorskip("torch")
    shot, _ = good_shot
    out = tmp_path / "fb.hmc.usda"
    rc, stdout, err = run(["retarget", shot, "-t", "/World/Target", "-o", out, "--json", "-O", "fallback=false",
                           "-O", "centring=box"], capsys)
    assert rc == 0, err
    assert json.loads(stdout)["route"] == "hmc"  # the fixture's prisms fall back unless told not to
    data = dict(Sdf.Layer.FindOrOpen(str(out)).customLayerData)["hmcUsd"]
    assert json.loads(data["inputs"]["options"]) == {"fallback": False, "centring": "box"}
    assert data["centring"] == "box"
    for args, said in ((["-O", "bogus=1"], "hmc has no option 'bogus'"), (["-O", "builds"], "expected KEY=VALUE"),
                       (["-O", "weights=a.pt"], "use --weights"),
                       (["-m", "nn-transfer", "-O", "centring=box"], "nn-transfer has no option 'centring'"),
                       (["-m", "rest-pose", "-O", "parts=3"], "(it takes none)"),
                       (["-m", "nn-transfer", "-O", "parts=abc"], "parts must be an integer >= 1, got 'abc'"),
                       (["-m", "nn-transfer", "-O", "parts=3.5"], "parts must be an integer >= 1, got 3.5"),
                       (["-m", "nn-transfer", "-O", "normal_check=maybe"], "normal_check must be true or false"),
                       (["-O", "translation=abc"], "translation='abc'"),
                       (["-O", "centring=sideways"], "centring")):
        o = tmp_path / "x.usdc"
        rc, _, err = run(["retarget", shot, "-t", "/World/Target", "-o", o, *args], capsys)
        assert rc == 2 and said in err and len(err.strip().splitlines()) == 1 and not o.exists(), err
    # a value is checked before the outputs: an existing output does not hide it
    rc, _, err = run(["retarget", shot, "-t", "/World/Target", "-o", out, "-O", "centring=sideways"], capsys)
    assert rc == 2 and "centring" in err and "exists" not in err, err
