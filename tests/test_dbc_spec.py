"""The DBC and EDS in can_bridge encode exactly the rig CAN schema (tests/files/can-schema.md).

The spec's markdown tables are parsed here, row by row and field by field, and every
identifier, length, byte offset, type, signedness and scale factor is compared with the DBC;
the EDS's PDO COB-IDs and mappings are compared with the DBC.
"""

from __future__ import annotations

import configparser
import math
import re

import pytest
from repo_files import CAN_SCHEMA as SPEC

from analysis import schema
from can_bridge.dbc import DBC_PATH, EDS_PATH, accepted_lengths, load_dbc

TYPES = {
    "U8": (8, False),
    "U16": (16, False),
    "U32": (32, False),
    "I8": (8, True),
    "I16": (16, True),
    "I32": (32, True),
}
NODE_IDS = (1, 2)


def _spec_text() -> str:
    return SPEC.read_text(encoding="utf-8")


def _tables(text: str) -> list[list[dict[str, str]]]:
    """Every markdown table of ``text`` as a list of {header's first word: cell} rows."""
    tables, lines = [], text.splitlines()
    i = 0
    while i < len(lines):
        if (
            lines[i].startswith("|")
            and i + 1 < len(lines)
            and re.match(r"^\|[-| ]+\|$", lines[i + 1])
        ):
            # header cells by their first word ("fields (byte offset: ...)" -> "fields")
            head = [c.strip().split(" ")[0] for c in lines[i].strip("|").split("|")]
            rows = []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                cells = [c.strip() for c in lines[i].strip("|").split("|")]
                rows.append(dict(zip(head, cells)))
                i += 1
            tables.append(rows)
        else:
            i += 1
    return tables


def _rated(text: str) -> tuple[float, float]:
    current = float(re.search(r"Rated current \(0x6075\) = ([\d.]+) A", text).group(1))
    torque = float(re.search(r"rated torque \(0x6076\) = ([\d.]+) N", text).group(1))
    return current, torque


def _scale_of(unit_text: str, text: str) -> float:
    """SI scale factor of a raw spec unit (the spec's derived-quantity section, by hand)."""
    current, torque = _rated(text)
    incr = int(re.search(r"(\d+) increments per revolution", text).group(1))
    gear = int(re.search(r"gearbox (\d+):1", text).group(1))
    u = unit_text.lower()
    if "motor increments" in u:
        return 2 * math.pi / incr / gear  # theta_LSS = position x 2 pi / 131072 / 40
    if "0.01 rpm" in u:
        return 0.01 * 2 * math.pi / 60
    if "per mille of rated current" in u:
        return current / 1000
    if "per mille of rated torque" in u:
        return torque / 1000
    if "0.001 m/s" in u:
        return 0.001
    if "0.01 mm" in u:
        return 0.01e-3
    return 1.0


def _spec_frames(text: str) -> list[dict]:
    """[{cob_id, name, lengths, fields: [(offset, bits, signed, unit text, object)]}]"""
    frames = []
    for table in _tables(text):
        for row in table:
            cob = row["COB-ID"]
            if "fields" in row:  # PDO tables: "0: U16 controlword 0x6040 · 2: ..."
                fields = []
                for part in row["fields"].split("·"):
                    m = re.match(r"\s*(\d+): ([UI]\d+) (.*)", part)
                    assert m, f"cannot read spec field {part!r}"
                    bits, signed = TYPES[m.group(2)]
                    obj = re.search(r"0x6[0-9A-F]{3}", m.group(3))
                    fields.append(
                        (int(m.group(1)), bits, signed, m.group(3), obj.group(0) if obj else None)
                    )
                frames.append(
                    dict(
                        cob_id=int(cob, 16),
                        name=row["PDO"],
                        lengths=(int(row["bytes"]),),
                        fields=fields,
                    )
                )
                continue
            content = row["content"]
            if cob in ("0x000", "0x080"):
                lengths = tuple(int(b) for b in re.findall(r"\d+", row["bytes"]))
                if row["name"] == "NMT":  # command byte, node-ID byte
                    fields = [(0, 8, False, "command", None), (1, 8, False, "node-ID", None)]
                else:  # SYNC: optional 1-byte counter
                    assert "1-byte counter" in content
                    fields = [(0, 8, False, "counter", None)]
                frames.append(
                    dict(cob_id=int(cob, 16), name=row["name"], lengths=lengths, fields=fields)
                )
                continue
            base = int(re.match(r"(0x[0-9A-F]+) \+ n", cob).group(1), 16)
            fields, offset = [], 0
            for m in re.finditer(r"(U8|U16|U32|I8|I16|I32)|(\d+) vendor bytes", content):
                bits = TYPES[m.group(1)][0] if m.group(1) else 8 * int(m.group(2))
                fields.append((offset, bits, False, m.group(0), None))
                offset += bits // 8
            if not fields and row["bytes"] == "1":  # heartbeat: the one byte is the NMT state
                fields = [(0, 8, False, content, None)]
            for n in NODE_IDS:
                frames.append(
                    dict(
                        cob_id=base + n,
                        name=f"{row['name']} node {n}",
                        lengths=(int(row["bytes"]),),
                        fields=fields,
                    )
                )
    return frames


def test_spec_parses_into_every_expected_frame():
    frames = _spec_frames(_spec_text())
    ids = sorted(f["cob_id"] for f in frames)
    assert ids == sorted(
        [0x000, 0x080, 0x081, 0x082, 0x701, 0x702, 0x201, 0x301, 0x181, 0x281, 0x182]
    )


def test_dbc_has_exactly_the_spec_frames():
    db = load_dbc()
    spec_ids = {f["cob_id"] for f in _spec_frames(_spec_text())}
    assert {m.frame_id for m in db.messages} == spec_ids
    assert all(not m.is_extended_frame for m in db.messages)  # 11-bit identifiers


@pytest.mark.parametrize(
    "frame", _spec_frames(SPEC.read_text(encoding="utf-8")), ids=lambda f: f"0x{f['cob_id']:03X}"
)
def test_dbc_row_matches_spec(frame):
    text = _spec_text()
    m = load_dbc().get_message_by_frame_id(frame["cob_id"])
    # the DBC declares a frame's shortest form (SYNC: without its optional counter, as the
    # bus sends it, so strict DBC decoders accept it) with the fields that fit in it
    assert m.length == min(frame["lengths"])
    assert set(accepted_lengths(m)) == set(frame["lengths"])
    fields = [f for f in frame["fields"] if f[0] + f[1] // 8 <= m.length]
    assert len(m.signals) == len(fields)
    by_start = {s.start: s for s in m.signals}
    for offset, bits, signed, unit_text, obj in fields:
        s = by_start[8 * offset]  # little-endian: DBC start bit = LSB = byte offset * 8
        assert s.byte_order == "little_endian"
        assert s.length == bits, s.name
        assert s.is_signed == signed, s.name
        assert not s.is_float
        assert s.offset == 0
        assert s.scale == pytest.approx(_scale_of(unit_text, text), rel=1e-12), s.name
        if obj:  # the CANopen object is named in the signal comment
            assert obj in (s.comment or ""), (s.name, obj)
        # every DBC signal name is a schema signal with the DBC unit
        assert s.name in schema.SIGNALS, s.name
        assert (s.unit or "1") == schema.unit_of(s.name), s.name


def test_measured_schema_signals_are_in_the_dbc():
    names = {s.name for m in load_dbc().messages for s in m.signals}
    assert set(schema.CAN_MEASURED) <= names


def test_dbc_scales_match_the_brief_by_hand():
    """The scale factors, derived by hand from the spec's derived-quantities section."""
    db = load_dbc()
    sig = {s.name: s for m in db.messages for s in m.signals}
    assert sig["lss_angle_rad"].scale == pytest.approx(2 * math.pi / 131072 / 40, rel=1e-15)
    assert sig["target_lss_angle_rad"].scale == sig["lss_angle_rad"].scale
    assert sig["hss_speed_rad_s"].scale == pytest.approx(0.01 * 2 * math.pi / 60, rel=1e-15)
    assert sig["iq_A"].scale == pytest.approx(5.62 / 1000, rel=1e-15)
    assert sig["electromagnetic_torque_Nm"].scale == pytest.approx(2.866 / 1000, rel=1e-15)
    assert sig["target_torque_Nm"].scale == pytest.approx(2.866 / 1000, rel=1e-15)
    assert sig["sprung_acceleration_m_s2"].scale == pytest.approx(0.001, rel=1e-15)
    assert sig["suspension_deflection_m"].scale == pytest.approx(1e-5, rel=1e-15)
    assert sig["road_position_m"].scale == pytest.approx(1e-5, rel=1e-15)
    # 1000 per mille of rated current is the rated current
    msg = db.get_message_by_name("DRIVE_TPDO2")
    data = msg.encode(
        {
            "hss_speed_rad_s": 0,
            "iq_A": 5.62,
            "mode_of_operation_display": 10,
            "drive_tpdo2_reserved": 0,
        }
    )
    assert int.from_bytes(data[4:6], "little", signed=True) == 1000


def _eds() -> configparser.ConfigParser:
    eds = configparser.ConfigParser(interpolation=None)
    eds.optionxform = str
    assert eds.read(EDS_PATH, encoding="utf-8") == [str(EDS_PATH)]
    return eds


def _int(value: str, node_id: int = 1) -> int:
    value = value.strip().replace("$NODEID", str(node_id))
    return sum(int(term, 0) for term in value.split("+"))


EDS_TYPES = {
    0x0002: (8, True),
    0x0003: (16, True),
    0x0004: (32, True),
    0x0005: (8, False),
    0x0006: (16, False),
    0x0007: (32, False),
}


def test_eds_required_objects_and_values():
    eds = _eds()
    for idx in (
        "1000",
        "1001",
        "1017",
        "1018",
        "6040",
        "6041",
        "6060",
        "6061",
        "6064",
        "606C",
        "6071",
        "6075",
        "6076",
        "6077",
        "6078",
        "607A",
        "1400",
        "1401",
        "1600",
        "1601",
        "1800",
        "1801",
        "1A00",
        "1A01",
    ):
        assert eds.has_section(idx), idx
    assert _int(eds["6075"]["DefaultValue"]) == 5620  # rated current, mA
    assert _int(eds["6076"]["DefaultValue"]) == 2866  # rated torque, mN*m
    assert _int(eds["1017"]["DefaultValue"]) == 100  # producer heartbeat, ms
    assert _int(eds["1000"]["DefaultValue"]) & 0xFFFF == 402  # CiA 402 device profile
    listed = {v for k, v in eds["OptionalObjects"].items() if k != "SupportedObjects"}
    listed |= {v for k, v in eds["MandatoryObjects"].items() if k != "SupportedObjects"}
    for section in eds.sections():
        if re.fullmatch(r"[0-9A-F]{4}", section):
            assert f"0x{section}" in listed, section


@pytest.mark.parametrize(
    "comm,mapping,name",
    [
        ("1400", "1600", "DRIVE_RPDO1"),
        ("1401", "1601", "DRIVE_RPDO2"),
        ("1800", "1A00", "DRIVE_TPDO1"),
        ("1801", "1A01", "DRIVE_TPDO2"),
    ],
)
def test_eds_pdo_agrees_with_dbc(comm, mapping, name):
    eds = _eds()
    msg = load_dbc().get_message_by_name(name)
    assert _int(eds[f"{comm}sub1"]["DefaultValue"], node_id=1) == msg.frame_id
    assert _int(eds[f"{comm}sub2"]["DefaultValue"]) == 1  # synchronous, every SYNC
    n = _int(eds[f"{mapping}sub0"]["DefaultValue"])
    assert n == len(msg.signals)
    by_start = {s.start: s for s in msg.signals}
    bit = 0
    for k in range(1, n + 1):
        entry = _int(eds[f"{mapping}sub{k}"]["DefaultValue"])
        index, length = entry >> 16, entry & 0xFF
        s = by_start[bit]
        assert s.length == length
        if index >= 0x1000:  # a real object (0x0005 is the UNSIGNED8 dummy for "reserved")
            obj = eds[f"{index:04X}"]
            assert EDS_TYPES[_int(obj["DataType"])] == (length, s.is_signed), s.name
            assert _int(obj["PDOMapping"]) == 1
            assert f"0x{index:04X}" in s.comment, s.name
        else:
            assert s.name == "drive_tpdo2_reserved"
        bit += length
    assert bit == 8 * msg.length


@pytest.mark.parametrize("comm", ["1400", "1401", "1800", "1801"])
def test_eds_pdo_matches_the_spec_row(comm):
    """Each drive PDO of the EDS: COB-ID, mapped objects, bit layout and signedness as the
    spec's row."""
    eds, text = _eds(), _spec_text()
    cob_id = _int(eds[f"{comm}sub1"]["DefaultValue"], node_id=1)
    (row,) = [f for f in _spec_frames(text) if f["cob_id"] == cob_id]
    mapping = f"{int(comm, 16) + 0x200:04X}"  # 0x1400 -> 0x1600, 0x1800 -> 0x1A00
    entries = [
        _int(eds[f"{mapping}sub{k}"]["DefaultValue"])
        for k in range(1, _int(eds[f"{mapping}sub0"]["DefaultValue"]) + 1)
    ]
    assert len(entries) == len(row["fields"])
    bit = 0
    for entry, (offset, bits, signed, _unit, obj) in zip(entries, row["fields"]):
        index, length = entry >> 16, entry & 0xFF
        assert (bit, length) == (8 * offset, bits), (comm, offset)
        if obj is None:  # "U8 reserved": the EDS maps the UNSIGNED8 dummy object
            assert index == 0x0005 and not signed
        else:
            assert f"0x{index:04X}" == obj
            assert EDS_TYPES[_int(eds[f"{index:04X}"]["DataType"])] == (bits, signed), obj
        bit += length
    assert bit == 8 * max(row["lengths"])


def test_eds_rated_values_and_heartbeat_match_the_spec():
    eds, text = _eds(), _spec_text()
    current_A, torque_Nm = _rated(text)
    heartbeat_ms = int(re.search(r"every (\d+) ms", text).group(1))
    assert _int(eds["6075"]["DefaultValue"]) == round(current_A * 1000)  # rated current, mA
    assert _int(eds["6076"]["DefaultValue"]) == round(torque_Nm * 1000)  # rated torque, mN*m
    assert _int(eds["1017"]["DefaultValue"]) == heartbeat_ms  # producer heartbeat time, ms


def test_dbc_file_is_the_packaged_one():
    assert DBC_PATH.name == "pals_rig.dbc" and DBC_PATH.exists()
