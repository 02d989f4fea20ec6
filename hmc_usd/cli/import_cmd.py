"""``hmc-usd import``: a rigged, animated glTF character as a UsdSkel character (and its unrigged copy).

Imports pxr and numpy only (no torch).
"""

from __future__ import annotations

from pathlib import Path

import click

from .options import emit, json_opt, output_opt, overwrite_opt, quiet_opt


@click.command("import")
@click.argument("src", metavar="FILE", type=click.Path(path_type=Path, dir_okay=False))
@output_opt(type=click.Path(path_type=Path, dir_okay=False), required=True,
            help="The UsdSkel character (.usda / .usdc / .usd).")
@click.option("--target-copy", "target", type=click.Path(path_type=Path, dir_okay=False),
              help="Also write the meshes unrigged, in the bind pose, at /World/<Name>_Target (a retarget target).")
@click.option("--fps", type=click.FloatRange(0.0, 1000.0, min_open=True), default=30.0, show_default=True,
              help="Frames per second each clip is sampled at (time codes = frames).")
@click.option("--clip", help="The clip bound by default (its glTF name; default: the file's first). Every clip is "
                             "written, selectable by the SkelRoot's variant set 'clip'; the stage's time range is "
                             "the bound clip's (switching the variant leaves it).")
@click.option("--name", help="Prim name of the character (default: the file name).")
@click.option("--check", is_flag=True,
              help="Afterwards compare UsdSkel's skinning of the output with the glTF file's own at 3 frames of "
                   "every clip; exit 1 when any vertex is off by more than 1e-5 of the height.")
@overwrite_opt
@quiet_opt
@json_opt
def import_cmd(src, output, target, fps, clip, name, check, overwrite, quiet, as_json):
    """Write the glTF / GLB character FILE as a UsdSkel character.

    Meshes, skeleton (every skinned joint and animated node), skinning, every clip (a
    SkelAnimation each, chosen by the variant set ``clip`` on the SkelRoot) and meshes
    parented to bones (rigid props, bound to their bone).  The posed vertices equal the
    file's own skinning (``--check`` measures it).

    \b
    $ hmc-usd import robot.glb -o robot.usda --target-copy robot_target.usda
    $ hmc-usd import hero.glb -o hero.usdc --clip Walk --check
    """
    import logging
    import time

    from ..errors import HmcError
    from ..usd.from_gltf import write_import
    from ..usd.gltf_check import check_import

    log = logging.getLogger("hmc_usd")
    t0 = time.perf_counter()  # write_import checks the outputs before it reads anything
    summary = write_import(src, output, target, fps=fps, clip=clip, overwrite=overwrite, name=name)
    log.info("import: read %s and wrote %s in %.2f s", src, ", ".join(p for p in (summary["output"], summary["target"])
                                                                     if p), time.perf_counter() - t0)
    clips = f"{len(summary['clips'])} clips" if summary["clips"] else "no clip (the bind pose)"
    up = (f"up {summary['up']} (from {summary['upFrom']})" if summary["upFrom"] != "the longest extent"
          else "up not told by the rig (no hips and head joints); written +Y up, as glTF is")
    lines = [f"{summary['prim']}: {summary['joints']} joints, {summary['meshes']} meshes "
             f"({summary['rigidMeshes']} rigid), {summary['vertices']} vertices, {clips}; {up}; wrote {summary['output']}"]
    if summary["target"]:
        lines.append(f"{summary['targetPrim']}: unrigged copy in the bind pose; wrote {summary['target']}")
    if summary["upFrom"] != "the longest extent" and summary["up"] != "+Y":
        log.warning("%s: the character's head is %s of its hips, not +Y as glTF wants: it may lie on its side or back",
                    src, summary["up"])
    if summary["zeroWeightVertices"]:
        log.warning("%s: %d vertices have no joint weight (glTF and UsdSkel both collapse them to the origin)",
                    src, summary["zeroWeightVertices"])
    if check:
        t0 = time.perf_counter()
        result = check_import(src, output)
        summary["check"] = result
        log.info("import: checked %d frames in %.2f s", result["frames"], time.perf_counter() - t0)
        over = (f"{result['frames']} frames of {len(result['clips'])} clips" if summary["clips"]
                else "the bind pose")
        lines.append(f"check: largest distance to the glTF file's own skinning {result['max_rel']:.2e} of the "
                     f"height over {over}")
    emit(summary, as_json, quiet, lines)
    if check and not summary["check"]["max_rel"] <= 1e-5:
        raise HmcError(f"{output}: posed vertices differ from {src}'s own skinning by "
                       f"{summary['check']['max_rel']:.2e} of the height (more than 1e-5)")
