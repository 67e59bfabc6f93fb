"""Click options that several ``pals`` commands take with the same name and default.

One definition each, so the commands cannot drift apart: their help text is a contract
(tests/test_cli_help.py).
"""

from __future__ import annotations

import click

ENCODING_HELP = (
    "MCAP message encoding: protobuf (binary, compact, fast) or json (text). Foxglove "
    "and pals read both."
)


def encoding_option(fn=None, *, help_text: str = ENCODING_HELP):
    """``--encoding protobuf|json``: the message encoding of the MCAP file the command writes.
    ``@encoding_option``, or ``@encoding_option(help_text=...)`` for a command's own help."""
    option = click.option(
        "--encoding",
        type=click.Choice(["protobuf", "json"]),
        default="protobuf",
        show_default=True,
        help=help_text,
    )
    return option if fn is None else option(fn)
