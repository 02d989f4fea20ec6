"""What every layer hmc-usd writes says about itself: the input's stage metadata, the shot
layers' sublayer paths and the provenance recorded in ``customLayerData["hmcUsd"]``.

Used by :func:`hmc_usd.usd.write.write_result`; the recorded input is read back by
:func:`hmc_usd.usd.stage.recorded_input` (``hmc-usd info`` on a result layer alone).
"""

from __future__ import annotations

import datetime as _dt
import os
from pathlib import Path

import numpy as np

#: Key of our entry in the layers' ``customLayerData``.
PROVENANCE_KEY = "hmcUsd"


def _timestamp(provenance: dict) -> str:
    if "date" in provenance:
        return str(provenance["date"])
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    when = (
        _dt.datetime.fromtimestamp(int(epoch), _dt.timezone.utc)
        if epoch
        else _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0)
    )
    return when.strftime("%Y-%m-%dT%H:%M:%SZ")


def _plain(value):
    """Provenance value → something a VtDictionary holds (lists become Vt arrays)."""
    from pxr import Vt

    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple, np.ndarray)):
        items = list(np.asarray(value).ravel()) if isinstance(value, np.ndarray) else list(value)
        if items and all(isinstance(x, (bool, np.bool_)) for x in items):
            return Vt.BoolArray([bool(x) for x in items])
        if items and all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) for x in items):
            return Vt.Int64Array([int(x) for x in items])
        if items and all(isinstance(x, (int, float, np.integer, np.floating)) for x in items):
            return Vt.DoubleArray([float(x) for x in items])
        return Vt.StringArray([str(x) for x in items])
    return str(value)


def _input_metadata(stage, times: np.ndarray) -> dict:
    """Stage metadata copied into every written layer (read from the input's root layer)."""
    from pxr import UsdGeom

    root = stage.GetRootLayer()
    meta = {
        # Always authored: a sublayer whose timeCodesPerSecond differs from the root's is rescaled.
        "timeCodesPerSecond": float(stage.GetTimeCodesPerSecond()),
        "framesPerSecond": float(stage.GetFramesPerSecond()),
        "upAxis": str(UsdGeom.GetStageUpAxis(stage)),
        "metersPerUnit": float(UsdGeom.GetStageMetersPerUnit(stage)),
    }
    if root.HasStartTimeCode() or root.HasEndTimeCode():
        meta["startTimeCode"] = float(root.startTimeCode)
        meta["endTimeCode"] = float(root.endTimeCode)
    else:
        meta["startTimeCode"] = float(times[0])
        meta["endTimeCode"] = float(times[-1])
    meta["defaultPrim"] = root.defaultPrim or ""
    return meta


def _set_layer_metadata(layer, meta: dict, *, default_prim: bool) -> None:
    layer.timeCodesPerSecond = meta["timeCodesPerSecond"]
    layer.framesPerSecond = meta["framesPerSecond"]
    layer.startTimeCode = meta["startTimeCode"]
    layer.endTimeCode = meta["endTimeCode"]
    layer.pseudoRoot.SetInfo("upAxis", meta["upAxis"])
    layer.pseudoRoot.SetInfo("metersPerUnit", meta["metersPerUnit"])
    if default_prim and meta["defaultPrim"]:
        layer.defaultPrim = meta["defaultPrim"]


def layer_ref(path, from_layer, absolute: bool = False) -> str:
    """How the layer ``from_layer`` names the file ``path``: relative to ``from_layer``'s folder
    (default; a folder moved as a whole keeps working), or absolute with ``absolute``; posix either way.

    Lexical absolute paths, not resolve(): USD anchors a relative path to the path the
    layer is opened by, so symlinked directories must not be resolved away.
    """
    p = os.path.abspath(path)
    if absolute:
        return Path(p).as_posix()
    try:
        return Path(os.path.relpath(p, os.path.dirname(os.path.abspath(from_layer)))).as_posix()
    except ValueError:  # different drive (Windows)
        return Path(p).as_posix()


def _shot_layer(layer, shot_path: Path, sublayers: list, meta: dict, absolute: bool = False) -> None:
    """``subLayers = sublayers`` (strongest first), as paths relative to the shot (or absolute), and the metadata."""
    layer.subLayerPaths = [layer_ref(p, shot_path, absolute) for p in sublayers]
    _set_layer_metadata(layer, meta, default_prim=True)


def provenance_record(plan, source_prim: str, provenance: dict) -> dict:
    """``customLayerData["hmcUsd"]`` of the points and rig layers (``output`` added per layer)."""
    from .._version import __version__

    times = plan.times
    info = {
        "version": __version__,
        "sourcePrim": str(source_prim),
        "targetPrim": str(plan.target.prim_path),
        "frameRange": [float(times[0]), float(times[-1])],
        "frameCount": int(len(times)),
        "topK": plan.k,
        "parts": int(plan.weights.shape[1]),
    }
    info.update({str(key): val for key, val in (provenance or {}).items()})
    info["version"] = __version__
    info["date"] = _timestamp(provenance or {})
    info.setdefault("method", "unknown")
    return info
