"""``hmc-usd`` entry point: a click group whose commands are imported on demand.

Exit codes: 0 success, 1 failure (:class:`~hmc_usd.errors.HmcError`),
2 bad input (:class:`~hmc_usd.errors.BadInputError` or a usage error).
Errors are printed as one line on stderr: ``hmc-usd: error: <file>:<prim>: <problem>``.
"""

from __future__ import annotations

import importlib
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
    "batch": "hmc_usd.cli.batch:batch_cmd",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return [name for name in COMMANDS if self._importable(name)]

    def get_command(self, ctx, name):
        if name not in COMMANDS or not self._importable(name):
            return None
        module, attr = COMMANDS[name].split(":")
        return getattr(importlib.import_module(module), attr)

    @staticmethod
    def _importable(name):
        module = COMMANDS[name].split(":")[0]
        return importlib.util.find_spec(module) is not None


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="hmc-usd")
def cli():
    """Skeleton-free animation retargeting for USD stages (HMC)."""


def main(argv=None) -> int:
    """Run the CLI, turning hmc-usd errors into one-line messages and exit codes."""
    from ..errors import HmcError

    try:
        cli.main(args=argv, prog_name="hmc-usd", standalone_mode=False)
    except HmcError as exc:
        click.echo(f"hmc-usd: error: {exc}", err=True)
        return exc.exit_code
    except (click.exceptions.Abort, KeyboardInterrupt):
        click.echo("hmc-usd: interrupted", err=True)
        return 130
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except Exception as exc:  # a bug of ours: one line, the traceback with HMC_USD_DEBUG=1
        import os

        if os.environ.get("HMC_USD_DEBUG"):
            raise
        first = str(exc).splitlines()[0] if str(exc) else ""
        click.echo(f"hmc-usd: internal error: {type(exc).__name__}: {first} (HMC_USD_DEBUG=1 shows the traceback)",
                   err=True)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
