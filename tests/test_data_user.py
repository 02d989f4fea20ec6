"""User libraries: UsdSkel characters read back, posed by their own animation, paired by joint names."""

from __future__ import annotations

import numpy as np
import torch
from pxr import Usd, UsdGeom

from hmc_usd.data.anny_chars import joint_paths
from hmc_usd.data.poses import pose_to_world
from hmc_usd.data.stylize import part_scale
from hmc_usd.data.user_data import UserSamples
from hmc_usd.eval.skel_gt import load_skinned, skin, world_rotation_transfer
from hmc_usd.usd.export_skel import export_skinned_character, local_from_world, set_stage_metadata
from hmc_usd.usd.stage import open_stage

from test_data_poses import NAMES, random_delta, toy_rig


def _write(path, rig, delta):
    times = np.arange(1, len(delta) + 1, dtype=float)
    world = pose_to_world(delta, np.zeros((len(delta), 3)), rig.bind_world, rig.parents, rig.joint_names)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.Xform.Define(stage, "/World")
    set_stage_metadata(stage, 30.0, 1, len(delta), "/World")
    export_skinned_character(stage, "/World/Char", rig.vertices, rig.faces, rig.weights,
                             joint_paths(rig.joint_names, rig.parents), rig.bind_world,
                             local_from_world(rig.parents, rig.bind_world[None])[0],
                             local_from_world(rig.parents, world), times, k=4)
    stage.GetRootLayer().Save()


def test_user_library_pairs_and_ground_truth(tmp_path):
    rng = np.random.default_rng(0)
    a = toy_rig()
    scales = np.ones((len(NAMES), 3))
    scales[NAMES.index("Head")] = 1.8
    scales[NAMES.index("LeftUpLeg"), 1] = scales[NAMES.index("RightUpLeg"), 1] = 1.3
    b = part_scale(a, scales)
    b.ground()
    _write(tmp_path / "a.usda", a, random_delta(rng, 5, len(NAMES), 40))
    _write(tmp_path / "b.usda", b, random_delta(rng, 5, len(NAMES), 40))
    us = UserSamples(tmp_path, target_vertices=100_000, seed=1)  # no reduction: vertices stay as written
    assert sorted(us.bank.names) == ["a:/World/Char", "b:/World/Char"] and len(us.pairable) == 1
    sa = load_skinned(open_stage(str(tmp_path / "a.usda")), "/World/Char")
    sb = load_skinned(open_stage(str(tmp_path / "b.usda")), "/World/Char")
    ch = us.bank["a:/World/Char"]
    # Own animation reproduced (UsdSkel's skinned points), in a's normalised space.
    delta, root = us.motions[ch.name]
    posed, _ = us.bank.pose(ch.name, delta, root)
    world = us.bank.norm[ch.name].invert(posed.numpy())
    order = np.argmin(np.linalg.norm(ch.vertices[:, None].astype(float) - sa.rest_vertices[None], axis=-1), axis=1)
    # (the toy's tubes share cap points between bones: compare vertices with a unique position only)
    uniq = np.sort(np.linalg.norm(ch.vertices[:, None] - sa.rest_vertices[None], axis=-1), axis=1)[:, 1] > 1e-6
    np.testing.assert_allclose(world[:, uniq], sa.frames[:, order][:, uniq], atol=1e-5)
    # Paired ground truth = the evaluation's world-rotation transfer (no root travel here).
    seen = 0
    for s in next(us.batches(12)):
        if s["kind"] != "paired" or s["source"] != "a:/World/Char":
            continue
        seen += 1
        rows = np.asarray(s["pose"]["frames"])
        ref = skin(sb, world_rotation_transfer(sa, sb))[rows]
        tb = us.bank["b:/World/Char"]
        ob = np.argmin(np.linalg.norm(tb.vertices[:, None].astype(float) - sb.rest_vertices[None], axis=-1), axis=1)
        got = us.bank.norm[tb.name].invert(s["target_posed"].numpy())
        ub = np.sort(np.linalg.norm(tb.vertices[:, None] - sb.rest_vertices[None], axis=-1), axis=1)[:, 1] > 1e-6
        np.testing.assert_allclose(got[:, ub], ref[:, ob][:, ub], atol=1e-4)
        assert isinstance(s["target_posed"], torch.Tensor)
    assert seen > 0


def test_train_cli_fine_tunes_on_a_user_library(tmp_path, capsys):
    import json

    from hmc_usd.cli.main import main

    rng = np.random.default_rng(2)
    a = toy_rig()
    scales = np.ones((len(NAMES), 3))
    scales[NAMES.index("Head")] = 1.5
    b = part_scale(a, scales)
    b.ground()
    lib = tmp_path / "lib"
    lib.mkdir()
    _write(lib / "a.usda", a, random_delta(rng, 4, len(NAMES), 40))
    _write(lib / "b.usda", b, random_delta(rng, 4, len(NAMES), 40))
    tiny = {"model": {"levels": 1, "parts": 30, "code_dim": 8, "widths": [8, 8, 8], "hidden": 16,
                      "decoder_hidden": 16, "part_embed": 2},
            "steps": 2, "batch": 1, "val_every": 1, "checkpoint_every": 1, "warmup": 1, "joint_ce": 1.0,
            "working_vertices": 400}
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(tiny))
    out = tmp_path / "run"
    assert main(["train", "--config", str(cfg), "--out", str(out), "--data", str(lib), "-q"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 2 and np.isfinite(summary["best_val_pmd"])
    assert json.loads((out / "config.json").read_text())["joint_ce"] == 0.0  # user rigs: no part j <-> joint j
    # an empty folder is a one-line error naming it
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", "--config", str(cfg), "--out", str(tmp_path / "r2"), "--data", str(empty), "-q"]) == 2
    assert "empty" in capsys.readouterr().err
