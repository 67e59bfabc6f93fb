"""Node 1 (CiA 402 servo drive) and node 2 (rig I/O) of the rig bus, around an injected plant.

One :class:`DriveNode` answers for both node-IDs on one bus: NMT and heartbeats for each, the
CiA 402 state machine of node 1, and the synchronous PDOs of both. CiA 301 timing: an RPDO
received between SYNC k-1 and SYNC k is latched at SYNC k; at SYNC k the node sends the TPDOs
with the plant's state at SYNC k, then steps the plant one SYNC period under the latched
command, so a command computed from the TPDOs of SYNC k acts from SYNC k+1.

The plant is a :class:`Plant` (``step(dt_s, mode, target_torque_Nm, target_lss_angle_rad) ->
{schema signal: value}``): the rig model pals_cli hands it, or :class:`InertiaPlant` for protocol
tests. Its time base is the SYNC count (SYNC k is plant time k * period), which makes
``--lockstep`` deterministic. Every latched target passes :class:`can_bridge.cia402.CommandGuard`;
an RPDO1 target beyond ``REJECT_FACTOR`` times the limits is rejected whole. The fault reaction
(no valid RPDO1, the drive's own blind time not counted): :class:`DriveConfig`, docs/bridge.md.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Protocol

import can

from can_bridge import cia402
from can_bridge.bus import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, RigCodec
from can_bridge.cia402 import (
    MODE_POSITION,
    MODE_TORQUE,
    VALID_MODES,
    Cia402StateMachine,
    CommandGuard,
    CommandLimits,
    EmcyCode,
    RpdoWatchdog,
    State,
)
from can_bridge.dbc import DRIVE_NODE_ID, RIG_IO_NODE_ID
from can_bridge.nmt import (
    HEARTBEAT_BASE,
    NMT_COB_ID,
    SYNC_COB_ID,
    NmtCommand,
    NmtSlave,
    RunClock,
)
from can_bridge.realtime import CycleGc

log = logging.getLogger(__name__)

RPDO1 = 0x200 + DRIVE_NODE_ID
RPDO2 = 0x300 + DRIVE_NODE_ID
TPDO1 = 0x180 + DRIVE_NODE_ID
TPDO2 = 0x280 + DRIVE_NODE_ID
RIG_TPDO1 = 0x180 + RIG_IO_NODE_ID
DRIVE_EMCY = 0x080 + DRIVE_NODE_ID
#: every identifier the drive node sends (the drive's and the rig I/O node's frames): on a
#: datagram bus their loopback copies are dropped in the kernel (bus.make_bus ``own_ids``)
OWN_IDS = (
    TPDO1,
    TPDO2,
    RIG_TPDO1,
    DRIVE_EMCY,
    HEARTBEAT_BASE + DRIVE_NODE_ID,
    HEARTBEAT_BASE + RIG_IO_NODE_ID,
)

#: an RPDO1 target beyond this multiple of the drive's limit is rejected, not clamped
REJECT_FACTOR = 1.5
#: longest the drive processes queued frames before it runs its time-driven checks [s]
DRAIN_BUDGET_S = 0.0005

#: the schema signals a plant must return (what the TPDOs carry)
PLANT_SIGNALS = (
    "lss_angle_rad",
    "electromagnetic_torque_Nm",
    "hss_speed_rad_s",
    "iq_A",
    "sprung_acceleration_m_s2",
    "suspension_deflection_m",
    "road_position_m",
)


class Plant(Protocol):
    def step(
        self, dt_s: float, mode: int, target_torque_Nm: float, target_lss_angle_rad: float
    ) -> Mapping[str, float]:
        """Advance by ``dt_s`` [s] under the command; schema signals at the end of the step."""


class InertiaPlant:
    """A protocol-test plant: motor + LSS as one inertia, a sinusoidal road, no suspension.

    Not the rig model: it exists so the CAN state machines and timing can be tested without
    Drake. LSS inertia ``inertia_kgm2`` [kg*m^2] driven by G * T_em through the 40:1 gearbox with
    viscous loss ``damping_Nms_per_rad``, held to equilibrium by ``stiffness_Nm_per_rad`` (the
    LSS stiffness k_LSS = 3300 N*m/rad, as if the rocker were fixed: the peak 153 N*m twists it
    by 0.046 rad at most); mode 8 closes a PD loop on the LSS angle; torque follows
    the target without lag (T_em = K_e i_q). The "rig I/O" signals are a 2 Hz, 13.75 mm road and
    a deflection proportional to the LSS angle (rocker lever 74.2 mm) so that every TPDO field
    moves.
    """

    def __init__(
        self,
        inertia_kgm2: float = 0.2,
        damping_Nms_per_rad: float = 20.0,
        stiffness_Nm_per_rad: float = 3300.0,
        torque_constant_Nm_per_A: float = 0.51,
        gear_ratio: float = 40.0,
        position_kp_Nm_per_rad: float = 40.0,
        position_kd_Nms_per_rad: float = 1.0,
        max_torque_Nm: float = 3.825,
    ):
        self.J = inertia_kgm2
        self.c = damping_Nms_per_rad
        self.k = stiffness_Nm_per_rad
        self.ke = torque_constant_Nm_per_A
        self.G = gear_ratio
        self.kp = position_kp_Nm_per_rad
        self.kd = position_kd_Nms_per_rad
        self.max_torque = max_torque_Nm
        self.t = 0.0
        self.theta = 0.0
        self.omega = 0.0
        self.torque = 0.0
        self.steps = 0

    def outputs(self) -> dict[str, float]:
        road = 0.01375 * math.sin(2 * math.pi * 2.0 * self.t)
        return {
            "lss_angle_rad": self.theta,
            "electromagnetic_torque_Nm": self.torque,
            "hss_speed_rad_s": self.G * self.omega,
            "iq_A": self.torque / self.ke,
            "sprung_acceleration_m_s2": -0.5 * (2 * math.pi * 2.0) ** 2 * road,
            "suspension_deflection_m": 0.0742 * self.theta,
            "road_position_m": road,
        }

    def step(self, dt_s, mode, target_torque_Nm, target_lss_angle_rad):
        if mode == MODE_POSITION:
            tq = (self.kp * (target_lss_angle_rad - self.theta) - self.kd * self.omega) / self.G
        else:
            tq = target_torque_Nm
        self.torque = max(-self.max_torque, min(self.max_torque, tq))
        # semi-implicit Euler on substeps: enough for a protocol-test plant
        n = max(1, int(math.ceil(dt_s / 2.5e-4)))  # 0.25 ms substeps: omega_n * h = 0.03
        h = dt_s / n
        for _ in range(n):
            accel = (self.G * self.torque - self.c * self.omega - self.k * self.theta) / self.J
            self.omega += h * accel
            self.theta += h * self.omega
        self.t += dt_s
        self.steps += 1
        return self.outputs()


@dataclass
class DriveConfig:
    """Timing and safety settings of the drive node (times in s)."""

    period_s: float = 0.005  # communication cycle period 0x1006 = plant step
    rpdo_timeout_periods: int = 3  # SYNC periods without valid RPDO1 -> quick stop
    sync_timeout_s: float | None = None  # wall clock without valid RPDO1 (None: N - 1/2 periods)
    limits: CommandLimits = field(default_factory=CommandLimits)
    #: "enabled": the plant (and its road) starts at the first SYNC in OPERATION ENABLED, so plant
    #: time 0 is the first controlled period, as in ``pals simulate``; before that the rig rests at
    #: equilibrium. "first_sync": the plant runs from the first SYNC.
    road_start: str = "enabled"
    emcy_inhibit_s: float = 0.1  # 0x1015 inhibit time for repeated non-safety EMCY
    #: mode 8: sub-steps of the linear target interpolation over one period (1: staircase); the
    #: position-scheme metrics match ``pals simulate`` within ~1 % at 20 (lockstep default),
    #: within ~4 % of total power at 5 (real-time default: each sub-step is a plant step)
    csp_substeps: int = 5
    heartbeat_period_s: float = 0.1
    #: heartbeat producer time: "wall" (the node's clock) or "sync" (the SYNC count, for
    #: --lockstep: the 0x1017 cycle kept in the controlled time; nmt.RunClock)
    heartbeat_clock: str = "wall"
    #: a gap between two watchdog checks longer than the loop's tick + drain budget + this
    #: [s] is the drive's own stall; the excess is blind time (None: a tenth of a period)
    stall_allowance_s: float | None = None
    #: after its own stall the drive waits at most this many periods [of its running time] for
    #: the controller to be heard again (the controller, paused with it, resumes at once)
    resume_grace_periods: float = 1.5

    @property
    def effective_sync_timeout_s(self) -> float:
        """Default (N - 1/2) periods after the last valid RPDO1: the RPDO arrives early in its
        period, so the quick stop (and its EMCY) is on the bus within N periods of it, while
        N - 1 missing commands in a row are still tolerated."""
        if self.sync_timeout_s is not None:
            return self.sync_timeout_s
        return (self.rpdo_timeout_periods - 0.5) * self.period_s


#: reject / event counters of the drive node (all start at 0, all reported)
DRIVE_COUNTERS = (
    "frames",
    "syncs",
    "tpdos_sent",
    "rpdo1",
    "rpdo2",
    "rpdo1_extra_in_period",
    "rpdo1_out_of_range",
    "unknown_id",
    "bad_length",
    "non_data",
    "extended_id",
    "error_frames",
    "bad_mode",
    "sync_counter_gap",
    "rpdo_not_operational",
    "nmt_commands",
    "tx_errors",
    "quick_stops",
    "emcy_sent",
    "rpdo_timeouts",
    "sync_timeouts",
    "bus_off",
    "tx_flushed",
    "plant_steps",
    "own_stalls",
    "late_syncs",
)

#: events kept for the summary and the tests (oldest dropped: a flood must not grow memory)
EVENTS_KEPT = 1024


class DriveNode:
    """Nodes 1 and 2 on one bus. Call :meth:`run` (a loop) or feed :meth:`handle`/:meth:`poll`."""

    def __init__(
        self,
        bus,
        plant: Plant,
        config: DriveConfig | None = None,
        codec: RigCodec | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.bus = bus
        self.plant = plant
        self.cfg = config or DriveConfig()
        self.codec = codec or RigCodec()
        self.clock = clock
        self.nmt_drive = NmtSlave(DRIVE_NODE_ID, self.cfg.heartbeat_period_s)
        self.nmt_rig = NmtSlave(RIG_IO_NODE_ID, self.cfg.heartbeat_period_s)
        self.run_clock = RunClock(self.cfg.heartbeat_clock, self.cfg.period_s)
        self.counts = {k: 0 for k in DRIVE_COUNTERS}
        self._reset_application()
        # the plant's signals at rest (RigStepper: signals(); InertiaPlant: outputs())
        initial = getattr(plant, "outputs", None) or getattr(plant, "signals", None)
        self.y: dict[str, float] = (
            dict(initial()) if callable(initial) else {s: 0.0 for s in PLANT_SIGNALS}
        )
        self.plant_started = False
        self.plant_time_s = 0.0
        self.rig_counter = 0
        self._last_sync_counter: int | None = None
        self._last_emcy_s: dict[int, float] = {}
        self._bus_off = False
        #: (time, what): for logs and tests; bounded
        self.events: collections.deque[tuple[float, str]] = collections.deque(maxlen=EVENTS_KEPT)
        self.blind_s = 0.0  # total own-stall time not held against the controller [s]
        self.max_stall_s = 0.0  # longest own stall (gap between watchdog checks) [s]
        self.max_sync_delay_s = 0.0  # longest SYNC kernel receive -> handled [s]
        self._last_sync_s: float | None = None
        self.gc = CycleGc(clock=clock)
        self._wall_to_clock = self.clock() - time.time()  # msg.timestamp -> this node's clock
        #: applied command of the last SYNC: (mode, torque N*m, LSS angle rad)
        self.applied = (MODE_TORQUE, 0.0, 0.0)
        self.max_applied_torque_Nm = 0.0
        self.max_applied_lss_angle_rad = 0.0
        self._prev_target = 0.0  # CSP target of the previous period [rad]

    def _reset_application(self) -> None:
        self.sm = Cia402StateMachine()
        self.guard = CommandGuard(self.cfg.limits)
        self.watchdog = RpdoWatchdog(self.cfg.rpdo_timeout_periods)
        self.mode = MODE_TORQUE
        self._pending_mode: int | None = None
        self._pending_rpdo1: tuple[int, float, float] | None = None
        self._rpdo1_in_period = 0
        self.latched = (0, 0.0, 0.0)  # controlword, torque N*m, LSS angle rad
        self._last_valid_rpdo_s: float | None = None
        self.sm.initialise()

    # -- transmit ------------------------------------------------------------------------
    def _send(
        self, frame_id: int, values: Mapping[str, float] | None = None, data: bytes | None = None
    ) -> bool:
        if self._bus_off:
            return False  # nothing is queued while off the bus: no stale frames on recovery
        msg = (
            self.codec.frame(frame_id, values)
            if values is not None
            else can.Message(arbitration_id=frame_id, data=data or b"", is_extended_id=False)
        )
        try:
            self.bus.send(msg)
            return True
        except can.CanError as exc:
            self.counts["tx_errors"] += 1
            log.debug("drive: send 0x%03X failed: %s", frame_id, exc)
            return False

    def _emcy(
        self, code: EmcyCode, register: int, vendor: int, now: float, inhibit: bool = False
    ) -> None:
        if inhibit:
            last = self._last_emcy_s.get(int(code))
            if last is not None and now - last < self.cfg.emcy_inhibit_s:
                return
        self._last_emcy_s[int(code)] = now
        if self._send(
            DRIVE_EMCY,
            {
                "emcy_error_code": int(code),
                "emcy_error_register": register,
                "emcy_vendor_data": vendor,
            },
        ):
            self.counts["emcy_sent"] += 1
        self.events.append((now, f"emcy 0x{int(code):04X}"))

    def _quick_stop(self, reason: str, code: EmcyCode, now: float) -> None:
        if self.sm.quick_stop_fault(reason):
            self.counts["quick_stops"] += 1
            self.guard.reset(0.0, self.y.get("lss_angle_rad", 0.0))
            log.warning("drive: quick stop (%s)", reason)
            self.events.append((now, f"quick_stop {reason}"))
            self._emcy(
                code, cia402.ERR_GENERIC | cia402.ERR_COMMUNICATION, self.watchdog.missed, now
            )

    # -- receive -------------------------------------------------------------------------
    def handle(self, msg: can.Message, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        self.counts["frames"] += 1
        if msg.is_error_frame:
            self._on_error_frame(msg, now)
            return
        if msg.is_remote_frame:
            self.counts["non_data"] += 1
            return
        if msg.is_extended_id:
            self.counts["extended_id"] += 1
            return
        fid = msg.arbitration_id
        n = len(msg.data) if msg.data is not None else 0
        if not self.codec.knows(fid):
            self.counts["unknown_id"] += 1
            return
        if not self.codec.length_ok(fid, n):
            self.counts["bad_length"] += 1
            if fid in (RPDO1, RPDO2):
                self._emcy(EmcyCode.PDO_LENGTH, cia402.ERR_COMMUNICATION, fid, now, inhibit=True)
            return
        if fid == NMT_COB_ID:
            self._on_nmt(msg.data, now)
        elif fid == SYNC_COB_ID:
            if msg.timestamp:
                # kernel receive time -> handled: the drive's own scheduling delay [s]
                delay = now - (msg.timestamp + self._wall_to_clock)
                if delay > self.max_sync_delay_s:
                    self.max_sync_delay_s = delay
                if delay > 0.5 * self.cfg.period_s:
                    self.counts["late_syncs"] += 1
            self.run_clock.on_sync(now)
            if self.run_clock.mode == "sync":
                # heartbeats due on the SYNC count go out before this SYNC's TPDOs: always in
                # this cycle (the controller's next SYNC waits for the TPDOs)
                self._heartbeats(self.run_clock.now(now))
            self._on_sync(msg.data, now)
        elif fid == RPDO1:
            if not self.nmt_drive.pdo_allowed:
                self.counts["rpdo_not_operational"] += 1
                return
            v = self.codec.decode(fid, msg.data)
            self.counts["rpdo1"] += 1
            lim = self.cfg.limits
            if (
                abs(v["target_torque_Nm"]) > REJECT_FACTOR * lim.max_torque_Nm
                or abs(v["target_lss_angle_rad"]) > REJECT_FACTOR * lim.max_lss_angle_rad
            ):
                # Far beyond what the drive can do: no saturated controller output (the
                # controller node saturates to the limits) but a corrupt or spoofed frame. The
                # whole frame, controlword included, is dropped; it does not feed the watchdog.
                self.counts["rpdo1_out_of_range"] += 1
                return
            self._rpdo1_in_period += 1
            if self._rpdo1_in_period > 1:
                # A second RPDO1 in one period: a spoofing node or a duplicate. The last one wins
                # (CiA 301: the object holds the last written value), but it is still clamped.
                self.counts["rpdo1_extra_in_period"] += 1
            self._pending_rpdo1 = (
                int(v["controlword"]),
                float(v["target_torque_Nm"]),
                float(v["target_lss_angle_rad"]),
            )
            self.watchdog.on_valid_rpdo()
            # arrival time, not processing time: an RPDO that arrived in time while the drive
            # was busy stepping the plant must not count as late (kernel receive timestamps are
            # wall clock; the node's clock is monotonic)
            arrived = (msg.timestamp + self._wall_to_clock) if msg.timestamp else now
            arrived = min(now, arrived) if arrived > now - 1.0 else now
            # the reference only moves forward (a queued older copy must not pull it back)
            if self._last_valid_rpdo_s is None or arrived > self._last_valid_rpdo_s:
                self._last_valid_rpdo_s = arrived
        elif fid == RPDO2:
            if not self.nmt_drive.pdo_allowed:
                self.counts["rpdo_not_operational"] += 1
                return
            mode = int(self.codec.decode(fid, msg.data)["mode_of_operation"])
            self.counts["rpdo2"] += 1
            if mode not in VALID_MODES:
                self.counts["bad_mode"] += 1
                return
            self._pending_mode = mode
        # other rig frames (heartbeats, other EMCYs, TPDOs of a second drive) are not for us

    def _on_error_frame(self, msg: can.Message, now: float) -> None:
        self.counts["error_frames"] += 1
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self._bus_off = True
            self.counts["bus_off"] += 1
            self._flush()
            self.events.append((now, "bus_off"))
        if msg.arbitration_id & CAN_ERR_RESTARTED:
            self._bus_off = False
            self._flush()
            self.events.append((now, "bus_restarted"))

    def _flush(self) -> None:
        flush = getattr(self.bus, "flush_tx_buffer", None)
        if flush is not None:
            try:
                flush()
                self.counts["tx_flushed"] += 1
            except (can.CanError, NotImplementedError):
                pass

    def _on_nmt(self, data: bytes, now: float) -> None:
        v = self.codec.decode(NMT_COB_ID, data)
        cmd, node = int(v["nmt_command"]), int(v["nmt_node_id"])
        self.counts["nmt_commands"] += 1
        if self.nmt_drive.on_command(cmd, node) and cmd in (
            NmtCommand.RESET_NODE,
            NmtCommand.RESET_COMMUNICATION,
        ):
            if cmd == NmtCommand.RESET_NODE:
                self._reset_application()  # the drive disables: torque off, state machine anew
        self.nmt_rig.on_command(cmd, node)
        if not self.nmt_drive.pdo_allowed and self.sm.torque_enabled:
            # NMT stop / pre-operational with torque on: CiA 402 "abort connection" -> quick stop
            self._quick_stop("nmt_left_operational", EmcyCode.HEARTBEAT_OR_LIFEGUARD, now)
        self.events.append((now, f"nmt 0x{cmd:02X} node {node}"))

    def _on_sync(self, data: bytes, now: float) -> None:
        self.counts["syncs"] += 1
        self._last_sync_s = now
        if len(data) == 1:
            c = data[0]
            if self._last_sync_counter is not None and c != self._last_sync_counter % 240 + 1:
                self.counts["sync_counter_gap"] += 1
            self._last_sync_counter = c
        if not (self.nmt_drive.pdo_allowed or self.nmt_rig.pdo_allowed):
            return
        dt = self.cfg.period_s
        # 1. close the period that just ended: RPDO watchdog, latch what arrived during it
        if self.nmt_drive.pdo_allowed:
            fresh = self._pending_rpdo1
            self._pending_rpdo1 = None
            self._rpdo1_in_period = 0
            if self.sm.torque_enabled and self.watchdog.on_sync():
                self.counts["rpdo_timeouts"] += 1
                self._quick_stop("rpdo_timeout", EmcyCode.RPDO_TIMEOUT, now)
            if self._pending_mode is not None:
                self.mode = self._pending_mode
                self._pending_mode = None
            if fresh is not None:
                self.latched = fresh
                was_qs_comm = (
                    self.sm.state == State.QUICK_STOP_ACTIVE
                    and self.sm.quick_stop_reason not in (None, "controlword")
                )
                taken = self.sm.apply_controlword(fresh[0])
                if 4 in taken or 16 in taken:
                    # (re-)enabled: slew starts from rest at the actual position
                    self.guard.reset(0.0, self.y.get("lss_angle_rad", 0.0))
                    self.watchdog.reset()
                    self._last_valid_rpdo_s = now
                if 12 in taken and was_qs_comm:
                    self._emcy(EmcyCode.NO_ERROR, 0, 0, now)  # error reset: the fault cleared
            self.sm.step()
        # 2. the command that acts during [SYNC k, SYNC k+1)
        clamped = False
        if self.sm.torque_enabled:
            _, tq, ang = self.latched
            tq, ang, why = self.guard.apply(tq, ang, dt, self.mode)
            clamped = bool(why)
            self.applied = (self.mode, tq, ang)
            self.max_applied_torque_Nm = max(self.max_applied_torque_Nm, abs(tq))
            self.max_applied_lss_angle_rad = max(self.max_applied_lss_angle_rad, abs(ang))
        else:
            self.applied = (MODE_TORQUE, 0.0, 0.0)  # no torque outside OPERATION ENABLED
        if not self.plant_started and (
            self.cfg.road_start == "first_sync" or self.sm.torque_enabled
        ):
            self.plant_started = True
        # 3. TPDOs: the state sampled at this SYNC, sent right away
        y = self.y
        self.y_sampled = y  # exact (unquantized) values of this SYNC's TPDOs, for diagnostics
        if self.nmt_drive.pdo_allowed:
            sw = self.sm.statusword(internal_limit=clamped)
            self._send(
                TPDO1,
                {
                    "statusword": sw,
                    "lss_angle_rad": y["lss_angle_rad"],
                    "electromagnetic_torque_Nm": y["electromagnetic_torque_Nm"],
                },
            )
            self._send(
                TPDO2,
                {
                    "hss_speed_rad_s": y["hss_speed_rad_s"],
                    "iq_A": y["iq_A"],
                    "mode_of_operation_display": self.mode,
                    "drive_tpdo2_reserved": 0,
                },
            )
            self.counts["tpdos_sent"] += 2
        if self.nmt_rig.pdo_allowed:
            self._send(
                RIG_TPDO1,
                {
                    "sprung_acceleration_m_s2": y["sprung_acceleration_m_s2"],
                    "suspension_deflection_m": y["suspension_deflection_m"],
                    "road_position_m": y["road_position_m"],
                    "rig_io_sample_counter": self.rig_counter,
                },
            )
            self.rig_counter = (self.rig_counter + 1) % 256
            self.counts["tpdos_sent"] += 1
        # 4. step the plant over the coming period with the command latched at this SYNC
        if self.plant_started:
            mode, tq, ang = self.applied
            n = self.cfg.csp_substeps
            ramp = getattr(self.plant, "step_ramp", None)
            if mode == MODE_POSITION and n > 1 and ramp is not None:
                # the plant ramps the CSP target itself, continuously (the compiled rig plant)
                self.y = dict(ramp(dt, mode, tq, self._prev_target, ang))
            elif mode == MODE_POSITION and n > 1:
                # CSP interpolation: a CiA 402 drive ramps linearly from the previous target to
                # the new one over the SYNC period instead of stepping (as drake_systems.
                # controllers models it); here as n held sub-steps at the sub-interval midpoints
                prev = self._prev_target
                for i in range(n):
                    a = prev + (ang - prev) * (i + 0.5) / n
                    y = self.plant.step(dt / n, mode, tq, a)
                self.y = dict(y)
            else:
                self.y = dict(self.plant.step(dt, mode, tq, ang))
            self._prev_target = ang if mode == MODE_POSITION else self.y.get("lss_angle_rad", 0.0)
            self.plant_time_s += dt
            self.counts["plant_steps"] += 1

    # -- time-driven duties ----------------------------------------------------------------
    def poll(self, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        self._heartbeats(self.run_clock.now(now))
        if self.sm.torque_enabled and self._last_valid_rpdo_s is not None:
            if now - self._last_valid_rpdo_s > self.cfg.effective_sync_timeout_s:
                self.counts["sync_timeouts"] += 1
                self.events.append(
                    (
                        now,
                        f"controller_lost: {1e3 * (now - self._last_valid_rpdo_s):.1f}"
                        f" ms since the last valid RPDO1 (drive running time)",
                    )
                )
                self._quick_stop("controller_lost", EmcyCode.HEARTBEAT_OR_LIFEGUARD, now)

    def _heartbeats(self, t_run: float) -> None:
        """Boot-up and heartbeat frames of both nodes due at run time ``t_run`` [s]."""
        for nmt in (self.nmt_drive, self.nmt_rig):
            for state in nmt.poll(t_run):
                self._send(HEARTBEAT_BASE + nmt.node_id, {"heartbeat_nmt_state": int(state)})

    def credit_blind(self, blind_s: float, ref_before: float | None, now: float) -> None:
        """The drive itself did not run for ``blind_s`` [s] (see the module docstring): that time
        is not held against the controller. ``ref_before``: the last valid RPDO1 time [s] as it
        was before the stall (an RPDO1 drained after it may have moved the reference already)."""
        self.counts["own_stalls"] += 1
        self.blind_s += blind_s
        self.events.append((now, f"own stall: {1e3 * blind_s:.1f} ms blind"))
        if ref_before is not None and self._last_valid_rpdo_s is not None:
            # deadline expiry moved by the blind time, but never beyond now + the resume grace
            deadline = self.cfg.effective_sync_timeout_s
            ref = min(
                ref_before + blind_s,
                now + self.cfg.resume_grace_periods * self.cfg.period_s - deadline,
            )
            self._last_valid_rpdo_s = min(now, max(self._last_valid_rpdo_s, ref))

    def run(self, stop: threading.Event, duration_s: float | None = None) -> dict:
        """Serve the bus until ``stop`` is set (or ``duration_s`` [s] of wall time has passed)."""
        # gc: everything imported frozen, then collected by the loop in the slack after a SYNC
        # (a full collection mid-run otherwise stalls the loop for tens of ms)
        self.gc.enter()
        try:
            return self._run(stop, duration_s)
        finally:
            self.gc.exit()

    def _run(self, stop: threading.Event, duration_s: float | None) -> dict:
        period = self.cfg.period_s
        t0 = self.clock()
        # poll often enough that the wall-clock watchdog resolves a fraction of a period (1/8:
        # the quick stop comes (N - 1/2 + 1/8) periods after the last command at the latest)
        tick = max(2e-4, min(1e-3, period / 8))
        allowance = (
            tick
            + DRAIN_BUDGET_S
            + (0.1 * period if self.cfg.stall_allowance_s is None else self.cfg.stall_allowance_s)
        )
        self.poll(t0)
        last_check, ref_at_check = t0, self._last_valid_rpdo_s
        while not stop.is_set():
            msg = self.bus.recv(timeout=tick)
            now = self.clock()
            if msg is not None:
                self.handle(msg, now)
                # Drain what is already queued (bounded: a flood must not starve the watchdog)
                # before the wall-clock checks: after a long plant step the RPDO that arrived in
                # time may sit behind a SYNC in the queue.
                budget_end = now + DRAIN_BUDGET_S
                while self.clock() < budget_end:
                    more = self.bus.recv(timeout=0.0)
                    if more is None:
                        break
                    self.handle(more, self.clock())
                now = self.clock()
            gap = now - last_check
            if gap > self.max_stall_s:
                self.max_stall_s = gap
            if gap > allowance:
                self.credit_blind(gap - allowance, ref_at_check, now)
            self.poll(now)
            if self._last_sync_s is not None:
                # slack: the first half of the period after a SYNC (TPDOs are out, the plant
                # has stepped; the next SYNC is half a period away at the earliest)
                self.gc.maybe_collect(self._last_sync_s + 0.5 * period - now)
            last_check, ref_at_check = self.clock(), self._last_valid_rpdo_s
            if duration_s is not None and now - t0 >= duration_s:
                break
        return self.summary()

    def summary(self) -> dict:
        self.counts["nmt_unknown_command"] = self.nmt_drive.unknown_commands
        return {
            "node": "drive",
            "cia402_state": self.sm.state.value,
            "nmt_state_drive": self.nmt_drive.state.name.lower(),
            "nmt_state_rig_io": self.nmt_rig.state.name.lower(),
            "plant_time_s": self.plant_time_s,
            "plant_engine": getattr(self.plant, "plant_engine", type(self.plant).__name__),
            "counts": dict(self.counts),
            "clamped": dict(self.guard.counts),
            "quick_stop_reason": self.sm.quick_stop_reason,
            "max_applied_torque_Nm": self.max_applied_torque_Nm,
            "max_applied_lss_angle_rad": self.max_applied_lss_angle_rad,
            "own_stalls": {
                "count": self.counts["own_stalls"],
                "blind_s": round(self.blind_s, 6),
                "max_check_gap_ms": round(self.max_stall_s * 1e3, 3),
                "max_sync_delay_ms": round(self.max_sync_delay_s * 1e3, 3),
            },
            "gc": self.gc.as_dict(),
            "events": [[round(t, 6), what] for t, what in list(self.events)[-40:]],
        }
