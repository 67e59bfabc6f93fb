"""The bridge's command lines, for the tests (and bench/reliability) that start its nodes.

``run_args``: ``pals bridge run`` with the protocol-test parts (inertia plant, test law), and
``formats`` its ``--format`` options; ``logger_args``, ``drive_args``, ``controller_args``: the
three nodes one by one on ``udp_multicast``, each with its summary (and ready file) in a
directory; ``wait_for`` a file; ``enabled_tpdos``: the drive's TPDO1s saying operation enabled
in a candump capture.
"""

from __future__ import annotations

import time
from pathlib import Path

BUS = ("--interface", "udp_multicast")


def run_args(out: Path, duration_s: float | str, *extra: str, scheme: str = "torque") -> list:
    """``bridge run`` of ``scheme`` on the inertia plant with the test law for ``duration_s``."""
    return [
        "bridge",
        "run",
        "--scheme",
        scheme,
        "--plant",
        "inertia",
        "--law",
        "test",
        "--duration",
        str(duration_s),
        "--out",
        str(out),
        *extra,
    ]


def formats(*suffixes: str) -> list[str]:
    """``--format S`` for each suffix."""
    return [a for s in suffixes for a in ("--format", s)]


def logger_args(cap: Path, tmp: Path, *extra: str) -> list:
    """``bridge log`` to the capture ``cap``; summary tmp/log.json, ready file tmp/log.ready."""
    return [
        "bridge",
        "log",
        *BUS,
        *extra,
        "--out",
        str(cap),
        "--summary",
        str(tmp / "log.json"),
        "--ready-file",
        str(tmp / "log.ready"),
    ]


def drive_args(
    tmp: Path, rate_hz: float, *extra: str, tag: str = "", plant: str = "inertia"
) -> list:
    """``bridge drive`` of ``plant``; summary tmp/drive{tag}.json, ready tmp/drive{tag}.ready."""
    return [
        "bridge",
        "drive",
        *BUS,
        *extra,
        "--rate",
        str(rate_hz),
        "--plant",
        plant,
        "--summary",
        str(tmp / f"drive{tag}.json"),
        "--ready-file",
        str(tmp / f"drive{tag}.ready"),
    ]


def controller_args(
    tmp: Path, rate_hz: float, duration_s: float | str, *extra: str, law: str = "test"
) -> list:
    """``bridge controller`` of the torque scheme with ``law``; summary tmp/ctl.json."""
    return [
        "bridge",
        "controller",
        *BUS,
        *extra,
        "--rate",
        str(rate_hz),
        "--scheme",
        "torque",
        "--law",
        law,
        "--duration",
        str(duration_s),
        "--summary",
        str(tmp / "ctl.json"),
    ]


def wait_for(path: Path, timeout_s: float = 30.0, error: type[Exception] = AssertionError):
    """Until ``path`` exists; ``error`` after ``timeout_s`` [s]."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if path.exists():
            return
        time.sleep(0.02)
    raise error(f"{path} did not appear")


def enabled_tpdos(cap: Path) -> int:
    """How many drive TPDO1s (0x181) in the candump capture say operation enabled (0 if none
    yet; a line cut by the logger's flush is skipped)."""
    from can_bridge.cia402 import State, state_of_statusword

    if not cap.exists():
        return 0
    n = 0
    for line in cap.read_text(errors="replace").splitlines():
        if " 181#" in line:
            try:
                sw = int.from_bytes(bytes.fromhex(line.split("#")[1][:4]), "little")
            except ValueError:
                continue
            n += state_of_statusword(sw) == State.OPERATION_ENABLED
    return n
