"""The drive's EDS as a CANopen user opens it: the canopen library reads its PDO mappings and
decodes the sample rig log's PDOs to the same raw values as the DBC (cantools, unscaled).

tests/test_dbc_spec.py holds the EDS against the schema text; this holds it against the tool
a rig engineer points at the drive (``canopen.RemoteNode(1, "pals_drive.eds")``).
"""

from __future__ import annotations

import pytest
from repo_files import SAMPLE_LOG

from can_bridge.dbc import DBC_PATH, EDS_PATH, load_dbc
from can_bridge.logfiles import read_frames

canopen = pytest.importorskip("canopen", reason="the EDS check needs the canopen library")

DRIVE_NODE_ID = 1
#: the drive's PDOs on the rig bus: TPDO1, TPDO2 (drive -> bus), RPDO1, RPDO2 (bus -> drive)
PDO_IDS = (0x181, 0x281, 0x201, 0x301)


def _node():
    net = canopen.Network()  # not connected: frames are fed with notify()
    node = canopen.RemoteNode(DRIVE_NODE_ID, str(EDS_PATH))
    net.add_node(node)
    node.tpdo.read(from_od=True)
    node.rpdo.read(from_od=True)
    maps = {
        m.cob_id: m
        for m in list(node.tpdo.map.values()) + list(node.rpdo.map.values())
        if m.enabled and m.cob_id
    }
    return net, maps


def test_canopen_reads_the_pdo_mappings_the_dbc_has():
    _, maps = _node()
    assert sorted(maps) == sorted(PDO_IDS)
    db = load_dbc(DBC_PATH)
    for cob_id, pdo in maps.items():
        message = db.get_message_by_frame_id(cob_id)
        bits = sum(v.length for v in pdo.map)
        assert bits == 8 * message.length, (hex(cob_id), bits)
        start = 0
        for v in pdo.map:
            # the DBC signal at the same bit offset and width (little endian, as CiA 301 packs)
            sig = [s for s in message.signals if s.start == start and s.length == v.length]
            assert len(sig) == 1, (hex(cob_id), v.name, start)
            signed = v.od.data_type in (
                canopen.objectdictionary.INTEGER8,
                canopen.objectdictionary.INTEGER16,
                canopen.objectdictionary.INTEGER32,
            )
            assert sig[0].is_signed == signed, (hex(cob_id), v.name)
            start += v.length


def test_canopen_decodes_the_sample_log_as_the_dbc_does():
    """Every drive PDO frame of the sample log (independently made): canopen's raw value of
    each mapped object equals cantools' unscaled value of the signal at its bit offset."""
    net, maps = _node()
    db = load_dbc(DBC_PATH)
    frames = [m for m in read_frames(SAMPLE_LOG).frames.to_messages() if m.arbitration_id in maps]
    seen = {cob_id: 0 for cob_id in maps}
    for msg in frames:
        data = bytes(msg.data)
        net.notify(msg.arbitration_id, data, msg.timestamp)
        message = db.get_message_by_frame_id(msg.arbitration_id)
        raw = message.decode(data, decode_choices=False, scaling=False)
        by_start = {s.start: raw[s.name] for s in message.signals}
        start = 0
        for v in maps[msg.arbitration_id].map:
            assert v.raw == by_start[start], (hex(msg.arbitration_id), v.name, data.hex())
            start += v.length
        seen[msg.arbitration_id] += 1
    # the sample: 1000 SYNC periods with both TPDOs and RPDO1; RPDO2 at the start
    assert seen[0x181] == seen[0x281] == seen[0x201] == 1000, seen
