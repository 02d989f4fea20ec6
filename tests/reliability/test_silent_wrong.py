"""Inputs that used to give a plausible but wrong result (exit 0): now right or refused."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Sdf, UsdSkel

from corpus import BODY, good
from hmc_usd.cli.main import main
from hmc_usd.usd.read_source import read_source
from hmc_usd.usd.stage import open_stage
from usd_fixtures import bake_reference, make_skinned_stage


def _blend_shape_only(path):
    """The fixture's blend-shape character with still joints and no joint influences on the mesh."""
    make_skinned_stage(path, blend_shapes=True, n_frames=5)
    from pxr import Usd

    stage = Usd.Stage.Open(str(path))
    anim = UsdSkel.Animation(stage.GetPrimAtPath("/World/Parent/Char/Skel/Anim"))
    for attr in (anim.GetTranslationsAttr(), anim.GetRotationsAttr()):
        still = attr.Get(1.0)
        attr.Clear()
        attr.Set(still)
    mesh = stage.GetPrimAtPath(BODY)
    mesh.RemoveProperty("primvars:skel:jointIndices")
    mesh.RemoveProperty("primvars:skel:jointWeights")
    stage.GetRootLayer().Save()
    return str(path)


def test_blend_shape_only_source_moves_as_usdskel_bakes_it(tmp_path):
    stage = open_stage(_blend_shape_only(tmp_path / "bs.usda"))
    src = read_source(stage)
    ref = bake_reference(stage, "/World/Parent/Char", src.times)
    assert np.abs(ref - ref[:1]).max() > 0.05  # the reference does move
    np.testing.assert_allclose(src.frames, ref, atol=1e-6)


def test_blend_shape_only_source_retargets_to_a_moving_result(tmp_path, capsys):
    from usd_fixtures import make_target_stage

    from corpus import shot

    src = _blend_shape_only(tmp_path / "src.usda")
    s = shot(tmp_path, make_target_stage(tmp_path / "tgt.usda"), src)
    out = tmp_path / "o.usda"
    assert main(["retarget", s, "-t", "/World/Target", "-o", str(out), "-q", "-m", "nn-transfer"]) == 0
    layer = Sdf.Layer.FindOrOpen(str(out))
    attr = layer.GetAttributeAtPath("/World/Target/Body.points")
    samples = [np.asarray(layer.QueryTimeSample(attr.path, t)) for t in layer.ListTimeSamplesForPath(attr.path)]
    assert len(samples) == 5 and np.abs(samples[-1] - samples[0]).max() > 1e-3


def test_allow_missing_layers_goes_on(tmp_path, capsys):
    s, _, _ = good(tmp_path)
    layer = Sdf.Layer.FindOrOpen(s)
    layer.subLayerPaths.insert(0, "gone.usda")
    layer.Save()
    out = tmp_path / "o.usdc"
    assert main(["retarget", s, "-t", "/World/Target", "-o", str(out), "-q", "-m", "rest-pose"]) == 2
    assert not out.exists()
    assert main(["retarget", s, "-t", "/World/Target", "-o", str(out), "-q", "-m", "rest-pose",
                 "--allow-missing-layers"]) == 0
    assert out.is_file()


def test_api_refuses_a_stage_object_with_a_missing_layer(tmp_path):
    import hmc_usd
    from hmc_usd.errors import BadInputError
    from pxr import Usd

    s, _, _ = good(tmp_path)
    layer = Sdf.Layer.FindOrOpen(s)
    layer.subLayerPaths.insert(0, "gone.usda")
    layer.Save()
    stage = Usd.Stage.Open(s)
    with pytest.raises(BadInputError, match="gone.usda"):
        hmc_usd.retarget(stage, target="/World/Target", method="rest-pose")
    assert hmc_usd.retarget(stage, target="/World/Target", method="rest-pose", allow_missing_layers=True)


def test_a_far_but_sane_character_is_accepted(tmp_path):
    """The magnitude bound is relative: a character 10 km from the origin is fine."""
    from usd_fixtures import translate

    stage = open_stage(make_skinned_stage(tmp_path / "far.usda", n_frames=3, parent_xform=translate(1e4, 0, 0)))
    assert read_source(stage).frames.shape[0] == 3
