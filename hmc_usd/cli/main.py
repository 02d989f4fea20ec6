"""``hmc-usd`` entry point: a click group whose commands are imported on demand.

Exit codes: 0 success, 1 failure (:class:`~hmc_usd.errors.HmcError`),
2 bad input (:class:`~hmc_usd.errors.BadInputError` or a usage error).
Errors are printed as one line on stderr: ``hmc-usd: error: <file>:<prim>: <problem>``
(click's usage errors and USD's own diagnostics folded into it); SIGTERM exits 143
like SIGINT's 130, temporaries removed.

Logging (stdlib :mod:`logging`, logger ``hmc_usd``): status goes to stderr as
``hmc-usd: info: …`` with ``-v`` (INFO: steps and their timings; before or after the command name) or
``-vv`` (DEBUG), warnings always; ``--log-file PATH`` gets every record,
timestamped, plus the error line.  A command's own output (its summary, ``--json``)
stays on stdout and is not logging.

Vocabulary shared by the commands (``-q/--quiet``, ``--json`` a flag, ``-o/--output``,
``--overwrite``, ``--frames`` a time range) is defined once in :mod:`hmc_usd.cli.options`,
whose docstring lists the commands using each and the hidden older spellings.
"""

from __future__ import annotations

import importlib
import logging
import sys

import click

#: command name → "module:function"; modules are imported only when the command runs,
#: so ``hmc-usd --help`` and ``hmc-usd info`` never import torch.
COMMANDS = {
    "retarget": "hmc_usd.cli.retarget:retarget_cmd",
    "info": "hmc_usd.cli.info:info_cmd",
    "coarsen": "hmc_usd.cli.coarsen:coarsen_cmd",
    "train": "hmc_usd.cli.train:train_cmd",
    "eval": "hmc_usd.cli.eval:eval_cmd",
    "data": "hmc_usd.cli.data:data_cmd",
    "preview": "hmc_usd.cli.preview:preview_cmd",
    "batch": "hmc_usd.cli.batch:batch_cmd",
    "import": "hmc_usd.cli.import_cmd:import_cmd",
}


class LazyGroup(click.Group):
    """Every command of :data:`COMMANDS`, its module imported when the command runs (or ``--help`` lists it).

    A command whose module cannot be imported (missing from the install, or failing on its own
    imports) fails loudly: running it is a one-line error naming the module and the cause (exit 1),
    and ``hmc-usd --help`` still lists it, marked unavailable, instead of dropping it.
    """

    def list_commands(self, ctx):
        return list(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        module, attr = COMMANDS[name].split(":")
        try:
            command = getattr(importlib.import_module(module), attr)
        except ImportError as exc:
            from ..errors import HmcError

            missing = getattr(exc, "name", None)
            cause = (f"its module {module} is missing" if missing == module
                     else f"importing {module} failed ({type(exc).__name__}: {_one_line(exc)})")
            raise HmcError(f"command {name!r} is unavailable: {cause}; reinstall hmc-usd "
                           "(pip install --force-reinstall hmc-usd, or pip install -e . in a checkout)") from exc
        except AttributeError as exc:
            from ..errors import HmcError

            raise HmcError(f"command {name!r} is unavailable: {module} has no {attr}; reinstall hmc-usd") from exc
        return _with_verbose(command)

    def format_commands(self, ctx, formatter):
        """The command list of ``--help``; a command that cannot be imported is listed as unavailable."""
        from ..errors import HmcError

        rows = []
        for name in self.list_commands(ctx):
            try:
                cmd = self.get_command(ctx, name)
            except HmcError as exc:
                rows.append((name, f"(unavailable: {str(exc).split(': ', 1)[-1]})"))
                continue
            if cmd is None or cmd.hidden:
                continue
            rows.append((name, cmd.get_short_help_str(limit=formatter.width - 6 - max(len(n) for n in COMMANDS))))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


_VERBOSE_HELP = "Log status on stderr: -v steps and timings (INFO), -vv details (DEBUG)."


def _verbose_callback(ctx, param, value):
    # -v after the command name: the same as before it (the two add up: hmc-usd -v retarget -v is -vv)
    if value:
        root = ctx.find_root()
        _LOGGING.configure(root.params.get("verbose", 0) + value, root.params.get("log_file"))
    return value


def _with_verbose(command):
    """``command`` with the group's ``-v/--verbose`` among its own options (listed in its ``--help``);
    a group (``data``) passes it on to each of its subcommands."""
    if getattr(command, "_hmc_verbose", False):
        return command
    if isinstance(command, click.Group):
        for sub in command.commands.values():
            _with_verbose(sub)
    elif not any("-v" in p.opts or "--verbose" in p.opts for p in command.params if isinstance(p, click.Option)):
        command.params.append(click.Option(["-v", "--verbose", "cmd_verbose"], count=True, expose_value=False,
                                           is_eager=True, callback=_verbose_callback, help=_VERBOSE_HELP))
    command._hmc_verbose = True
    return command


#: The package's logger; commands log status (steps, timings) here, never their output.
LOGGER = "hmc_usd"


class _ConsoleFormat(logging.Formatter):
    def format(self, record):
        text = f"hmc-usd: {record.levelname.lower()}: {record.getMessage()}"
        return " ".join(text.split())  # one line per record


class _NotFileOnly(logging.Filter):
    def filter(self, record):
        return not getattr(record, "file_only", False)


class _Logging:
    """stdlib logging for one CLI run: status on stderr (``hmc-usd: info: …``, warnings and above unless
    ``-v`` / ``-vv``), everything (DEBUG, timestamped) in ``--log-file``; handlers removed afterwards."""

    def __init__(self):
        self.handlers = []
        self.logger = logging.getLogger(LOGGER)
        self._level = self.logger.level
        self._propagate = self.logger.propagate

    def configure(self, verbose: int, log_file) -> None:
        self.close()
        console = logging.StreamHandler(sys.stderr)
        console.setLevel(logging.WARNING if verbose <= 0 else logging.INFO if verbose == 1 else logging.DEBUG)
        console.setFormatter(_ConsoleFormat())
        console.addFilter(_NotFileOnly())
        self.handlers.append(console)
        if log_file:
            from ..errors import BadInputError

            try:
                handler = logging.FileHandler(log_file, encoding="utf-8")
            except OSError as exc:
                raise BadInputError(f"{log_file}: cannot write the log file ({exc.strerror})") from None
            handler.setLevel(logging.DEBUG)
            handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
            self.handlers.append(handler)
        for h in self.handlers:
            self.logger.addHandler(h)
        self.logger.setLevel(logging.DEBUG)
        self.logger.propagate = False

    def close(self) -> None:
        for h in self.handlers:
            self.logger.removeHandler(h)
            h.close()
        self.handlers = []
        self.logger.setLevel(self._level)
        self.logger.propagate = self._propagate


_LOGGING = _Logging()


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="hmc-usd")
@click.option("-v", "--verbose", count=True, help=_VERBOSE_HELP + "  Also accepted after the command name.")
@click.option("--log-file", type=click.Path(dir_okay=False), default=None,
              help="Also write every log record (DEBUG, timestamped) and the error line, if any, to this file.")
def cli(verbose, log_file):
    """Skeleton-free animation retargeting for USD stages (HMC)."""
    _LOGGING.configure(verbose, log_file)


class _UsdDiagnostics:
    """Capture USD's diagnostics (``Tf.DiagnosticTrap``) for the whole command: never printed
    by USD itself; folded into the one error line, or logged as warnings after a success."""

    def __init__(self):
        self.notes: list = []
        self._trap = self._ctx = None

    def __enter__(self):
        try:
            from pxr import Tf
        except ImportError:  # pragma: no cover - usd-core is a dependency
            return self
        self._ctx = Tf.DiagnosticTrap()
        self._trap = self._ctx.__enter__()
        return self

    def __exit__(self, *exc):
        if self._trap is not None:
            seen = set()
            for d in list(self._trap.GetErrors()) + list(self._trap.GetWarnings()):
                text = " ".join(str(d.commentary).split())
                if text and text not in seen:
                    seen.add(text)
                    self.notes.append(text)
            self._trap.Clear()
            self._ctx.__exit__(None, None, None)
            self._trap = self._ctx = None
        return False

    def fold(self, message: str) -> str:
        """``message`` plus USD's first diagnostic it does not already say."""
        extra = [n for n in self.notes if n not in message]
        if not extra:
            return message
        note = extra[0] if len(extra[0]) <= 240 else extra[0][:237] + "..."
        return f"{message} (USD: {note}{'; ...' if len(extra) > 1 else ''})"


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _usage_line(exc) -> str:
    """A click usage error as one line: ``retarget: no such option '--x' (hmc-usd retarget --help)``."""
    ctx = getattr(exc, "ctx", None)
    path = ctx.command_path if ctx is not None else "hmc-usd"
    return f"{_one_line(exc.format_message())} (see {path} --help)"


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so it unwinds like Ctrl-C (temporaries removed)."""


def _on_sigterm(signum, frame):
    raise Terminated()


def _interruption(exc) -> BaseException | None:
    """The KeyboardInterrupt behind ``exc`` (click wraps it in Abort), or None."""
    while exc is not None:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def main(argv=None) -> int:
    """Run the CLI, turning hmc-usd errors into one-line messages and exit codes.

    Exit codes: 0, 1 (failure), 2 (bad input, usage), 130 (SIGINT), 143 (SIGTERM).
    """
    import signal
    import threading

    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _run(argv)
    finally:
        _LOGGING.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _run(argv) -> int:
    import os

    from ..errors import HmcError

    usd = _UsdDiagnostics()

    log = logging.getLogger(LOGGER)

    def error(text: str, code: int) -> int:
        line = f"hmc-usd: error: {_one_line(usd.fold(_one_line(text)))}"
        click.echo(line, err=True)
        if _LOGGING.handlers:  # the log file gets the line too (the console has it already)
            log.error("%s (exit %d)", line, code, extra={"file_only": True})
        return code

    try:
        with usd:
            # without standalone mode click returns (not raises) a command's ctx.exit(n) / Exit(n) code
            rc = cli.main(args=argv, prog_name="hmc-usd", standalone_mode=False)
    except HmcError as exc:
        return error(str(exc), exc.exit_code)
    except (click.exceptions.Abort, KeyboardInterrupt) as exc:
        if isinstance(_interruption(exc), Terminated):
            click.echo("hmc-usd: terminated", err=True)
            return 143
        click.echo("hmc-usd: interrupted", err=True)
        return 130
    except click.UsageError as exc:
        return error(_usage_line(exc), 2)
    except click.ClickException as exc:
        return error(exc.format_message(), exc.exit_code)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except MemoryError:
        return error("out of memory (choose fewer frames with --frames, or a smaller target)", 1)
    except OSError as exc:  # the environment: disk full, permissions changed under us
        if os.environ.get("HMC_USD_DEBUG"):
            raise
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        return error(f"{where}{exc.strerror or exc}", 1)
    except Exception as exc:  # a bug of ours: one line, the traceback with HMC_USD_DEBUG=1
        if os.environ.get("HMC_USD_DEBUG"):
            raise
        first = str(exc).splitlines()[0] if str(exc) else ""
        line = (_one_line(usd.fold(f"hmc-usd: internal error: {type(exc).__name__}: {first}"))
                + " (HMC_USD_DEBUG=1 shows the traceback)")
        click.echo(line, err=True)
        if _LOGGING.handlers:
            log.error("%s", line, exc_info=exc, extra={"file_only": True})
        return 1
    for note in usd.notes:
        if _LOGGING.handlers:
            log.warning("USD: %s", note)
        else:
            click.echo(f"hmc-usd: warning: USD: {note}", err=True)
    return rc if isinstance(rc, int) and not isinstance(rc, bool) else 0


def entry() -> None:
    """The ``hmc-usd`` console script: :func:`main`, then a quick exit with its code.

    Once a command is done (its outputs written atomically, its log file closed), a process
    that imported torch still spends about 0.5-0.7 s tearing the interpreter down: finalising
    every module and object and running the extensions' destructors (BENCHMARKS.md,
    "Real-character test sets", the Speed paragraph).
    What a normal exit does before that still runs — waiting for non-daemon threads, the exit
    handlers (logging's flush, multiprocessing's worker clean-up, temporary files) — and the
    standard streams are flushed; then the process ends with ``os._exit``.
    ``python -m hmc_usd.cli.main`` ends the same way; callers of :func:`main` (tests, embedding
    code) keep the ordinary return."""
    import atexit
    import os
    import threading

    code = main()
    shutdown = getattr(threading, "_shutdown", None)
    run_exit_functions = getattr(atexit, "_run_exitfuncs", None)
    if shutdown is None or run_exit_functions is None:  # another Python: exit the ordinary way
        sys.exit(code)
    # What a normal exit runs, in its order: wait for non-daemon threads (thread pools are told
    # to finish first), then the exit handlers; only the interpreter's teardown is skipped.
    shutdown()
    run_exit_functions()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`hmc-usd ... | head`), a closed stream
            pass
    os._exit(int(code or 0))


if __name__ == "__main__":  # pragma: no cover
    entry()
