"""hmc_usd.eval.limbs: bones found in each naming scheme, the anchors exact on a character's own frames,
a known arm swing read back, and the real-character split."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hmc_usd.eval import limbs as L

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _humanoid(names: dict):
    """A T-posed skeleton (Y up, left = +X) whose joints are named by ``names`` (role → name)."""
    roles = [("root", -1, (0, 1.0, 0)), ("spine", "root", (0, 1.3, 0)), ("neck", "spine", (0, 1.6, 0)),
             ("clav_l", "spine", (0.1, 1.5, 0)), ("arm_l", "clav_l", (0.2, 1.5, 0)), ("fore_l", "arm_l", (0.5, 1.5, 0)),
             ("hand_l", "fore_l", (0.75, 1.5, 0)), ("clav_r", "spine", (-0.1, 1.5, 0)), ("arm_r", "clav_r", (-0.2, 1.5, 0)),
             ("fore_r", "arm_r", (-0.5, 1.5, 0)), ("hand_r", "fore_r", (-0.75, 1.5, 0)),
             ("thigh_l", "root", (0.1, 0.95, 0)), ("shin_l", "thigh_l", (0.1, 0.5, 0)), ("foot_l", "shin_l", (0.1, 0.05, 0)),
             ("thigh_r", "root", (-0.1, 0.95, 0)), ("shin_r", "thigh_r", (-0.1, 0.5, 0)), ("foot_r", "shin_r", (-0.1, 0.05, 0))]
    idx = {r: i for i, (r, _, _) in enumerate(roles)}
    joint_names = [names.get(r, r) for r, _, _ in roles]
    parents = np.array([-1 if p == -1 else idx[p] for _, p, _ in roles])
    pos = np.array([p for _, _, p in roles], dtype=float)
    return joint_names, parents, pos, idx


SCHEMES = {
    "mixamo": {"arm_l": "LeftArm", "fore_l": "LeftForeArm", "hand_l": "LeftHand", "arm_r": "RightArm",
               "fore_r": "RightForeArm", "hand_r": "RightHand", "thigh_l": "LeftUpLeg", "shin_l": "LeftLeg",
               "foot_l": "LeftFoot", "thigh_r": "RightUpLeg", "shin_r": "RightLeg", "foot_r": "RightFoot",
               "clav_l": "LeftShoulder", "clav_r": "RightShoulder"},
    "kaykit": {"arm_l": "upperarm_l", "fore_l": "lowerarm_l", "hand_l": "wrist_l", "arm_r": "upperarm_r",
               "fore_r": "lowerarm_r", "hand_r": "wrist_r", "thigh_l": "upperleg_l", "shin_l": "lowerleg_l",
               "foot_l": "foot_l", "thigh_r": "upperleg_r", "shin_r": "lowerleg_r", "foot_r": "foot_r",
               "clav_l": "shoulder_l", "clav_r": "shoulder_r"},
    "unreal": {"arm_l": "upperarm_l", "fore_l": "lowerarm_l", "hand_l": "hand_l", "arm_r": "upperarm_r",
               "fore_r": "lowerarm_r", "hand_r": "hand_r", "thigh_l": "thigh_l", "shin_l": "calf_l",
               "foot_l": "foot_l", "thigh_r": "thigh_r", "shin_r": "calf_r", "foot_r": "foot_r",
               "clav_l": "clavicle_l", "clav_r": "clavicle_r"},
    "quaternius": {"arm_l": "UpperArm.L", "fore_l": "LowerArm.L", "hand_l": "MiddleHand.L", "arm_r": "UpperArm.R",
                   "fore_r": "LowerArm.R", "hand_r": "MiddleHand.R", "thigh_l": "UpperLeg.L", "shin_l": "LowerLeg.L",
                   "foot_l": "Foot.L", "thigh_r": "UpperLeg.R", "shin_r": "LowerLeg.R", "foot_r": "Foot.R",
                   "clav_l": "Shoulder.L", "clav_r": "Shoulder.R"},
}


@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_bones_found_in_each_naming_scheme(scheme):
    names, parents, pos, idx = _humanoid(SCHEMES[scheme])
    bones = L.limb_joints(names, parents, pos)
    assert bones["upper_arm_l"] == (idx["arm_l"], idx["fore_l"])  # not the clavicle
    assert bones["forearm_r"] == (idx["fore_r"], idx["hand_r"])
    assert bones["thigh_l"] == (idx["thigh_l"], idx["shin_l"])
    assert bones["shin_r"] == (idx["shin_r"], idx["foot_r"])
    f = L.body_frame(pos, bones)
    np.testing.assert_allclose(f[:, 0], [1, 0, 0], atol=1e-12)  # left = +X here


def test_arms_named_as_legs_are_found_by_where_they_are():
    """Quaternius' Skeleton names its arms UpperLeg.001 / DownLeg.001: the leg-named chains held out at
    the shoulders are the arms, the ones pointing down the legs."""
    scheme = dict(SCHEMES["quaternius"])
    scheme.update(arm_l="UpperLeg.001.L", fore_l="DownLeg.001.L", arm_r="UpperLeg.001.R", fore_r="DownLeg.001.R")
    names, parents, pos, idx = _humanoid(scheme)
    bones = L.limb_joints(names, parents, pos)
    assert bones["upper_arm_l"] == (idx["arm_l"], idx["fore_l"])
    assert bones["forearm_r"] == (idx["fore_r"], idx["hand_r"])
    assert bones["thigh_l"] == (idx["thigh_l"], idx["shin_l"])
    assert bones["shin_r"] == (idx["shin_r"], idx["foot_r"])
    # the same chains hanging down beside the thighs are a second pair of legs: no arm is found
    low = pos.copy()
    for side, x in (("l", 0.2), ("r", -0.2)):
        for k, y in (("arm", 0.95), ("fore", 0.5), ("hand", 0.05)):
            low[idx[f"{k}_{side}"]] = (x, y, 0.0)
    with pytest.raises(ValueError, match="no arm joint"):
        L.limb_joints(names, parents, low)


def test_a_rig_without_limbs_is_refused():
    names, parents, pos, _ = _humanoid({})
    names = [n.replace("thigh", "tail") for n in names]
    with pytest.raises(ValueError, match="no leg joint"):
        L.limb_joints(names, parents, pos)
    names, parents, pos, _ = _humanoid(SCHEMES["mixamo"])
    pos[:, 1] *= -1  # upside down: the thighs point up
    with pytest.raises(ValueError, match="does not point down"):
        L.limb_joints(names, parents, pos)


def _skin(pos, parents, n_per_bone=30, seed=0):
    """Vertices scattered along every bone, each bound rigidly to the bone's head joint."""
    rng = np.random.default_rng(seed)
    pts, owner = [], []
    for j in range(len(parents)):
        kids = np.flatnonzero(parents == j)
        for c in kids:
            u = rng.uniform(0.05, 0.95, n_per_bone)[:, None]
            pts.append(pos[j] + u * (pos[c] - pos[j]) + rng.normal(0, 0.02, (n_per_bone, 3)))
            owner += [j] * n_per_bone
    pts, owner = np.concatenate(pts), np.array(owner)
    weights = {j: (owner == j).astype(float) for j in range(len(parents))}
    return pts, owner, weights


def _pose(pos, parents, rest_pts, owner, rot: dict):
    """FK with per-joint local rotations ``rot`` (joint → 3x3) about each joint; vertices follow their owner."""
    world = [None] * len(parents)
    new_pos = pos.copy()
    for j in range(len(parents)):
        r = rot.get(j, np.eye(3))
        if parents[j] < 0:
            world[j] = r
        else:
            p = parents[j]
            world[j] = world[p] @ r
            new_pos[j] = new_pos[p] + world[p] @ (pos[j] - pos[p])
    pts = np.stack([new_pos[o] + world[o] @ (x - pos[o]) for x, o in zip(rest_pts, owner)])
    return new_pos, pts


def _rz(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_bone_directions_read_back_a_known_arm_swing():
    names, parents, pos, idx = _humanoid(SCHEMES["mixamo"])
    bones = L.limb_joints(names, parents, pos)
    rest, owner, weights = _skin(pos, parents)
    groups = L.bone_groups(weights, bones)
    frames = []
    for deg in (0, -40, -80):  # the left arm lowered from the T-pose
        _, pts = _pose(pos, parents, rest, owner, {idx["arm_l"]: _rz(deg)})
        frames.append(pts)
    d = L.bone_directions(rest, np.stack(frames), groups, pos, bones)
    k = L.BONES.index("upper_arm_l")
    got = np.degrees(np.arccos(np.clip(d[:, k] @ np.array([1.0, 0, 0]), -1, 1)))
    np.testing.assert_allclose(got, [0, 40, 80], atol=1e-6)  # the rigid fit reads the swing exactly
    # the same frames as source and result: zero everywhere
    f = L.body_frame(pos, bones)
    assert np.abs(L.angles(d, f, d, f)).max() < 1e-4  # arccos near 1
    # a result that kept the T-pose scores the swing on that bone and the forearm it carries
    still = L.bone_directions(rest, np.stack([rest] * 3), groups, pos, bones)
    a = L.angles(d, f, still, f)
    np.testing.assert_allclose(a[:, k], [0, 40, 80], atol=1e-4)
    np.testing.assert_allclose(a[:, L.BONES.index("forearm_l")], [0, 40, 80], atol=1e-4)
    assert np.abs(np.delete(a, [k, L.BONES.index("forearm_l")], axis=1)).max() < 1e-4
    # moving the rest (a target read elsewhere) changes nothing
    np.testing.assert_allclose(L.bone_directions(rest + 5.0, np.stack(frames), groups, pos, bones), d, atol=1e-9)


def test_bone_direction_ignores_the_skins_asymmetry():
    """A lopsided skin around a bone (all its vertices on one side) does not tilt the bone read off it."""
    names, parents, pos, idx = _humanoid(SCHEMES["mixamo"])
    bones = L.limb_joints(names, parents, pos)
    rest, owner, weights = _skin(pos, parents)
    lop = owner == idx["thigh_l"]
    rest = rest.copy()
    rest[lop] += np.array([0.0, 0.0, 0.15])  # the thigh's skin all in front of its bone
    _, pts = _pose(pos, parents, rest, owner, {idx["thigh_l"]: _rz(30)})
    d = L.bone_directions(rest, pts[None], L.bone_groups(weights, bones), pos, bones)
    want = _rz(30) @ (pos[idx["shin_l"]] - pos[idx["thigh_l"]])
    cos = d[0, L.BONES.index("thigh_l")] @ want / np.linalg.norm(want)
    assert np.degrees(np.arccos(min(1.0, cos))) < 1e-4


def test_facing_another_way_is_not_penalised():
    names, parents, pos, idx = _humanoid(SCHEMES["kaykit"])
    bones = L.limb_joints(names, parents, pos)
    rest, owner, weights = _skin(pos, parents)
    groups = L.bone_groups(weights, bones)
    _, pts = _pose(pos, parents, rest, owner, {idx["thigh_l"]: _rz(30)})
    d = L.bone_directions(rest, pts[None], groups, pos, bones)
    turn = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=float)  # the same character turned 90° about Y
    pos2, pts2, rest2 = pos @ turn.T, pts @ turn.T, rest @ turn.T
    d2 = L.bone_directions(rest2, pts2[None], groups, pos2, bones)
    a = L.angles(d, L.body_frame(pos, bones), d2, L.body_frame(pos2, bones))
    assert a.max() < 1e-4


@pytest.mark.real
def test_split_is_by_family_and_covers_the_library():
    from hmc_usd.eval import real_lib as R

    lib = R.library(DATA)
    if not lib:
        pytest.skip("../shared/data/real_lib is absent")
    files = {p.stem for p in (DATA / "real_lib").iterdir() if p.suffix in (".glb", ".gltf")}
    assert {c.name for c in lib} == files  # every file has a family, so a split
    for fam in {c.family for c in lib}:
        assert len({c.split for c in lib if c.family == fam}) == 1
    val = R.split(DATA, "val", humanoid=True)
    assert {"CesiumMan", "RiggedFigure"} <= {c.name for c in val}  # the A-posed pair is held out
    assert len(R.split(DATA, "train", humanoid=True)) >= 10


@pytest.mark.real
@pytest.mark.slow
def test_copy_of_a_real_character_scores_near_zero(tmp_path):
    """The source's own frames onto its own copy by nearest-vertex transfer: a few degrees (3.5° on CesiumMan)."""
    from hmc_usd.eval import real_lib as R

    if not (DATA / "real_lib" / "CesiumMan.glb").is_file():
        pytest.skip("CesiumMan.glb is absent")
    files = R.import_library(DATA, tmp_path, names={"CesiumMan"})
    rig = L.load_rig(DATA / "real_lib" / "CesiumMan.glb", "CesiumMan")
    r = L.score_pair("nn-transfer", rig, files["CesiumMan"][0], rig, files["CesiumMan"][1], frame_count=6)
    assert r["mean"] < 5.0, r
    still = L.score_pair("rest-pose", rig, files["CesiumMan"][0], rig, files["CesiumMan"][1], frame_count=6)
    assert still["mean"] > 10 * r["mean"]


@pytest.mark.real
@pytest.mark.parametrize("kind", ["proportion", "rest"])
def test_a_neutral_variant_is_the_character_itself(monkeypatch, kind):
    """With its factors neutral (scale 1, 0°), a variant's rest and ground truth are the file's own skinning."""
    from hmc_usd import gltf as G
    from hmc_usd.eval import real_variants as V

    src = DATA / "real_lib" / "CesiumMan.glb"
    if not src.is_file():
        pytest.skip(f"{src} is absent")
    rig = L.load_rig(src, "CesiumMan")
    monkeypatch.setattr(V, "ARM_SCALE", 1.0)
    monkeypatch.setattr(V, "LEG_SCALE", 1.0)
    monkeypatch.setattr(V, "ARM_DOWN_DEG", 0.0)
    monkeypatch.setattr(V, "THIGH_OUT_DEG", 0.0)
    clip = rig.plan.char.clips[0]
    times = np.array([0.1, 0.9, 1.7])
    rest, gt = V.variant(rig, kind, clip, times)
    x, _, _ = V._per_vertex(rig)
    np.testing.assert_allclose(rest, x, atol=1e-9)
    for t, frame in zip(times, gt):
        np.testing.assert_allclose(frame, np.concatenate(G.posed_points(rig.plan.char, clip, float(t))), atol=1e-6)


@pytest.mark.real
def test_variants_change_what_they_say():
    from hmc_usd.eval import real_variants as V

    src = DATA / "real_lib" / "KayKit_Rogue.glb"
    if not src.is_file():
        pytest.skip(f"{src} is absent")
    rig = L.load_rig(src, "KayKit_Rogue")
    parents = rig.parents
    b = rig.bind_world
    j0, j1 = rig.bones["forearm_l"]
    longer = V._rescale(b, parents, V._joint_scales(rig))
    np.testing.assert_allclose(np.linalg.norm(longer[j1, :3, 3] - longer[j0, :3, 3]),
                               V.ARM_SCALE * np.linalg.norm(b[j1, :3, 3] - b[j0, :3, 3]), rtol=1e-9)
    down = V._reposed_bind(rig)
    a0, a1 = rig.bones["upper_arm_l"]
    d0 = (b[a1, :3, 3] - b[a0, :3, 3]) / np.linalg.norm(b[a1, :3, 3] - b[a0, :3, 3])
    d1 = (down[a1, :3, 3] - down[a0, :3, 3]) / np.linalg.norm(down[a1, :3, 3] - down[a0, :3, 3])
    up = rig.frame[:, 1]
    assert d1 @ up < d0 @ up - 0.5  # a T-posed arm turned 40° down
    np.testing.assert_allclose(np.degrees(np.arccos(np.clip(d0 @ d1, -1, 1))), V.ARM_DOWN_DEG, atol=1e-6)


@pytest.mark.real
@pytest.mark.parametrize("kind", ["proportion", "rest"])
def test_a_variant_rig_reads_its_own_frames_exactly(kind):
    """Bound in its variant's rest, the rig reads that variant's ground-truth frames as the clip's own
    bones (the variants keep every joint's world rotation): the rest variant exactly, the proportion
    variant to within what a rigid fit of a scaled skin reads."""
    from hmc_usd.eval import real_variants as V

    src = DATA / "real_lib" / "KayKit_Rogue.glb"
    if not src.is_file():
        pytest.skip(f"{src} is absent")
    rig = L.load_rig(src, "KayKit_Rogue")
    low = V.variant_rig(rig, kind)
    clip = L.clip_of(rig, "Walking_A")[0]
    times = np.array([0.2, 0.6])
    rest, gt = V.variant(rig, kind, clip, times)
    np.testing.assert_allclose(np.concatenate(low.piece_points), rest)
    leaves = list(rig.piece_names)
    order = rig.vertex_order(leaves)
    theirs = rig.directions(rig.skinned(clip, times, leaves), leaves)
    mine = low.directions(gt[:, order], leaves)
    a = L.angles(theirs, rig.frame, mine, low.frame)
    if kind == "rest":  # the same joints at every frame, read from another bind: exactly the same bones
        assert a.max() < 1e-3
    else:  # bones lengthened: the skin around each scales, which a rigid fit reads to within 2°
        assert a.max() < 2.0


@pytest.mark.real
def test_variant_records_score_each_kind_and_the_copy_beats_doing_nothing(tmp_path):
    from hmc_usd.eval import real_variants as V

    if not (DATA / "real_lib" / "RiggedFigure.glb").is_file():
        pytest.skip("the real library is absent")
    rows = V.variant_records(DATA, tmp_path / "cache", ["nn-transfer", "rest-pose"], frame_count=3,
                             names={"RiggedFigure"})
    assert {(r["kind"], r["method"]) for r in rows} == {(k, m) for k in V.KINDS for m in ("nn-transfer", "rest-pose")}
    assert all("pmd" in r and np.isfinite(r["pmd"]) and r["frames"] == 3 for r in rows), rows
    by = {(r["kind"], r["method"]): r["pmd"] for r in rows}
    for kind in V.KINDS:  # the rig's own motion moves the target: standing still is wrong on every kind
        assert by[(kind, "nn-transfer")] < by[(kind, "rest-pose")] or kind == "rest", by
    g, n = V.gmean_ratio(rows, "copy", "nn-transfer", "rest-pose")
    assert n == 1 and g == pytest.approx(by[("copy", "nn-transfer")] / by[("copy", "rest-pose")])
    table = V.variant_table(rows, ["nn-transfer", "rest-pose"], "abc1234", 3)
    assert table.startswith(V.HEADER) and "| RiggedFigure |" in table


def test_eval_real_variants_without_the_library_is_bad_input(tmp_path, capsys):
    from hmc_usd.cli.main import main

    assert main(["eval", "--methods", "rest-pose", "--sets", "real-variants", "--data", str(tmp_path)]) == 2
    assert "--sets real-variants: no real_lib folder" in capsys.readouterr().err


def test_eval_library_sets_refuse_an_unknown_method_or_option(tmp_path, capsys):
    from hmc_usd.cli.main import main

    for spec, says in (("bogus", "unknown method 'bogus'"), ("nn-transfer:foo=1", "nn-transfer has no option 'foo'")):
        assert main(["eval", "--methods", spec, "--sets", "limbs", "--data", str(tmp_path)]) == 2
        assert says in capsys.readouterr().err


@pytest.mark.real
def test_eval_two_library_sets_give_one_json_report(tmp_path, capsys):
    from hmc_usd.cli.main import main

    if not (DATA / "real_lib").is_dir():
        pytest.skip("the real library is absent")
    out = tmp_path / "both.json"
    assert main(["eval", "--methods", "rest-pose", "--sets", "real-variants,limbs", "--data", str(DATA),
                 "--json", "-o", str(out)]) == 0
    import json

    printed = json.loads(capsys.readouterr().out)  # stdout is the JSON alone
    assert set(printed) == {"real_variants", "limbs"} and printed == json.loads(out.read_text())
    assert printed["limbs"] and printed["real_variants"]
