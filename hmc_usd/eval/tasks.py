"""Evaluation tasks: one retargeting job with its ground truth, scored by PMD.

A :class:`Task` runs a method through the same code path as
``hmc-usd retarget`` (:func:`hmc_usd.api.retarget`: the USD readers, then the
method) and compares the result with a ground truth.  Three kinds, as in the
paper's Table 1:

* ``ret``: S → T against a ground truth for T.
* ``rec``: S → S, the source's own rest mesh as the target; ground truth = S's frames.
* ``cyc``: S → T → S: retarget onto T, then T's result back onto S's rest
  mesh (the second leg calls the same method on the first leg's points, with
  T's rest mesh as the source rest); ground truth = S's frames.

Stages are composed in memory (:func:`compose_stage`) from Sdf sublayers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import HmcError
from .metrics import jitter_ratio, mesh_height, pmd

KINDS = ("ret", "rec", "cyc")


def compose_stage(layers, times_from=None):
    """An in-memory stage whose anonymous root layer sublayers ``layers`` (strongest first).

    Parameters
    ----------
    layers : list of str or Path
        USD files; the first is the strongest.
    times_from : str or Path, optional
        Layer whose time range, ``timeCodesPerSecond``, ``framesPerSecond``,
        ``upAxis`` and ``metersPerUnit`` the root copies (default: the last
        layer, usually the source; without them the root layer's defaults
        would hide the source's range and units).

    Returns
    -------
    Usd.Stage
    """
    from pxr import Sdf, Usd

    from ..usd import schema

    schema.register()
    paths = [str(Path(p).resolve()) for p in layers]
    for p in paths:
        if not Path(p).is_file():
            raise HmcError(f"{p}: evaluation layer not found")
    root = Sdf.Layer.CreateAnonymous(".usda")
    root.subLayerPaths = paths
    ref = Sdf.Layer.FindOrOpen(str(Path(times_from).resolve()) if times_from else paths[-1])
    src, dst = ref.pseudoRoot, root.pseudoRoot
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "framesPerSecond", "upAxis", "metersPerUnit"):
        if src.HasInfo(key):
            dst.SetInfo(key, src.GetInfo(key))
    return Usd.Stage.Open(root)


@dataclass
class Prediction:
    """A method's output on a task.

    Attributes
    ----------
    points : (T, V, 3) float64
        Predicted target vertices, canonical frame (metres).
    times : (T,) float64
        USD time codes.
    target_rest : (V, 3) float64
        The final target's rest mesh (for the height and the figure).
    seconds : float
        Wall time of the retargeting (read + method, both legs for cyc.).
    info : dict
        What the method says it did, per leg (:data:`INFO_KEYS` of its ``info``: a fallback,
        the heads, the joint refinement, how each rest was read); one dict per leg.
    """

    points: np.ndarray
    times: np.ndarray
    target_rest: np.ndarray
    target_faces: np.ndarray
    seconds: float
    info: list = field(default_factory=list)


#: The keys of a method's ``info`` an evaluation record keeps (``method_info``, per leg).
INFO_KEYS = ("fallback", "heads", "jointRefinement", "sourceRest", "targetRest")


def _info(out) -> dict:
    info = getattr(out, "info", None) or {}
    return {k: str(info[k]) for k in INFO_KEYS if k in info}


@dataclass
class Task:
    """One evaluation job.

    Attributes
    ----------
    set : str
        Test set (``real``, ``human``, ``stylized`` or a case directory's set).
    kind : str
        ``ret``, ``rec`` or ``cyc``.
    name : str
        Human-readable, e.g. ``CesiumMan→RiggedFigure``.
    stage : callable() → Usd.Stage
        Builds the (composed) stage holding the source and the target(s).
    source : str or None
        Source prim (None: discovered).
    target : str
        Final target prim (S's rest copy for rec./cyc.).
    via : str or None
        Intermediate target of cyc.
    ground_truth : callable(times (T,), target TargetCharacter) → (T, V, 3)
        Ground-truth target vertices at those time codes, in the target's vertex order.
    frames : optional ``--frames`` selection
    """

    set: str
    kind: str
    name: str
    stage: Callable
    target: str
    ground_truth: Callable
    source: str | None = None
    via: str | None = None
    frames: object = None
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"task kind must be one of {KINDS}, got {self.kind!r}")
        if (self.kind == "cyc") != (self.via is not None):
            raise ValueError(f"{self.name}: cyc. tasks (and only they) need a 'via' target")

    def predict(self, method: str, method_options: dict | None = None) -> Prediction:
        """Run ``method`` on this task through :func:`hmc_usd.api.retarget`."""
        from ..api import _check_output, retarget
        from ..methods import get_method
        from ..usd.read_target import read_target

        stage = self.stage()
        t0 = time.perf_counter()
        first = retarget(stage, target=self.via or self.target, source=self.source, frames=self.frames,
                         method=method, method_options=method_options)
        if self.via is None:
            return Prediction(first.points, first.times, first.target.rest_vertices, first.target.faces,
                              time.perf_counter() - t0, [_info(first.output)])
        back = read_target(stage, self.target)
        m = get_method(method, **(method_options or {}))
        out = m.retarget(first.target.rest_vertices, first.target.faces, first.points,
                         back.rest_vertices, back.faces)
        _check_output(out, len(first.times), len(back.rest_vertices), m.name)
        return Prediction(out.points, first.times, back.rest_vertices, back.faces, time.perf_counter() - t0,
                          [_info(first.output), _info(out)])

    def target_character(self):
        """The final target as the reader sees it (for the ground truth's vertex order)."""
        from ..usd.read_target import read_target

        return read_target(self.stage(), self.target)

    def evaluate(self, method: str, method_options: dict | None = None, gt_cache: dict | None = None) -> dict:
        """Predict, build (or reuse) the ground truth, and score.

        Returns
        -------
        dict with ``set, kind, name, method, pmd`` (fraction of height, not ×10⁻²),
        ``jitter_ratio``, ``frames``, ``vertices``, ``seconds``; plus the arrays
        under ``"_pred"``, ``"_gt"``, ``"_rest"`` (dropped from JSON).
        """
        pred = self.predict(method, method_options)
        key = (self.set, self.kind, self.name, tuple(np.round(pred.times, 6)))
        if gt_cache is not None and key in gt_cache:
            gt = gt_cache[key]
        else:
            gt = np.asarray(self.ground_truth(pred.times, self.target_character()), dtype=np.float64)
            if gt_cache is not None:
                gt_cache[key] = gt
        if gt.shape != pred.points.shape:
            raise HmcError(
                f"{self.set}/{self.kind} {self.name}: ground truth {gt.shape} does not match "
                f"the prediction {pred.points.shape}"
            )
        h = mesh_height(pred.target_rest)
        return {
            "set": self.set,
            "kind": self.kind,
            "name": self.name,
            "method": method,
            "pmd": pmd(pred.points, gt, height=h),
            "jitter_ratio": jitter_ratio(pred.points, gt),
            "frames": int(len(pred.times)),
            "vertices": int(pred.points.shape[1]),
            "height": h,
            "seconds": round(pred.seconds, 4),
            "method_info": pred.info,
            "_pred": pred.points,
            "_gt": gt,
            "_rest": pred.target_rest,
            "_faces": pred.target_faces,
            "_times": pred.times,
        }


def reorder_to_target(points: np.ndarray, mesh_names, mesh_ranges, target) -> np.ndarray:
    """Put ground-truth vertices into the target's merged vertex order.

    Parameters
    ----------
    points : (T, V, 3)
        Ground truth merged in its own mesh order.
    mesh_names : list[str]
        Its mesh prim paths; matched to ``target.meshes`` by the last path
        component (same mesh names, as in ``<Name>_target.usda``), else by order.
    mesh_ranges : list[(start, count)]
    target : TargetCharacter

    Returns
    -------
    (T, V, 3) in the target's order.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(mesh_names) != len(target.meshes):
        raise HmcError(f"ground truth has {len(mesh_names)} meshes, target {target.prim_path} has {len(target.meshes)}")
    leaves = [n.rsplit("/", 1)[-1] for n in mesh_names]
    by_leaf = {n: i for i, n in enumerate(leaves)}
    out = np.empty((points.shape[0], len(target.rest_vertices), 3))
    for k, mr in enumerate(target.meshes):
        i = by_leaf.get(mr.prim_path.rsplit("/", 1)[-1], k) if len(by_leaf) == len(leaves) else k
        start, count = mesh_ranges[i]
        if count != mr.count:
            raise HmcError(
                f"{target.prim_path}: mesh {mr.prim_path} has {mr.count} vertices, "
                f"its ground truth {mesh_names[i]} has {count}"
            )
        out[:, mr.start:mr.start + mr.count] = points[:, start:start + count]
    return out
