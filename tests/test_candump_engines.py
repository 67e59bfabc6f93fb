"""The two candump parsers read every line alike, bit for bit.

``can_bridge.logfiles.candump.CandumpParser`` scans candump ``-L`` text either with the
numba-compiled scanner (``can_bridge.logfiles.candump_kernel``, the default) or with numpy
passes per line layout (the fallback without numba). Both hand the lines they do not take to
the per-line parser with python-can's rules. On random logs of regular and odd lines (every
field corrupted in turn, odd widths, remote/error/FD frames, CRLF, blank and junk lines), in
chunks cut anywhere:

* both engines give the same frames (timestamps compared as bits), channel, unparsed-line count
  and problem lines (with line numbers);
* that is what the per-line parser alone gives, line by line;
* and what python-can's ``CanutilsLogReader`` reads from the lines it accepts.
"""

from __future__ import annotations

import io

import no_pydrake
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from can_bridge.decode import FLAG_ERROR, FLAG_TX, MAX_DLC, Frames
from can_bridge.logfiles import candump

pytestmark = pytest.mark.skipif(
    candump.candump_engine("numba") != "numba",
    reason="numba not importable: only the numpy parser exists",
)


def _parse(text: bytes, engine: str, chunk: int | None = None) -> candump.ParsedLog:
    parser = candump.CandumpParser(engine=engine)  # explicit engine: no size rule
    if chunk is None:
        parser.feed(text)
    else:  # cut into blocks of whole lines, as read_candump does
        tail = b""
        for lo in range(0, len(text), chunk):
            block = tail + text[lo : lo + chunk]
            cut = block.rfind(b"\n") + 1
            tail = block[cut:]
            parser.feed(block[:cut])
        parser.feed(tail)
    return parser.result()


def _same(a: candump.ParsedLog, b: candump.ParsedLog) -> None:
    fa, fb = a.frames, b.frames
    assert len(fa) == len(fb)
    assert fa.timestamp.view(np.uint64).tolist() == fb.timestamp.view(np.uint64).tolist()
    for col in ("arbitration_id", "dlc", "data", "flags"):
        np.testing.assert_array_equal(getattr(fa, col), getattr(fb, col), err_msg=col)
    assert fa.channel == fb.channel
    assert a.unparsed_lines == b.unparsed_lines
    assert a.problems == b.problems


def _line_by_line(text: bytes) -> tuple[list[tuple], int, str | None]:
    """The per-line parser alone: (frames, unparsed lines, channel of the first frame)."""
    frames, bad, chan = [], 0, None
    for raw in text.split(b"\n"):
        line = raw[:-1] if raw.endswith(b"\r") else raw
        if not line.strip():
            continue
        try:
            t, i, d, payload, f, c = candump.parse_line(line)
        except (ValueError, UnicodeDecodeError):
            bad += 1
            continue
        frames.append((t, i, d, payload, f))
        chan = c if chan is None else chan
    return frames, bad, chan


# ------------------------------------------------------------------ random lines

_HEXCHARS = "0123456789ABCDEFabcdef"


@st.composite
def _line(draw) -> bytes:
    """One candump line: mostly regular, each field sometimes odd or corrupt."""
    whole = draw(st.one_of(st.integers(0, 2_000_000_000), st.integers(0, 10**13)))
    frac_digits = draw(st.sampled_from([6, 6, 6, 1, 3, 9, 12]))
    frac = draw(st.integers(0, 10**frac_digits - 1))
    ts = f"{whole}.{frac:0{frac_digits}d}"
    ts = draw(
        st.sampled_from(
            [ts] * 6
            + [
                "-" + ts,
                ts + "e1",
                f"{whole}",
                "." + ts.split(".")[1],
                ts.split(".")[0] + ".",
                "inf",
                "1_0.5",
                "x",
            ]
        )
    )
    chan = draw(st.sampled_from(["can0"] * 5 + ["vcan0", "c", "0", "a\tb", "can0\x01", "ca)n"]))
    kind = draw(st.sampled_from(["std"] * 5 + ["ext", "err", "short", "over"]))
    if kind == "std":
        ident = f"{draw(st.integers(0, 0xFFF)):03X}"
    elif kind == "ext":
        ident = f"{draw(st.integers(0, 0xFFFFFFFF)):08X}"
    elif kind == "err":
        ident = f"{0x20000080 | draw(st.integers(0, 0xFF00)):08X}"
    elif kind == "short":
        ident = f"{draw(st.integers(0, 0xFF)):X}"
    else:
        ident = f"{draw(st.integers(0, 0xFFFFFFFFF)):09X}"
    ident = ident.lower() if draw(st.integers(0, 9)) == 0 else ident
    n_bytes = draw(st.integers(0, 9))
    data = "".join(draw(st.sampled_from(_HEXCHARS)) for _ in range(2 * n_bytes))
    data = draw(st.sampled_from([data] * 8 + [data + "0", "R", "R3", "r", "#1" + data, data + "G"]))
    direction = draw(st.sampled_from([""] * 6 + [" R", " T", " r", " t", " X", " ", "  R"]))
    line = f"({ts}) {chan} {ident}#{data}{direction}".encode("ascii")
    # one byte corrupted now and then, anywhere
    if draw(st.integers(0, 7)) == 0 and line:
        pos = draw(st.integers(0, len(line) - 1))
        line = line[:pos] + bytes([draw(st.sampled_from(b" 0.#()\t\r\xffZ"))]) + line[pos + 1 :]
    line = draw(
        st.sampled_from([line] * 12 + [b"", b"   ", b"\r", b"garbage", line + b"\r", b" " + line])
    )
    return line


@settings(max_examples=60, deadline=None)
@given(st.lists(_line(), min_size=1, max_size=80), st.integers(17, 400), st.booleans())
def test_engines_and_the_line_parser_read_every_line_alike(lines, chunk, final_newline):
    text = b"\n".join(lines) + (b"\n" if final_newline else b"")
    fast = _parse(text, "numba")
    _same(fast, _parse(text, "numpy"))
    _same(fast, _parse(text, "numba", chunk))
    _same(fast, _parse(text, "numpy", chunk))
    want, bad, chan = _line_by_line(text)
    f = fast.frames
    assert fast.unparsed_lines == bad
    assert len(f) == len(want)
    if want:
        assert f.channel == chan
    for k, (t, i, d, payload, flags) in enumerate(want):
        assert (f.timestamp[k], int(f.arbitration_id[k]), int(f.dlc[k]), int(f.flags[k])) == (
            t,
            i,
            d,
            flags,
        )
        assert bytes(f.data[k]) == payload.ljust(MAX_DLC, b"\0")


@settings(max_examples=30, deadline=None)
@given(st.lists(_line(), min_size=1, max_size=60))
@example(lines=[b"(100.) c 00000000#R\tR", b"(100.5) c 123#11"])
def test_engines_read_the_lines_python_can_reads_as_python_can(lines):
    """Of the random lines, those the per-line parser accepts (python-can's reader raises on
    the others, or splits a line with a carriage return inside into two)."""
    import can

    kept = []
    for line in lines:
        if b"\r" in line.rstrip(b"\r") or not line.strip():
            continue
        try:
            candump.parse_line(line.rstrip(b"\r"))
            # python-can splits on any whitespace but looks for the direction flag after a
            # space only ("...#R\tR" raises there): compare on the lines both readers accept
            list(can.CanutilsLogReader(io.StringIO(line.decode("ascii") + "\n")))
        except (ValueError, UnicodeDecodeError):
            continue
        kept.append(line)
    if not kept:
        return
    text = b"\n".join(kept) + b"\n"
    theirs = Frames.from_messages(can.CanutilsLogReader(io.StringIO(text.decode("ascii"))))
    for engine in ("numba", "numpy"):
        ours = _parse(text, engine)
        assert ours.unparsed_lines == 0
        f = ours.frames
        assert len(f) == len(theirs)
        assert f.timestamp.view(np.uint64).tolist() == theirs.timestamp.view(np.uint64).tolist()
        np.testing.assert_array_equal(f.arbitration_id, theirs.arbitration_id)
        np.testing.assert_array_equal(f.dlc, theirs.dlc)
        np.testing.assert_array_equal(f.data, theirs.data)
        np.testing.assert_array_equal(f.flags, theirs.flags)


def test_scanner_takes_the_regular_lines_itself(monkeypatch):
    """The per-line parser sees only the odd lines: a gateway log never leaves the scanner."""
    seen = []
    real = candump.parse_line
    monkeypatch.setattr(candump, "parse_line", lambda line, *a: seen.append(line) or real(line, *a))
    regular = (
        b"(1797000000.000000) can0 080#\n(1797000000.000120) can0 181#2700AB53FFFFBE00\n"
        b"(1797000000.000250) can0 12345678#0102 T\r\n(1797000000.000300) can0 "
        b"20000080#0000000000000000\n"
    )
    odd = b"(1797000000.000400) can0 123#R\n"
    parsed = _parse(regular * 50 + odd + regular, "numba")
    assert seen == [odd.strip()]
    assert len(parsed.frames) == 4 * 51 + 1 and parsed.unparsed_lines == 0
    assert parsed.frames.flags[2] == 1 | FLAG_TX and parsed.frames.flags[3] == FLAG_ERROR
    tx_error = b"(1797000000.000500) can0 20000080#00 T\n"
    assert _parse(tx_error * 3, "numba").frames.flags.tolist() == [FLAG_ERROR] * 3


def test_timestamps_beyond_exact_ticks_are_read_as_float_reads_them():
    """18 digits (2**53 < ticks): ticks/10**k would round twice; both parsers defer to float()."""
    lines = [
        b"(999999999999.999999) can0 080#",
        b"(9007199254.7409931) can0 080#",
        b"(9007199254.740993) can0 080#",
        b"(0.123456789012345678) can0 080#",
    ]
    text = b"\n".join(lines * 40) + b"\n"
    want = [float(line[1 : line.index(b")")]) for line in lines] * 40
    for engine in ("numba", "numpy"):
        f = _parse(text, engine).frames
        assert f.timestamp.tolist() == want


def test_unknown_engine_is_one_config_error(monkeypatch):
    from analysis.errors import ConfigError

    monkeypatch.setenv(candump.ENGINE_ENV, "fortran")
    with pytest.raises(ConfigError, match="PALS_CANDUMP_PARSER"):
        candump.CandumpParser()
    monkeypatch.setenv(candump.ENGINE_ENV, "numpy")
    assert candump.candump_engine() == "numpy"


def test_auto_takes_the_scanner_for_large_inputs_only(monkeypatch):
    monkeypatch.delenv(candump.ENGINE_ENV, raising=False)
    monkeypatch.setattr(candump, "_KERNEL_MODULE", None)  # as in a fresh process
    assert candump.candump_engine(size_hint=1 << 20) == "numpy"  # loading numba would not pay
    assert candump.candump_engine(size_hint=None) == "numpy"
    assert candump.candump_engine(size_hint=candump.AUTO_MIN_BYTES) == "numba"
    # loaded now: from AUTO_LOADED_BYTES on
    assert candump.candump_engine(size_hint=candump.AUTO_LOADED_BYTES) == "numba"
    assert candump.candump_engine(size_hint=candump.AUTO_LOADED_BYTES - 1) == "numpy"


def test_without_numba_the_numpy_parser_reads_the_same(tmp_path):
    """numba blocked at import (a gateway without it): the scanner is asked for and the numpy
    passes read the log, with the same frames."""
    text = b"(1797000000.000120) can0 181#2700AB53FFFFBE00\n(1797000000.000400) can0 123#R\n" * 5
    path = tmp_path / "x.log"
    path.write_bytes(text)
    code = f"""
        import sys
        from can_bridge.logfiles import candump
        p = candump.read_candump({str(path)!r}, engine="numba")
        print(candump.candump_engine("numba"), len(p.frames), p.frames.flags.tolist(),
              "numba" in sys.modules)
    """
    out = no_pydrake.run(code, modules=("numba",), check_attempts=False)
    assert out.returncode == 0, out.stderr
    assert "numba" in no_pydrake.attempts(out.stderr)  # the block was met
    ref = _parse(text, "numba").frames
    assert out.stdout.split(" ", 2)[:2] == ["numpy", str(len(ref))]
    assert out.stdout.strip().endswith(f"{ref.flags.tolist()} False")


def test_a_scanner_that_fails_to_load_leaves_the_numpy_parser(monkeypatch, caplog):
    """numba present but the scanner does not compile or load (an LLVM or cache error): one
    warning, and the log is read by the numpy passes, not lost."""
    import sys
    import types

    broken = types.ModuleType("can_bridge.logfiles.candump_kernel")

    def warm_up():
        raise RuntimeError("LLVM ERROR: out of memory")

    broken.warm_up = warm_up
    import can_bridge.logfiles

    monkeypatch.setitem(sys.modules, "can_bridge.logfiles.candump_kernel", broken)
    monkeypatch.setattr(can_bridge.logfiles, "candump_kernel", broken, raising=False)
    monkeypatch.setattr(candump, "_KERNEL_MODULE", None)
    with caplog.at_level("WARNING", logger="can_bridge.logfiles.candump"):
        assert candump.candump_engine("numba") == "numpy"
    assert "failed to load" in caplog.text and "LLVM ERROR" in caplog.text
    parsed = candump.parse_candump_bytes(b"(1.0) can0 123#00\n", engine="numba")
    assert len(parsed.frames) == 1


def test_input_beyond_the_scanner_feed_limit_is_scanned_in_parts(monkeypatch):
    """A block larger than the scanner's limit is cut at line ends: the same frames, line
    numbers and channel as in one piece."""
    lines = [b"(1797000000.%06d) can0 181#2700AB53FFFFBE00" % k for k in range(300)]
    lines[7] = b"junk"
    lines[250] = b"(1797000000.5) can0 XYZ#00"
    text = b"\n".join(lines) + b"\n"
    whole = _parse(text, "numba")
    monkeypatch.setattr(candump, "_SCAN_FEED_LIMIT", 100)
    parts = _parse(text, "numba")
    _same(whole, parts)
    assert [p.split(":")[0] for p in parts.problems] == ["line 8", "line 251"]
    monkeypatch.setattr(candump, "_SCAN_FEED_LIMIT", 20)  # shorter than a line
    _same(whole, _parse(text, "numba"))


def test_channels_long_and_short_in_both_parsers(monkeypatch):
    """Each frame's channel, names of up to 8 bytes and longer ones (hashed by the scanner),
    in order of appearance, alike in both parsers, the scanner reading every line itself."""
    seen = []
    real = candump.parse_line
    monkeypatch.setattr(candump, "parse_line", lambda line, *a: seen.append(line) or real(line, *a))
    chans = [b"can_rig_front", b"can1", b"can_rig_front", b"vcan10", b"can_rig_back", b"can1"]
    text = b"".join(
        b"(1797000000.%06d) %s 181#2700AB53FFFFBE00\n" % (k, chans[k % len(chans)])
        for k in range(600)
    )
    want_names = ["can_rig_front", "can1", "vcan10", "can_rig_back"]
    want = np.array([want_names.index(chans[k % len(chans)].decode()) for k in range(600)])
    for engine in ("numba", "numpy"):
        for chunk in (None, 1000):
            parsed = _parse(text, engine, chunk)
            assert parsed.channel_names == want_names, (engine, chunk)
            np.testing.assert_array_equal(parsed.channels, want)
        if engine == "numba":
            assert seen == []  # the scanner read every line itself
    one = _parse(b"(1797000000.000000) can_rig_front 080#\n" * 3, "numba")
    assert one.channels is None and one.channel_names == ["can_rig_front"]


def test_exact_times_alike_in_both_parsers():
    """Times after the first frame's whole second: the scanner, the numpy passes and the
    per-line parser (remote frames, a 20-digit time) agree bit for bit."""
    lines = [b"(1797000000.000120) can0 181#2700AB53FFFFBE00"] * 3 + [
        b"(1797000000.250000) can0 080#",
        b"(1797000000.250100) can0 123#R",
        b"(1797000001.5) can0 080#",
        b"(1797000002.00000000000000000001) can0 080#",
    ]
    text = b"\n".join(lines * 40) + b"\n"
    got = {}
    for engine in ("numba", "numpy"):
        p = candump.CandumpParser(engine=engine, exact_times=True)
        p.feed(text)
        got[engine] = p.result()
        assert got[engine].time_origin_s == 1797000000.0
    a, b = got["numba"].frames.timestamp, got["numpy"].frames.timestamp
    assert a.view(np.uint64).tolist() == b.view(np.uint64).tolist()
    assert a[:7].tolist() == [0.00012] * 3 + [0.25, 0.2501, 1.5, 2.0]
