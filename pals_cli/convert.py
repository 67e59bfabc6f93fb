"""``pals convert IN OUT``: CAN logs between python-can formats, and CAN log -> MCAP.

Never imports pydrake.
"""

from __future__ import annotations

import json

import click

from pals_cli.errors import clean_errors, problems_printed_once
from pals_cli.options import encoding_option


@click.command("convert")
@click.argument("source", metavar="IN", type=click.Path(dir_okay=True))
@click.argument("output", metavar="OUT", type=click.Path(dir_okay=True))
@click.option(
    "--dbc",
    type=click.Path(dir_okay=False),
    help="DBC to decode with for MCAP output (default: the rig schema's pals_rig.dbc).",
)
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary to stdout.")
@encoding_option(
    help_text="Message encoding of an MCAP OUT: protobuf (binary, compact, fast) or json "
    "(text). Foxglove and pals read both."
)
@click.option(
    "--channel",
    metavar="NAME",
    help="Of a CAN log of several interfaces, decode this channel's frames (e.g. can0); "
    "without it, the one the rig's TPDOs are on. /can/raw keeps every channel's frames; to a "
    "CAN log OUT, only this channel's frames are written.",
)
@clean_errors
def convert(source, output, dbc, as_json, encoding, channel):
    """Convert the CAN log IN to OUT, formats by suffix.

    Between candump -L .log, Vector .asc/.blf, PEAK .trc (and .mf4 with asammdf): every frame.
    To .mcap: decoded signals on the schema topics plus every raw frame on /can/raw.
    From .mcap: its raw frames (/can/raw) to a CAN log.
    """
    from can_bridge.convert import convert_log

    with problems_printed_once():  # they come back in the result and are printed below
        result = convert_log(source, output, dbc=dbc, encoding=encoding, channel=channel)
    for p in result.problems:
        click.echo(f"warning: {p}", err=True)
    if as_json:
        click.echo(
            json.dumps(
                {
                    "input": result.source,
                    "output": result.output,
                    "frames": result.frames,
                    "samples": result.samples,
                    "counts": result.counts,
                    "topics": result.topics,
                    "problems": result.problems,
                    "channel": result.channel,
                },
                indent=2,
            )
        )
        return
    c = result.counts
    detail = ""
    if "decoded" in c:
        detail = (
            f" ({c['decoded']} decoded, {c['unknown_id']} unknown id, "
            f"{c['bad_length']} bad length, {c.get('unparsed_lines', 0)} unparsed lines)"
        )
    elif c.get("unparsed_lines"):
        detail = f" ({c['unparsed_lines']} unparsed lines skipped)"
    samples = f", {result.samples} samples on {len(result.topics)} topics" if result.topics else ""
    click.echo(f"wrote {result.output}: {result.frames} frames{detail}{samples}")
