"""Reliability campaign: fuzzed logs, killed and interrupted processes, hostile bus traffic, soak.

    python bench/campaign.py        # every part at modest sizes, rewrites docs/reliability.md
    python bench/campaign.py --parts kill9 signals --kill-runs 30
    python bench/campaign.py --minutes 10 --fuzz-inputs 10000 --kill-runs 100   # the full campaign

Parts (``--parts``; default all), one module each in ``bench/reliability/``: ``fuzz`` (fuzz.py),
``kill9``, ``signals``, ``diskfull`` (logger.py), ``interrupt`` (interrupt.py), ``attacks``
(attacks.py), ``faults`` (faults.py), ``soak`` (soak.py). Every figure printed is measured in
this run; ``docs/reliability.md`` is rewritten from them (``--no-docs`` keeps it). Drive and
controller run with their defaults (SCHED_FIFO 50 with --realtime), the gateway logger with
``--rt-priority 40``, the load generator and the attackers with normal scheduling. The machine's
load is printed with the figures: real-time figures on a shared 2-core machine are upper bounds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]  # the repository and bench/ (for reliability)

from reliability.attacks import part_attacks  # noqa: E402
from reliability.common import ROWS, row  # noqa: E402,F401  (ROWS: read by the tests)
from reliability.document import shown_arg, write_doc  # noqa: E402,F401  (shown_arg: tests)
from reliability.faults import part_faults  # noqa: E402
from reliability.fuzz import part_fuzz  # noqa: E402
from reliability.interrupt import part_interrupt  # noqa: E402
from reliability.logger import part_diskfull, part_kill9, part_signals  # noqa: E402
from reliability.soak import part_soak  # noqa: E402

PARTS = {
    "fuzz": part_fuzz,
    "kill9": part_kill9,
    "signals": part_signals,
    "diskfull": part_diskfull,
    "interrupt": part_interrupt,
    "attacks": part_attacks,
    "faults": part_faults,
    "soak": part_soak,
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS))
    ap.add_argument("--fuzz-inputs", type=int, default=1000)
    ap.add_argument("--kill-runs", type=int, default=10)
    ap.add_argument("--interrupt-runs", type=int, default=3)
    ap.add_argument("--attack-s", type=float, default=3.0, help="duration of each attack [s]")
    ap.add_argument(
        "--attack-rate",
        type=int,
        default=100,
        help="SYNC rate [Hz] of the attack and fault runs (200 = the rig's default)",
    )
    ap.add_argument("--minutes", type=float, default=1.0, help="soak duration [min]")
    ap.add_argument(
        "--soak-timeout-periods",
        type=int,
        default=20,
        help="drive RPDO / controller TPDO deadline in the soak [periods] (0: the "
        "nodes' defaults, 3 - at 1 kHz 2.5 ms, less than the pauses of a "
        "shared VM)",
    )
    ap.add_argument(
        "--soak-max-recoveries",
        type=int,
        default=1000,
        help="controller --max-recoveries (a minute) in the soak",
    )
    ap.add_argument(
        "--soak-baseline",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also soak without extra traffic at the lowest rate (a baseline)",
    )
    ap.add_argument(
        "--soak-rates",
        type=int,
        nargs="+",
        default=[1000, 200],
        help="SYNC rates [Hz] of the soak runs",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", dest="json_path", default=None)
    ap.add_argument("--no-docs", action="store_true", help="do not rewrite docs/reliability.md")
    args = ap.parse_args(argv)
    started = time.monotonic()
    import logging

    logging.disable(logging.WARNING)  # readers name every problem; the rows carry the figures
    for name in args.parts:
        try:
            PARTS[name](args)
        except Exception as exc:  # noqa: BLE001 - one failed part must not lose the others' rows
            row(name, f"{name} (did not complete)", "-", f"{type(exc).__name__}: {exc}", "-", False)
    print(
        f"\n{sum(r['ok'] is True for r in ROWS)} met, {sum(r['ok'] is False for r in ROWS)} not "
        f"met, {sum(r['ok'] is None for r in ROWS)} skipped"
    )
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(ROWS, indent=2) + "\n")
    if not args.no_docs:
        write_doc(args, started, list(PARTS))
    return 0 if all(r["ok"] is not False for r in ROWS) else 1


if __name__ == "__main__":
    sys.exit(main())
