"""The evaluation harness end to end on tiny synthetic UsdSkel characters.

A two-joint "arm" (a box strip along X) bends at its elbow.  Test cases are
written in the documented ``cases.json`` format; PMDs are compared with
numbers computed here directly from the arrays we authored.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, Vt

from hmc_usd.cli.main import main
from hmc_usd.errors import BadInputError, HmcError
from hmc_usd.eval import suite
from hmc_usd.eval.cases import case_tasks, load_manifest
from hmc_usd.eval.metrics import mesh_height
from hmc_usd.usd.export_skel import export_skinned_character, export_static_mesh, set_stage_metadata

T = 6
TIMES = np.arange(1.0, T + 1.0)


def _strip(n=8, length=2.0):
    """A strip of boxes along X: vertices (4n+4, 3), triangles, two-joint weights."""
    xs = np.linspace(0.0, length, n + 1)
    ring = np.array([[0, -0.1, -0.1], [0, 0.1, -0.1], [0, 0.1, 0.1], [0, -0.1, 0.1]])
    v = np.concatenate([ring + [x, 0, 0] for x in xs])
    # A tall-ish character so the height is not tiny: lift and stand it on a post.
    v[:, 1] += 1.0
    faces = []
    for i in range(n):
        for k in range(4):
            a, b = 4 * i + k, 4 * i + (k + 1) % 4
            faces += [[a, b, b + 4], [a, b + 4, a + 4]]
    w = np.clip(v[:, 0] / length * 2 - 0.5, 0, 1)  # blend around the elbow at x = length/2
    weights = np.stack([1 - w, w], axis=1)
    return v, np.array(faces), weights


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


def _skel_anim(length=2.0):
    bind = np.stack([np.eye(4), np.eye(4)])
    bind[0, :3, 3] = [0, 1.0, 0]
    bind[1, :3, 3] = [length / 2, 1.0, 0]
    rest_local = np.stack([bind[0], np.linalg.inv(bind[0]) @ bind[1]])
    local = np.empty((T, 2, 4, 4))
    for t in range(T):
        local[t, 0] = bind[0]
        local[t, 0, :3, 3] += [0.05 * t, 0, 0]
        local[t, 1] = rest_local[1] @ _rot_z(0.25 * t)
    world = np.stack([local[:, 0], local[:, 0] @ local[:, 1]], axis=1)
    return bind, rest_local, local, world


def _posed(v, weights, bind, world):
    skin = world @ np.linalg.inv(bind)[None]
    vh = np.c_[v, np.ones(len(v))]
    per_joint = np.einsum("tjab,vb->tjva", skin, vh)[..., :3]
    return np.einsum("vj,tjva->tva", weights, per_joint)


@pytest.fixture(scope="module")
def case_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cases")
    v, f, w = _strip()
    bind, rest_local, local, world = _skel_anim()
    stage = Usd.Stage.CreateNew(str(d / "arm.usda"))
    set_stage_metadata(stage, 24, TIMES[0], TIMES[-1])
    UsdGeom.Xform.Define(stage, "/World")
    export_skinned_character(stage, "/World/Arm", v, f, w, ["Shoulder", "Shoulder/Elbow"], bind, rest_local,
                             local, TIMES, mesh_name="Body")
    export_static_mesh(stage, "/World/Arm_Target", v, f, mesh_name="Body")
    # A second, different target: the same strip, thicker and shifted.
    v2 = v * [1.0, 1.0, 1.5] + [0.0, 0.0, 3.0]
    export_static_mesh(stage, "/World/Other", v2, f, mesh_name="Body")
    stage.GetRootLayer().Save()

    # A made-up ground truth for ret.: the Other strip translated upward per frame.
    gt_pts = np.stack([v2 + [0.0, 0.1 * t, 0.0] for t in range(T)])
    gt_layer = Sdf.Layer.CreateNew(str(d / "other.gt.usda"))
    gt_stage = Usd.Stage.Open(gt_layer)
    set_stage_metadata(gt_stage, 24, TIMES[0], TIMES[-1])
    mesh = UsdGeom.Mesh.Define(gt_stage, "/World/Other_GT/Body")
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(f)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(f.reshape(-1).tolist()))
    attr = mesh.CreatePointsAttr()
    for t, code in enumerate(TIMES):
        attr.Set(Vt.Vec3fArray.FromNumpy(gt_pts[t].astype(np.float32)), float(code))
    gt_layer.Save()

    manifest = {
        "format": "hmc-usd-eval-cases", "version": 1, "set": "toy",
        "cases": [
            {"name": "arm→other", "task": "ret", "stage": "arm.usda", "source": "/World/Arm",
             "target": "/World/Other", "ground_truth": {"layer": "other.gt.usda", "prim": "/World/Other_GT"}},
            {"name": "arm", "task": "rec", "stage": "arm.usda", "source": "/World/Arm",
             "target": "/World/Arm_Target"},
            {"name": "arm→other→arm", "task": "cyc", "stage": "arm.usda", "source": "/World/Arm",
             "via": "/World/Other", "target": "/World/Arm_Target"},
        ],
    }
    (d / "cases.json").write_text(json.dumps(manifest))
    return {"dir": d, "v": v, "v2": v2, "gt_ret": gt_pts, "posed": _posed(v, w, bind, world)}


def _by_kind(records, kind, method):
    return next(r for r in records if r["kind"] == kind and r["method"] == method)


def test_rest_pose_pmd_matches_hand_computation(case_dir):
    tasks = case_tasks(case_dir["dir"])
    assert [t.kind for t in tasks] == ["ret", "rec", "cyc"]
    records, notes = suite.run_suite(["rest-pose"], tasks)
    assert notes == []
    v, v2, posed = case_dir["v"], case_dir["v2"], case_dir["posed"]
    # rec./cyc.: the target stays at v; the truth is the skinned source (computed here, float32 authored).
    expected_rec = np.linalg.norm(posed - v, axis=-1).mean() / mesh_height(v)
    assert _by_kind(records, "rec", "rest-pose")["pmd"] == pytest.approx(expected_rec, rel=1e-5)
    assert _by_kind(records, "cyc", "rest-pose")["pmd"] == pytest.approx(expected_rec, rel=1e-5)
    # ret.: the truth rises by 0.1 t; mean offset 0.1 · mean(0..5) = 0.25, over the Other's height.
    assert _by_kind(records, "ret", "rest-pose")["pmd"] == pytest.approx(0.25 / mesh_height(v2), rel=1e-5)
    assert expected_rec > 0.01  # the motion is big enough for the comparison to mean something


def test_nn_transfer_reconstructs_its_own_motion(case_dir):
    records, notes = suite.run_suite(["nn-transfer", "rest-pose"], case_tasks(case_dir["dir"]))
    assert not notes, notes
    rec_nn, rec_rest = _by_kind(records, "rec", "nn-transfer"), _by_kind(records, "rec", "rest-pose")
    assert rec_nn["pmd"] < 0.2 * rec_rest["pmd"]
    assert rec_nn["frames"] == T and rec_nn["vertices"] == len(case_dir["v"])


def test_mismatched_vertex_counts_fail_loudly(case_dir, tmp_path):
    # The ground truth of a ret. case has fewer vertices than the target.
    d = tmp_path
    (d / "arm.usda").write_text((case_dir["dir"] / "arm.usda").read_text())
    layer = Sdf.Layer.CreateNew(str(d / "bad.gt.usda"))
    st = Usd.Stage.Open(layer)
    set_stage_metadata(st, 24, TIMES[0], TIMES[-1])
    mesh = UsdGeom.Mesh.Define(st, "/World/GT/Body")
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2]))
    attr = mesh.CreatePointsAttr()
    for code in TIMES:
        attr.Set(Vt.Vec3fArray.FromNumpy(np.eye(3, dtype=np.float32) * code), float(code))
    layer.Save()
    (d / "cases.json").write_text(json.dumps({
        "format": "hmc-usd-eval-cases", "version": 1, "set": "bad",
        "cases": [{"name": "bad", "task": "ret", "stage": "arm.usda", "source": "/World/Arm",
                   "target": "/World/Other", "ground_truth": {"layer": "bad.gt.usda", "prim": "/World/GT"}}]}))
    (task,) = case_tasks(d)
    with pytest.raises(HmcError, match="vertices"):
        task.evaluate("rest-pose")


@pytest.mark.parametrize(
    "change, message",
    [
        ({"format": "other"}, "format"),
        ({"cases": []}, "non-empty"),
        ({"cases": [{"name": "x", "task": "ret", "stage": "arm.usda", "target": "/World/Other"}]}, "ground_truth"),
        ({"cases": [{"name": "x", "task": "cyc", "stage": "arm.usda", "target": "/World/Other"}]}, "via"),
        ({"cases": [{"name": "x", "task": "bogus", "stage": "arm.usda", "target": "/World/Other"}]}, "task"),
        ({"cases": [{"name": "x", "task": "rec", "stage": "missing.usda", "target": "/A"}]}, "not found"),
    ],
)
def test_manifest_validation(case_dir, tmp_path, change, message):
    man = json.loads((case_dir["dir"] / "cases.json").read_text())
    man.update(change)
    (tmp_path / "arm.usda").write_text("#usda 1.0\n")
    (tmp_path / "cases.json").write_text(json.dumps(man))
    with pytest.raises(BadInputError, match=message):
        load_manifest(tmp_path)


def test_cli_eval_json_markdown_figure_and_benchmarks(case_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(suite, "default_testset_root", lambda: tmp_path / "no_exported_sets")
    bench = tmp_path / "BENCHMARKS.md"
    bench.write_text("# Benchmarks\n\n## Speed\n\nkeep me\n\n## Quality\n\nold table\n\n## Memory\n\nkeep me too\n")
    out_json, png = tmp_path / "eval.json", tmp_path / "eval.png"
    rc = main(["eval", "--methods", "rest-pose,nn-transfer,no-such-method", "--sets", "human",
               "--data", str(tmp_path / "nodata"), "--cases", str(case_dir["dir"]),
               "-o", str(out_json), "--markdown", "--figure", str(png), f"--update-benchmarks={bench}"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "| method | toy ret. | toy rec. | toy cyc. | jitter ratio |" in captured.out
    assert "set 'human' skipped" in captured.err and "no-such-method" in captured.err
    report = json.loads(out_json.read_text())
    assert {r["method"] for r in report["records"]} == {"rest-pose", "nn-transfer"}
    assert report["table"]["rest-pose"]["toy/rec"]["n"] == 1
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = bench.read_text()
    assert "keep me\n" in text and "keep me too" in text and "old table" not in text
    assert text.index("## Speed") < text.index("## Quality") < text.index("## Memory")
    assert "Reproduce: `hmc-usd eval --methods rest-pose,nn-transfer,no-such-method" in text


def test_cli_eval_without_any_task_is_bad_input(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(suite, "default_testset_root", lambda: tmp_path / "no_exported_sets")
    rc = main(["eval", "--methods", "rest-pose", "--sets", "human", "--data", str(tmp_path)])
    assert rc == 2
    assert "no evaluation tasks" in capsys.readouterr().err


def test_method_specs_with_options():
    assert suite.parse_method_spec("hmc") == ("hmc", {})
    assert suite.parse_method_spec("hmc:levels=0:refine=false:weights=a.pt") == (
        "hmc", {"levels": 0, "refine": False, "weights": "a.pt"})
    with pytest.raises(ValueError, match="key=value"):
        suite.parse_method_spec("hmc:levels")


def test_method_options_reach_the_method(case_dir):
    # rest-pose takes no options: a spec with one is skipped with a note naming it.
    records, notes = suite.run_suite(["rest-pose:bogus=1", "rest-pose"], case_tasks(case_dir["dir"])[:1])
    assert [r["method"] for r in records] == ["rest-pose"]
    assert len(notes) == 1 and notes[0].startswith("method 'rest-pose:bogus=1' skipped")
