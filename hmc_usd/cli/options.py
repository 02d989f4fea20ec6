"""Options and helpers shared by several commands.

* ``--quiet`` / ``--json``: ``retarget``, ``eval``, ``batch``
* ``--overwrite``: ``retarget``, ``coarsen``, ``batch``
* ``--frames A:B[:step]``: ``retarget``
* :func:`progress_bar`: a tqdm bar over frames on stderr, silent under ``--quiet``.
"""

from __future__ import annotations

import contextlib
import json
import sys

import click

overwrite_opt = click.option("--overwrite", is_flag=True, help="Replace existing output files.")


def check_output_path(path, overwrite: bool, what: str = "output") -> None:
    """Refuse an output path before any work: bad suffix, existing file, missing or read-only directory.

    The directory's permission bits are checked besides ``os.access``, which is
    always true for root: a read-only folder (shared data) stays untouched.
    """
    import os
    import stat
    from pathlib import Path

    from ..errors import BadInputError

    path = Path(path)
    if path.suffix.lower() not in (".usdc", ".usda", ".usd"):
        raise BadInputError(f"{path}: {what} must end in .usdc, .usda or .usd")
    if path.is_dir():
        raise BadInputError(f"{path}: {what} is a directory")
    if path.exists() and not overwrite:
        raise BadInputError(f"{path}: {what} exists; pass --overwrite to replace it")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise BadInputError(f"{path}: {what} directory {parent} does not exist")
    if not os.access(parent, os.W_OK) or not parent.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH):
        raise BadInputError(f"{path}: {what} directory {parent} is not writable")


quiet_opt = click.option("-q", "--quiet", is_flag=True, help="No progress bar or summary text.")
json_opt = click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout (for pipelines).")


@contextlib.contextmanager
def progress_bar(total: int | None, desc: str, quiet: bool):
    """Yield ``update(done, total)`` feeding a tqdm bar (a no-op when quiet)."""
    if quiet:
        yield lambda done, total=None: None
        return
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, leave=False, dynamic_ncols=True)

    def update(done, total=None):
        if total is not None and bar.total != total:
            bar.total = total
        bar.n = done
        bar.refresh()

    try:
        yield update
    finally:
        bar.close()


def emit(summary: dict, as_json: bool, quiet: bool, lines) -> None:
    """Print the summary as JSON, or the human lines unless quiet."""
    if as_json:
        click.echo(json.dumps(summary, indent=2, sort_keys=True))
    elif not quiet:
        for line in lines:
            click.echo(line)
