"""Opening stages, the canonical frame and frame selection.

The *canonical frame* (see :mod:`hmc_usd.structures`) is the stage's world
space converted to Y-up and metres.  Every reader multiplies USD world-space
points by :func:`canonical_matrix` so later stages never look at
``metersPerUnit`` or ``upAxis`` again.

Gf matrices are row-vector (``p' = p @ M``); everything returned here is
column-vector (``p' = M[:3, :3] @ p + M[:3, 3]``): :mod:`hmc_usd.usd.gf` converts.
"""

from __future__ import annotations

import os
import re
from typing import NamedTuple

import numpy as np

from ..errors import BadInputError, bad_input

#: UsdGeom's fallback when ``metersPerUnit`` is not authored (centimetres).
DEFAULT_METERS_PER_UNIT = 0.01

# Z-up → Y-up: rotate −90° about X, i.e. (x, y, z) → (x, z, −y).
_Z_TO_Y = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


#: ``Tf.ErrorException`` text: one ``Error in '…' at line N in file F : 'commentary'`` per error.
_TF_COMMENTARY = re.compile(r"in file \S+ : '(.*?)'\s*(?=\n\s*Error in |\Z)", re.S)


def tf_reasons(text: str) -> list:
    """The commentaries of a ``Tf.ErrorException``'s text, without USD's generic
    "Failed to open layer" wrapper (the first is the real reason: syntax error at
    line N, corrupt crate, …)."""
    found = [" ".join(m.group(1).split()) for m in _TF_COMMENTARY.finditer(str(text))]
    if not found and str(text).strip():
        found = [str(text).strip().splitlines()[-1].strip()]
    real = [r for r in found if not r.startswith("Failed to open layer")]
    return real or found


def _short(reason: str, path: str) -> str:
    """A USD reason without the file's own path (the message names it already)."""
    for prefix in (os.path.abspath(path) + ":", path + ":"):
        if reason.startswith(prefix):
            return "line " + reason[len(prefix):].lstrip()
    return reason


def open_stage(path, allow_missing_layers: bool = False):
    """Open a USD stage for reading.

    Parameters
    ----------
    path : str or os.PathLike
        ``.usd``, ``.usda``, ``.usdc`` or ``.usdz`` file.
    allow_missing_layers : bool
        Go on when a sublayer, reference or payload of the stage cannot be
        loaded (by default that is bad input: the composed stage would silently
        lack what the layer holds).

    Returns
    -------
    Usd.Stage

    Raises
    ------
    BadInputError
        One line naming the file when it is missing, unreadable or not USD (with
        USD's own reason: syntax error at line N, corrupt crate file), or when one
        of its layers fails to load (:func:`check_layers`).  USD's diagnostics are
        captured, never printed.
    """
    from pxr import Sdf, Tf, Usd

    from . import schema

    schema.register()  # must precede the first stage opened in the process
    path = os.fspath(path)
    if not os.path.exists(path):
        raise bad_input("file not found", path)
    if os.path.isdir(path):
        raise bad_input("is a directory, not a USD file", path)
    if not os.access(path, os.R_OK):
        raise bad_input("file is not readable", path)
    if not Sdf.FileFormat.FindByExtension(os.path.splitext(path)[1].lstrip(".") or "none"):
        raise bad_input("not a USD file (unknown extension)", path)
    check_composed_files(path)
    with Tf.DiagnosticTrap() as trap:
        try:
            stage = Usd.Stage.Open(path)
        except Tf.ErrorException as exc:
            reasons = tf_reasons(str(exc))
            trap.Clear()
            detail = _short(reasons[0], path) if reasons else "parse error"
            raise bad_input(f"cannot open as USD: {detail}", path) from None
        notes = [d.commentary for d in list(trap.GetErrors()) + list(trap.GetWarnings())]
        trap.Clear()
    if stage is None:
        raise bad_input("cannot open as USD" + (f": {notes[0]}" if notes else ""), path)
    check_layers(stage, path, allow_missing_layers)
    return stage


def check_composed_files(path, label=None) -> None:
    """Refuse a file that is, or composes (sublayers, references, payloads, at any depth), a FIFO,
    socket or device, before USD opens the stage: its open of such a layer would block forever.

    Each layer is opened alone (``Sdf.Layer.FindOrOpen``, kept in USD's registry for the stage to
    reuse) and its dependencies are looked at on disk; what is missing or unreadable is left to
    the stage's own one-line errors.
    """
    import stat

    from pxr import Sdf, Tf

    label = label or os.fspath(path)

    def regular(p) -> bool:
        try:
            return stat.S_ISREG(os.stat(p).st_mode)
        except (OSError, ValueError):  # missing, or not a file path (a resolver's asset): USD says
            return True

    if not regular(path):
        raise bad_input("is not a regular file (a FIFO, socket or device)", label)
    seen, todo = set(), [os.path.abspath(path)]
    while todo:
        layer_path = todo.pop()
        if layer_path in seen:
            continue
        seen.add(layer_path)
        try:
            layer = Sdf.Layer.FindOrOpen(layer_path)
        except Tf.ErrorException:
            layer = None
        if layer is None:
            continue
        for dep in layer.GetCompositionAssetDependencies():
            dep_path = layer.ComputeAbsolutePath(dep)
            if not regular(dep_path):
                raise bad_input(f"composes {dep} ({dep_path}), which is not a regular file (a FIFO, socket "
                                "or device)", label)
            todo.append(dep_path)


def check_layers(stage, label=None, allow_missing: bool = False) -> list:
    """Refuse a stage whose sublayers, references or payloads failed to load.

    Returns the composition errors' texts (empty when every layer loaded); with
    ``allow_missing`` they are returned instead of raised.

    Raises
    ------
    BadInputError
        ``file: could not load sublayer @x.usda@ …; pass --allow-missing-layers …``
        naming the first failure and how many others there are.
    """
    errors = [" ".join(str(e).split()) for e in stage.GetCompositionErrors()]
    if errors and not allow_missing:
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        first = errors[0].rstrip(".").replace("Could not", "could not")
        raise bad_input(f"{first}{more}; pass --allow-missing-layers to go on without it",
                        label or stage_label(stage))
    return errors


def stage_label(stage, input_path=None) -> str:
    """The input's file for error messages: ``input_path`` when given, else the root layer's
    file path (for a result layer composed over its input, :func:`open_result_over_input`, the
    result layer's), or its identifier."""
    layer = stage.GetRootLayer()
    composed = dict(layer.customLayerData or {}).get(_COMPOSED_KEY) if layer.anonymous else None
    return str(input_path or layer.realPath or composed or layer.identifier)


#: customLayerData key of the in-memory root layer of :func:`open_result_over_input` (the result layer's path).
_COMPOSED_KEY = "hmcUsdComposedFrom"
#: Stage metadata a composed result copies from the result layer (which copied it from its input).
_STAGE_METADATA = ("timeCodesPerSecond", "framesPerSecond", "startTimeCode", "endTimeCode", "upAxis",
                   "metersPerUnit", "defaultPrim")


class MissingInputError(BadInputError):
    """A result layer's recorded input is not where the layer says it is."""


def recorded_input(path):
    """The input stage a result layer written by ``hmc-usd retarget`` records, as a path; None for
    any other layer (a shot, an input stage: nothing recorded).

    The record is ``customLayerData["hmcUsd"]``: ``inputPath`` (relative to the layer's folder, or
    absolute with ``--absolute-paths``), or for layers written before it, ``input`` (the input's
    file name, looked for next to the layer).  Nothing is opened but the layer itself.
    """
    from pathlib import Path

    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(os.fspath(path))
    record = dict(layer.customLayerData or {}).get("hmcUsd") if layer is not None else None
    if not isinstance(record, dict) or record.get("output") not in ("points", "rig"):
        return None
    ref = record.get("inputPath") or record.get("input")
    if not ref:
        return None
    ref = Path(str(ref))
    return Path(os.path.normpath(ref if ref.is_absolute() else Path(os.path.dirname(os.path.abspath(path))) / ref))


def open_result_over_input(path, allow_missing_layers: bool = False):
    """Open a result layer (points or rig) composed over the input it records, as its shot layer would be.

    A result layer holds only ``over`` s of the input's prims: opened alone it has no meshes.
    Composed in memory (an anonymous root layer sublayering ``[result, input]`` with the
    result's stage metadata), it is the retargeted stage; ``stage_label`` of it is ``path``.

    Returns ``(stage, input_path)``: ``input_path`` the input it was composed over, or None for a
    layer that records none (any other stage, opened as :func:`open_stage` does).

    Raises
    ------
    MissingInputError
        (a BadInputError) when the recorded input is not there, naming both and what to do.
    BadInputError
        As :func:`open_stage`, for either file.
    """
    from pxr import Sdf, Usd

    stage = open_stage(path, allow_missing_layers=allow_missing_layers)
    source = recorded_input(path)
    if source is None:
        return stage, None
    if not source.is_file():
        raise MissingInputError(
            f"{path}: a result layer (overs of its input's prims, no meshes of its own) whose recorded input "
            f"{source} is missing; put the input back there, or open a shot layer over it "
            f"(hmc-usd retarget --shot SHOT.usda)")
    open_stage(source, allow_missing_layers=allow_missing_layers)  # its own errors, named by its file
    result = stage.GetRootLayer()
    root = Sdf.Layer.CreateAnonymous(".usda")
    root.subLayerPaths = [result.realPath, os.path.abspath(source)]
    for key in _STAGE_METADATA:
        if result.pseudoRoot.HasInfo(key):
            root.pseudoRoot.SetInfo(key, result.pseudoRoot.GetInfo(key))
    root.customLayerData = {_COMPOSED_KEY: os.fspath(path)}
    composed = Usd.Stage.Open(root)
    check_layers(composed, os.fspath(path), allow_missing_layers)
    return composed, str(source)


def meters_per_unit(stage) -> float:
    """``metersPerUnit`` of the root layer (0.01 when unauthored, as UsdGeom defines)."""
    from pxr import UsdGeom

    if not stage.HasAuthoredMetadata(UsdGeom.Tokens.metersPerUnit):
        return DEFAULT_METERS_PER_UNIT
    return float(UsdGeom.GetStageMetersPerUnit(stage))


def up_axis(stage) -> str:
    """``"Y"`` or ``"Z"`` (UsdGeom's fallback when unauthored)."""
    from pxr import UsdGeom

    return str(UsdGeom.GetStageUpAxis(stage))


def canonical_matrix(stage) -> np.ndarray:
    """Stage world → canonical frame (Y-up, metres).

    Returns
    -------
    (4, 4) float64
        Column-vector transform ``R_up · s`` with ``s = metersPerUnit`` and
        ``R_up`` the −90° rotation about X for Z-up stages (identity for Y-up).
    """
    m = np.eye(4)
    m[:3, :3] *= meters_per_unit(stage)
    if up_axis(stage) == "Z":
        m = _Z_TO_Y @ m
    return m


def rest_time(stage):
    """The time code rest poses are read at: the stage's start time code when a
    range is authored, else ``Usd.TimeCode.Default()``."""
    from pxr import Usd

    if stage.HasAuthoredTimeCodeRange():
        return Usd.TimeCode(stage.GetStartTimeCode())
    return Usd.TimeCode.Default()


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
#: ``A``, ``A:B`` or ``A:B:STEP`` (hmc-usd's older spelling; whitespace allowed around the numbers).
_FRAMES_RE = re.compile(rf"^\s*({_NUM})\s*(?::\s*({_NUM})\s*(?::\s*({_NUM})\s*)?)?$")
#: ``A:BxSTEP``: USD's frame spec with a stride (``UsdUtils.TimeCodeRange``, as in usdrecord ``--frames``).
_USD_STRIDE_RE = re.compile(rf"^\s*({_NUM})\s*:\s*({_NUM})\s*x\s*({_NUM})\s*$")

#: The ``--frames`` syntax, for help texts and messages.
FRAMES_SYNTAX = "A, A:B, A:BxSTEP (USD frame spec) or A:B:STEP"


class FrameRange(NamedTuple):
    """A parsed ``--frames`` range: ``start`` to ``end`` inclusive, every ``step``.

    ``stepped`` says whether the spec gave the step (``A:BxSTEP`` / ``A:B:STEP``)
    rather than the default 1 (``hmc-usd preview`` spreads ``--count`` frames over a bare ``A:B``).
    """

    start: float
    end: float
    step: float
    stepped: bool


def parse_frame_range(spec: str) -> FrameRange:
    """Parse a ``--frames`` time range: USD's frame-spec syntax or hmc-usd's older ``A:B:STEP``.

    * ``10``: one time code;
    * ``1:5``: 1 to 5, end included, step 1 (1 2 3 4 5);
    * ``1:10x2``: USD's stride ``x`` (1 3 5 7 9); ``0:1x0.25`` steps between frames;
    * ``1:10:2``: hmc-usd's older spelling of ``1:10x2``, still accepted.

    The grammar is USD's (``UsdUtils.TimeCodeRange.CreateFromFrameSpec``, whose time codes
    :func:`frame_list` reproduces), checked here by pattern: USD crashes on some malformed
    specs, e.g. ``"1:"``.  Ranges run forward: USD's reversed ``101:1`` (stride -1) is
    refused, since the time samples a range reads have no order.

    Raises
    ------
    BadInputError
        Malformed text (naming it), a non-finite number, ``B < A`` or ``STEP <= 0``.
    """
    text = str(spec)
    m = _USD_STRIDE_RE.match(text) or _FRAMES_RE.match(text)
    if not m:
        raise bad_input(f"--frames must be {FRAMES_SYNTAX} (time codes, end included), got {spec!r}")
    start = float(m.group(1))
    end = float(m.group(2)) if m.group(2) is not None else start
    step = float(m.group(3)) if m.group(3) is not None else 1.0
    if not np.isfinite([start, end, step]).all():
        raise bad_input(f"--frames must be finite time codes, got {spec!r}")
    if end < start:
        raise bad_input(f"--frames end {end:g} is before start {start:g} in {spec!r} "
                        f"(ranges run forward: {end:g}:{start:g})")
    if step <= 0:
        raise bad_input(f"--frames step must be > 0, got {step:g} in {spec!r}")
    return FrameRange(start, end, step, m.group(3) is not None)


def parse_frames(spec: str) -> tuple[float, float, float]:
    """Parse a ``--frames`` range (:func:`parse_frame_range`) into ``(start, end, step)``, end included."""
    r = parse_frame_range(spec)
    return r.start, r.end, r.step


def frame_list(spec: str) -> np.ndarray:
    """The time codes of a ``--frames`` range, ``(T,) float64`` increasing: ``"1:10x3"`` → 1, 4, 7, 10."""
    return _arange_inclusive(*parse_frames(spec))


def _arange_inclusive(start: float, end: float, step: float) -> np.ndarray:
    n = int(np.floor((end - start) / step + 1e-9)) + 1
    return start + step * np.arange(max(n, 1), dtype=np.float64)


def frame_times(stage, available_times, frames=None) -> np.ndarray:
    """Choose the USD time codes to read.

    Parameters
    ----------
    stage : Usd.Stage
    available_times : (N,) float
        Time samples of the animation (joint transforms, blend-shape weights,
        points, xforms).  Empty means "static".
    frames : str or (start, end[, step]) or None
        User selection (``--frames``; step 1 when omitted).  ``None`` → the stage's authored
        ``startTimeCode..endTimeCode`` at step 1, clamped to the animation's
        sample range (if they do not overlap, the animation's range); without an
        authored stage range, the animation's range.

    Returns
    -------
    times : (T,) float64, T >= 1, increasing.

    Raises
    ------
    BadInputError
        When the selection starts or ends outside both the stage range and
        the animation's sample range (nothing there to read).
    """
    avail = np.unique(np.asarray(available_times, dtype=np.float64).ravel())
    has_range = stage.HasAuthoredTimeCodeRange()
    s_lo, s_hi = float(stage.GetStartTimeCode()), float(stage.GetEndTimeCode())
    if frames is None:
        if avail.size == 0:
            return np.array([s_lo if has_range else 0.0])
        a_lo, a_hi = float(avail[0]), float(avail[-1])
        lo, hi = (max(s_lo, a_lo), min(s_hi, a_hi)) if has_range else (a_lo, a_hi)
        if lo > hi:  # stage range and animation do not overlap: trust the animation
            lo, hi = a_lo, a_hi
        return _arange_inclusive(lo, hi, 1.0)

    if isinstance(frames, str):
        start, end, step = parse_frames(frames)
    else:
        try:
            values = [float(x) for x in frames]
        except (TypeError, ValueError):
            values = []
        if len(values) not in (2, 3):
            raise bad_input(f"frames must be (start, end) or (start, end, step), got {frames!r}")
        start, end, step = values if len(values) == 3 else (*values, 1.0)
    if not all(np.isfinite([start, end, step])):
        raise bad_input(f"frames must be finite numbers, got {frames!r}")
    if end < start or step <= 0:
        raise bad_input(f"frames must satisfy start <= end and step > 0, got {start:g}:{end:g}:{step:g}")
    lows, highs = [], []
    if has_range:
        lows.append(s_lo)
        highs.append(s_hi)
    if avail.size:
        lows.append(float(avail[0]))
        highs.append(float(avail[-1]))
    if lows:
        lo, hi = min(lows), max(highs)
        eps = 1e-6 * max(1.0, abs(lo), abs(hi))
        if start < lo - eps or end > hi + eps:
            raise bad_input(
                f"frames {start:g}:{end:g} outside the stage/animation range {lo:g}:{hi:g}",
                stage_label(stage),
            )
    return _arange_inclusive(start, end, step)
