"""``hmc-usd coarsen``: write a target's coarsening hierarchy as inspectable USD variants.

Imports pxr, numpy and scipy only (no torch).
"""

from __future__ import annotations

from pathlib import Path

import click

from .options import check_output_path, emit, json_opt, output_opt, overwrite_opt, quiet_opt


@click.command("coarsen")
@click.argument("stage_path", metavar="STAGE", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--prim", "-p", required=True, help="Prim path of the mesh / character (every Mesh under it).")
@click.option("--levels", "-k", type=click.IntRange(0, 10), default=3, show_default=True,
              help="Number of coarsening steps K.")
@click.option("--ratio", "-r", type=click.FloatRange(0.0, 1.0, min_open=True), default=0.6, show_default=True,
              help="Fraction of faces kept per level.")
@output_opt(type=click.Path(path_type=Path, dir_okay=False), required=True,
            help="Output layer (.usda / .usdc / .usd).")
@overwrite_opt
@quiet_opt
@json_opt
def coarsen_cmd(stage_path, prim, levels, ratio, output, overwrite, quiet, as_json):
    """Coarsen PRIM of STAGE K times and write level0..levelK and the lifted-back mesh as variants.

    The output holds a copy of PRIM (canonical frame: Y-up, metres) with the
    variant set ``hmcCoarsen`` = {level0, …, levelK, lifted}; ``lifted`` is level
    K carried back to full resolution through the A_inv maps (primvar
    ``hmc:liftError`` = per-vertex error in metres).

    \b
    $ hmc-usd coarsen hero.usda --prim /World/Hero -o hero_coarsen.usda
    $ usdview hero_coarsen.usda    # switch the hmcCoarsen variant
    """
    from ..usd.coarsen_variants import write_coarsen_variants
    from ..usd.stage import open_stage

    check_output_path(output, overwrite)

    summary = write_coarsen_variants(open_stage(stage_path), prim, output, levels=levels, ratio=ratio)
    emit(summary, as_json, quiet, [
        f"{summary['prim']}: vertices per level {' -> '.join(map(str, summary['vertices']))}; "
        f"lifted-back Chamfer {summary['chamfer_pct_height']:.3f}% / Hausdorff "
        f"{summary['hausdorff_pct_height']:.3f}% of height; wrote {summary['output']} "
        f"(variant set hmcCoarsen: {', '.join(summary['variants'])})"])
