"""MCAP writer/reader of can_bridge.logfiles: round trips, atomic writes, truncated and corrupt
files."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from mcap_read import read_mcap_tables

from analysis.errors import LogFormatError
from analysis.schema import BODY, DRIVE, SUSPENSION, TIME
from can_bridge.logfiles import ENCODINGS, RAW_CAN_TOPIC, McapLogWriter, topic_json_schema

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _signals(n: int, k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return np.arange(n) * 1e-3, rng.standard_normal((n, k)) * 10.0 ** rng.integers(-6, 4, size=k)


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_round_trip_is_bit_exact_for_every_topic_metadata_and_raw_can(tmp_path, encoding):
    path = tmp_path / "run.mcap"
    t, v = _signals(500, len(DRIVE.signals))
    with McapLogWriter(path, encoding=encoding) as w:
        w.add_topic(DRIVE)
        w.add_topic(BODY)
        w.write_block(DRIVE.name, t, v)
        w.write(
            BODY.name,
            0.25,
            {
                "sprung_position_m": 0.01,
                "sprung_velocity_m_s": -0.2,
                "sprung_acceleration_m_s2": 1.5,
            },
        )
        w.write(BODY.name, 0.5, [0.02, float("nan"), float("inf")])
        w.add_metadata("run", {"scheme": "passive", "duration_s": 0.5})
        w.write_raw_can(0.001, 0x181, bytes([1, 2, 3]), channel="vcan0")
        w.write_raw_can(0.002, 0x1ABCDEF, b"", is_extended=True, is_error=False)
    assert not (tmp_path / "run.mcap.partial").exists()
    log = read_mcap_tables(path)
    assert log.warnings == [] and log.complete and log.profile == ""  # the standard profile
    drive = log.topics[DRIVE.name]
    assert list(drive.columns) == [TIME, *DRIVE.signal_names]
    # protobuf doubles are the bits; repr() of a float is its shortest round-trip form: JSON
    # loses no bits either.
    np.testing.assert_array_equal(drive[TIME].to_numpy(), t)
    np.testing.assert_array_equal(drive[list(DRIVE.signal_names)].to_numpy(), v)
    body = log.topics[BODY.name]
    assert body[TIME].tolist() == [0.25, 0.5]
    assert body["sprung_acceleration_m_s2"].iloc[0] == 1.5
    # NaN/inf: a missing sample, read back as NaN (left out of a JSON message, NaN in protobuf).
    assert np.isnan(body["sprung_velocity_m_s"].iloc[1])
    assert np.isnan(body["sprung_acceleration_m_s2"].iloc[1])
    assert log.metadata == {"run": {"scheme": "passive", "duration_s": "0.5"}}
    raw = log.raw_can
    assert raw["arbitration_id"].tolist() == [0x181, 0x1ABCDEF]
    assert raw["data"].tolist() == [b"\x01\x02\x03", b""]
    assert raw["dlc"].tolist() == [3, 0]
    assert raw["is_extended"].tolist() == [False, True]
    assert raw["channel"].tolist() == ["vcan0", "can0"]
    assert log.message_count == 500 + 2 + 2


def test_channel_with_a_subset_of_signals_and_its_schema(tmp_path):
    path = tmp_path / "sub.mcap"
    with McapLogWriter(path) as w:
        w.add_topic(DRIVE, signals=["hss_speed_rad_s", "iq_A"])
        assert w.signals_of(DRIVE.name) == ("hss_speed_rad_s", "iq_A")
        w.write(DRIVE.name, 1.0, [2.0, 3.0])
        with pytest.raises(ValueError):
            w.write(DRIVE.name, 1.0, [2.0])
        with pytest.raises(ValueError):
            w.write("/not/registered", 1.0, [2.0])
    df = read_mcap_tables(path).topics[DRIVE.name]
    assert list(df.columns) == [TIME, "hss_speed_rad_s", "iq_A"]
    schema = topic_json_schema(DRIVE, ["iq_A"])
    assert schema["type"] == "object" and set(schema["properties"]) == {TIME, "iq_A"}
    assert "[A]" in schema["properties"]["iq_A"]["description"]


def test_timestamps_are_integer_nanoseconds(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "ns.mcap"
    with McapLogWriter(path) as w:
        w.add_topic(SUSPENSION)
        w.write_block(SUSPENSION.name, [0.0, 1.5e-3, 2.0], np.zeros((3, len(SUSPENSION.signals))))
    with open(path, "rb") as f:
        stamps = [(m.log_time, m.publish_time) for _s, _c, m in make_reader(f).iter_messages()]
    assert stamps == [(0, 0), (1_500_000, 1_500_000), (2_000_000_000, 2_000_000_000)]


def test_atomic_writer_leaves_nothing_when_the_run_fails(tmp_path):
    path = tmp_path / "fail.mcap"
    with pytest.raises(RuntimeError):
        with McapLogWriter(path) as w:
            w.add_topic(BODY)
            w.write(BODY.name, 0.0, [0.0, 0.0, 0.0])
            assert (tmp_path / "fail.mcap.partial").exists() and not path.exists()
            raise RuntimeError("simulated crash")
    assert not path.exists() and not (tmp_path / "fail.mcap.partial").exists()


def test_in_place_writer_is_readable_after_sigkill_up_to_the_last_chunk(tmp_path):
    path = tmp_path / "live.mcap"
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {REPO!r})
        from can_bridge.logfiles import McapLogWriter
        from analysis.schema import BODY
        w = McapLogWriter({str(path)!r}, atomic=False, chunk_size=2048)
        w.add_topic(BODY)
        w.add_metadata("run", {{"source": "logger"}})
        for i in range(3000):
            w.write(BODY.name, i * 1e-3, [i, 0.0, 0.0])
        w.flush()
        print("ready", flush=True)
        time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    log = read_mcap_tables(path)
    assert not log.complete and any("truncated" in w for w in log.warnings)
    body = log.topics[BODY.name]
    # flush() finished the open chunk before the kill: every sample survived.
    assert body["sprung_position_m"].tolist() == list(map(float, range(3000)))
    assert log.metadata == {"run": {"source": "logger"}}


def _chunky_file(tmp_path, n=1500):
    path = tmp_path / "chunky.mcap"
    t, v = _signals(n, len(BODY.signals), seed=3)
    with McapLogWriter(path, chunk_size=4096) as w:
        w.add_topic(BODY)
        w.add_metadata("run", {"scheme": "passive"})
        w.write_block(BODY.name, t, v)
    return path, t, v


def test_a_file_cut_short_anywhere_keeps_its_complete_chunks(tmp_path):
    path, t, v = _chunky_file(tmp_path)
    data = path.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    rng = np.random.default_rng(7)
    offsets = sorted(set([0, 1, 8, 9, 20, 100] + rng.integers(0, len(data), 60).tolist()))
    kept_any = 0
    for cut in offsets:
        cut_path.write_bytes(data[:cut])
        try:
            log = read_mcap_tables(cut_path)
        except LogFormatError as exc:
            assert str(exc)  # one clear line
            continue
        assert log.warnings and not log.complete
        assert "truncated" in log.warnings[0] and f"of {cut}" in log.warnings[0]
        if BODY.name in log.topics:
            df = log.topics[BODY.name]
            k = len(df)
            assert 0 < k <= len(t)
            # the good part is an exact prefix of what was written
            np.testing.assert_array_equal(df[TIME].to_numpy(), t[:k])
            np.testing.assert_array_equal(df[list(BODY.signal_names)].to_numpy(), v[:k])
            assert f"t={t[k - 1]:.6f}" in log.warnings[0]
            kept_any += 1
    assert kept_any > 10
    # a cut at the very end loses nothing
    assert read_mcap_tables(path).complete


def test_corrupt_bytes_give_log_format_error_or_warnings_never_a_crash(tmp_path):
    path, t, v = _chunky_file(tmp_path)
    data = bytearray(path.read_bytes())
    bad_path = tmp_path / "bad.mcap"
    rng = np.random.default_rng(11)
    skipped_chunk = 0
    for pos in rng.integers(8, len(data) - 8, 80).tolist():
        damaged = bytearray(data)
        damaged[pos] ^= 0xFF
        bad_path.write_bytes(bytes(damaged))
        try:
            log = read_mcap_tables(bad_path)
        except LogFormatError:
            continue
        if BODY.name in log.topics:
            df = log.topics[BODY.name]
            # whatever survived is data that was written (checked by time -> value)
            idx = np.searchsorted(t, df[TIME].to_numpy())
            ok = (idx < len(t)) & (t[np.minimum(idx, len(t) - 1)] == df[TIME].to_numpy())
            if ok.all():
                np.testing.assert_array_equal(df[list(BODY.signal_names)].to_numpy(), v[idx])
            else:
                assert log.warnings
        if any("corrupt chunk skipped" in w for w in log.warnings):
            skipped_chunk += 1
    assert skipped_chunk > 0


def test_not_an_mcap_file_is_one_clear_error(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_text("(1797000000.000000) vcan0 080#\n")
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        read_mcap_tables(p)
    p.write_bytes(b"")
    with pytest.raises(LogFormatError):
        read_mcap_tables(p)


def test_the_log_formats_write_and_read_mcap_without_pandas(tmp_path):
    """The gateway's layer (can_bridge.logfiles) writes and reads MCAP with numpy only."""
    code = textwrap.dedent(f"""
        import sys
        import numpy as np
        from analysis.schema import BODY
        from can_bridge.logfiles import McapLogWriter, read_mcap
        with McapLogWriter({str(tmp_path / "x.mcap")!r}) as w:
            w.add_topic(BODY)
            w.write_block(BODY.name, np.arange(5.0), np.ones((5, len(BODY.signals))))
        cols = read_mcap({str(tmp_path / "x.mcap")!r}).topics[BODY.name]
        assert cols["time_s"].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0], cols
        assert "pandas" not in sys.modules and "matplotlib" not in sys.modules, sorted(sys.modules)
    """)
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_bulk_block_writes_are_a_valid_indexed_mcap_for_the_mcap_library(tmp_path, encoding):
    """write_block's bulk path keeps chunks, message indexes and statistics right."""
    from mcap.reader import make_reader

    path = tmp_path / "bulk.mcap"
    t, v = _signals(3000, len(BODY.signals), seed=5)
    with McapLogWriter(path, chunk_size=8192, encoding=encoding) as w:
        w.add_topic(BODY)
        w.add_topic(DRIVE, ["iq_A"])
        w.write(DRIVE.name, 0.0, [1.0])  # per-message path, then bulk, interleaved
        w.write_block(BODY.name, t[:1000], v[:1000])
        w.write_block(DRIVE.name, t[1:2000], np.arange(1.0, 2000.0))
        w.write_block(BODY.name, t[1000:], v[1000:])
        w.write_raw_can_block(
            t[:50], np.full(50, 0x182), np.zeros((50, 8), np.uint8), np.full(50, 7)
        )
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 3000 + 2000 + 50
        assert summary.statistics.message_start_time == 0
        assert summary.statistics.message_end_time == round(t[-1] * 1e9)
        assert len(summary.chunk_indexes) > 10
        by_topic: dict[str, list[int]] = {}
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            by_topic.setdefault(channel.topic, []).append(message.log_time)
    assert len(by_topic[BODY.name]) == 3000 and len(by_topic[DRIVE.name]) == 2000
    assert by_topic[BODY.name] == sorted(by_topic[BODY.name])
    with open(path, "rb") as f:  # time-range queries go through the chunk and message indexes
        window = [
            m.log_time
            for _s, _c, m in make_reader(f).iter_messages(
                topics=[BODY.name],
                starting_at=round(t[500] * 1e9),
                ending_before=round(t[700] * 1e9),
            )
        ]
    assert window == [round(x * 1e9) for x in t[500:700]]
    log = read_mcap_tables(path)
    np.testing.assert_array_equal(log.topics[BODY.name][list(BODY.signal_names)].to_numpy(), v)
    assert log.topics[DRIVE.name]["iq_A"].tolist() == [1.0] + np.arange(1.0, 2000.0).tolist()
    assert len(log.raw_can) == 50 and set(log.raw_can["dlc"]) == {7}


def test_raw_can_can_be_counted_without_decoding(tmp_path):
    path = tmp_path / "conv.mcap"
    with McapLogWriter(path) as w:
        w.add_topic(BODY, ["sprung_acceleration_m_s2"])
        w.write(BODY.name, 5.0, [1.0])
        w.write_raw_can_block([4.5, 4.6, 4.7], [0x181] * 3, np.zeros((3, 8), np.uint8), [8, 8, 8])
    full = read_mcap_tables(path)
    lean = read_mcap_tables(path, include_raw_can=False)
    assert len(full.raw_can) == 3 and full.raw_can_count == 3
    assert lean.raw_can is None and lean.raw_can_count == 3
    assert lean.raw_can_start_time_s == pytest.approx(4.5)
    assert lean.topics[BODY.name].equals(full.topics[BODY.name])


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_vectorized_chunk_path_equals_the_record_loop(tmp_path, monkeypatch, encoding):
    import can_bridge.logfiles.mcap_reader as mio

    path = tmp_path / "mixed.mcap"
    rng = np.random.default_rng(2)
    with McapLogWriter(path, chunk_size=4096, encoding=encoding) as w:
        w.add_topic(BODY)
        w.add_topic(DRIVE, ["iq_A", "hss_speed_rad_s"])
        w.add_topic(SUSPENSION, ["suspension_deflection_m"])
        for i in range(600):  # three channels interleaved inside every chunk
            w.write(BODY.name, i * 1e-3, rng.standard_normal(3).tolist())
            if i % 2:
                w.write(DRIVE.name, i * 1e-3, [float("nan"), i * 0.5])
            if i % 3 == 0:
                w.write(SUSPENSION.name, i * 1e-3, [i * 1e-5])
        w.write_raw_can(0.3, 0x182, b"\x01\x02")
    calls = []
    vector_chunk = mio._vector_chunk
    monkeypatch.setattr(
        mio, "_vector_chunk", lambda *a: calls.append(vector_chunk(*a)) or calls[-1]
    )
    fast = read_mcap_tables(path)
    assert len(calls) > 5 and all(c is not None for c in calls)  # every chunk took the fast path
    monkeypatch.setattr(mio, "_vector_chunk", lambda *a: None)
    slow = read_mcap_tables(path)
    assert set(fast.topics) == set(slow.topics) == {BODY.name, DRIVE.name, SUSPENSION.name}
    for name in fast.topics:
        assert fast.topics[name].equals(slow.topics[name]), name
    assert len(fast.topics[DRIVE.name]) == 300 and fast.topics[DRIVE.name]["iq_A"].isna().all()
    assert fast.raw_can["data"].tolist() == slow.raw_can["data"].tolist() == [b"\x01\x02"]


def test_foreign_json_mcap_with_newlines_and_key_order_changes(tmp_path):
    """A JSON MCAP from another writer: pretty-printed payloads, keys in varying order."""
    import json as _json

    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=512)
        w.start(profile="", library="other")
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/rig/body", "json", sid)
        for i in range(200):
            msg = {"sprung_acceleration_m_s2": i * 0.25, "time_s": i * 0.01}
            if i % 2:
                msg = dict(reversed(list(msg.items())))
            # '{"' first with a newline inside (the vectorized path), or fully pretty-printed
            # (the record loop), and compact
            text = (
                _json.dumps(msg, indent=2)
                if i % 50 == 0
                else _json.dumps(msg).replace(", ", ",\n ")
                if i % 3 == 0
                else _json.dumps(msg)
            )
            w.add_message(cid, i * 10_000_000, text.encode(), i * 10_000_000)
        w.finish()
    df = read_mcap_tables(path).topics["/rig/body"]
    assert df[TIME].tolist() == pytest.approx([i * 0.01 for i in range(200)])
    assert df["sprung_acceleration_m_s2"].tolist() == [i * 0.25 for i in range(200)]


def test_schema_signals_on_another_tool_s_channel_are_read_from_it(tmp_path):
    """A foreign MCAP with the schema's signal names on one channel of its own ("/rig/state"):
    the schema topics the file lacks are made from it, one warning each, and the metrics and
    the replay's inputs see the signals; a schema topic the file has is left alone."""
    import json as _json

    from mcap.writer import Writer

    from can_bridge.logfiles import load_log

    t = np.arange(3000) * 1e-3
    acc = 2.0 * np.sin(2 * np.pi * 2 * t)
    road = 0.01375 * np.sin(2 * np.pi * 2 * t)
    path = tmp_path / "state.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="other")
        sid = w.register_schema("state", "jsonschema", b"{}")
        cid = w.register_channel("/rig/state", "json", sid)
        bid = w.register_channel("/rig/body", "json", sid)
        for i in range(t.size):
            ns = int(round(t[i] * 1e9))
            msg = {
                "time_s": t[i],
                "sprung_acceleration_m_s2": 9.0,
                "road_position_m": road[i],
                "suspension_deflection_m": 0.5 * road[i],
            }
            w.add_message(cid, ns, _json.dumps(msg).encode(), ns)
            body = {"time_s": t[i], "sprung_acceleration_m_s2": acc[i]}
            w.add_message(bid, ns, _json.dumps(body).encode(), ns)
        w.finish()
    loaded = load_log(path)
    assert loaded.topics["/rig/road"]["road_position_m"].to_numpy() == pytest.approx(road)
    assert loaded.topics["/rig/suspension"]["suspension_deflection_m"].to_numpy() == (
        pytest.approx(0.5 * road)
    )
    # /rig/body is in the file: its own acceleration, not the state channel's 9.0
    assert loaded.topics["/rig/body"]["sprung_acceleration_m_s2"].to_numpy() == pytest.approx(acc)
    moved = [w for w in loaded.warnings if "read from channel /rig/state" in w]
    assert len(moved) == 2 and any("on /rig/road" in w for w in moved), loaded.warnings


def test_json_non_finite_values_are_left_out_of_the_message_and_read_back_as_nan(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "nan.mcap"
    nan, inf = float("nan"), float("inf")
    v = np.array([[1.0, nan, 2.0], [nan, nan, 3.0], [4.0, 5.0, -inf], [6.0, nan, 7.0]])
    with McapLogWriter(path, encoding="json") as w:
        w.add_topic(BODY)
        w.add_topic(DRIVE, ["iq_A", "hss_speed_rad_s"])
        w.write_block(BODY.name, [0.0, 0.1, 0.2, 0.3], v)
        w.write(DRIVE.name, 0.15, [nan, 1.25])
        w.write(DRIVE.name, 0.25, {"iq_A": inf, "hss_speed_rad_s": 2.5})
    with open(path, "rb") as f:
        payloads = [
            (c.topic, m.data) for _s, c, m in make_reader(f).iter_messages(log_time_order=False)
        ]
    assert payloads == [
        (BODY.name, b'{"time_s":0.0,"sprung_position_m":1.0,"sprung_acceleration_m_s2":2.0}'),
        (BODY.name, b'{"time_s":0.1,"sprung_acceleration_m_s2":3.0}'),
        (DRIVE.name, b'{"time_s":0.15,"hss_speed_rad_s":1.25}'),
        (BODY.name, b'{"time_s":0.2,"sprung_position_m":4.0,"sprung_velocity_m_s":5.0}'),
        (DRIVE.name, b'{"time_s":0.25,"hss_speed_rad_s":2.5}'),
        (BODY.name, b'{"time_s":0.3,"sprung_position_m":6.0,"sprung_acceleration_m_s2":7.0}'),
    ]
    log = read_mcap_tables(path)
    body = log.topics[BODY.name]
    assert list(body.columns) == [TIME, *BODY.signal_names]
    np.testing.assert_array_equal(
        body[list(BODY.signal_names)].to_numpy(), np.where(np.isfinite(v), v, np.nan)
    )
    drive = log.topics[DRIVE.name]
    # iq_A is in no message at all: still a column (from the schema), in the channel's order
    assert list(drive.columns) == [TIME, "iq_A", "hss_speed_rad_s"]
    assert drive["iq_A"].isna().all() and drive["hss_speed_rad_s"].tolist() == [1.25, 2.5]


def test_files_of_the_previous_writer_read_the_same():
    """tests/files/mcap_v1_nulls.mcap: written by the writer before this one ("type":
    ["number", "null"] schemas, null for non-finite values, profile "pals", a channel at a time)."""
    log = read_mcap_tables(os.path.join(REPO, "tests", "files", "mcap_v1_nulls.mcap"))
    assert log.warnings == [] and log.complete and log.profile == "pals"
    nan = float("nan")
    body = log.topics[BODY.name]
    assert list(body.columns) == [TIME, *BODY.signal_names]
    assert body[TIME].tolist() == [0.0, 0.001, 0.002, 0.003]
    np.testing.assert_array_equal(
        body[list(BODY.signal_names)].to_numpy(),
        np.array([[0.0, 1.0, nan], [0.5, nan, -2.0], [0.25, 0.125, nan], [-1.5, nan, 3.0]]),
    )
    drive = log.topics[DRIVE.name]
    assert list(drive.columns) == [TIME, "hss_speed_rad_s", "iq_A"]
    np.testing.assert_array_equal(
        drive.to_numpy(), np.array([[0.0015, 10.0, nan], [0.0025, nan, nan], [0.0035, 12.5, -0.75]])
    )
    assert log.raw_can["arbitration_id"].tolist() == [0x181, 0x80]
    assert log.raw_can["data"].tolist() == [b"\x01\x02\x03", b""]
    assert log.metadata == {"pals_simulate": {"scheme": "passive", "road": "bump"}}


def test_messages_are_merged_in_log_time_order_across_channels_and_writes(tmp_path):
    """Blocks of different channels over the same time span, single writes in between and a
    flush that holds back what is not yet due: the file is in log-time order (as ``mcap
    doctor`` checks it) and reads back whole, with the mcap library and with ours."""
    from mcap.reader import make_reader

    path = tmp_path / "merge.mcap"
    tb, vb = _signals(2500, len(BODY.signals), seed=8)  # 1 kHz
    tr = np.arange(0, 2.5, 2.5e-3) + 1e-4  # 400 Hz, in between
    with McapLogWriter(path, chunk_size=4096) as w:
        w.add_topic(BODY)
        w.add_topic(DRIVE, ["iq_A"])
        w.write_block(BODY.name, tb[:1500], vb[:1500])
        w.write_block(DRIVE.name, tr, tr * 10.0)
        for i in range(0, 2500, 100):
            w.write_raw_can(tb[i] + 5e-4, 0x181, bytes([i % 256]))
        w.flush(before_s=1.0)  # what is logged from 1 s on stays held
        w.write_block(BODY.name, tb[1500:], vb[1500:])
        w.write_raw_can_block(
            tb[1000:1010] + 2e-4, np.full(10, 0x182), np.zeros((10, 8), np.uint8), np.full(10, 2)
        )
    with open(path, "rb") as f:
        reader = make_reader(f)
        stamps = [(c.topic, m.log_time) for _s, c, m in reader.iter_messages(log_time_order=False)]
    times = np.array([t for _c, t in stamps])
    assert len(times) == 2500 + tr.size + 25 + 10
    assert np.all(np.diff(times) >= 0)
    log = read_mcap_tables(path)
    np.testing.assert_array_equal(log.topics[BODY.name][TIME].to_numpy(), tb)
    np.testing.assert_array_equal(log.topics[BODY.name][list(BODY.signal_names)].to_numpy(), vb)
    np.testing.assert_array_equal(log.topics[DRIVE.name]["iq_A"].to_numpy(), tr * 10.0)
    assert len(log.raw_can) == 35 and log.raw_can["time_s"].is_monotonic_increasing


def test_held_messages_go_to_the_file_chunk_by_chunk_on_write_held(tmp_path):
    """The logger's path: what is held is merged into chunks at each batch, a full chunk goes
    to the file at once (what a crash or a full disk leaves readable), not at the next flush."""
    path = tmp_path / "live.mcap"
    t, v = _signals(2000, len(BODY.signals), seed=4)
    w = McapLogWriter(path, atomic=False, chunk_size=4096, flush_interval_s=float("inf"))
    w.add_topic(BODY)
    w.write_block(BODY.name, t, v)
    assert os.path.getsize(path) < 200  # held: the header only
    w.write_held(before_s=1.0)  # t[:1000]
    live = read_mcap_tables(path)  # no footer yet: the finished chunks
    df = live.topics[BODY.name]
    assert not live.complete and 500 < len(df) < 1000
    np.testing.assert_array_equal(df[TIME].to_numpy(), t[: len(df)])
    w.close()
    np.testing.assert_array_equal(read_mcap_tables(path).topics[BODY.name][TIME].to_numpy(), t)


def _mixed_writes(w: McapLogWriter) -> dict:
    """The same content for any encoding: blocks, single samples, non-finite values, a signal
    subset, raw frames (data, remote, extended, error, another channel name). Returns what was
    written, by topic."""
    nan, inf = float("nan"), float("inf")
    w.add_topic(BODY)
    w.add_topic(DRIVE, ["iq_A", "hss_speed_rad_s"])
    t, v = _signals(40, 3, seed=3)
    v[5, 1], v[7, 0], v[9, 2] = nan, inf, -inf
    w.write_block(BODY.name, t, v)
    w.write(DRIVE.name, 0.0105, [nan, 1.25])
    w.write(DRIVE.name, 0.0205, {"iq_A": -3.5, "hss_speed_rad_s": inf})
    w.write_raw_can(0.001, 0x181, bytes([1, 2, 3]), channel="vcan0")
    w.write_raw_can(0.002, 0x1ABCDEF, b"", is_extended=True, is_remote=True, dlc=4)
    w.write_raw_can(0.003, 0, b"", is_error=True)
    w.write_raw_can_block(
        t[:6] + 2e-4,
        np.array([0x80, 0x181, 0x201, 0x7FF, 0x1FFFFFFF, 5]),
        np.arange(48, dtype=np.uint8).reshape(6, 8),
        np.array([0, 1, 8, 2, 8, 3]),
        is_extended=np.array([0, 0, 0, 0, 1, 0], bool),
        is_remote=np.array([0, 0, 0, 0, 0, 1], bool),
        channel="can1",
    )
    w.add_metadata("run", {"scheme": "passive"})
    return {BODY.name: (t, v), DRIVE.name: ([0.0105, 0.0205], [[nan, 1.25], [-3.5, inf]])}


def test_both_encodings_read_back_identically(tmp_path):
    logs = {}
    for encoding in ENCODINGS:
        with McapLogWriter(tmp_path / f"{encoding}.mcap", encoding=encoding, chunk_size=512) as w:
            written = _mixed_writes(w)
        logs[encoding] = read_mcap_tables(tmp_path / f"{encoding}.mcap")
    pb, js = logs["protobuf"], logs["json"]
    assert pb.warnings == js.warnings == []
    assert pb.message_count == js.message_count == 40 + 2 + 3 + 6
    assert set(pb.topics) == set(js.topics) == {BODY.name, DRIVE.name}
    for name in pb.topics:
        assert pb.topics[name].equals(js.topics[name]), name
    t, v = written[BODY.name]
    np.testing.assert_array_equal(
        pb.topics[BODY.name][list(BODY.signal_names)].to_numpy(),
        np.where(np.isfinite(v), v, np.nan),
    )  # inf: missing, as in JSON
    assert pb.raw_can.equals(js.raw_can)
    # in log-time order: the block's frames 0.2 ms after each ms, the single ones on it
    assert pb.raw_can["data"].tolist() == [
        b"",
        b"\x01\x02\x03",
        bytes([8]),
        b"",
        bytes(range(16, 24)),
        b"",
        bytes([24, 25]),
        bytes(range(32, 40)),
        b"",
    ]
    assert pb.raw_can["dlc"].tolist() == [0, 3, 1, 4, 8, 0, 2, 8, 3]
    assert pb.raw_can["channel"].tolist() == (
        ["can1", "vcan0", "can1", "can0", "can1", "can0"] + ["can1"] * 3
    )
    assert pb.metadata == js.metadata == {"run": {"scheme": "passive"}}


def test_protobuf_messages_are_what_the_protobuf_library_decodes(tmp_path):
    """Every message decoded independently (mcap-protobuf-support, google.protobuf): the values
    written, NaN for non-finite ones; sizes as the wire format gives them: a tag byte and 8
    bytes per double; a frame 22 bytes of fixed fields, then channel and data (tag, length,
    bytes)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path = tmp_path / "pb.mcap"
    with McapLogWriter(path, chunk_size=1024) as w:
        written = _mixed_writes(w)
    got: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert (schema.encoding, channel.message_encoding) == ("protobuf", "protobuf")
            got.setdefault(channel.topic, []).append((message, decoded))
    t, v = written[BODY.name]
    body = got[BODY.name]
    assert all(len(m.data) == 4 * 9 for m, _d in body)
    assert [m.log_time for m, _d in body] == [round(x * 1e9) for x in t]
    np.testing.assert_array_equal([d.time_s for _m, d in body], t)
    np.testing.assert_array_equal(
        [[getattr(d, n) for n in BODY.signal_names] for _m, d in body],
        np.where(np.isfinite(v), v, np.nan),
    )
    drive = got[DRIVE.name]
    assert all(len(m.data) == 3 * 9 for m, _d in drive)
    assert [d.ListFields()[0][1] for _m, d in drive] == [0.0105, 0.0205]
    np.testing.assert_array_equal(
        [[d.iq_A, d.hss_speed_rad_s] for _m, d in drive], [[np.nan, 1.25], [-3.5, np.nan]]
    )
    raw = got[RAW_CAN_TOPIC]
    frames = [
        (d.arbitration_id, d.dlc, d.data, d.is_extended, d.is_error, d.is_remote, d.channel)
        for _m, d in raw
    ]
    assert frames == [
        (0x80, 0, b"", False, False, False, "can1"),
        (0x181, 3, b"\x01\x02\x03", False, False, False, "vcan0"),
        (0x181, 1, bytes([8]), False, False, False, "can1"),
        (0x1ABCDEF, 4, b"", True, False, True, "can0"),
        (0x201, 8, bytes(range(16, 24)), False, False, False, "can1"),
        (0, 0, b"", False, True, False, "can0"),
        (0x7FF, 2, bytes([24, 25]), False, False, False, "can1"),
        (0x1FFFFFFF, 8, bytes(range(32, 40)), True, False, False, "can1"),
        (5, 3, b"", False, False, True, "can1"),
    ]
    np.testing.assert_array_equal(
        [d.time_s for _m, d in raw], np.sort(np.r_[t[:6] + 2e-4, [1e-3, 2e-3, 3e-3]])
    )
    assert [len(m.data) for m, _d in raw[:2]] == [22 + (2 + 4) + (2 + 0), 22 + (2 + 5) + (2 + 3)]


def test_a_protobuf_mcap_of_another_writer_reads_field_by_field(tmp_path):
    """proto3 as the protobuf library writes it: zero values left out, fields in any order; a
    channel whose schema lacks its message type is skipped with a warning."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.writer import Writer

    from can_bridge.logfiles import topic_protobuf_schema

    name, data = topic_protobuf_schema(BODY)
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(file)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    path = tmp_path / "foreign.mcap"
    rows = [(0.0, 0.0, 1.5, 0.0), (0.001, -2.0, 0.0, 3.25), (0.002, 0.5, 0.25, 0.125)]
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=64)
        w.start()
        sid = w.register_schema(name, "protobuf", data)
        cid = w.register_channel(BODY.name, "protobuf", sid)
        bad = w.register_channel(
            DRIVE.name, "protobuf", w.register_schema("pals.Nothing", "protobuf", data)
        )
        for i, (t, *vals) in enumerate(rows):
            msg = cls(time_s=t, **dict(zip(BODY.signal_names, vals)))
            w.add_message(cid, round(t * 1e9), msg.SerializeToString(), round(t * 1e9), sequence=i)
            w.add_message(bad, round(t * 1e9), b"\x09" + bytes(8), round(t * 1e9))
        w.finish()
    assert len(cls(time_s=0.0, sprung_velocity_m_s=1.5).SerializeToString()) == 9  # zeros omitted
    log = read_mcap_tables(path)
    np.testing.assert_array_equal(log.topics[BODY.name].to_numpy(), np.array(rows))
    assert list(log.topics[BODY.name].columns) == [TIME, *BODY.signal_names]
    assert DRIVE.name not in log.topics
    assert any("protobuf without a readable schema" in x for x in log.warnings)


def test_an_unknown_message_encoding_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="unknown message encoding 'cbor'"):
        McapLogWriter(tmp_path / "x.mcap", encoding="cbor")
    assert not list(tmp_path.iterdir())


def test_garbage_protobuf_schemas_and_messages_are_warnings_not_crashes(tmp_path):
    from mcap.writer import Writer

    from can_bridge.logfiles import topic_protobuf_schema

    name, data = topic_protobuf_schema(BODY)
    path = tmp_path / "garbage.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        good = w.register_channel(BODY.name, "protobuf", w.register_schema(name, "protobuf", data))
        junk = w.register_channel(
            DRIVE.name, "protobuf", w.register_schema("pals.X", "protobuf", b"\xff\xff\x0a")
        )
        for i in range(4):
            ok = b"".join(bytes([8 * k + 9]) + np.float64(i + k).tobytes() for k in range(4))
            # message 2: cut inside a double
            w.add_message(good, i, ok if i != 2 else b"\x09\x00\x00", i)
            w.add_message(junk, i, b"\xff" * 7, i)
        w.finish()
    log = read_mcap_tables(path)
    assert log.topics[BODY.name][TIME].tolist() == [0.0, 1.0, 3.0]
    assert log.topics[BODY.name]["sprung_acceleration_m_s2"].tolist() == [3.0, 4.0, 6.0]
    assert any("1 undecodable protobuf messages on /rig/body" in x for x in log.warnings)
    assert any(
        f"channel {DRIVE.name}: protobuf without a readable schema" in x for x in log.warnings
    )


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_the_message_indexes_frame_the_chunks_and_a_wrong_one_is_only_a_hint(
    tmp_path, monkeypatch, encoding
):
    import can_bridge.logfiles.mcap_reader as mio

    path = tmp_path / "two.mcap"
    t, v = _signals(1200, len(BODY.signals), seed=4)
    with McapLogWriter(path, chunk_size=4096, encoding=encoding) as w:
        w.add_topic(BODY)
        w.add_topic(DRIVE, ["iq_A"])
        w.write_block(BODY.name, t, v)
        w.write_block(DRIVE.name, t[::3] + 1e-4, v[::3, :1])
    given = []
    indexed = mio._indexed_offsets
    monkeypatch.setattr(mio, "_indexed_offsets", lambda *a: given.append(indexed(*a)) or given[-1])
    ref = read_mcap_tables(path)
    assert len(given) > 10 and all(g is not None and g.size for g in given)  # every chunk has them
    for hint in (lambda *a: None, lambda *a: indexed(*a) + 1, lambda *a: indexed(*a)[::2]):
        monkeypatch.setattr(mio, "_indexed_offsets", hint)  # none, off by one byte, half of them
        log = read_mcap_tables(path)
        assert log.warnings == [] and log.message_count == ref.message_count == 1200 + 400
        for name in (BODY.name, DRIVE.name):
            assert log.topics[name].equals(ref.topics[name])
    np.testing.assert_array_equal(ref.topics[BODY.name][list(BODY.signal_names)].to_numpy(), v)


@pytest.mark.parametrize("hint", ["none", "half", "double", "foreign"])
def test_the_statistics_are_only_a_hint_for_the_reader(tmp_path, monkeypatch, hint):
    """The reader preallocates a channel's columns from the summary's message counts and copies
    each chunk into them; counts missing, too small, too large or of other channels give the
    same tables as the counts the file has."""
    import can_bridge.logfiles.mcap_reader as mio

    path = tmp_path / "s.mcap"
    t, v = _signals(3000, len(BODY.signals), seed=5)
    with McapLogWriter(path, chunk_size=4096) as w:
        w.add_topic(BODY)
        w.add_topic(DRIVE, ["iq_A"])
        w.write_block(BODY.name, t, v)
        w.write_block(DRIVE.name, t, v[:, :1])  # the same instants: channels take turns
    calls = []
    strided = mio._Channel.add_strided
    monkeypatch.setattr(mio._Channel, "add_strided", lambda *a: calls.append(1) or strided(*a))
    ref = read_mcap_tables(path)
    assert len(calls) > 10  # the chunks' columns were copied straight out
    real = mio._statistics_counts
    assert sorted(real(memoryview(path.read_bytes()), path.stat().st_size).values()) == [3000, 3000]
    change = {
        "none": lambda c: {},
        "half": lambda c: {k: n // 2 for k, n in c.items()},
        "double": lambda c: {k: 2 * n for k, n in c.items()},
        "foreign": lambda c: {k + 7: n for k, n in c.items()},
    }[hint]
    monkeypatch.setattr(mio, "_statistics_counts", lambda *a: change(real(*a)))
    log = read_mcap_tables(path)
    assert log.warnings == [] and log.message_count == 6000
    for name in (BODY.name, DRIVE.name):
        assert log.topics[name].equals(ref.topics[name]), name
    np.testing.assert_array_equal(log.topics[BODY.name][list(BODY.signal_names)].to_numpy(), v)


def test_raw_frames_are_compressed_for_their_size_and_samples_for_speed(tmp_path, monkeypatch):
    """Raw CAN chunks keep zstd level 1 (a fast negative level makes them ~20 % larger, larger
    than the JSON file); a file of samples only takes the fast level: on these random samples
    15 % larger than at level 1 (simulation runs: 3-6 %, docs/mcap.md), bounded here at 20 %."""
    import can_bridge.logfiles.mcap_writer as mw

    rng = np.random.default_rng(0)
    n = 60_000
    t = np.arange(n) * 2e-4
    ids = rng.choice([0x80, 0x181, 0x281, 0x201, 0x701], n)
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    dlc = rng.integers(0, 9, n)
    size = {}
    for enc in ENCODINGS:
        path = tmp_path / f"raw-{enc}.mcap"
        with McapLogWriter(path, encoding=enc) as w:
            w.write_raw_can_block(t, ids, data, dlc)
        size[enc] = path.stat().st_size
    assert size["protobuf"] < size["json"]

    tb, v = _signals(40_000, len(BODY.signals), seed=3)

    def samples(name):
        path = tmp_path / name
        with McapLogWriter(path) as w:
            w.add_topic(BODY)
            w.write_block(BODY.name, tb, v)
        return path

    fast = samples("fast.mcap")
    monkeypatch.setitem(mw.ZSTD_LEVELS, "protobuf", 1)
    level1 = samples("level1.mcap")
    assert mw.ZSTD_LEVELS["json"] == 1
    assert fast.stat().st_size <= 1.2 * level1.stat().st_size
    back = read_mcap_tables(fast)
    np.testing.assert_array_equal(back.topics[BODY.name][list(BODY.signal_names)].to_numpy(), v)


def _float32(v) -> np.ndarray:
    """What float32 precision keeps of ``v``: each value rounded to float32 (IEEE round to
    nearest even, numpy's cast), widened back; non-finite values NaN (missing)."""
    v = np.asarray(v, float)
    return np.where(np.isfinite(v), v, np.nan).astype(np.float32).astype(float)


def test_float32_precision_reads_back_the_rounded_values_in_both_encodings(tmp_path):
    """Blocks, single samples (a mapping, a sequence), NaN and inf, a signal subset: every
    value the float32 nearest to what was written, ``time_s`` and raw frames untouched, and the
    two encodings identical; the protobuf records 5 bytes per value (a tag and a float)."""
    logs = {}
    for encoding in ENCODINGS:
        path = tmp_path / f"{encoding}.mcap"
        with McapLogWriter(path, encoding=encoding, precision="float32", chunk_size=512) as w:
            written = _mixed_writes(w)
        logs[encoding] = read_mcap_tables(path)
    pb, js = logs["protobuf"], logs["json"]
    assert pb.warnings == js.warnings == []
    for name in pb.topics:
        assert pb.topics[name].equals(js.topics[name]), name
    t, v = written[BODY.name]
    body = pb.topics[BODY.name]
    np.testing.assert_array_equal(body[TIME].to_numpy(), t)  # time_s stays a double
    got = body[list(BODY.signal_names)].to_numpy()
    np.testing.assert_array_equal(got, _float32(v))
    finite = np.isfinite(v)
    assert (got[finite] != v[finite]).any()  # rounded, not the doubles
    assert np.all(np.abs(got[finite] - v[finite]) <= np.abs(v[finite]) * 2.0**-24)
    drive = pb.topics[DRIVE.name]
    np.testing.assert_array_equal(
        drive[["iq_A", "hss_speed_rad_s"]].to_numpy(), _float32(written[DRIVE.name][1])
    )
    assert pb.raw_can.equals(js.raw_can)
    assert pb.raw_can["time_s"].tolist() == sorted(np.r_[t[:6] + 2e-4, [1e-3, 2e-3, 3e-3]])


def test_float32_messages_are_floats_for_the_protobuf_library_and_the_mcap_reader(tmp_path):
    """The schema declares ``float`` values (``time_s`` a double), the protobuf library decodes
    the float32 values, the mcap library's indexed reader finds every message in a time
    window, and the vectorized read equals the record loop."""
    from google.protobuf.descriptor import FieldDescriptor
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    import can_bridge.logfiles.mcap_reader as mio

    path = tmp_path / "f32.mcap"
    t, v = _signals(3000, len(DRIVE.signals), seed=9)
    with McapLogWriter(path, precision="float32", chunk_size=4096) as w:
        w.add_topic(DRIVE)
        w.add_topic(BODY, ["sprung_acceleration_m_s2"])
        w.write_block(DRIVE.name, t, v)
        for i in range(0, 3000, 3):
            w.write(BODY.name, t[i], [v[i, 0]])
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        rows, sizes = [], []
        for _s, channel, message, decoded in reader.iter_decoded_messages():
            if channel.topic == DRIVE.name:
                types = {fd.name: fd.type for fd in decoded.DESCRIPTOR.fields}
                rows.append([decoded.time_s, *(getattr(decoded, n) for n in DRIVE.signal_names)])
                sizes.append(len(message.data))
    assert types[TIME] == FieldDescriptor.TYPE_DOUBLE
    assert {types[n] for n in DRIVE.signal_names} == {FieldDescriptor.TYPE_FLOAT}
    assert set(sizes) == {9 + 5 * len(DRIVE.signals)}
    rows = np.array(rows)
    np.testing.assert_array_equal(rows[:, 0], t)
    np.testing.assert_array_equal(rows[:, 1:], _float32(v))
    with open(path, "rb") as f:
        window = [
            m.log_time
            for _s, _c, m in make_reader(f).iter_messages(
                topics=[DRIVE.name],
                starting_at=round(t[1000] * 1e9),
                ending_before=round(t[1200] * 1e9),
            )
        ]
    assert window == [round(x * 1e9) for x in t[1000:1200]]
    fast = read_mcap_tables(path)
    np.testing.assert_array_equal(
        fast.topics[DRIVE.name][list(DRIVE.signal_names)].to_numpy(), _float32(v)
    )
    np.testing.assert_array_equal(
        fast.topics[BODY.name]["sprung_acceleration_m_s2"].to_numpy(), _float32(v[::3, 0])
    )
    original = mio._vector_chunk
    try:
        mio._vector_chunk = lambda *a: None
        slow = read_mcap_tables(path)
    finally:
        mio._vector_chunk = original
    for name in fast.topics:
        assert fast.topics[name].equals(slow.topics[name]), name


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_float32_precision_refuses_a_value_beyond_its_range(tmp_path, encoding):
    with McapLogWriter(tmp_path / "big.mcap", encoding=encoding, precision="float32") as w:
        w.add_topic(BODY)
        with pytest.raises(ValueError, match="beyond the float32 range"):
            w.write_block(BODY.name, np.array([0.0]), np.array([[1.0, 1e39, 0.0]]))
        with pytest.raises(ValueError, match="beyond the float32 range"):
            w.write(BODY.name, 0.0, [-1e300, 0.0, 0.0])
        w.write(BODY.name, 0.0, [3.4e38, float("inf"), float("nan")])  # in range; missing
    body = read_mcap_tables(tmp_path / "big.mcap").topics[BODY.name]
    assert body["sprung_position_m"].tolist() == [float(np.float32(3.4e38))]
    assert body[["sprung_velocity_m_s", "sprung_acceleration_m_s2"]].isna().all(axis=None)
    with pytest.raises(ValueError, match="unknown precision"):
        McapLogWriter(tmp_path / "x.mcap", precision="float16")


def _records(path) -> list[tuple[int, bytes]]:
    """(opcode, body) of every top-level record of an MCAP file, in order."""
    data = path.read_bytes()
    out, pos = [], 8
    while pos < len(data) - 8:
        op, length = data[pos], int.from_bytes(data[pos + 1 : pos + 9], "little")
        out.append((op, data[pos + 9 : pos + 9 + length]))
        pos += 9 + length
    return out


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_an_unindexed_file_is_the_indexed_one_without_its_indexes(tmp_path, encoding):
    """indexed=False: the same chunks, byte for byte, no message or chunk index records, the
    statistics kept; pals reads the same, and the mcap library finds every message, a time
    window and a topic without the indexes."""
    from mcap.reader import make_reader

    paths = {}
    for indexed in (True, False):
        paths[indexed] = tmp_path / f"{encoding}-{indexed}.mcap"
        with McapLogWriter(
            paths[indexed], encoding=encoding, indexed=indexed, chunk_size=1024
        ) as w:
            _mixed_writes(w)
    full, bare = _records(paths[True]), _records(paths[False])
    chunks = [body for op, body in full if op == 0x06]
    assert len(chunks) > 3 and chunks == [body for op, body in bare if op == 0x06]
    ops = {op for op, _b in bare}
    assert 0x07 not in ops and 0x08 not in ops  # no message index, no chunk index
    assert 0x0B in ops  # statistics
    dropped = sum(9 + len(b) for op, b in full if op in (0x07, 0x08))
    summary_offsets = sum(9 + len(b) for op, b in full if op == 0x0E)
    kept = sum(9 + len(b) for op, b in bare if op == 0x0E)
    size = {k: p.stat().st_size for k, p in paths.items()}
    assert size[True] - size[False] == dropped + summary_offsets - kept
    a, b = read_mcap_tables(paths[True]), read_mcap_tables(paths[False])
    assert b.warnings == [] and b.message_count == a.message_count
    for name in a.topics:
        assert a.topics[name].equals(b.topics[name]), name
    assert a.raw_can.equals(b.raw_can)

    def messages(path, **kw):
        with open(path, "rb") as f:
            return [
                (c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages(**kw)
            ]

    for kw in (
        {},
        {"starting_at": 5_000_000, "ending_before": 20_000_000},
        {"topics": [BODY.name]},
    ):
        got = messages(paths[False], **kw)
        assert got and got == messages(paths[True], **kw), kw


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_given_log_times_are_written_and_checked(tmp_path, encoding):
    """``log_time_ns``: each message's log time as given (a converted log's exact ns, which
    ``round(time_s * 1e9)`` in float64 misses by up to 128 ns at 1.77e9 s); the wrong number,
    a negative one or floats are a ValueError."""
    from can_bridge.logfiles.mcap_reader import read_mcap

    ns = 1770000000 * 10**9 + np.array([123456001, 123456999, 987654321], np.int64)
    t = np.array([int(n) / 10**9 for n in ns])  # the float64 nearest each: 238 ns steps
    assert (np.rint(t * 1e9).astype(np.int64) != ns).any()
    path = tmp_path / "ns.mcap"
    with McapLogWriter(path, encoding=encoding) as w:
        w.add_topic(BODY, BODY.signal_names[:1])
        w.write_block(BODY.name, t, np.ones((3, 1)), log_time_ns=ns)
        w.write_raw_can_block(
            t, np.full(3, 0x181), np.zeros((3, 8), np.uint8), np.full(3, 8), log_time_ns=ns
        )
        w.write_raw_can(float(t[0]), 0x80, b"", log_time_ns=int(ns[0]) + 1)
        for bad in (ns[:2], -ns, ns / 1.0):
            with pytest.raises(ValueError):
                w.write_block(BODY.name, t, np.ones((3, 1)), log_time_ns=bad)
        with pytest.raises(ValueError):
            w.write_raw_can(float(t[0]), 0x80, b"", log_time_ns=-1)
    exact = read_mcap(path, exact_times=True)
    assert exact.time_origin_s == 1770000000.0
    after = (ns - 1770000000 * 10**9) / 1e9
    np.testing.assert_array_equal(exact.topics[BODY.name][TIME], after)
    np.testing.assert_array_equal(
        exact.raw_can["time_s"], [after[0], after[0] + 1e-9, after[1], after[2]]
    )
    # without exact times: time_s as written
    np.testing.assert_array_equal(read_mcap(path).topics[BODY.name][TIME], t)
