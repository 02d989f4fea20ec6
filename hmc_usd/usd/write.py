"""Write a retarget result as new USD layers of ``over``s (the input is never modified).

Layers written by :func:`write_result`
--------------------------------------
``out_path`` (the *points* layer, :mod:`hmc_usd.usd.points_layer`)
    For every target Mesh (``TargetCharacter.meshes``) an ``over`` holding
    time-sampled ``points`` and ``extent`` per time code (mesh-local space),
    the top-k part skinning as ``primvars:hmc:partIndices`` /
    ``primvars:hmc:partWeights`` (vertex interpolation, elementSize k) with the
    ``HmcPartSkinningAPI`` applied, a value block on stale authored
    ``normals`` / ``primvars:normals`` (renderers then derive normals from the
    deformed topology; recomputing faceted/face-varying normals per frame
    would guess at the artist's hard edges), and ``instanceable = false`` on
    every instance root above a target mesh.
``rig_path`` (``rig=True``; default ``<out stem>.rig<ext>``; :mod:`hmc_usd.usd.rig_layer`)
    The same animation as a UsdSkel rig: the target root retyped
    ``SkelRoot``; a ``Skeleton`` of P root joints (``part_000``…) whose
    bind/rest transforms sit at the part centroids; a ``SkelAnimation`` with
    per-frame translations/rotations/scales; per mesh ``skel:skeleton``,
    top-k ``primvars:skel:jointIndices/jointWeights`` and
    ``primvars:skel:geomBindTransform``, the rest points as the (untimed)
    ``points`` value, no time-sampled points.
``shot_path`` (optional)
    ``subLayers = [points layer, input]``; with ``rig=True`` also
    ``shot_rig_path`` (default ``<shot stem>.rig<ext>``) = ``[rig layer, input]``.

Why two layers and not a variant set: the input is sublayered, so its
opinions are *local*, and local opinions beat variant opinions (LIVRPS).  A
``points`` variant could never override the input's authored rest ``points``,
nor a ``rig`` variant its ``Xform`` type; and the time-sampled points cannot
be local either, because skinning reads ``points(t)`` as its rest (double
deformation).  One layer per output keeps points and skinning from ever
deforming the same mesh; a shot picks one by sublayering it.

:func:`write_result` runs four steps: **plan** (check the inputs and every
output path, compute the top-k influences and the metadata), **author** (the
anonymous layers with everything but the streamed points), **stream** (the
points a chunk of frames at a time) and **export** (:mod:`hmc_usd.usd.atomic`).
What it needs to know about the target on the input stage (normals and
skinning to block, the root transform) is the reader's
:class:`~hmc_usd.structures.WriteContext`, captured at the rest time; the
stage itself is read only for its metadata and layers.

Every write is atomic (temporary file in the destination directory, then
``os.replace``) and deterministic: identical inputs give identical bytes, the
only clock-dependent value being ``customLayerData["hmcUsd"]["date"]``, which
honours ``SOURCE_DATE_EPOCH`` (or a ``"date"`` entry in ``provenance``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BadInputError, HmcError, bad_input
from ..geometry.skinning import DEFAULT_TOP_K, influence_matrix, top_k_influences
from ..structures import MethodOutput, TargetCharacter, WriteContext
from .atomic import AtomicFiles, export_layer
from .layer_meta import PROVENANCE_KEY, _input_metadata, _plain, _set_layer_metadata, _shot_layer, layer_ref
from .layer_meta import provenance_record as _provenance
from .paths import default_sibling
from .points_layer import author_part_skinning, author_points, author_unskinned, points_specs
from .read_target import can_hold_rig, read_write_context
from .rig_layer import author_rig, author_root_extents
from .stage import stage_label


#: Old private name, still imported by ``cli/retarget.py`` and ``batching.py``.
_default_sibling = default_sibling

_EXTENSIONS = (".usda", ".usdc", ".usd")
#: What each written layer is called in messages.
_ROLE = {"result": "result layer", "rig": "rig layer", "shot": "shot layer", "shot_rig": "rig shot layer"}


# --------------------------------------------------------------------------- checks


def _check_inputs(target: TargetCharacter, output: MethodOutput, times: np.ndarray, top_k: int):
    """Shapes and finiteness of everything but streamed points (checked per chunk as skinned).

    Returns ``times`` (T,), ``part_weights`` (V, P) and ``part_transforms`` (T, P, 4, 4), float64.
    """
    times = np.asarray(times, dtype=np.float64)
    weights = np.asarray(output.part_weights, dtype=np.float64)
    xforms = np.asarray(output.part_transforms, dtype=np.float64)
    v_count = len(target.rest_vertices)
    if times.ndim != 1 or len(times) == 0:
        raise HmcError(f"times must be (T,) with T >= 1, got {times.shape}")
    checked = [("times", times), ("part_weights", weights), ("part_transforms", xforms)]
    if output.streamed:
        rest = np.asarray(output.rest_vertices)
        if rest.shape != (v_count, 3):
            raise HmcError(f"rest_vertices of a streamed output must be (V, 3) = {(v_count, 3)}, got {rest.shape}")
        checked.append(("rest_vertices", rest))
    else:
        points = np.asarray(output.points)
        if points.shape != (len(times), v_count, 3):
            raise HmcError(f"points must be (T, V, 3) = {(len(times), v_count, 3)}, got {points.shape}")
        checked.append(("points", points))
    if weights.ndim != 2 or weights.shape[0] != v_count or weights.shape[1] == 0:
        raise HmcError(f"part_weights must be (V, P) with V = {v_count}, got {weights.shape}")
    if xforms.shape != (len(times), weights.shape[1], 4, 4):
        raise HmcError(f"part_transforms must be (T, P, 4, 4) = {(len(times), weights.shape[1], 4, 4)}, got {xforms.shape}")
    for name, arr in checked:
        if not np.isfinite(arr).all():
            raise HmcError(f"{name} holds non-finite values")
    if np.any(weights < 0.0) or np.any(weights.sum(axis=1) <= 0.0):
        raise HmcError("part_weights must be non-negative with positive row sums")
    if np.any(np.diff(times) <= 0.0):
        raise HmcError("times must be strictly increasing")
    if int(top_k) < 1:
        raise BadInputError(f"top_k must be >= 1, got {top_k}")
    if not target.meshes:
        raise HmcError(f"{target.prim_path}: target has no meshes to write")
    for m in target.meshes:
        if m.start < 0 or m.count <= 0 or m.start + m.count > v_count:
            raise HmcError(f"{m.prim_path}: vertex range [{m.start}, {m.start + m.count}) outside 0..{v_count}")
    return times, weights, xforms


def _check_out_path(path, what: str) -> Path:
    p = Path(path)
    if p.suffix.lower() not in _EXTENSIONS:
        raise bad_input(f"{what} must end in {', '.join(_EXTENSIONS)}", path)
    return p


def _refuse_rig(stage, prim_path: str, input_path=None):
    raise bad_input("a rig needs a target prim above its meshes (it becomes the SkelRoot)",
                    stage_label(stage, input_path), prim_path)


def check_rig_target(stage, prim_path: str, input_path=None) -> None:
    """Refuse a rig for a target that cannot become a SkelRoot (a Mesh itself, or the pseudo-root)."""
    if not can_hold_rig(stage.GetPrimAtPath(prim_path)):
        _refuse_rig(stage, prim_path, input_path)


# --------------------------------------------------------------------------- plan


@dataclass
class _Plan:
    """Everything :func:`write_result` decided before authoring anything."""

    target: TargetCharacter
    context: WriteContext
    times: np.ndarray  # (T,) float64
    weights: np.ndarray  # (V, P) float64
    xforms: np.ndarray  # (T, P, 4, 4) float64, column-vector, canonical frame
    indices: np.ndarray  # (V, K) int32, top-k part influences
    kept: np.ndarray  # (V, K) float32, their renormalised weights
    truncated: np.ndarray  # (V,) float64, weight mass dropped per vertex
    targets: dict  # role ("result", "rig", "shot", "shot_rig") → Path, in export order
    input_file: Path | None  # what the shot layers sublayer
    meta: dict  # stage metadata copied into every layer (_input_metadata)
    input_ref: str | None = None  # the input's file, recorded in the points and rig layers (inputPath)
    absolute: bool = False  # shot sublayers and inputPath as absolute paths

    def recorded_input(self, role: str) -> dict:
        """``{"inputPath": …}`` for the layer of ``role``: where its input is, from its own folder."""
        return {"inputPath": layer_ref(self.input_ref, self.targets[role], self.absolute)} if self.input_ref else {}

    @property
    def rig(self) -> bool:
        return "rig" in self.targets

    @property
    def k(self) -> int:
        return int(self.indices.shape[1])


def _plan(out_path, stage, target, output, times, *, rig, top_k, shot_path, input_path, rig_path,
          shot_rig_path, absolute_paths=False) -> _Plan:
    """Check the inputs and every output path; top-k influences, write context and metadata."""
    times, weights, xforms = _check_inputs(target, output, times, top_k)
    context = target.write_context
    if context is None:  # a hand-made target: capture it now, as the reader would have
        context = read_write_context(stage, target.prim_path, target.meshes)
    out = _check_out_path(out_path, "output layer")
    targets = {"result": out}
    input_file = None
    if rig:
        if not context.can_hold_rig:
            _refuse_rig(stage, target.prim_path, input_path)
        if context.canonical_to_root is None:
            raise bad_input("a rig needs an invertible target prim transform (the skeleton lives in its space)",
                            stage_label(stage, input_path), target.prim_path)
        targets["rig"] = _check_out_path(rig_path or default_sibling(out, "rig"), "rig layer")
    if shot_path:
        shot = _check_out_path(shot_path, "shot layer")
        targets["shot"] = shot
        if rig:
            targets["shot_rig"] = _check_out_path(shot_rig_path or default_sibling(shot, "rig"), "rig shot layer")
        input_file = input_path or stage.GetRootLayer().realPath
        if not input_file:
            raise bad_input("a shot layer needs the input stage saved to a file",
                            stage_label(stage, input_path), target.prim_path)
        input_file = Path(input_file)
    resolved = [os.path.realpath(p) for p in targets.values()]
    seen = {}
    for (key, p), r in zip(targets.items(), resolved):
        if r in seen:
            raise bad_input(f"the {_ROLE[key]} is also the {_ROLE[seen[r]]}; output paths must differ", str(p))
        seen[r] = key
    used = {os.path.realpath(lyr.realPath) for lyr in stage.GetUsedLayers() if lyr.realPath}
    if input_path:
        used.add(os.path.realpath(input_path))
    for p, r in zip(targets.values(), resolved):
        if r in used:
            raise bad_input("refusing to overwrite a layer of the input stage", str(p))

    meta = _input_metadata(stage, times)
    k = min(int(top_k), weights.shape[1])
    indices, kept, truncated = top_k_influences(weights, k)
    input_ref = input_path or stage.GetRootLayer().realPath or None
    return _Plan(target, context, times, weights, xforms, indices, kept, truncated, targets, input_file, meta,
                 str(input_ref) if input_ref else None, bool(absolute_paths))


# --------------------------------------------------------------------------- author


@dataclass
class _Layers:
    """The anonymous layers being written and where :func:`_stream` adds its samples."""

    by_role: dict  # role → Sdf.Layer, in the order of _Plan.targets
    points_specs: list  # points_layer.points_specs of the points layer
    root_extent: object = None  # rig layer: Sdf.Path of the SkelRoot's extent


def _author(plan: _Plan, info: dict) -> _Layers:
    """Every layer's specs and untimed values, the rig's animation and the shots (points come later)."""
    from pxr import Sdf

    target, context, meta = plan.target, plan.context, plan.meta
    layers = {"result": Sdf.Layer.CreateAnonymous(plan.targets["result"].suffix)}
    result = layers["result"]
    _set_layer_metadata(result, meta, default_prim=False)
    result.customLayerData = {PROVENANCE_KEY: _plain(dict(info, output="points", **plan.recorded_input("result")))}
    author_part_skinning(result, target, context, plan.indices, plan.kept)
    author_unskinned(result, target, context, rig=False)
    specs = points_specs(result, target)
    root_extent = None
    if plan.rig:
        rig = layers["rig"] = Sdf.Layer.CreateAnonymous(plan.targets["rig"].suffix)
        _set_layer_metadata(rig, meta, default_prim=False)
        rig.customLayerData = {PROVENANCE_KEY: _plain(dict(info, output="rig", **plan.recorded_input("rig")))}
        author_part_skinning(rig, target, context, plan.indices, plan.kept)
        root_extent = author_rig(rig, target, context.canonical_to_root, plan.weights, plan.xforms, plan.times,
                                 plan.indices, plan.kept)
        author_unskinned(rig, target, context, rig=True)
    for key, first in (("shot", "result"), ("shot_rig", "rig")):
        if key in plan.targets:
            layers[key] = Sdf.Layer.CreateAnonymous(plan.targets[key].suffix)
            _shot_layer(layers[key], plan.targets[key], [plan.targets[first], plan.input_file], meta,
                        plan.absolute)
    # The points and rig layers' default prim: only when the layer has a spec for it.
    for key in ("result", "rig"):
        lyr = layers.get(key)
        if lyr is not None and meta["defaultPrim"] and lyr.GetPrimAtPath("/" + meta["defaultPrim"]):
            lyr.defaultPrim = meta["defaultPrim"]
    return _Layers({key: layers[key] for key in plan.targets}, specs, root_extent)


# --------------------------------------------------------------------------- stream


#: Skinned values held per chunk of frames when streaming (T_chunk × V × 3 float64 ≈ 64 MB):
#: wide chunks make the sparse LBS product efficient (see MethodOutput.frame_points).
_CHUNK_VALUES = 1 << 23


def _frame_chunks(t_count: int, v_count: int):
    """(start, stop) ranges of frames covering 0..T, each ≲ ``_CHUNK_VALUES`` skinned values."""
    step = max(1, _CHUNK_VALUES // max(1, 3 * v_count))
    return [(s, min(s + step, t_count)) for s in range(0, t_count, step)]


def _stream(plan: _Plan, output: MethodOutput, layers: _Layers) -> tuple[float, float]:
    """Points (and the rig root's extents) a chunk of frames at a time.

    Only the layers' own float32 samples accumulate; a streamed output is skinned
    here.  Returns (seconds spent skinning, the rig's max error in canonical units:
    the distance between its top-k LBS and ``output``'s points; 0 without a rig).
    """
    target, times = plan.target, plan.times
    v_count = len(target.rest_vertices)
    result, rig = layers.by_role["result"], layers.by_role.get("rig")
    if rig is not None:  # the rig's own LBS (top-k weights), streamed like the points
        topk = MethodOutput(None, influence_matrix(plan.indices, plan.kept, plan.weights.shape[1]), plan.xforms,
                            rest_vertices=target.rest_vertices)
    skin, rig_err = 0.0, 0.0
    for start, stop in _frame_chunks(len(times), v_count):
        t0 = time.perf_counter()
        pts = output.frame_points(start, stop)
        skin += time.perf_counter() - t0
        if pts.shape != (stop - start, v_count, 3):
            raise HmcError(f"points of frames {start}..{stop - 1} have shape {pts.shape}")
        author_points(result, layers.points_specs, target, times[start:stop], pts)
        if rig is not None:
            author_root_extents(rig, layers.root_extent, plan.context.canonical_to_root, times[start:stop], pts)
            err = np.linalg.norm(topk.frame_points(start, stop) - pts, axis=-1).max()
            rig_err = max(rig_err, float(err))
    return skin, rig_err


# --------------------------------------------------------------------------- export


def _export(plan: _Plan, layers: _Layers, files: AtomicFiles) -> float:
    """Export every layer to its temporary and commit them all; returns the seconds it took."""
    from pxr import Sdf

    t0 = time.perf_counter()
    for (key, lyr), tmp in zip(layers.by_role.items(), files.temps):
        export_layer(lyr, tmp, plan.targets[key])
    files.commit()
    seconds = time.perf_counter() - t0
    # A layer already open in this process at one of these paths would be stale.
    for p in plan.targets.values():
        lyr = Sdf.Layer.Find(str(p.resolve()))
        if lyr is not None:
            lyr.Reload(force=True)
    return seconds


# --------------------------------------------------------------------------- public API


def write_result(
    out_path,
    stage,
    target: TargetCharacter,
    output: MethodOutput,
    times: np.ndarray,
    *,
    source_prim: str,
    provenance: dict,
    rig: bool = False,
    top_k: int = DEFAULT_TOP_K,
    shot_path=None,
    input_path=None,
    rig_path=None,
    shot_rig_path=None,
    overwrite: bool = True,
    absolute_paths: bool = False,
) -> dict:
    """Write a retarget result next to (never into) the input stage.

    Parameters
    ----------
    out_path : str or Path
        The points layer (``.usdc`` recommended for point caches, or ``.usda``).
    stage : Usd.Stage
        The input stage the target was read from (its metadata and layers; what the
        writer needs about the target itself is ``target.write_context``).
    target : TargetCharacter
        With ``write_context`` from the reader; a hand-made target without one gets it
        captured from ``stage`` at the rest time (:func:`~hmc_usd.usd.read_target.read_write_context`).
    output : MethodOutput
        ``points`` (T, V, 3) float64 canonical frame; ``part_weights`` (V, P);
        ``part_transforms`` (T, P, 4, 4) column-vector, canonical frame.  A streamed
        output (``points=None``) is skinned here a chunk of frames at a time
        (:meth:`MethodOutput.frame_points`), so peak memory is the layers' own
        float32 samples plus one chunk, never (T, V, 3) float64.
    times : (T,) float64
        Time codes of the frames (stage time of the input).
    source_prim : str
        Recorded as provenance.
    provenance : dict
        Extra ``customLayerData["hmcUsd"]`` entries (method, checksum, config…).
    rig : bool
        Also write the UsdSkel rig layer.
    top_k : int
        Part influences kept per vertex (primvars and rig); clipped to P.  Default
        :data:`~hmc_usd.geometry.skinning.DEFAULT_TOP_K`.
    shot_path : str or Path, optional
        Also write a shot layer sublayering ``[out_path, input]`` (relative paths unless ``absolute_paths``).
    input_path : str or Path, optional
        The input file for the shot layer; default the stage's root layer.
    rig_path, shot_rig_path : str or Path, optional
        Override the default ``<stem>.rig<ext>`` names of the rig layer and rig shot.
    overwrite : bool
        Replace existing files (default); False creates each file exclusively and
        raises BadInputError when one exists (also when another run wrote it meanwhile).
    absolute_paths : bool
        The shot layers' sublayers and the recorded input (``customLayerData["hmcUsd"]["inputPath"]``)
        as absolute paths; default relative to each layer's folder.

    Returns
    -------
    dict with ``result``, ``rig``, ``shot``, ``shot_rig`` (absolute paths or None) and
    the summary ``frames``, ``meshes``, ``vertices``, ``parts``, ``top_k`` (K used),
    ``truncated_weight_max``, with ``rig``, ``rig_max_error`` (max distance, canonical
    units, between the top-k LBS the rig evaluates to and ``output.points``), and
    ``timings``: seconds spent in ``skin`` (LBS of streamed points) and ``export``.

    Raises
    ------
    BadInputError
        Unwritable or invalid output paths, an output that is one of the input's
        layers, a shot without an input file, a rig for a target that is itself a Mesh.
    HmcError
        Malformed ``output`` (shapes, non-finite values).
    """
    from pxr import Sdf

    plan = _plan(out_path, stage, target, output, times, rig=rig, top_k=top_k, shot_path=shot_path,
                 input_path=input_path, rig_path=rig_path, shot_rig_path=shot_rig_path, absolute_paths=absolute_paths)
    info = _provenance(plan, source_prim, provenance)
    with AtomicFiles(plan.targets.values(), overwrite=overwrite) as files:
        with Sdf.ChangeBlock():
            layers = _author(plan, info)
            skin, rig_err = _stream(plan, output, layers)
        export = _export(plan, layers, files)

    summary = {role: str(plan.targets[role].resolve()) if role in plan.targets else None
               for role in ("result", "rig", "shot", "shot_rig")}
    summary.update({
        "frames": int(len(plan.times)),
        "meshes": len(target.meshes),
        "vertices": int(len(target.rest_vertices)),
        "parts": int(plan.weights.shape[1]),
        "top_k": plan.k,
        "truncated_weight_max": float(plan.truncated.max()),
    })
    if plan.rig:
        summary["rig_max_error"] = float(rig_err)
    summary["timings"] = {"skin": skin, "export": export}
    return summary
