"""Disk full under a running bridge: the control loop keeps its safety behaviour.

`pals bridge run` on python-can's virtual bus (nodes as threads) with its output directory on a
48 kB tmpfs, so the gateway logger runs out of space about a second into a 3-s run. Expected:
the controller and the drive go on to the end of the run as if nothing happened (the loop's
period and the drive's limits do not depend on the logger), the run reports the logger's failure
as a problem with a non-zero exit code instead of raising, no thread dies with a traceback, and
what the logger wrote before the disk filled is readable. Needs root (to mount the tmpfs).
"""

from __future__ import annotations

import os
import subprocess

import numpy as np
import pytest

from can_bridge.logfiles import read_frames, read_mcap
from can_bridge.run import RunConfig, run_bridge

DISK_BYTES = 48 * 1024


@pytest.fixture
def full_disk(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={DISK_BYTES // 1024}k", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(
            ["umount", "-l", str(mnt)], capture_output=True
        )  # lazy: even if a file is open


def test_disk_full_stops_the_logger_not_the_loop(full_disk, capfd):
    duration = 3.0
    summary = run_bridge(
        RunConfig(
            scheme="torque",
            duration_s=duration,
            out_dir=str(full_disk / "run"),
            plant="inertia",
            law="test",
            formats=(".mcap", ".log"),
        )
    )
    err = capfd.readouterr().err
    assert "Traceback" not in err

    # the run names the failure and does not call itself a success
    assert summary["exit_code"] != 0
    assert any("logger failed" in p and "No space left on device" in p for p in summary["problems"])

    # the loop ran its whole duration at its period, enabled, and the drive stayed within limits
    ctl, drive = summary["controller"], summary["drive"]
    assert ctl["exit_code"] == 0 and ctl["reason"] == "duration reached"
    assert ctl["counts"]["enabled_cycles"] >= 0.95 * duration * 200
    assert drive["quick_stop_reason"] is None
    assert drive["counts"]["rpdo_timeouts"] == 0
    assert abs(drive["max_applied_torque_Nm"]) <= 3.825

    # what was written before the disk filled is readable: the candump text up to its last
    # whole line, the MCAP up to its last whole chunk
    run = full_disk / "run"
    parsed = read_frames(run / "bus.log")
    assert parsed.unparsed_lines <= 1  # at most the line the disk cut
    log_keys = _keys(
        parsed.frames.timestamp,
        parsed.frames.arbitration_id,
        [bytes(d[:n]) for d, n in zip(parsed.frames.data, parsed.frames.dlc)],
    )
    m = read_mcap(run / "bus.mcap")
    raw = m.raw_can
    mcap_keys = (
        []
        if raw is None
        else _keys(raw["time_s"], raw["arbitration_id"], [bytes(d) for d in raw["data"]])
    )
    # the disk filled: the logs took it (a page per file may stay unused). Which file holds
    # how much of it depends on when each one's buffered block or chunk went out (the
    # logger's flushes are on the wall clock), so only the share of both is fixed.
    assert sum(p.stat().st_size for p in run.iterdir()) > DISK_BYTES - 4 * 4096
    # both files hold the first frames of the same bus traffic, in its order
    n = min(len(log_keys), len(mcap_keys))
    assert log_keys[:n] == mcap_keys[:n]
    # the candump text goes out in 8 kB blocks, the MCAP in chunks of up to 64 KiB before
    # compression: the text never lags so far that the disk holds less than ~10 kB of it
    assert len(log_keys) > 250


def _keys(time_s, ids, payloads) -> list[tuple[int, int, bytes]]:
    """(time [us], identifier, payload) per frame: candump text has microseconds."""
    t_us = np.round(np.asarray(time_s, float) * 1e6).astype(np.int64)
    return list(zip(t_us.tolist(), np.asarray(ids).astype(int).tolist(), payloads))
