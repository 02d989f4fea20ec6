"""Python API: retarget a stage's animation onto an unrigged target.

>>> import hmc_usd
>>> from pxr import Usd
>>> stage = Usd.Stage.Open("shot.usda")
>>> result = hmc_usd.retarget(stage, target="/World/Char")
>>> result.points.shape            # (T, V, 3), canonical frame (Y-up, metres)
>>> result.write("shot.hmc.usdc", rig=True, shot_path="shot_retargeted.usda")

Import :mod:`hmc_usd` before opening the first stage so its USD schema is
registered (see the package docstring).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import BadInputError, HmcError
from .structures import MethodOutput, SourceAnimation, TargetCharacter


@dataclass
class Result:
    """A retargeted animation, ready to write as a USD layer.

    Attributes
    ----------
    points : (T, V, 3) float64
        Target vertices per frame, canonical frame (stage world, Y-up, metres).
    part_weights : (V, P) float32
        Predicted part skinning of the target, rows sum to 1.
    part_transforms : (T, P, 4, 4) float64
        Rest → posed transform of each part per frame (column-vector, canonical frame).
    times : (T,) float64
        USD time codes of the frames.
    target, source : TargetCharacter, SourceAnimation
    method : str
    provenance : dict
        Recorded into the layer's ``customLayerData``.
    timings : dict
        Seconds spent per stage of the flow (read, method, write).
    """

    points: np.ndarray
    part_weights: np.ndarray
    part_transforms: np.ndarray
    times: np.ndarray
    target: TargetCharacter
    source: SourceAnimation
    method: str
    provenance: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    stage: object = None
    input_path: str | None = None

    def write(self, path, *, rig: bool = False, top_k: int = 4, shot_path=None, rig_path=None,
              shot_rig_path=None) -> dict:
        """Write the result as a new layer of ``over``s (``.usdc`` or ``.usda``).

        Parameters
        ----------
        path : str or Path
            The result layer; written atomically.
        rig : bool
            Also write the result as a UsdSkel rig in its own layer (``rig_path``,
            default ``<stem>.rig<ext>``).  A separate layer, not a variant set: the
            input is sublayered, so its local opinions (rest ``points``, the root's
            ``Xform`` type) would beat any variant's.
        top_k : int
            Part influences kept per vertex in the primvars and the rig.
        shot_path : str or Path, optional
            Also write a shot layer sublayering ``[result, input]`` (and, with ``rig``,
            ``shot_rig_path``, default ``<shot stem>.rig<ext>``, sublayering ``[rig, input]``).

        Returns
        -------
        dict with the written paths and a summary.
        """
        from .usd.write import write_result

        t0 = time.perf_counter()
        out = write_result(
            str(path),
            self.stage,
            self.target,
            MethodOutput(self.points, self.part_weights, self.part_transforms),
            self.times,
            source_prim=self.source.prim_path,
            provenance=self.provenance,
            rig=rig,
            top_k=top_k,
            shot_path=str(shot_path) if shot_path else None,
            input_path=self.input_path,
            rig_path=str(rig_path) if rig_path else None,
            shot_rig_path=str(shot_rig_path) if shot_rig_path else None,
        )
        self.timings["write"] = time.perf_counter() - t0
        return out


def retarget(
    stage,
    target: str,
    source: str | None = None,
    frames=None,
    method: str | None = None,
    method_options: dict | None = None,
    progress=None,
) -> Result:
    """Retarget the source character's animation onto the unrigged ``target``.

    Parameters
    ----------
    stage : Usd.Stage or str or Path
        The stage holding both characters (a path is opened read-only).
    target : str
        Prim path; every Mesh under it is merged into one target character.
    source : str, optional
        SkelRoot or point-cache prim; discovered when there is exactly one.
    frames : str or (start, end[, step]), optional
        Time codes to retarget, inclusive; default: the stage's range.
    method : str, optional
        ``"hmc"``, ``"nn-transfer"``, ``"rest-pose"``; default :data:`hmc_usd.methods.DEFAULT_METHOD`.
    method_options : dict, optional
        Keyword arguments of the method's constructor.
    progress : callable(done, total), optional
        Called as frames complete.

    Returns
    -------
    Result
    """
    from .methods import get_method
    from .usd.read_source import read_source
    from .usd.read_target import read_target
    from .usd.stage import open_stage, parse_frames

    timings = {}
    t0 = time.perf_counter()
    input_path = None
    if isinstance(stage, (str, Path)):
        input_path = str(stage)
        stage = open_stage(input_path)
    else:
        layer = stage.GetRootLayer()
        input_path = layer.realPath or None
    if isinstance(frames, str):
        frames = parse_frames(frames)
    src = read_source(stage, source=source, frames=frames)
    tgt = read_target(stage, target)
    if src.prim_path == tgt.prim_path or tgt.prim_path.startswith(src.prim_path.rstrip("/") + "/"):
        raise BadInputError(f"{input_path}:{target}: target is (inside) the source character {src.prim_path}")
    timings["read"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    m = get_method(method, **(method_options or {}))
    out = m.retarget(src.rest_vertices, src.faces, src.frames, tgt.rest_vertices, tgt.faces, progress=progress)
    timings["method"] = time.perf_counter() - t0
    _check_output(out, len(src.times), len(tgt.rest_vertices), m.name)

    provenance = dict(m.describe())
    provenance.update(out.info or {})
    provenance.update(
        {
            "method": m.name,
            "source": src.prim_path,
            "target": tgt.prim_path,
            "frameRange": [float(src.times[0]), float(src.times[-1])],
            "frameCount": int(len(src.times)),
        }
    )
    if input_path:
        provenance["input"] = Path(input_path).name
    return Result(
        points=out.points,
        part_weights=out.part_weights,
        part_transforms=out.part_transforms,
        times=src.times,
        target=tgt,
        source=src,
        method=m.name,
        provenance=provenance,
        timings=timings,
        stage=stage,
        input_path=input_path,
    )


def _check_output(out: MethodOutput, t_count: int, v_count: int, name: str) -> None:
    """Methods are code too: refuse malformed output instead of writing it."""
    if out.points.shape != (t_count, v_count, 3):
        raise HmcError(f"method {name} returned points {out.points.shape}, expected {(t_count, v_count, 3)}")
    if out.part_weights.ndim != 2 or out.part_weights.shape[0] != v_count:
        raise HmcError(f"method {name} returned part weights {out.part_weights.shape} for {v_count} vertices")
    p = out.part_weights.shape[1]
    if out.part_transforms.shape != (t_count, p, 4, 4):
        raise HmcError(f"method {name} returned part transforms {out.part_transforms.shape}, expected {(t_count, p, 4, 4)}")
    if not np.isfinite(out.points).all():
        raise HmcError(f"method {name} produced non-finite points")
