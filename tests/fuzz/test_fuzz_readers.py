"""Property tests of every log reader against mutated real files (hypothesis + fuzzlib).

Each reader, fed a mutant of a file the project's own writers made, must end in one of three
ways: the file read clean, the good part read with every loss named, or one clear
``LogFormatError`` line. Never another exception, never a hang, never garbage taken in
silently: truncation must give a prefix of the original's samples, and special files (empty,
a directory, a FIFO nobody writes to) must be refused at once.
"""

from __future__ import annotations

import random
import struct
import threading
from pathlib import Path

import fuzzlib as fl
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

READER_FORMATS = ("mcap", "log", "asc", "blf", "trc")
_SEEDS: dict[str, list[bytes]] = {}


def seeds(fmt: str) -> list[bytes]:
    if fmt not in _SEEDS:
        _SEEDS[fmt] = fl.seeds(fmt)
    return _SEEDS[fmt]


def outcome_of(fmt: str, data: bytes, tmp: Path, timeout_s: float = 20.0) -> fl.Outcome:
    """classify_bytes in a thread, so a hang fails the test instead of stopping the suite."""
    box: list = []
    th = threading.Thread(target=lambda: box.append(fl.classify_bytes(fmt, data, tmp)), daemon=True)
    th.start()
    th.join(timeout_s)
    if not box:
        return fl.Outcome("hang", f"no result within {timeout_s} s")
    return box[0]


@pytest.mark.parametrize("fmt", READER_FORMATS)
def test_seed_files_read_clean(fmt, tmp_path):
    for data in seeds(fmt):
        assert outcome_of(fmt, data, tmp_path).kind == "clean"


@pytest.mark.parametrize("fmt", READER_FORMATS + ("dbc",))
@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(kind=st.sampled_from(fl.MUTATIONS), seed=st.integers(0, 2**32 - 1), which=st.integers(0, 7))
def test_any_mutant_is_read_partly_or_rejected_never_a_crash(fmt, kind, seed, which, tmp_path):
    files = seeds(fmt)
    _, data = fl.mutate(fmt, files[which % len(files)], random.Random(seed), kind)
    out = outcome_of(fmt, data, tmp_path)
    assert out.kind in ("clean", "partial", "rejected"), (kind, seed, out)


@pytest.mark.parametrize("fmt", READER_FORMATS)
def test_empty_directory_and_fifo_are_refused_at_once_with_one_line(fmt, tmp_path):
    for name, path in fl.special_paths(tmp_path, fmt).items():
        box: list = []
        th = threading.Thread(target=lambda: box.append(fl.classify(fmt, path)), daemon=True)
        th.start()
        th.join(20)
        assert box, f"{name}: the reader hangs"
        assert box[0].kind == "rejected", (name, box[0])
        assert str(path) in box[0].detail


def _decoded(path: Path) -> dict[str, dict[str, np.ndarray]]:
    from can_bridge.logfiles import read_can_log

    return read_can_log(path).messages


@pytest.mark.parametrize("fmt", ("log", "asc", "trc"))
def test_text_log_cut_anywhere_decodes_a_prefix_of_the_whole(fmt, tmp_path):
    """Cut at every line end, and at 40 random offsets: each message's samples are a prefix of
    the whole file's (a half line is skipped or counted as bad length, never a new value)."""
    from analysis.errors import LogFormatError

    data = seeds(fmt)[0]
    whole_path = tmp_path / f"whole.{fmt}"
    whole_path.write_bytes(data)
    whole = _decoded(whole_path)
    rng = random.Random(3)
    cuts = fl.boundaries(fmt, data) + [rng.randrange(len(data)) for _ in range(40)]
    for at in cuts:
        p = tmp_path / f"cut.{fmt}"
        p.write_bytes(data[:at])
        try:
            part = _decoded(p)
        except LogFormatError:
            continue
        for name, sig in part.items():
            for key, values in sig.items():
                ref = whole[name][key][: len(values)]
                assert np.array_equal(values, ref, equal_nan=True), (at, name, key)


def test_blf_cut_at_every_container_and_inside_keeps_a_prefix(tmp_path):
    from analysis.errors import LogFormatError
    from can_bridge.logfiles import read_frames

    for data in seeds("blf"):
        (tmp_path / "w.blf").write_bytes(data)
        whole = read_frames(tmp_path / "w.blf").frames
        for end in fl.boundaries("blf", data):
            for at in (end, end - 1, end + 7):
                (tmp_path / "c.blf").write_bytes(data[:at])
                try:
                    part = read_frames(tmp_path / "c.blf")
                except LogFormatError:
                    continue
                n = len(part.frames)
                assert np.array_equal(part.frames.data, whole.data[:n])
                assert np.array_equal(part.frames.timestamp, whole.timestamp[:n])
                if n < len(whole):  # frames lost: the reader must say so
                    assert part.problems, at


def test_mcap_cut_at_every_record_keeps_each_complete_chunk(tmp_path):
    """Samples kept grow with the cut offset and are a prefix of each topic; every cut
    before the footer is named in the warnings."""
    from mcap_read import read_mcap_tables

    from analysis.errors import LogFormatError

    for data in seeds("mcap")[:2]:
        (tmp_path / "w.mcap").write_bytes(data)
        whole = read_mcap_tables(tmp_path / "w.mcap")
        last = -1
        for end in fl.boundaries("mcap", data)[:-1]:
            for at in (end, end + 5):
                (tmp_path / "c.mcap").write_bytes(data[:at])
                try:
                    part = read_mcap_tables(tmp_path / "c.mcap")
                except LogFormatError:
                    continue
                assert part.warnings and not part.complete
                n = sum(len(df) for df in part.topics.values())
                assert n >= last
                last = n
                for topic, df in part.topics.items():
                    ref = whole.topics[topic].iloc[: len(df)]
                    assert np.array_equal(df.to_numpy(float), ref.to_numpy(float), equal_nan=True)


def test_reordered_and_duplicated_frames_are_named(tmp_path):
    from can_bridge.logfiles import read_can_log

    lines = seeds("log")[0].splitlines(keepends=True)
    swapped = lines[:5] + [lines[6], lines[5]] + lines[7:]
    (tmp_path / "s.log").write_bytes(b"".join(swapped))
    assert any(
        "earlier than the frame before" in p for p in read_can_log(tmp_path / "s.log").problems
    )
    dup = lines[:5] + [lines[5]] + lines[5:]
    (tmp_path / "d.log").write_bytes(b"".join(dup))
    assert any("repeat an earlier frame" in p for p in read_can_log(tmp_path / "d.log").problems)


def test_trc_frame_whose_dlc_disagrees_with_its_data_is_skipped_and_counted(tmp_path):
    from can_bridge.logfiles import read_can_log

    data = seeds("trc")[0]
    whole_path = tmp_path / "w.trc"
    whole_path.write_bytes(data)
    n_whole = read_can_log(whole_path).counts["total"]
    bad = data.replace(b"Rx -  8    27", b"Rx -  3    27", 1)
    assert bad != data
    (tmp_path / "b.trc").write_bytes(bad)
    got = read_can_log(tmp_path / "b.trc")
    assert got.counts["total"] == n_whole - 1 and got.counts["unparsed_lines"] == 1
    assert any("DLC disagrees" in p for p in got.problems)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(
                [0x080, 0x181, 0x281, 0x182, 0x201, 0x301, 0x701, 0x081, 0x000, 0x7FF, 0x123]
            )
            | st.integers(0, 0xFFFF),
            st.integers(0, 8),
            st.integers(0, 15),
            st.binary(min_size=8, max_size=8),
        ),
        min_size=1,
        max_size=60,
    )
)
def test_decoder_counts_every_frame_once_whatever_the_frames(rows):
    from can_bridge.dbc import accepted_lengths, load_dbc
    from can_bridge.decode import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, decode_frames

    data = b"".join(struct.pack("<HBB", i, d, f) + p + b"\0" for i, d, f, p in rows)
    frames = fl.records_to_frames(data)
    res = decode_frames(frames)
    c = res.counts
    assert (
        c["decoded"] + c["unknown_id"] + c["bad_length"] + c["non_data"] == c["total"] == len(rows)
    )
    db = load_dbc()
    expect = 0
    for i, d, f, _ in rows:
        f &= 0x0F
        if f & (FLAG_REMOTE | FLAG_ERROR) or f & FLAG_EXTENDED:
            continue
        try:
            m = db.get_message_by_frame_id(i)
        except KeyError:
            continue
        expect += d in accepted_lengths(m)
    assert c["decoded"] == expect
    assert sum(len(s["time_s"]) for s in res.messages.values()) == expect


def test_one_corrupt_timestamp_digit_is_one_error_line_not_a_petabyte_grid(tmp_path):
    """atheris found it: '(1797000000.100380)' with its '.' flipped to a digit is a valid
    candump timestamp 1e14 s later; the ISO 2631 resampling then asked for 255 PiB."""
    from analysis.errors import LogFormatError
    from analysis.report import measure_log
    from can_bridge.logfiles import load_log

    lines = seeds("log")[0].splitlines(keepends=True)
    k = next(i for i, line in enumerate(lines) if b" 182#" in line and i > 40)
    lines[k] = lines[k].replace(b"1797000000.", b"17970000000000", 1)
    p = tmp_path / "corrupt.log"
    p.write_bytes(b"".join(lines))
    with pytest.raises(
        LogFormatError, match=r"corrupt\.log: sample times span .* corrupt timestamp"
    ):
        measure_log(load_log(str(p)), None)
    assert fl.classify("log", p).kind == "rejected"


@pytest.mark.parametrize("size", [0, 8, 15])
def test_blf_inner_object_smaller_than_its_header_stops_reading_not_loops(size, tmp_path):
    """atheris found it: python-can's BLF loop never advances past an inner object of size 0
    (it yields the same frame forever). The container holding it and all after are dropped
    and named; the frames before it are kept."""
    from can_bridge.logfiles import read_frames

    data = bytearray(seeds("blf")[0])  # uncompressed containers of 1 KiB
    (first, _), (second, _) = fl.blf_objects(bytes(data))[:2]
    inner = data.index(b"LOBJ", second + 32)  # an object inside the second container
    struct.pack_into("<I", data, inner + 8, size)
    p = tmp_path / "bad.blf"
    p.write_bytes(bytes(data))
    box: list = []
    th = threading.Thread(target=lambda: box.append(read_frames(p)), daemon=True)
    th.start()
    th.join(20)
    assert box, "the BLF reader loops"
    parsed = box[0]
    (tmp_path / "w.blf").write_bytes(seeds("blf")[0])
    whole = read_frames(tmp_path / "w.blf").frames
    n = len(parsed.frames)
    assert 0 < n < len(whole)
    assert np.array_equal(parsed.frames.data, whole.data[:n])
    if size == 0:
        assert any(f"corrupt BLF object container at byte {second}" in q for q in parsed.problems)
    else:
        assert parsed.problems


@pytest.mark.parametrize("fmt", ["trc", "asc"])
def test_identifier_beyond_29_bits_is_skipped_and_counted_not_an_overflow(fmt, tmp_path):
    """atheris found it: python-can's TRC reader takes any hex number as the identifier; a
    180-bit one overflowed the uint32 frame column (OverflowError traceback)."""
    from can_bridge.logfiles import read_can_log

    data = seeds(fmt)[0]
    whole_path = tmp_path / f"w.{fmt}"
    whole_path.write_bytes(data)
    n_whole = read_can_log(whole_path).counts["total"]
    old = b" 0181 Rx" if fmt == "trc" else b"  181             Rx"
    assert old in data
    huge = b" " + b"F" * 45 + b"x Rx" if fmt == "asc" else b" " + b"2F" * 22 + b" Rx"
    bad = data.replace(old, huge, 1)
    (tmp_path / f"b.{fmt}").write_bytes(bad)
    got = read_can_log(tmp_path / f"b.{fmt}")
    assert got.counts["total"] == n_whole - 1
    assert any("identifier out of range" in p for p in got.problems), got.problems


def test_controller_latency_samples_stay_bounded_with_the_exact_peak():
    """The soak found the controller's RSS growing one float per cycle (~0.8 MB/min at 200 Hz):
    the latency samples are now a window of the last LATENCY_WINDOW cycles, peak over all."""
    from can_bridge.controller_node import ControllerResult, SampleWindow

    w = SampleWindow(maxlen=100)
    for i in range(1000):
        w.append(5.0 if i == 3 else i * 1e-6)
    assert len(w) == 100 and w.peak == 5.0
    s = ControllerResult(0, "ok", {}, w, SampleWindow()).summary()
    assert s["sync_to_rpdo_s"]["max"] == 5.0
    assert s["sync_to_rpdo_s"]["p50"] == pytest.approx(950e-6, abs=1e-6)
    assert s["sync_lateness_s"] == {"p99": None, "max": None}
