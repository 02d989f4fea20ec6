"""Shared test fixtures.

Real characters and motions live outside the repository in ``../shared/data``
(never committed); tests that need them use the ``shared_data`` fixture and
skip cleanly when it is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import hmc_usd  # noqa: F401  (registers the schema before any stage is opened)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("HMC_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path to ../shared/data; skips the test when it is not there."""
    if not (SHARED_DATA / "real").is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA


def real_stages():
    """The rigged real characters (empty when ../shared/data is absent)."""
    real = SHARED_DATA / "real"
    if not real.is_dir():
        return []
    return sorted(p for p in real.glob("*.usda") if not p.stem.endswith("_target"))
