"""The shipped weights' files and recorded checksums, without torch.

``hmc_usd/model/weights/`` holds the default model (``hmc_default.pt`` and its record
``hmc_default.json``) and the builds head (``hmc_builds.pt`` / ``hmc_builds.json``); each
record's ``sha256`` is its file's.  Importing this module costs no torch import, so the batch
client (:mod:`hmc_usd.batching`) and the provenance (:mod:`hmc_usd.api`) read them here;
:mod:`.checkpoint` loads and verifies the weights.
"""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from pathlib import Path

#: The shipped default model (weights/hmc_default.pt).
DEFAULT_NAME = "hmc_default"
#: The shipped skinning and joint heads for builds of pieces (weights/hmc_builds.pt).
BUILDS_NAME = "hmc_builds"


def sha256(path) -> str:
    """Hex SHA-256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def default_paths() -> tuple[Path, Path]:
    """(weights, record) of the shipped default model inside the installed package."""
    d = Path(str(resources.files("hmc_usd.model"))) / "weights"
    return d / f"{DEFAULT_NAME}.pt", d / f"{DEFAULT_NAME}.json"


def builds_paths() -> tuple[Path, Path]:
    """(weights, record) of the shipped builds head, beside the default model."""
    d = default_paths()[0].parent
    return d / f"{BUILDS_NAME}.pt", d / f"{BUILDS_NAME}.json"


def default_sha256() -> str:
    """The shipped default weights' recorded SHA-256 (empty when they are not installed)."""
    record = default_paths()[1]
    return json.loads(record.read_text())["sha256"] if record.is_file() else ""


def builds_sha256() -> str:
    """The shipped builds head's recorded SHA-256 (empty when it is not installed)."""
    weights, record = builds_paths()
    return json.loads(record.read_text())["sha256"] if weights.is_file() and record.is_file() else ""
