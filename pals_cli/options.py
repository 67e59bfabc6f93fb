"""Click options that several ``pals`` commands take with the same name, default and help.

One definition each, so the commands cannot drift apart: their help text is a contract
(tests/test_cli_help.py).
"""

from __future__ import annotations

import click


def encoding_option(fn):
    """``--encoding protobuf|json``: the message encoding of the MCAP file the command writes."""
    return click.option(
        "--encoding",
        type=click.Choice(["protobuf", "json"]),
        default="protobuf",
        show_default=True,
        help="MCAP message encoding: protobuf (binary, compact, fast) or json (text). Foxglove "
        "and pals read both.",
    )(fn)
