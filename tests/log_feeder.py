"""``pals bridge log`` in a fresh interpreter (pydrake blocked), fed a CAN log at its recorded pace.

``start(log, outs, progress, channel)``: the logger writing ``outs`` while a thread of the same
interpreter replays ``log`` (``loops`` times) on python-can's in-process ``virtual`` bus; every
10 frames and after the last it replaces ``progress`` with ``<frames sent> <timestamp [s]>``
(``done`` after the last). ``read_progress`` and ``wait_frames`` read it back. Used by
tests/test_logger.py and the reliability campaign's logger parts (bench/reliability/logger.py).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import no_pydrake
from repo_files import REPO

SCRIPT = no_pydrake.prologue() + textwrap.dedent("""
    import os, sys, threading, time
    import can
    from can_bridge.logfiles import read_frames
    sample, progress, channel, loops = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    outs = sys.argv[5:]
    msgs = list(read_frames(sample).frames.to_messages())
    span = msgs[-1].timestamp - msgs[0].timestamp + 0.005
    def report(text):
        with open(progress + ".tmp", "w") as fh:
            fh.write(text)
        os.replace(progress + ".tmp", progress)
    def feed():
        bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        time.sleep(1.0)  # let the logger open its bus
        t0, ts0 = time.time(), msgs[0].timestamp
        i = 0
        for loop in range(loops):
            for m in msgs:
                ts = m.timestamp + loop * span
                delay = t0 + (ts - ts0) - time.time()
                if delay > 0:
                    time.sleep(delay)
                bus.send(can.Message(timestamp=ts, arbitration_id=m.arbitration_id,
                                     data=m.data, is_extended_id=m.is_extended_id))
                i += 1
                if i % 10 == 0:
                    report(f"{i} {ts!r}")
        report(f"{i} {ts!r} done")
    threading.Thread(target=feed, daemon=True).start()
    from pals_cli.main import cli
    args = ["bridge", "log", "--interface", "virtual", "--channel", channel]
    for o in outs:
        args += ["--out", o]
    cli(args + ["--summary", outs[0] + ".json"])
""")


def start(
    log: Path, outs: list[Path], progress: Path, channel: str, loops: int = 1
) -> subprocess.Popen:
    """The logger writing ``outs`` (summary ``outs[0]`` + ``.json``), fed ``log`` ``loops`` times
    on the virtual bus ``channel``; stdout and stderr piped (bytes)."""
    return subprocess.Popen(
        [sys.executable, "-c", SCRIPT, str(log), str(progress), channel, str(loops)]
        + [str(o) for o in outs],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def read_progress(progress: Path) -> tuple[int, float, bool]:
    """Frames sent, the last reported one's timestamp [s] (nan before any) and whether done."""
    try:
        parts = progress.read_text().split()
        return int(parts[0]), float(parts[1]), len(parts) > 2
    except (FileNotFoundError, ValueError, IndexError):
        return 0, float("nan"), False


def wait_frames(
    progress: Path, frames: int, timeout_s: float = 60.0, error: type[Exception] = AssertionError
) -> tuple[int, float]:
    """Until ``frames`` are sent (or all of them): frames sent and the timestamp [s]; ``error``
    after ``timeout_s`` [s]."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        i, ts, done = read_progress(progress)
        if i >= frames or done:
            return i, ts
        time.sleep(0.005)
    raise error("feeder made no progress")
