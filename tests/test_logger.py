"""The gateway logger: every format written and read back, counters, bus load, SIGINT, SIGKILL.

The SIGINT/SIGKILL tests run the real ``pals bridge log`` command in a fresh interpreter with
pydrake blocked; a thread of that interpreter replays the 5-s sample rig log on python-can's
in-process ``virtual`` bus at its recorded pace (no network traffic at all).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import can
import log_feeder
import no_pydrake
import numpy as np
import pytest
from mcap_read import read_mcap_tables
from repo_files import SAMPLE_LOG as SAMPLE

from can_bridge.logfiles import read_frames
from can_bridge.logger import GatewayLogger, frame_bits

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO / "tests" / "files" / "rig_small.log"
FORMATS = (".log", ".asc", ".blf", ".trc", ".mcap")


def sample_messages(path: Path = SAMPLE) -> list[can.Message]:
    return list(read_frames(path).frames.to_messages())


def write_all(tmp_path: Path, msgs, **kw) -> dict:
    outs = [tmp_path / f"bus{s}" for s in FORMATS]
    lg = GatewayLogger(outs, **kw)
    for m in msgs:
        lg.on_message(m)
    return lg.close()


def test_every_format_round_trips_every_frame(tmp_path):
    msgs = sample_messages(SMALL)
    summary = write_all(tmp_path, msgs)
    assert summary["frames"] == len(msgs) and summary["close_errors"] == []
    for suffix in FORMATS[:-1]:
        back = list(read_frames(tmp_path / f"bus{suffix}").frames.to_messages())
        assert [(m.arbitration_id, bytes(m.data)) for m in back] == [
            (m.arbitration_id, bytes(m.data)) for m in msgs
        ], suffix
        # timestamps survive to the format's resolution (ASC: 1 us relative to a ms anchor)
        assert np.allclose([m.timestamp for m in back], [m.timestamp for m in msgs], atol=2e-6)

    mlog = read_mcap_tables(tmp_path / "bus.mcap")
    assert len(mlog.raw_can) == len(msgs) and not mlog.warnings


def test_trc_output_counts_the_remote_and_error_frames_it_cannot_store(tmp_path, caplog):
    """python-can's TRC writer has neither: the logger leaves them out of the .trc (no
    warning per frame) and says how many in its summary; the other files keep them."""
    t = 1000.0
    msgs = [
        can.Message(timestamp=t, arbitration_id=0x080, data=b"", is_extended_id=False),
        can.Message(
            timestamp=t + 0.1, arbitration_id=0x201, is_remote_frame=True, is_extended_id=False
        ),
        can.Message(timestamp=t + 0.2, arbitration_id=0x20000080, is_error_frame=True),
        can.Message(timestamp=t + 0.3, arbitration_id=0x701, data=b"\x05", is_extended_id=False),
    ]
    with caplog.at_level("WARNING"):
        s = write_all(tmp_path, msgs)
    assert not [r for r in caplog.records if r.name.startswith("can.")]
    assert s["trc_left_out"] == 2 and s["frames"] == 4
    assert [m.arbitration_id for m in read_frames(tmp_path / "bus.trc").frames.to_messages()] == [
        0x080,
        0x701,
    ]
    assert len(read_frames(tmp_path / "bus.log").frames) == 4
    lg = GatewayLogger([tmp_path / "only.mcap"])
    assert "trc_left_out" not in lg.close()


def test_mcap_decoded_signals_match_the_independent_figures(tmp_path):
    """The sample's README: accel RMS 1.9981 m/s^2, deflection RMS 10.7652 mm, i_q RMS 1.6004 A."""
    msgs = sample_messages()
    lg = GatewayLogger([tmp_path / "bus.mcap"])
    for m in msgs:
        lg.on_message(m)
    summary = lg.close()

    topics = read_mcap_tables(tmp_path / "bus.mcap").topics
    acc = topics["/rig/body"]["sprung_acceleration_m_s2"].to_numpy()
    dfl = topics["/rig/suspension"]["suspension_deflection_m"].to_numpy()
    iq = topics["/actuator/drive"]["iq_A"].to_numpy()
    rms = lambda x: float(np.sqrt(np.nanmean((x - np.nanmean(x)) ** 2)))  # noqa: E731
    assert len(acc) == 1000 == summary["sync_cycles"]
    assert rms(acc) == pytest.approx(1.9981, abs=1e-4)
    assert rms(dfl) * 1e3 == pytest.approx(10.7652, abs=1e-4)
    assert rms(iq) == pytest.approx(1.6004, abs=1e-4)
    assert float(np.nanmax(np.abs(iq))) == pytest.approx(2.355, abs=1e-3)
    # 1000 SYNC periods: SYNC, 3 TPDOs, RPDO1 each; 50 heartbeats of each node
    assert summary["per_id"]["0x080"] == 1000 and summary["per_id"]["0x701"] == 50


def test_rejects_counted_by_reason_and_bus_load(tmp_path):
    t = 1000.0
    frames = [
        can.Message(timestamp=t, arbitration_id=0x080, data=b"", is_extended_id=False),
        can.Message(
            timestamp=t + 0.1, arbitration_id=0x123, data=b"\x00" * 8, is_extended_id=False
        ),
        can.Message(
            timestamp=t + 0.2, arbitration_id=0x181, data=b"\x00" * 3, is_extended_id=False
        ),
        can.Message(timestamp=t + 0.3, arbitration_id=0x1ABCDE, data=b"\x00", is_extended_id=True),
        can.Message(
            timestamp=t + 0.4, arbitration_id=0x201, is_remote_frame=True, is_extended_id=False
        ),
        can.Message(timestamp=t + 0.5, arbitration_id=0x20000080, is_error_frame=True),
        can.Message(timestamp=t + 2.5, arbitration_id=0x080, data=b"", is_extended_id=False),
    ]
    lg = GatewayLogger([tmp_path / "x.mcap", tmp_path / "x.log"], bitrate=500_000)
    for m in frames:
        lg.on_message(m)
    s = lg.close()
    assert s["rejects"] == {
        "unknown_id": 1,
        "bad_length": 1,
        "error_frames": 1,
        "non_data": 1,
        "extended_id": 1,
        "duplicate_in_cycle": 0,
    }
    assert s["per_id"] == {"0x080": 2}
    # first 1-s window: SYNC 47 + 111 + 71 + 75 (29-bit id) + remote 47 bits, error frame excluded
    assert s["bus_load"]["max"] == pytest.approx((47 + 111 + 71 + 75 + 47) / 500_000)
    assert frame_bits(8) == 111 and frame_bits(0) == 47


def test_sync_time_base_puts_sync_k_at_k_periods(tmp_path):
    msgs = sample_messages(SMALL)
    lg = GatewayLogger([tmp_path / "s.mcap", tmp_path / "s.log"], time_base="sync", period_s=0.01)
    for m in msgs:
        lg.on_message(m)
    lg.close()
    back = list(read_frames(tmp_path / "s.log").frames.to_messages())
    syncs = [m.timestamp for m in back if m.arbitration_id == 0x080]
    first = msgs[[m.arbitration_id for m in msgs].index(0x080)].timestamp - msgs[0].timestamp
    assert syncs == pytest.approx([first + 0.01 * k for k in range(len(syncs))])
    assert all(b.timestamp >= a.timestamp for a, b in zip(back, back[1:]))


def test_a_remote_frame_on_the_sync_id_is_no_sync(tmp_path):
    """A SYNC is a data frame (CiA 301): an RTR on 0x080 neither starts a cycle nor moves the
    sync time base; the road-start logger counts it in no SYNC count either."""
    from can_bridge.logger import RoadStartLogger

    t = 1000.0
    msgs = []
    for k in range(3):
        msgs.append(can.Message(timestamp=t + 0.01 * k, arbitration_id=0x080, is_extended_id=False))
        msgs.append(
            can.Message(
                timestamp=t + 0.01 * k + 0.004,
                arbitration_id=0x080,
                is_remote_frame=True,
                is_extended_id=False,
            )
        )
    lg = GatewayLogger([tmp_path / "r.mcap", tmp_path / "r.log"], time_base="sync", period_s=0.01)
    for m in msgs:
        lg.on_message(m)
    s = lg.close()
    assert s["rejects"]["non_data"] == 3 and s["per_id"] == {"0x080": 3}
    back = list(read_frames(tmp_path / "r.log").frames.to_messages())
    syncs = [m.timestamp for m in back if not m.is_remote_frame]
    assert syncs == pytest.approx([0.0, 0.01, 0.02])
    road = RoadStartLogger(GatewayLogger([tmp_path / "m.log"]), GatewayLogger([tmp_path / "s.log"]))
    road.started = True
    for m in msgs:
        road.on_message(m)
    assert road.syncs == 3 and road.syncs_seen == 3
    road.close()


def test_a_remote_frame_keeps_its_flag_and_requested_length_in_every_format(tmp_path):
    def remote(dt: float, fid: int, dlc: int, extended: bool) -> can.Message:
        return can.Message(
            timestamp=1000.0 + dt,
            arbitration_id=fid,
            is_remote_frame=True,
            dlc=dlc,
            is_extended_id=extended,
        )

    msgs = [
        can.Message(timestamp=1000.0, arbitration_id=0x080, is_extended_id=False),
        remote(0.001, 0x181, 8, False),
        can.Message(timestamp=1000.002, arbitration_id=0x181, data=bytes(8), is_extended_id=False),
        remote(0.003, 0x1ABCDE, 3, True),
    ]
    outs = [tmp_path / f"r{s}" for s in (".mcap", ".log", ".asc", ".blf")]
    lg = GatewayLogger(outs)
    for m in msgs:
        lg.on_message(m)
    lg.close()
    raw = read_mcap_tables(outs[0]).raw_can
    assert raw["is_remote"].tolist() == [False, True, False, True]
    assert raw["dlc"].tolist() == [0, 8, 8, 3] and raw["is_extended"].tolist()[3]
    for p in outs[1:]:
        back = list(read_frames(p).frames.to_messages())
        assert [(m.is_remote_frame, m.dlc) for m in back] == [
            (False, 0),
            (True, 8),
            (False, 8),
            (True, 3),
        ], p


def test_bad_outputs_are_config_errors(tmp_path):
    from analysis.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown log format"):
        GatewayLogger([tmp_path / "x.csv"])
    with pytest.raises(ConfigError, match="does not exist"):
        GatewayLogger([tmp_path / "nodir" / "x.log"])
    with pytest.raises(ConfigError, match="needs the SYNC period"):
        GatewayLogger([tmp_path / "x.log"], time_base="sync")


# -- the real command in a fresh interpreter (pydrake blocked) -----------------------------------


def start_logger(tmp_path: Path, outs: list[Path]) -> tuple[subprocess.Popen, Path]:
    progress = tmp_path / "progress"
    return log_feeder.start(SAMPLE, outs, progress, f"feed-{os.getpid()}"), progress


def test_sigint_finalises_every_file_and_exits_0(tmp_path):
    outs = [tmp_path / f"g{s}" for s in (".mcap", ".blf", ".log", ".asc")]
    proc, progress = start_logger(tmp_path, outs)
    n, _ = log_feeder.wait_frames(progress, 1500, 30.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err.decode()[-2000:]
    no_pydrake.assert_none_attempted(err.decode())
    summary = json.loads(out)
    assert summary["frames"] >= n and summary["close_errors"] == []
    assert json.loads((tmp_path / "g.mcap.json").read_text())["frames"] == summary["frames"]

    mlog = read_mcap_tables(outs[0])
    assert mlog.warnings == [] and len(mlog.raw_can) == summary["frames"]
    for o in outs[1:]:
        parsed = read_frames(o)
        assert len(parsed.frames) == summary["frames"] and parsed.problems == [], o


def test_sigkill_leaves_files_readable_up_to_the_last_chunk(tmp_path, capsys):
    """Measures what a SIGKILL loses per format (seconds of bus time); the target is < 1 s."""
    outs = [tmp_path / f"k{s}" for s in (".mcap", ".blf", ".log")]
    proc, progress = start_logger(tmp_path, outs)
    log_feeder.wait_frames(progress, 2500, 30.0)
    proc.kill()
    proc.communicate(timeout=30)
    i_sent, ts_sent, _ = log_feeder.read_progress(progress)
    msgs = sample_messages()

    lost = {}
    mlog = read_mcap_tables(outs[0])
    assert len(mlog.raw_can) > 0
    last_mcap = float(mlog.raw_can["time_s"].max())  # seconds from the first frame
    lost[".mcap"] = (ts_sent - msgs[0].timestamp) - last_mcap
    for o in outs[1:]:
        parsed = read_frames(o)
        assert len(parsed.frames) > 0, o
        lost[o.suffix] = ts_sent - float(parsed.frames.timestamp.max())
    with capsys.disabled():
        print(
            f"\n  SIGKILL after {i_sent} frames: bus time lost per format [s]: "
            + ", ".join(f"{k} {v:.3f}" for k, v in lost.items())
        )
    for suffix, seconds in lost.items():
        assert seconds < 1.0, (suffix, seconds)
