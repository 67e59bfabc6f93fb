"""CiA 402 power state machine, command guard, RPDO watchdog and the CiA 301 NMT slave.

Every (state, controlword) pair of the transition table is checked against the standard's table,
written out here independently of the implementation.
"""

import math

import pytest

from can_bridge import cia402
from can_bridge.cia402 import (
    Cia402StateMachine,
    Command,
    CommandGuard,
    CommandLimits,
    EmcyCode,
    RpdoWatchdog,
    State,
    decode_controlword,
    state_of_statusword,
)
from can_bridge.nmt import HeartbeatConsumer, NmtCommand, NmtSlave, NmtState

S = State
#: controlwords exercised: the spec's five commands, bit-3/bit-0 variants the standard treats as
#: the same command, and manufacturer/op-mode bits (4..6, 8..15) that must not matter.
CW = {
    "disable_voltage": [0x00, 0x04, 0x0D, 0x0C],  # bit 1 = 0
    "quick_stop": [0x02, 0x03, 0x0B, 0x0A],  # bit 1 = 1, bit 2 = 0
    "shutdown": [0x06, 0x0E, 0x76, 0xF006 & 0xFF7F],  # x110
    "switch_on": [0x07, 0x77],  # 0111
    "enable_operation": [0x0F, 0x1F, 0x7F, 0x010F],  # 1111
}

#: the standard's table: (state, command) -> (new state, transitions); missing = no change
TABLE = {
    (S.SWITCH_ON_DISABLED, "shutdown"): (S.READY_TO_SWITCH_ON, [2]),
    (S.READY_TO_SWITCH_ON, "switch_on"): (S.SWITCHED_ON, [3]),
    (S.READY_TO_SWITCH_ON, "enable_operation"): (S.OPERATION_ENABLED, [3, 4]),
    (S.READY_TO_SWITCH_ON, "disable_voltage"): (S.SWITCH_ON_DISABLED, [7]),
    (S.READY_TO_SWITCH_ON, "quick_stop"): (S.SWITCH_ON_DISABLED, [7]),
    (S.SWITCHED_ON, "enable_operation"): (S.OPERATION_ENABLED, [4]),
    (S.SWITCHED_ON, "shutdown"): (S.READY_TO_SWITCH_ON, [6]),
    (S.SWITCHED_ON, "disable_voltage"): (S.SWITCH_ON_DISABLED, [10]),
    (S.SWITCHED_ON, "quick_stop"): (S.SWITCH_ON_DISABLED, [10]),
    (S.OPERATION_ENABLED, "switch_on"): (S.SWITCHED_ON, [5]),
    (S.OPERATION_ENABLED, "shutdown"): (S.READY_TO_SWITCH_ON, [8]),
    (S.OPERATION_ENABLED, "disable_voltage"): (S.SWITCH_ON_DISABLED, [9]),
    (S.OPERATION_ENABLED, "quick_stop"): (S.QUICK_STOP_ACTIVE, [11]),
    (S.QUICK_STOP_ACTIVE, "disable_voltage"): (S.SWITCH_ON_DISABLED, [12]),
    (S.QUICK_STOP_ACTIVE, "enable_operation"): (S.OPERATION_ENABLED, [16]),
}

#: controlword sequences that bring a fresh drive into each state
PATH = {
    S.SWITCH_ON_DISABLED: [],
    S.READY_TO_SWITCH_ON: [0x06],
    S.SWITCHED_ON: [0x06, 0x07],
    S.OPERATION_ENABLED: [0x06, 0x07, 0x0F],
    S.QUICK_STOP_ACTIVE: [0x06, 0x07, 0x0F, 0x02],
}


def drive_in(state):
    sm = Cia402StateMachine()
    assert sm.initialise() == [1]
    for cw in PATH[state]:
        sm.apply_controlword(cw)
    assert sm.state == state
    return sm


@pytest.mark.parametrize("state", list(PATH))
@pytest.mark.parametrize("command", list(CW))
def test_transition_table_every_state_and_command(state, command):
    for cw in CW[command]:
        assert decode_controlword(cw) == Command(command), hex(cw)
        sm = drive_in(state)
        new, transitions = TABLE.get((state, command), (state, []))
        assert sm.apply_controlword(cw) == transitions, (state, hex(cw))
        assert sm.state == new
        mask, value = cia402.STATUS_MASKS[new]
        assert sm.statusword() & mask == value
        assert state_of_statusword(sm.statusword()) == new
        assert sm.torque_enabled == (new == S.OPERATION_ENABLED)


def test_statusword_values_match_spec_masks():
    expect = {
        S.SWITCH_ON_DISABLED: 0x40,
        S.READY_TO_SWITCH_ON: 0x21,
        S.SWITCHED_ON: 0x23,
        S.OPERATION_ENABLED: 0x27,
        S.QUICK_STOP_ACTIVE: 0x07,
        S.FAULT_REACTION_ACTIVE: 0x0F,
        S.FAULT: 0x08,
    }
    for state, bits in expect.items():
        assert cia402.statusword_of(state) == bits
        assert state_of_statusword(bits) == state
        # voltage-enabled, warning, remote and internal-limit bits do not change the state
        assert state_of_statusword(bits | 0x10 | 0x80 | 0x200 | 0x800) == state


def test_fault_reaction_then_fault_then_reset_on_rising_edge_only():
    sm = drive_in(S.OPERATION_ENABLED)
    assert sm.fault(EmcyCode.PDO_LENGTH) == [13]
    assert sm.state == S.FAULT_REACTION_ACTIVE and not sm.torque_enabled
    assert sm.apply_controlword(0x80) == []  # no command during the reaction
    assert sm.step() == [14] and sm.state == S.FAULT
    assert sm.apply_controlword(0x0F) == []  # enable does nothing in FAULT
    sm.apply_controlword(0x80)  # rising edge of bit 7
    assert sm.state == S.SWITCH_ON_DISABLED and sm.transitions[-1] == 15
    assert sm.fault_code == EmcyCode.NO_ERROR


def test_fault_reset_held_high_is_not_an_edge():
    sm = drive_in(S.SWITCH_ON_DISABLED)
    sm.apply_controlword(0x80)  # bit 7 already high before the fault
    sm.fault(EmcyCode.RPDO_TIMEOUT)
    sm.step()
    assert sm.apply_controlword(0x80) == [] and sm.state == S.FAULT
    sm.apply_controlword(0x00)
    assert sm.apply_controlword(0x80) == [15]


def test_bit7_outside_fault_is_not_a_command():
    sm = drive_in(S.SWITCH_ON_DISABLED)
    assert sm.apply_controlword(0x86) == [] and sm.state == S.SWITCH_ON_DISABLED


def test_drive_quick_stop_refuses_resume_until_reenabled():
    sm = drive_in(S.OPERATION_ENABLED)
    assert sm.quick_stop_fault("rpdo_timeout") == [11]
    assert sm.statusword() & 0x6F == 0x07 and sm.statusword() & cia402.SW_WARNING
    assert sm.apply_controlword(0x0F) == []  # a late RPDO cannot resume torque
    assert sm.state == S.QUICK_STOP_ACTIVE
    for cw in (0x00, 0x06, 0x07, 0x0F):
        sm.apply_controlword(cw)
    assert sm.state == S.OPERATION_ENABLED and sm.quick_stop_reason is None


def test_drive_quick_stop_only_from_operation_enabled():
    for state in (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON):
        sm = drive_in(state)
        assert sm.quick_stop_fault("sync_timeout") == [] and sm.state == state


def test_not_ready_ignores_commands_until_initialised():
    sm = Cia402StateMachine()
    assert sm.state == S.NOT_READY_TO_SWITCH_ON
    assert sm.apply_controlword(0x06) == []
    assert sm.statusword() & 0x4F == 0x00


# -- command guard ---------------------------------------------------------------------------
LIM = CommandLimits(
    max_torque_Nm=3.0, torque_slew_Nm_per_s=100.0, max_lss_angle_rad=0.5, lss_slew_rad_s=2.0
)


def test_guard_passes_commands_inside_limits_unchanged():
    g = CommandGuard(LIM)
    t, a, why = g.apply(0.4, 0.0, 0.005, mode=10)  # 0.4 <= 100 N*m/s * 5 ms
    assert (t, why) == (0.4, [])
    assert sum(g.counts.values()) == 0


def test_guard_clamps_range_then_slew_and_counts_each_reason():
    g = CommandGuard(LIM)
    t, _, why = g.apply(1e6, 0.0, 0.005, mode=10)
    assert why == ["torque_range", "torque_slew"] and t == pytest.approx(0.5)
    for _ in range(10):
        t, _, _ = g.apply(1e6, 0.0, 0.005, mode=10)
    assert t == pytest.approx(3.0)  # reaches the range limit at slew rate
    assert (
        g.counts["torque_range"] == 11 and g.counts["torque_slew"] == 5
    )  # 6th step lands exactly on 3.0
    _, a, why = g.apply(0.0, -7.0, 0.005, mode=8)
    assert why == ["position_range", "position_slew"] and a == pytest.approx(-0.01)


def test_guard_holds_previous_value_on_non_finite():
    g = CommandGuard(LIM)
    g.apply(0.3, 0.0, 0.005, mode=10)
    t, _, why = g.apply(math.nan, 0.0, 0.005, mode=10)
    assert t == 0.3 and why == ["not_finite"]


def test_limits_from_parameters_use_peak_current_and_speed_limit():
    from analysis.parameters import DEFAULT

    lim = CommandLimits.from_parameters(DEFAULT)
    assert lim.max_torque_Nm == pytest.approx(7.5 * 0.51)
    assert lim.lss_slew_rad_s == pytest.approx(3000 * 2 * math.pi / 60 / 40)


def test_rpdo_watchdog_expires_after_n_empty_periods():
    w = RpdoWatchdog(timeout_periods=3)
    w.on_valid_rpdo()
    assert w.on_sync() is False
    assert [w.on_sync() for _ in range(3)] == [False, False, True]
    w.on_valid_rpdo()
    assert w.on_sync() is False and w.missed == 0


# -- NMT -------------------------------------------------------------------------------------
def test_nmt_boot_up_then_pre_operational_then_heartbeat_every_period():
    n = NmtSlave(1, heartbeat_period_s=0.1)
    assert n.poll(0.0) == [NmtState.BOOT_UP]
    assert n.state == NmtState.PRE_OPERATIONAL and not n.pdo_allowed
    assert n.poll(0.05) == []
    assert n.poll(0.10) == [NmtState.PRE_OPERATIONAL]
    assert n.on_command(NmtCommand.START, 1) and n.pdo_allowed
    assert n.poll(0.2) == [NmtState.OPERATIONAL]


@pytest.mark.parametrize(
    "cmd,node,expect",
    [
        (NmtCommand.START, 0, NmtState.OPERATIONAL),
        (NmtCommand.START, 2, NmtState.PRE_OPERATIONAL),  # addressed to another node
        (NmtCommand.STOP, 1, NmtState.STOPPED),
        (NmtCommand.ENTER_PRE_OPERATIONAL, 1, NmtState.PRE_OPERATIONAL),
        (0x55, 1, NmtState.PRE_OPERATIONAL),  # unknown specifier ignored
    ],
)
def test_nmt_commands(cmd, node, expect):
    n = NmtSlave(1)
    n.poll(0.0)
    n.on_command(int(cmd), node)
    assert n.state == expect


def test_nmt_reset_goes_back_through_boot_up():
    n = NmtSlave(1)
    n.poll(0.0)
    n.on_command(NmtCommand.START, 0)
    assert n.on_command(NmtCommand.RESET_NODE, 1) and n.reset_count == 1
    assert n.poll(0.01) == [NmtState.BOOT_UP] and n.state == NmtState.PRE_OPERATIONAL


def test_heartbeat_stall_does_not_burst():
    n = NmtSlave(1, heartbeat_period_s=0.1)
    n.poll(0.0)
    assert n.poll(5.0) == [NmtState.PRE_OPERATIONAL]
    assert n.poll(5.01) == []


def test_heartbeat_consumer_timeout_and_reboot_detection():
    c = HeartbeatConsumer()
    c.watch(1, 0.3)
    c.watch(2, 0.3)
    c.start(0.0)
    c.on_heartbeat(1, 0x00, 0.01)
    c.on_heartbeat(2, 0x7F, 0.01)
    assert c.expired(0.2) == []
    c.on_heartbeat(1, 0x05, 0.25)
    assert c.expired(0.4) == [2]
    assert c.on_heartbeat(1, 0x00, 0.45) is True  # boot-up mid-run = reboot
    assert c.nodes[1].boot_ups == 2
    c2 = HeartbeatConsumer()
    c2.watch(1, 0.3)
    c2.start(10.0)
    assert c2.expired(10.31) == [1]  # never heard at all
