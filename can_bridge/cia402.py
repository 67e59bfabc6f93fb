"""CiA 402 drive profile: the power state machine, command guard and RPDO watchdog of node 1.

Pure Python, no bus. The drive node feeds the controlword latched at each SYNC into
:class:`Cia402StateMachine`, passes the latched targets through :class:`CommandGuard` (range and
slew clamps, counted by reason) and ticks :class:`RpdoWatchdog` once per SYNC. The modes of
operation are :data:`MODE_TORQUE` (10) and :data:`MODE_POSITION` (8), the schema's values.

Quick stop behaves like quick-stop option code 6 (0x605A): torque goes to zero and the drive
stays in QUICK STOP ACTIVE. A quick stop the *drive* starts because the controller stopped
talking (RPDO or SYNC timeout) refuses transition 16: the controller has to go through disable
voltage and the full enabling sequence again, so a late or replayed RPDO cannot re-enable torque.
The transitions, numbered as in the standard: :class:`Cia402StateMachine`.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field

from analysis.schema import MODE_POSITION, MODE_TORQUE

log = logging.getLogger(__name__)

#: the modes of operation (0x6060) the drive accepts; the values are the schema's, shared with
#: the Drake drive model and the logs
VALID_MODES = (MODE_POSITION, MODE_TORQUE)


class State(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "not_ready_to_switch_on"
    SWITCH_ON_DISABLED = "switch_on_disabled"
    READY_TO_SWITCH_ON = "ready_to_switch_on"
    SWITCHED_ON = "switched_on"
    OPERATION_ENABLED = "operation_enabled"
    QUICK_STOP_ACTIVE = "quick_stop_active"
    FAULT_REACTION_ACTIVE = "fault_reaction_active"
    FAULT = "fault"


#: (mask, value) of the statusword per state, exactly the spec's masks.
STATUS_MASKS: dict[State, tuple[int, int]] = {
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State.SWITCHED_ON: (0x6F, 0x23),
    State.OPERATION_ENABLED: (0x6F, 0x27),
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State.FAULT: (0x4F, 0x08),
}

#: statusword bits outside the state masks
SW_VOLTAGE_ENABLED = 1 << 4  # DC link present (always, in the simulated drive)
SW_QUICK_STOP = 1 << 5  # 1 = quick stop NOT active (bit is part of the 0x6F masks)
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9  # controlled over the bus (CiA 402: controlword is processed)
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11  # a target was clamped by the command guard this cycle

CW_FAULT_RESET = 1 << 7

#: controlword commands of the spec, as sent by the controller node
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_QUICK_STOP = 0x02
CW_DISABLE_VOLTAGE = 0x00


def statusword_of(state: State) -> int:
    """State bits of the statusword for ``state`` (bit 5 set where the state is not quick stop)."""
    return STATUS_MASKS[state][1]


def state_of_statusword(statusword: int) -> State | None:
    """Decode a statusword with the spec's masks (None if it matches no state)."""
    # The 0x6F masks are more specific than the 0x4F ones; test them first.
    for state, (mask, value) in sorted(STATUS_MASKS.items(), key=lambda kv: -kv[1][0]):
        if statusword & mask == value:
            return state
    return None


class Command(enum.Enum):
    DISABLE_VOLTAGE = "disable_voltage"
    QUICK_STOP = "quick_stop"
    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch_on"  # also "disable operation" from OPERATION ENABLED
    ENABLE_OPERATION = "enable_operation"


def decode_controlword(controlword: int) -> Command:
    """Device control command of a controlword (CiA 402 Table "device control commands").

    Bits 0..3: switch on, enable voltage, quick stop (active low), enable operation. Disable
    voltage (bit 1 = 0) wins over quick stop (bit 2 = 0), as in the standard's table.
    """
    cw = controlword & 0x0F
    if not cw & 0x02:
        return Command.DISABLE_VOLTAGE
    if not cw & 0x04:
        return Command.QUICK_STOP
    if not cw & 0x01:
        return Command.SHUTDOWN  # 0xxx x110
    if not cw & 0x08:
        return Command.SWITCH_ON  # 0xxx 0111
    return Command.ENABLE_OPERATION  # 0xxx 1111


class EmcyCode(enum.IntEnum):
    """EMCY error codes the simulated drive sends (CiA 301 Table 'emergency error codes')."""

    NO_ERROR = 0x0000  # error reset (sent when a fault / comm quick stop clears)
    HEARTBEAT_OR_LIFEGUARD = 0x8130  # controller lost: no SYNC within the SYNC timeout
    PDO_LENGTH = 0x8210  # PDO not processed due to length error
    RPDO_TIMEOUT = 0x8250  # no valid RPDO1 for N SYNC periods


#: error register 0x1001 bits
ERR_GENERIC = 0x01
ERR_COMMUNICATION = 0x10


class Cia402StateMachine:
    """The CiA 402 power state machine of one drive.

    :meth:`apply_controlword` is called with the controlword latched at each SYNC; it returns the
    transition numbers taken. :meth:`quick_stop_fault` and :meth:`fault` are the drive's own
    reactions. Torque may be produced only in OPERATION ENABLED (:attr:`torque_enabled`).
    The transitions (CiA 402 Fig. "state machine", numbered as in the standard)::

        NOT READY TO SWITCH ON --1--> SWITCH ON DISABLED --2 shutdown--> READY TO SWITCH ON
        READY --3 switch on--> SWITCHED ON --4 enable operation--> OPERATION ENABLED
        OPERATION ENABLED --5 disable operation--> SWITCHED ON --6 shutdown--> READY
        OPERATION ENABLED --8 shutdown--> READY;  READY/SWITCHED ON/QUICK STOP --7/10/12
            disable voltage (or quick stop from READY/SWITCHED ON)--> SWITCH ON DISABLED
        OPERATION ENABLED --11 quick stop--> QUICK STOP ACTIVE --16 enable operation-->
            OPERATION ENABLED
        any --13 fault--> FAULT REACTION ACTIVE --14--> FAULT --15 fault reset (bit 7 rising)-->
            SWITCH ON DISABLED
    """

    def __init__(self) -> None:
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.fault_code = EmcyCode.NO_ERROR
        self.quick_stop_reason: str | None = None
        self._resume_allowed = True
        self._last_cw = 0
        self.transitions: list[int] = []

    # -- automatic transitions -----------------------------------------------------------
    def initialise(self) -> list[int]:
        """Transition 1: self-test done, power electronics ready (called once after boot-up)."""
        if self.state == State.NOT_READY_TO_SWITCH_ON:
            return self._go(State.SWITCH_ON_DISABLED, 1)
        return []

    def step(self) -> list[int]:
        """Advance automatic transitions once per SYNC: fault reaction completes (14)."""
        if self.state == State.FAULT_REACTION_ACTIVE:
            return self._go(State.FAULT, 14)
        return []

    # -- commands ------------------------------------------------------------------------
    def apply_controlword(self, controlword: int) -> list[int]:
        """Apply one controlword; returns the transitions taken (empty if none)."""
        controlword &= 0xFFFF
        rising_reset = bool(controlword & CW_FAULT_RESET) and not (self._last_cw & CW_FAULT_RESET)
        self._last_cw = controlword
        s = self.state
        if s == State.FAULT:
            if rising_reset:
                self.fault_code = EmcyCode.NO_ERROR
                return self._go(State.SWITCH_ON_DISABLED, 15)
            return []
        if s in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
            return []  # no command is accepted while the drive reacts or initialises
        if controlword & CW_FAULT_RESET:
            # Bit 7 set outside FAULT: CiA 402 says the rest of the word is then not a command.
            return []
        cmd = decode_controlword(controlword)
        if s == State.SWITCH_ON_DISABLED:
            if cmd in (Command.SHUTDOWN,):
                return self._go(State.READY_TO_SWITCH_ON, 2)
            return []
        if s == State.READY_TO_SWITCH_ON:
            if cmd == Command.SWITCH_ON:
                return self._go(State.SWITCHED_ON, 3)
            if cmd == Command.ENABLE_OPERATION:
                # "switch on + enable operation": transition 3 then 4 automatically.
                return self._go(State.SWITCHED_ON, 3) + self._go(State.OPERATION_ENABLED, 4)
            if cmd in (Command.DISABLE_VOLTAGE, Command.QUICK_STOP):
                return self._go(State.SWITCH_ON_DISABLED, 7)
            return []
        if s == State.SWITCHED_ON:
            if cmd == Command.ENABLE_OPERATION:
                return self._go(State.OPERATION_ENABLED, 4)
            if cmd == Command.SHUTDOWN:
                return self._go(State.READY_TO_SWITCH_ON, 6)
            if cmd in (Command.DISABLE_VOLTAGE, Command.QUICK_STOP):
                return self._go(State.SWITCH_ON_DISABLED, 10)
            return []
        if s == State.OPERATION_ENABLED:
            if cmd == Command.SWITCH_ON:
                return self._go(State.SWITCHED_ON, 5)
            if cmd == Command.SHUTDOWN:
                return self._go(State.READY_TO_SWITCH_ON, 8)
            if cmd == Command.DISABLE_VOLTAGE:
                return self._go(State.SWITCH_ON_DISABLED, 9)
            if cmd == Command.QUICK_STOP:
                self.quick_stop_reason = "controlword"
                self._resume_allowed = True
                return self._go(State.QUICK_STOP_ACTIVE, 11)
            return []
        if s == State.QUICK_STOP_ACTIVE:
            if cmd == Command.DISABLE_VOLTAGE:
                self.quick_stop_reason = None
                return self._go(State.SWITCH_ON_DISABLED, 12)
            if cmd == Command.ENABLE_OPERATION and self._resume_allowed:
                self.quick_stop_reason = None
                return self._go(State.OPERATION_ENABLED, 16)
            return []
        return []  # pragma: no cover - every state handled above

    def quick_stop_fault(self, reason: str) -> list[int]:
        """The drive's own quick stop (communication lost): zero torque, no resume without
        re-enable.

        Only meaningful in OPERATION ENABLED (no torque elsewhere); returns [] otherwise.
        """
        if self.state != State.OPERATION_ENABLED:
            return []
        self.quick_stop_reason = reason
        self._resume_allowed = False
        return self._go(State.QUICK_STOP_ACTIVE, 11)

    def fault(self, code: EmcyCode) -> list[int]:
        """Transition 13 from any state: a drive fault (FAULT REACTION ACTIVE, then FAULT)."""
        if self.state in (State.FAULT_REACTION_ACTIVE, State.FAULT):
            return []
        self.fault_code = code
        return self._go(State.FAULT_REACTION_ACTIVE, 13)

    # -- outputs -------------------------------------------------------------------------
    @property
    def torque_enabled(self) -> bool:
        return self.state == State.OPERATION_ENABLED

    def statusword(self, *, internal_limit: bool = False, target_reached: bool = False) -> int:
        sw = statusword_of(self.state) | SW_VOLTAGE_ENABLED | SW_REMOTE
        if self.state == State.NOT_READY_TO_SWITCH_ON:
            sw &= ~SW_VOLTAGE_ENABLED
        if internal_limit:
            sw |= SW_INTERNAL_LIMIT
        if target_reached:
            sw |= SW_TARGET_REACHED
        if self.quick_stop_reason is not None and self.state == State.QUICK_STOP_ACTIVE:
            sw |= SW_WARNING
        return sw

    def _go(self, new: State, transition: int) -> list[int]:
        log.debug("CiA 402: %s -> %s (transition %d)", self.state.value, new.value, transition)
        self.state = new
        self.transitions.append(transition)
        return [transition]


@dataclass(frozen=True)
class CommandLimits:
    """What the drive accepts from RPDO1 before clamping (all at the units of the schema).

    Defaults: the torque limit is the peak current clamp 7.50 A x K_e 0.51 N*m/A (Table II); the
    torque slew 1000 N*m/s at the motor shaft (chosen: a full +-3.8 N*m reversal takes 7.6 ms, well
    beyond the 500 Hz i_q* filter); the LSS position range +-0.6 rad (chosen: the rocker never
    leaves +-0.3 rad on the 2.75 cm rig road, so twice that is a generous mechanical window); the
    LSS position slew is the HSS speed limit 3000 rpm / 40 (Table II): a target moving faster than
    the motor can is not followable.
    """

    max_torque_Nm: float = 7.50 * 0.51
    torque_slew_Nm_per_s: float = 1000.0
    max_lss_angle_rad: float = 0.6
    lss_slew_rad_s: float = 3000.0 * 2.0 * math.pi / 60.0 / 40.0

    @classmethod
    def from_parameters(cls, params, **overrides) -> "CommandLimits":
        """Limits from a :class:`analysis.parameters.Parameters` (duck-typed)."""
        base = dict(
            max_torque_Nm=params.current_limit_peak_A * params.torque_constant_Nm_per_A,
            lss_slew_rad_s=params.speed_limit_rad_s / params.gearbox_ratio,
        )
        base.update(overrides)
        return cls(**base)


#: reasons a command is clamped or rejected (keys of :attr:`CommandGuard.counts`)
CLAMP_REASONS = ("not_finite", "torque_range", "torque_slew", "position_range", "position_slew")


@dataclass
class CommandGuard:
    """Clamps latched targets to :class:`CommandLimits`, counting every clamp by reason.

    Slew is measured against the previously *applied* target, so a spoofed frame with a huge
    jump moves the applied value by at most one slew step per SYNC period. :meth:`reset` sets the
    reference (zero torque, the actual position) whenever operation is (re-)enabled.
    """

    limits: CommandLimits = field(default_factory=CommandLimits)
    counts: dict[str, int] = field(default_factory=lambda: {r: 0 for r in CLAMP_REASONS})
    last_torque_Nm: float = 0.0
    last_lss_angle_rad: float = 0.0

    def reset(self, torque_Nm: float = 0.0, lss_angle_rad: float = 0.0) -> None:
        self.last_torque_Nm = float(torque_Nm)
        self.last_lss_angle_rad = float(lss_angle_rad)

    def apply(
        self, target_torque_Nm: float, target_lss_angle_rad: float, dt_s: float, mode: int
    ) -> tuple[float, float, list[str]]:
        """Clamp one latched command; only the target the active ``mode`` uses is slew-limited.

        Returns (torque [N*m], LSS angle [rad], reasons). A non-finite value holds the previous
        one (counted as ``not_finite``).
        """
        lim = self.limits
        reasons: list[str] = []
        torque = float(target_torque_Nm)
        angle = float(target_lss_angle_rad)
        if not math.isfinite(torque):
            torque = self.last_torque_Nm
            reasons.append("not_finite")
        if not math.isfinite(angle):
            angle = self.last_lss_angle_rad
            reasons.append("not_finite")
        if mode == MODE_TORQUE:
            if abs(torque) > lim.max_torque_Nm:
                torque = math.copysign(lim.max_torque_Nm, torque)
                reasons.append("torque_range")
            step = lim.torque_slew_Nm_per_s * dt_s
            if abs(torque - self.last_torque_Nm) > step + 1e-12:
                torque = self.last_torque_Nm + math.copysign(step, torque - self.last_torque_Nm)
                reasons.append("torque_slew")
            self.last_torque_Nm = torque
        elif mode == MODE_POSITION:
            if abs(angle) > lim.max_lss_angle_rad:
                angle = math.copysign(lim.max_lss_angle_rad, angle)
                reasons.append("position_range")
            step = lim.lss_slew_rad_s * dt_s
            if abs(angle - self.last_lss_angle_rad) > step + 1e-12:
                angle = self.last_lss_angle_rad + math.copysign(
                    step, angle - self.last_lss_angle_rad
                )
                reasons.append("position_slew")
            self.last_lss_angle_rad = angle
        for r in reasons:
            self.counts[r] += 1
        return torque, angle, reasons


@dataclass
class RpdoWatchdog:
    """Counts SYNC periods without a valid RPDO1; expires after ``timeout_periods`` of them.

    CiA 301 timing: an RPDO received between SYNC k-1 and SYNC k is consumed at SYNC k, so at each
    SYNC the question is "did a valid RPDO1 arrive during the period that just ended".
    """

    timeout_periods: int = 3
    missed: int = 0
    _received: bool = False

    def on_valid_rpdo(self) -> None:
        self._received = True

    def on_sync(self) -> bool:
        """Close one period; True if the watchdog has expired (``missed >= timeout_periods``)."""
        if self._received:
            self.missed = 0
        else:
            self.missed += 1
        self._received = False
        return self.missed >= self.timeout_periods

    def reset(self) -> None:
        self.missed = 0
        self._received = False
