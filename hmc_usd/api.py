"""Python API: retarget a stage's animation onto an unrigged target.

>>> import hmc_usd
>>> from pxr import Usd
>>> stage = Usd.Stage.Open("shot.usda")
>>> result = hmc_usd.retarget(stage, target="/World/Char")
>>> result.frame_points(0, 10).shape   # (10, V, 3), canonical frame (Y-up, metres)
>>> result.points.shape               # (T, V, 3): materialises every frame
>>> result.write("shot.hmc.usdc", rig=True, shot_path="shot_retargeted.usda")

Import :mod:`hmc_usd` before opening the first stage so its USD schema is
registered (see the package docstring).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._checksum import file_sha256
from .errors import BadInputError, HmcError, bad_input, user_data
from .geometry.skinning import DEFAULT_TOP_K
from .structures import MethodOutput, SourceAnimation, TargetCharacter


def _checked_arguments(fn):
    """Unknown or missing keyword arguments are a BadInputError naming the function, not a TypeError;
    the signature stays the function's own (``help()``, ``inspect.signature``)."""
    import functools
    import inspect

    sig = inspect.signature(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            sig.bind(*args, **kwargs)
        except TypeError as exc:
            raise BadInputError(f"{fn.__qualname__}(): {exc}") from None
        return fn(*args, **kwargs)

    return wrapper


@dataclass
class Result:
    """A retargeted animation, ready to write as a USD layer.

    Attributes
    ----------
    output : MethodOutput
        What the method returned.  Rig methods (nn-transfer, hmc) return it
        *streamed*: the points are not held but skinned from the rig a chunk
        of frames at a time, which is how :meth:`write` authors them.
    points : (T, V, 3) float64
        Target vertices per frame, canonical frame (stage world, Y-up, metres).
        For a streamed output this property **materialises** the whole array
        (8·T·V·3 bytes, 4.8 GB for 200k vertices × 1000 frames) and keeps it;
        use :meth:`frame_points` to read a few frames.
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
        Seconds per step of the flow: ``read`` (open the stage, read source and
        target), ``method`` (building and running the method), of which ``load``
        (its imports, checkpoint), ``setup`` (the
        frame-independent work: correspondences / coarsening, target-side
        encoding) and ``frames`` (per-frame work) when the method reports them,
        and after :meth:`write`: ``write`` (authoring and saving all layers), of
        which ``skin`` (LBS of streamed points) and ``export`` (serialising to disk).
    """

    output: MethodOutput
    times: np.ndarray
    target: TargetCharacter
    source: SourceAnimation
    method: str
    provenance: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    stage: object = None
    input_path: str | None = None

    @property
    def points(self) -> np.ndarray:
        return self.output.points

    @property
    def part_weights(self) -> np.ndarray:
        return self.output.part_weights

    @property
    def part_transforms(self) -> np.ndarray:
        return self.output.part_transforms

    @property
    def vertex_count(self) -> int:
        """V, without materialising anything."""
        return len(self.target.rest_vertices)

    def frame_points(self, start: int, stop: int) -> np.ndarray:
        """Points of frames ``start:stop`` only: (stop − start, V, 3) float64, canonical frame."""
        return self.output.frame_points(start, stop)

    @_checked_arguments
    def write(self, path, *, rig: bool = False, top_k: int = DEFAULT_TOP_K, shot_path=None, rig_path=None,
              shot_rig_path=None, overwrite: bool = True) -> dict:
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
            Part influences kept per vertex in the primvars and the rig
            (:data:`~hmc_usd.geometry.skinning.DEFAULT_TOP_K`, 8).
        shot_path : str or Path, optional
            Also write a shot layer sublayering ``[result, input]`` (and, with ``rig``,
            ``shot_rig_path``, default ``<shot stem>.rig<ext>``, sublayering ``[rig, input]``).
        overwrite : bool
            Replace existing files (default); False refuses an existing file and creates
            each exclusively (of two concurrent writers of a new path, one fails).

        Returns
        -------
        dict with the written paths and a summary.

        Raises
        ------
        BadInputError
            An output directory that is missing or read-only (by its permission bits,
            also for root), an existing file with ``overwrite=False``, bad suffixes.
        """
        from .usd.write import write_result

        t0 = time.perf_counter()
        out = write_result(
            str(path),
            self.stage,
            self.target,
            self.output,
            self.times,
            source_prim=self.source.prim_path,
            provenance=self.provenance,
            rig=rig,
            top_k=top_k,
            shot_path=str(shot_path) if shot_path else None,
            input_path=self.input_path,
            rig_path=str(rig_path) if rig_path else None,
            shot_rig_path=str(shot_rig_path) if shot_rig_path else None,
            overwrite=overwrite,
        )
        self.timings["write"] = time.perf_counter() - t0
        for key, seconds in (out.get("timings") or {}).items():
            self.timings[key] = seconds
        return out


@_checked_arguments
def retarget(
    stage,
    target: str,
    source: str | None = None,
    frames=None,
    method=None,
    method_options: dict | None = None,
    progress=None,
    rig: bool = False,
    source_rest_time=None,
    allow_missing_layers: bool = False,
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
    method : str or Method, optional
        ``"hmc"``, ``"nn-transfer"``, ``"rest-pose"``; default :data:`hmc_usd.methods.DEFAULT_METHOD`.
        An already built :class:`~hmc_usd.methods.base.Method` is used as is (``method_options``
        must then be the options it was built with: they are recorded), which is how a
        long-lived process keeps the weights and the characters' setups between calls.
    method_options : dict, optional
        Keyword arguments of the method's constructor.
    progress : callable(done, total), optional
        Called as frames complete.
    rig : bool
        The caller will write a rig: refuse a target that cannot hold one before computing.
    source_rest_time : float or "default", optional
        A point-cache source's rest: the time code whose points are its rest mesh, or
        ``"default"`` (its authored default ``points``).  Default: the authored default
        points when every mesh has them, else the first frame.
    allow_missing_layers : bool
        Go on when a sublayer, reference or payload of the stage failed to load
        (by default that is a :class:`~hmc_usd.errors.BadInputError` naming it).

    Returns
    -------
    Result

    Raises
    ------
    BadInputError
        Unusable arguments (a ``stage`` that is neither a stage nor a path, non-finite
        ``frames``, unknown ``method_options`` keywords or non-positive ``chunk`` /
        ``influences`` / ``working_vertices``) and unusable input (one line naming the
        file, the prim and the problem).
    """
    if not isinstance(target, str) or not target:
        raise BadInputError(f"target must be a prim path string, not {target!r}")
    return retarget_many(stage, [target], source=source, frames=frames, method=method,
                         method_options=method_options, progress=progress, rig=rig,
                         source_rest_time=source_rest_time, allow_missing_layers=allow_missing_layers)[0]


def retarget_many(
    stage,
    targets,
    source: str | None = None,
    frames=None,
    method=None,
    method_options: dict | None = None,
    progress=None,
    rig: bool = False,
    source_rest_time=None,
    allow_missing_layers: bool = False,
) -> list[Result]:
    """Retarget one source animation onto several targets of the same stage.

    The stage is opened, the source read and (hmc) encoded, and its pose codes
    computed once for all targets; each :class:`Result` is the one
    :func:`retarget` returns for that target alone (same layers, byte for byte).
    Parameters as :func:`retarget`, with ``targets`` a sequence of prim paths;
    ``progress(done, total)`` counts frames (the targets advance together).
    """
    from .methods import get_method
    from .methods.base import Method
    from .usd.read_source import _related, find_sources, read_source
    from .usd.read_target import read_target
    from pxr import Usd

    from .usd.stage import check_layers, open_stage, parse_frames, stage_label

    if isinstance(targets, str) or not all(isinstance(t, str) and t for t in targets):
        raise BadInputError(f"targets must be prim path strings, not {targets!r}")
    targets = [str(t) for t in targets]
    if not targets:
        raise BadInputError("no target given")
    if len(set(targets)) != len(targets):
        dup = next(t for t in targets if targets.count(t) > 1)
        raise bad_input("target given twice", None, dup)
    timings = {}
    t0 = time.perf_counter()
    if not isinstance(stage, (str, Path, Usd.Stage)):
        raise BadInputError(f"stage must be a Usd.Stage or a file path, not {type(stage).__name__}")
    if source is not None and not isinstance(source, str):
        raise BadInputError(f"source must be a prim path string or None, not {source!r}")
    if not isinstance(method, Method):
        _check_method_options(method, method_options)
    input_path = None
    if isinstance(stage, (str, Path)):
        input_path = str(stage)
        stage = open_stage(input_path, allow_missing_layers=allow_missing_layers)
    else:
        layer = stage.GetRootLayer()
        input_path = layer.realPath or None
        check_layers(stage, input_path or layer.identifier, allow_missing_layers)
    request_frames, request_source = frames, source
    if isinstance(frames, str):
        frames = parse_frames(frames)
    exclude = targets[0]
    if source is None and len(targets) > 1:
        # Discovery skips every target's own animation, as it skips the one target's.
        found = [p for p in find_sources(stage) if not any(_related(p, t) for t in targets)]
        if len(found) == 1:
            source = found[0]
    # The targets first: their size bounds the output, checked against memory before any source frame is read.
    tgts = [read_target(stage, t) for t in targets]
    biggest = max(tgts, key=lambda t: len(t.rest_vertices))
    src = read_source(stage, source=source, frames=frames, exclude=exclude, rest_time=source_rest_time,
                      target_size=(biggest.prim_path, len(biggest.rest_vertices)))
    for tgt in tgts:
        _check_pair(stage, src, tgt, input_path, rig)
    timings["read"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    m = method if isinstance(method, Method) else get_method(method, **(method_options or {}))
    timings["load"] = time.perf_counter() - t0  # the method's imports and weights
    with user_data(input_path or stage_label(stage), targets[0] if len(targets) == 1 else None):
        outs = m.retarget_many(src.rest_vertices, src.faces, src.frames,
                               [(t.rest_vertices, t.faces) for t in tgts], progress=progress)
    timings["method"] = time.perf_counter() - t0
    inputs = recorded_inputs(stage, input_path, m, method_options, source=request_source, frames=request_frames)
    results = []
    for tgt, out in zip(tgts, outs):
        _check_output(out, len(src.times), len(tgt.rest_vertices), m.name)
        info = dict(out.info or {})
        mine = dict(timings)
        # Timings vary run to run: reported, never recorded (the layers stay byte-deterministic).
        for key, seconds in (info.pop("timings", None) or {}).items():
            mine[str(key)] = float(seconds)

        provenance = dict(m.describe())
        provenance.update(info)
        provenance.update(
            {
                "method": m.name,
                "source": src.prim_path,
                "target": tgt.prim_path,
                "frameRange": [float(src.times[0]), float(src.times[-1])],
                "frameCount": int(len(src.times)),
                "inputs": dict(inputs, target=tgt.prim_path),
            }
        )
        if input_path:
            provenance["input"] = Path(input_path).name
        results.append(Result(
            output=out,
            times=src.times,
            target=tgt,
            source=src,
            method=m.name,
            provenance=provenance,
            timings=mine,
            stage=stage,
            input_path=input_path,
        ))
    return results


def target_labels(targets) -> list[str]:
    """A file-name-safe name per target prim path, distinct within ``targets``.

    The prim's own name (``/World/Tall`` → ``Tall``); where two targets share it,
    their whole paths (``World_A_Body``, ``World_B_Body``).
    """
    targets = [str(t) for t in targets]
    leaf = [t.rstrip("/").rsplit("/", 1)[-1] or "root" for t in targets]
    out = []
    for t, name in zip(targets, leaf):
        out.append(name if leaf.count(name) == 1 else t.strip("/").replace("/", "_") or "root")
    if len(set(out)) != len(out):
        raise BadInputError(f"targets {', '.join(targets)} do not have distinct names")
    return out


def _check_pair(stage, src, tgt, input_path, rig: bool) -> None:
    """Refuse a target that is, holds or sits inside the source character (or cannot hold a rig)."""
    if rig:
        from .usd.write import check_rig_target

        check_rig_target(stage, tgt.prim_path, input_path)
    if src.prim_path == tgt.prim_path or tgt.prim_path.startswith(src.prim_path.rstrip("/") + "/"):
        raise bad_input(f"target is (inside) the source character {src.prim_path}", input_path, tgt.prim_path)
    # A target above the source would get points authored over the source's own (skinned) meshes.
    src_meshes = {m.prim_path for m in src.meshes}
    shared = [m.prim_path for m in tgt.meshes if m.prim_path in src_meshes]
    if shared:
        raise bad_input(
            f"target holds meshes of the source character {src.prim_path} "
            f"({shared[0]}{', …' if len(shared) > 1 else ''}); name a prim holding only the target",
            input_path,
            tgt.prim_path,
        )


def stage_files_sha256(stage, input_path=None) -> str:
    """Content hash of every file the stage is composed from (its used layers): hex SHA-256.

    Order-independent (the sorted per-file digests are hashed), so the same
    files give the same digest wherever they are; anonymous layers are skipped.
    """
    import hashlib

    paths = {lyr.realPath for lyr in stage.GetUsedLayers() if lyr.realPath}
    if input_path:
        paths.add(str(Path(input_path).resolve()))
    digests = sorted(file_sha256(p) for p in {str(Path(p).resolve()) for p in paths})
    return hashlib.sha256("\n".join(digests).encode()).hexdigest()


def recorded_inputs(stage, input_path, method, method_options, *, source, frames) -> dict:
    """What a result was made from, as recorded in ``customLayerData["hmcUsd"]["inputs"]``.

    ``stageSha256`` (:func:`stage_files_sha256`), the method's name, its weights'
    checksum (``weightsSha256``, empty for methods without weights; ``DEFAULT+BUILDS+REST`` with
    the shipped heads loaded), the requested
    source (empty: discovered), frames (``"start:end:step"``, empty: the stage's
    range) and method options (a checkpoint path is left out: ``weightsSha256``
    names the weights); the caller adds ``target``.  ``hmc-usd batch --resume``
    compares this record with a job's to decide whether its output is current.
    """
    import json

    from .usd.stage import parse_frames

    if isinstance(frames, str):
        frames = parse_frames(frames)
    desc = method.describe() if hasattr(method, "describe") else {}
    options = {str(k): v for k, v in (method_options or {}).items() if k != "checkpoint"}
    return {
        "stageSha256": stage_files_sha256(stage, input_path),
        "method": str(getattr(method, "name", method)),
        "weightsSha256": "+".join(str(desc[k]) for k in ("modelChecksum", "buildsModelChecksum", "restModelChecksum",
                                                            "jointRefinementChecksum")
                                  if desc.get(k)),
        "source": str(source or ""),
        "frames": ":".join(f"{float(x):g}" for x in frames) if frames is not None else "",
        "options": json.dumps(options, sort_keys=True, default=str),
    }


#: Method options that count something: positive integers.
_COUNT_OPTIONS = ("chunk", "influences", "working_vertices")


def _check_method_options(method, options) -> None:
    """Refuse unknown or nonsensical method keywords before any work (BadInputError)."""
    import importlib
    import inspect

    from .methods import DEFAULT_METHOD, METHODS

    name = method or DEFAULT_METHOD
    if name not in METHODS:
        raise BadInputError(f"unknown method {name!r}; choose one of {', '.join(sorted(METHODS))}")
    if options is None:
        return
    if not isinstance(options, dict):
        raise BadInputError(f"method_options must be a dict, not {type(options).__name__}")
    module, cls = METHODS[name].split(":")
    init = getattr(importlib.import_module(module), cls).__init__
    params = {} if init is object.__init__ else inspect.signature(init).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    known = sorted(k for k in params if k != "self" and params[k].kind is not inspect.Parameter.VAR_KEYWORD)
    unknown = [k for k in options if k not in params] if not takes_any else []
    if unknown:
        raise BadInputError(f"method {name}: unknown option {unknown[0]!r}; "
                            f"it takes {', '.join(known) if known else 'no options'}")
    for key in _COUNT_OPTIONS:
        if key in options and options[key] is not None:
            value = options[key]
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise BadInputError(f"method {name}: {key} must be a positive integer, got {value!r}")


def _check_output(out: MethodOutput, t_count: int, v_count: int, name: str) -> None:
    """Methods are code too: refuse malformed output instead of writing it.

    Streamed outputs are checked through their rig (rest vertices, weights and
    transforms finite); the writer checks each chunk of skinned points again.
    """
    if not out.streamed and np.shape(out.points) != (t_count, v_count, 3):
        raise HmcError(f"method {name} returned points {np.shape(out.points)}, expected {(t_count, v_count, 3)}")
    if out.streamed and np.shape(out.rest_vertices) != (v_count, 3):
        raise HmcError(f"method {name} returned rest vertices {np.shape(out.rest_vertices)}, expected {(v_count, 3)}")
    w = np.asarray(out.part_weights)
    if w.ndim != 2 or w.shape[0] != v_count:
        raise HmcError(f"method {name} returned part weights {w.shape} for {v_count} vertices")
    p = w.shape[1]
    if np.shape(out.part_transforms) != (t_count, p, 4, 4):
        raise HmcError(f"method {name} returned part transforms {np.shape(out.part_transforms)}, expected {(t_count, p, 4, 4)}")
    if out.streamed:
        if not (np.isfinite(out.rest_vertices).all() and np.isfinite(w).all() and np.isfinite(out.part_transforms).all()):
            raise HmcError(f"method {name} produced a non-finite rig")
    elif not np.isfinite(out.points).all():
        raise HmcError(f"method {name} produced non-finite points")
