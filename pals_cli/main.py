"""The ``pals`` console script: a click group whose subcommands load lazily.

Each subcommand lives in its own module and is imported only when invoked, so ``pals report``
and ``pals bridge log`` start fast and never import pydrake.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import sys

import click

#: command name -> "module:attribute"
COMMANDS = {
    "demo": "pals_cli.demo:demo",
    "simulate": "pals_cli.simulate:simulate",
    "model": "pals_cli.model:model",
    "report": "pals_cli.report:report",
    "convert": "pals_cli.convert:convert",
    "table3": "pals_cli.table3:table3",
    "bridge": "pals_cli.bridge:bridge",
    "residual": "pals_cli.residual:residual",
    "sweep": "pals_cli.sweep:sweep",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return sorted(
            name for name, target in COMMANDS.items()
            if importlib.util.find_spec(target.split(":")[0]) is not None
        )

    def get_command(self, ctx, name):
        target = COMMANDS.get(name)
        if target is None:
            return None
        module_name, attr = target.split(":")
        if importlib.util.find_spec(module_name) is None:
            return None
        return getattr(importlib.import_module(module_name), attr)

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        """As click's, but a usage error (bad option value, missing argument) is one ``error:``
        line, as every other bad input is, not click's usage block."""
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, False, **extra)
        except click.ClickException as exc:
            ctx = getattr(exc, "ctx", None)
            hint = f" (see `{ctx.command_path} --help`)" if isinstance(exc, click.UsageError) and ctx else ""
            click.echo(f"error: {exc.format_message()}{hint}", err=True)
            sys.exit(exc.exit_code)
        except click.exceptions.Abort:
            click.echo("error: aborted", err=True)
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
@click.version_option(package_name="pals-rig")
def cli(verbose: int) -> None:
    """pals: simulate, bridge, log and analyse the PALS quarter-car test rig."""
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


if __name__ == "__main__":  # pragma: no cover
    cli()
