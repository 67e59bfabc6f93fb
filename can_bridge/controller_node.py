"""The controller node: SYNC producer, NMT master, CiA 402 enabling sequence, the control law.

One cycle per SYNC period: send SYNC, collect the TPDOs the drive (node 1) and rig I/O (node 2)
send after it, run the :class:`ControlLaw` on them and send RPDO1 at once (latched at the next
SYNC: one period of command latency). ``realtime`` timing: SYNC k at t0 + k * period, a SYNC
later than half a period an overrun, lost slots skipped; ``lockstep``: SYNC k+1 as soon as cycle
k is done (deterministic, as fast as the machine allows). The law is handed in (pals_cli builds
the H-inf scheme, :class:`HinfLaw` around a :class:`SchemeStep`; :class:`DeflectionRateLaw` for
protocol tests).

Safety: a lost heartbeat, TPDOs missing for ``tpdo_timeout_periods`` cycles or the drive leaving
OPERATION ENABLED on its own command quick stop and a non-zero exit code; a quick stop on the
drive's communication deadline that this node's own lateness (or the bus) caused is recovered
(at most ``max_recoveries_per_min``); bus-off flushes the transmit queue (docs/bridge.md).
"""

from __future__ import annotations

import array
import collections
import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Protocol, Sequence

import can

from can_bridge.bus import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, RigCodec
from can_bridge.cia402 import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    MODE_POSITION,
    MODE_TORQUE,
    SW_WARNING,
    EmcyCode,
    State,
    state_of_statusword,
)
from can_bridge.dbc import DRIVE_NODE_ID, RIG_IO_NODE_ID
from can_bridge.drive_node import RIG_TPDO1, RPDO1, RPDO2, TPDO1, TPDO2
from can_bridge.nmt import (
    HEARTBEAT_BASE,
    NMT_COB_ID,
    SYNC_COB_ID,
    HeartbeatConsumer,
    NmtCommand,
    RunClock,
)
from can_bridge.realtime import CycleGc, wait_until

log = logging.getLogger(__name__)

#: plausibility bounds (Table II): peak current 7.5 A, K_e 0.51 N*m/A, 3000 rpm, gearbox 40:1
PEAK_CURRENT_A = 7.5
PEAK_TORQUE_NM = 7.5 * 0.51
HSS_SPEED_LIMIT_RAD_S = 3000.0 * 2.0 * math.pi / 60.0
LSS_SPEED_LIMIT_RAD_S = HSS_SPEED_LIMIT_RAD_S / 40.0
#: the drive's LSS position window (cia402.CommandLimits.max_lss_angle_rad)
MAX_LSS_ANGLE_RAD = 0.6

CYCLE_TPDOS = (TPDO1, TPDO2, RIG_TPDO1)
#: every identifier the controller sends: on a datagram bus their loopback copies are dropped
#: in the kernel (bus.make_bus ``own_ids``)
OWN_IDS = (NMT_COB_ID, SYNC_COB_ID, RPDO1, RPDO2)
#: at a cycle's TPDO deadline, longest the controller drains frames already queued [s]
DRAIN_BUDGET_S = 0.0003

EXIT_OK = 0
EXIT_CONFIG = 2  # a node never appeared, bad setup
EXIT_SAFETY = 3  # lost node, missing TPDOs, drive left operation enabled


class ControlLaw(Protocol):
    """What the controller node runs once per cycle on the decoded TPDO values (SI units)."""

    mode: int  #: CiA 402 mode the law commands: 10 torque, 8 position

    def reset(self) -> None: ...

    def step(self, y: Mapping[str, float]) -> tuple[float, float]:
        """(target_torque_Nm at the motor shaft, target_lss_angle_rad) for the next period."""


class DeflectionRateLaw:
    """A protocol-test law (not the paper's controller): damping on the suspension deflection rate.

    torque mode: T_em* = -gain * d(l_s)/dt [N*m per m/s], the deflection rate by backward
    difference over one period; position mode: theta_LSS* = gain_pos * l_s [rad per m]. Enough
    to make commands move and to test clamps; the H-inf scheme is :class:`HinfLaw`.
    """

    def __init__(
        self,
        mode: int = MODE_TORQUE,
        period_s: float = 0.005,
        gain: float = 5.0,
        gain_pos: float = 2.0,
    ):
        self.mode = mode
        self.period_s = period_s
        self.gain = gain
        self.gain_pos = gain_pos
        self._last: float | None = None

    def reset(self) -> None:
        self._last = None

    def step(self, y):
        dl = float(y["suspension_deflection_m"])
        rate = 0.0 if self._last is None else (dl - self._last) / self.period_s
        self._last = dl
        if self.mode == MODE_TORQUE:
            return -self.gain * rate, 0.0
        return 0.0, self.gain_pos * dl


class SchemeStep(Protocol):
    """A discrete H-inf scheme with its state, as ``pals simulate`` runs it at each SYNC
    (``drake_systems.hinf_law.SchemeController``; pals_cli builds it and hands it over)."""

    period_s: float  #: its sample period [s]

    def reset(self) -> None: ...

    def step(self, y: Sequence[float]) -> tuple[Sequence[float], Sequence[float]]:
        """y = [suspension_deflection_m, sprung_acceleration_m_s2] -> (command, control):
        command = [mode, target_torque_Nm, target_lss_angle_rad], control = the /control
        values [control_effort, rocker_torque_ref_Nm, lss_angle_ref_rad]."""


class HinfLaw:
    """The paper's H-inf scheme on the bus: a :class:`SchemeStep` fed from the TPDOs.

    y = [suspension_deflection_m, sprung_acceleration_m_s2] from rig I/O TPDO1, command = target
    torque at the motor shaft (torque scheme, mode 10) or target LSS angle (position scheme,
    mode 8). ``last_control`` keeps the /control topic values [control_effort,
    rocker_torque_ref_Nm, lss_angle_ref_rad].
    """

    def __init__(self, scheme: str, controller: SchemeStep):
        if scheme not in ("torque", "position"):
            raise ValueError(f"scheme must be torque or position, got {scheme!r}")
        self.scheme = scheme
        self.ctl = controller
        self.mode = MODE_TORQUE if scheme == "torque" else MODE_POSITION
        self.last_control = (0.0, 0.0, 0.0)

    @property
    def period_s(self) -> float:
        return float(self.ctl.period_s)

    def reset(self) -> None:
        self.ctl.reset()

    def step(self, y):
        command, control = self.ctl.step(
            [float(y["suspension_deflection_m"]), float(y["sprung_acceleration_m_s2"])]
        )
        self.last_control = tuple(float(c) for c in control)
        return float(command[1]), float(command[2])


#: SYNCs a lockstep controller lets the logger fall behind (:class:`LoggerPace`)
PACE_LAG_SYNCS = 1000


@dataclass
class ControllerConfig:
    """Timing and safety settings of the controller node (times in s)."""

    rate_hz: float = 200.0
    timing: str = "realtime"  # "realtime" | "lockstep"
    duration_s: float | None = 10.0  # controlled time from the first enabled cycle
    sync_counter: bool = False  # 1-byte SYNC counter 1..240
    heartbeat_timeout_s: float = 0.35  # > 3 heartbeat periods of 100 ms (0x1016)
    tpdo_timeout_periods: int = 3  # consecutive cycles without the TPDOs -> stop
    lockstep_wait_s: float = 0.5  # lockstep: how long to wait for a cycle's TPDOs
    boot_timeout_s: float = 3.0  # wait for both nodes' heartbeats before NMT start
    enable_timeout_s: float = 2.0  # CiA 402 enabling sequence must finish within this
    stop_cycles: int = 3  # cycles of "shutdown" at the end of a clean run
    #: realtime: the last part of the wait for a SYNC slot polled without blocking [s]
    spin_s: float = 1e-4
    #: a command sent more than this many periods after the previous one is late (own stall)
    late_command_periods: float = 2.0
    #: re-enable after a quick stop our own stall caused at most this often per minute (0: never)
    max_recoveries_per_min: int = 3
    #: a quick stop seen within this time [s] of our own late command counts as caused by it
    recovery_window_s: float = 0.5
    #: lockstep: the gateway logger's progress file (``pals bridge log --progress-file``); SYNCs
    #: wait while that logger is more than ``pace_lag_syncs`` behind (:class:`LoggerPace`)
    pace_file: str | None = None
    pace_lag_syncs: int = PACE_LAG_SYNCS

    def __post_init__(self):
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 1000.0):
            raise ValueError(f"control rate must be 1..1000 Hz, got {self.rate_hz!r}")
        if self.timing not in ("realtime", "lockstep"):
            raise ValueError(f"timing must be realtime or lockstep, got {self.timing!r}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


CONTROLLER_COUNTERS = (
    "cycles",
    "enabled_cycles",
    "overruns",
    "skipped_slots",
    "missing_tpdo_cycles",
    "duplicate_tpdo",
    "unknown_id",
    "bad_length",
    "non_data",
    "error_frames",
    "bus_off",
    "bus_off_cycles",
    "unsent_sync_cycles",
    "tx_errors",
    "reenables",
    "emcy_received",
    "node_reboots",
    "frames",
    "implausible_tpdo",
    "state_unconfirmed",
    "command_saturated",
    "bad_heartbeats",
    "syncs_sent",
    "late_commands",
    "recoveries",
)

#: EMCY codes of the drive's communication deadline (its quick stop on a lost controller)
COMM_EMCY = (int(EmcyCode.HEARTBEAT_OR_LIFEGUARD), int(EmcyCode.RPDO_TIMEOUT))


#: Cycles whose SYNC->RPDO latency and SYNC lateness the percentiles are taken over (about
#: 65 s at 1 kHz, 5.5 min at 200 Hz); the maximum is over the whole run.
LATENCY_WINDOW = 1 << 16


class LoggerPace:
    """Lockstep: SYNC k+1 waits while the gateway logger is more than ``max_lag`` SYNCs behind.

    A lockstep run goes as fast as the drive and the controller; the logger, a third process
    with no real-time priority, can fall behind, and a datagram bus drops what a receive buffer
    cannot hold, so the log of a long run lost its end (docs/bridge.md). The logger's progress
    file holds every SYNC it has received (``syncs_seen``), rewritten at its flushes, every 2048
    frames while it is behind and once it has caught up. A wait lasts at most ``wait_max_s``
    (below a lockstep drive's 1 s RPDO deadline) and then the cycle goes on; a logger whose
    count has not moved for ``stale_s`` of waiting (gone, or writing no progress) is not waited
    for again. The default lag, 1000 SYNCs (~5000 frames), fits a receive buffer capped at
    4 MiB.
    """

    def __init__(
        self,
        path: str,
        max_lag: int = PACE_LAG_SYNCS,
        wait_max_s: float = 0.5,
        stale_s: float = 3.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.path = path
        self.max_lag = int(max_lag)
        self.wait_max_s = float(wait_max_s)
        self.stale_s = float(stale_s)
        self.clock, self.sleep = clock, sleep
        self.seen = 0  # the logger's SYNCs at the last read
        self.waits = 0
        self.waited_s = 0.0
        self.timeouts = 0
        self.gave_up: str | None = None
        self._stale_waited = 0.0  # waiting time since the count last moved [s]
        self._next_read = 0.0

    def _read(self) -> None:
        try:
            with open(self.path, encoding="utf-8") as f:
                seen = int(json.load(f)["syncs_seen"])
        except (OSError, ValueError, KeyError, TypeError):
            return  # not written yet, or mid-replace: the last count stands
        if seen != self.seen:
            self._stale_waited = 0.0
        self.seen = seen

    def wait(self, sent: int) -> None:
        """Before SYNC number ``sent + 1``: wait while the logger lags more than ``max_lag``."""
        if self.gave_up is not None or sent - self.seen <= self.max_lag:
            return
        t0 = self.clock()
        if t0 < self._next_read:  # behind by the last count: read again at most every 20 ms
            return
        self._next_read = t0 + 0.02
        self._read()
        now = t0
        while sent - self.seen > self.max_lag:
            if now - t0 >= self.wait_max_s:
                self.timeouts += 1
                break
            self.sleep(0.005)
            before = self.seen
            self._read()
            step = self.clock() - now
            now += step
            if self.seen == before:
                self._stale_waited += step
                if self._stale_waited >= self.stale_s:
                    self.gave_up = f"logger progress unchanged for {self.stale_s:g} s of waiting"
                    log.warning("controller: %s; not waiting for it any more", self.gave_up)
                    break
        if now > t0:
            self.waits += 1
            self.waited_s += now - t0

    def as_dict(self) -> dict:
        return {
            "max_lag_syncs": self.max_lag,
            "logger_syncs_seen": self.seen,
            "waits": self.waits,
            "waited_s": round(self.waited_s, 6),
            "timeouts": self.timeouts,
            "gave_up": self.gave_up,
        }


class SampleWindow:
    """The last ``maxlen`` samples [s] and the largest of all (``peak``).

    A ring in one preallocated ``array('d')``: appending allocates nothing (no float objects,
    no deque blocks), so the controller's memory is flat from the first cycle on.
    """

    def __init__(self, maxlen: int = LATENCY_WINDOW):
        self.maxlen = int(maxlen)
        self._buf = array.array("d", bytes(8 * self.maxlen))
        self._n = 0  # samples appended in all
        self.peak: float | None = None

    def append(self, x: float) -> None:
        self._buf[self._n % self.maxlen] = x
        self._n += 1
        if self.peak is None or x > self.peak:
            self.peak = x

    def __len__(self) -> int:
        return min(self._n, self.maxlen)

    def __iter__(self):
        if self._n <= self.maxlen:
            return iter(self._buf[: self._n])
        i = self._n % self.maxlen
        return iter(self._buf[i:] + self._buf[:i])

    def __bool__(self) -> bool:
        return self._n > 0


@dataclass
class ControllerResult:
    exit_code: int
    reason: str
    counts: dict[str, int]
    latencies_s: list[float] = field(default_factory=list)  # SYNC sent -> RPDO1 sent
    sync_lateness_s: list[float] = field(default_factory=list)  # realtime: SYNC vs its slot
    wall_time_s: float = 0.0
    cycles_per_s: float = 0.0  # SYNC cycles per second of the control loop (boot excluded)
    implausible: dict[str, int] = field(default_factory=dict)  # rejected TPDOs by reason
    max_command_gap_s: float = 0.0  # longest time between two RPDO1 sent [s]
    gc: dict = field(default_factory=dict)
    pace: dict | None = None  # lockstep with a logger to keep pace with: LoggerPace.as_dict

    def summary(self) -> dict:
        def pct(xs, q):
            if not xs:
                return None
            s = sorted(xs)
            return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]

        return {
            "node": "controller",
            "exit_code": self.exit_code,
            "reason": self.reason,
            "counts": dict(self.counts),
            "implausible_tpdo_by_reason": dict(self.implausible),
            "wall_time_s": self.wall_time_s,
            "cycles_per_s": self.cycles_per_s,
            "sync_to_rpdo_s": {
                "p50": pct(self.latencies_s, 50),
                "p99": pct(self.latencies_s, 99),
                "max": _peak(self.latencies_s),
            },
            "sync_lateness_s": {
                "p99": pct(self.sync_lateness_s, 99),
                "max": _peak(self.sync_lateness_s),
            },
            "max_command_gap_s": self.max_command_gap_s,
            "gc": dict(self.gc),
            "pace": self.pace,
        }


def _peak(xs) -> float | None:
    peak = getattr(xs, "peak", None)
    return peak if peak is not None else (max(xs) if xs else None)


class _Stop(Exception):
    def __init__(self, code: int, reason: str):
        super().__init__(reason)
        self.code, self.reason = code, reason


class ControllerNode:
    """Runs the controller side of the bus. ``run(stop)`` returns a :class:`ControllerResult`.

    ``trace``: if a list is given, one dict per enabled cycle is appended (cycle, y, command),
    for tests and the equivalence check.
    """

    def __init__(
        self,
        bus,
        law: ControlLaw,
        config: ControllerConfig | None = None,
        codec: RigCodec | None = None,
        clock: Callable[[], float] = time.perf_counter,
        trace: list | None = None,
    ):
        self.bus = bus
        self.law = law
        self.cfg = config or ControllerConfig()
        self.codec = codec or RigCodec()
        self.clock = clock
        self.trace = trace
        self.counts = {k: 0 for k in CONTROLLER_COUNTERS}
        self.hb = HeartbeatConsumer()
        self.hb.watch(DRIVE_NODE_ID, self.cfg.heartbeat_timeout_s)
        self.hb.watch(RIG_IO_NODE_ID, self.cfg.heartbeat_timeout_s)
        # lockstep: a second consumer on the run's time (the SYNC count, as a lockstep drive
        # produces them); a node is lost only when silent on both clocks, so a drive producing
        # on either (a wall-clock drive, or a lockstep one slower than real time) stays heard
        self.run_clock: RunClock | None = None
        self.hb_run: HeartbeatConsumer | None = None
        if self.cfg.timing == "lockstep":
            self.run_clock = RunClock("sync", self.cfg.period_s)
            self.hb_run = HeartbeatConsumer()
            for node in (DRIVE_NODE_ID, RIG_IO_NODE_ID):
                self.hb_run.watch(node, self.cfg.heartbeat_timeout_s)
        self._cycle: dict[int, dict[str, float]] = {}
        self._copies: dict[int, list[dict[str, float]]] = {}
        self._sync_counter = 0
        self._bus_off = False
        self._last_bus_problem_s: float | None = None
        self.command = (0.0, 0.0)
        self.drive_state: State | None = None
        # Bounded (the last LATENCY_WINDOW cycles, exact peak kept): one float per cycle grew
        # the controller by ~0.8 MB/min at 200 Hz in the campaign's soak (bench/campaign.py).
        self.latencies: SampleWindow = SampleWindow()
        self.lateness: SampleWindow = SampleWindow()
        self.emcy: collections.deque[tuple[float, int]] = collections.deque(maxlen=1024)
        self.rejected: dict[str, int] = {}  # implausible TPDOs by reason
        self._loop_start: float | None = None
        self._loop_end: float | None = None
        self._accepted: dict[int, dict[str, float]] = {}
        self._accepted_cycle: dict[int, int] = {}
        self._last_rpdo_s: float | None = None
        self._late_window: tuple[float, float] | None = None  # (previous, late) RPDO1 times
        self._drive_comm_emcy_s: float | None = None
        self._recovery_times: collections.deque[float] = collections.deque(maxlen=64)
        self.max_command_gap_s = 0.0
        self._last_hb_check_s: float | None = None
        self.gc = CycleGc(clock=clock)
        self.pace: LoggerPace | None = None
        if self.cfg.timing == "lockstep" and self.cfg.pace_file:
            self.pace = LoggerPace(self.cfg.pace_file, self.cfg.pace_lag_syncs)

    # -- transmit --------------------------------------------------------------------------
    def _send(
        self, frame_id: int, values: Mapping[str, float] | None = None, data: bytes = b""
    ) -> bool:
        if self._bus_off:
            return False
        msg = (
            self.codec.frame(frame_id, values)
            if values is not None
            else can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
        )
        try:
            self.bus.send(msg)
            return True
        except can.CanError as exc:
            self.counts["tx_errors"] += 1
            self._last_bus_problem_s = self.clock()
            log.debug("controller: send 0x%03X failed: %s", frame_id, exc)
            return False

    def _nmt(self, command: NmtCommand, node: int = 0) -> None:
        self._send(NMT_COB_ID, {"nmt_command": int(command), "nmt_node_id": node})

    def _sync(self) -> bool:
        if self.cfg.sync_counter:
            self._sync_counter = self._sync_counter % 240 + 1
            ok = self._send(SYNC_COB_ID, data=bytes([self._sync_counter]))  # not a DBC signal
        else:
            ok = self._send(SYNC_COB_ID, data=b"")
        self.counts["syncs_sent"] += ok
        if ok and self.run_clock is not None:
            self.run_clock.on_sync(self.clock())
        return ok

    def _rpdo1(self, controlword: int, torque: float, angle: float) -> bool:
        ok = self._send(
            RPDO1,
            {"controlword": controlword, "target_torque_Nm": torque, "target_lss_angle_rad": angle},
        )
        if ok:
            now = self.clock()
            prev = self._last_rpdo_s
            if prev is not None:
                gap = now - prev
                if gap > self.max_command_gap_s:
                    self.max_command_gap_s = gap
                if gap > self.cfg.late_command_periods * self.cfg.period_s:
                    # our own stall (or a skipped slot): the drive's deadline may have fired
                    self.counts["late_commands"] += 1
                    self._late_window = (prev, now)
            self._last_rpdo_s = now
        return ok

    # -- receive ---------------------------------------------------------------------------
    def _handle(self, msg: can.Message, now: float) -> None:
        self.counts["frames"] += 1
        if msg.is_error_frame:
            self.counts["error_frames"] += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self.counts["bus_off"] += 1
                self._bus_off = True
                self._last_bus_problem_s = now
                self._flush()
            if msg.arbitration_id & CAN_ERR_RESTARTED:
                # Back on the bus: drop anything queued during the outage; commands are computed
                # fresh from the next cycle's TPDOs.
                self._flush()
                self._bus_off = False
                self._last_bus_problem_s = now
            return
        if msg.is_remote_frame or msg.is_extended_id:
            self.counts["non_data"] += 1
            return
        fid = msg.arbitration_id
        n = len(msg.data)
        if not self.codec.knows(fid):
            self.counts["unknown_id"] += 1
            return
        if not self.codec.length_ok(fid, n):
            self.counts["bad_length"] += 1
            return
        if fid in CYCLE_TPDOS:
            v = self.codec.decode(fid, msg.data)
            why = self._implausible(fid, v)
            if why:
                self.counts["implausible_tpdo"] += 1
                self.rejected[why] = self.rejected.get(why, 0) + 1
                return
            copies = self._copies.setdefault(fid, [])
            copies.append(v)
            if fid in self._cycle:
                # A second plausible copy within one cycle: a spoofing node or a replay. The
                # cycle uses the copy closest to the last unambiguous sample (_resolve).
                self.counts["duplicate_tpdo"] += 1
                return
            self._cycle[fid] = v
        elif HEARTBEAT_BASE < fid <= HEARTBEAT_BASE + 0x7F:
            node = fid - HEARTBEAT_BASE
            state = self.codec.decode(fid, msg.data)["heartbeat_nmt_state"]
            if self.hb_run is not None:
                self.hb_run.on_heartbeat(node, int(state), self.run_clock.now(now))
            if self.hb.on_heartbeat(node, int(state), now):
                self.counts["node_reboots"] += 1
                log.warning("controller: node %d sent boot-up mid-run (rebooted)", node)
                self._rebooted = node
        elif 0x081 <= fid <= 0x0FF:
            v = self.codec.decode(fid, msg.data)
            self.counts["emcy_received"] += 1
            self.emcy.append((now, int(v["emcy_error_code"])))
            if fid == 0x080 + DRIVE_NODE_ID and int(v["emcy_error_code"]) in COMM_EMCY:
                self._drive_comm_emcy_s = now
            log.info("controller: EMCY from node %d: 0x%04X", fid - 0x80, int(v["emcy_error_code"]))

    def _implausible(self, fid: int, v: dict[str, float]) -> str | None:
        """Why a TPDO cannot be a real sample (None if it can): range, rate of change, counter.

        Bounds: the drive's peak torque and current (Table II: 7.5 A, x K_e) with 5 % margin,
        1.5x the 3000 rpm speed limit, an LSS angle that moves at most 1.5x the speed limit per
        period since the last accepted sample, a valid CiA 402 state and mode, and a rig I/O
        counter 1..3 ahead of the last accepted one (up to two samples lost; resynchronised
        after 3 cycles without an accepted one). The angle check is skipped after
        ``tpdo_timeout_periods`` cycles without an accepted TPDO1.
        """
        last = self._accepted.get(fid)
        gap = self.counts["cycles"] - self._accepted_cycle.get(fid, -(10**9))
        if fid == TPDO1:
            if state_of_statusword(int(v["statusword"])) is None:
                return "statusword"
            if abs(v["electromagnetic_torque_Nm"]) > 1.05 * PEAK_TORQUE_NM:
                return "torque_range"
            if last is not None and gap <= self.cfg.tpdo_timeout_periods:
                step = 1.5 * LSS_SPEED_LIMIT_RAD_S * self.cfg.period_s * max(gap, 1) + 2e-3
                if abs(v["lss_angle_rad"] - last["lss_angle_rad"]) > step:
                    return "lss_angle_rate"
        elif fid == TPDO2:
            if int(v["mode_of_operation_display"]) not in (MODE_TORQUE, MODE_POSITION):
                return "mode"
            if abs(v["hss_speed_rad_s"]) > 1.5 * HSS_SPEED_LIMIT_RAD_S:
                return "speed_range"
            if abs(v["iq_A"]) > 1.05 * PEAK_CURRENT_A:
                return "current_range"
        elif fid == RIG_TPDO1:
            if last is not None and gap <= 3:
                ahead = (int(v["rig_io_sample_counter"]) - int(last["rig_io_sample_counter"])) % 256
                if not 1 <= ahead <= 3:
                    return "rig_counter"
        return None

    def _resolve(self) -> None:
        """Pick one copy per TPDO for this cycle; unambiguous ones become the new reference.

        Where a cycle brought several plausible copies of one TPDO (spoofing), the one closest
        to the last unambiguous sample is used and the reference is left alone, so a spoofed
        copy can never become the yardstick for the real node's next frame.
        """
        key = {
            TPDO1: "lss_angle_rad",
            TPDO2: "hss_speed_rad_s",
            RIG_TPDO1: "suspension_deflection_m",
        }
        for fid, copies in self._copies.items():
            if len(copies) == 1:
                self._accepted[fid] = copies[0]
                self._accepted_cycle[fid] = self.counts["cycles"]
                continue
            ref = self._accepted.get(fid)
            if ref is not None:
                k = key[fid]
                self._cycle[fid] = min(copies, key=lambda v: abs(v[k] - ref[k]))

    def _flush(self) -> None:
        flush = getattr(self.bus, "flush_tx_buffer", None)
        if flush is not None:
            try:
                flush()
            except (can.CanError, NotImplementedError):
                pass

    def _receive_until(self, deadline: float, until_cycle_complete: bool) -> bool:
        """Process frames until ``deadline`` (or the cycle's TPDOs are all in). True if complete."""
        while True:
            if until_cycle_complete and len(self._cycle) == len(CYCLE_TPDOS):
                return True
            now = self.clock()
            remaining = deadline - now
            if remaining <= 0:
                if until_cycle_complete and len(self._cycle) < len(CYCLE_TPDOS):
                    # What is already queued arrived in time: after our own stall (or behind
                    # background traffic) the TPDOs may be waiting in the socket. Drain a
                    # bounded amount before calling the cycle incomplete.
                    budget_end = now + DRAIN_BUDGET_S
                    while len(self._cycle) < len(CYCLE_TPDOS) and self.clock() < budget_end:
                        msg = self.bus.recv(timeout=0.0)
                        if msg is None:
                            break
                        self._handle(msg, self.clock())
                return len(self._cycle) == len(CYCLE_TPDOS)
            msg = self.bus.recv(timeout=remaining)
            if msg is not None:
                self._handle(msg, self.clock())

    # -- phases ----------------------------------------------------------------------------
    def _boot(self, stop: threading.Event) -> None:
        t0 = self.clock()
        self.hb.start(t0)
        if self.hb_run is not None:
            self.hb_run.start(self.run_clock.now(t0))
        while not stop.is_set():
            if all(w.state is not None for w in self.hb.nodes.values()):
                break
            if self.clock() - t0 > self.cfg.boot_timeout_s:
                missing = [n for n, w in self.hb.nodes.items() if w.state is None]
                raise _Stop(
                    EXIT_CONFIG,
                    f"no heartbeat from node(s) {missing} within {self.cfg.boot_timeout_s} s",
                )
            self._receive_until(self.clock() + 0.02, False)
        self._nmt(NmtCommand.START, 0)
        self._send(RPDO2, {"mode_of_operation": self.law.mode})

    def _controlword_for(self, state: State | None, cycle_in_state: int) -> int:
        if state == State.SWITCH_ON_DISABLED:
            return CW_SHUTDOWN
        if state == State.READY_TO_SWITCH_ON:
            return CW_SWITCH_ON
        if state in (State.SWITCHED_ON, State.OPERATION_ENABLED):
            return CW_ENABLE_OPERATION
        if state == State.FAULT:
            # fault reset is the rising edge of bit 7: alternate 0 / bit 7
            return CW_FAULT_RESET if cycle_in_state % 2 else CW_DISABLE_VOLTAGE
        if state == State.QUICK_STOP_ACTIVE:
            return CW_DISABLE_VOLTAGE  # transition 12, then the sequence again
        return CW_DISABLE_VOLTAGE

    def _wait_slot(self, target: float) -> None:
        """Handle frames until the SYNC slot ``target``; the last ``spin_s`` without blocking."""

        def receive(timeout: float) -> None:
            msg = self.bus.recv(timeout=timeout)
            if msg is not None:
                self._handle(msg, self.clock())

        wait_until(target, receive, self.clock, self.cfg.spin_s)

    def _recoverable(self, now: float, state: State | None, statusword: int) -> str | None:
        """Why the drive's quick stop is one of its communication deadline that the controller
        knows the cause of (None if it is not): the drive said so (EMCY 0x8130 / 0x8250, the
        statusword's warning bit) within ``recovery_window_s``, and either this node itself
        sent a command late just before (its own stall) or it sent every command on time (the
        commands were late on the way: the bus, or the machine delivering them)."""
        cfg = self.cfg
        if cfg.max_recoveries_per_min <= 0 or state != State.QUICK_STOP_ACTIVE:
            return None
        if not statusword & SW_WARNING:
            return None  # no warning bit: not the drive's own (communication) quick stop
        emcy = self._drive_comm_emcy_s
        if emcy is None or now - emcy > cfg.recovery_window_s:
            return None  # the drive did not say "controller lost / RPDO timeout"
        recent = [t for t in self._recovery_times if now - t < 60.0]
        if len(recent) >= cfg.max_recoveries_per_min:
            return None
        if self._late_window is not None:
            before, late = self._late_window
            if now - late <= cfg.recovery_window_s and emcy >= before:
                return f"own command gap {1e3 * (late - before):.1f} ms"
        return "commands sent on time, late on the way to the drive"

    def run(self, stop: threading.Event | None = None) -> ControllerResult:
        # gc: everything imported frozen, then collected by the loop in the slack before a
        # SYNC slot (a full collection mid-run otherwise stalls the loop for tens of ms)
        self.gc.enter()
        try:
            return self._run(stop)
        finally:
            self.gc.exit()

    def _run(self, stop: threading.Event | None) -> ControllerResult:
        stop = stop or threading.Event()
        t_start = self.clock()
        code, reason = EXIT_OK, "duration reached"
        try:
            self._boot(stop)
            self._loop(stop)
            if stop.is_set():
                reason = "stopped"
            self._shutdown_drive(clean=True)
        except _Stop as s:
            code, reason = s.code, s.reason
            log.error("controller: %s", reason)
            self._shutdown_drive(clean=False)
        wall = self.clock() - t_start
        loop = (self._loop_end or self.clock()) - (self._loop_start or t_start)
        self.counts["bad_heartbeats"] = self.hb.bad_heartbeats
        return ControllerResult(
            code,
            reason,
            dict(self.counts),
            self.latencies,
            self.lateness,
            wall,
            self.counts["cycles"] / loop if loop > 0 else 0.0,
            dict(self.rejected),
            self.max_command_gap_s,
            self.gc.as_dict(),
            self.pace.as_dict() if self.pace is not None else None,
        )

    def _shutdown_drive(self, clean: bool) -> None:
        """Clean: shutdown (torque off) for a few cycles, then NMT pre-operational.

        Safety stop: quick stop + zero targets, sent twice (a lone frame may be lost), then NMT
        pre-operational so that no PDO is processed any more.
        """
        cw = CW_SHUTDOWN if clean else CW_QUICK_STOP
        self.command = (0.0, 0.0)
        # lockstep: a clean stop's cycles wait for their TPDOs as the loop's do (the log stays
        # whole on a loaded machine); a safety stop does not wait on a drive that may be gone
        lockstep = self.cfg.timing == "lockstep"
        wait = self.cfg.lockstep_wait_s if clean and lockstep else min(self.cfg.period_s, 0.01)
        # the cycle's RPDO1 was already sent: each stop cycle is SYNC (latches the previous
        # RPDO1), TPDOs, then the stop command; a final SYNC latches the last one.
        for _ in range(self.cfg.stop_cycles if clean else 2):
            self._cycle, self._copies = {}, {}
            self._sync()
            self._receive_until(self.clock() + wait, True)
            self._rpdo1(cw, 0.0, 0.0)
        self._cycle, self._copies = {}, {}
        self._sync()
        self._receive_until(self.clock() + wait, True)
        self._nmt(NmtCommand.ENTER_PRE_OPERATIONAL, 0)

    def _loop(self, stop: threading.Event) -> None:
        cfg = self.cfg
        period = cfg.period_s
        lockstep = cfg.timing == "lockstep"
        n_run = None if cfg.duration_s is None else int(round(cfg.duration_s / period))
        t0 = self.clock()
        self._loop_start = t0
        slot = 0
        missing_run = 0
        state_cycles = 0
        enabled = False
        enable_started = t0
        self._rebooted = None
        while not stop.is_set():
            # ---- SYNC -------------------------------------------------------------------
            if not lockstep:
                target = t0 + slot * period
                now = self.clock()
                if now < target:
                    self.gc.maybe_collect(target - now - 2 * cfg.spin_s)
                    self._wait_slot(target)
                    now = self.clock()
                late = now - target
                # the whole lateness is recorded (a stall of k periods shows as k periods)
                self.lateness.append(late)
                if late >= period:
                    skipped = int(late // period)
                    self.counts["skipped_slots"] += skipped
                    self.counts["overruns"] += 1
                    slot += skipped
                    late -= skipped * period
                elif late > 0.5 * period:
                    self.counts["overruns"] += 1
            elif self.pace is not None:
                self.pace.wait(self.counts["syncs_sent"])
            self._cycle = {}
            self._copies = {}
            t_sync = self.clock()
            sent = self._sync()
            self.counts["cycles"] += 1
            slot += 1
            # ---- collect this cycle's TPDOs --------------------------------------------------
            deadline = t_sync + (cfg.lockstep_wait_s if lockstep else 0.9 * period)
            if sent:
                complete = self._receive_until(deadline, True)
            else:
                # off the bus (or the SYNC failed): keep receiving - the controller's error
                # frames (restart) arrive here - but send nothing until the next slot
                self._receive_until(t_sync + period, False)
                complete = False
            now = self.clock()
            self._check_heartbeats(now)
            if self._rebooted is not None:
                node, self._rebooted = self._rebooted, None
                raise _Stop(EXIT_SAFETY, f"node {node} rebooted mid-run (boot-up message)")
            if self._bus_off or not sent:
                self.counts["bus_off_cycles" if self._bus_off else "unsent_sync_cycles"] += 1
                if (
                    self._last_bus_problem_s is not None
                    and now - self._last_bus_problem_s > cfg.heartbeat_timeout_s
                    and self._bus_off
                ):
                    raise _Stop(EXIT_SAFETY, f"bus-off for more than {cfg.heartbeat_timeout_s} s")
                continue
            if not complete:
                self.counts["missing_tpdo_cycles"] += 1
                missing_run += 1
                if missing_run >= cfg.tpdo_timeout_periods:
                    have = sorted(f"0x{f:03X}" for f in self._cycle)
                    raise _Stop(
                        EXIT_SAFETY,
                        f"TPDOs missing for {missing_run} consecutive cycles "
                        f"(got {have or 'none'})",
                    )
                # hold the last command for this cycle; a fresh one needs fresh measurements
                if enabled:
                    self._rpdo1(CW_ENABLE_OPERATION, *self.command)
                continue
            missing_run = 0
            self._resolve()
            y = {**self._cycle[TPDO1], **self._cycle[TPDO2], **self._cycle[RIG_TPDO1]}
            state = state_of_statusword(int(y["statusword"]))
            state_cycles = state_cycles + 1 if state == self.drive_state else 0
            self.drive_state = state
            # ---- CiA 402 --------------------------------------------------------------
            if enabled and state != State.OPERATION_ENABLED and state_cycles == 0:
                # a state change seen once may be a spoofed frame: act when the next cycle
                # confirms it (a real quick stop or fault persists); hold the command meanwhile
                self.counts["state_unconfirmed"] += 1
                self._rpdo1(CW_ENABLE_OPERATION, *self.command)
                continue
            if enabled and state != State.OPERATION_ENABLED:
                recent_bus_problem = (
                    self._last_bus_problem_s is not None
                    and now - self._last_bus_problem_s < 2 * cfg.heartbeat_timeout_s
                )
                own_stall = (
                    None
                    if recent_bus_problem
                    else self._recoverable(now, state, int(y["statusword"]))
                )
                if not recent_bus_problem and not own_stall:
                    raise _Stop(
                        EXIT_SAFETY,
                        f"drive left operation enabled: "
                        f"{state.value if state else 'unknown statusword'} "
                        f"(statusword 0x{int(y['statusword']):04X})",
                    )
                # our own bus outage or stall made the drive quick-stop: enable again from scratch
                self.counts["reenables"] += 1
                if own_stall:
                    self.counts["recoveries"] += 1
                    self._recovery_times.append(now)
                    self._late_window = None
                    log.warning(
                        "controller: the drive quick-stopped on its communication "
                        "deadline (%s); re-enabling",
                        own_stall,
                    )
                else:
                    log.warning("controller: re-enabling the drive after a bus outage")
                enabled = False
                enable_started = now
            if not enabled:
                if state == State.OPERATION_ENABLED:
                    enabled = True
                    self.law.reset()
                else:
                    if now - enable_started > cfg.enable_timeout_s and not lockstep:
                        raise _Stop(
                            EXIT_SAFETY,
                            f"drive not enabled within {cfg.enable_timeout_s}"
                            f" s (state {state.value if state else '?'})",
                        )
                    self.command = (0.0, 0.0)
                    self._rpdo1(self._controlword_for(state, state_cycles), 0.0, 0.0)
                    self.latencies.append(self.clock() - t_sync)
                    continue
            # ---- control --------------------------------------------------------------
            torque, angle = self.law.step(y)
            # saturate to what the drive accepts (it clamps there too, and rejects far beyond)
            sat_t = max(-PEAK_TORQUE_NM, min(PEAK_TORQUE_NM, float(torque)))
            sat_a = max(-MAX_LSS_ANGLE_RAD, min(MAX_LSS_ANGLE_RAD, float(angle)))
            if (sat_t, sat_a) != (torque, angle):
                self.counts["command_saturated"] += 1
            self.command = (sat_t, sat_a)
            self._rpdo1(CW_ENABLE_OPERATION, *self.command)
            self.latencies.append(self.clock() - t_sync)
            if self.trace is not None:
                self.trace.append(
                    {
                        "cycle": self.counts["enabled_cycles"],
                        "y": y,
                        "target_torque_Nm": self.command[0],
                        "target_lss_angle_rad": self.command[1],
                    }
                )
            self.counts["enabled_cycles"] += 1
            if n_run is not None and self.counts["enabled_cycles"] >= n_run:
                self._loop_end = self.clock()
                return

    def _check_heartbeats(self, now: float) -> None:
        # Our own stall (checks further apart than 2 periods + 20 ms) is not the nodes' silence:
        # frames they sent meanwhile are queued and handled now; the excess is credited.
        last, self._last_hb_check_s = self._last_hb_check_s, now
        if last is not None:
            blind = (now - last) - (2 * self.cfg.period_s + 0.02)
            if blind > 0:
                self.hb.credit(blind, now)
        if self._bus_off:
            return  # we hear nobody while off the bus; the bus-off deadline covers it
        lost = self.hb.expired(now)
        if lost and self.hb_run is not None:
            lost = [n for n in self.hb_run.expired(self.run_clock.now(now)) if n in lost]
        if lost:
            raise _Stop(
                EXIT_SAFETY,
                f"heartbeat of node(s) {lost} lost (> {self.cfg.heartbeat_timeout_s} s)",
            )
