"""Checkpoints carry a digest of their content, checked on load; provenance records the file's checksum."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")

from pxr import Sdf  # noqa: E402

from corpus import _resave, flip_tensor_bit, good, tiny_checkpoint  # noqa: E402
from hmc_usd.cli.main import main  # noqa: E402
from hmc_usd.errors import BadInputError  # noqa: E402
from hmc_usd.model.checkpoint import content_digest, load_model, read_checkpoint, sha256  # noqa: E402


def test_saved_checkpoint_carries_its_content_digest(tmp_path):
    ck = tiny_checkpoint(tmp_path / "a.pt")
    payload = read_checkpoint(ck)
    assert payload["content_sha256"] == content_digest(payload["config"], payload["state_dict"])
    # The digest is of the content, not the bytes: the same model saved twice digests the same.
    ck2 = tiny_checkpoint(tmp_path / "b.pt")
    assert read_checkpoint(ck2)["content_sha256"] == payload["content_sha256"]


def test_a_flipped_bit_is_refused_naming_the_file(tmp_path):
    ck = tiny_checkpoint(tmp_path / "a.pt")
    flip_tensor_bit(ck)
    with pytest.raises(BadInputError, match=r"a\.pt: checkpoint content does not match its recorded SHA-256"):
        read_checkpoint(ck)


def test_a_checkpoint_without_digest_still_loads(tmp_path):
    """Checkpoints written before the digest existed are checked structurally only."""
    ck = tiny_checkpoint(tmp_path / "old.pt")
    _resave(ck, lambda p: p.pop("content_sha256"), redigest=False)
    model, meta = load_model(ck)
    assert meta["sha256"] == sha256(ck)


def test_provenance_records_the_weights_files_own_checksum(tmp_path, capsys):
    s, _, _ = good(tmp_path)
    # A fine-tune keeps the default's name in its meta: the layer must not claim to be hmc_default.
    ck = tiny_checkpoint(tmp_path / "tuned.pt", meta_name="hmc_default")
    out = tmp_path / "o.usda"
    assert main(["retarget", s, "-t", "/World/Target", "--weights", ck, "-o", str(out), "-q"]) == 0
    info = dict(Sdf.Layer.FindOrOpen(str(out)).customLayerData)["hmcUsd"]
    assert info["modelChecksum"] == sha256(ck)
    assert info["modelName"] == "tuned.pt"
    assert "hmc_default" not in json.dumps(info, default=str)


def test_a_250_character_checkpoint_name_saves(tmp_path):
    name = "c" * 247 + ".pt"
    ck = tiny_checkpoint(tmp_path / name)
    assert read_checkpoint(ck)["content_sha256"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]
