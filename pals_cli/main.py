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


#: command name -> the first paragraph of its help (what `pals --help` lists without importing
#: the command's module; tests/test_cli_help.py holds it equal to the command's own help)
SUMMARIES = {
    "bridge": "The rig on a CAN bus: simulated drive (drive), controller node, gateway logger "
    "(log), run.",
    "convert": "Convert the CAN log IN to OUT, formats by suffix.",
    "demo": "Simulate the passive rig on the 2 Hz, 2.75 cm harmonic road and print its metrics.",
    "model": "Every model parameter, the geometry's derived equivalents and the natural "
    "frequencies.",
    "report": "Metrics of each LOG (.mcap, or a CAN log: .log/.asc/.blf/.trc).",
    "residual": "Replay LOG (.mcap or a CAN log in the rig schema) through the model and trace its "
    "residual.",
    "simulate": "Simulate the PALS quarter-car rig and write one MCAP file.",
    "sweep": "Run a parameter sweep (simulate + metrics per case) as Dask tasks; results in --out "
    "DIR.",
    "table3": "Simulate the 9 road x scheme cases and print Table III beside the paper's.",
}


class LazyGroup(click.Group):
    def format_commands(self, ctx, formatter):
        """As click's, from ``SUMMARIES``: listing the commands imports none of them (each pulls
        in numpy, pandas or pydrake), so `pals --help` starts in a fraction of a second."""
        names = self.list_commands(ctx)
        if not names:
            return
        limit = formatter.width - 6 - max(len(n) for n in names)
        # the short help a command of that help text shows (click's own truncation)
        rows = [
            (n, click.Command(n, help=SUMMARIES.get(n, "")).get_short_help_str(limit))
            for n in names
        ]
        with formatter.section("Commands"):
            formatter.write_dl(rows)

    def list_commands(self, ctx):
        return sorted(
            name
            for name, target in COMMANDS.items()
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
            hint = (
                f" (see `{ctx.command_path} --help`)"
                if isinstance(exc, click.UsageError) and ctx
                else ""
            )
            # one line: click's "Choose from:" lists put each choice on a line of its own
            message = " ".join(exc.format_message().split())
            click.echo(f"error: {message}{hint}", err=True)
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
