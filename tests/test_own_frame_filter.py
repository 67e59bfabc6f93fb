"""The kernel filter that keeps a node's own frames off its datagram bus: its program, run by a
small classic-BPF interpreter on datagrams python-can itself packs (every standard and extended
identifier class, remote and error frames, other layouts), against the rule it encodes.

The kernel's verdict on the same datagrams is checked in a network namespace in
test_bridge_netns.py."""

from __future__ import annotations

import random

import can
import msgpack
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from can_bridge.bus import own_frame_filter


def run_cbpf(prog, packet: bytes) -> int:
    """The accept length a classic BPF program returns for ``packet`` (Linux semantics: a load
    beyond the packet drops it)."""
    a = x = 0
    pc = 0
    while True:
        code, jt, jf, k = prog[pc]
        pc += 1
        cls = code & 0x07
        if code == 0x80:  # BPF_LD | BPF_W | BPF_LEN
            a = len(packet)
        elif cls == 0x00:  # BPF_LD | BPF_ABS
            size = {0x00: 4, 0x08: 2, 0x10: 1}[code & 0x18]
            assert code & 0xE0 == 0x20, hex(code)
            if k + size > len(packet):
                return 0
            a = int.from_bytes(packet[k : k + size], "big")
        elif cls == 0x05:  # BPF_JMP
            op = code & 0xF0
            if op == 0x00:
                pc += k
            elif op == 0x10:
                pc += jt if a == k else jf
            elif op == 0x20:
                pc += jt if a > k else jf
            elif op == 0x30:
                pc += jt if a >= k else jf
            else:
                raise AssertionError(hex(code))
        elif cls == 0x06:
            return k
        elif code == 0x07:
            x = a
        elif code == 0x87:
            a = x
        else:
            raise AssertionError(hex(code))


UDP_HEADER = bytes(8)  # what a UDP socket's filter reads before the payload
OWN = (0x000, 0x07F, 0x080, 0x0FF, 0x100, 0x181, 0x281, 0x701, 0x7FF)


def accepted(prog, msg: can.Message) -> bool:
    return run_cbpf(prog, UDP_HEADER + pack_message(msg)) > 0


def should_drop(msg: can.Message) -> bool:
    return (
        msg.arbitration_id in OWN
        and not msg.is_extended_id
        and not msg.is_remote_frame
        and not msg.is_error_frame
    )


def test_the_filter_drops_exactly_the_own_standard_data_frames():
    prog = own_frame_filter(OWN)
    rng = random.Random(7)
    ids = (
        set(OWN)
        | {0x001, 0x07E, 0x081, 0x0FE, 0x101, 0x182, 0x7FE}
        | {rng.randrange(0x800) for _ in range(300)}
    )
    checked = 0
    for fid in sorted(ids):
        for extended in (False, True):
            for remote in (False, True):
                msg = can.Message(
                    arbitration_id=fid,
                    is_extended_id=extended,
                    is_remote_frame=remote,
                    data=None if remote else bytes(rng.randrange(256) for _ in range(8)),
                    dlc=8,
                    timestamp=rng.choice([0.0, 1.7e9 + rng.random()]),
                    channel=rng.choice([None, "can0", 3]),
                )
                assert accepted(prog, msg) != should_drop(msg), msg
                checked += 1
    # large extended ids (uint32 in msgpack) and error frames are always received
    for fid in (0x800, 0xFFFF, 0x10000, 0x1FFFFFFF):
        assert accepted(prog, can.Message(arbitration_id=fid, is_extended_id=True, data=b"\x01"))
    assert accepted(prog, can.Message(arbitration_id=0x40, is_error_frame=True, dlc=0))
    assert checked > 1000


def test_a_datagram_of_another_layout_is_received():
    prog = own_frame_filter(OWN)
    own = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)
    good = pack_message(own)
    assert not accepted(prog, own)
    fields = msgpack.unpackb(good, raw=False)
    reordered = dict(reversed(list(fields.items())))
    extra = {**fields, "extra": 1}  # 12 entries: not python-can's 11
    as_int_time = {**fields, "timestamp": 0}  # not a float64
    for other in (
        msgpack.packb(reordered, use_bin_type=True),
        msgpack.packb(extra, use_bin_type=True),
        msgpack.packb(as_int_time, use_bin_type=True),
        b"",
        b"\x8b",
        good[:30],
        good[:70],  # one byte short of the last one the filter reads: not read, received
        b"\x00" * 200,
    ):
        assert run_cbpf(prog, UDP_HEADER + other) > 0, other
    assert run_cbpf(prog, UDP_HEADER + good[:71]) == 0  # long enough to read: python-can's


def test_no_ids_drops_nothing_and_bad_ids_are_refused():
    prog = own_frame_filter(())
    assert accepted(prog, can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))
    with pytest.raises(ValueError):
        own_frame_filter([0x800])
    with pytest.raises(ValueError):
        own_frame_filter([-1])
    with pytest.raises(ValueError, match="too many"):
        own_frame_filter(range(300))


def test_the_nodes_own_ids_are_what_they_send():
    from can_bridge.controller_node import OWN_IDS as CONTROLLER
    from can_bridge.drive_node import OWN_IDS as DRIVE
    from can_bridge.drive_node import RPDO1, RPDO2, TPDO1, TPDO2
    from can_bridge.nmt import NMT_COB_ID, SYNC_COB_ID

    assert set(CONTROLLER) == {NMT_COB_ID, SYNC_COB_ID, RPDO1, RPDO2}
    assert {TPDO1, TPDO2, 0x182, 0x081, 0x701, 0x702} == set(DRIVE)
    assert not set(CONTROLLER) & set(DRIVE)  # neither drops what the other sends
