"""A lockstep run's log is whole on a slow or loaded machine: every cycle's TPDOs between its
SYNC and the next (the clean stop's cycles too), and no frame the bus carried left out of the
log when the logger is told to stop while behind.
"""

from __future__ import annotations

import itertools
import threading
import time

import can

from can_bridge.bus import OrderedVirtualBus, make_bus
from can_bridge.controller_node import EXIT_OK, ControllerConfig, ControllerNode, DeflectionRateLaw
from can_bridge.drive_node import RIG_TPDO1, TPDO1, TPDO2, DriveConfig, DriveNode, InertiaPlant
from can_bridge.logfiles import read_frames
from can_bridge.logger import GatewayLogger, log_bus
from can_bridge.nmt import SYNC_COB_ID

_chan = itertools.count()
TPDOS = (TPDO1, TPDO2, RIG_TPDO1)


class SlowTpdoBus(OrderedVirtualBus):
    """A drive that takes ``delay_s`` to put each TPDO on the bus (a loaded machine)."""

    delay_s = 0.012

    def send(self, msg, timeout=None):
        if msg.arbitration_id in TPDOS:
            time.sleep(self.delay_s)
        super().send(msg, timeout)


def test_a_slow_drive_s_stop_cycles_are_whole_in_lockstep():
    channel = f"whole-{next(_chan)}"
    dbus = SlowTpdoBus(channel=channel)
    drive = DriveNode(dbus, InertiaPlant(), DriveConfig(sync_timeout_s=1.0))
    listener = make_bus("virtual", channel)
    cbus = make_bus("virtual", channel)
    stop = threading.Event()
    t = threading.Thread(target=drive.run, args=(stop,), daemon=True)
    t.start()
    try:
        ctl = ControllerNode(
            cbus, DeflectionRateLaw(), ControllerConfig(timing="lockstep", duration_s=0.05)
        )
        res = ctl.run()
        time.sleep(0.1)
    finally:
        stop.set()
        t.join(5)
    frames = list(iter(lambda: listener.recv(0.2), None))
    for b in (dbus, listener, cbus):
        b.shutdown()
    assert res.exit_code == EXIT_OK, res.reason
    assert res.counts["missing_tpdo_cycles"] == 0
    # from the first SYNC the drive answers (it is operational) to the last: each cycle has
    # its three TPDOs, once each; the clean stop is 3 shutdown cycles and a final SYNC
    ids = [m.arbitration_id for m in frames]
    syncs = [i for i, f in enumerate(ids) if f == SYNC_COB_ID]
    cycles = [ids[a:b] for a, b in zip(syncs, syncs[1:] + [len(ids)])]
    first = next(k for k, c in enumerate(cycles) if TPDO1 in c)
    answered = cycles[first:]
    assert len(answered) >= 10 + 3 + 1
    for k, c in enumerate(answered):
        assert sorted(f for f in c if f in TPDOS) == sorted(TPDOS), (k, [hex(f) for f in c])


def test_the_logger_told_to_stop_logs_what_the_bus_already_gave_it(tmp_path):
    channel = f"drain-{next(_chan)}"
    tx, rx = make_bus("virtual", channel), make_bus("virtual", channel)
    n = 300
    for k in range(n):  # all received before the logger runs: it is behind by all of them
        tx.send(can.Message(arbitration_id=TPDO1, data=bytes([k % 256] * 8), is_extended_id=False))
    stop = threading.Event()
    stop.set()
    summary = log_bus(rx, GatewayLogger([tmp_path / "bus.log"]), stop)
    tx.shutdown()
    rx.shutdown()
    assert summary["frames"] == n
    got = read_frames(tmp_path / "bus.log").frames
    assert [int(d[0]) for d in got.data] == [k % 256 for k in range(n)]
