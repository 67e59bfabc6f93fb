"""`pals convert`: between python-can formats and to/from MCAP, golden CLI output, bad input."""

from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path

import no_pydrake
import numpy as np
import pytest
from click.testing import CliRunner
from mcap_read import read_mcap_tables

from can_bridge.convert import convert_log
from can_bridge.logfiles import load_log, read_can_log, read_frames
from pals_cli.main import cli

FILES = Path(__file__).with_name("files")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
import make_files  # noqa: E402


def test_committed_files_are_what_make_files_makes():
    for name, data in make_files.make().items():
        assert (FILES / name).read_bytes() == data, f"re-run python tests/make_files.py ({name})"


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".trc", ".log"])
def test_convert_between_formats_keeps_every_frame(tmp_path, suffix):
    src = FILES / "rig_small.log"
    out = tmp_path / f"out{suffix}"
    result = convert_log(src, out)
    assert result.frames == 102 and out.exists()
    assert not list(tmp_path.glob("*.partial*"))
    a, b = read_frames(src).frames, read_frames(out).frames
    np.testing.assert_array_equal(a.arbitration_id, b.arbitration_id)
    np.testing.assert_array_equal(a.data, b.data)
    np.testing.assert_array_equal(a.dlc, b.dlc)
    np.testing.assert_allclose(a.timestamp, b.timestamp, rtol=0, atol=1e-6)
    if suffix == ".log":
        assert out.read_bytes() == src.read_bytes()


def test_convert_to_mcap_and_back(tmp_path):

    src = FILES / "rig_small_bad.log"
    mcap = tmp_path / "out.mcap"
    result = convert_log(src, mcap)
    assert result.counts == {
        "decoded": 102,
        "unknown_id": 1,
        "bad_length": 1,
        "non_data": 0,
        "total": 104,
        "unparsed_lines": 1,
    }
    mlog = read_mcap_tables(mcap)
    assert mlog.complete and mlog.warnings == []
    assert len(mlog.raw_can) == 104  # every frame, also the skipped ones
    assert mlog.metadata["pals_convert"]["frames_unknown_id"] == "1"
    body = mlog.topics["/rig/body"]
    decoded = read_can_log(src)
    np.testing.assert_array_equal(
        body["sprung_acceleration_m_s2"].to_numpy(),
        decoded.messages["RIG_IO_TPDO1"]["sprung_acceleration_m_s2"],
    )
    np.testing.assert_array_equal(
        body["time_s"].to_numpy(), decoded.messages["RIG_IO_TPDO1"]["time_s"]
    )
    # the report sees the same tables from the MCAP as from the CAN log
    from_can, from_mcap = load_log(src), load_log(mcap)
    for topic, df in from_can.topics.items():
        signals = [c for c in df.columns if c != "time_s"]
        np.testing.assert_allclose(
            from_mcap.topics[topic][signals].to_numpy(),
            df[signals].to_numpy(),
            rtol=0,
            atol=1e-9,
            equal_nan=True,
        )
        # both exact after the first frame's whole second (the MCAP's from its integer log
        # times: its float64 epoch time_s steps by 2.4e-7 s)
        np.testing.assert_array_equal(
            from_mcap.topics[topic]["time_s"].to_numpy(), df["time_s"].to_numpy()
        )
    # MCAP raw frames back to candump: the frames of the original file
    back = tmp_path / "back.log"
    convert_log(mcap, back)
    good = [ln for ln in src.read_bytes().splitlines(keepends=True) if ln.startswith(b"(")]
    assert back.read_bytes() == b"".join(good)


def test_cli_golden_output(tmp_path):
    runner = CliRunner()
    with contextlib.chdir(tmp_path):
        Path("in.log").write_bytes((FILES / "rig_small_bad.log").read_bytes())
        result = runner.invoke(cli, ["convert", "in.log", "out.mcap"])
        assert result.exit_code == 0, result.output
        assert result.stdout == (FILES / "convert_rig_small_bad.golden").read_text()
        assert result.stderr == (FILES / "convert_rig_small_bad.stderr.golden").read_text()
        result = runner.invoke(cli, ["convert", "in.log", "out.blf", "--json"])
        summary = json.loads(result.stdout)
        assert summary["frames"] == 104 and summary["counts"]["unparsed_lines"] == 1


@pytest.mark.parametrize(
    "args,message",
    [
        (["missing.log", "out.blf"], "error: missing.log: no such file"),
        (["in.log", "out.csv"], "error: out.csv: unknown output format '.csv'"),
        ([".", "out.blf"], "error: .: is a directory"),
        (["in.log", "in.log"], "error: in.log: output is the input file"),
        (["in.log", "nodir/out.blf"], "error: nodir: output directory does not exist"),
        (["junk.log", "out.mcap"], "error: junk.log: no CAN frames in the log"),
        (["junk.log", "out.blf"], "error: junk.log: no CAN frames to convert"),
        (["other.log", "out.mcap"], "error: other.log: no rig frames"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, args, message):
    runner = CliRunner()
    with contextlib.chdir(tmp_path):
        Path("in.log").write_bytes((FILES / "rig_small.log").read_bytes())
        Path("junk.log").write_bytes(b"not a log\n")
        Path("other.log").write_bytes(b"(1.000000) can0 123#01\n")
        result = runner.invoke(cli, ["convert", *args])
        assert result.exit_code == 2
        assert result.stderr.splitlines()[-1].startswith(message), result.stderr
        assert "Traceback" not in result.output
        assert not Path("out.mcap").exists() and not Path("out.blf").exists()


def test_convert_runs_with_pydrake_blocked(tmp_path):
    """`pals convert` never imports pydrake (gateway boards have no wheel for it)."""
    code = """
        import sys
        from pals_cli.main import cli
        cli(["convert", sys.argv[1], sys.argv[2]])
    """
    out = tmp_path / "x.mcap"
    proc = no_pydrake.run(
        code, FILES / "rig_small.log", out, env={**os.environ, "PYTHONPATH": str(REPO)}
    )
    assert proc.returncode == 0, proc.stderr
    assert out.exists() and "wrote" in proc.stdout


# ------------------------------------------------------------------ dated headers


def _shifted_sample(tmp_path: Path, first_s: float) -> Path:
    """rig_small.log with its first frame at ``first_s`` [s] (the other frames as far after)."""
    from can_bridge.logfiles.candump_writer import write_candump

    frames = read_frames(FILES / "rig_small.log").frames
    frames.timestamp = frames.timestamp - frames.timestamp[0] + first_s
    path = tmp_path / "src.log"
    write_candump(frames, path)
    return path


@pytest.mark.parametrize("first_s", [1797012345.678912, 0.5])
def test_convert_to_mf4_asammdf_reads_the_frames_at_their_times(tmp_path, first_s):
    """asammdf: the header starts at the first frame and the bus logging group's time stamps
    are the frames' times from it (python-can's writer took the moment of writing as start:
    -1.8e9 s for a log whose times start near 0)."""
    from asammdf import MDF

    from can_bridge.dbc import DBC_PATH

    src = _shifted_sample(tmp_path, first_s)
    out = tmp_path / "bus.mf4"
    convert_log(src, out)
    frames = read_frames(src).frames
    mdf = MDF(out)
    start = mdf.header.start_time.timestamp()
    assert start == pytest.approx(frames.timestamp[0], abs=1e-6)
    ids = mdf.get("CAN_DataFrame.ID", group=0)
    assert ids.samples.tolist() == frames.arbitration_id.tolist()
    assert ids.timestamps[0] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(start + ids.timestamps, frames.timestamp, rtol=0, atol=1e-6)
    # asammdf decodes the bus with the project's DBC: samples and times of the rig I/O TPDO1
    signals = mdf.extract_bus_logging({"CAN": [(str(DBC_PATH), 0)]})
    acc = signals.get("sprung_acceleration_m_s2")
    rig = read_can_log(src).messages["RIG_IO_TPDO1"]
    np.testing.assert_allclose(acc.samples, rig["sprung_acceleration_m_s2"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        signals.header.start_time.timestamp() + acc.timestamps, rig["time_s"], rtol=0, atol=1e-6
    )


def test_convert_dates_asc_and_trc_headers_from_the_first_frame(tmp_path):
    """The ASC ``date`` and ``Begin Triggerblock`` lines and the TRC start time are the first
    frame's; the TRC header names the file written, not its temporary name."""
    from datetime import datetime, timedelta, timezone

    import can

    first = 1797012345.678912
    src = _shifted_sample(tmp_path, first)
    frames = read_frames(src).frames
    asc, trc = tmp_path / "bus.asc", tmp_path / "bus.trc"
    convert_log(src, asc)
    convert_log(src, trc)

    # ASC: local time to the millisecond (python-can reads it back as local time)
    local = datetime.fromtimestamp(np.floor(first * 1000) / 1000)
    stamp = local.strftime("%a %b %d %H:%M:%S") + f".{local.microsecond // 1000} {local.year}"
    lines = asc.read_text().splitlines()
    assert lines[0] == f"date {stamp}"
    assert f"Begin Triggerblock {stamp}" in lines[:5]
    back = list(can.ASCReader(str(asc), relative_timestamp=False))
    np.testing.assert_allclose([m.timestamp for m in back], frames.timestamp, rtol=0, atol=2e-6)

    # TRC 2.1: $STARTTIME in days since 1899-12-30 (UTC), the readable start time, the name
    head = trc.read_text().splitlines()[:10]
    assert f";   {trc.resolve()}" in head and not any("partial" in ln for ln in head)
    days = float(next(ln for ln in head if ln.startswith(";$STARTTIME=")).split("=")[1])
    epoch_1899 = datetime(1899, 12, 30, tzinfo=timezone.utc)
    assert (epoch_1899 + timedelta(days=days)).timestamp() == pytest.approx(first, abs=1e-5)
    utc = datetime.fromtimestamp(first, timezone.utc)
    assert f";   Start time: {utc}" in head
    reader = can.TRCReader(str(trc))
    back = list(reader)
    assert reader.start_time.timestamp() == pytest.approx(first, abs=1e-5)
    np.testing.assert_allclose([m.timestamp for m in back], frames.timestamp, rtol=0, atol=2e-6)


# ------------------------------------------------------------------ several interfaces


def _two_interface_log(tmp_path: Path) -> Path:
    """rig_small.log on can0 with one TPDO frame logged twice 20 us apart (a logger on two
    sockets), and every frame again on can1 50 us later with its data bytes inverted (a second
    bus behind a gateway: rig TPDOs too, other values)."""
    rows = []
    for line in (FILES / "rig_small.log").read_text().splitlines():
        stamp, _, frame = line.split(" ")
        sec, us = (int(x) for x in stamp.strip("()").split("."))
        rows.append((sec * 10**6 + us, "can0", frame))
        ident, data = frame.split("#")
        flipped = bytes(b ^ 0xFF for b in bytes.fromhex(data)).hex().upper()
        rows.append((sec * 10**6 + us + 50, "can1", f"{ident}#{flipped}"))
    t, _, frame = next(r for r in rows if r[2].startswith("281#"))
    rows.append((t + 20, "can0", frame))
    rows.sort(key=lambda r: r[0])
    assert len({r[0] for r in rows}) == len(rows)  # no two frames at one time: order is time's
    path = tmp_path / "two.log"
    path.write_text(
        "".join(f"({u // 10**6}.{u % 10**6:06d}) {c} {f}\n" for u, c, f in rows), encoding="ascii"
    )
    return path


def _topics_of(mcap: Path) -> dict:
    return read_mcap_tables(mcap).topics


def test_can_to_mcap_keeps_every_raw_frame_and_decodes_the_chosen_channel(tmp_path):
    src = _two_interface_log(tmp_path)
    one = tmp_path / "can0.log"  # the can0 frames alone, without the repeat
    one.write_bytes((FILES / "rig_small.log").read_bytes().replace(b" vcan0 ", b" can0 "))
    convert_log(one, tmp_path / "can0.mcap")
    mcap = tmp_path / "two.mcap"
    result = convert_log(src, mcap, channel="can0")
    lines = src.read_bytes().splitlines(keepends=True)
    assert result.frames == len(lines) == 205 and result.channel == "can0"
    assert result.counts["repeated"] == 1 and result.counts["other_channels"] == 102
    assert result.counts["total"] == 205 and result.counts["decoded"] == 102
    # /can/raw: every line of the source, each frame on its own channel, at its own time
    raw = read_mcap_tables(mcap).raw_can
    assert len(raw) == len(lines)
    assert [str(c) for c in raw["channel"]] == [ln.split(b" ")[1].decode() for ln in lines]
    np.testing.assert_allclose(
        raw["time_s"].to_numpy(), [float(ln[1 : ln.index(b")")]) for ln in lines], atol=3e-7
    )
    # the topics are can0's, the repeat dropped: those of the can0 frames converted alone
    expected, got = _topics_of(tmp_path / "can0.mcap"), _topics_of(mcap)
    assert sorted(got) == sorted(expected)
    for topic, df in expected.items():
        np.testing.assert_array_equal(got[topic].to_numpy(), df.to_numpy(), err_msg=topic)
    assert read_mcap_tables(mcap).metadata["pals_convert"]["channel"] == "can0"
    # can1 carries other values
    other = tmp_path / "can1.mcap"
    convert_log(src, other, channel="can1")
    acc = "sprung_acceleration_m_s2"
    assert not np.array_equal(_topics_of(other)["/rig/body"][acc], expected["/rig/body"][acc])
    # MCAP -> candump: the original file, line for line
    back = tmp_path / "back.log"
    assert convert_log(mcap, back).problems == []
    assert back.read_bytes() == src.read_bytes()


def test_can_log_to_can_log_of_one_channel_and_all(tmp_path):
    src = _two_interface_log(tmp_path)
    lines = src.read_bytes().splitlines(keepends=True)
    every = tmp_path / "every.log"
    assert convert_log(src, every).frames == 205
    assert every.read_bytes() == src.read_bytes()  # each frame on its own channel
    can1 = tmp_path / "can1.log"
    result = convert_log(src, can1, channel="can1")
    assert result.frames == 102 and result.channel == "can1"
    assert can1.read_bytes() == b"".join(ln for ln in lines if b" can1 " in ln)
    # python-can's writers keep one channel: said in one line
    blf = tmp_path / "every.blf"
    problems = convert_log(src, blf).problems
    assert problems == [
        f"{blf}: the .blf writer keeps one channel: the frames of can0, can1 are written on one"
    ]
    assert len(read_frames(blf).frames) == 205


@pytest.mark.parametrize(
    "out,extra,message",
    [
        # rig_small's TPDOs 181, 281 and 182: 20 frames each, on can0 one 281 more
        (
            "out.mcap",
            [],
            "the rig's TPDOs are on 2 channels: can0 (61 frames), can1 (60 frames); "
            "choose one (--channel NAME)",
        ),
        (
            "out.mcap",
            ["--channel", "can7"],
            "no channel 'can7' in the log (its channels: can0, can1)",
        ),
        (
            "out.blf",
            ["--channel", "can7"],
            "no channel 'can7' in the log (its channels: can0, can1)",
        ),
    ],
)
def test_cli_channel_missing_or_not_chosen_is_one_line_and_exit_2(tmp_path, out, extra, message):
    runner = CliRunner()
    with contextlib.chdir(tmp_path):
        src = _two_interface_log(Path("."))
        result = runner.invoke(cli, ["convert", str(src), out, *extra])
        assert result.exit_code == 2, result.output
        assert result.stderr.splitlines() == [f"error: {src}: {message}"], result.stderr
        assert "Traceback" not in result.output
        assert not Path(out).exists()


def test_cli_channel_option(tmp_path):
    runner = CliRunner()
    with contextlib.chdir(tmp_path):
        src = _two_interface_log(Path("."))
        result = runner.invoke(
            cli, ["convert", str(src), "out.mcap", "--channel", "can1", "--json"]
        )
        assert result.exit_code == 0, result.output
        summary = json.loads(result.stdout)
        assert summary["channel"] == "can1" and summary["frames"] == 205
        assert summary["counts"]["other_channels"] == 103  # can0's 102 and its repeat
        assert "repeated" not in summary["counts"]


# ------------------------------------------------------------------ one read of the source


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
@pytest.mark.parametrize("case", ["sample", "two:can0", "two:can1"])
def test_can_to_mcap_reads_once_and_writes_what_two_reads_would(tmp_path, case, encoding):
    """The MCAP pals convert writes from its one read of the source is the file written from
    the loader's streamed decode and a second, raw read of the same log, byte for byte."""
    from can_bridge.convert import write_can_mcap
    from can_bridge.dbc import load_layout

    src = FILES / "rig-2hz-sample.log" if case == "sample" else _two_interface_log(tmp_path)
    channel = case.split(":")[1] if ":" in case else None
    once = tmp_path / "once.mcap"
    convert_log(src, once, channel=channel, encoding=encoding)
    decoded = read_can_log(
        src, dbc=load_layout(), keep_raw=False, channel=channel, exact_times=True
    )
    twice = tmp_path / "twice.mcap"
    write_can_mcap(src, twice, decoded, read_frames(src, exact_times=True), encoding)
    assert once.read_bytes() == twice.read_bytes()
