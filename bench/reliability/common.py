"""What every part of the reliability campaign shares: paths, the result rows, small helpers.

A part appends its results with :func:`row` to :data:`ROWS` (one dict per test: part, test,
injects, measured, target, ok); ``bench/campaign.py`` prints them and writes the document.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "tests" / "files" / "rig-2hz-sample.log"  # 5 s of the rig bus, candump -L
DOC = REPO / "docs" / "reliability.md"
HAND_WRITTEN = "## Running the campaign"  # heading of the document's hand-written tail
PY = sys.executable
MCAST = "239.74.163.2"  # python-can's default udp_multicast group (IPv4), only ever in our netns
PEAK_TORQUE_NM = 7.5 * 0.51  # drive clamp: peak current x K_e (Table II)
TORQUE_SLEW_NM_S = 1000.0  # can_bridge.cia402.Limits default

ROWS: list[dict] = []


def row(part: str, test: str, injects: str, measured: str, target: str, ok: bool | None) -> None:
    ROWS.append(
        {
            "part": part,
            "test": test,
            "injects": injects,
            "measured": measured,
            "target": target,
            "ok": ok,
        }
    )
    mark = {True: "ok  ", False: "FAIL", None: "----"}[ok]
    print(f"  [{mark}] {test}: {measured}   (target: {target})", flush=True)


def pct(xs, q):
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]


def load_avg() -> str:
    """The 1-minute load average (printed with every real-time figure)."""
    return f"{os.getloadavg()[0]:.1f}"
