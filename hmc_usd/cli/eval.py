"""``hmc-usd eval``: PMD tables for methods × test sets (the paper's Table 1 shape)."""

from __future__ import annotations

import shlex
from pathlib import Path

import click

from .options import frames_opt, json_opt, output_opt, quiet_option


class _EvalCommand(click.Command):
    """``hmc-usd eval``, which also reads the older ``--json PATH`` (now ``-o/--output PATH``).

    ``--json`` is a flag (the report on stdout); eval takes no arguments, so a ``--json``
    followed by a path (or ``-``) can only be the older spelling: it is rewritten, with a warning.
    """

    def parse_args(self, ctx, args):
        import logging

        out, k = [], 0
        while k < len(args):
            a = args[k]
            if a == "--":
                out += args[k:]
                break
            value = None
            if a.startswith("--json="):
                value = a.split("=", 1)[1]
            elif a == "--json" and k + 1 < len(args) and (args[k + 1] == "-" or not args[k + 1].startswith("-")):
                value, k = args[k + 1], k + 1
            if value is None:
                out.append(a)
            else:
                logging.getLogger("hmc_usd").warning(
                    "--json PATH is deprecated; use -o/--output PATH (--json alone prints the report on stdout)")
                out += ["--json"] if value == "-" else ["--output", value]
            k += 1
        return super().parse_args(ctx, out)


def _split(value):
    return [v.strip() for v in value.split(",") if v.strip()]


def _command(methods, sets, kinds, data_root, case_dirs, frames, output, figure, bench) -> str:
    """The canonical command line that reproduces this run (recorded in reports)."""
    args = ["hmc-usd", "eval", "--methods", ",".join(methods), "--sets", ",".join(sets)]
    if list(kinds) != ["ret", "rec", "cyc"]:
        args += ["--tasks", ",".join(kinds)]
    if data_root:
        args += ["--data", str(data_root)]
    for d in case_dirs:
        args += ["--cases", str(d)]
    if frames:
        args += ["--frames", frames]
    if output:
        args += ["-o", str(output)]
    if figure:
        args += ["--figure", str(figure)]
    if bench:
        args += ["--update-benchmarks"] if str(bench) == "BENCHMARKS.md" else [f"--update-benchmarks={bench}"]
    return " ".join(shlex.quote(a) for a in args)


def _library_rows(name: str, records, methods, data_root, quiet) -> list:
    """``records(root, cache, methods, progress=...)`` on the real library, for set ``name``."""
    from ..errors import BadInputError
    from ..eval import suite
    from ..eval.real_lib import default_cache

    root = Path(data_root) if data_root else suite.default_data_root()
    if root is None or not (root / "real_lib").is_dir():
        raise BadInputError(f"--sets {name}: no real_lib folder under {root or '../shared/data'} (pass --data)")
    log = None if quiet else (lambda msg: click.echo(msg, err=True))
    return records(root, default_cache(), methods, progress=log)


def _limbs(methods, data_root, quiet) -> tuple:
    """The ``limbs`` set: :func:`hmc_usd.eval.limbs.limb_records` on the real library's validation split.
    Returns ``(report key, rows, a function printing the table)``."""
    from ..eval.limbs import limb_records, limb_table

    rows = _library_rows("limbs", limb_records, methods, data_root, quiet)

    def show():
        click.echo("limb agreement: mean angle, degrees, between the result's limb bones and the source's "
                   "(lower is better; rest-pose = doing nothing)")
        table = limb_table(rows, methods, "", 24)
        click.echo("\n".join(ln for ln in table.split("\n") if ln.startswith(("|", "Per bone"))))

    return "limbs", rows, show


def _real_variants(methods, data_root, quiet) -> tuple:
    """The ``real-variants`` set: :func:`hmc_usd.eval.real_variants.variant_records` on the validation split."""
    from ..eval.real_variants import KINDS, gmean_ratio, variant_records, variant_table

    rows = _library_rows("real-variants", variant_records, methods, data_root, quiet)

    def show():
        click.echo("real-character variants: PMD ×10⁻² against each character's own rig (lower is better); each "
                   "validation humanoid's clip onto itself re-proportioned (proportion), re-posed before binding "
                   "(rest) and as its own unrigged copy (copy)")
        table = variant_table(rows, methods, "", 24)
        click.echo("\n".join(ln for ln in table.split("\n") if ln.startswith("|")))
        for m in methods[1:]:
            click.echo(f"{methods[0]} : {m} (geometric mean over characters): " + "; ".join(
                f"{k} {g:.2f}×" for k in KINDS for g, _ in [gmean_ratio(rows, k, methods[0], m)]))

    return "real_variants", rows, show


def _check_methods(methods) -> None:
    """One line and exit 2 for a method name or option the library sets could not run."""
    from ..api import method_options
    from ..errors import BadInputError
    from ..eval.suite import parse_method_spec
    from ..methods import METHODS

    for spec in methods:
        name, opts = parse_method_spec(spec)
        if name not in METHODS:
            raise BadInputError(f"--methods: unknown method {name!r} in {spec!r}; choose one of {', '.join(sorted(METHODS))}")
        import inspect

        from ..api import _method_class

        # the public names and the constructor's own (hmc's checkpoint is its weights)
        known = set(method_options(name)) | set(inspect.signature(_method_class(name)[1].__init__).parameters) - {"self"}
        bad = sorted(set(opts or {}) - known)
        if bad:
            raise BadInputError(f"--methods: {name} has no option {bad[0]!r} (in {spec!r}); its options: "
                                f"{', '.join(sorted(method_options(name))) or 'none'}")


#: The sets scored by their own functions instead of the PMD suite: name → runner.
_OWN_SETS = {"limbs": _limbs, "real-variants": _real_variants}


@click.command("eval", cls=_EvalCommand)
@click.option("--methods", default="hmc,nn-transfer,rest-pose", show_default=True,
              help="Comma-separated methods, each NAME or NAME:key=value:... (constructor options, "
                   "e.g. hmc:checkpoint=runs/x/best.pt:densify=false); unavailable ones are skipped with a note.")
@click.option("--sets", default="real,human,stylized", show_default=True,
              help="Comma-separated test sets (real, human, stylized, rest-pose, rigid, remesh, or a --cases "
                   "set; limbs: limb agreement between the real library's validation characters, in degrees; "
                   "real-variants: their proportion, rest and copy variants); "
                   "absent sets are skipped with a note.")
@click.option("--tasks", "kinds", default="ret,rec,cyc", show_default=True, help="Which tasks to run.")
@click.option("--data", "data_root", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Shared data folder (default: $HMC_SHARED_DATA or ../shared/data).")
@click.option("--cases", "case_dirs", multiple=True, type=click.Path(path_type=Path, file_okay=False),
              help="Extra test-case directory with a cases.json manifest (repeatable).")
@frames_opt("Time codes of the real set's animations (default: each stage's range).")
@output_opt(type=click.Path(path_type=Path, dir_okay=False), default=None,
            help="Write the full JSON report to this file ('-': stdout, as --json).")
@json_opt
@click.option("--markdown", is_flag=True, help="Also print the per-task table.")
@click.option("--figure", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Write a PNG: a few frames, GT vs each method, coloured by error.")
@click.option("--update-benchmarks", "bench", is_flag=False, flag_value="BENCHMARKS.md", default=None,
              type=click.Path(path_type=Path, dir_okay=False), hidden=True,
              help="Maintainers: rewrite the '## Quality' section of BENCHMARKS.md (or the given file).")
@click.option("--legend", multiple=True, hidden=True,
              help="Maintainers: a line about the table's rows for --update-benchmarks (repeatable).")
@quiet_option("No per-run progress, tables or notes on stderr/stdout (errors and --json output still print).")
def eval_cmd(methods, sets, kinds, data_root, case_dirs, frames, output, as_json, markdown, figure, bench, legend,
             quiet):
    """Score methods by PMD (×10⁻²) on ret./rec./cyc. tasks of the test sets (``--sets limbs``: by limb angles).

    \b
    $ hmc-usd eval --methods nn-transfer,rest-pose --sets real
    $ hmc-usd eval -o eval.json --figure eval.png
    $ hmc-usd eval --methods rest-pose --sets real --json | jq .table
    $ hmc-usd eval --methods hmc,nn-transfer,rest-pose --sets limbs
    $ hmc-usd eval --methods hmc,nn-transfer --sets real-variants
    """
    from ..errors import BadInputError
    from ..eval import suite
    from ..eval.tasks import KINDS

    kinds = _split(kinds)
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise BadInputError(f"--tasks: unknown task {bad[0]!r}; choose from {', '.join(KINDS)}")
    method_list, set_list = _split(methods), _split(sets)
    if not method_list:
        raise BadInputError("--methods: give at least one method")
    to_stdout = as_json or (output is not None and str(output) == "-")
    output = None if output is not None and str(output) == "-" else output
    command = _command(method_list, set_list, kinds, data_root, case_dirs, frames, output, figure, bench)
    own = {}  # the library sets' reports, by key
    if any(name in set_list for name in _OWN_SETS):
        _check_methods(method_list)
    for name in set_list:
        if name in _OWN_SETS:
            key, rows, show = _OWN_SETS[name](method_list, data_root, quiet or to_stdout)
            own[key] = rows
            if not (quiet or to_stdout):
                show()
                click.echo("")
    set_list = [s for s in set_list if s not in _OWN_SETS]
    if not set_list:
        import json

        if output is not None:
            Path(output).write_text(json.dumps(own, indent=2))
        if to_stdout:
            click.echo(json.dumps(own, indent=2))
        return
    tasks, notes = suite.collect_tasks(set_list, data_root, case_dirs, kinds=kinds, frames=frames)
    if not tasks:
        for n in notes:
            click.echo(f"note: {n}", err=True)
        raise BadInputError("no evaluation tasks found (see the notes above)")

    log = None if quiet else (lambda msg: click.echo(msg, err=True))
    records, run_notes = suite.run_suite(method_list, tasks, progress=log, keep_arrays=figure is not None)
    notes += run_notes
    if not records:
        for n in notes:
            click.echo(f"note: {n}", err=True)
        from ..errors import HmcError

        raise HmcError("every evaluation run failed (see the notes above)")

    report = suite.to_json(records, notes, command)
    report.update(own)
    if output is not None:
        suite.write_json(output, report)
    if to_stdout:
        click.echo(__import__("json").dumps(report, indent=2, sort_keys=True))
    else:
        if not quiet:
            click.echo("PMD ×10⁻² (lower is better)")
            click.echo(suite.markdown_table(records, method_list))
            shapes = suite.shape_table(records, method_list)
            if shapes:
                click.echo("")
                click.echo("ret.: piece strain % (mean / p95 over pieces), arm-bone direction error ° (median / p95)")
                click.echo(shapes)
            if markdown:
                click.echo("")
                paired = suite.paired_table(records, method_list)
                if paired:
                    click.echo(paired)
                    click.echo("")
                click.echo(suite.task_table(records, method_list))
        if not quiet:
            for n in notes:
                click.echo(f"note: {n}", err=True)
    if figure is not None:
        from ..eval.figure import error_figure

        error_figure(records, figure, methods=method_list)
        if not quiet:
            click.echo(f"wrote {figure}", err=True)
    if bench is not None:
        suite.update_benchmarks(bench, suite.quality_section(records, notes, command, method_list, figure, legend))
        if not quiet:
            click.echo(f"updated the Quality section of {bench}", err=True)
