"""Times as exact as each log format holds them: the sample candump and its conversions to
MCAP, ASC, BLF, TRC and MF4 decode to the same time vectors and the same report, bit for bit."""

from __future__ import annotations

import importlib.util
import json
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from repo_files import SAMPLE_LOG

from can_bridge.convert import convert_log
from can_bridge.decode import Frames
from can_bridge.logfiles import McapLogWriter, read_frames, read_mcap, write_frames
from pals_cli.main import cli

HAS_ASAMMDF = importlib.util.find_spec("asammdf") is not None
#: the formats whose files hold the candump's microseconds
LOSSLESS = [".mcap", ".asc", ".blf", ".trc"] + ([".mf4"] if HAS_ASAMMDF else [])


def _text_us(path: Path) -> np.ndarray:
    """Each line's time in integer microseconds, from the text (independent of the readers)."""
    out = []
    for line in path.read_text().splitlines():
        sec, frac = line[1 : line.index(")")].split(".")
        out.append(int(sec) * 10**6 + int(frac))
    return np.array(out, np.int64)


def _sample_at(tmp_path: Path, first_us: int | None) -> Path:
    """The sample log with its first frame at ``first_us`` [us] (None: as committed)."""
    if first_us is None:
        return SAMPLE_LOG
    us = _text_us(SAMPLE_LOG)
    lines = SAMPLE_LOG.read_text().splitlines()
    path = tmp_path / "sample.log"
    path.write_text(
        "".join(
            f"({t // 10**6}.{t % 10**6:06d}) {ln.split(' ', 1)[1]}\n"
            for t, ln in zip(us - us[0] + first_us, lines)
        )
    )
    return path


def _report(paths: list[Path]) -> list[dict]:
    result = CliRunner().invoke(cli, ["report", *map(str, paths), "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)["logs"]


# the sample as committed (1797000000.000000 s), at an epoch time with a fraction, and at
# small times (an origin of 1000 s; none below 1 s)
@pytest.mark.parametrize("first_us", [None, 1770000000_123457, 1000_000123])
def test_every_format_decodes_the_candump_times_and_report_exactly(tmp_path, first_us):
    src = _sample_at(tmp_path, first_us)
    us = _text_us(src)
    origin = us[0] // 10**6
    converted = []
    for suffix in LOSSLESS:
        out = tmp_path / f"sample{suffix}"
        convert_log(src, out)
        converted.append(out)
    json_mcap = tmp_path / "sample_json.mcap"
    convert_log(src, json_mcap, encoding="json")
    converted.append(json_mcap)

    # the frames' times: the text's microseconds after its first whole second, correctly
    # rounded (an integer over 10^6, one IEEE division), in every CAN format
    expected = (us - origin * 10**6) / 1e6
    for path in [src] + [p for p in converted if p.suffix != ".mcap"]:
        parsed = read_frames(path, exact_times=True)
        assert parsed.time_origin_s == origin, path.suffix
        np.testing.assert_array_equal(parsed.frames.timestamp, expected, err_msg=path.suffix)
        # and as epoch seconds: the float64 nearest to each time
        epoch = read_frames(path).frames.timestamp
        np.testing.assert_array_equal(epoch, origin + expected, err_msg=path.suffix)
    for path in (tmp_path / "sample.mcap", json_mcap):
        mlog = read_mcap(path, exact_times=True)
        assert mlog.time_origin_s == origin
        np.testing.assert_array_equal(mlog.raw_can["time_s"], expected)
        # the log times are the text's, in nanoseconds
        plain = read_mcap(path)
        np.testing.assert_array_equal(np.round(plain.raw_can["time_s"] - origin, 6), expected)

    logs = _report([src, *converted])
    reference = logs[0]
    # an independent decoder's sprung-mass acceleration RMS (tests/files/rig-2hz-sample.md)
    assert reference["metrics"]["sprung_acceleration_rms_m_s2"] == pytest.approx(1.9981, abs=1e-4)
    for log in logs[1:]:
        assert log["metrics"] == reference["metrics"], log["path"]
        assert log["window_s"] == reference["window_s"], log["path"]


@pytest.mark.parametrize("suffix", [s for s in LOSSLESS if s != ".mcap"])
def test_conversions_back_to_candump_give_the_text_again(tmp_path, suffix):
    src = _sample_at(tmp_path, 1770000000_123457)
    mid, back = tmp_path / f"mid{suffix}", tmp_path / "back.log"
    convert_log(src, mid)
    convert_log(mid, back)
    np.testing.assert_array_equal(_text_us(back), _text_us(src))


def _frames(after_ns: np.ndarray) -> Frames:
    n = after_ns.size
    data = np.zeros((n, 8), np.uint8)
    data[:, 0] = np.arange(n) % 256
    return Frames(
        after_ns / 1e9,
        np.full(n, 0x181, np.uint32),
        np.full(n, 8, np.uint8),
        data,
        np.zeros(n, np.uint8),
    )


@pytest.mark.parametrize("suffix", [".blf"] + ([".mf4"] if HAS_ASAMMDF else []))
def test_nanosecond_times_survive_blf_and_mf4(tmp_path, suffix):
    """Times with nanoseconds (BLF's 1-ns ticks, MF4's float64 after its start) 1.77e9 s after
    the epoch: written and read back to the nanosecond (epoch float64: 238 ns steps)."""
    origin = 1770000000
    after_ns = np.array([123_456_789, 123_456_790, 500_000_001, 3_600_999_999_999], np.int64)
    path = tmp_path / f"ns{suffix}"
    write_frames(_frames(after_ns), path, time_origin_s=float(origin))
    parsed = read_frames(path, exact_times=True)
    assert parsed.time_origin_s == origin
    np.testing.assert_array_equal(parsed.frames.timestamp, after_ns / 1e9)


def test_asc_times_keep_their_nine_decimals(tmp_path):
    """An ASC file with nanosecond times (CANoe can write 9 decimals): each time is its trigger
    block's date plus the text, to the nanosecond."""
    path = tmp_path / "ns.asc"
    path.write_text(
        "date Fri Feb 02 10:20:30.250 am 2026\n"
        "base hex  timestamps absolute\n"
        "no internal events logged\n"
        "Begin Triggerblock Fri Feb 02 10:20:30.250 am 2026\n"
        "   0.000000001 1  181             Rx   d 1 01\n"
        "   0.123456789 1  181             Rx   d 1 02\n"
        "   7.999999999 1  181             Rx   d 1 03\n"
        "End TriggerBlock\n"
    )
    start = datetime(2026, 2, 2, 10, 20, 30, 250000).timestamp()  # local time, as python-can
    start_ms = round(start * 1000)
    ns = start_ms * 10**6 + np.array([1, 123456789, 7999999999], np.int64)
    origin = int(ns[0] // 10**9)
    parsed = read_frames(path, exact_times=True)
    assert parsed.time_origin_s == origin
    np.testing.assert_array_equal(parsed.frames.timestamp, (ns - origin * 10**9) / 1e9)


def test_mcap_times_from_zero_read_the_same_and_foreign_log_times_are_not_taken(tmp_path):
    """A simulate-like file (time_s = k * dt from 0 s, log_time its rounding) reads the same
    values with exact times; where a message's log time is not the round of its time_s (another
    writer's clock), time_s is kept (after the origin)."""
    from analysis import schema

    topic = schema.TOPICS_BY_NAME["/rig/body"]
    names = topic.signal_names[:1]
    k = np.arange(5000)
    path = tmp_path / "sim.mcap"
    with McapLogWriter(path) as w:
        w.add_topic(topic, names)
        w.write_block(topic.name, k * 0.001, np.sin(k)[:, None])
    exact, plain = read_mcap(path, exact_times=True), read_mcap(path)
    assert exact.time_origin_s == 0.0
    np.testing.assert_array_equal(exact.topics[topic.name]["time_s"], k * 0.001)
    np.testing.assert_array_equal(plain.topics[topic.name]["time_s"], k * 0.001)

    t = 1770000000.0 + k * 0.005
    path = tmp_path / "foreign.mcap"
    with McapLogWriter(path) as w:
        w.add_topic(topic, names)
        w.write_block(
            topic.name, t, np.sin(k)[:, None], log_time_ns=np.rint(t * 1e9).astype(np.int64) + 7000
        )
    exact = read_mcap(path, exact_times=True)
    assert exact.time_origin_s == 1770000000.0
    np.testing.assert_array_equal(exact.topics[topic.name]["time_s"], t - 1770000000.0)


def test_file_times_sums_start_and_ticks_in_integers():
    """Hand-derived: a start at 1770000000.25 s and times with 9 decimals after it; a time that
    is no whole tick keeps the float64 sum; an origin before 1970 is not placed."""
    from can_bridge.logfiles.python_can_formats import file_times

    start = np.full(3, 1770000000_250000, np.int64)
    origin, after = file_times(start, np.array([1e-9, 7.999999999, 2.5e-10]), 9)
    assert origin == 1770000000.0
    # 0.250000001 s and 8.249999999 s: integers of ns over 10^9, one division each
    assert after[0] == 250000001 / 1e9 and after[1] == 8249999999 / 1e9
    # 0.25 ns is a quarter tick: 0.25 s + 2.5e-10 s in float64
    assert after[2] == 0.25 + 2.5e-10
    # microsecond text (decimals 6) at a start of whole seconds
    origin, after = file_times(np.zeros(2, np.int64) + 10**15, np.array([0.000120, 1.5]), 6)
    assert origin == 1e9 and after.tolist() == [120 / 1e6, 1.5]
    assert file_times(np.array([-(10**7)], np.int64), np.array([0.5]), 6) is None
