"""hmc_usd.training.real_parts: the role table, the role cross-entropy and the random rests on a rig."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from hmc_usd.eval.limbs import BONES, body_frame, limb_joints
from hmc_usd.training import real_parts as RP
from test_limbs import SCHEMES, _humanoid

TEMPLATE = Path(RP.__file__).resolve().parents[1] / "model" / "weights" / "rest_template.json"


CHAINS = {"upper_arm": "torso", "forearm": "upper_arm", "hand": "forearm", "thigh": "torso", "shin": "thigh",
          "foot": "shin", "head": "torso"}


def test_role_table_follows_the_template_sides_and_chains():
    from hmc_usd.model.template import ROLES

    data = json.loads(TEMPLATE.read_text())
    joints, parents = np.array(data["joints"]), data["part_parents"]
    assert len(RP.PART_ROLE) == len(parents)
    for p, role in enumerate(RP.PART_ROLE):
        name = ROLES[role]
        if name in ("torso", "head"):
            assert abs(joints[p, 0]) < 0.06 or name == "torso", p  # the head is on the mid-line
            continue
        limb, side = name.rsplit("_", 1)
        assert (joints[p, 0] > 0) == (side == "l"), p  # the template's left is +X
        par = ROLES[RP.PART_ROLE[parents[p]]]
        # a limb part's parent is the same role (the fingers under the hand) or the one before it in its chain
        assert par == name or par.split("_")[0] == CHAINS[limb].split("_")[0] or par == "torso", (p, par)
    m = RP.role_matrix(40)
    assert m.shape == (40, len(ROLES)) and np.all(m[:31].sum(1) == 1) and np.all(m[31:] == 0)
    assert set(RP.PART_ROLE) == set(range(len(ROLES)))  # every role has a part
    for part, (bone, end) in RP.LIMB_JOINT_PARTS.items():
        # a bone's head joint point is that of the bone's own part, its tail the part's parent's
        assert ROLES[RP.PART_ROLE[part if end == 0 else parents[part]]] == bone


@pytest.mark.parametrize("n,p", [(1, 31), (7, 40), (50, 40)])
def test_role_ce_against_a_loop(n, p):
    g = torch.Generator().manual_seed(n * p)
    w = torch.softmax(torch.randn(n, p, generator=g), 1)
    roles = torch.softmax(torch.randn(n, 14, generator=g) * 3, 1)
    part_roles = torch.from_numpy(RP.role_matrix(p))
    slow = 0.0
    for i in range(n):
        for r in range(14):
            pooled = sum(float(w[i, q]) for q in range(min(p, 31)) if RP.PART_ROLE[q] == r)
            slow -= float(roles[i, r]) * np.log(max(pooled, 1e-8))
    assert float(RP.role_ce(w, roles, part_roles)) == pytest.approx(slow / n, rel=1e-5)


def _rig(scheme="kaykit"):
    names, parents, pos, idx = _humanoid(SCHEMES[scheme])
    bones = limb_joints(names, parents, pos)
    return SimpleNamespace(parents=parents, bind_positions=pos, bones=bones, frame=body_frame(pos, bones)), idx


@pytest.mark.parametrize("down,fwd,elbow,knee", [(0, 0, 0, 0), (45, 0, 0, 0), (60, 30, 40, 20), (-10, 10, 0, 25)])
def test_random_rest_points_the_bones_as_drawn(down, fwd, elbow, knee):
    rig, idx = _rig()
    draw = RP.RestDraw(arm_down=down, arm_forward=fwd, elbow=elbow, leg_out=5, leg_forward=0, knee=knee, asym=0.0)
    mats, new = RP.random_rest(rig, draw, np.random.default_rng(0))
    pos = rig.bind_positions
    for j in (idx["root"], idx["spine"], idx["neck"], idx["clav_l"], idx["arm_l"], idx["thigh_r"]):
        np.testing.assert_allclose(new[j], pos[j], atol=1e-12)  # the torso and the limbs' roots stay
    for b, (j0, j1) in rig.bones.items():  # lengths kept
        assert np.linalg.norm(new[j1] - new[j0]) == pytest.approx(np.linalg.norm(pos[j1] - pos[j0]))
    a, f = np.radians(down), np.radians(fwd)
    arm = new[idx["fore_l"]] - new[idx["arm_l"]]
    want = np.array([np.cos(a) * np.cos(f), -np.sin(a), np.cos(a) * np.sin(f)])  # left, up, forward = x, y, z
    np.testing.assert_allclose(arm / np.linalg.norm(arm), want, atol=1e-9)
    fore = new[idx["hand_r"]] - new[idx["fore_r"]]
    upper = new[idx["fore_r"]] - new[idx["arm_r"]]
    cos = fore @ upper / np.linalg.norm(fore) / np.linalg.norm(upper)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) == pytest.approx(elbow, abs=1e-6)
    shin = new[idx["foot_l"]] - new[idx["shin_l"]]
    thigh = new[idx["shin_l"]] - new[idx["thigh_l"]]
    cos = shin @ thigh / np.linalg.norm(shin) / np.linalg.norm(thigh)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) == pytest.approx(knee, abs=1e-6)
    if knee:
        assert shin[2] < 0  # the knee bends backwards: the shin swings behind the thigh


def test_skin_points_moves_rigidly_with_one_joint():
    rig, idx = _rig()
    draw = RP.RestDraw(arm_down=50, arm_forward=10, elbow=30, leg_out=0, leg_forward=0, knee=0, asym=0.0)
    mats, _ = RP.random_rest(rig, draw, np.random.default_rng(1))
    pts = np.array([[0.6, 1.52, 0.03], [0.3, 1.48, -0.02]])
    j = np.array([[idx["fore_l"], idx["arm_l"]], [idx["arm_l"], idx["fore_l"]]])
    w = np.array([[1.0, 0.0], [2.0, 0.0]])  # unnormalised weights are normalised
    out = RP.skin_points(pts, j, w, mats)
    for i, jj in enumerate((idx["fore_l"], idx["arm_l"])):
        np.testing.assert_allclose(out[i], mats[jj, :3, :3] @ pts[i] + mats[jj, :3, 3], atol=1e-12)


def test_limb_joint_loss_is_zero_on_the_rig_and_grows_with_offsets():
    j = torch.randn(1, 31, 3)
    target = j[0, list(RP.LIMB_JOINT_PARTS)].clone()
    assert float(RP.limb_joint_loss(j, target)) == pytest.approx(0.0, abs=1e-7)
    assert float(RP.limb_joint_loss(j, target + torch.tensor([0.0, 0.1, 0.0]))) == pytest.approx(0.1, rel=1e-5)


@pytest.mark.parametrize("arm,leg", [(0.6, 1.0), (1.0, 0.5), (1.2, 0.8)])
def test_random_rest_stretches_the_limbs_and_skins_them_with_their_joints(arm, leg):
    rig, idx = _rig()
    draw = RP.RestDraw(arm_down=30, arm_forward=10, elbow=20, leg_out=5, leg_forward=5, knee=10, asym=0.0,
                       arm_length=arm, leg_length=leg)
    mats, new = RP.random_rest(rig, draw, np.random.default_rng(2))
    pos = rig.bind_positions
    for b, (j0, j1) in rig.bones.items():
        s = arm if "arm" in b else leg
        assert np.linalg.norm(new[j1] - new[j0]) == pytest.approx(s * np.linalg.norm(pos[j1] - pos[j0]))
    # a point on a bone's line, skinned by that bone alone, lands on the re-posed bone at the same share
    for b, (j0, j1) in rig.bones.items():
        p = pos[j0] + 0.3 * (pos[j1] - pos[j0])
        q = RP.skin_points(p[None], np.array([[j0]]), np.array([[1.0]]), mats)[0]
        np.testing.assert_allclose(q, new[j0] + 0.3 * (new[j1] - new[j0]), atol=1e-9)
    # the hand (below the forearm's tail) moves rigidly with it: its offset from the wrist keeps its length
    p = pos[idx["hand_l"]] + np.array([0.05, 0.0, 0.0])
    q = RP.skin_points(p[None], np.array([[idx["hand_l"]]]), np.array([[1.0]]), mats)[0]
    assert np.linalg.norm(q - new[idx["hand_l"]]) == pytest.approx(0.05)


def test_template_roles_match_the_limb_metric_bones():
    from hmc_usd.model import template as T

    assert T.ROLES[:8] == BONES and T.ROLES[T.TORSO] == "torso"
    assert T.is_template(json.loads(TEMPLATE.read_text())["part_parents"])


def test_vertex_roles_split_hands_feet_and_head():
    from hmc_usd.model.template import ROLES

    names, parents, pos, idx = _humanoid(SCHEMES["mixamo"])
    bones = limb_joints(names, parents, pos)
    bind = np.repeat(np.eye(4)[None], len(pos), axis=0)
    bind[:, :3, 3] = pos
    rig = SimpleNamespace(joint_names=names, parents=parents, bind_world=bind, bind_positions=pos, bones=bones)
    pts = np.array([[0.6, 1.5, 0.0],  # on the left forearm, before the wrist
                    [0.8, 1.5, 0.0],  # past the left wrist: the hand
                    [-0.1, 0.02, 0.05],  # past the right ankle: the foot
                    [0.0, 1.7, 0.0],  # on the neck
                    [0.0, 1.2, 0.0]])  # on the spine
    j = np.array([[idx["fore_l"]], [idx["fore_l"]], [idx["shin_r"]], [idx["neck"]], [idx["spine"]]])
    r = RP.vertex_roles(rig, pts, j, np.ones((5, 1)))
    assert [ROLES[k] for k in r.argmax(1)] == ["forearm_l", "hand_l", "foot_r", "head", "torso"]
    np.testing.assert_allclose(r.sum(1), 1.0)


def _ik_rig():
    """The test humanoid with an IK foot control under the root at each ankle (as Quaternius rigs have)."""
    names, parents, pos, idx = _humanoid(SCHEMES["quaternius"])
    names = list(names) + ["FootIK.L", "FootIK.R"]
    parents = np.r_[parents, idx["root"], idx["root"]]
    pos = np.vstack([pos, pos[idx["foot_l"]] + [0, -0.02, 0.03], pos[idx["foot_r"]] + [0, -0.02, 0.03]])
    bones = limb_joints(names[:len(pos) - 2], parents[:len(pos) - 2], pos[:len(pos) - 2])
    rig = SimpleNamespace(joint_names=names, parents=parents, bind_positions=pos, bones=bones,
                          frame=body_frame(pos, bones), bind_world=np.repeat(np.eye(4)[None], len(pos), 0))
    rig.bind_world[:, :3, 3] = pos
    return rig, idx, len(pos) - 2


def test_ik_feet_are_attached_to_their_shins_and_follow_the_rest():
    rig, idx, ik = _ik_rig()
    tree = RP.attached_parents(rig)
    assert tree[ik] == idx["foot_l"] and tree[ik + 1] == idx["foot_r"]  # the shins' tails
    assert np.array_equal(np.delete(tree, [ik, ik + 1]), np.delete(rig.parents, [ik, ik + 1]))  # nothing else
    draw = RP.RestDraw(arm_down=40, arm_forward=0, elbow=0, leg_out=10, leg_forward=15, knee=30, asym=0.0,
                       leg_length=0.5)
    mats, new = RP.random_rest(rig, draw, np.random.default_rng(0))
    for k, foot in ((ik, "foot_l"), (ik + 1, "foot_r")):  # the control moves with the ankle, rigidly
        bind = rig.bind_positions
        assert np.linalg.norm(new[k] - new[idx[foot]]) == pytest.approx(np.linalg.norm(bind[k] - bind[idx[foot]]))
        assert np.linalg.norm(new[k] - bind[k]) > 0.2  # the leg is half as long: the foot came up
        p = np.r_[rig.bind_positions[k], 1.0]
        np.testing.assert_allclose((mats[k] @ p)[:3], new[k], atol=1e-9)  # and skins its vertices there
    # a hand near the hip in an A-pose is not re-attached to the leg: only joints past a bone's tail move
    assert RP.attached_parents(rig, radius=0.08)[idx["hand_l"]] == rig.parents[idx["hand_l"]]


@pytest.mark.parametrize("scale", [1.0, 1.5, 2.4])
def test_head_scale_grows_the_head_about_its_joint(scale):
    names, parents, pos, idx = _humanoid({**SCHEMES["mixamo"], "neck": "Head"})
    bones = limb_joints(names, parents, pos)
    rig = SimpleNamespace(joint_names=names, parents=parents, bind_positions=pos, bones=bones,
                          frame=body_frame(pos, bones))
    assert RP._head_joint(rig) == idx["neck"]
    draw = RP.RestDraw(arm_down=0, arm_forward=0, elbow=0, leg_out=0, leg_forward=0, knee=0, asym=0.0,
                       head_scale=scale)
    mats, new = RP.random_rest(rig, draw, np.random.default_rng(0))
    head = pos[idx["neck"]]
    crown = np.r_[head + [0, 0.3, 0], 1.0]
    np.testing.assert_allclose((mats[idx["neck"]] @ crown)[:3], head + [0, 0.3 * scale, 0], atol=1e-12)
    np.testing.assert_allclose(mats[idx["spine"]], np.eye(4), atol=1e-12)  # the torso is kept
    rng = np.random.default_rng(3)
    draws = [RP.RestDraw.draw(rng, chibi=1.0) for _ in range(20)]
    assert all(1.4 <= d.head_scale <= 2.4 and 0.3 <= d.leg_length <= 0.6 for d in draws)
    assert all(d.head_scale == 1.0 for d in (RP.RestDraw.draw(rng) for _ in range(20)))


def test_the_anny_mix_spreads_over_humans_and_stylized_bodies():
    names = [f"human_{i:04d}" for i in range(128)] + [f"stylized_{i:04d}" for i in range(128)]
    pick = RP.spread(names, 60)
    assert len(pick) == len(set(pick)) == 60 and pick[0] == names[0] and pick[-1] == names[-1]
    assert sum(n.startswith("stylized") for n in pick) == 30
    assert RP.spread(names[:10], 60) == names[:10]


def test_with_geodesic_starts_from_the_model_it_grows(tmp_path):
    """The geodesic heads' new input columns start at zero: the grown model skins and places joints as the
    shipped one does, reads 9 features, and its checkpoint loads back with them."""
    import trimesh

    from hmc_usd.model.checkpoint import load_default, load_model, save_checkpoint
    from hmc_usd.model.graph_tensors import build_levels, prepare_character

    model, meta = load_default()
    grown = RP.with_geodesic(model)
    assert grown.config.geodesic and not model.config.geodesic
    assert grown.layers[0].skin.convs[0].self_lin.in_features == 9
    m = trimesh.creation.capsule(height=1.5, radius=0.3)
    _, _, _, _, data = prepare_character(np.asarray(m.vertices)[:, [0, 2, 1]], np.asarray(m.faces),
                                         levels=model.config.levels, working_vertices=600)
    levels = build_levels([data])
    with torch.no_grad():
        a, b = model.encode(levels, codes=False), grown.encode(levels, codes=False)
        for x, y in zip(a.weights, b.weights):
            if x is not None:
                assert torch.equal(x, y)
        for x, y in zip(a.joints, b.joints):
            if x is not None:
                assert torch.equal(x, y)
        grown.layers[0].skin.convs[0].self_lin.weight[:, 6:] += 0.5  # the new columns are read
        c = grown.encode(levels, codes=False)
    assert not torch.equal(a.weights[0], c.weights[0])
    path = tmp_path / "g.pt"
    save_checkpoint(path, grown, meta=meta)
    back, _ = load_model(path)
    assert back.config.geodesic
    with torch.no_grad():
        assert torch.allclose(back.encode(levels, codes=False).weights[0], c.weights[0])


def _posable(name):
    from hmc_usd.eval import real_lib as R
    from hmc_usd.eval.limbs import load_rig

    data = Path(__file__).resolve().parents[2] / "shared" / "data"
    found = [c for c in R.library(data) if c.name == name] if (data / "real_lib").is_dir() else []
    if not found:
        pytest.skip(f"{name} is absent")
    rig = load_rig(found[0].file, name)
    arrays = RP.character_arrays(rig)
    return rig, arrays, RP.posable(rig, arrays, levels=1, working_vertices=1200)


@pytest.mark.real
def test_result_bones_read_a_posed_character_as_its_rig_poses_it():
    """A training character put in random poses by its own rig: the result reader (level vertices, roles,
    limb joints) reads every limb bone within 8° of the rig's own bones (Quaternius Knight: 0.3–6.5°)."""
    rig, arrays, pc = _posable("Quaternius_Knight")
    rest = torch.from_numpy(pc.levels_data[0].vertices.astype(np.float32))
    roles = torch.from_numpy(arrays[4][pc.nearest[0]])
    joints = pc.norm.apply(np.stack([(rig.bind_positions @ rig.frame)[rig.bones[b][e]]
                                     for b, e in RP.LIMB_JOINT_PARTS.values()])).astype(np.float32)
    rng = np.random.default_rng(0)
    for _ in range(3):
        d = RP.RestDraw.draw(rng)
        d.arm_length = d.leg_length = d.head_scale = 1.0
        mats, jpos = RP.random_rest(rig, d, rng)
        levels, dirs = RP.posed_levels(pc, mats, jpos)
        got = RP.result_bone_directions(rest, torch.from_numpy(levels[0].astype(np.float32))[None], roles,
                                        torch.from_numpy(joints))
        for k, g in enumerate(got):
            assert g is not None
            deg = np.degrees(np.arccos(np.clip(float(g[0].double() @ torch.from_numpy(dirs[k])), -1, 1)))
            assert deg < 8.0, (k, deg)
    # at rest, exactly the rest bones
    got = RP.result_bone_directions(rest, rest[None], roles, torch.from_numpy(joints))
    for k, (a, b) in enumerate(RP._BONE_ENDS.values()):
        d = joints[b] - joints[a]
        np.testing.assert_allclose(got[k][0].numpy(), d / np.linalg.norm(d), atol=1e-4)


@pytest.mark.real
def test_pair_terms_give_finite_gradients_through_the_rest_alignment():
    from hmc_usd.model.checkpoint import load_default
    from hmc_usd.training.loop import trainable_parameters

    model, _ = load_default()
    model.config.rest_align = True
    params = trainable_parameters(model, ("enc", "dec"))
    rig_a, _, src = _posable("Quaternius_Knight")
    rig_b, arrays_b, _ = _posable("Quaternius_Cowboy")
    rng = np.random.default_rng(1)
    tgt = RP.real_pose(rig_b, arrays_b, RP.RestDraw.draw(rng), rng, levels=1, working_vertices=1200)
    d = RP.RestDraw.draw(rng)
    d.arm_length = d.leg_length = d.head_scale = 1.0
    levels, dirs = RP.posed_levels(src, *RP.random_rest(rig_a, d, rng))
    loss, terms = RP.real_pair_terms(model, src, [levels], dirs[None], tgt)
    loss.backward()
    assert 0 < terms["pair_deg"] < 90
    grads = [p.grad for p in params if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert any(float(g.abs().max()) > 0 for g in grads)
