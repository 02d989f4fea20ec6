"""hmc-usd import: glTF → UsdSkel, checked against the file's own skinning (synthetic files; library characters when present)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gltf_fixtures import chain_character
from hmc_usd import gltf as G
from hmc_usd.cli.main import main
from hmc_usd.errors import BadInputError
from hmc_usd.usd.from_gltf import plan_import, write_import
from hmc_usd.usd.gltf_check import check_import

LIB = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_lib"


def test_chain_poses_as_the_file_does_in_every_clip(tmp_path):
    src = chain_character(tmp_path / "chain.glb")
    s = write_import(src, tmp_path / "chain.usda", tmp_path / "chain_target.usda")
    assert (s["joints"], s["meshes"], s["rigidMeshes"]) == (4, 2, 1)  # Armature + 3 skin joints; the hat is rigid
    assert [c["name"] for c in s["clips"]] == ["Bend", "Turn"] and s["boundClip"] == "Bend"
    c = check_import(src, tmp_path / "chain.usda", frames_per_clip=5)
    assert set(c["clips"]) == {"Bend", "Turn"}
    assert c["clips"]["Turn"] / c["height"] < 1e-6, c
    assert c["clips"]["Bend"] / c["height"] < 2e-5, c  # a scale half floats cannot hold (next test)


def _joint_world_error(src, usd, clip: int, frames) -> np.ndarray:
    """Per joint, the largest distance between UsdSkel's joint origins and glTF's over ``frames``."""
    from pxr import Usd, UsdSkel

    char = G.read_gltf(src)
    plan = plan_import(char)
    st = Usd.Stage.Open(str(usd))
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(st.GetPrimAtPath("/World/chain"))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    sq = cache.GetSkelQuery(UsdSkel.Skeleton(st.GetPrimAtPath("/World/chain/Skeleton")))
    err = np.zeros(len(plan.joint_nodes))
    for f in frames:
        got = np.array([np.array(m)[3, :3] for m in sq.ComputeJointSkelTransforms(Usd.TimeCode(f))])
        want = G.world_matrices(char, G.local_matrices(char, char.clips[clip], f / 30))[plan.joint_nodes, :3, 3]
        err = np.maximum(err, np.linalg.norm(got - want, axis=1))
    return err


def test_half_precision_scales_are_compensated(tmp_path):
    """Bend's spine scale (0.99994, …) rounds in half floats (SkelAnimation's scales): the head's
    translation is re-solved against it, so the head's origin stays where glTF puts it."""
    src = chain_character(tmp_path / "chain.glb")
    write_import(src, tmp_path / "chain.usda")
    err = _joint_world_error(src, tmp_path / "chain.usda", 0, range(0, 46, 3))
    assert err[2] == 0.0 or err[2] < 1e-6  # the spine's own origin: its parents' scales are exact
    assert err[3] < 1e-6, err  # the head, below the rounded scale: ~3e-5 without the re-solve
    c = check_import(src, tmp_path / "chain.usda", frames_per_clip=9)
    assert c["clips"]["Bend"] / c["height"] < 2e-5  # what is left: the spine's own frame, rounded


def test_layout_variants_rigid_binding_and_target_copy(tmp_path):
    from pxr import Usd, UsdGeom, UsdSkel

    src = chain_character(tmp_path / "chain.glb")
    write_import(src, tmp_path / "c.usda", tmp_path / "c_t.usda", clip="Turn")
    st = Usd.Stage.Open(str(tmp_path / "c.usda"))
    root = st.GetPrimAtPath("/World/chain")
    assert root.IsA(UsdSkel.Root) and UsdGeom.GetStageUpAxis(st) == "Y"
    vset = root.GetVariantSets().GetVariantSet("clip")
    assert vset.GetVariantNames() == ["Bend", "Turn"] and vset.GetVariantSelection() == "Turn"
    skel = UsdSkel.Skeleton(st.GetPrimAtPath("/World/chain/Skeleton"))
    src_rel = UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel().GetTargets()
    assert [str(p) for p in src_rel] == ["/World/chain/Skeleton/Turn"]
    hat = UsdSkel.BindingAPI(st.GetPrimAtPath("/World/chain/Geom/Hat"))
    assert hat.GetJointIndicesPrimvar().GetInterpolation() == "constant"
    assert hat.GetJointIndicesPrimvar().GetElementSize() == 1
    assert (st.GetStartTimeCode(), st.GetEndTimeCode()) == (0.0, 30.0)
    # the copy: same mesh names and vertex order, bind-pose points, no skeleton
    tgt = Usd.Stage.Open(str(tmp_path / "c_t.usda"))
    assert not any(p.IsA(UsdSkel.Skeleton) or p.IsA(UsdSkel.Root) for p in tgt.Traverse())
    char = G.read_gltf(src)
    plan = plan_import(char)
    for i, name in enumerate(("Body", "Hat")):
        pts = np.asarray(tgt.GetPrimAtPath(f"/World/chain_Target/{name}").GetAttribute("points").Get())
        np.testing.assert_allclose(pts, G.posed_points(char)[i], atol=1e-5)
        np.testing.assert_allclose(pts, plan.bind_points(i), atol=1e-5)


def test_bad_requests_are_one_line_exit_2_and_nothing_written(tmp_path, capsys):
    src = chain_character(tmp_path / "chain.glb")
    junk = tmp_path / "junk.glb"
    junk.write_bytes(b"glTF\x02\x00\x00\x00\x10\x00\x00\x00garbage!")
    cases = [
        (["import", str(tmp_path / "none.glb"), "-o", str(tmp_path / "a.usda")], "no such file"),
        (["import", str(junk), "-o", str(tmp_path / "a.usda")], "junk.glb"),
        (["import", str(src), "-o", str(tmp_path / "a.png")], "must end in"),
        (["import", str(src), "-o", str(tmp_path / "a.usda"), "--clip", "Nope"], "no clip 'Nope'"),
        (["import", str(src), "-o", str(tmp_path / "a.usda"), "--target-copy", str(tmp_path / "a.usda")], "same file"),
    ]
    for args, needle in cases:
        rc = main(args)
        err = capsys.readouterr().err.strip()
        assert rc == 2, (args, err)
        assert needle in err and len(err.splitlines()) == 1, err
    assert not list(tmp_path.glob("*.usd*"))
    assert main(["import", str(src), "-o", str(tmp_path / "a.usda"), "-q"]) == 0
    before = (tmp_path / "a.usda").read_bytes()
    capsys.readouterr()
    assert main(["import", str(src), "-o", str(tmp_path / "a.usda")]) == 2
    assert "exists" in capsys.readouterr().err and (tmp_path / "a.usda").read_bytes() == before


def test_cli_check_and_json(tmp_path, capsys):
    src = chain_character(tmp_path / "chain.gltf", binary=False)
    assert main(["import", str(src), "-o", str(tmp_path / "c.usdc"), "--check", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["check"]["max_rel"] < 2e-5 and out["check"]["frames"] == 6 and out["up"] in ("+Y", "Y")


def test_write_import_api_refuses_an_existing_output(tmp_path):
    src = chain_character(tmp_path / "chain.glb")
    write_import(src, tmp_path / "c.usda")
    with pytest.raises(BadInputError, match="exists"):
        write_import(src, tmp_path / "c.usda")


#: Library characters covering each kind of file: A-pose sample, bone-parented props (76 clips), two skins,
#: a .gltf with a data URI and fully rigid weights, half-precision scale noise, no clip at all.
LIBRARY_CASES = ["CesiumMan.glb", "KayKit_Rogue.glb", "Quaternius_Cowboy.glb", "Luanti_devtest_spider.gltf",
                 "M2M_Dragon.glb", "Kenney_human.glb"]


@pytest.mark.real
@pytest.mark.slow
@pytest.mark.parametrize("name", LIBRARY_CASES)
def test_library_characters_pose_as_their_files(tmp_path, name):
    src = LIB / name
    if not src.is_file():
        pytest.skip(f"{src} is absent")
    s = write_import(src, tmp_path / "c.usdc", tmp_path / "c_t.usdc")
    c = check_import(src, tmp_path / "c.usdc", frames_per_clip=3)
    assert c["max_rel"] <= 1e-5, (name, c["clips"])
    if name == "KayKit_Rogue.glb":
        assert s["rigidMeshes"] == 6 and len(s["clips"]) == 76
