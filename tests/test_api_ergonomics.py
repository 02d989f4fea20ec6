"""The Python API as a newcomer meets it: what dir() lists, a short repr, method options, weights=,
and Result.write refusing an existing file as the CLI does."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

import hmc_usd
from hmc_usd.errors import BadInputError
from usd_fixtures import make_skinned_stage, make_target_stage


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    from pxr import Sdf

    d = tmp_path_factory.mktemp("api")
    src = make_skinned_stage(d / "src.usda", n_frames=4, start=1.0)
    tgt = make_target_stage(d / "tgt.usda", "multi")
    shot = Sdf.Layer.CreateNew(str(d / "shot.usda"))
    shot.subLayerPaths = ["tgt.usda", "src.usda"]
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "upAxis", "metersPerUnit"):
        src_layer = Sdf.Layer.FindOrOpen(src)
        if src_layer.pseudoRoot.HasInfo(key):
            shot.pseudoRoot.SetInfo(key, src_layer.pseudoRoot.GetInfo(key))
    shot.Save()
    return hmc_usd.retarget(str(d / "shot.usda"), "/World/Target", method="nn-transfer")


def test_dir_lists_the_api():
    names = dir(hmc_usd)
    for name in ("retarget", "Result", "batch", "method_options", "__version__"):
        assert name in names and name in hmc_usd.__all__
    assert "os" not in names and "annotations" not in names
    namespace = {}
    exec("from hmc_usd import *", namespace)
    assert {"retarget", "Result"} <= set(namespace)


def test_repr_is_a_short_summary(result):
    text = repr(result)
    assert len(text) < 200, len(text)
    assert text.startswith("Result(nn-transfer: ") and "/World/Target" in text and "4 frames (1..4)" in text
    assert "array" not in text


def test_write_refuses_an_existing_file_unless_overwrite(result, tmp_path):
    out = tmp_path / "r.usdc"
    out.write_bytes(b"keep me")
    with pytest.raises(BadInputError, match="output exists"):
        result.write(out)
    assert out.read_bytes() == b"keep me"
    written = result.write(out, overwrite=True)
    assert Path(written["result"]) == out.resolve() and out.read_bytes() != b"keep me"
    assert "written to" in repr(result)


def test_method_options_are_listed_and_checked():
    assert set(hmc_usd.method_options("nn-transfer")) >= {"parts", "blend", "influences"}
    hmc = hmc_usd.method_options("hmc")
    assert "weights" in hmc and "checkpoint" not in hmc and hmc["detail"] is True
    assert hmc_usd.method_options("rest-pose") == {}
    with pytest.raises(BadInputError, match=r"unknown option 'part'; it takes blend, influences, .*parts"):
        hmc_usd.retarget("nowhere.usda", "/World/Target", method="nn-transfer", method_options={"part": 3})
    with pytest.raises(BadInputError, match="unknown method 'hmcc' \\(did you mean hmc\\?\\)"):
        hmc_usd.method_options("hmcc")
    doc = hmc_usd.retarget.__doc__
    assert "method_options" in doc and "weights" in doc and "detail" in doc


def test_weights_keyword_and_the_deprecated_checkpoint(tmp_path):
    from hmc_usd.api import _constructor_options

    ckpt = tmp_path / "mine.pt"
    ckpt.write_bytes(b"x")
    assert _constructor_options("hmc", None, weights=ckpt) == {"checkpoint": str(ckpt)}
    assert _constructor_options("hmc", {"weights": str(ckpt)}) == {"checkpoint": str(ckpt)}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert _constructor_options("hmc", {"checkpoint": str(ckpt)}) == {"checkpoint": str(ckpt)}
    assert any(issubclass(w.category, DeprecationWarning) and "weights" in str(w.message) for w in caught)
    with pytest.raises(BadInputError, match="no such checkpoint file"):
        _constructor_options("hmc", None, weights=tmp_path / "missing.pt")
    with pytest.raises(BadInputError, match="unknown weights"):
        _constructor_options("nn-transfer", None, weights=ckpt)
    with pytest.raises(BadInputError, match="unknown weights"):
        hmc_usd.retarget("nowhere.usda", "/World/Target", method="rest-pose", weights=ckpt)
