"""``hmc-usd data``: build the training-data cache, look at it, export the test sets.

Needs the ``train`` extra (``anny``) for ``build``; ``preview`` and
``export-testset`` read the cache only (they build what is missing when anny is there).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from .options import AliasOption, output_opt, quiet_option

#: ``--cache DIR``, shared by every ``data`` subcommand.
cache_opt = click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None,
                         help="Cache directory (default $HMC_DATA_DIR or <repo>/.cache/hmc_data).")
#: ``--seed N``: ``data preview``, ``data export-testset``.
seed_opt = click.option("--seed", type=int, default=0, show_default=True,
                        help="Random seed of the characters, poses and motions drawn (same seed, same output).")
#: ``--split``: ``data preview`` (one split); ``data build`` takes it repeatable.
_SPLITS = click.Choice(["train", "val", "test"])
_quiet_opt = quiet_option("No progress lines on stderr (the paths written still print on stdout).")


def _echo(msg: str, quiet: bool = False) -> None:
    if not quiet:
        click.echo(msg, err=True)


@click.group("data")
def data_cmd():
    """Training data: Anny humans, stylized characters, CMU poses, splits, test sets."""


@data_cmd.command("build")
@cache_opt
@click.option("--vertices", "target_vertices", type=int, default=2500, show_default=True,
              help="Working-mesh size per character.")
@click.option("--split", "splits_", multiple=True, type=_SPLITS,
              help="Only these splits (repeatable; default all).")
@click.option("--kind", "kinds", multiple=True, type=click.Choice(["human", "stylized"]),
              help="Only these character kinds (repeatable; default both).")
@click.option("--limit", type=int, default=None, help="At most this many characters per split and kind.")
@click.option("--no-poses", is_flag=True, help="Skip the pose bank.")
@quiet_option("No progress lines on stderr.")
def build_cmd(cache_dir, target_vertices, splits_, kinds, limit, no_poses, quiet):
    """Build the character cache and the pose bank (only what is missing)."""
    from ..data import splits
    from ..data.characters import build_cache, character_dir
    from ..data.poses import build_pose_bank, pose_bank_path, save_pose_bank

    names = []
    for split in splits_ or splits.SPLITS:
        for kind in kinds or ("human", "stylized"):
            names += splits.characters(split, kind)[:limit]
    t0 = time.time()
    build_cache(names, cache_dir, target_vertices,
                progress=lambda d, n, name: _echo(f"[{d}/{n}] {name} ({time.time() - t0:.0f} s)", quiet))
    _echo(f"characters: {len(names)} in {character_dir(cache_dir, target_vertices)}", quiet)
    if not no_poses:
        path = pose_bank_path(cache_dir)
        if not path.is_file():
            bank = build_pose_bank(progress=lambda c, n: _echo(f"clip {c}: {n} frames", quiet))
            save_pose_bank(bank, path)
        _echo(f"pose bank: {path}", quiet)


@data_cmd.command("preview")
@output_opt(type=click.Path(dir_okay=False), required=True, help="PNG contact sheet.")
@click.option("--split", default="train", type=_SPLITS, show_default=True, help="Split the samples are drawn from.")
@click.option("-n", "--samples", type=click.IntRange(1, None), default=8, show_default=True,
              help="Paired samples drawn (a row each).")
@seed_opt
@cache_opt
def preview_cmd(output, split, samples, seed, cache_dir):
    """Contact sheet of random paired samples: source pose, target rest, target ground truth."""
    from ..data.preview import contact_sheet
    from ..training.dataset import RetargetSamples

    ds = RetargetSamples(split, kinds=("paired",), seed=seed, cache_dir=cache_dir, skip_missing=True)
    contact_sheet(output, ds, count=samples, seed=seed)
    click.echo(output)


@data_cmd.command("export-testset")
@output_opt(type=click.Path(file_okay=False), default=None,
            help="Directory (default <repo>/.cache/testsets); gets one case set per --set (human/, stylized/, ...).")
@click.option("--set", "sets", multiple=True,
              type=click.Choice(["human", "stylized", "rest-pose", "rigid", "remesh", "creature"]),
              help="Which sets (repeatable; default human and stylized). rest-pose: random rest poses on both "
                   "sides; rigid: multi-piece rigid targets; remesh: re-tessellated targets "
                   "(hmc_usd/data/variant_sets.py); creature: procedural quadrupeds and snakes "
                   "(hmc_usd/data/creatures.py).")
@click.option("--case-count", "n_cases", cls=AliasOption, aliases=("--cases",), type=click.IntRange(1, None),
              default=None, help="Cases per set (default 12 for human/stylized, 8 for the others).")
@click.option("--frame-count", "n_frames", cls=AliasOption, aliases=("--frames",), type=click.IntRange(1, None),
              default=None, help="Frames per case (default 40 for human/stylized, 30 for the others).")
@seed_opt
@cache_opt
@_quiet_opt
def export_cmd(output, sets, n_cases, n_frames, seed, cache_dir, quiet):
    """Write the test split as USD case sets (manifest format of hmc_usd.eval.cases)."""
    from ..data.testset import default_testset_dir, export_testsets
    from ..data.variant_sets import SETS, export_variant_set

    out = Path(output) if output else default_testset_dir()
    sets = list(sets) or ["human", "stylized"]
    plain = [s for s in sets if s not in SETS and s != "creature"]
    if plain:
        for d in export_testsets(out, n_cases=n_cases or 12, n_frames=n_frames or 40, seed=seed, cache_dir=cache_dir,
                                 sets=plain):
            click.echo(str(d))
    for s in sets:
        if s in SETS:
            d = export_variant_set(out, s, n_cases=n_cases or 8, n_frames=n_frames or 30, seed=seed,
                                   cache_dir=cache_dir, progress=lambda m: _echo(m, quiet))
            click.echo(str(d))
    if "creature" in sets:
        from ..data.creatures import export_creature_set

        click.echo(str(export_creature_set(out, n_frames=n_frames or 30, progress=lambda m: _echo(m, quiet))))


@data_cmd.command("info")
@cache_opt
def info_cmd(cache_dir):
    """Counts per split (characters present in the cache, clips, frames)."""
    from ..data.splits import split_summary

    import json

    json.dump(split_summary(cache_dir), sys.stdout, indent=2)
    click.echo()
