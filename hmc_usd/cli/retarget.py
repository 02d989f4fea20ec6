"""``hmc-usd retarget``: the main job."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import click

from ..geometry.skinning import DEFAULT_TOP_K
from ..usd.info import plural
from .options import (allow_missing_layers_opt, check_distinct, check_output_path, emit, frames_opt, json_opt,
                      output_opt, overwrite_opt, progress_bar, quiet_opt)

#: How the timings of Result.timings are named in the INFO log (-v).
_STEP_NAMES = {"read": "read stage, source and target", "load": "load method", "setup": "method setup",
               "humanoid": "humanoid check (in setup)", "route": "route decision (in setup)",
               "frames": "method per-frame work",
               "rig": "method final rig and detail", "method": "method total", "write": "write layers",
               "skin": "skin points (in write)", "export": "export files (in write)"}


def _default_output(stage_path: Path, label: str | None = None) -> Path:
    # Path.stem drops only the extension: shot.v002.usda -> shot.v002.hmc.usdc;
    # with several targets each name carries its target's: shot.Tall.hmc.usdc.
    return stage_path.with_name(stage_path.stem + (f".{label}" if label else "") + ".hmc.usdc")


def _outputs(stage_path: Path, targets, output, shot):
    """(output, shot) per target; with several targets -o / --shot must hold ``{target}``."""
    from ..api import target_labels
    from ..errors import BadInputError

    if len(targets) == 1:
        return [(output or _default_output(stage_path), shot)]
    for opt, value in (("-o/--output", output), ("--shot", shot)):
        if value is not None and "{target}" not in str(value):
            raise BadInputError(f"{value}: with several --target, {opt} must contain {{target}} "
                                f"(replaced by each target's name)")
    labels = target_labels(targets)
    return [(Path(str(output).replace("{target}", lab)) if output else _default_output(stage_path, lab),
             Path(str(shot).replace("{target}", lab)) if shot else None) for lab in labels]


def _check_paths(stage_path, output, shot, rig, overwrite):
    """Refuse unusable or clashing output paths before any work."""
    check_output_path(output, overwrite, "output")
    if shot:
        check_output_path(shot, overwrite, "shot layer")
        if shot.resolve() == output.resolve():
            from ..errors import BadInputError

            raise BadInputError(f"{shot}: the shot layer cannot be the result layer")
    if rig:
        from ..usd.write import _default_sibling

        check_output_path(_default_sibling(output, "rig"), overwrite, "rig layer")
        if shot:
            check_output_path(_default_sibling(shot, "rig"), overwrite, "rig shot layer")
    from ..usd.write import _default_sibling

    check_distinct({"result layer": output, "rig layer": _default_sibling(output, "rig") if rig else None,
                    "shot layer": shot, "rig shot layer": _default_sibling(shot, "rig") if rig and shot else None})
    for p in filter(None, (output, shot)):
        if stage_path.exists() and p.resolve() == stage_path.resolve():
            from ..errors import BadInputError

            raise BadInputError(f"{p}: refusing to overwrite the input stage")


@click.command("retarget")
@click.argument("stage_path", metavar="STAGE", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--target", "-t", "targets", required=True, multiple=True,
              help="Prim path of the unrigged target (every Mesh under it).  Repeat it to retarget the same "
                   "source onto several targets in one run (the source is read and encoded once).")
@click.option("--source", "-s", default=None, help="SkelRoot or point-cache prim of the source (auto when only one).")
@frames_opt("Time codes to retarget (default: the stage's range).")
@click.option("--source-rest-time", default=None, metavar="TIME|default",
              help="Point-cache sources: the time code whose points are the source's rest, or 'default' "
                   "(its authored default points). Default: the authored default points when every mesh has "
                   "them (as a layer written by hmc-usd does), else the first frame.")
@click.option("--method", "-m", default=None, help="hmc (default: the shipped weights), nn-transfer or rest-pose.")
@click.option("--weights", type=click.Path(path_type=Path, dir_okay=False), default=None,
              envvar="HMC_USD_WEIGHTS", show_envvar=True,
              help="hmc only: a checkpoint from `hmc-usd train` (e.g. fine-tuned with --data) instead of the "
                   "shipped weights (the variable is ignored by the other methods).")
@click.option("--option", "-O", "method_opts", multiple=True, metavar="KEY=VALUE",
              help="A method option (repeatable; the last of a key wins), as `hmc-usd eval`'s NAME:key=value: e.g. "
                   "-O builds=false, -O centring=box; values read as JSON where they can be. `python -c \"import "
                   "hmc_usd; print(hmc_usd.method_options('hmc'))\"` lists them (weights and detail have their "
                   "own flags here).")
@click.option("--detail/--no-detail", default=None,
              help="hmc only (default on): add the source motion its part rig misses to the points "
                   "(detail transfer); --no-detail writes the LBS rig alone, so points and --rig agree exactly.")
@output_opt(type=click.Path(path_type=Path, dir_okay=False), default=None,
            help="Result layer (default: <stem>.hmc.usdc next to STAGE, with several targets "
                 "<stem>.<target name>.hmc.usdc; .usda allowed).  With several targets it must contain {target}.")
@click.option("--rig", is_flag=True,
              help="Also write the result as a UsdSkel rig in its own layer <out stem>.rig<ext> "
                   "(and <shot stem>.rig<ext> with --shot); pick one layer per shot.")
@click.option("--shot", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Also write a shot layer sublayering [result, STAGE] (with several targets: contains {target}): "
                   "the file to open in usdview or a DCC.")
@click.option("--absolute-paths", is_flag=True,
              help="Name STAGE by its absolute path in the shot layers and in the result's record of its input "
                   "(default: relative to each layer's folder, so a folder moved as a whole keeps working).")
@click.option("--top-k", default=DEFAULT_TOP_K, show_default=True, type=click.IntRange(1, 16),
              help="Part influences kept per vertex in the primvars and the rig (the methods keep 8, so the "
                   "default rig reproduces the point cache).")
@overwrite_opt
@allow_missing_layers_opt
@quiet_opt
@json_opt
def retarget_cmd(stage_path, targets, source, frames, source_rest_time, method, weights, method_opts, detail, output,
                 rig, shot, absolute_paths, top_k, overwrite, allow_missing_layers, quiet, as_json):
    """Retarget the animation in STAGE onto the unrigged target prim; write a new layer.

    \b
    $ hmc-usd retarget shot.usda --target /World/Char
    $ hmc-usd retarget shot.usda -t /World/Char --rig --shot shot_char.usda -o char.hmc.usdc
    $ hmc-usd retarget shot.usda -t /World/Tall -t /World/Child -o out/{target}.hmc.usdc
    $ hmc-usd retarget shot.usda -t /World/Char -O builds=false -O centring=box

    The request (prims, method, options) is checked before the output paths, and both
    before any work.  -v / -vv (here or before the command) log the steps and timings.
    """
    from ..api import build_method, check_request, method_options, retarget, retarget_many
    from ..methods import DEFAULT_METHOD

    t_start = time.perf_counter()
    method = method or DEFAULT_METHOD
    method_options(method)  # an unknown --method is named first (before "--weights is for hmc")
    options = _parse_options(method, method_opts)
    from_env = click.get_current_context().get_parameter_source("weights") == click.core.ParameterSource.ENVIRONMENT
    if weights is not None and from_env and method != "hmc":
        weights = None  # $HMC_USD_WEIGHTS names hmc's weights; another method has none
    if weights is not None:
        from ..errors import BadInputError

        if method != "hmc":
            raise BadInputError(f"--weights is for --method hmc, not {method}")
        if not weights.is_file():
            raise BadInputError(f"{weights}: no such checkpoint file" + (" ($HMC_USD_WEIGHTS)" if from_env else ""))
    if detail is not None:
        from ..errors import BadInputError

        if method != "hmc":
            raise BadInputError(f"--detail / --no-detail are for --method hmc, not {method}")
        options["detail"] = detail
    if source_rest_time is not None and source_rest_time.strip().lower() != "default":
        try:
            source_rest_time = float(source_rest_time)
        except ValueError:
            from ..errors import BadInputError

            raise BadInputError(f"--source-rest-time {source_rest_time!r}: expected a time code or 'default'") from None
    # The request first: a typo'd prim or method is named as such, also when the outputs exist.
    stage = check_request(str(stage_path), targets, source=source, method=method, method_options=options or None,
                          weights=weights, rig=rig, allow_missing_layers=allow_missing_layers)
    t_load = time.perf_counter()
    built = build_method(method, options or None, weights)  # every option's value too, before the outputs
    load_seconds = time.perf_counter() - t_load
    plan = _outputs(stage_path, targets, output, shot)
    seen = {}
    for output, shot in plan:
        _check_paths(stage_path, output, shot, rig, overwrite)
        for p in filter(None, (output, shot)):
            if p.resolve() in seen:
                from ..errors import BadInputError

                raise BadInputError(f"{p}: two targets would write the same file")
            seen[p.resolve()] = True

    label = targets[0] if len(targets) == 1 else f"{len(targets)} targets"
    with progress_bar(None, f"retarget {label}", quiet or as_json) as update:
        kwargs = dict(source=source, frames=frames, method=built, method_options=options or None,
                      progress=update, rig=rig, source_rest_time=source_rest_time,
                      allow_missing_layers=allow_missing_layers)
        results = ([retarget(str(stage_path), targets[0], **kwargs)] if len(targets) == 1
                   else retarget_many(str(stage_path), targets, **kwargs))
    for result in results:  # the method was built here, before the outputs were checked
        result.timings["load"] = load_seconds
    del stage  # held until the retarget opened the stage again: its layers stayed loaded
    summaries, lines = [], []
    for result, (output, shot) in zip(results, plan):
        written = result.write(output, rig=rig, top_k=top_k, shot_path=shot, overwrite=overwrite,
                               absolute_paths=absolute_paths)
        summary, text = _summary(stage_path, output, shot, rig, weights, result, written,
                                 time.perf_counter() - t_start)
        summaries.append(summary)
        lines += text
    total = time.perf_counter() - t_start
    log = logging.getLogger(__name__)
    for summary in summaries:
        for note in summary.get("notes", ()):
            log.log(logging.WARNING if note["level"] == "warning" else logging.INFO, "%s: %s",
                    summary["output"], note["text"])
    for result in results:
        for step in _STEP_NAMES:
            if step in result.timings:
                log.info("%s: %.3f s", _STEP_NAMES.get(step, step), result.timings[step])
    log.info("total: %.3f s", total)
    if len(plan) == 1:
        emit(summaries[0], as_json, quiet, lines)
        return
    emit({"input": str(stage_path), "results": summaries, "seconds": {"total": round(total, 4)}}, as_json, quiet,
         lines + [f"{len(plan)} targets in {total:.2f} s"])


def _parse_options(method: str, items) -> dict:
    """``-O KEY=VALUE`` items → method options (values as JSON where they parse, else text); an item without
    ``=``, an option ``method`` does not take, or one with its own flag (weights, detail) is bad input."""
    from ..api import method_options
    from ..errors import BadInputError
    from ..api import option_value

    known = method_options(method)
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise BadInputError(f"--option {item!r}: expected KEY=VALUE")
        if method == "hmc" and key in ("weights", "checkpoint", "detail"):
            raise BadInputError(f"--option {key}: use --{'weights' if key != 'detail' else 'detail / --no-detail'}")
        takes = sorted(set(known) - {"weights", "checkpoint", "detail"})
        if key not in takes:
            raise BadInputError(f"--option {key}: {method} has no option {key!r} "
                                f"(it takes {', '.join(takes) if takes else 'none'})")
        out[key] = option_value(value)
    return out


def _summary(stage_path, output, shot, rig, weights, result, written, total):
    """The JSON summary and the text lines of one written result."""
    summary = {
        "input": str(stage_path),
        "output": str(output),
        "shot": str(shot) if shot else None,
        "rig": bool(rig),
        "source": result.source.prim_path,
        "target": result.target.prim_path,
        "method": result.method,
        "frames": [float(result.times[0]), float(result.times[-1])],
        "frame_count": int(len(result.times)),
        "target_vertices": int(result.vertex_count),
        "target_meshes": len(result.target.meshes),
        "parts": int(result.part_weights.shape[1]),
        "weights": str(weights) if weights is not None else None,
        "seconds": {**{k: round(v, 4) for k, v in result.timings.items()}, "total": round(total, 4)},
    }
    if isinstance(written, dict):
        summary["written"] = {k: v for k, v in written.items() if isinstance(v, (str, int, float, list))}
    # what hmc did differently from a plain retarget: in the summary, and as notes that say what it
    # means for the result and what to do (logged: a warning when it matters, else INFO, -v)
    info = dict(getattr(result.output, "info", None) or {})
    if info.get("fallback") not in (None, "none"):
        summary["fallback"] = str(info["fallback"])
    rests = {who: str(info[key]) for who, key in (("source", "sourceRest"), ("target", "targetRest")) if key in info}
    if rests:
        summary["rest"] = rests
    if info.get("heads") == "builds head":
        summary["heads"] = "builds head"
    if info.get("jointRefinement") is not None:
        summary["jointRefinement"] = str(info["jointRefinement"])
    if isinstance(info.get("route"), dict) and info["route"].get("path"):
        summary["route"] = str(info["route"]["path"])
    notes = status_notes(info, output)
    if notes:
        summary["notes"] = notes
    lines = [
        f"{result.source.prim_path} -> {result.target.prim_path} [{result.method}]: "
        f"{plural(len(result.times), 'frame')} x {plural(result.vertex_count, 'vertex', 'vertices')} in {total:.2f} s",
        "wrote " + ", ".join(str(written[k]) for k in ("result", "rig", "shot", "shot_rig") if written.get(k)),
    ]
    if not shot:
        lines.append(f"view it: hmc-usd preview {output} -o {Path(output).with_suffix('.png').name}; "
                     f"for usdview or a DCC add --shot SHOT.usda (the result over {Path(stage_path).name})")
    if rig and isinstance(written, dict) and "rig_max_error" in written:
        # The rig holds top-k LBS only; the points may carry more (hmc's detail transfer).
        lines.append(f"rig layer: at most {written['rig_max_error']:.3g} m from the points"
                     + (" (hmc detail transfer; --no-detail makes them agree)"
                        if getattr(result.output, "detail", None) is not None else ""))
    return summary, lines


def status_notes(info: dict, output) -> list:
    """What a method's ``info`` means for the result, as ``{"level", "text"}`` notes a TD can act on.

    ``level`` is ``"warning"`` when the result is not what was asked for (hmc fell back to
    another method), ``"info"`` for how the result was made when there is nothing to do about it
    but look (a rest not trusted, joint points not refined, the builds head).  Each text says what
    it means for the result and what to do.
    """
    preview = f"hmc-usd preview {output} -o check.png"
    route = info.get("route") if isinstance(info.get("route"), dict) else {}
    notes = []
    if info.get("fallback") not in (None, "none"):
        reason = info.get("fallbackReason", "not humanoid")
        notes.append({"level": "warning", "text": (
            f"hmc fell back to {info['fallback']} ({reason}): the points are {info['fallback']}'s transfer of "
            f"the source's parts, not the HMC network's; check them with `{preview}` (--method {info['fallback']} "
            "asks for it directly; in Python, method_options={'fallback': False} keeps the network)")})
    untrusted = [who for who, key in (("source", "sourceRest"), ("target", "targetRest"))
                 if str(info.get(key, "")).startswith("not trusted")]
    if untrusted:
        whose = " and ".join(untrusted)
        notes.append({"level": "info", "text": (
            f"the {whose}'s rest pose could not be read reliably, so the two rests were not aligned: the result "
            f"is right when both characters are delivered in the same rest (T-pose to T-pose); otherwise the "
            f"arms may keep the target's rest angle: check with `{preview}`, or deliver the target in the "
            "source's rest pose")})
    reposed = [f"{who} {info[key]}" for who, key in (("source", "sourceRest"), ("target", "targetRest"))
               if str(info.get(key, "")).startswith("re-posed")]
    if reposed:
        notes.append({"level": "info", "text": (
            f"rest: {', '.join(reposed)}: delivered in another rest than the model's, re-posed into it before "
            "skinning; nothing to do")})
    if info.get("heads") == "builds head":
        notes.append({"level": "info", "text": (
            "skinned by the builds head (a build of pieces in the pair; both characters take it): nothing to do")})
    if route.get("path") == "copy":
        notes.append({"level": "info", "text": (
            "the target lies on the source's own surface (a copy, or the same surface re-tessellated): the source's "
            "own rig and detail were copied onto it, which is exact there; nothing to do")})
    refinement = str(info.get("jointRefinement") or "")
    if refinement.startswith("not used: "):
        notes.append({"level": "info", "text": (
            f"joint points not refined ({refinement[len('not used: '):]}): the network's joint points are used as "
            "they are (the refinement is fitted on characters like the training ones); nothing to do")})
    return notes
