"""cantools' own command line decodes every frame of our bus logs with the project's DBC.

``python -m cantools decode --single-line can_bridge/pals_rig.dbc < bus.log`` is what a rig
engineer runs first on a candump log. It is strict: a frame whose length is not the DBC's
prints an error (``Wrong data size``) instead of its signals. Both a log the bridge writes now
and the recorded sample log go through it here, in a subprocess, as a user runs it.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from bridge_nodes import formats, run_args
from click.testing import CliRunner
from repo_files import SAMPLE_LOG

from can_bridge.dbc import DBC_PATH, load_dbc
from can_bridge.logfiles import read_frames

#: a decoded line: the candump line, " :: ", the message name and its signals in parentheses
DECODED = re.compile(r"^\(\d+\.\d{6}\) \S+ [0-9A-F]{3}#[0-9A-F]* :: (?P<name>[A-Z0-9_]+)\(.*\)$")


def cantools_decode(log: Path) -> list[str]:
    with open(log, "rb") as stdin:
        proc = subprocess.run(
            [sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
            stdin=stdin,
            capture_output=True,
            timeout=300,
        )
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    assert proc.stderr == b"", proc.stderr.decode()[-2000:]
    return proc.stdout.decode().splitlines()


def assert_every_frame_decodes(log: Path) -> dict[str, int]:
    """Every line of ``log`` decoded by cantools to a DBC message; messages counted by name."""
    lines = cantools_decode(log)
    frames = read_frames(log).frames
    assert len(lines) == len(frames) > 0
    bad = [line for line in lines if not DECODED.match(line)]
    assert bad == [], bad[:5]
    counts: dict[str, int] = {}
    names = {m.frame_id: m.name for m in load_dbc().messages}
    for line, fid in zip(lines, frames.arbitration_id.tolist()):
        name = DECODED.match(line).group("name")
        assert name == names[fid], line
        counts[name] = counts.get(name, 0) + 1
    return counts


def test_a_bridge_log_decodes_frame_by_frame_with_cantools(tmp_path):
    from pals_cli.main import cli

    out = tmp_path / "run"
    r = CliRunner().invoke(cli, run_args(out, 0.5, *formats(".log")))
    assert r.exit_code == 0, r.output
    log = out / "bus.log"
    assert b" 080#\n" in log.read_bytes()  # the bridge's SYNC: no counter byte
    counts = assert_every_frame_decodes(log)
    # 0.5 s at 200 Hz: about 100 SYNC cycles, each SYNC followed by the TPDOs
    assert counts["SYNC"] >= 100
    for name in ("DRIVE_TPDO1", "DRIVE_TPDO2", "RIG_IO_TPDO1"):
        assert abs(counts[name] - counts["SYNC"]) <= 2, (name, counts)


def test_the_sample_log_decodes_frame_by_frame_with_cantools():
    counts = assert_every_frame_decodes(SAMPLE_LOG)
    # 5 s at 200 Hz and a heartbeat per node every 100 ms (tests/files/rig-2hz-sample.md)
    assert counts == {
        "SYNC": 1000,
        "DRIVE_TPDO1": 1000,
        "DRIVE_TPDO2": 1000,
        "RIG_IO_TPDO1": 1000,
        "DRIVE_RPDO1": 1000,
        "DRIVE_HEARTBEAT": 50,
        "RIG_IO_HEARTBEAT": 50,
    }
