"""Checkpoints: save, verify and load HMC weights (torch only).

A checkpoint is a ``torch.save`` dict of plain tensors and Python values, so it
loads with ``torch.load(weights_only=True)`` (no pickled code runs)::

    {"format": "hmc-usd/1", "config": HMCConfig.to_dict(), "state_dict": {...},
     "meta": {"working_vertices": ..., "ratio": ..., "eps": ..., "step": ..., ...},
     "content_sha256": "..."}

``content_sha256`` (written by :func:`save_checkpoint`, so by every ``hmc-usd
train`` run) is the SHA-256 of the config and the tensors (:func:`content_digest`:
each tensor's name, dtype, shape and bytes, in key order); :func:`read_checkpoint`
recomputes it and refuses a checkpoint whose content differs (a flipped bit in a
tensor loads fine otherwise).  Checkpoints written before it existed carry none
and are only checked structurally.  Any malformed checkpoint (not loadable, wrong
format, missing or bad config, missing or extra keys, wrong shapes, NaN/inf
tensors) is a :class:`~hmc_usd.errors.BadInputError` naming the file.

The shipped default lives in ``hmc_usd/model/weights/`` as ``hmc_default.pt``
with ``hmc_default.json`` recording its SHA-256; :func:`load_default` refuses
a file whose checksum differs (tampered or truncated).  :func:`load_model`
returns the file's own SHA-256 as ``meta["sha256"]`` (the layers' provenance).
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import warnings
from pathlib import Path

import torch

from ..atomic_io import write_atomically
from ..errors import BadInputError, HmcError
from .hmc import HMC, HMCConfig, weightless_fields
# the shipped weights' files and checksums (torch-free, so that the batch client need not import torch)
from .records import (  # noqa: F401
    DEFAULT_NAME, HEADS, default_paths, default_sha256, head_paths, head_sha256, sha256,
)

FORMAT = "hmc-usd/1"


def content_digest(config: dict, state_dict: dict) -> str:
    """Hex SHA-256 of a checkpoint's config (canonical JSON) and tensors.

    Each tensor contributes its key, dtype, shape and little-endian bytes, in
    sorted key order, so the digest does not depend on how the file was written.

    Raises ValueError when a value of ``state_dict`` is not a tensor.
    """
    h = hashlib.sha256()
    h.update(json.dumps(config, sort_keys=True, default=str).encode())
    for key in sorted(state_dict):
        t = state_dict[key]
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"state_dict entry {key!r} is a {type(t).__name__}, not a tensor")
        t = t.detach().cpu().contiguous()
        h.update(f"\0{key}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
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
    payload["content_sha256"] = content_digest(payload["config"], payload["state_dict"])
    # Through a buffer: torch names the archive records after the file, so saving
    # to the random temporary name would make the bytes (and checksum) differ per save.
    buf = io.BytesIO()
    torch.save(payload, buf)
    write_atomically(path, lambda tmp: Path(tmp).write_bytes(buf.getvalue()))
    return sha256(path)


def read_checkpoint(path, expected_sha256: str | None = None) -> dict:
    """Load a checkpoint dict safely (``weights_only=True``) and verify it.

    Checks the file's SHA-256 when ``expected_sha256`` is given (the shipped
    weights: a mismatch is :class:`HmcError`, our installation is broken), then
    the payload: format, a config dict, a state dict of finite tensors, and the
    ``content_sha256`` digest when the checkpoint carries one.

    Raises
    ------
    BadInputError
        ``<file>: <problem>`` for anything malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise BadInputError(f"{path}: checkpoint not found")
    if expected_sha256 is not None:
        got = sha256(path)
        if got != expected_sha256:
            raise HmcError(f"{path}: checksum mismatch (expected {expected_sha256[:12]}…, got {got[:12]}…); "
                           "the weights are corrupt or were modified")
    try:
        with warnings.catch_warnings():  # torch warns (2 lines) about a pickle protocol it will then refuse
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a bad file
        raise BadInputError(f"{path}: not a loadable hmc-usd checkpoint ({_load_reason(exc)})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise BadInputError(f"{path}: not an hmc-usd checkpoint (format {payload.get('format') if isinstance(payload, dict) else None!r})")
    config, state = payload.get("config"), payload.get("state_dict")
    if not isinstance(config, dict):
        raise BadInputError(f"{path}: checkpoint has {'no' if config is None else 'a malformed'} model config")
    if not isinstance(state, dict) or not state:
        raise BadInputError(f"{path}: checkpoint has {'no' if state is None else 'a malformed'} state_dict")
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise BadInputError(f"{path}: state_dict entry {key!r} is not a tensor")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise BadInputError(f"{path}: tensor {key!r} contains NaN or inf")
    stored = payload.get("content_sha256")
    if stored is not None:
        if content_digest(config, state) != stored:
            raise BadInputError(f"{path}: checkpoint content does not match its recorded SHA-256 "
                                "(the weights are corrupt or were modified)")
    if not isinstance(payload.get("meta", {}), dict):
        raise BadInputError(f"{path}: checkpoint meta is not a dict")
    return payload


def _load_reason(exc) -> str:
    """torch.load's failure in a few words: its multi-paragraph ``weights_only`` text folded to one clause."""
    text = " ".join(str(exc).split())
    m = re.search(r"Unsupported global: GLOBAL (\S+)", text) or re.search(r"unsupported GLOBAL (\S+)", text)
    if m:
        return f"it holds pickled objects, which are never run: {m.group(1).rstrip('.,')}"
    m = re.search(r"WeightsUnpickler error: (.+?)\.?(?= Check the documentation|\. |$)", text)
    if m:
        return f"unreadable pickle data: {m.group(1)}"
    first = text.split(". ")[0][:200]
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


def load_model(path, expected_sha256: str | None = None, overrides: dict | None = None) -> tuple[HMC, dict]:
    """Build the model stored in ``path`` in eval mode; returns ``(model, meta)``.

    overrides : config fields to change before building: the weightless ones
        (:func:`~hmc_usd.model.hmc.weightless_fields`), e.g. ``translation`` / ``root_travel``.

    ``meta["sha256"]`` is the file's own SHA-256, ``meta["file"]`` its path; a
    file that is not the shipped default never keeps the default's name.

    Raises
    ------
    BadInputError
        A malformed checkpoint (:func:`read_checkpoint`), a config that is not an
        HMC config, weights that do not fit it (missing, unexpected or wrongly shaped).
    ValueError
        An override of a field the weights depend on, or an override whose value cannot build the
        model (the message names the setting, not the file).
    """
    payload = read_checkpoint(path, expected_sha256)
    stored = payload["config"]
    try:
        base = HMCConfig.from_dict(stored).to_dict()
    except (TypeError, ValueError) as exc:
        raise BadInputError(f"{path}: bad model config in the checkpoint ({exc})") from None
    config = HMCConfig.from_dict({**stored, **(overrides or {})})
    mine = config.to_dict()
    fixed = [k for k in (overrides or {}) if k not in weightless_fields(stored) and mine[k] != base[k]]
    if fixed:
        raise ValueError(f"{path}: {', '.join(fixed)} cannot be changed, the stored weights depend on it")
    try:
        model = HMC(config)
    except Exception as exc:  # a config whose values cannot build the network
        if overrides:
            try:  # the stored config alone builds: the override's value is what is wrong, not the file
                HMC(HMCConfig.from_dict(stored))
            except Exception:
                pass
            else:
                given = ", ".join(f"{k}={v!r}" for k, v in overrides.items() if mine[k] != base.get(k))
                raise ValueError(f"{given or 'the settings given'}: {exc}") from None
        raise BadInputError(f"{path}: bad model config in the checkpoint ({type(exc).__name__}: {exc})") from None
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise BadInputError(f"{path}: weights do not fit the model config ({_state_problem(exc)})") from None
    model.eval()
    meta = dict(payload.get("meta", {}))
    meta["sha256"] = expected_sha256 or sha256(path)
    meta["file"] = str(path)
    if expected_sha256 is None and meta.get("name", DEFAULT_NAME) == DEFAULT_NAME:
        meta["name"] = Path(path).name
    return model, meta


def _state_problem(exc) -> str:
    """load_state_dict's error in one line: the first missing / unexpected / mismatched key."""
    text = str(exc)
    for label, pattern in (("missing key", r'Missing key\(s\) in state_dict: "?([^",\s]+)'),
                           ("unexpected key", r'Unexpected key\(s\) in state_dict: "?([^",\s]+)'),
                           ("size mismatch for", r"size mismatch for ([^:]+): copying a param with shape "
                                                 r"torch\.Size\((\[[^\]]*\])\) from checkpoint, the shape in current model is torch\.Size\((\[[^\]]*\])\)")):
        m = re.search(pattern, text)
        if m:
            if len(m.groups()) == 3:
                return f"{label} {m.group(1)}: {m.group(2)} in the file, {m.group(3)} expected"
            return f"{label} {m.group(1)}"
    return " ".join(text.split())[:200]


def load_default(overrides: dict | None = None) -> tuple[HMC, dict]:
    """The shipped default model, checked against its recorded checksum (``overrides``: see load_model)."""
    weights, record = default_paths()
    if not (weights.is_file() and record.is_file()):
        raise HmcError(f"{weights}: the default HMC weights are not installed")
    info = json.loads(record.read_text())
    return load_model(weights, expected_sha256=info["sha256"], overrides=overrides)


#: Sub-networks of every layer that a fine-tuned head (:data:`HEADS`) replaces; the others must equal the model's.
HEAD_PARTS = ("skin", "joint_head")


def load_head(model: HMC, kind: str) -> tuple[HMC, dict] | None:
    """``model`` with the shipped head ``kind`` (a key of :data:`HEADS`): its ``skin`` and
    ``joint_head`` sub-networks fine-tuned from the shipped weights (``builds``: on rigid
    multi-piece characters, ``configs/hmc_mix.json``; ``rest``: on characters delivered in random
    rest poses, ``configs/hmc_rest.json``), the pose encoders and decoders left as they are.
    Returns ``(model copy, meta)``, or None when the head is not installed or was trained from
    other weights than ``model``'s (its other tensors differ).

    The copy shares ``model.config``, so settings changed on one hold for both.
    """
    import copy

    import torch

    weights, digest = head_paths(kind)[0], head_sha256(kind)
    if not digest:
        return None
    payload = read_checkpoint(weights, expected_sha256=digest)
    state, mine = payload["state_dict"], model.state_dict()
    if set(state) != set(mine):
        return None
    for key, value in state.items():
        part = key.split(".")[2] if key.startswith("layers.") else None
        if part not in HEAD_PARTS and not torch.equal(value, mine[key]):
            return None
    head = copy.deepcopy(model)
    head.load_state_dict({k: v for k, v in state.items() if k.startswith("layers.") and k.split(".")[2] in HEAD_PARTS},
                         strict=False)
    head.config = model.config
    head.eval()
    meta = dict(payload.get("meta", {}))
    meta["sha256"] = digest
    meta["file"] = str(weights)
    return head, meta
