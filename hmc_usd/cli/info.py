"""``hmc-usd info STAGE``: what a stage holds (characters, meshes, animation, units).

Imports only pxr (no torch), so it starts fast.
"""

from __future__ import annotations

import json

import click

from .options import json_opt


@click.command("info")
@click.argument("stage_path", metavar="STAGE", type=click.Path(dir_okay=False))
@json_opt
def info_cmd(stage_path, as_json):
    """Summarise STAGE: skinned characters, point caches, meshes, frames, units.

    A result layer of `hmc-usd retarget` (overs only) is composed over the input it
    records, and summarised as that composed stage (as its shot layer would show it).

    \b
    $ hmc-usd info shot.usda
    $ hmc-usd info shot.hmc.usdc        # a result layer: composed over its input
    $ hmc-usd info shot.usda --json | jq '.skinned_characters[].path'
    """
    import logging

    from ..usd.info import format_info, stage_info
    from ..usd.stage import MissingInputError, open_result_over_input, open_stage

    try:
        stage, over = open_result_over_input(stage_path)
    except MissingInputError as exc:  # still worth a look: the layer alone, said to be that
        logging.getLogger("hmc_usd").warning("%s; showing the layer alone", exc)
        stage, over = open_stage(stage_path), None
    info = stage_info(stage, composed_over=over)
    if as_json:
        click.echo(json.dumps(info, indent=2, sort_keys=True))
    else:
        click.echo(format_info(info))
