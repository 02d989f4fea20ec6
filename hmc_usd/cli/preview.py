"""``hmc-usd preview``: a flat-shaded contact sheet (PNG) or animation (GIF) of a stage or shot.

The geometry is the composed stage's, read by the readers of :mod:`hmc_usd.usd`:
a SkelRoot with an animated skeleton through UsdSkel skinning
(:func:`~hmc_usd.usd.read_source.read_source`), time-sampled meshes through the
point-cache path (a shot made by ``hmc-usd retarget --shot`` composes the
result's time-sampled points over the input), a static mesh in its rest (bind)
pose (:func:`~hmc_usd.usd.read_target.read_target`).  Pictures are drawn by
:func:`hmc_usd.render.contact_sheet`; no GPU.

A result layer alone (``hmc-usd retarget -o``: ``over``s of its input's prims, nothing else) is
composed over the input its ``customLayerData["hmcUsd"]`` records, in memory
(:func:`open_preview_stage`).  Each row (one character) is drawn at its own scale, its
panel's height in its title ("panel 2.7 m": how tall the posed frames stand on screen, not the
character's height); the picture's size is checked before anything is drawn
(:data:`hmc_usd.render.MAX_PIXELS`).

Which prims (``--source`` / ``--target`` override): the source and target
recorded in the layers' ``hmcUsd`` provenance (a result or shot layer), else
the animated SkelRoots :func:`~hmc_usd.usd.read_source.find_sources` finds as
sources and the point caches ``hmc-usd info`` lists (time-sampled meshes
outside any SkelRoot) as targets (see :func:`default_prims`).
"""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from .options import frames_opt, output_opt, overwrite_opt, quiet_option

#: Most frames a preview draws (a contact sheet of more is unreadable).
MAX_FRAMES = 60
_SUFFIXES = (".png", ".gif")


def _check_output(path: Path, overwrite: bool) -> None:
    from ..errors import bad_input
    from ..atomic_io import writable_dir

    if path.suffix.lower() not in _SUFFIXES:
        raise bad_input("output must end in .png (contact sheet) or .gif (animation)", str(path))
    if path.is_dir():
        raise bad_input("output is a directory", str(path))
    if path.exists() and not overwrite:
        raise bad_input("output exists; pass --overwrite to replace it", str(path))
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise bad_input(f"output directory {parent} does not exist", str(path))
    if not writable_dir(parent):  # its permission bits too: os.access is always true for root
        raise bad_input(f"output directory {parent} is not writable", str(path))


def _related(a: str, b: str) -> bool:
    a, b = a.rstrip("/") + "/", b.rstrip("/") + "/"
    return a.startswith(b) or b.startswith(a)


def provenance_prims(stage) -> tuple[list, list]:
    """(sources, targets) recorded in ``customLayerData["hmcUsd"]`` of the stage's layers (strongest first)."""
    from ..usd.write import PROVENANCE_KEY

    sources, targets = [], []
    for layer in stage.GetLayerStack(includeSessionLayers=False):
        data = (layer.customLayerData or {}).get(PROVENANCE_KEY) or {}
        for key, out in (("source", sources), ("target", targets)):
            p = data.get(key)
            if isinstance(p, str) and p.startswith("/") and p not in out and stage.GetPrimAtPath(p):
                out.append(p)
    return sources, targets


def default_prims(stage, sources=(), targets=()) -> tuple[list, list]:
    """The prims a preview draws: ``sources`` / ``targets`` when given (``--source`` / ``--target``),
    else the provenance's, else the stage's animated SkelRoots as sources and its point caches (what
    ``hmc-usd info`` lists: time-sampled meshes outside any SkelRoot) as targets — all of them
    sources when there is no animated SkelRoot.  A default never repeats a prim given for the other role.
    """
    from pxr import UsdSkel

    from ..usd.read_source import find_sources

    given_s, given_t = list(sources), list(targets)
    prov_s, prov_t = provenance_prims(stage)
    found = find_sources(stage)
    skel = [p for p in found if stage.GetPrimAtPath(p).IsA(UsdSkel.Root)]
    caches = [p for p in found if p not in skel]
    if not skel:
        skel, caches = caches, []
    out_s = given_s or [p for p in (prov_s or skel) if not any(_related(p, t) for t in given_t)]
    out_t = given_t or [p for p in (prov_t or caches) if not any(_related(p, q) for q in out_s)]
    return out_s, out_t


def _time_range(stage, prims) -> tuple[float, float] | None:
    """(first, last) time code to spread frames over: the stage's authored range, else the prims' samples."""
    if stage.HasAuthoredTimeCodeRange():
        return float(stage.GetStartTimeCode()), float(stage.GetEndTimeCode())
    from ..usd.info import stage_info

    info = stage_info(stage)
    ranges = [c["frame_range"] for c in info["skinned_characters"] + info["point_caches"]
              if c["frame_range"] and any(_related(c["path"], p) for p in prims)]
    if not ranges:
        return None
    return min(r[0] for r in ranges), max(r[1] for r in ranges)


def choose_times(stage, prims, frames: str | None, count: int, label: str | None = None) -> np.ndarray:
    """Time codes to draw.

    ``frames`` (``--frames``, :func:`~hmc_usd.cli.options.parse_frame_spec`): ``None`` (``count``
    spread over the range), a range without a step ``"A:B"`` (``count`` spread over A..B), a
    stepped range ``"A:BxSTEP"`` / ``"A:B:STEP"`` (every STEP), or a list ``"t1,t2,..."``.
    Integer ranges give integer time codes.  A stepped range is counted before any array is
    built: more than :data:`MAX_FRAMES` is refused at once, however small the step.
    """
    from ..errors import bad_input
    from ..usd.stage import stage_label
    from .options import parse_frame_spec

    label = label or stage_label(stage)
    spec = parse_frame_spec(frames, lists=True) if frames is not None else None
    if isinstance(spec, np.ndarray):
        times = spec
    else:
        rng = _time_range(stage, prims)
        if spec is None:
            if rng is None:
                return np.array([0.0])
            lo, hi, step = rng[0], rng[1], None
        else:
            lo, hi, step = spec.start, spec.end, spec.step if spec.stepped else None  # A:B spreads --count
        if step is not None:
            n = np.floor((hi - lo) / step + 1e-9) + 1  # a float: 1e300 frames must not become an array
            if not n <= MAX_FRAMES:
                raise bad_input(f"--frames {frames} selects {n:.3g} frames; a preview draws at most {MAX_FRAMES}",
                                label)
            times = lo + step * np.arange(int(n))
        else:
            integer = float(lo).is_integer() and float(hi).is_integer()
            n = min(count, int(hi - lo) + 1) if integer else count
            times = np.linspace(lo, hi, n)
            if integer:
                times = np.round(times)
    times = np.unique(times)
    if len(times) == 0 or not np.isfinite(times).all():
        raise bad_input(f"--frames selects no time codes: {frames!r}")
    if len(times) > MAX_FRAMES:
        raise bad_input(f"--frames selects {len(times)} frames; a preview draws at most {MAX_FRAMES}", label)
    return times


def read_frames(stage, path: str, times, label: str | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """Posed points of one prim at ``times``, through the project's readers.

    Returns ``(frames (T, V, 3) float64 canonical frame — metres, Y-up —, faces (F, 3) int64, how)``
    with ``how`` one of ``"skinned"``, ``"point cache"``, ``"rest"``.
    A SkelRoot (or a prim under one) whose skeleton has an animation is skinned by UsdSkel
    (:func:`read_source`; meshes whose skinning a result layer blocked follow their own
    time-sampled points); a prim with time-sampled points or transforms is a point cache; anything
    else is drawn static, in its rest (bind) pose.
    """
    from pxr import UsdGeom, UsdSkel

    from ..errors import bad_input
    from ..usd import read_source as rs
    from ..usd.read_skel import animated_bindings
    from ..usd.read_target import read_target
    from ..usd.stage import stage_label

    label = label or stage_label(stage)
    prim = stage.GetPrimAtPath(path) if str(path).startswith("/") else None
    if prim is None or not prim.IsValid():
        raise bad_input("prim not found", label, str(path))
    root = prim if prim.IsA(UsdSkel.Root) else rs._skel_root_ancestor(prim)
    if root is not None and animated_bindings(UsdSkel.Cache(), UsdSkel.Root(root)):
        how = "skinned"
        read = lambda t: rs.read_source(stage, str(root.GetPath()), frames=(t, t))  # noqa: E731
    else:
        meshes = rs._mesh_prims(prim)
        animated = any(
            UsdGeom.Mesh(m).GetPointsAttr().GetNumTimeSamples() > 1 or len(set(rs._xform_time_samples(m))) > 1
            for m in meshes
        )
        if not animated:
            tgt = read_target(stage, str(path))
            return np.repeat(tgt.rest_vertices[None], len(times), axis=0), tgt.faces, "rest"
        how = "point cache"
        read = lambda t: rs._read_point_cache(stage, prim, (t, t), label)  # noqa: E731
    chunks, faces = [], None
    for t in times:
        anim = read(float(t))
        chunks.append(anim.frames[0])
        faces = anim.faces
    return np.stack(chunks), faces, how


def _regular_file(path) -> None:
    """Refuse a FIFO, socket or device named like a stage before USD opens it (its open would block)."""
    import os
    import stat

    from ..errors import bad_input

    try:
        mode = os.stat(path).st_mode
    except OSError:
        return  # missing or unreadable: open_stage says so
    if not stat.S_ISREG(mode) and not stat.S_ISDIR(mode):
        raise bad_input("not a regular file (a FIFO, socket or device); preview reads USD files only", str(path))


def open_preview_stage(stage_path):
    """``(stage, label)`` to draw: the file itself, or a result layer alone composed over its input.

    A layer ``hmc-usd retarget -o`` writes holds only ``over``s of its input's prims, so on its own
    it has no meshes to draw: it is composed (in memory, nothing written) over the input it records
    (:func:`~hmc_usd.usd.stage.open_result_over_input`, as ``hmc-usd info`` does); a recorded input
    that is not there is one line saying where it should be and what to do.  ``label`` names the
    given file in messages.
    """
    from ..usd.stage import open_result_over_input, stage_label

    _regular_file(stage_path)
    stage, _ = open_result_over_input(stage_path)
    return stage, stage_label(stage)  # the result layer's path when composed


def parse_ground_truth(spec: str) -> tuple[str, str | None]:
    """``LAYER[:PRIM]`` → (layer path, prim path or None); PRIM starts with ``/``."""
    k = spec.rfind(":/")
    if k > 0:
        return spec[:k], spec[k + 1 :]
    return spec, None


def _short(path: str) -> str:
    return path.rstrip("/").rsplit("/", 1)[-1] or path


@click.command("preview")
@click.argument("stage_path", metavar="STAGE_OR_SHOT", type=click.Path(path_type=Path, dir_okay=False))
@output_opt(required=True, type=click.Path(path_type=Path, dir_okay=False),
            help="out.png (contact sheet: a column per frame) or out.gif (one picture per frame).")
@click.option("--source", "-s", "sources", multiple=True,
              help="Source prim (repeatable; default: the provenance's source, else the stage's animated sources).")
@click.option("--target", "-t", "targets", multiple=True,
              help="Target prim (repeatable; default: the provenance's target, else every point cache).")
@frames_opt("Time codes to draw: a range (--count frames spread over A:B, every STEP with one) or a list "
            "(default: --count frames spread over the stage's range).", lists=True)
@click.option("--count", default=6, show_default=True, type=click.IntRange(1, MAX_FRAMES),
              help="Frames spread over the range.")
@click.option("--ground-truth", "ground_truth", default=None, metavar="LAYER[:PRIM]",
              help="Colour the target by its per-vertex distance to this animation (same vertex count; "
                   "PRIM defaults to the target's path, else the layer's one source).")
@click.option("--views", default="front,side", show_default=True, help="Comma-separated: front, side, top.")
@click.option("--size", default=200, show_default=True, type=click.IntRange(64, 1024), help="Panel height (pixels).")
@click.option("--scale", "scale", type=click.Choice(["row", "shared"]), default="row", show_default=True,
              help="row: each row (character) at its own scale, its panel's height in its title ('panel 2.7 m'); shared: one scale "
                   "for every panel (sizes compare across rows).")
@click.option("--title", default=None, help="Caption above the pictures (default: the stage's file name).")
@click.option("--fps", default=8.0, show_default=True, type=click.FloatRange(0.5, 60), help="GIF playback rate.")
@overwrite_opt
@quiet_option("No summary line (errors and warnings still print).")
def preview_cmd(stage_path, output, sources, targets, frames, count, ground_truth, views, size, scale,
                title, fps, overwrite, quiet):
    """Draw the source and the retargeted target of STAGE_OR_SHOT at a few frames.

    \b
    $ hmc-usd retarget shot.usda -t /World/Char --shot shot_char.usda
    $ hmc-usd preview shot_char.usda -o char.png
    $ hmc-usd preview shot_char.usda -o char.gif --frames 1:120x4
    $ hmc-usd preview shot_char.usda -o err.png --ground-truth gt.usda:/World/Char
    $ hmc-usd preview char.hmc.usdc -o char.png   # a result layer: composed over its input

    Each row (a character) has its own scale, its panel's height in its title ("panel 2.7 m": the posed
    frames' extent, not the character's height): a 1.8 m source and a 4.5 m target both fill their panels (--scale shared: one scale).  The picture is checked before drawing: at most
    40 million pixels (every GIF picture counted).
    """
    from ..errors import bad_input
    from ..render import VIEWS, PictureTooLarge, contact_sheet
    from ..usd.stage import open_stage, stage_label

    _check_output(output, overwrite)
    view_list = tuple(v.strip() for v in views.split(",") if v.strip())
    unknown = [v for v in view_list if v not in VIEWS]
    if not view_list or unknown:
        raise bad_input(f"--views must list some of {', '.join(VIEWS)}, got {views!r}")
    gt_layer, gt_prim = parse_ground_truth(ground_truth) if ground_truth else (None, None)
    if gt_layer:
        _regular_file(gt_layer)
    gt_stage = open_stage(gt_layer) if gt_layer else None

    stage, label = open_preview_stage(stage_path)
    src, tgt = default_prims(stage, sources, targets)
    if not src and not tgt:
        raise bad_input("nothing to draw: no animated source or target found (name them with --source/--target)",
                        label)
    if gt_stage is not None and len(tgt) != 1:
        raise bad_input(f"--ground-truth needs exactly one target, found {len(tgt)} (choose one with --target)",
                        label)
    times = choose_times(stage, src + tgt, frames, count, label)

    rows = []
    _, prov_targets = provenance_prims(stage)
    for kind, paths in (("source", src), ("target", tgt)):
        for p in paths:
            fr, fa, how = read_frames(stage, p, times, label)
            role = "result" if kind == "target" and p in prov_targets and how != "rest" else kind
            rows.append((f"{role} {_short(p)}" + (" (rest)" if how == "rest" else ""), fr, fa))
    errors = None
    summary = ""
    if gt_stage is not None:
        from ..eval.metrics import mesh_height, vertex_errors
        from ..usd.read_source import find_sources

        gt_label = stage_label(gt_stage)
        if gt_prim is None:
            if gt_stage.GetPrimAtPath(tgt[0]):
                gt_prim = tgt[0]
            else:
                found = find_sources(gt_stage)
                if len(found) != 1:
                    raise bad_input(f"ground truth: name its prim as LAYER:PRIM ({len(found)} animated prims, "
                                    f"and none at {tgt[0]})", gt_label)
                gt_prim = found[0]
        gt_frames, gt_faces, _ = read_frames(gt_stage, gt_prim, times)
        result = rows[-1][1]
        if gt_frames.shape[1] != result.shape[1]:
            raise bad_input(f"ground truth has {gt_frames.shape[1]} vertices, target {tgt[0]} has "
                            f"{result.shape[1]}", gt_label, gt_prim)
        height = mesh_height(gt_frames[0])
        err = vertex_errors(result, gt_frames, height) * 100.0  # (T, V), ×10⁻² of the height
        rows.append((f"ground truth {_short(gt_prim)}", gt_frames, gt_faces))
        errors = [None] * (len(rows) - 2) + [err, None]
        summary = f", mean error {err.mean():.2f} ×10⁻² of the height (max {err.max():.2f})"
    try:
        contact_sheet(rows, output, frame_labels=[f"t = {t:g}" for t in times], views=view_list, errors=errors,
                      error_label="distance / target height (×10⁻²)", panel_height=size, fps=fps,
                      title=Path(label).name if title is None else title, scale=scale)
    except PictureTooLarge as exc:  # found before any panel is drawn
        raise bad_input(f"{exc} (--frames/--count, --views, --size)", str(output)) from None
    if not quiet:
        from ..usd.info import plural

        click.echo(f"{output}: {plural(len(rows), 'row')} × {plural(len(times), 'frame')} × "
                   f"{plural(len(view_list), 'view')}{summary}")
