"""docs/reliability.md from the rows of a campaign run (its hand-written tail kept).

Rows of the parts not run this time are kept from the previous document, so a rerun of one
part updates its rows only; every measured cell says when it was measured.
"""

from __future__ import annotations

import datetime as _dt
import os
import sys
import time
from pathlib import Path
from typing import Sequence

from reliability.common import DOC, HAND_WRITTEN, REPO, ROWS


def shown_arg(arg: str) -> str:
    """A command-line argument as the document shows it, naming no local path outside the
    repository: a path inside it relative to the root (where the command runs), one outside it by
    its file name."""
    option, eq, value = arg.partition("=") if arg.startswith("--") else ("", "", arg)
    if not os.path.isabs(value):
        return arg
    path = Path(value).resolve()
    value = str(path.relative_to(REPO)) if path.is_relative_to(REPO) else path.name
    return option + eq + value


def write_doc(args, started: float, parts: Sequence[str]) -> None:
    """Rewrite the document; ``parts``: every part's name, in the document's order."""
    load = os.getloadavg()
    stamp = f"{_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} UTC"
    lines = [
        "# Reliability campaign",
        "",
        "Written by `bench/campaign.py` from the figures it measured (do not edit by hand; rerun "
        "it). Run: `python bench/campaign.py " + " ".join(map(shown_arg, sys.argv[1:])) + "` on "
        f"{_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} UTC, {os.cpu_count()} cores, load "
        f"average {load[0]:.1f} at the end (a shared machine: real-time figures are upper bounds "
        f"of a quiet gateway), {time.monotonic() - started:.0f} s in all.",
        "",
        "| part | test | injects | measured | target | met |",
        "|---|---|---|---|---|---|",
    ]
    # rows of the parts not run this time are kept from the previous document (so a rerun of
    # one part updates its rows only); those lines say when they were measured
    kept = []
    if DOC.exists():
        for line in DOC.read_text().splitlines():
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if (
                line.startswith("| ")
                and len(cells) == 6
                and cells[0] in parts
                and cells[0] not in args.parts
            ):
                kept.append(line)
    for name in parts:
        for r in ROWS:
            if r["part"] != name:
                continue
            met = {True: "yes", False: "**no**", None: "skipped"}[r["ok"]]
            cells = [
                r["part"],
                r["test"],
                r["injects"],
                r["measured"] + f" ({stamp})",
                r["target"],
                met,
            ]
            lines.append("| " + " | ".join(str(c).replace("|", "/") for c in cells) + " |")
        lines += [k for k in kept if k.startswith(f"| {name} |")]
    lines += [
        "",
        "Outcome classes of the fuzzer (`tests/fuzz/fuzzlib.py`): *clean* = read without a "
        "problem; *partial* = the good part read, every loss named; *rejected* = one "
        "`LogFormatError` line (exit 2 at the CLI); *crash* = any other exception or a result "
        "that breaks an invariant (counts not adding up, non-finite or decreasing sample times); "
        "*hang* = over the per-input time limit. Text formats (candump, ASC, TRC) carry no "
        "checksum: a bit flip inside a hex digit is a valid, different frame and reads *clean*.",
        "",
        "Reading the bus rows: the attack and fault runs use `--plant inertia --law test` (no "
        "pydrake, fast start-up), whose commanded torque is about zero, so *drive applied torque* "
        "shows what the hostile frames themselves made the drive apply (a replayed valid RPDO1 "
        "is applied: CAN has no authentication; the limits and slew clamp still hold). A "
        "candump capture cannot tell the drive's TPDO1 from an attacker's, so the capture's "
        "torque figures are given only for attacks that send no 0x181. *quick stop: "
        "controller_lost* is the drive's deadline (2.5 SYNC periods of the drive's own running "
        "time without a valid RPDO1) firing. Drive and controller run under SCHED_FIFO 50, the "
        "logger 40, the load and the attackers with normal scheduling. This 2-core VM pauses "
        "as a whole for 6-270 ms every few seconds (a pinned SCHED_FIFO probe that only sleeps "
        "sees the same pauses on both vCPUs at once): the drive does not hold such blind time "
        "against the controller, and a quick stop the controller's own stall caused is followed "
        "by its recovery (re-enable), counted in the rows. The soak runs with the deadlines "
        "relaxed (`--soak-timeout-periods`, 20 ms at 1 kHz) and recoveries uncapped, to measure "
        "losses, latency and memory over the whole duration; a pause longer than that still "
        "quick-stops the drive, and each one is counted with its recovery.",
        "",
    ]
    # the hand-written section at the end (how to run the campaign) is kept as it was
    if DOC.exists() and HAND_WRITTEN in (old := DOC.read_text()):
        lines += [HAND_WRITTEN + old.split(HAND_WRITTEN, 1)[1].rstrip("\n"), ""]
    DOC.parent.mkdir(exist_ok=True)
    DOC.write_text("\n".join(lines))
    print(f"wrote {DOC}")
