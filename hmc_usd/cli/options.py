"""Options and helpers shared by several commands.

* ``--quiet`` / ``--json``: ``retarget``, ``eval``
* ``--frames A:B[:step]``: ``retarget``
* :func:`progress_bar`: a tqdm bar over frames on stderr, silent under ``--quiet``.
"""

from __future__ import annotations

import contextlib
import json
import sys

import click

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
