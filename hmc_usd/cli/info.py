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

    \b
    $ hmc-usd info shot.usda
    $ hmc-usd info shot.usda --json | jq '.skinned_characters[].path'
    """
    from ..usd.info import format_info, stage_info
    from ..usd.stage import open_stage

    info = stage_info(open_stage(stage_path))
    if as_json:
        click.echo(json.dumps(info, indent=2, sort_keys=True))
    else:
        click.echo(format_info(info))
