"""Remote frames keep their kind through MCAP ``/can/raw`` (field ``is_remote``) and
`pals convert`."""

from __future__ import annotations

import json

import numpy as np
from mcap_read import read_mcap_tables

from can_bridge.convert import convert_log
from can_bridge.decode import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, Frames
from can_bridge.logfiles import McapLogWriter, read_frames
from can_bridge.logfiles.candump_writer import write_candump


def _frames() -> Frames:
    t = 1797000000.0 + np.arange(8) * 1e-3
    ids = np.array([0x080, 0x181, 0x701, 0x18FF0001, 0x181, 0, 0x282, 0x18FF0002], np.uint32)
    flags = np.array(
        [0, 0, FLAG_REMOTE, FLAG_EXTENDED | FLAG_REMOTE, FLAG_REMOTE, FLAG_ERROR, 0, FLAG_EXTENDED],
        np.uint8,
    )
    dlc = np.array([0, 8, 0, 3, 8, 0, 2, 1], np.uint8)
    data = np.zeros((8, 8), np.uint8)
    data[1] = np.arange(1, 9)
    data[6, :2] = [0xAB, 0xCD]
    data[7, 0] = 0x5A
    return Frames(t, ids, dlc, data, flags, "can0")


def test_writer_and_reader_carry_is_remote(tmp_path):
    path = tmp_path / "raw.mcap"
    with McapLogWriter(path) as w:
        w.write_raw_can(1.0, 0x181, b"", is_remote=True, dlc=4)
        w.write_raw_can(1.001, 0x181, b"\x01\x02")
        w.write_raw_can_block(
            np.array([1.002, 1.003]),
            np.array([0x701, 0x702]),
            np.array([[9] * 8, [7] * 8], np.uint8),
            np.array([0, 1]),
            is_remote=np.array([True, False]),
        )
    raw = read_mcap_tables(path).raw_can
    assert raw["is_remote"].tolist() == [True, False, True, False]
    assert raw["dlc"].tolist() == [4, 2, 0, 1]
    assert raw["data"].tolist() == [b"", b"\x01\x02", b"", b"\x07"]


def test_remote_frames_round_trip_through_mcap_convert(tmp_path):
    src = tmp_path / "src.log"
    write_candump(_frames(), src)
    before = read_frames(src).frames
    assert (before.flags & FLAG_REMOTE).sum() == 3 * FLAG_REMOTE
    mcap = tmp_path / "mid.mcap"
    convert_log(src, mcap)
    raw = read_mcap_tables(mcap).raw_can
    assert raw["is_remote"].tolist() == [bool(f & FLAG_REMOTE) for f in before.flags]
    back = tmp_path / "back.log"
    convert_log(mcap, back)
    after = read_frames(back).frames
    for col in ("arbitration_id", "dlc", "data", "flags"):
        np.testing.assert_array_equal(getattr(before, col), getattr(after, col), err_msg=col)
    np.testing.assert_allclose(after.timestamp, before.timestamp, rtol=0, atol=1e-6)
    assert back.read_bytes() == src.read_bytes()


def test_mcap_without_is_remote_reads_as_data_frames(tmp_path):
    """Files written before the field existed: every frame a data frame."""
    path = tmp_path / "old.mcap"
    with McapLogWriter(path) as w:
        w.write_raw_can(1.0, 0x181, b"\x01")
    raw = read_mcap_tables(path).raw_can
    assert "is_remote" in raw.columns
    # the reader's default for a record lacking the key
    from can_bridge.logfiles.mcap_reader import raw_can_columns

    old = raw_can_columns(
        [
            json.loads(
                '{"time_s": 1.0, "arbitration_id": 385, "dlc": 1, '
                '"data": "01", "is_extended": false, "is_error": false, '
                '"channel": "can0"}'
            )
        ],
        np.zeros(1, np.int64),
    )
    assert old["is_remote"].tolist() == [False]
