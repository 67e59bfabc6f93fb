"""Stalls: a late controller, a paused machine, a stall while enabling, recovery after a quick stop.

The drive tests run :meth:`DriveNode.run` itself on a fake clock with a scripted bus (the
frames a controller would send, at given times, and the stalls as jumps of the clock while the
drive waits), so the timing is exact and the tests cannot be disturbed by the machine. The
controller tests run both nodes as threads on python-can's virtual bus in real time, under
SCHED_FIFO where permitted (other load on the machine otherwise starves the drive's thread: the
drive then credits its own stall and the injected one makes no quick stop), with the stall
injected into the controller's own loop (its control law sleeping).
"""

from __future__ import annotations

import collections
import itertools
import threading
import time

import can
import pytest

from can_bridge.bus import RigCodec, make_bus
from can_bridge.cia402 import EmcyCode, State
from can_bridge.controller_node import (
    EXIT_OK,
    EXIT_SAFETY,
    ControllerConfig,
    ControllerNode,
    DeflectionRateLaw,
)
from can_bridge.drive_node import DRIVE_EMCY, RPDO1, RPDO2, DriveConfig, DriveNode, InertiaPlant

CODEC = RigCodec()
_chan = itertools.count()


class FakeClock:
    def __init__(self, t: float = 1.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


class ScriptedBus:
    """Frames at given times [s on the fake clock]; ``pauses`` are (start, end) windows in which
    nothing runs: a recv() that begins inside one returns at its end (the drive was blind)."""

    def __init__(
        self,
        clock: FakeClock,
        events: list[tuple[float, can.Message]],
        pauses: list[tuple[float, float]] = (),
        stop_at: float = 10.0,
    ):
        self.clock = clock
        self.events = collections.deque(sorted(events, key=lambda e: e[0]))
        self.pauses = list(pauses)
        self.stop_at = stop_at
        self.stop = threading.Event()
        self.sent: list[tuple[float, can.Message]] = []

    def send(self, msg, timeout=None):
        self.sent.append((self.clock.t, msg))

    def recv(self, timeout=None):
        now = self.clock.t
        for s, e in self.pauses:
            if s <= now < e:
                self.clock.t = now = e
        if self.events and self.events[0][0] <= now:
            return self.events.popleft()[1]
        nxt = now + (timeout or 0.0)
        if self.events and self.events[0][0] <= nxt:
            self.clock.t = max(now, self.events[0][0])
            return self.events.popleft()[1]
        self.clock.t = nxt
        if nxt >= self.stop_at:
            self.stop.set()
        return None

    def flush_tx_buffer(self):
        pass


def msg(fid, t, **values):
    m = (
        CODEC.frame(fid, values)
        if values
        else can.Message(arbitration_id=fid, data=b"", is_extended_id=False)
    )
    m.timestamp = t  # the kernel receive time (the drive's clock here, see _wall_to_clock)
    return m


def controller_frames(period: float, syncs: list[float], rpdo_after: float = 3e-4):
    """NMT start + mode, then per SYNC time: SYNC, and RPDO1 ``rpdo_after`` [s] later (the
    first three SYNCs carry the enabling sequence shutdown / switch on / enable operation)."""
    ev = [
        (syncs[0] - period, msg(0x000, syncs[0] - period, nmt_command=1, nmt_node_id=0)),
        (syncs[0] - period, msg(RPDO2, syncs[0] - period, mode_of_operation=10)),
        (
            syncs[0] - 0.5 * period,
            msg(
                RPDO1,
                syncs[0] - 0.5 * period,
                controlword=0x06,
                target_torque_Nm=0.0,
                target_lss_angle_rad=0.0,
            ),
        ),
    ]
    cws = [0x07, 0x0F]
    for k, t in enumerate(syncs):
        ev.append((t, msg(0x080, t)))
        cw = cws[k] if k < len(cws) else 0x0F
        ev.append(
            (
                t + rpdo_after,
                msg(
                    RPDO1,
                    t + rpdo_after,
                    controlword=cw,
                    target_torque_Nm=0.0,
                    target_lss_angle_rad=0.0,
                ),
            )
        )
    return ev


def run_drive(period: float, events, pauses=(), stop_at: float = 2.0, **cfg):
    clock = FakeClock()
    bus = ScriptedBus(clock, events, pauses, stop_at)
    d = DriveNode(bus, InertiaPlant(), DriveConfig(period_s=period, **cfg), clock=clock)
    d._wall_to_clock = 0.0  # message timestamps are on the fake clock
    summary = d.run(bus.stop)
    emcy = [
        (t, CODEC.decode(DRIVE_EMCY, m.data)["emcy_error_code"])
        for t, m in bus.sent
        if m.arbitration_id == DRIVE_EMCY
    ]
    return d, summary, emcy


def slots(
    period: float,
    n: int,
    t0: float = 1.1,
    skip: tuple[int, ...] = (),
    late: dict[int, float] | None = None,
) -> list[float]:
    """SYNC times t0 + k * period for k < n, without the slots in ``skip``, some ``late``."""
    late = late or {}
    return [t0 + k * period + late.get(k, 0.0) for k in range(n) if k not in skip]


# -- the drive's deadline ----------------------------------------------------------------------


def test_controller_one_period_late_does_not_quick_stop():
    T = 0.01
    # 20 times the controller misses one slot (stopped for one period just before it) and the
    # next SYNC is 2 ms late: the command gap is 2.2 periods, under the (3 - 1/2)-period deadline
    skip = tuple(range(20, 420, 20))
    sy = slots(T, 440, skip=skip, late={k + 1: 0.002 for k in skip})
    d, s, emcy = run_drive(T, controller_frames(T, sy), stop_at=sy[-1] + T)
    assert s["counts"]["quick_stops"] == 0 and emcy == []
    assert s["cia402_state"] == "operation_enabled"
    assert s["counts"]["own_stalls"] == 0  # the drive itself was never blind


def test_controller_late_beyond_the_deadline_quick_stops_within_3_periods():
    T = 0.01
    sy = slots(T, 60)
    # the controller stops after the SYNC at index 40 (its RPDO1 at +0.3 ms is the last)
    ev = [e for e in controller_frames(T, sy) if e[0] <= sy[40] + 1e-3]
    d, s, emcy = run_drive(T, ev, stop_at=sy[40] + 0.2)
    assert s["counts"]["quick_stops"] == 1 and s["quick_stop_reason"] == "controller_lost"
    t_last = sy[40] + 3e-4
    assert emcy and emcy[0][1] == EmcyCode.HEARTBEAT_OR_LIFEGUARD
    assert 2.5 * T < emcy[0][0] - t_last <= 3 * T


def test_machine_pause_is_not_held_against_the_controller():
    T = 0.005
    # the whole machine pauses for 80 ms (16 periods): no frame is sent, the drive does not run;
    # then the controller resumes with one SYNC at once (slots skipped, not sent in a burst)
    t_pause, t_resume = 1.1 + 50 * T + 1e-3, 1.1 + 50 * T + 0.081
    sy = [t for t in slots(T, 300) if not t_pause <= t < t_resume + 1e-4]
    sy.append(t_resume + 1e-4)
    ev = controller_frames(T, sorted(sy))
    d, s, emcy = run_drive(T, ev, pauses=[(t_pause, t_resume)], stop_at=max(sy) + T)
    assert s["counts"]["quick_stops"] == 0, d.events
    assert s["counts"]["own_stalls"] >= 1 and s["own_stalls"]["blind_s"] > 0.07


def test_controller_lost_during_a_pause_quick_stop_soon_after_the_resume():
    T = 0.005
    t_pause, t_resume = 1.1 + 50 * T + 1e-3, 1.1 + 50 * T + 0.081
    ev = [e for e in controller_frames(T, slots(T, 300)) if e[0] < t_pause]
    d, s, emcy = run_drive(T, ev, pauses=[(t_pause, t_resume)], stop_at=2.0)
    assert s["counts"]["quick_stops"] == 1
    # within the resume grace (1.5 periods) + one watchdog tick of the drive running again
    assert t_resume < emcy[0][0] <= t_resume + 1.5 * T + T / 4 + 1e-6


def test_pause_while_enabling_does_not_fault_the_start_up():
    T = 0.005
    sy0 = slots(T, 300)
    # the pause starts right after the SYNC that enabled operation (index 2: "enable operation"
    # latched) - the moment the start-up used to fail at on a loaded machine
    t_pause, t_resume = sy0[2] + 1e-4, sy0[2] + 0.06
    sy = [t for t in sy0 if not t_pause <= t < t_resume + 1e-4] + [t_resume + 1e-4]
    ev = controller_frames(T, sorted(sy))
    d, s, emcy = run_drive(T, ev, pauses=[(t_pause, t_resume)], stop_at=2.0)
    assert s["counts"]["quick_stops"] == 0 and s["cia402_state"] == "operation_enabled"
    assert s["counts"]["own_stalls"] >= 1


# -- the controller's recovery -----------------------------------------------------------------


class StallingLaw(DeflectionRateLaw):
    """The test law, stalling once for ``stall_s`` [s] in ``where`` ("step" at its ``at``-th
    call, "reset" at its first call after the loop started: the enabling moment)."""

    def __init__(self, period_s: float, stall_s: float, where: str = "step", at: int = 30):
        super().__init__(period_s=period_s)
        self.stall_s, self.where, self.at = stall_s, where, at
        self.calls = {"step": 0, "reset": 0}

    def _maybe(self, what):
        self.calls[what] += 1
        if what == self.where and self.calls[what] == self.at:
            time.sleep(self.stall_s)

    def reset(self):
        super().reset()
        self._maybe("reset")

    def step(self, y):
        self._maybe("step")
        return super().step(y)


def _fifo(target, *args):
    """``target`` in a thread under SCHED_FIFO, as `pals bridge` runs its nodes: the only stall
    these tests see is the one they inject, not other load on the machine (normal scheduling
    where the right to it is missing)."""

    def run():
        import os

        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))  # this thread only
        except (AttributeError, OSError):
            pass
        out.append(target(*args))

    out: list = []
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th, out


def run_pair(law, rate_hz=100.0, duration_s=1.0, **ctl_cfg):
    ch = f"pals-stall-{next(_chan)}"
    dbus, cbus = make_bus("virtual", ch), make_bus("virtual", ch)
    drive = DriveNode(dbus, InertiaPlant(), DriveConfig(period_s=1.0 / rate_hz))
    stop = threading.Event()
    th, _ = _fifo(drive.run, stop)
    try:
        ctl = ControllerNode(
            cbus,
            law,
            ControllerConfig(rate_hz=rate_hz, timing="realtime", duration_s=duration_s, **ctl_cfg),
        )
        tc, res = _fifo(ctl.run)
        tc.join(60)
    finally:
        stop.set()
        th.join(5)
        dbus.shutdown()
        cbus.shutdown()
    assert res, "the controller did not finish"
    return res[0], drive


def test_controller_recovers_after_its_own_stall_made_the_drive_quick_stop():
    T = 0.01
    res, drive = run_pair(StallingLaw(T, stall_s=8 * T, where="step", at=30))
    assert drive.counts["quick_stops"] >= 1
    assert drive.sm.quick_stop_reason is None or drive.sm.state != State.QUICK_STOP_ACTIVE
    assert res.exit_code == EXIT_OK, res.reason
    assert res.counts["recoveries"] >= 1 and res.counts["late_commands"] >= 1
    assert res.counts["enabled_cycles"] == 100


def test_stall_while_enabling_start_up_recovers_by_itself():
    T = 0.01
    res, drive = run_pair(StallingLaw(T, stall_s=8 * T, where="reset", at=1))
    assert drive.counts["quick_stops"] >= 1
    assert res.exit_code == EXIT_OK, res.reason
    assert res.counts["recoveries"] >= 1 and res.counts["enabled_cycles"] == 100


def test_no_recovery_when_disabled_controller_stops_in_the_safe_state():
    T = 0.01
    res, drive = run_pair(
        StallingLaw(T, stall_s=8 * T, where="step", at=30), max_recoveries_per_min=0
    )
    assert res.exit_code == EXIT_SAFETY and "drive left operation enabled" in res.reason
    assert res.counts["recoveries"] == 0 and drive.counts["quick_stops"] >= 1


# -- real-time set-up --------------------------------------------------------------------------


def test_realtime_setup_falls_back_with_one_warning_where_not_permitted(monkeypatch, caplog):
    import os

    from can_bridge import realtime

    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime, "_mlockall", lambda: (False, "Operation not permitted"))
    with caplog.at_level("WARNING", logger="can_bridge.realtime"):
        st = realtime.setup_realtime(50)
    assert st.priority == 0 and not st.memory_locked
    assert len(st.warnings) == 2 and "normal scheduling" in st.warnings[0]
    assert len([r for r in caplog.records if r.name == "can_bridge.realtime"]) == 2
    assert realtime.setup_realtime(0).as_dict() == {
        "sched_fifo_priority": 0,
        "cpus": None,
        "memory_locked": False,
        "warnings": [],
    }


def test_cpu_lists_and_bad_cpu_option_is_one_error_line():
    from click.testing import CliRunner

    from can_bridge.realtime import parse_cpus
    from pals_cli.main import cli

    assert parse_cpus("0-1") == (0, 1) and parse_cpus("1,0") == (0, 1) and parse_cpus("") is None
    with pytest.raises(ValueError):
        parse_cpus("1-0")
    r = CliRunner().invoke(
        cli,
        [
            "bridge",
            "controller",
            "--interface",
            "virtual",
            "--scheme",
            "torque",
            "--law",
            "test",
            "--cpus",
            "x",
            "--duration",
            "0.1",
        ],
    )
    assert r.exit_code == 2 and "error: --cpus" in r.output and "Traceback" not in r.output


def test_cycle_gc_collects_only_with_slack_and_restores_the_collector():
    import gc

    from can_bridge.realtime import CycleGc

    clock = FakeClock(0.0)
    g = CycleGc(every_s=1.0, min_slack_s=2e-4, clock=clock)
    was = gc.isenabled()
    g.enter()
    try:
        assert not gc.isenabled()
        clock.t = 2.0
        g.maybe_collect(1e-4)  # no slack: not now
        assert g.runs == 0
        g.maybe_collect(5e-4)
        assert g.runs == 1
        g.maybe_collect(5e-4)  # within every_s of the last run
        assert g.runs == 1
    finally:
        g.exit()
    assert gc.isenabled() == was


def test_recovery_only_for_the_drives_communication_deadline_and_rate_limited():
    from can_bridge.cia402 import SW_WARNING, State

    clock = FakeClock(10.0)
    ctl = ControllerNode(
        ScriptedBus(clock, []), DeflectionRateLaw(), ControllerConfig(), clock=clock
    )
    qs = State.QUICK_STOP_ACTIVE
    assert ctl._recoverable(10.0, qs, 0x0297) is None  # no EMCY from the drive
    ctl._drive_comm_emcy_s = 9.99
    assert ctl._recoverable(10.0, qs, 0x0297 & ~SW_WARNING) is None  # not its own quick stop
    assert ctl._recoverable(10.0, State.FAULT, 0x0297) is None
    assert "on time" in ctl._recoverable(10.0, qs, 0x0297)
    ctl._late_window = (9.90, 9.985)
    assert "own command gap 85.0 ms" in ctl._recoverable(10.0, qs, 0x0297)
    assert ctl._recoverable(10.6, qs, 0x0297) is None  # EMCY older than the window
    ctl._recovery_times.extend([9.0, 9.5, 9.9])  # 3 in the last minute
    assert ctl._recoverable(10.0, qs, 0x0297) is None
    off = ControllerNode(
        ScriptedBus(clock, []),
        DeflectionRateLaw(),
        ControllerConfig(max_recoveries_per_min=0),
        clock=clock,
    )
    off._drive_comm_emcy_s = 9.99
    assert off._recoverable(10.0, qs, 0x0297) is None
