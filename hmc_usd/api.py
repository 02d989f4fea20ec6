"""Python API: retarget a stage's animation onto an unrigged target.

>>> import hmc_usd
>>> from pxr import Usd
>>> stage = Usd.Stage.Open("shot.usda")
>>> result = hmc_usd.retarget(stage, target="/World/Char")
>>> result.frame_points(0, 10).shape   # (10, V, 3), canonical frame (Y-up, metres)
>>> result.points.shape               # (T, V, 3): materialises every frame
>>> result.write("shot.hmc.usdc", rig=True, shot_path="shot_retargeted.usda")
>>> result                            # a one-line summary (no arrays)
Result(hmc: /World/Walker -> /World/Char, 120 frames (1..120), 6863 vertices, 1 mesh, 40 parts)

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
from .usd.info import plural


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


@dataclass(repr=False)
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
    #: The result layer's absolute path once :meth:`write` wrote it (None before).
    written: str | None = field(default=None, init=False)

    def __repr__(self) -> str:
        """One line: method, characters, frames, sizes (the arrays stay out: ``result.points`` shows them)."""
        t, v, m = len(self.times), self.vertex_count, len(self.target.meshes)
        span = f" ({float(self.times[0]):g}..{float(self.times[-1]):g})" if t else ""
        parts = np.shape(self.part_weights)[1] if np.ndim(self.part_weights) == 2 else 0
        written = f", written to {self.written}" if self.written else ""
        return (f"Result({self.method}: {self.source.prim_path} -> {self.target.prim_path}, "
                f"{plural(t, 'frame')}{span}, {plural(v, 'vertex', 'vertices')}, {plural(m, 'mesh', 'meshes')}, "
                f"{plural(parts, 'part')}{written})")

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
              shot_rig_path=None, overwrite: bool = False, absolute_paths: bool = False) -> dict:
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
            Replace existing files.  Default False, as the CLI: an existing file is refused
            (BadInputError) and each is created exclusively (of two concurrent writers of a
            new path, one fails).
        absolute_paths : bool
            Name the input by its absolute path in the shot layers' sublayers and in the
            recorded input (``customLayerData["hmcUsd"]["inputPath"]``); default relative
            to each layer's folder (a folder moved as a whole keeps working).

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
            absolute_paths=absolute_paths,
        )
        self.written = out.get("result")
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
    weights=None,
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
        Options of the method (keyword arguments of its constructor), checked before any
        work: an unknown key is a BadInputError listing the method's keys.  The keys, and
        what each does, are :func:`method_options` (``hmc_usd.api.method_options("hmc")``)
        and the method class's docstring (``help(hmc_usd.methods.hmc.HMCMethod)``).  The
        most used: ``hmc``: ``weights`` (a checkpoint file, as ``weights=``), ``detail``
        (detail transfer, default True), ``chunk`` (frames per batched pass),
        ``working_vertices``, ``fallback`` (nn-transfer for non-humanoid pairs, default True);
        ``nn-transfer``: ``parts`` (48), ``blend``, ``influences``, ``smooth``;
        ``rest-pose``: none.  ``checkpoint`` is the older, deprecated name of ``weights``.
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
    weights : str or Path, optional
        ``hmc`` only: a checkpoint written by ``hmc-usd train`` instead of the shipped
        weights (the CLI's ``--weights``, a batch job's ``weights``); the same as
        ``method_options={"weights": ...}``.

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
                         source_rest_time=source_rest_time, allow_missing_layers=allow_missing_layers,
                         weights=weights)[0]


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
    weights=None,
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
        method_options = _constructor_options(method, method_options, weights)
    elif weights is not None:
        raise BadInputError("weights= goes with a method name; a built method already holds its weights")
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


def check_request(stage, targets, source=None, method=None, method_options=None, weights=None, rig: bool = False,
                  allow_missing_layers: bool = False):
    """Refuse what is wrong with the request itself, before any output path is looked at: the method
    and its options (:func:`method_options`), the stage, each target prim (one with a Mesh at or under
    it, which can hold a rig with ``rig``) and the source prim.  A typo'd prim is then reported as
    such, not as "output exists" on a second run.  Cheap: nothing is read but the prims' types.

    Returns the opened ``Usd.Stage``; raises BadInputError (one line naming the file and prim,
    with the nearest existing prim path for a typo).
    """
    from pxr import Usd

    from .methods.base import Method
    from .usd.meshes import mesh_prims
    from .usd.stage import open_stage, stage_label

    targets = [targets] if isinstance(targets, str) else list(targets)
    if not isinstance(method, Method):
        _constructor_options(method, method_options, weights)
    if isinstance(stage, (str, Path)):
        label = str(stage)
        stage = open_stage(label, allow_missing_layers=allow_missing_layers)
    elif isinstance(stage, Usd.Stage):
        label = stage_label(stage)
    else:
        raise BadInputError(f"stage must be a Usd.Stage or a file path, not {type(stage).__name__}")
    for role, path in [("target", t) for t in targets] + ([("source", source)] if source else []):
        if not isinstance(path, str) or not path:
            raise BadInputError(f"{role} must be a prim path string, not {path!r}")
        prim = stage.GetPrimAtPath(path) if path.startswith("/") else None
        if prim is None or not prim.IsValid():
            raise bad_input(f"{role} prim not found{_nearest_prim(stage, path)}", label, path)
        if role == "target" and not mesh_prims(prim):
            kind = prim.GetTypeName() or "typeless prim"
            raise bad_input(f"target is not a mesh ({kind}) and has no Mesh prims under it", label, path)
        if role == "target" and rig:
            from .usd.write import check_rig_target

            check_rig_target(stage, path, label)
    return stage


def _nearest_prim(stage, path: str) -> str:
    """``"; did you mean /World/Tall?"`` for the closest prim path on the stage, else ``""``."""
    import difflib

    from pxr import Usd

    paths = [str(p.GetPath()) for p in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies())]
    close = difflib.get_close_matches(str(path), paths, n=1, cutoff=0.75)
    return f"; did you mean {close[0]}?" if close else ""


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

#: The user-facing name of a method option → the constructor keyword it is passed as (``hmc``'s
#: ``checkpoint`` is ``weights`` everywhere else: the CLI's ``--weights``, a batch job's ``weights``).
_OPTION_NAMES = {"hmc": {"weights": "checkpoint"}}


def _method_class(name):
    import importlib

    from .methods import DEFAULT_METHOD, METHODS

    name = name or DEFAULT_METHOD
    if not isinstance(name, str) or name not in METHODS:
        import difflib

        close = difflib.get_close_matches(str(name), list(METHODS), n=1, cutoff=0.6)
        raise BadInputError(f"unknown method {name!r}" + (f" (did you mean {close[0]}?)" if close else "")
                            + f"; choose one of {', '.join(sorted(METHODS))}")
    module, cls = METHODS[name].split(":")
    return name, getattr(importlib.import_module(module), cls)


def build_method(method: str | None = None, method_options: dict | None = None, weights=None):
    """The method ``retarget`` would build for these arguments, built now: every option's name and value
    checked (BadInputError naming it) before any stage is read or any output path is looked at.
    Pass the result as ``retarget(..., method=built, method_options=...)``; the options are then only
    recorded."""
    from .methods import DEFAULT_METHOD, get_method

    method = method or DEFAULT_METHOD
    return get_method(method, **(_constructor_options(method, method_options, weights) or {}))


def option_value(text: str):
    """A method option's value as typed (``hmc-usd retarget -O KEY=VALUE``, ``hmc-usd eval --methods
    NAME:key=value``): JSON where it parses (numbers, ``true`` / ``false``, lists, quoted strings), else
    the text itself (``box``, ``runs/x.pt``)."""
    import json

    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def method_options(method: str | None = None) -> dict:
    """The options ``method_options`` takes for ``method`` (default hmc): ``{key: default}``.

    >>> sorted(method_options("nn-transfer"))
    ['blend', 'influences', 'lloyd_steps', 'normal_check', 'parts', 'smooth']

    What each does is in the method class's docstring (``help(hmc_usd.methods.hmc.HMCMethod)``).
    ``hmc``'s checkpoint is ``weights`` (its constructor's older name, ``checkpoint``, is
    accepted with a DeprecationWarning).  Raises BadInputError for an unknown method.
    """
    import inspect

    name, cls = _method_class(method)
    init = cls.__init__
    params = {} if init is object.__init__ else inspect.signature(init).parameters
    rename = {v: k for k, v in _OPTION_NAMES.get(name, {}).items()}
    return {rename.get(k, k): (None if p.default is inspect.Parameter.empty else p.default)
            for k, p in params.items()
            if k != "self" and p.kind not in (inspect.Parameter.VAR_KEYWORD, inspect.Parameter.VAR_POSITIONAL)}


def _caller_level() -> int:
    """The ``stacklevel`` of the first frame outside hmc_usd (a warning then names the user's line)."""
    import sys

    package = str(Path(__file__).parent)
    frame, level = sys._getframe(1), 1
    while frame is not None and frame.f_code.co_filename.startswith(package):
        frame, level = frame.f_back, level + 1
    return level


def _called_from_package() -> bool:
    """Whether the API was called by hmc_usd's own code (the first frame outside this module is the package's)."""
    import sys

    here, package = __file__, str(Path(__file__).parent)
    frame = sys._getframe(1)
    while frame is not None and frame.f_code.co_filename == here:
        frame = frame.f_back
    return frame is not None and frame.f_code.co_filename.startswith(package)


def _constructor_options(method, options, weights=None) -> dict | None:
    """Check ``method_options`` (and ``weights=``) before any work; the constructor's keywords.

    Raises BadInputError for an unknown method, an unknown key (listing the method's keys),
    a count that is not a positive integer, or weights for a method without any."""
    import inspect
    import warnings

    name, cls = _method_class(method)
    if options is not None and not isinstance(options, dict):
        raise BadInputError(f"method_options must be a dict, not {type(options).__name__}")
    options = dict(options or {})
    if "checkpoint" in options and name == "hmc":
        if not _called_from_package():  # batch jobs and eval specs still say checkpoint: no warning for ours
            warnings.warn("method_options 'checkpoint' is deprecated; use 'weights' (or retarget(..., weights=...))",
                          DeprecationWarning, stacklevel=_caller_level())
        options.setdefault("weights", options.pop("checkpoint"))
    if weights is not None:
        if "weights" in options and str(options["weights"]) != str(weights):
            raise BadInputError("weights given twice (weights= and method_options['weights']) with different values")
        options["weights"] = weights
    keys = method_options(name)
    params = {} if cls.__init__ is object.__init__ else inspect.signature(cls.__init__).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    unknown = [k for k in options if k not in keys] if not takes_any else []
    if unknown:
        what = "weights (only hmc has any)" if unknown[0] == "weights" else f"option {unknown[0]!r}"
        raise BadInputError(f"method {name}: unknown {what}; it takes "
                            f"{', '.join(sorted(keys)) if keys else 'no options'} (hmc_usd.api.method_options)")
    for key in _COUNT_OPTIONS:
        if key in options and options[key] is not None:
            value = options[key]
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise BadInputError(f"method {name}: {key} must be a positive integer, got {value!r}")
    if "weights" in options and options["weights"] is not None:
        options["weights"] = str(options["weights"])
        if not Path(options["weights"]).is_file():
            raise BadInputError(f"{options['weights']}: no such checkpoint file (weights)")
    rename = _OPTION_NAMES.get(name, {})
    return {rename.get(k, k): v for k, v in options.items()} or None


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
