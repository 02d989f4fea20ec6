"""Options and helpers shared by several commands.

* ``--quiet``: ``retarget``, ``eval``, ``preview``, ``batch``; ``--json``: ``retarget``, ``eval``, ``batch``
* ``--overwrite``: ``retarget``, ``coarsen``, ``batch``, ``preview`` (its own output check: images, not layers);
  :func:`check_output_path`: ``retarget``, ``coarsen``; :func:`check_distinct`: ``retarget``
* ``--frames A:B[:step]``: ``retarget``
* ``--allow-missing-layers``: ``retarget``
* :func:`progress_bar`: a tqdm bar over frames on stderr (a terminal only), silent under ``--quiet``: ``retarget``.
"""

from __future__ import annotations

import contextlib
import json
import sys

import click

overwrite_opt = click.option("--overwrite", is_flag=True, help="Replace existing output files.")
allow_missing_layers_opt = click.option(
    "--allow-missing-layers", is_flag=True,
    help="Go on when a sublayer, reference or payload of STAGE cannot be loaded (default: exit 2 naming it).")


from ..usd.paths import check_output_path  # noqa: E402,F401  (shared by retarget, coarsen, batch)


def check_distinct(paths: dict) -> None:
    """Refuse two outputs at one path (``{role: path or None}``, in the order written), naming the second."""
    import os

    from ..errors import BadInputError

    seen = {}
    for role, path in paths.items():
        if path is None:
            continue
        real = os.path.realpath(path)
        if real in seen:
            raise BadInputError(f"{path}: the {role} is also the {seen[real]}; output paths must differ")
        seen[real] = role


quiet_opt = click.option("-q", "--quiet", is_flag=True, help="No progress bar or summary text.")
json_opt = click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout (for pipelines).")


@contextlib.contextmanager
def progress_bar(total: int | None, desc: str, quiet: bool):
    """Yield ``update(done, total)`` feeding a tqdm bar on stderr.

    The bar appears on the first update (the first frames done, so after every
    input check) and only when stderr is a terminal: a log file or a pipe never
    gets carriage returns (the updates are DEBUG log records there, ``-vv``).
    A no-op when quiet.
    """
    if quiet:
        yield lambda done, total=None: None
        return
    if not _is_terminal(sys.stderr):  # a pipe or a file: progress as DEBUG log records, no bar
        import logging

        log = logging.getLogger("hmc_usd.progress")
        yield lambda done, total_now=None: log.debug("%s: %d/%s frames", desc, done, total_now or total or "?")
        return
    bar = None

    def update(done, total_now=None):
        nonlocal bar
        if bar is None:
            from tqdm import tqdm

            bar = tqdm(total=total_now if total_now is not None else total, desc=desc, unit="frame",
                       file=sys.stderr, leave=False, dynamic_ncols=True)
        if total_now is not None and bar.total != total_now:
            bar.total = total_now
        bar.n = done
        bar.refresh()

    try:
        yield update
    finally:
        if bar is not None:
            bar.close()


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def emit(summary: dict, as_json: bool, quiet: bool, lines) -> None:
    """Print the summary as JSON, or the human lines unless quiet."""
    if as_json:
        click.echo(json.dumps(summary, indent=2, sort_keys=True))
    elif not quiet:
        for line in lines:
            click.echo(line)
