"""The fast `pals report` paths give the reference results.

* ``read_can_log(keep_raw=False)`` parses and decodes a candump log chunk by chunk; its
  messages, counts, problems and start time must equal the one-piece read (with ``keep_raw``),
  also on a log full of problems whose runs of equal timestamps and repeats straddle chunks.
* ``report_logs(signals=REPORT_SIGNALS)`` decodes only the metrics' signals: the JSON (metrics,
  window, frame counts) must equal the report over every signal.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from repo_files import SAMPLE_LOG as SAMPLE

from analysis.log_tables import REPORT_SIGNALS, topic_ends
from analysis.metrics import log_end_s
from can_bridge.dbc import load_dbc
from can_bridge.decode import Frames
from can_bridge.logfiles import load_log, read_can_log
from can_bridge.logfiles.candump import ENGINE_ENV
from can_bridge.logfiles.candump_writer import write_candump
from can_bridge.logfiles.decoded import read_candump_streamed
from pals_cli.report import report_logs

REPO = Path(__file__).resolve().parents[1]


def _rig_log(path: Path, seconds: float = 2.0) -> None:
    import sys

    sys.path.insert(0, str(REPO / "bench"))
    from bench_report import rig_frames

    write_candump(rig_frames(seconds), path)


def _messy_log(path: Path) -> None:
    """A rig log with every kind of trouble, lines duplicated in runs of equal timestamps."""
    rng = np.random.default_rng(3)
    n = 3000
    t = 1797000000.0 + np.repeat(np.arange(n // 3), 3) * 1e-3  # runs of 3 equal timestamps
    ids = rng.choice([0x080, 0x181, 0x281, 0x182, 0x201, 0x701, 0x123, 0x18FF0001], n)
    dlc = np.array(
        [{0x080: 0, 0x181: 8, 0x281: 8, 0x182: 7, 0x201: 8, 0x701: 1}.get(int(i), 8) for i in ids],
        np.uint8,
    )
    dlc[rng.random(n) < 0.02] = 3  # wrong lengths
    flags = np.where(ids > 0x7FF, 1, 0).astype(np.uint8)
    flags[rng.random(n) < 0.01] |= 2  # remote frames
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    data[np.arange(8)[None, :] >= dlc[:, None]] = 0
    data[flags & 2 != 0] = 0
    frames = Frames(t, ids.astype(np.uint32), dlc, data, flags, "can0")
    rep = rng.random(n) < 0.1  # exact repeats (same time, id, data) next to their original
    frames = frames.take(np.sort(np.concatenate([np.arange(n), np.flatnonzero(rep)])))
    write_candump(frames, path)
    lines = path.read_bytes().splitlines(keepends=True)
    for k in (5, 700, 1500, 2900):  # lines that do not parse
        lines.insert(k, b"(1797000000.5) can0 XYZ#00\n")
    lines.insert(10, b"(1797000000.002000) can0 20000080#0000000000000000\n")  # error frame
    path.write_bytes(b"".join(lines))


def _same_decoded(a, b) -> None:
    assert a.counts == b.counts
    assert a.problems == b.problems
    assert a.start_time_s == b.start_time_s
    assert list(a.messages) == list(b.messages)
    assert a.spans == b.spans
    for name in a.messages:
        assert list(a.messages[name]) == list(b.messages[name])
        for sig, x in a.messages[name].items():
            y = b.messages[name][sig]
            assert x.dtype == y.dtype and np.array_equal(x, y), (name, sig)


@pytest.mark.parametrize("engine", ["numba", "numpy"])
@pytest.mark.parametrize("chunk_bytes", [97, 1000, 1 << 20])
def test_streamed_read_equals_one_piece(tmp_path, chunk_bytes, engine, monkeypatch):
    """Both candump parsers (tests/test_candump_engines.py); the scanner's order counts spare
    the streamed order check its passes over the timestamps and must not change its result."""
    monkeypatch.setenv(ENGINE_ENV, engine)
    path = tmp_path / "messy.log"
    _messy_log(path)
    ref = read_can_log(path)
    assert ref.counts["bad_length"] and ref.counts["unknown_id"] and ref.counts["non_data"]
    assert any("repeat an earlier frame" in p for p in ref.problems)
    assert ref.counts["unparsed_lines"] == 4
    fast = read_candump_streamed(path, load_dbc(), None, chunk_bytes=chunk_bytes)
    assert fast is not None and fast.raw is None
    _same_decoded(ref, fast)
    assert read_can_log(path, keep_raw=False).raw is None
    # SYNC has no signal: it is still a message, its times those of the log's 0-byte SYNC lines
    # but for the repeats (the same line again within the 4 frames after it: dropped)
    lines = [x for x in path.read_bytes().splitlines() if b"XYZ" not in x]
    sync = [
        float(line[1 : line.index(b")")])
        for k, line in enumerate(lines)
        if line.endswith(b" can0 080#") and line not in lines[max(k - 4, 0) : k]
    ]
    assert list(fast.messages)[0] == "SYNC" and fast.messages["SYNC"]["time_s"].tolist() == sync


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_streamed_read_of_some_signals_equals_one_piece(tmp_path, engine, monkeypatch):
    """Decoding some signals, both readers leave out the messages without one of them (SYNC,
    heartbeats, ...) and count their frames in the spans."""
    monkeypatch.setenv(ENGINE_ENV, engine)
    path = tmp_path / "messy.log"
    _messy_log(path)
    wanted = {"iq_A", "sprung_acceleration_m_s2"}
    ref = read_can_log(path, signals=wanted)
    assert list(ref.messages) == ["DRIVE_TPDO2", "RIG_IO_TPDO1"]
    assert list(ref.messages["DRIVE_TPDO2"]) == ["time_s", "iq_A"]
    assert "SYNC" in ref.spans and "DRIVE_HEARTBEAT" in ref.spans
    for chunk_bytes in (97, 1000, 1 << 20):
        _same_decoded(ref, read_candump_streamed(path, load_dbc(), wanted, chunk_bytes=chunk_bytes))


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_streamed_read_of_a_regular_log_equals_one_piece(tmp_path, engine, monkeypatch):
    monkeypatch.setenv(ENGINE_ENV, engine)
    path = tmp_path / "gen.log"
    _rig_log(path, 3.0)
    lines = path.read_bytes().splitlines(keepends=True)
    lines[2000] = lines[1999]  # one exact repeat
    path.write_bytes(b"".join(lines))
    ref = read_can_log(path)
    assert any("1 frames repeat an earlier frame" in p for p in ref.problems)
    # a block ending right before the repeat: the next one has no equal times within itself
    # (the scanner counts none), the repeat is found against the carried last frame
    cut = sum(map(len, lines[:2000]))
    for chunk_bytes in (cut, cut + 1, 4096, 1 << 20):
        _same_decoded(ref, read_candump_streamed(path, load_dbc(), None, chunk_bytes=chunk_bytes))


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_out_of_order_log_falls_back_to_one_piece(tmp_path, engine, monkeypatch):
    monkeypatch.setenv(ENGINE_ENV, engine)
    path = tmp_path / "messy.log"
    _messy_log(path)
    lines = path.read_bytes().splitlines(keepends=True)
    lines[1500], lines[1600] = lines[1600], lines[1500]
    path.write_bytes(b"".join(lines))
    assert read_candump_streamed(path, load_dbc(), None, chunk_bytes=1000) is None
    ref = read_can_log(path)
    assert any("earlier than the frame before" in p for p in ref.problems)
    _same_decoded(ref, read_can_log(path, keep_raw=False))


@pytest.mark.parametrize("which", ["sample", "generated", "messy"])
def test_report_of_metric_signals_equals_full_report(tmp_path, which):
    if which == "sample":
        path = SAMPLE
    else:
        path = tmp_path / f"{which}.log"
        (_rig_log if which == "generated" else _messy_log)(path)
    full = report_logs([str(path)])
    fast = report_logs([str(path)], signals=REPORT_SIGNALS)
    assert full.logs, full.problems
    assert json.dumps(full.to_json()) == json.dumps(fast.to_json())
    assert full.warnings == fast.warnings
    # the end a partial load reports is the end of every signal's table
    loaded = load_log(path)
    decoded = read_can_log(path, keep_raw=False, exact_times=True)  # as load_log reads it
    assert max(topic_ends(decoded.spans, decoded.start_time_s).values()) == log_end_s(loaded.topics)
    part = load_log(path, signals=REPORT_SIGNALS)
    assert part.end_s == log_end_s(loaded.topics)
    assert set(part.topics) < set(loaded.topics)


def test_report_with_window_equal(tmp_path):
    path = tmp_path / "gen.log"
    _rig_log(path, 3.0)
    for window in [(0.5, 2.0), (1.0, None)]:
        full = report_logs([str(path)], window=window)
        fast = report_logs([str(path)], window=window, signals=REPORT_SIGNALS)
        assert full.to_json() == fast.to_json()


def test_vector_parser_agrees_with_line_parser_on_every_one_character_corruption():
    """The SWAR digit and hex checks of the numpy candump parser accept exactly the lines the
    per-line parser (python-can's rules) accepts, with the same values."""
    from can_bridge.logfiles.candump import parse_candump_bytes, parse_line

    good = [
        b"(1797000000.000120) can0 181#2700E8030000D2FF",
        b"(1797000000.000250) can0 182#0A0BFC0D0E0F10",
        b"(1797000000.000380) can0 080#",
        b"(1797000000.000400) can0 12345678#00112233",
    ]
    pad = b"\n".join(good * 30) + b"\n"  # enough lines of each layout for the vector path
    for base in good:
        for pos in range(len(base)):
            for ch in b"0 9:/@AFGafg.#x(\xff":
                line = base[:pos] + bytes([ch]) + base[pos + 1 :]
                try:
                    want = parse_line(line)
                except (ValueError, UnicodeDecodeError):
                    want = None
                parsed = parse_candump_bytes(pad + line + b"\n" + pad)
                n_pad = 2 * len(good) * 30
                if want is None:
                    assert len(parsed.frames) == n_pad and parsed.unparsed_lines == 1, line
                    continue
                assert len(parsed.frames) == n_pad + 1, line
                k = len(good) * 30
                f = parsed.frames
                t, ident, dlc, data, flags, _chan = want
                assert (f.timestamp[k], f.arbitration_id[k], f.dlc[k], f.flags[k]) == (
                    t,
                    ident,
                    dlc,
                    flags,
                ), line
                assert bytes(f.data[k, :dlc]) == data and not f.data[k, dlc:].any(), line


def test_committed_decode_layout_is_what_cantools_reads_from_the_dbc():
    """pals_rig_layout.json (read without importing cantools) is the DBC's layout now; after an
    edit of the DBC run `python -m can_bridge.dbc`."""
    from can_bridge.dbc import DBC_PATH, LAYOUT_PATH, layout_json

    assert LAYOUT_PATH.read_text(encoding="utf-8") == layout_json(load_dbc(), DBC_PATH.read_bytes())


def test_layout_decodes_as_the_cantools_database():
    from can_bridge.dbc import load_layout
    from can_bridge.decode import decode_frames

    rng = np.random.default_rng(5)
    db = load_dbc()
    ids = np.array([m.frame_id for m in db.messages], np.uint32)
    n = 20000
    pick = rng.integers(0, ids.size, n)
    lengths = np.array([m.length for m in db.messages], np.uint8)[pick]
    payload = rng.integers(0, 256, (n, 8), dtype=np.uint8) * (
        np.arange(8)[None, :] < lengths[:, None]
    )
    frames = Frames(np.arange(n) * 1e-4, ids[pick], lengths, payload, np.zeros(n, np.uint8))
    a, b = decode_frames(frames, db), decode_frames(frames, load_layout())
    assert a.counts == b.counts and a.problems == b.problems
    assert list(a.messages) == list(b.messages)
    for name, sigs in a.messages.items():
        for sig, v in sigs.items():
            w = b.messages[name][sig]
            assert v.dtype == w.dtype and np.array_equal(v, w, equal_nan=True), (name, sig)


def test_report_path_imports_neither_cantools_nor_python_can_nor_scipy():
    import subprocess
    import sys

    code = (
        "import sys; from pals_cli.report import report_logs; "
        "from analysis.log_tables import REPORT_SIGNALS; "
        f"r = report_logs([{str(SAMPLE)!r}], signals=REPORT_SIGNALS); assert r.logs; "
        "print(sorted(m for m in ('cantools', 'can', 'scipy', 'pydrake', 'asammdf') "
        "if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]"


def test_malloc_tuning_takes_effect_on_glibc():
    """`pals report` keeps freed memory for reuse (pals_cli.report.tune_malloc); in a child
    process: the setting is process-wide."""
    import platform
    import subprocess
    import sys

    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        pytest.skip("mallopt is glibc's")
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "from pals_cli.report import tune_malloc; "
            "print(tune_malloc()); print([l.split()[1] for l in "
            "open('/proc/self/status') if l.startswith('THP_enabled')])",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    tuned, thp = out.stdout.split("\n")[:2]
    assert tuned == "True"
    assert thp in ("['0']", "[]")  # no huge pages for the process (older kernels: no such line)
