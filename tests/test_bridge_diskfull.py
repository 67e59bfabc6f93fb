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
from pathlib import Path

import pytest

from analysis.mcap_io import read_mcap
from can_bridge.logs import read_frames
from can_bridge.run import RunConfig, run_bridge


@pytest.fixture
def full_disk(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=48k", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_disk_full_stops_the_logger_not_the_loop(full_disk, capfd):
    duration = 3.0
    summary = run_bridge(RunConfig(scheme="torque", duration_s=duration, out_dir=str(full_disk / "run"),
                                   plant="inertia", law="test", formats=(".mcap", ".log")))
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

    # what was written before the disk filled is readable (MCAP up to its last chunk)
    run = full_disk / "run"
    frames = read_frames(run / "bus.log").frames
    assert len(frames) > 100
    m = read_mcap(run / "bus.mcap")
    assert m.raw_can is not None and len(m.raw_can) > 0
