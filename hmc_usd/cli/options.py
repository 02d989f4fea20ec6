"""Options and helpers shared by several commands (one definition of each spelling, as rio's ``options.py``).

Options, and the commands that use each:

* ``-q/--quiet`` (:data:`quiet_opt`, :func:`quiet_option`): ``retarget``, ``coarsen``, ``eval``, ``preview``,
  ``batch``, ``train``, ``data build``, ``data export-testset``
* ``--json`` (:data:`json_opt`), a flag everywhere: print a machine-readable JSON summary on stdout:
  ``retarget``, ``coarsen``, ``info``, ``batch``, ``eval`` (its full report; ``-o`` writes it to a file)
* ``-o/--output PATH`` (:func:`output_opt`), every command that writes a file or a folder:
  ``retarget`` (result layer), ``coarsen`` (layer), ``preview`` (PNG/GIF), ``eval`` (JSON report),
  ``train`` (run folder; hidden alias ``--out``), ``data preview`` (PNG), ``data export-testset`` (folder)
* ``--overwrite`` (:data:`overwrite_opt`): ``retarget``, ``coarsen``, ``batch``, ``preview`` (its own output
  check: images, not layers)
* ``--frames`` (:func:`frames_opt`), always a time range (:func:`~hmc_usd.usd.stage.parse_frame_range`:
  USD's frame spec ``A``, ``A:B``, ``A:BxSTEP``, or the older ``A:B:STEP``; end included): ``retarget``,
  ``eval`` (the real set); ``preview`` also takes a list ``T1,T2,...``.  ``data export-testset`` counts
  frames with ``--frame-count`` (hidden alias ``--frames N``).
* ``--allow-missing-layers`` (:data:`allow_missing_layers_opt`): ``retarget``
* ``--cases DIR``, a test-case directory (:mod:`hmc_usd.eval.cases`): ``eval``.  ``data export-testset``
  counts cases with ``--case-count`` (hidden alias ``--cases N``).

Helpers: :func:`check_output_path`: ``retarget``, ``coarsen``; :func:`check_distinct`: ``retarget``;
:func:`progress_bar` (a tqdm bar over frames on stderr, a terminal only, silent under ``--quiet``):
``retarget``; :func:`emit` (``--json`` or the text lines): ``retarget``, ``coarsen``, ``batch``.

Older spellings kept as hidden aliases (parsed, left out of ``--help``, a warning when used):
``train --out DIR`` (``-o/--output``), ``eval --json PATH`` (``-o/--output PATH``; ``--json -`` is
``--json``), ``data export-testset --frames N`` (``--frame-count``) and ``--cases N`` (``--case-count``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys

import click

_ALIAS = "\0alias"  # suffix of the parser key an option's hidden aliases store their value under


class AliasOption(click.Option):
    """A click option with hidden, deprecated extra spellings (``aliases``).

    The aliases parse like the option's own spellings but are left out of
    ``--help`` and of error hints; using one logs a warning naming the new spelling.
    """

    def __init__(self, param_decls=None, aliases=(), **attrs):
        super().__init__(param_decls, **attrs)
        self.aliases = tuple(aliases)

    def add_to_parser(self, parser, ctx):
        super().add_to_parser(parser, ctx)
        if self.aliases:  # the same action, under its own key: handle_parse_result tells the alias was used
            opts, name = self.opts, self.name
            self.opts, self.name = list(self.aliases), f"{name}{_ALIAS}"
            try:
                super().add_to_parser(parser, ctx)
            finally:
                self.opts, self.name = opts, name

    def handle_parse_result(self, ctx, opts, args):
        key = f"{self.name}{_ALIAS}"
        if key in opts:
            opts = dict(opts)
            value = opts.pop(key)
            opts.setdefault(self.name, value)
            logging.getLogger("hmc_usd").warning(
                "%s is deprecated; use %s", "/".join(self.aliases), "/".join(self.opts))
        return super().handle_parse_result(ctx, opts, args)


overwrite_opt = click.option("--overwrite", is_flag=True, help="Replace existing output files.")
allow_missing_layers_opt = click.option(
    "--allow-missing-layers", is_flag=True,
    help="Go on when a sublayer, reference or payload of STAGE cannot be loaded (default: exit 2 naming it).")


def quiet_option(help="No progress bar, status or summary text (errors, warnings and --json output still print)."):
    """``-q/--quiet``; ``help`` says what it silences where a command differs."""
    return click.option("-q", "--quiet", is_flag=True, help=help)


quiet_opt = quiet_option()
json_opt = click.option("--json", "as_json", is_flag=True,
                        help="Print a machine-readable JSON summary on stdout (for pipelines; no text summary).")


def output_opt(help: str, *, aliases=(), **attrs):
    """``-o/--output PATH`` (parameter ``output``); ``aliases``: hidden older spellings."""
    return click.option("-o", "--output", "output", cls=AliasOption, aliases=aliases, help=help, **attrs)


def frames_opt(help: str = "Time codes to read (default: the stage's range).", *, lists: bool = False):
    """``--frames``: a time range (USD frame spec or ``A:B:STEP``), checked before any work.

    ``lists``: also accept a comma-separated list of time codes ``T1,T2,...`` (``preview``).
    The value stays the text given (the API parses it again and records it).
    """
    from ..usd.stage import FRAMES_SYNTAX

    def check(ctx, param, value):
        if value is not None:
            parse_frame_spec(value, lists=lists)
        return value

    metavar = "A:B[xSTEP]" + ("|T1,T2,..." if lists else "")
    return click.option("--frames", default=None, metavar=metavar, callback=check,
                        help=f"{help}  Syntax: {FRAMES_SYNTAX} (end included)"
                             + ("; or a list T1,T2,..." if lists else "") + ".")


def parse_frame_spec(spec: str, lists: bool = False):
    """A ``--frames`` value: :class:`~hmc_usd.usd.stage.FrameRange`, or with ``lists`` and a comma a
    ``(N,) float64`` array of time codes.  Raises BadInputError (exit 2) naming the value."""
    from ..usd.stage import FRAMES_SYNTAX, parse_frame_range

    if lists and "," in spec:
        import numpy as np

        from ..errors import bad_input

        try:
            times = np.array([float(x) for x in spec.split(",") if x.strip()])
        except ValueError:
            times = np.array([np.nan])
        if len(times) == 0 or not np.isfinite(times).all():
            raise bad_input(f"--frames must be {FRAMES_SYNTAX} or t1,t2,... (time codes), got {spec!r}")
        return times
    return parse_frame_range(spec)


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
