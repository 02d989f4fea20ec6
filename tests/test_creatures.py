"""Procedural creatures: closed skinned tubes, exact LBS posing, gaits, the ``creature`` case set."""

import json

import numpy as np
import pytest

from hmc_usd.data import creatures as C


def _edges_closed(faces):
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return np.all(counts == 2)


@pytest.mark.parametrize("kind,name", [("quadruped", "dog"), ("quadruped", "dachshund"),
                                       ("snake", "python"), ("snake", "viper")])
def test_creature_is_closed_skinned_and_grounded(kind, name):
    c = C.build(kind, name)
    assert c.kind == kind
    assert _edges_closed(c.faces)
    assert c.weights.shape == (len(c.vertices), len(c.joint_names))
    np.testing.assert_allclose(c.weights.sum(axis=1), 1.0, atol=1e-9)
    assert (c.weights >= 0).all()
    assert abs(c.vertices[:, 1].min()) < 1e-9
    assert np.all(c.parents[1:] < np.arange(1, len(c.parents)))
    # every joint moves some vertex; weights are smooth: along a ring-to-ring edge they change little
    assert (c.weights.max(axis=0) > 0.5).all()
    e = c.faces[:, [0, 1]]
    assert np.abs(c.weights[e[:, 0]] - c.weights[e[:, 1]]).max() < 0.5


def test_quadruped_has_four_three_segment_legs_and_a_tail():
    c = C.quadruped("dog")
    legs = [n for n in c.joint_names if n.endswith("_hip")]
    assert len(legs) == 4
    for leg in legs:
        pre = leg[: -len("_hip")]
        assert {f"{pre}_knee", f"{pre}_ankle"} <= set(c.joint_names)
    assert {"tail1", "tail2", "tail3", "neck", "head"} <= set(c.joint_names)
    d = C.quadruped("dachshund")
    # other proportions: a longer body on shorter legs
    assert np.ptp(d.vertices[:, 2]) / np.ptp(d.vertices[:, 1]) > 1.5 * np.ptp(c.vertices[:, 2]) / np.ptp(c.vertices[:, 1])


def test_pose_identity_is_rest_and_single_owner_vertices_move_rigidly():
    c = C.quadruped("dog")
    T, J = 3, len(c.joint_names)
    rest = C.pose(c, np.tile(np.eye(3), (T, J, 1, 1)), np.zeros((T, 3)))
    np.testing.assert_allclose(rest, np.broadcast_to(c.vertices, rest.shape), atol=1e-12)
    rot, root = C.gait(c, 5)
    posed = C.pose(c, rot, root)
    world = C.posed_world(c, rot, root)
    j = c.joint_names.index("hind_l_knee")
    only = np.where(c.weights[:, j] > 1 - 1e-12)[0]
    assert len(only) > 10
    expect = np.einsum("tab,vb->tva", (world[:, j] @ np.linalg.inv(c.bind_world[j]))[:, :3, :3],
                       c.vertices[only]) + (world[:, j] @ np.linalg.inv(c.bind_world[j]))[:, None, :3, 3]
    np.testing.assert_allclose(posed[:, only], expect, atol=1e-10)
    with pytest.raises(ValueError):
        C.pose(c, rot[:, :-1], root)


def test_gaits_move_legs_in_sequence_and_travel_forward():
    c = C.quadruped("dog")
    rot, root = C.gait(c, 30)
    world = C.posed_world(c, rot, root)
    assert root[-1, 2] > root[0, 2]
    ankles = [c.joint_names.index(f"{leg}_ankle") for leg in ("hind_l", "fore_l", "hind_r", "fore_r")]
    heights = world[:, ankles, 1, 3]
    lift = heights.argmax(axis=0)
    assert len(set(lift.tolist())) == 4  # each foot peaks at its own phase
    s = C.snake("python")
    rot, root = C.gait(s, 30)
    w = C.posed_world(s, rot, root)
    assert np.ptp(w[:, -1, 0, 3]) > 0.1  # the tail sweeps sideways
    with pytest.raises(ValueError):
        C.build("spider", "x")


def test_tube_rejects_bad_input():
    with pytest.raises(ValueError):
        C.tube([[0, 0, 0]], [0.1], [], 1)
    with pytest.raises(ValueError):
        C.tube([[0, 0, 0], [0, 0, 0]], [0.1, 0.1], [0], 1)
    with pytest.raises(ValueError):
        C.tube([[0, 0, 0], [0, 1, 0]], [0.1, -0.1], [0], 1)


def test_export_creature_set(tmp_path):
    pytest.importorskip("pxr")
    from hmc_usd.eval.cases import case_tasks, load_manifest
    from hmc_usd.usd.read_target import read_target
    from hmc_usd.usd.stage import open_stage

    d = C.export_creature_set(tmp_path, n_frames=4)
    man = load_manifest(d)
    assert man["set"] == "creature"
    assert sorted({c["task"] for c in man["cases"]}) == ["rec", "ret"]
    assert len(man["cases"]) == 2 * len(C.CASES)
    tasks = case_tasks(d)
    ret = tasks[0]
    stage = ret.stage()
    tgt = read_target(stage, ret.target)
    gt = ret.ground_truth(np.arange(1, 5, dtype=float), tgt)
    # GT = the target's own skinning with the source's joint rotations (exact, up to float32 storage)
    src = C._top4(C.build(*C.CASES[0][:2]))
    tc = C._top4(C.build(C.CASES[0][0], C.CASES[0][3]))
    rot, root = C.gait(src, 4, C.CASES[0][2])
    expect = C.pose(tc, rot, root) + np.asarray(C.TARGET_OFFSET)
    np.testing.assert_allclose(gt, expect, atol=1e-5)
    # the rec. target is another tessellation of the source's body
    rec = read_target(open_stage(str(d / man["cases"][1]["stage"])), "/World/Source_Target")
    assert len(rec.rest_vertices) != len(src.vertices)
    json.loads((d / "cases.json").read_text())


def test_cli_export_testset_creature(tmp_path, capsys):
    pytest.importorskip("pxr")
    from hmc_usd.cli.main import main
    from hmc_usd.eval.cases import load_manifest

    assert main(["data", "export-testset", "--set", "creature", "--frame-count", "3", "-o", str(tmp_path), "-q"]) == 0
    assert str(tmp_path / "creature") in capsys.readouterr().out
    man = load_manifest(tmp_path / "creature")
    assert all(c["frames"] == "1:3" for c in man["cases"])
    assert not (tmp_path / "human").exists()  # only the set asked for
