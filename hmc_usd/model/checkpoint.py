"""Checkpoints: save, verify and load HMC weights (torch only).

A checkpoint is a ``torch.save`` dict of plain tensors and Python values, so it
loads with ``torch.load(weights_only=True)`` (no pickled code runs)::

    {"format": "hmc-usd/1", "config": HMCConfig.to_dict(), "state_dict": {...},
     "meta": {"working_vertices": ..., "ratio": ..., "eps": ..., "step": ..., ...}}

The shipped default lives in ``hmc_usd/model/weights/`` as ``hmc_default.pt``
with ``hmc_default.json`` recording its SHA-256; :func:`load_default` refuses
a file whose checksum differs (tampered or truncated).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from importlib import resources
from pathlib import Path

import torch

from ..errors import BadInputError, HmcError
from .hmc import HMC, HMCConfig, weightless_fields

FORMAT = "hmc-usd/1"
DEFAULT_NAME = "hmc_default"


def sha256(path) -> str:
    """Hex SHA-256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_checkpoint(path, model: HMC, meta: dict | None = None, extra: dict | None = None) -> str:
    """Atomically write ``model`` (+ ``meta``, + ``extra`` such as optimizer state) to ``path``; returns its SHA-256."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": dict(meta or {}),
    }
    payload.update(extra or {})
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        # Through a buffer: torch names the archive records after the file, so saving
        # to the random temporary name would make the bytes (and checksum) differ per save.
        buf = io.BytesIO()
        torch.save(payload, buf)
        with open(tmp, "wb") as fh:
            fh.write(buf.getvalue())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a checkpoint is an ordinary file
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return sha256(path)


def read_checkpoint(path, expected_sha256: str | None = None) -> dict:
    """Load a checkpoint dict safely (``weights_only=True``), verifying the checksum when given."""
    path = Path(path)
    if not path.is_file():
        raise BadInputError(f"{path}: checkpoint not found")
    if expected_sha256 is not None:
        got = sha256(path)
        if got != expected_sha256:
            raise HmcError(f"{path}: checksum mismatch (expected {expected_sha256[:12]}…, got {got[:12]}…); "
                           "the weights are corrupt or were modified")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a bad file
        raise BadInputError(f"{path}: not a loadable hmc-usd checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise BadInputError(f"{path}: not an hmc-usd checkpoint (format {payload.get('format') if isinstance(payload, dict) else None!r})")
    return payload


def load_model(path, expected_sha256: str | None = None, overrides: dict | None = None) -> tuple[HMC, dict]:
    """Build the model stored in ``path`` in eval mode; returns ``(model, meta)``.

    overrides : config fields to change before building: the weightless ones
        (:func:`~hmc_usd.model.hmc.weightless_fields`), e.g. ``translation`` / ``root_travel``.
    """
    payload = read_checkpoint(path, expected_sha256)
    stored = payload["config"]
    config = HMCConfig.from_dict({**stored, **(overrides or {})})
    base, mine = HMCConfig.from_dict(stored).to_dict(), config.to_dict()
    fixed = [k for k in (overrides or {}) if k not in weightless_fields(stored) and mine[k] != base[k]]
    if fixed:
        raise ValueError(f"{path}: {', '.join(fixed)} cannot be changed, the stored weights depend on it")
    model = HMC(config)
    model.load_state_dict(payload["state_dict"])
    model.eval()
    meta = dict(payload.get("meta", {}))
    meta["sha256"] = expected_sha256 or sha256(path)
    return model, meta


def default_paths() -> tuple[Path, Path]:
    """(weights, record) of the shipped default model inside the installed package."""
    d = Path(str(resources.files("hmc_usd.model"))) / "weights"
    return d / f"{DEFAULT_NAME}.pt", d / f"{DEFAULT_NAME}.json"


def load_default(overrides: dict | None = None) -> tuple[HMC, dict]:
    """The shipped default model, checked against its recorded checksum (``overrides``: see load_model)."""
    weights, record = default_paths()
    if not (weights.is_file() and record.is_file()):
        raise HmcError(f"{weights}: the default HMC weights are not installed")
    info = json.loads(record.read_text())
    return load_model(weights, expected_sha256=info["sha256"], overrides=overrides)
