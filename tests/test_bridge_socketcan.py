"""The bridge on real SocketCAN (``vcan0``), the user's setup; skipped where the kernel has no CAN.

Set up on a CAN-capable Linux: ``ip link add dev vcan0 type vcan && ip link set vcan0 up``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from bridge_nodes import run_args

from analysis.errors import ConfigError
from can_bridge.bus import make_bus, socketcan_available

pytestmark = pytest.mark.socketcan
REPO = Path(__file__).resolve().parents[1]
OK, WHY = socketcan_available("vcan0")
needs_vcan = pytest.mark.skipif(not OK, reason=WHY or "no vcan0")


def test_missing_socketcan_channel_is_one_config_error():
    """Runs everywhere: a SocketCAN channel that does not exist is one clear line, no traceback."""
    with pytest.raises(ConfigError, match="cannot open CAN bus socketcan/pals-no-such-can"):
        make_bus("socketcan", "pals-no-such-can")


@needs_vcan
def test_frames_cross_vcan0_between_two_buses():
    import can

    a, b = make_bus("socketcan", "vcan0"), make_bus("socketcan", "vcan0")
    try:
        a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        msg = b.recv(1.0)
        assert msg is not None and msg.arbitration_id == 0x080
    finally:
        a.shutdown()
        b.shutdown()


@needs_vcan
def test_bridge_run_on_vcan0_three_processes(tmp_path):
    out = tmp_path / "run"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "pals_cli.main",
            *run_args(out, 1, "--interface", "socketcan", "--channel", "vcan0"),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    run = json.loads((out / "run.json").read_text())
    assert run["return_codes"] == {"logger": 0, "drive": 0, "controller": 0}
    assert run["controller"]["counts"]["enabled_cycles"] == 200
