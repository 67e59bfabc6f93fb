"""CAN log readers and writers: candump -L parsing, round trips of every format, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from repo_files import SAMPLE_LOG as SAMPLE

from analysis.errors import LogFormatError
from can_bridge.decode import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, FLAG_TX, Frames
from can_bridge.logfiles import FORMATS, candump, read_can_log, read_frames, write_frames
from can_bridge.logfiles.candump import parse_candump_bytes
from can_bridge.logfiles.candump_writer import write_candump


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean((x - x.mean()) ** 2)))


def rig_frames(n_cycles: int = 50, t0: float = 1797000000.0, period_s: float = 0.005) -> Frames:
    """A small rig bus: per SYNC period SYNC, drive TPDO1/2, rig I/O TPDO1, RPDO1."""
    rng = np.random.default_rng(3)
    rows = []
    for k in range(n_cycles):
        t = t0 + k * period_s
        rows.append((t, 0x080, b""))
        rows.append((t + 0.00012, 0x181, bytes([0x27, 0]) + rng.bytes(6)))
        rows.append((t + 0.00025, 0x281, rng.bytes(6) + bytes([10, 0])))
        rows.append((t + 0.00038, 0x182, rng.bytes(6) + bytes([k % 256])))
        rows.append((t + 0.00072, 0x201, bytes([0x0F, 0]) + rng.bytes(6)))
        if k % 20 == 0:
            rows.append((t + 0.00092, 0x701, b"\x05"))
    data = np.zeros((len(rows), 8), np.uint8)
    for i, r in enumerate(rows):
        data[i, : len(r[2])] = list(r[2])
    return Frames(
        np.array([r[0] for r in rows]),
        np.array([r[1] for r in rows]),
        np.array([len(r[2]) for r in rows]),
        data,
        np.zeros(len(rows)),
        "vcan0",
    )


def odd_frames() -> Frames:
    """Frames beyond the rig schema: 29-bit, remote (with and without DLC), error, sent (TX)."""
    data = np.zeros((4, 8), np.uint8)
    data[0, :3] = [1, 2, 3]
    return Frames(
        np.array([1797000001.0, 1797000001.1, 1797000001.2, 1797000001.3]),
        np.array([0x1ABCDEF, 0x123, 0x124, 0]),
        np.array([3, 2, 0, 0]),
        data,
        np.array([FLAG_EXTENDED, FLAG_REMOTE | FLAG_TX, FLAG_REMOTE, FLAG_ERROR]),
        "vcan0",
    )


def _assert_same(a: Frames, b: Frames, *, ignore_flags: int = 0, atol_s: float = 0.0):
    assert len(a) == len(b)
    np.testing.assert_array_equal(a.arbitration_id, b.arbitration_id)
    np.testing.assert_array_equal(a.dlc, b.dlc)
    np.testing.assert_array_equal(a.data, b.data)
    mask = ~np.uint8(ignore_flags)
    np.testing.assert_array_equal(a.flags & mask, b.flags & mask)
    np.testing.assert_allclose(a.timestamp, b.timestamp, rtol=0, atol=atol_s)


# ------------------------------------------------------------------ the sample log


def test_sample_log_decodes_to_the_readme_figures():
    log = read_can_log(SAMPLE)
    assert log.counts == {
        "decoded": 5100,
        "unknown_id": 0,
        "bad_length": 0,
        "non_data": 0,
        "total": 5100,
        "unparsed_lines": 0,
    }
    assert log.start_time_s == 1797000000.0
    rig = log.messages["RIG_IO_TPDO1"]
    assert rig["sprung_acceleration_m_s2"].size == 1000
    assert _rms(rig["sprung_acceleration_m_s2"]) == pytest.approx(1.9981, abs=5e-5)
    assert _rms(rig["suspension_deflection_m"]) * 1000 == pytest.approx(10.7652, abs=5e-5)
    iq = log.messages["DRIVE_TPDO2"]["iq_A"]
    assert _rms(iq) == pytest.approx(1.6004, abs=5e-5)
    assert np.abs(iq).max() == pytest.approx(2.355, abs=5e-4)
    assert set(np.unique(log.messages["DRIVE_TPDO2"]["mode_of_operation_display"])) == {10}


def test_sample_log_parses_like_python_can():
    import can

    ours = read_frames(SAMPLE).frames
    theirs = Frames.from_messages(can.CanutilsLogReader(str(SAMPLE)), channel="vcan0")
    _assert_same(ours, theirs)  # timestamps identical: both are the correctly rounded float


def test_candump_writer_reproduces_the_sample_byte_for_byte(tmp_path):
    out = tmp_path / "again.log"
    write_candump(read_frames(SAMPLE).frames, out)
    assert out.read_bytes() == SAMPLE.read_bytes()


# ------------------------------------------------------------------ candump parsing


def test_candump_irregular_lines_match_python_can(tmp_path):
    """Every line shape python-can's reader accepts, mixed into regular lines."""
    import can

    text = (
        b"(1797000000.000000) vcan0 080#\n"
        b"(1797000000.000120) vcan0 181#2700000000000200\n"
        b"(1797000000.000130) vcan0 181#2700000000000200 R\n"  # python-can direction column
        b"(1797000000.000140) vcan0 181#27000000000002ff T\n"  # lower-case hex, sent
        b"(1797000000.000150) can1 182#ECFFFEFF000000\n"  # another channel name
        b"(1797000000.000160) vcan0 1ABCDEF0#0102\n"  # 29-bit
        b"(1797000000.000170) vcan0 123#R\n"  # remote
        b"(1797000000.000180) vcan0 123#R4\n"  # remote with DLC
        b"(1797000000.000190) vcan0 200000A0#0000000000000000\n"  # error frame
        b"\n"  # blank lines are skipped, as python-can does
        b"(1797000000.000200) vcan0 701#05\r\n"  # CRLF
        b"(17.5) vcan0 080#01\n"  # another timestamp width
        b"(1797000000.000210) vcan0 080#"  # last line without newline
    )
    path = tmp_path / "odd.log"
    path.write_bytes(text)
    parsed = read_frames(path)
    assert parsed.unparsed_lines == 0, parsed.problems
    theirs = Frames.from_messages(can.CanutilsLogReader(str(path)), channel="vcan0")
    _assert_same(parsed.frames, theirs)
    assert parsed.frames.flags[3] == FLAG_TX
    assert parsed.frames.flags[8] == FLAG_ERROR


def test_bad_lines_are_counted_with_line_numbers_not_fatal(tmp_path):
    good = b"(1797000000.000000) vcan0 701#05\n"
    lines = (
        [good] * 3
        + [
            b"garbage here\n",
            b"(1797000000.1) vcan0 7G1#05\n",
            b"(1797000000.2) vcan0 701#050\n",
            b"(1797000000.3) vcan0 701##105\n",
            b"(abc) vcan0 701#05\n",
        ]
        + [good] * 2
    )
    path = tmp_path / "bad.log"
    path.write_bytes(b"".join(lines))
    log = read_can_log(path)
    assert log.counts["unparsed_lines"] == 5
    # the five good lines are one frame logged five times at one instant: four repeats dropped
    assert log.counts["total"] == 5 and log.counts["decoded"] == 1 and log.counts["repeated"] == 4
    assert log.problems[0].startswith("line 4: cannot parse 'garbage here'")
    assert [p.split(":")[0] for p in log.problems[:5]] == [
        "line 4",
        "line 5",
        "line 6",
        "line 7",
        "line 8",
    ]
    assert "CAN FD" in log.problems[3]


def test_many_bad_lines_are_all_counted_few_quoted():
    text = b"".join(b"(1.000000) vcan0 701#05\n" if i % 2 else b"nonsense\n" for i in range(100))
    parsed = parse_candump_bytes(text)
    assert parsed.unparsed_lines == 50
    assert len(parsed.problems) == candump.MAX_QUOTED_LINES
    assert len(parsed.frames) == 50


def test_chunked_reading_equals_whole_file(tmp_path):
    frames = Frames.concatenate([rig_frames(200), odd_frames()])
    path = tmp_path / "chunks.log"
    write_candump(frames, path)
    whole = read_frames(path).frames
    small = candump.read_candump(path, chunk_bytes=997)  # chunks end mid-line
    _assert_same(whole, small.frames)
    _assert_same(whole, frames, ignore_flags=FLAG_TX, atol_s=5e-7)  # text keeps microseconds


def test_layout_change_mid_file_is_learned(tmp_path, monkeypatch):
    """Relative timestamps crossing 9.999999 -> 10.000000 change the line layout; a garbage
    line right at the change must not hide the new layout from the numpy pass."""
    ts = np.round(np.arange(9.9, 10.2, 0.001), 6)
    frames = Frames(
        ts,
        np.full(ts.size, 0x701),
        np.ones(ts.size),
        np.full((ts.size, 8), 0),
        np.zeros(ts.size),
        "can0",
    )
    frames.data[:, 0] = 5
    path = tmp_path / "rel.log"
    write_candump(frames, path)
    lines = path.read_bytes().splitlines(keepends=True)
    cut = int(np.argmax(ts >= 10.0))
    path.write_bytes(b"".join(lines[:cut] + [b"garbage\n"] + lines[cut:]))
    slow_lines = []
    real = candump.parse_line
    monkeypatch.setattr(
        candump, "parse_line", lambda line, *a: slow_lines.append(line) or real(line, *a)
    )
    parsed = read_frames(path)
    _assert_same(parsed.frames, frames, atol_s=1e-9)
    assert parsed.unparsed_lines == 1 and parsed.problems[0].startswith(f"line {cut + 1}:")
    assert slow_lines == [b"garbage"]  # every good line went through the numpy pass


# ------------------------------------------------------------------ round trips

ROUND_TRIP_SUFFIXES = [".log", ".asc", ".blf", ".trc", ".mf4"]


@pytest.mark.parametrize("suffix", ROUND_TRIP_SUFFIXES)
def test_round_trip_every_format(tmp_path, suffix):
    if suffix == ".mf4":
        pytest.importorskip("asammdf", reason="MF4 needs asammdf")
    frames = rig_frames(40)
    if suffix != ".trc":  # python-can's TRC writer has no remote/error frames
        frames = Frames.concatenate([frames, odd_frames()])
    path = tmp_path / f"rt{suffix}"
    write_frames(frames, path)
    back = read_frames(path)
    assert back.unparsed_lines == 0 and back.problems == []
    # candump -L has no direction column; the others keep Rx/Tx. Timestamps come back to
    # the microsecond (ASC, TRC) or nanosecond (BLF, MF4) the formats store, as float64.
    _assert_same(back.frames, frames, ignore_flags=FLAG_TX if suffix == ".log" else 0, atol_s=1e-6)
    decoded = read_can_log(path)
    assert decoded.counts["decoded"] == 40 * 5 + 2


def test_truncated_blf_keeps_every_complete_container(tmp_path):
    import can

    frames = rig_frames(400)
    path = tmp_path / "full.blf"
    writer = can.BLFWriter(str(path), max_container_size=2048)  # many small containers
    for msg in frames.to_messages():
        writer.on_message_received(msg)
    writer.stop()
    data = path.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) * 2 // 3])
    back = read_frames(cut)
    assert 0 < len(back.frames) < len(frames)
    assert any("truncated BLF" in p for p in back.problems)
    n = len(back.frames)
    _assert_same(back.frames, frames.take(slice(0, n)), atol_s=1e-6)
    # a cut inside the file header leaves nothing usable: one clear error
    head = tmp_path / "head.blf"
    head.write_bytes(data[:40])
    with pytest.raises(LogFormatError):
        read_can_log(head)


# ------------------------------------------------------------------ bad input


def test_bad_inputs_raise_one_clear_error(tmp_path):
    with pytest.raises(LogFormatError, match="no such file"):
        read_can_log(tmp_path / "missing.log")
    with pytest.raises(LogFormatError, match="is a directory"):
        read_can_log(tmp_path)
    (tmp_path / "x.csvx").write_text("1,2\n")
    with pytest.raises(LogFormatError, match="unknown CAN log format '.csvx'"):
        read_can_log(tmp_path / "x.csvx")
    (tmp_path / "empty.log").write_bytes(b"")
    with pytest.raises(LogFormatError, match="no CAN frames"):
        read_can_log(tmp_path / "empty.log")
    (tmp_path / "junk.log").write_bytes(b"hello\nworld\n")
    with pytest.raises(LogFormatError, match="no CAN frames.*2 lines did not parse"):
        read_can_log(tmp_path / "junk.log")
    (tmp_path / "other.log").write_bytes(b"(1.000000) can0 123#01\n(1.1) can0 7FF#\n")
    with pytest.raises(LogFormatError, match="no rig frames"):
        read_can_log(tmp_path / "other.log")
    (tmp_path / "notblf.blf").write_bytes(b"not a blf file at all")
    with pytest.raises(LogFormatError, match="not a BLF"):
        read_can_log(tmp_path / "notblf.blf")
    (tmp_path / "bad.asc").write_bytes(b"\xff\xfe garbage")
    with pytest.raises(LogFormatError):
        read_can_log(tmp_path / "bad.asc")


def test_python_can_reader_warnings_become_one_problem_line(tmp_path, caplog):
    """A damaged TRC: python-can's reader logs a warning per line it cannot parse; they come
    back as one problem (and unparsed lines), none reaches the root logger (stderr)."""
    path = tmp_path / "rig.trc"
    write_frames(rig_frames(20), path)
    text = path.read_text()
    cut = tmp_path / "cut.trc"
    cut.write_text(text[: text.rindex("DT") + 4])  # the last line cut after its type
    with caplog.at_level("DEBUG", logger="can"):
        caplog.clear()
        back = read_frames(cut)
    assert not [r for r in caplog.records if r.name.startswith("can.")]  # only pals' own
    assert len(back.frames) == len(rig_frames(20)) - 1
    assert back.unparsed_lines == 1
    assert len(back.problems) == 1 and "python-can's reader warned 1 time" in back.problems[0]
    assert "Failed to parse message" in back.problems[0]
    # a whole file of such lines: one error
    (tmp_path / "empty.trc").write_text("")
    with pytest.raises(LogFormatError, match="no CAN frames"):
        read_can_log(tmp_path / "empty.trc")


@pytest.mark.parametrize("cut", ["half", "flipped"])
def test_a_damaged_mf4_gives_one_error_line_and_no_traceback(tmp_path, cut):
    """asammdf's half-built MDF4 of a damaged file raises in its finaliser: that must not
    reach stderr as an interpreter traceback beside the one error line (whole process)."""
    import subprocess
    import sys

    pytest.importorskip("asammdf", reason="MF4 needs asammdf")
    path = tmp_path / "rig.mf4"
    write_frames(rig_frames(200), path)
    data = bytearray(path.read_bytes())
    if cut == "half":
        data = data[: len(data) // 2]
    else:
        rng = np.random.default_rng(5)
        for i in rng.integers(64, len(data), 20):
            data[i] = int(rng.integers(256))
    bad = tmp_path / f"{cut}.mf4"
    bad.write_bytes(bytes(data))
    r = subprocess.run(
        [sys.executable, "-m", "pals_cli.main", "report", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = r.stderr.strip().splitlines()
    assert "Traceback" not in r.stderr and "Exception ignored" not in r.stderr, r.stderr
    if r.returncode != 0:
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), r.stderr


def test_trc_leaves_out_the_frames_it_cannot_store_in_one_problem_line(tmp_path, caplog):
    """python-can's TRC writer has no remote or error frames (it warns once per frame): they
    are left out, counted in the one problem line write_frames returns; the rest round-trip."""
    rig = rig_frames(20)
    path = tmp_path / "odd.trc"
    with caplog.at_level("WARNING"):
        problems = write_frames(Frames.concatenate([rig, odd_frames()]), path)
    assert not [r for r in caplog.records if r.name.startswith("can.")]
    assert problems == [
        f"{path}: 3 frames python-can's TRC writer cannot store left out (2 remote, 1 error)"
    ]
    back = read_frames(path)
    assert back.problems == [] and len(back.frames) == len(rig) + 1  # + the 29-bit data frame
    assert write_frames(rig, tmp_path / "rig.trc") == []


def _asc_lines(frames: Frames, relative: bool) -> str:
    """A CANalyzer-style ASC of ``frames`` (written here, not by python-can): Tx/Rx, an error
    frame and a statistics line between the frames; ``relative``: each event's time since the
    event before it ("timestamps relative"), else since the trigger block's start."""
    head = [
        "date Wed Dec 23 10:15:42.123 am 2026",
        f"base hex  timestamps {'relative' if relative else 'absolute'}",
        "internal events logged",
        "// version 17.3.0",
        "Begin Triggerblock Wed Dec 23 10:15:42.123 am 2026",
    ]
    events = [(0.0, "Start of measurement")]
    t0 = float(frames.timestamp[0])
    for k, m in enumerate(frames.to_messages()):
        t = round(m.timestamp - t0 + 0.5, 6)
        data = " ".join(f"{b:02X}" for b in m.data)
        way = "Tx" if m.arbitration_id == 0x201 else "Rx"
        events.append((t, f"1  {m.arbitration_id:X}             {way}   d {len(m.data)} {data}"))
        if k % 97 == 3:
            events.append((round(t + 2e-5, 6), "1  ErrorFrame"))
            events.append((round(t + 3e-5, 6), "1  Statistic: D 0 R 0 XD 0 XR 0 E 0 O 0 B 0.00%"))
    lines, last = [], 0.0
    for t, text in sorted(events, key=lambda e: e[0]):
        lines.append(f"   {(t - last if relative else t):.6f} {text}")
        last = t
    return "\n".join(head + lines + ["End TriggerBlock", ""])


def test_an_asc_with_relative_time_stamps_reads_as_times_since_the_event_before(tmp_path):
    """Vector's "timestamps relative": each event line's time is since the line before (frames,
    error frames and statistics alike); the frames come back at the same times as from the
    absolute file, with one problem line saying how the file was read."""
    rig = rig_frames(60)
    (tmp_path / "abs.asc").write_text(_asc_lines(rig, relative=False))
    (tmp_path / "rel.asc").write_text(_asc_lines(rig, relative=True))
    a, r = read_frames(tmp_path / "abs.asc"), read_frames(tmp_path / "rel.asc")
    assert a.problems == []
    assert len(r.problems) == 1 and "timestamps relative" in r.problems[0], r.problems
    errors = sum(1 for k in range(len(rig)) if k % 97 == 3)  # error frames: flagged, kept
    assert len(r.frames) == len(a.frames) == len(rig) + errors
    np.testing.assert_allclose(r.frames.timestamp, a.frames.timestamp, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(r.frames.arbitration_id, a.frames.arbitration_id)
    # a "relative" header over times that never go back is read as they stand
    (tmp_path / "mono.asc").write_text(
        _asc_lines(rig, relative=False).replace("timestamps absolute", "timestamps relative")
    )
    m = read_frames(tmp_path / "mono.asc")
    assert m.problems == []
    np.testing.assert_allclose(m.frames.timestamp, a.frames.timestamp, rtol=0, atol=1e-6)
    # ... and so is one whose times go back at a few frames only (an absolute log out of order)
    lines = (tmp_path / "mono.asc").read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if " 181 " in line)
    lines[i], lines[i + 1] = lines[i + 1], lines[i]
    (tmp_path / "swap.asc").write_text("\n".join(lines) + "\n")
    w = read_frames(tmp_path / "swap.asc")
    assert not any("timestamps relative" in p for p in w.problems), w.problems
    assert sorted(w.frames.timestamp.tolist()) == sorted(m.frames.timestamp.tolist())


def test_registry_covers_the_issue_formats():
    assert {".log", ".asc", ".blf", ".trc"} <= set(FORMATS)


@settings(max_examples=20, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0, 2e9, allow_nan=False),  # timestamp [s], any width of '%f'
            st.booleans(),  # 29-bit
            st.integers(0, 0x1FFFFFFF),
            st.binary(max_size=8),
            st.sampled_from(["data", "remote", "error"]),
            st.booleans(),  # sent (T) / received (R)
            # lines python-can's reader raises on (ours counts and skips them), or none
            st.sampled_from(["", "garbage", "(1.0) can0 12G#00", "(x) a b#", "(1.0) can0 123#0G"]),
        ),
        min_size=1,
        max_size=60,
    )
)
def test_candump_parser_matches_python_can_on_random_lines(rows):
    """python-can writes the lines (its own format, with the direction column); we parse them
    as its reader does, and count the garbage lines mixed in."""
    import io

    import can

    good, mixed = io.StringIO(), io.StringIO()
    writers = [can.CanutilsLogWriter(f, channel="vcan0") for f in (good, mixed)]
    junk = 0
    for t, ext, ident, data, kind, tx, garbage in rows:
        msg = can.Message(
            timestamp=t,
            arbitration_id=ident if ext else ident & 0x7FF,
            is_extended_id=ext,
            data=data if kind == "data" else None,
            is_remote_frame=kind == "remote",
            is_error_frame=kind == "error",
            dlc=len(data),
            is_rx=not tx,
            channel="vcan0",
        )
        for w in writers:
            w.on_message_received(msg)
        if garbage:
            mixed.write(garbage + "\n")
            junk += 1
    parsed = parse_candump_bytes(mixed.getvalue().encode())
    assert parsed.unparsed_lines == junk
    theirs = Frames.from_messages(
        can.CanutilsLogReader(io.StringIO(good.getvalue())), channel="vcan0"
    )
    _assert_same(parsed.frames, theirs)


def _candump_L(t: float, ext: bool, ident: int, data: bytes, kind: str, dlc: int) -> str:
    """The line can-utils' ``candump -L`` writes (candump.c ``sprint_timestamp``, lib.c
    ``snprintf_canframe``): ``(%010llu.%06llu) `` seconds and microseconds, the interface,
    3 / 8 upper hex identifier digits, '#', upper hex data or ``R``/``R<dlc>``; no direction
    (only ``-x`` adds one). Microseconds: the exact binary time rounded half-even, as '%f'."""
    from decimal import ROUND_HALF_EVEN, Decimal

    us = int(Decimal(t).quantize(Decimal("0.000001"), rounding=ROUND_HALF_EVEN) * 1_000_000)
    stamp = f"({us // 1_000_000:010d}.{us % 1_000_000:06d}) vcan0 "
    if kind == "error":
        return stamp + "20000080#\n"  # CAN_ERR_FLAG | CAN_ERR_BUSERROR
    head = f"{ident:08X}#" if ext else f"{ident:03X}#"
    if kind == "remote":
        return stamp + head + "R" + (str(dlc) if dlc else "") + "\n"
    return stamp + head + data.hex().upper() + "\n"


@settings(max_examples=30, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.one_of(st.floats(0, 2e9, allow_nan=False), st.floats(0, 100, allow_nan=False)),
            st.booleans(),
            st.integers(0, 0x1FFFFFFF),
            st.binary(max_size=8),
            st.sampled_from(["data", "remote", "error"]),
            st.integers(0, 8),
            st.booleans(),
        ),
        min_size=1,
        max_size=40,
    )
)
def test_both_candump_writers_write_the_lines_candump_L_writes(tmp_path_factory, rows):
    """``write_candump`` (pals convert) and ``CandumpWriter`` (the bridge's logger) write the
    same bytes, each line the one ``candump -L`` writes, and python-can reads them back."""
    import can

    from can_bridge.logfiles.candump_writer import CandumpWriter

    rows = [
        (
            t,
            ext,
            ident if ext else ident & 0x7FF,
            data if kind == "data" else b"",
            kind,
            len(data) if kind == "data" else dlc if kind == "remote" else 0,
            tx,
        )
        for t, ext, ident, data, kind, dlc, tx in rows
    ]
    messages = [
        can.Message(
            timestamp=t,
            arbitration_id=ident,
            is_extended_id=ext,
            data=data or None,
            is_remote_frame=kind == "remote",
            is_error_frame=kind == "error",
            dlc=dlc,
            is_rx=not tx,
        )
        for t, ext, ident, data, kind, dlc, tx in rows
    ]
    folder = tmp_path_factory.mktemp("w")
    bulk, streamed = folder / "convert.log", folder / "logger.log"
    write_candump(Frames.from_messages(messages, channel="vcan0"), bulk)
    writer = CandumpWriter(streamed, channel="vcan0")
    for m in messages:
        writer.on_message_received(m)
    writer.stop()
    expected = "".join(
        _candump_L(t, ext, ident, data, kind, dlc) for t, ext, ident, data, kind, dlc, _ in rows
    )
    assert bulk.read_text() == expected
    assert streamed.read_bytes() == bulk.read_bytes()
    # python-can's reader takes the lines; the times it reads are the microseconds written
    back = Frames.from_messages(can.CanutilsLogReader(str(bulk)), channel="vcan0")
    ours = read_frames(bulk).frames
    _assert_same(ours, back)
    # half a microsecond of rounding, and the float64 spacing of the times read
    err = np.abs(back.timestamp - np.array([r[0] for r in rows]))
    assert np.all(err <= 5e-7 + 2 * np.spacing(np.abs(back.timestamp)))


def test_reader_reads_candump_lines_with_and_without_a_direction_flag(tmp_path):
    """python-can's writer ends a line with ' R' (received) or ' T' (sent); candump -L and our
    writers end it after the data. Both read to the same frames; ' T' marks a sent frame."""
    import can

    odd = odd_frames()
    odd.dlc[1] = 0  # python-can writes a remote frame as "R" without its DLC
    frames = Frames.concatenate([rig_frames(20), odd])
    ours = tmp_path / "ours.log"
    write_candump(frames, ours)
    assert not any(line.endswith((" R", " T")) for line in ours.read_text().splitlines())
    theirs = tmp_path / "python-can.log"
    writer = can.CanutilsLogWriter(str(theirs), channel="vcan0")
    for m in frames.to_messages():
        writer.on_message_received(m)
    writer.stop()
    lines = theirs.read_text().splitlines()
    assert sum(line.endswith(" R") for line in lines) == len(frames) - 2  # error frame: none
    assert sum(line.endswith(" T") for line in lines) == 1
    for path in (ours, theirs):
        parsed = read_frames(path)
        assert parsed.unparsed_lines == 0, parsed.problems
        _assert_same(
            parsed.frames, frames, ignore_flags=FLAG_TX if path == ours else 0, atol_s=5e-7
        )
    assert read_frames(theirs).frames.flags[len(frames) - 3] & FLAG_TX


# ------------------------------------------------------------------ the bridge logger's files


def test_bridge_logger_dates_its_headers_from_the_first_frame_on_the_sync_time_base(tmp_path):
    """A lockstep run logs the run's time (from 0 s). ASC, BLF and TRC headers carry the wall
    clock of the first frame (the run's day, not 1970-01-01) and the frames' times from it are
    the run's time, as in the candump log beside them."""
    from datetime import datetime

    import can
    from repo_files import FILES

    from can_bridge.logger import GatewayLogger

    frames = read_frames(FILES / "rig_small.log").frames
    wall0 = 1797012345.678912  # the wall clock of the first frame received
    frames.timestamp = frames.timestamp - frames.timestamp[0] + wall0
    outs = {s: tmp_path / f"bus{s}" for s in (".log", ".asc", ".blf", ".trc")}
    logger = GatewayLogger(list(outs.values()), time_base="sync", period_s=0.005)
    for m in frames.to_messages():
        logger.on_message(m)
    logger.close()
    run = read_frames(outs[".log"]).frames.timestamp
    assert run[0] == 0.0 and run[-1] < 1.0  # the run's time

    lines = outs[".asc"].read_text().splitlines()
    local = datetime.fromtimestamp(wall0)
    stamp = local.strftime("%a %b %d %H:%M:%S") + f".{local.microsecond // 1000} {local.year}"
    assert f"Begin Triggerblock {stamp}" in lines[:5]
    offsets = [m.timestamp for m in can.ASCReader(str(outs[".asc"]))]  # relative to the start
    np.testing.assert_allclose(offsets, run, rtol=0, atol=2e-6)

    reader = can.TRCReader(str(outs[".trc"]))
    trc = [m.timestamp for m in reader]
    start = reader.start_time.timestamp()
    assert start == pytest.approx(wall0, abs=1e-5)
    np.testing.assert_allclose(np.array(trc) - start, run, rtol=0, atol=2e-6)
    assert f";   {outs['.trc'].resolve()}" in outs[".trc"].read_text().splitlines()[:6]

    reader = can.BLFReader(str(outs[".blf"]))
    assert reader.start_timestamp == pytest.approx(wall0, abs=1e-3)  # BLF: ms in its header
    blf = np.array([m.timestamp for m in reader])
    np.testing.assert_allclose(blf - blf[0], run, rtol=0, atol=2e-6)


# --------------------------------------------------------------------------------------------
# What real rigs' loggers write: several channels, repeats, clock steps, epoch times
def _merged(parts: list[tuple[str, Frames]]) -> bytes:
    """One candump -L text of several channels, lines in time order (stable)."""
    lines = []
    for chan, f in parts:
        for t, line in zip(f.timestamp, _lines(f, chan)):
            lines.append((float(t), line))
    lines.sort(key=lambda x: x[0])
    return b"".join(line for _, line in lines)


def _lines(f: Frames, chan: str) -> list[bytes]:
    out = []
    for t, i, d, data in zip(f.timestamp, f.arbitration_id, f.dlc, f.data):
        out.append(f"({t:.6f}) {chan} {int(i):03X}#{bytes(data[:d]).hex().upper()}\n".encode())
    return out


def _heartbeats(n: int, t0: float = 1797000000.0005) -> Frames:
    """A foreign bus: node 5's heartbeat every 10 ms (no rig TPDO)."""
    data = np.zeros((n, 8), np.uint8)
    data[:, 0] = 5
    return Frames(t0 + 0.01 * np.arange(n), np.full(n, 0x705), np.ones(n), data, np.zeros(n))


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_two_rigs_on_two_channels_is_one_error_naming_them(tmp_path, engine, monkeypatch):
    monkeypatch.setenv(candump.ENGINE_ENV, engine)
    a = rig_frames(40)
    b = rig_frames(40, t0=1797000000.0017)
    b.data = b.data[::-1].copy()  # the other rig's values
    path = tmp_path / "two.log"
    path.write_bytes(_merged([("can0", a), ("can1", b)]))
    for keep_raw in (True, False):
        with pytest.raises(LogFormatError) as exc:
            read_can_log(path, keep_raw=keep_raw)
        msg = str(exc.value)
        assert "\n" not in msg and "2 channels" in msg and "--channel" in msg
        assert "can0 (120 frames)" in msg and "can1 (120 frames)" in msg  # 3 TPDOs x 40 cycles
    for chan, want in (("can0", a), ("can1", b)):
        ref = read_can_log(tmp_path / _single(tmp_path, want, chan))
        for keep_raw in (True, False):
            got = read_can_log(path, channel=chan, keep_raw=keep_raw)
            assert got.channel == chan and got.counts["other_channels"] == len(a)
            assert got.counts["total"] == len(a) + len(b)
            for name, sigs in ref.messages.items():
                for sig, v in sigs.items():
                    assert np.array_equal(got.messages[name][sig], v), (chan, name, sig)
    with pytest.raises(LogFormatError, match="no channel 'can2'.*can0, can1"):
        read_can_log(path, channel="can2", keep_raw=False)


def _single(tmp_path, frames: Frames, chan: str) -> str:
    name = f"single-{chan}.log"
    (tmp_path / name).write_bytes(b"".join(_lines(frames, chan)))
    return name


@pytest.mark.parametrize("keep_raw", [True, False])
def test_the_one_channel_carrying_the_rig_is_read_with_a_warning(tmp_path, keep_raw):
    a = rig_frames(40)
    path = tmp_path / "gw.log"
    path.write_bytes(_merged([("can0", _heartbeats(30)), ("can1", a)]))
    got = read_can_log(path, keep_raw=keep_raw)
    assert got.channel == "can1" and got.counts["other_channels"] == 30
    (line,) = [p for p in got.problems if "channel" in p]
    assert "channel can1 read" in line and "ignored: can0 (30 frames)" in line
    assert "DRIVE_HEARTBEAT" in got.messages and "FOREIGN" not in got.messages
    assert got.messages["SYNC"]["time_s"].size == 40
    assert got.start_time_s == a.timestamp[0]


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_channels_of_python_can_logs(tmp_path, suffix):
    """ASC and BLF written by python-can's own writers, the rig on channel 2."""
    import can

    a, hb = rig_frames(30), _heartbeats(20)
    msgs = [(m, 1) for m in hb.to_messages()] + [(m, 2) for m in a.to_messages()]
    msgs.sort(key=lambda x: x[0].timestamp)
    path = tmp_path / f"two{suffix}"
    writer = can.ASCWriter(str(path)) if suffix == ".asc" else can.BLFWriter(str(path))
    for m, chan in msgs:
        m.channel = chan
        writer.on_message_received(m)
    writer.stop()
    got = read_can_log(path)
    assert got.counts["other_channels"] == 20 and got.messages["SYNC"]["time_s"].size == 30
    assert any("ignored" in p for p in got.problems)
    chosen = got.channel
    assert read_can_log(path, channel=chosen).counts == got.counts


def _twice(frames: Frames, delay_s: float) -> Frames:
    idx = np.repeat(np.arange(len(frames)), 2)
    out = frames.take(idx)
    out.timestamp = out.timestamp.copy()
    out.timestamp[1::2] += delay_s
    return out


@pytest.mark.parametrize("engine", ["numba", "numpy"])
@pytest.mark.parametrize("delay_s", [0.0, 2e-5, 9e-5])
def test_every_frame_logged_twice_is_read_once(tmp_path, engine, delay_s, monkeypatch):
    monkeypatch.setenv(candump.ENGINE_ENV, engine)
    once = rig_frames(60)
    write_candump(once, tmp_path / "once.log")
    write_candump(_twice(once, delay_s), tmp_path / "twice.log")
    ref = read_can_log(tmp_path / "once.log")
    for keep_raw in (True, False):
        got = read_can_log(tmp_path / "twice.log", keep_raw=keep_raw)
        assert got.counts["repeated"] == len(once) and got.counts["total"] == 2 * len(once)
        assert got.counts["decoded"] == ref.counts["decoded"]
        (line,) = [p for p in got.problems if "repeat" in p]
        assert f"{len(once)} frames repeat an earlier frame" in line and "dropped" in line
        for name, sigs in ref.messages.items():
            for sig, v in sigs.items():
                assert np.array_equal(got.messages[name][sig], v), (name, sig)
    # chunks of every size: the repeat of a chunk's last frame is found in the next chunk
    from can_bridge.dbc import load_dbc
    from can_bridge.logfiles.decoded import read_candump_streamed

    whole = read_can_log(tmp_path / "twice.log")
    for chunk in (40, 97, 1000):
        part = read_candump_streamed(tmp_path / "twice.log", load_dbc(), None, chunk_bytes=chunk)
        assert part.counts == whole.counts and part.problems == whole.problems


def test_repeats_only_within_a_tenth_of_a_millisecond(tmp_path):
    """The same identifier and data 0.2 ms later, or one cycle later, is a frame of its own."""
    once = rig_frames(20)
    write_candump(_twice(once, 2e-4), tmp_path / "late.log")
    got = read_can_log(tmp_path / "late.log")
    assert "repeated" not in got.counts and got.counts["decoded"] == 2 * len(once)
    # a SYNC cycle whose frames all equal the previous cycle's (a rig at rest) keeps them
    still = rig_frames(20)
    still.data[:] = still.data[0]
    write_candump(still, tmp_path / "still.log")
    assert "repeated" not in read_can_log(tmp_path / "still.log").counts


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_repeats_in_python_can_logs(tmp_path, suffix):
    once = rig_frames(30)
    write_frames(_twice(once, 2e-5), tmp_path / f"twice{suffix}")
    got = read_can_log(tmp_path / f"twice{suffix}")
    assert got.counts["repeated"] == len(once)
    assert got.messages["SYNC"]["time_s"].size == 30


def _stepped(frames: Frames, at: int, back_s: float) -> Frames:
    out = frames.take(np.arange(len(frames)))
    out.timestamp = out.timestamp.copy()
    out.timestamp[at:] -= back_s
    return out


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_clock_step_back_splits_the_log_in_file_order(tmp_path, engine, monkeypatch):
    monkeypatch.setenv(candump.ENGINE_ENV, engine)
    from can_bridge.logfiles.decoded import SPLIT_GAP_S

    base = rig_frames(200)  # 1 s at 5 ms
    k = int(np.searchsorted(base.timestamp, base.timestamp[0] + 0.6))  # a SYNC at 0.6 s
    write_candump(_stepped(base, k, 0.3), tmp_path / "step.log")
    for keep_raw in (True, False):
        got = read_can_log(tmp_path / "step.log", keep_raw=keep_raw)
        (line,) = [p for p in got.problems if "clock" in p]
        drop = base.timestamp[k - 1] - (base.timestamp[k] - 0.3)  # frame to frame, as logged
        assert f"steps back {drop:.3f} s" in line and f"at frame {k + 1} " in line, line
        assert not any("earlier than the frame before" in p for p in got.problems)
        sync = got.messages["SYNC"]["time_s"]
        d = np.diff(sync)
        assert np.all(d > 0)  # file order kept, no interleaving
        (jump,) = np.flatnonzero(d > 0.006)
        # the stretch after the step starts SPLIT_GAP_S after the last frame before it
        last_before = base.timestamp[k - 1]
        assert sync[jump + 1] == pytest.approx(last_before + SPLIT_GAP_S, abs=1e-6)
        assert sync.size == 200 and np.allclose(d[d < 0.006], 0.005, atol=1e-6)


def test_jitter_and_a_frame_out_of_place_are_no_clock_step(tmp_path):
    """Host timestamps off by up to +-0.4 ms, and one frame written 30 ms late: sorted as
    before (named as out of order), no split."""
    base = rig_frames(200)
    rng = np.random.default_rng(0)
    jit = base.take(np.arange(len(base)))
    jit.timestamp = jit.timestamp + rng.uniform(-4e-4, 4e-4, len(base))
    lines = b"".join(_lines(jit, "can0")).splitlines(keepends=True)
    lines.insert(400, lines.pop(370))  # a frame 30 lines (~25 ms) late
    (tmp_path / "jit.log").write_bytes(b"".join(lines))
    got = read_can_log(tmp_path / "jit.log")
    assert not any("clock" in p for p in got.problems)
    assert any("earlier than the frame before" in p for p in got.problems)
    assert got.counts["decoded"] == len(base)


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_exact_times_keep_the_microseconds_of_epoch_timestamps(tmp_path, engine, monkeypatch):
    """Epoch seconds in float64 step by 2.4e-7 s: relative to the first frame's whole second,
    each time is the text's microseconds, correctly rounded, in every parser."""
    monkeypatch.setenv(candump.ENGINE_ENV, engine)
    f = rig_frames(100, t0=1767000000.0)
    path = tmp_path / "epoch.log"
    text = b"".join(_lines(f, "can0"))
    # one remote frame: a line the per-line parser reads (python-can's rules)
    text = text.replace(b"\n", b"\n(1767000000.000500) can0 123#R\n", 1)
    path.write_bytes(text)
    micros = [int(x[1 : x.index(b")")].replace(b".", b"")) for x in text.splitlines()]
    want = np.array([m - 1767000000 * 10**6 for m in micros]) / 1e6
    for keep_raw in (True, False):
        got = read_can_log(path, exact_times=True, keep_raw=keep_raw)
        assert got.time_origin_s == 1767000000.0 and got.start_time_s == 0.0
        sync = got.messages["SYNC"]["time_s"]
        assert np.array_equal(
            sync, want[[i for i, x in enumerate(text.splitlines()) if x.endswith(b"080#")]]
        )
        # differences of exact times: within 1e-17 s of 5 ms (epoch float64: 2.4e-7 s)
        assert np.median(np.diff(sync)) == pytest.approx(0.005, abs=1e-15)
    parsed = candump.read_candump(path, exact_times=True)
    assert np.array_equal(parsed.frames.timestamp, want)
    absolute = read_can_log(path)
    assert absolute.time_origin_s == 0.0 and absolute.start_time_s == 1767000000.0
    quantized = np.diff(absolute.messages["SYNC"]["time_s"])
    assert np.abs(quantized - 0.005).max() > 1e-8


def test_load_log_tables_at_exact_times(tmp_path):
    from can_bridge.logfiles import load_log

    f = rig_frames(100, t0=1767000000.25)
    write_candump(f, tmp_path / "epoch.log")
    loaded = load_log(tmp_path / "epoch.log")
    assert loaded.start_time_s == 1767000000.25
    t = loaded.topics["/rig/body"]["time_s"].to_numpy()
    # float64 epoch seconds would be off by up to 1.2e-7 s each
    assert t[0] == pytest.approx(0.00038, abs=1e-15)
    assert np.median(np.diff(t)) == pytest.approx(0.005, abs=1e-15)


def test_repeat_check_against_a_hand_loop():
    """The numpy lags mark the repeats a loop over the frames finds, on frames with repeats at
    lags 1-6, 0-0.3 ms apart, differing in one field or none."""
    from can_bridge.logfiles import decoded

    rng = np.random.default_rng(5)
    n = 20000
    ids = rng.choice([0x80, 0x181], n).astype(np.uint32)
    data = np.repeat(rng.integers(0, 2, (n, 1), dtype=np.uint8), 8, axis=1)  # two payloads
    t = np.cumsum(rng.choice([0.0, 2e-5, 5e-5, 9e-5, 1.1e-4, 3e-4], n))
    dlc = rng.choice([7, 8, 8, 8], n).astype(np.uint8)
    flags = rng.choice([0, 0, 0, FLAG_TX], n).astype(np.uint8)
    slow = decoded.repeat_mask(Frames(t, ids, dlc, data, flags))
    assert 0.05 * n < slow.sum() < 0.5 * n
    # by hand: frame i repeats i - j (j <= 4) when every field agrees within 0.1 ms
    words = data.view("<u8").reshape(-1)
    want = np.zeros(n, bool)
    for i in range(1, 2000):
        for j in range(1, min(4, i) + 1):
            k = i - j
            same = ids[k] == ids[i] and words[k] == words[i] and dlc[k] == dlc[i]
            if same and flags[k] == flags[i] and abs(t[i] - t[k]) <= 1e-4:
                want[i] = True
    assert np.array_equal(slow[:2000], want[:2000])
