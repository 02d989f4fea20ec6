"""The rest-pose / rigid / remesh test-set export: stages, ground truth, joint facts, eval metrics.

Builds one-case sets from two cached training humans and a synthetic pose bank (the real
sets use test-split characters; ``hmc-usd data build``); skips when the cache is absent.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hmc_usd.data import splits
from hmc_usd.data.characters import character_dir
from hmc_usd.data.variant_sets import REC_OFFSET as REC_SHIFT


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    from hmc_usd.data.poses import PoseBank, pose_bank_path, save_pose_bank

    names = [n for n in splits.characters("train", "human")[:2] if (character_dir() / f"{n}.npz").is_file()]
    if len(names) < 2:
        pytest.skip(f"needs two cached training humans in {character_dir()}")
    d = tmp_path_factory.mktemp("cache")
    cdir = character_dir(d)
    cdir.mkdir(parents=True)
    for n in names:
        (cdir / f"{n}.npz").symlink_to(character_dir() / f"{n}.npz")
    rng = np.random.default_rng(0)
    t = 12
    rv = np.cumsum(rng.normal(scale=0.05, size=(t, 31, 3)), axis=0)
    delta = Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(t, 31, 3, 3)
    from hmc_usd.data.characters import load_character

    jn = load_character(cdir / f"{names[0]}.npz").joint_names
    clip = splits.TEST_CLIPS[0]
    root = np.zeros((t, 3))
    root[:, 2] = np.linspace(0, 0.3, t)
    save_pose_bank(PoseBank(delta.astype(np.float32), root.astype(np.float32), np.zeros(t, np.int32),
                            np.arange(t, dtype=np.int32), [clip], list(jn), 30.0, {clip: {"frames": t}}),
                   pose_bank_path(d))
    return d, names


@pytest.fixture(scope="module")
def sets(cache, tmp_path_factory):
    from hmc_usd.data import variant_sets

    d, names = cache
    out = tmp_path_factory.mktemp("testsets")
    orig = variant_sets.pool
    variant_sets.pool = lambda kind: list(names)
    try:
        dirs = {s: variant_sets.export_variant_set(out, s, n_cases=1, n_frames=8, cache_dir=d) for s in variant_sets.SETS}
    finally:
        variant_sets.pool = orig
    return dirs


@pytest.mark.slow
@pytest.mark.parametrize("set_name", ["rest-pose", "rigid", "remesh"])
def test_exported_set_is_consistent(sets, cache, set_name):
    from hmc_usd.data.derive import top_k_weights
    from hmc_usd.data.characters import load_character
    from hmc_usd.data.rest_poses import posed_vertices, with_rest_pose
    from hmc_usd.eval.cases import case_tasks, load_manifest
    from hmc_usd.usd.read_source import read_source

    d = sets[set_name]
    man = load_manifest(d)
    assert man["set"] == set_name and [c["task"] for c in man["cases"]] == ["ret", "rec", "cyc"]
    assert not any(p.name.startswith(".") for p in d.parent.iterdir())  # no temporary directory left
    tasks = case_tasks(d)
    ret, rec, cyc = tasks
    assert ret.info["joints_target"] == "Target" and rec.info["joints_target"] == "Source_Target"
    src = read_source(ret.stage(), source=ret.source)
    facts = np.load(ret.info["joints"])
    assert facts["source_joints"].shape == (8, 4, 3) and facts["Target_index"].shape == facts["Target_weight"].shape
    # rec. targets are never the source's own vertices
    tc = rec.target_character()
    if set_name == "remesh" and len(tc.rest_vertices) == len(src.rest_vertices):
        assert np.abs(tc.rest_vertices - np.asarray(REC_SHIFT) - src.rest_vertices).max() > 1e-3
    gt_rec = rec.ground_truth(src.times, tc)
    gt_ret = ret.ground_truth(src.times, ret.target_character())
    assert gt_rec.shape[0] == gt_ret.shape[0] == 8
    # ground truth in the stage frame, next to its target (the same translate, authored once)
    for gt, task in ((gt_ret, ret), (gt_rec, rec)):
        rest = task.target_character().rest_vertices
        assert abs(gt[0, :, 0].mean() - rest[:, 0].mean()) < 0.5
    if set_name == "rest-pose":
        # the source's USD frames are its own top-4 LBS of the clip window, in its delivered rest pose
        base = man["cases"][0]["name"].split(" ", 1)[1].split("[")[0]
        ch = load_character(character_dir(cache[0]) / f"{base.split('+')[0]}.npz")
        ch = dataclasses.replace(ch, weights=top_k_weights(ch.weights, 4).astype(np.float32))
        s_ch = with_rest_pose(ch, base.split("+rest_")[1], hierarchy=False)
        from hmc_usd.data.poses import load_pose_bank, pose_bank_path

        bank = load_pose_bank(pose_bank_path(cache[0]), build=False)
        rows = bank.clip_frames(bank.clips[0])
        want = None  # the frame window is random: find it
        for s0 in range(len(rows) - 8 + 1):
            cand = posed_vertices(s_ch, bank.delta[rows[s0:s0 + 8]].astype(np.float64),
                                  bank.root[rows[s0:s0 + 8]].astype(np.float64))
            if np.abs(cand - src.frames).max() < 1e-4:
                want = cand
        assert want is not None, "the source's USD frames are not its own LBS of the clip"
    # the ground truth's own shape metrics: the floor
    from hmc_usd.eval import suite

    recs, notes = suite.run_suite(["rest-pose"], tasks)
    assert not notes, notes
    for r in recs:
        assert r["gt_joint_regressor_error_deg"] < 8.0
        if set_name == "rigid" and r["kind"] == "ret":
            assert r["gt_piece_strain"] < 1e-4 and r["gt_piece_strain_p95"] < 1e-4  # float32 points
        assert r["piece_strain"] < 1e-9  # the rest pose does not deform at all
    table = suite.shape_table(recs)
    assert f"{set_name} strain %" in table and f"{set_name} arm °" in table and "ground truth" in table
    rep = suite.to_json(recs, notes)
    cell = rep["table"]["rest-pose"][f"{set_name}/ret"]
    assert {"piece_strain", "piece_strain_p95", "arm_error_median_deg", "gt_arm_error_median_deg"} <= set(cell)
    # the JSON keeps the per-piece / per-frame arrays: set-level figures survive a merge of reports
    back = json.loads(json.dumps(rep))["records"]
    cell2 = suite.aggregate(back)["rest-pose"][f"{set_name}/ret"]
    for k in ("piece_strain", "piece_strain_p95", "arm_error_median_deg", "arm_error_p95_deg", "gt_arm_error_p95_deg"):
        assert cell2[k] == pytest.approx(cell[k], abs=1e-5)


@pytest.mark.slow
def test_cli_export_and_bad_manifest(cache, tmp_path, monkeypatch, capsys):
    from hmc_usd.cli.main import main
    from hmc_usd.data import variant_sets
    from hmc_usd.errors import BadInputError
    from hmc_usd.eval.cases import load_manifest

    d, names = cache
    monkeypatch.setattr(variant_sets, "pool", lambda kind: list(names))
    assert main(["data", "export-testset", "--set", "rigid", "--case-count", "1", "--frame-count", "4", "--cache", str(d),
                 "-o", str(tmp_path), "-q"]) == 0
    man = load_manifest(tmp_path / "rigid")
    assert len(man["cases"]) == 3 and man["cases"][0]["frames"] == "1:4"
    man["cases"][0]["joints"] = "facts/missing.npz"
    (tmp_path / "rigid" / "cases.json").write_text(json.dumps(man))
    with pytest.raises(BadInputError, match="file not found: facts/missing.npz"):
        load_manifest(tmp_path / "rigid")
    monkeypatch.setattr(variant_sets, "pool", lambda kind: ["human_9999", "human_9998"])
    capsys.readouterr()
    assert main(["data", "export-testset", "--set", "rigid", "--case-count", "1", "--cache", str(d),
                 "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "human_999" in err and "missing from the cache" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x" / "rigid").exists()


@pytest.mark.slow
@pytest.mark.parametrize("set_name", ["rest-pose", "remesh"])
def test_variant_cases_draw_what_the_export_wrote(sets, cache, set_name, monkeypatch):
    """variant_cases (what benchmarks/joint_oracle.py scores) is the exported set's draw, in memory."""
    from hmc_usd.data import variant_sets
    from hmc_usd.data.rest_poses import posed_vertices
    from hmc_usd.eval.cases import case_tasks, load_manifest

    d, names = cache
    monkeypatch.setattr(variant_sets, "pool", lambda kind: list(names))
    (case,) = variant_sets.variant_cases(set_name, n_cases=1, n_frames=8, cache_dir=d)
    man = load_manifest(sets[set_name])
    assert man["cases"][0]["stage"] == f"{case.base}.usda"
    ret = case_tasks(sets[set_name])[0]
    tc = ret.target_character()
    gt = ret.ground_truth(np.arange(1, 9, dtype=np.float64), tc)
    mine = posed_vertices(case.target, case.delta, case.root) + np.asarray(variant_sets.TARGET_OFFSET)
    assert case.delta.shape == (8, 31, 3, 3) and gt.shape == mine.shape
    assert np.abs(gt - mine).max() < 1e-4  # float32 points in the layer
