"""User libraries: UsdSkel characters read back, posed by their own animation, paired by joint names."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from pxr import Usd, UsdGeom

from hmc_usd.data.anny_chars import joint_paths
from hmc_usd.data.poses import pose_to_world
from hmc_usd.data.stylize import ground, part_scale
from hmc_usd.training.user_data import UserSamples
from hmc_usd.eval.skel_gt import skin, world_rotation_transfer
from hmc_usd.usd.read_skel import read_skinned
from hmc_usd.usd.export_skel import export_skinned_character, local_from_world, set_stage_metadata
from hmc_usd.usd.stage import open_stage

from test_data_poses import NAMES, random_delta, toy_rig


def _write(path, rig, delta):
    times = np.arange(1, len(delta) + 1, dtype=float)
    world = pose_to_world(delta, np.zeros((len(delta), 3)), rig.bind_world, rig.parents, rig.joint_names)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.Xform.Define(stage, "/World")
    set_stage_metadata(stage, 30.0, 1, len(delta), "/World")
    export_skinned_character(stage, "/World/Char", rig.rest_vertices, rig.faces, rig.weights,
                             joint_paths(rig.joint_names, rig.parents), rig.bind_world,
                             local_from_world(rig.parents, rig.bind_world[None])[0],
                             local_from_world(rig.parents, world), times, k=4)
    stage.GetRootLayer().Save()


def _big_headed(rig, factor):
    """``rig`` with its head scaled by ``factor``, standing on y = 0 (a second character of one skeleton)."""
    scales = np.ones((len(NAMES), 3))
    scales[NAMES.index("Head")] = factor
    out = part_scale(rig, scales)
    ground(out)
    return out


def test_user_library_pairs_and_ground_truth(tmp_path):
    rng = np.random.default_rng(0)
    a = toy_rig()
    scales = np.ones((len(NAMES), 3))
    scales[NAMES.index("Head")] = 1.8
    scales[NAMES.index("LeftUpLeg"), 1] = scales[NAMES.index("RightUpLeg"), 1] = 1.3
    b = part_scale(a, scales)
    ground(b)
    _write(tmp_path / "a.usda", a, random_delta(rng, 5, len(NAMES), 40))
    _write(tmp_path / "b.usda", b, random_delta(rng, 5, len(NAMES), 40))
    us = UserSamples(tmp_path, target_vertices=100_000, seed=1, densify=False)  # vertices stay as written
    assert sorted(us.bank.names) == ["a:/World/Char", "b:/World/Char"] and len(us.pairable) == 1
    sa = read_skinned(open_stage(str(tmp_path / "a.usda")), "/World/Char")
    sb = read_skinned(open_stage(str(tmp_path / "b.usda")), "/World/Char")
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
    b = _big_headed(a, 1.5)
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
    assert main(["train", "--config", str(cfg), "-o", str(out), "--data", str(lib), "-q"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 2 and np.isfinite(summary["best_val_pmd"])
    assert json.loads((out / "config.json").read_text())["joint_ce"] == 0.0  # user rigs: no part j <-> joint j
    # what was held out is recorded (default: the last 20 % of each animation, time codes 1..4)
    record = json.loads((out / "data.json").read_text())
    assert record["holdout"] == 0.2 and sorted(record["characters"]) == ["a:/World/Char", "b:/World/Char"]
    assert all(c["train_times"] == [1.0, 2.0, 3.0] and c["holdout_times"] == [4.0]
               for c in record["characters"].values())
    # a resumed run keeps its split: another --holdout is refused, the same one continues
    code = main(["train", "--config", str(cfg), "-o", str(out), "--data", str(lib), "--holdout", "0.5",
                 "--resume", "--steps", "3", "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "another split" in err[0]
    assert main(["train", "--config", str(cfg), "-o", str(out), "--data", str(lib), "--resume", "--steps", "3",
                 "-q"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["step"] == 3
    # library options without a library are refused
    assert main(["train", "--config", str(cfg), "-o", str(tmp_path / "r1"), "--holdout", "0.3", "-q"]) == 2
    assert "needs --data" in capsys.readouterr().err
    # --holdout 0: validation can only use training frames, and says so
    assert main(["train", "--config", str(cfg), "-o", str(tmp_path / "r0"), "--data", str(lib), "--holdout", "0",
                 "-q"]) == 0
    assert "validation uses training frames" in capsys.readouterr().err
    # an empty folder is a one-line error naming it
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", "--config", str(cfg), "-o", str(tmp_path / "r2"), "--data", str(empty), "-q"]) == 2
    assert "empty" in capsys.readouterr().err


def test_holdout_frames_never_train_and_are_all_validation_sees(tmp_path):
    rng = np.random.default_rng(3)
    a = toy_rig()
    _write(tmp_path / "a.usda", a, random_delta(rng, 10, len(NAMES), 40))  # time codes 1..10
    us = UserSamples(tmp_path, target_vertices=100_000, seed=4, poses_per_sample=3, holdout=0.3, densify=False)
    name = us.bank.names[0]
    train_rows, held_rows = us.rows[name]
    assert train_rows.tolist() == list(range(7)) and held_rows.tolist() == [7, 8, 9]
    assert us.holdout_times(name) == [8.0, 9.0, 10.0]
    used = {f for b in zip(range(40), us.batches(2)) for s in b[1] for f in s["pose"]["frames"]}
    assert used and used <= set(range(7))
    assert {f for s in us.fixed(6) for f in s["pose"]["frames"]} <= {7, 8, 9}
    # the held-out poses are the animation's own frames there (self samples: target = source pose)
    delta, root = us.motions[name]
    s = us.fixed(1)[0]
    posed, _ = us.bank.pose(name, delta[s["pose"]["frames"]], root[s["pose"]["frames"]])
    np.testing.assert_allclose(s["target_posed"].numpy(), posed.numpy())
    # no holdout: validation falls back on the training frames; a bad fraction is refused
    us0 = UserSamples(tmp_path, target_vertices=100_000, seed=4, densify=False)
    assert us0.rows[name][1].size == 0 and us0.holdout_times(name) == []
    assert {f for s in us0.fixed(4) for f in s["pose"]["frames"]} <= set(range(10))
    with pytest.raises(ValueError, match="holdout"):
        UserSamples(tmp_path, target_vertices=100_000, holdout=1.0, densify=False)
    # a short clip still holds one frame out (ceil), and a one-frame clip keeps its frame for training
    _write(tmp_path / "b.usda", a, random_delta(rng, 2, len(NAMES), 40))
    _write(tmp_path / "c.usda", a, random_delta(rng, 1, len(NAMES), 40))
    us = UserSamples(tmp_path, target_vertices=100_000, seed=4, holdout=0.2, densify=False)
    assert [us.rows[n][1].tolist() for n in us.names] == [[8, 9], [1], []]
    # validation leaves out the character with nothing held out rather than use its training frame
    assert {s["source"] for s in us.fixed(12)} == {"a:/World/Char", "b:/World/Char"}


def test_low_poly_user_characters_get_the_inference_working_mesh(tmp_path):
    from hmc_usd.geometry.coarsen import working_mesh
    from hmc_usd.geometry.mesh import TriMesh

    rng = np.random.default_rng(5)
    a = toy_rig()
    _write(tmp_path / "a.usda", a, random_delta(rng, 3, len(NAMES), 40))
    target = 8 * len(a.rest_vertices)  # a "low-poly" character for this working size
    us = UserSamples(tmp_path, target_vertices=target, seed=0)
    ch = us.bank[us.bank.names[0]]
    # the reference: what --method hmc builds for the same mesh (its default densify=True)
    sa = read_skinned(open_stage(str(tmp_path / "a.usda")), "/World/Char")
    ref = working_mesh(TriMesh(sa.rest_vertices, a.faces), target_vertices=target, densify=True).mesh
    assert len(ch.vertices) == ref.n_vertices > 2 * len(a.rest_vertices)
    assert len(UserSamples(tmp_path, target_vertices=target, densify=False).bank[ch.name].vertices) < ref.n_vertices


def test_mixed_samples_replay_the_base_data_through_one_bank(tmp_path):
    from hmc_usd.training.user_data import MixedSamples
    from hmc_usd.training.loop import TrainConfig, train

    rng = np.random.default_rng(6)
    a = toy_rig()
    (tmp_path / "user").mkdir()
    (tmp_path / "base").mkdir()
    _write(tmp_path / "user" / "a.usda", a, random_delta(rng, 10, len(NAMES), 40))
    _write(tmp_path / "base" / "b.usda", a, random_delta(rng, 10, len(NAMES), 40))
    user = UserSamples(tmp_path / "user", target_vertices=400, seed=1, holdout=0.3, densify=False)
    base = UserSamples(tmp_path / "base", target_vertices=400, seed=2, densify=False)  # stands in for the Anny data
    mixed = MixedSamples(user, base, base_fraction=0.25, seed=3)
    assert sorted(mixed.bank.names) == ["a:/World/Char", "b:/World/Char"] and user.bank is mixed.bank
    draws = [s for b in zip(range(100), mixed.batches(4)) for s in b[1]]
    from_base = [s["source"] == "b:/World/Char" for s in draws]
    assert 0.15 < np.mean(from_base) < 0.35
    # the user's own samples still never use its held-out frames; validation is only those
    assert all(f < 7 for s in draws if s["source"] == "a:/World/Char" for f in s["pose"]["frames"])
    assert {s["source"] for s in mixed.fixed(4)} == {"a:/World/Char"}
    tiny = {"levels": 1, "parts": 30, "code_dim": 8, "widths": [8, 8, 8], "hidden": 16, "decoder_hidden": 16,
            "part_embed": 2}
    out = train(TrainConfig(model=tiny, steps=2, batch=2, val_every=2, checkpoint_every=2, warmup=1,
                            working_vertices=400, joint_ce=0.0),
                tmp_path / "run", dataset=mixed, val_set=mixed.fixed(2), progress=False)
    assert out["step"] == 2 and np.isfinite(out["best_val_pmd"])
    with pytest.raises(ValueError, match="named like"):
        MixedSamples(UserSamples(tmp_path / "user", target_vertices=400, densify=False), base)
    with pytest.raises(ValueError, match="base_fraction"):
        MixedSamples(user, base, base_fraction=1.0)


def test_mix_base_without_the_base_data_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    from hmc_usd.cli.main import main

    rng = np.random.default_rng(7)
    lib = tmp_path / "lib"
    lib.mkdir()
    _write(lib / "a.usda", toy_rig(), random_delta(rng, 4, len(NAMES), 40))
    monkeypatch.setenv("HMC_DATA_DIR", str(tmp_path / "no_cache"))
    code = main(["train", "-o", str(tmp_path / "run"), "--data", str(lib), "--mix-base", "0.5", "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--mix-base needs the base training data" in err[0]
    code = main(["train", "-o", str(tmp_path / "run"), "--mix-base", "0.5", "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "needs --data" in err[0]
    fit = Path(__file__).resolve().parents[1] / "configs" / "hmc_joint_fit.json"  # 'rest' samples: training rig only
    code = main(["train", "--config", str(fit), "-o", str(tmp_path / "run"), "--data", str(lib), "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "'rest' samples" in err[0] and "hmc_joint_fit.json" in err[0]


def test_joint_map_pairs_rigs_that_name_the_same_skeleton_differently(tmp_path, capsys):
    import dataclasses
    import json

    from hmc_usd.cli.main import main

    rng = np.random.default_rng(8)
    a = toy_rig()
    b = _big_headed(a, 1.6)
    renamed = dataclasses.replace(b, joint_names=[f"rig_{n}" for n in b.joint_names])
    da, db = random_delta(rng, 6, len(NAMES), 40), random_delta(rng, 6, len(NAMES), 40)
    for folder, other in (("plain", b), ("renamed", renamed)):
        (tmp_path / folder).mkdir()
        _write(tmp_path / folder / "a.usda", a, da)
        _write(tmp_path / folder / "b.usda", other, db)
    kw = dict(target_vertices=100_000, seed=3, densify=False)
    assert not UserSamples(tmp_path / "renamed", **kw).pairable  # no shared names, nothing to pair
    mapping = {f"rig_{n}": n for n in NAMES}
    mapped = UserSamples(tmp_path / "renamed", joint_map=mapping, **kw)
    plain = UserSamples(tmp_path / "plain", **kw)  # the reference: the same rigs under one set of names
    assert len(mapped.pairable) == 1 and mapped.bank["b:/World/Char"].joint_names == list(NAMES)
    for s, ref in zip(mapped.fixed(6), plain.fixed(6)):
        assert (s["kind"], s["source"], s["target"], s["pose"]) == (ref["kind"], ref["source"], ref["target"], ref["pose"])
        torch.testing.assert_close(s["target_posed"], ref["target_posed"])
    # two joints mapped onto one name, or a map that is not a JSON object, are one-line errors
    with pytest.raises(ValueError, match="two joints the name"):
        UserSamples(tmp_path / "renamed", joint_map={"rig_Head": "rig_Hips"}, **kw)
    bad = tmp_path / "map.json"
    bad.write_text(json.dumps(["Hips"]))
    code = main(["train", "-o", str(tmp_path / "run"), "--data", str(tmp_path / "renamed"), "--joint-map", str(bad),
                 "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "map.json" in err[0] and "JSON object" in err[0]


def test_joint_map_by_order_script(tmp_path):
    import dataclasses
    import importlib.util
    import json
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "joint_map_by_order", Path(__file__).resolve().parents[1] / "scripts" / "joint_map_by_order.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    rng = np.random.default_rng(9)
    a = toy_rig()
    renamed = dataclasses.replace(a, joint_names=[f"rig_{n}" for n in a.joint_names])
    _write(tmp_path / "a.usda", a, random_delta(rng, 2, len(NAMES), 40))
    _write(tmp_path / "r.usda", renamed, random_delta(rng, 2, len(NAMES), 40))
    assert script.main([str(tmp_path / "r.usda"), str(tmp_path / "a.usda"), "-o", str(tmp_path / "m.json")]) == 0
    assert json.loads((tmp_path / "m.json").read_text()) == {f"rig_{n}": n for n in NAMES}
    # another hierarchy (the last joint re-parented to the root) is refused, and so is a missing file
    parents = np.asarray(a.parents).copy()
    assert parents[-1] != 0
    parents[-1] = 0
    _write(tmp_path / "p.usda", dataclasses.replace(a, parents=parents), random_delta(rng, 2, len(NAMES), 40))
    with pytest.raises(SystemExit, match="hierarchies differ"):
        script.main([str(tmp_path / "r.usda"), str(tmp_path / "p.usda"), "-o", str(tmp_path / "x.json")])
    with pytest.raises(SystemExit, match="cannot open|expected one Skeleton"):
        script.main([str(tmp_path / "r.usda"), str(tmp_path / "m.json"), "-o", str(tmp_path / "x.json")])
