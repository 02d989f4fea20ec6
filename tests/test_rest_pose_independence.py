"""The shipped model on a target delivered in another rest pose: the Walker (an A-pose rest) onto
its own body re-delivered in a T-pose rest.  Ground truth: the Walker's own frames (same body,
same motion); the arms must hang where the source's hang, not stay half raised."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]


def _t_posed(ch):
    """The Walker's bind mesh with both upper arms turned up to horizontal about the shoulders."""
    from hmc_usd.geometry.skinning import lbs

    names = [n.split("/")[-1] for n in ch.joint_names]
    g = np.tile(np.eye(4), (len(names), 1, 1))
    for side in ("Left", "Right"):
        a, e = names.index(side + "Arm"), names.index(side + "ForeArm")
        p, q = ch.bind_world[a][:3, 3], ch.bind_world[e][:3, 3]
        d = (q - p) / np.linalg.norm(q - p)
        r = Rotation.align_vectors([[np.sign(d[0]), 0.0, 0.0]], [d])[0].as_matrix()
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r, p - r @ p
        sub = [a]
        for j, par in enumerate(ch.parents):
            if par in sub:
                sub.append(j)
        g[sub] = m @ g[sub]
    return lbs(ch.rest_vertices, ch.weights, g[None])[0], names


def _arm_error(ch, names, points):
    """Median angle (deg) between the principal axes of each upper arm's core in the result and in the GT."""
    out = []
    for side in ("Left", "Right"):
        sel = np.asarray(ch.weights[:, names.index(side + "Arm")].todense()).ravel() > 0.9
        for t in range(len(points)):
            a = points[t][sel] - points[t][sel].mean(0)
            b = ch.frames[t][sel] - ch.frames[t][sel].mean(0)
            ua, ub = np.linalg.svd(a, full_matrices=False)[2][0], np.linalg.svd(b, full_matrices=False)[2][0]
            out.append(math.degrees(math.acos(min(1.0, abs(float(ua @ ub))))))
    return float(np.median(out))


@pytest.mark.slow
def test_a_t_posed_target_takes_the_sources_arm_pose():
    from hmc_usd.methods.hmc import HMCMethod
    from hmc_usd.usd.read_skel import read_skinned
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.stage import open_stage

    stage = open_stage(str(REPO / "sample_stages" / "walk_to_tall.usda"))
    times = np.arange(1.0, 121.0, 12.0)
    ch = read_skinned(stage, "/World/Walker", times=times)
    src = read_source(stage, frames="1:120:12")
    target, names = _t_posed(ch)
    h = float(np.ptp(ch.rest_vertices[:, 1]))
    res = {}
    for align in (True, False):
        out = HMCMethod(rest_align=align, detail=False).retarget(src.rest_vertices, src.faces, src.frames,
                                                                 target, src.faces)
        res[align] = (float(np.linalg.norm(out.points - ch.frames, axis=-1).mean() / h), _arm_error(ch, names, out.points))
    # measured 2026-12-18: PMD 0.024 / arm 10.7° aligned (before re-posing); 0.080 / 50.1° without
    assert res[True][1] < 20.0 and res[False][1] > 35.0, res
    assert res[True][0] < 0.6 * res[False][0], res


def _delivered_in(ch, preset: str):
    """The Walker's bind mesh re-posed into a rest preset of :mod:`hmc_usd.data.rest_poses` (its own skinning)."""
    import types

    from hmc_usd.data.poses import pose_to_world
    from hmc_usd.data.rest_poses import PRESETS, rest_delta
    from hmc_usd.geometry.skinning import lbs

    names = [n.split("/")[-1] for n in ch.joint_names]
    rig = types.SimpleNamespace(joint_names=names, bind_world=np.asarray(ch.bind_world), parents=list(ch.parents))
    world = pose_to_world(rest_delta(rig, PRESETS[preset])[None], np.zeros((1, 3)), rig.bind_world, rig.parents, names)[0]
    return lbs(ch.rest_vertices, ch.weights, (world @ np.linalg.inv(rig.bind_world))[None])[0], names


@pytest.mark.slow
def test_an_arms_forward_target_is_re_posed_through_the_rest_head():
    """Arms straight forward: the default heads skin the arms as the head's and their re-posing does
    not converge, so without the rest head the rest is not trusted and the arms stay forward."""
    from hmc_usd.methods.hmc import HMCMethod
    from hmc_usd.usd.read_skel import read_skinned
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.stage import open_stage

    stage = open_stage(str(REPO / "sample_stages" / "walk_to_tall.usda"))
    ch = read_skinned(stage, "/World/Walker", times=np.arange(1.0, 121.0, 12.0))
    src = read_source(stage, frames="1:120:12")
    target, names = _delivered_in(ch, "arms_forward")
    h = float(np.ptp(ch.rest_vertices[:, 1]))
    res = {}
    for head in (True, False):
        out = HMCMethod(detail=False, rest_head=head, repose=True).retarget(src.rest_vertices, src.faces, src.frames,
                                                               target, src.faces)
        res[head] = (float(np.linalg.norm(out.points - ch.frames, axis=-1).mean() / h),
                     _arm_error(ch, names, out.points), out.info["sourceRest"], out.info["targetRest"])
        # the joint refinement was fitted on delivered rests: a pair with a re-posed or untrusted rest is not refined
        assert out.info["jointRefinement"] == ("not used: the target was re-posed" if head
                                               else "not used: the target is in another rest"), out.info
    # measured 2026-12-18: PMD 0.011 / arm 3.1° with the rest head; 0.123 / 84.4° without
    assert res[True][2:] == ("as delivered", "re-posed (rest head)"), res
    assert res[False][2:] == ("as delivered", "not trusted"), res
    assert res[True][1] < 15.0 and res[False][1] > 45.0, res
    assert res[True][0] < 0.3 * res[False][0], res


@pytest.mark.slow
def test_retarget_says_how_it_read_each_rest(tmp_path, capsys):
    """`hmc-usd retarget` reports each character's rest (as delivered by default; re-posed, and by which heads,
    or not trusted with ``hmc:repose=true``, tested through the method above)."""
    import json

    from pxr import Sdf, Usd

    from hmc_usd.cli.main import main
    from hmc_usd.usd.export_skel import export_static_mesh, set_stage_metadata
    from hmc_usd.usd.read_skel import read_skinned
    from hmc_usd.usd.stage import open_stage

    walker = REPO / "sample_stages" / "assets" / "walker.usdc"
    ch = read_skinned(open_stage(str(REPO / "sample_stages" / "walk_to_tall.usda")), "/World/Walker", times=[1.0])
    target, _ = _delivered_in(ch, "arms_forward")
    forward = Usd.Stage.CreateNew(str(tmp_path / "forward.usda"))
    set_stage_metadata(forward, 30.0, 1.0, 120.0)
    export_static_mesh(forward, "/World/Forward", target, ch.faces, translate=(1.5, 0.0, 0.0))
    forward.Save()
    shot = Sdf.Layer.CreateNew(str(tmp_path / "shot.usda"))
    shot.subLayerPaths = ["forward.usda", str(walker)]
    for key, value in (("startTimeCode", 1.0), ("endTimeCode", 120.0), ("timeCodesPerSecond", 30.0),
                       ("upAxis", "Y"), ("metersPerUnit", 1.0)):
        shot.pseudoRoot.SetInfo(key, value)
    shot.Save()
    args = ["retarget", str(tmp_path / "shot.usda"), "-t", "/World/Forward", "--frames", "1:4", "--overwrite",
            "-o", str(tmp_path / "out.usdc")]
    assert main(args + ["--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    # re-posing is opt-in (hmc:repose=true): by default each rest is read as delivered and the pair's
    # rest alignment turns the target's onto the source's
    assert summary["rest"] == {"source": "as delivered", "target": "as delivered"}, summary
    assert summary["jointRefinement"] == "not used: the target is in another rest", summary
    notes = [n["text"] for n in summary["notes"] if n["level"] == "info"]
    assert any(n.startswith("joint points not refined (the target is in another rest)") for n in notes), notes
    assert main(args + ["-v"]) == 0  # the notes are INFO: logged with -v
    err = capsys.readouterr().err
    assert "hmc-usd: info: " in err and "joint points not refined (the target is in another rest)" in err, err
    assert "hmc-usd: warning" not in err, err
