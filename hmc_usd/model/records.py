"""The shipped weights' files and recorded checksums, without torch.

``hmc_usd/model/weights/`` holds the default model (``hmc_default.pt`` and its record
``hmc_default.json``) and the fine-tuned heads of :data:`HEADS` (``hmc_builds.pt`` /
``hmc_builds.json``, ``hmc_rest.pt`` / ``hmc_rest.json``); each record's ``sha256`` is its
file's.  Importing this module costs no torch import, so the checksums a result records can be
computed without torch (:func:`hmc_usd.methods.hmc.recorded_checksums`, which the batch client
calls); :mod:`.checkpoint` loads and verifies the weights.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

from .._checksum import file_sha256 as sha256  # noqa: F401  (the weights' checksum: a file's)

#: The shipped default model (weights/hmc_default.pt).
DEFAULT_NAME = "hmc_default"
#: The shipped fine-tuned heads — skinning and joint heads used beside the default model's pose
#: networks (:func:`hmc_usd.model.checkpoint.load_head`) — by kind: file stem in weights/.
#: ``builds``: builds of pieces (``configs/hmc_mix.json``); ``rest``: the joint points that re-pose
#: a character delivered in a rest the default heads cannot read (``configs/hmc_rest.json``).
HEADS = {"builds": "hmc_builds", "rest": "hmc_rest"}


def default_paths() -> tuple[Path, Path]:
    """(weights, record) of the shipped default model inside the installed package."""
    d = Path(str(resources.files("hmc_usd.model"))) / "weights"
    return d / f"{DEFAULT_NAME}.pt", d / f"{DEFAULT_NAME}.json"


def head_paths(kind: str) -> tuple[Path, Path]:
    """(weights, record) of the shipped head ``kind`` (a key of :data:`HEADS`), beside the default model."""
    if kind not in HEADS:
        raise ValueError(f"unknown head {kind!r}; known: {', '.join(HEADS)}")
    d = default_paths()[0].parent
    return d / f"{HEADS[kind]}.pt", d / f"{HEADS[kind]}.json"


def default_sha256() -> str:
    """The shipped default weights' recorded SHA-256 (empty when they are not installed)."""
    record = default_paths()[1]
    return json.loads(record.read_text())["sha256"] if record.is_file() else ""


def head_sha256(kind: str) -> str:
    """The shipped head ``kind``'s recorded SHA-256 (empty when it is not installed)."""
    weights, record = head_paths(kind)
    return json.loads(record.read_text())["sha256"] if weights.is_file() and record.is_file() else ""


def refinement_path(heads: str = "default") -> Path:
    """The shipped joint refinement of the ``heads`` ("default" or "builds") of the default model
    (:mod:`hmc_usd.model.joint_refinement`), beside it."""
    if heads not in ("default", "builds"):
        raise ValueError(f"heads must be 'default' or 'builds', got {heads!r}")
    stem = "joint_refinement" if heads == "default" else "joint_refinement_builds"
    return default_paths()[0].parent / f"{stem}.npz"


def refinement_sha256(heads: str = "default") -> str:
    """The SHA-256 of a shipped joint refinement (empty when it is not installed)."""
    path = refinement_path(heads)
    return sha256(path) if path.is_file() else ""
