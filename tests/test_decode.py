"""The vectorized decoder equals cantools' decode_message bit for bit, and skips what it must."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from can_bridge.dbc import accepted_lengths, load_dbc
from can_bridge.decode import (
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_REMOTE,
    Frames,
    decode_frames,
    decode_message_frames,
    identifier_counts,
)

DB = load_dbc()
MESSAGES = {m.name: m for m in DB.messages}

# A DBC exercising what the rig DBC does not: Motorola byte order, odd bit positions, IEEE
# floats, integer scaling with an offset, 64-bit fields, a 29-bit identifier.
GENERIC_DBC = """VERSION ""
NS_ :
BS_:
BU_: A
BO_ 256 MIXED: 8 A
 SG_ be12 : 7|12@0- (0.5,-3) [0|0] "" A
 SG_ le5 : 19|5@1+ (2,1) [0|0] "" A
 SG_ le3s : 24|3@1- (1,0) [0|0] "" A
 SG_ be20 : 39|20@0+ (0.001,0) [0|0] "" A
 SG_ bit : 63|1@1+ (1,0) [0|0] "" A
BO_ 257 FLOATS: 8 A
 SG_ f32 : 0|32@1- (1,0) [0|0] "" A
 SG_ f32be : 39|32@0- (2,0.5) [0|0] "" A
BO_ 258 DOUBLE: 8 A
 SG_ f64 : 0|64@1- (1,0) [0|0] "" A
BO_ 259 WIDE: 8 A
 SG_ u64 : 0|64@1+ (1,0) [0|0] "" A
BO_ 2147484672 EXT29: 8 A
 SG_ s64 : 0|64@1- (1,0) [0|0] "" A
SIG_VALTYPE_ 257 f32 : 1;
SIG_VALTYPE_ 257 f32be : 1;
SIG_VALTYPE_ 258 f64 : 2;
"""


@pytest.fixture(scope="module")
def generic_db():
    return cantools.database.load_string(GENERIC_DBC, database_format="dbc")


def _check_equal(message, data: np.ndarray) -> None:
    ours = decode_message_frames(message, data)
    for i in range(len(data)):
        ref = message.decode(bytes(data[i, : message.length]), decode_choices=False)
        for name, value in ref.items():
            got = ours[name][i].item()
            if isinstance(value, float) and math.isnan(value):
                assert math.isnan(got), name
                continue
            assert type(got) is type(value), (message.name, name, got, value)
            assert got == value, (message.name, name, got, value)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.binary(min_size=8, max_size=8), min_size=1, max_size=40))
def test_every_rig_message_matches_cantools_on_random_payloads(payloads):
    data = np.frombuffer(b"".join(payloads), np.uint8).reshape(-1, 8).copy()
    for m in DB.messages:
        d = data.copy()
        d[:, m.length :] = 0
        _check_equal(m, d)


def test_generic_layouts_match_cantools(generic_db):
    rng = np.random.default_rng(7)
    data = rng.integers(0, 256, size=(400, 8), dtype=np.uint8)
    data[:4] = 0xFF  # all-ones: extreme negative / maximum unsigned values
    data[4:8] = 0
    for m in generic_db.messages:
        _check_equal(m, data)


def test_extremes_of_the_rig_signals():
    """Signed fields at their two's-complement extremes scale to the spec's range."""
    m = MESSAGES["DRIVE_TPDO2"]
    data = np.zeros((2, 8), np.uint8)
    data[0, 0:4] = [0x00, 0x00, 0x00, 0x80]  # velocity actual = -2**31
    data[1, 0:4] = [0xFF, 0xFF, 0xFF, 0x7F]  # velocity actual = 2**31 - 1
    data[0, 4:6] = [0x18, 0xFC]  # current actual = -1000 per mille
    data[1, 4:6] = [0xE8, 0x03]  # +1000 per mille = rated current
    out = decode_message_frames(m, data)
    assert out["hss_speed_rad_s"][0] == -(2**31) * 0.01 * 2 * math.pi / 60
    assert out["iq_A"].tolist() == pytest.approx([-5.62, 5.62], rel=1e-12)


def _frames(rows):
    """Frames from [(t, id, payload bytes, flags)]."""
    data = np.zeros((len(rows), 8), np.uint8)
    for i, r in enumerate(rows):
        data[i, : len(r[2])] = list(r[2])
    return Frames(
        np.array([r[0] for r in rows], float),
        np.array([r[1] for r in rows]),
        np.array([len(r[2]) for r in rows]),
        data,
        np.array([r[3] if len(r) > 3 else 0 for r in rows]),
        "vcan0",
    )


def test_unknown_ids_and_wrong_lengths_are_counted_and_skipped():
    frames = _frames(
        [
            (0.000, 0x080, b""),  # SYNC without counter
            (0.001, 0x080, b"\x05"),  # SYNC with counter
            (0.002, 0x080, b"\x05\x00"),  # SYNC with 2 bytes: bad length
            (0.003, 0x182, bytes([0xE8, 0x03, 0x10, 0x00, 0xF0, 0xFF, 0x07])),  # rig I/O, 7 bytes
            (0.004, 0x182, bytes(8)),  # 8 bytes: bad length
            (0.005, 0x123, b"\x01"),  # not in the schema
            (0.006, 0x182, bytes(7), FLAG_EXTENDED),  # 29-bit 0x182: not the rig I/O node
            (0.007, 0x181, b"", FLAG_REMOTE),
            (0.008, 0x000, bytes(8), FLAG_ERROR),
            (0.009, 0x701, b"\x05"),
        ]
    )
    res = decode_frames(frames, DB)
    assert res.counts == {
        "decoded": 4,
        "unknown_id": 2,
        "bad_length": 2,
        "non_data": 2,
        "total": 10,
    }
    assert sum(v for k, v in res.counts.items() if k != "total") == res.counts["total"]
    # the DBC declares SYNC without counter: both lengths decode, to no signal
    assert list(res.messages["SYNC"]) == ["time_s"]
    assert res.messages["SYNC"]["time_s"].tolist() == [0.0, 0.001]
    rig = res.messages["RIG_IO_TPDO1"]
    assert rig["sprung_acceleration_m_s2"].tolist() == [1.0]  # 1000 x 0.001 m/s^2
    assert rig["suspension_deflection_m"].tolist() == pytest.approx([16e-5])  # 0.16 mm
    assert rig["road_position_m"].tolist() == pytest.approx([-16e-5])
    assert rig["rig_io_sample_counter"].tolist() == [7]
    assert res.messages["DRIVE_HEARTBEAT"]["heartbeat_nmt_state"].tolist() == [5]
    text = " | ".join(res.problems)
    assert "0x123" in text and "0x00000182" in text
    assert "RIG_IO_TPDO1 (0x182)" in text and "SYNC (0x080)" in text
    assert "SYNC (0x080) frames with [2] data" in text
    assert "RIG_IO_TPDO1 (0x182) frames with [8] data" in text


def test_decoding_frames_of_wrong_length_does_not_import_numpy_ma():
    """np.unique's first call imports numpy.ma (10-20 ms CPU); a damaged log decodes without."""
    code = (
        "import sys\n"
        "import numpy as np\n"
        "from can_bridge.decode import Frames, decode_frames\n"
        "data = np.zeros((3, 8), np.uint8)\n"
        "f = Frames(np.array([0.0, 0.1, 0.2]), np.array([0x80, 0x80, 0x182]),\n"
        "           np.array([2, 3, 8]), data, np.zeros(3), 'vcan0')\n"
        "res = decode_frames(f)\n"
        "assert res.counts['bad_length'] == 3, res.counts\n"
        "print(' | '.join(res.problems))\n"
        "print('numpy.ma' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    ).stdout
    problems, ma_loaded = out.splitlines()
    assert "frames with [2, 3] data" in problems
    assert ma_loaded == "False"


def test_sync_accepts_zero_or_one_byte_only():
    assert accepted_lengths(MESSAGES["SYNC"]) == (0, 1)
    assert accepted_lengths(MESSAGES["RIG_IO_TPDO1"]) == (7,)
    assert accepted_lengths(MESSAGES["NMT"]) == (2,)


def test_empty_frames_decode_to_nothing():
    res = decode_frames(Frames.empty(), DB)
    assert res.messages == {} and res.counts["total"] == 0


def test_identifier_counts_separate_11_and_29_bit():
    frames = _frames([(0, 0x182, b""), (1, 0x182, b""), (2, 0x182, b"", FLAG_EXTENDED)])
    assert identifier_counts(frames) == {0x182: 2, 0x182 | 1 << 31: 1}


def test_decoded_signal_names_are_schema_names():
    from analysis import schema

    for m in DB.messages:
        for s in m.signals:
            assert s.name in schema.SIGNALS


def test_block_decoding_equals_one_pass(monkeypatch):
    """Decoding by cache-sized blocks gives the same arrays (values and dtypes) as one pass."""
    import can_bridge.decode as decode

    rng = np.random.default_rng(5)
    n = 5000
    ids = rng.choice([m.frame_id for m in DB.messages], size=n)
    dlc = np.array([DB.get_message_by_frame_id(int(i)).length for i in ids])
    data = rng.integers(0, 256, size=(n, 8), dtype=np.uint8)
    data[np.arange(8)[None, :] >= dlc[:, None]] = 0
    frames = Frames(np.arange(n) * 1e-3, ids, dlc, data, np.zeros(n), "can0")
    whole = decode_frames(frames, DB)
    monkeypatch.setattr(decode, "DECODE_BLOCK", 97)
    blocked = decode_frames(frames, DB)
    assert whole.counts == blocked.counts
    for name, signals in whole.messages.items():
        for sig, values in signals.items():
            got = blocked.messages[name][sig]
            assert got.dtype == values.dtype and np.array_equal(got, values), (name, sig)
