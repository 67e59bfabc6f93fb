"""`pals report`: golden JSON, hand-checked metrics, figures, and bad input (one line, no
traceback).

The golden file ``tests/files/report_golden.json`` holds ``pals report A.mcap --baseline B.mcap
--json`` for the synthetic logs below (paths replaced by their file names). Regenerate it after
a deliberate change of a metric definition with ``PALS_REGEN_GOLDEN=1 pytest
tests/test_report_cli.py`` (and say why in the commit).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from repo_files import SAMPLE_LOG

from analysis.schema import BODY, DRIVE, SUSPENSION
from can_bridge.logfiles import McapLogWriter
from pals_cli.main import cli

GOLDEN = Path(__file__).parent / "files" / "report_golden.json"
SAMPLE = str(SAMPLE_LOG)
K_E, R_S = 0.51, 0.6  # Parameters defaults: torque constant [N*m/A], stator resistance [ohm]


def _run(*args):
    return CliRunner().invoke(cli, ["report", *map(str, args)])


def _write_log(path, acc_amp, defl_amp_m, iq_amp, t_end=2.0):
    """2 Hz harmonic response at 1 kHz: acc, deflection, and a drive whose iq leads omega by
    45 deg."""
    t = np.arange(0.0, t_end, 1e-3)
    ph = 2 * np.pi * 2.0 * t
    with McapLogWriter(path) as w:
        w.add_metadata("pals", {"scheme": "active" if iq_amp else "passive", "road": "harmonic"})
        w.add_topic(BODY, ["sprung_acceleration_m_s2"])
        w.write_block(BODY.name, t, acc_amp * np.sin(ph))
        w.add_topic(SUSPENSION, ["suspension_deflection_m"])
        w.write_block(SUSPENSION.name, t, defl_amp_m * np.sin(ph))
        w.add_topic(DRIVE, ["hss_speed_rad_s", "iq_A", "iq_ref_A"])
        w.write_block(
            DRIVE.name,
            t,
            np.column_stack(
                [
                    50.0 * np.sin(ph),
                    iq_amp * np.sin(ph + np.pi / 4),
                    iq_amp * np.sin(ph + np.pi / 4),
                ]
            ),
        )
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    return (
        _write_log(d / "active.mcap", 1.4, 0.004, 2.0),
        _write_log(d / "passive.mcap", 2.0, 0.008, 0.0),
    )


def _names_only(doc):
    for entry in doc["logs"]:
        entry["path"] = os.path.basename(entry["path"])
    return doc


def _close(a, b, where="doc"):
    if isinstance(b, dict):
        assert isinstance(a, dict) and set(a) == set(b), f"{where}: keys {sorted(set(a) ^ set(b))}"
        for k in b:
            _close(a[k], b[k], f"{where}.{k}")
    elif isinstance(b, list):
        assert isinstance(a, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{where}[{i}]")
    elif isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), where
    else:
        assert a == b, where


def test_json_report_matches_golden_and_hand_derived_values(logs):
    active, passive = logs
    result = _run(active, "--baseline", passive, "--json")
    assert result.exit_code == 0, result.output
    doc = _names_only(json.loads(result.stdout))
    if os.environ.get("PALS_REGEN_GOLDEN"):
        GOLDEN.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    _close(doc, json.loads(GOLDEN.read_text()))

    (entry,) = doc["logs"]
    assert set(entry) == {"path", "source", "window_s", "metrics", "reduction_percent"}
    assert entry["source"] == "mcap" and entry["window_s"] == [0.0, 1.999]
    m = entry["metrics"]
    for key in (
        "sprung_acceleration_rms_m_s2",
        "suspension_deflection_rms_mm",
        "power_motoring_mean_W",
        "power_generating_mean_W",
        "power_total_mean_W",
        "power_motoring_peak_W",
        "iso2631_wk_rms_m_s2",
    ):
        assert key in m
    # whole periods of sines: RMS = amplitude / sqrt(2)
    assert m["sprung_acceleration_rms_m_s2"] == pytest.approx(1.4 / math.sqrt(2), rel=1e-6)
    assert m["suspension_deflection_rms_mm"] == pytest.approx(4.0 / math.sqrt(2), rel=1e-6)
    # P = K_e*iq*w + 1.5*R_s*iq^2 with iq = 2 sin(x + pi/4), w = 50 sin(x): the mean over all
    # samples is K_e*2*50*cos(pi/4)/2 + 1.5*R_s*2^2/2
    assert m["power_total_mean_W"] == pytest.approx(
        K_E * 100 * math.cos(math.pi / 4) / 2 + 1.5 * R_S * 2, rel=1e-3
    )
    # motoring when sin(x)*sin(x + pi/4) > 0: 3/4 of the period
    assert m["motoring_fraction"] == pytest.approx(0.75, abs=5e-3)  # zero crossings: neither mode
    assert m["iq_peak_A"] == pytest.approx(2.0, rel=1e-4)
    assert m["tyre_load_rms_N"] is None  # the log has no tyre force
    red = entry["reduction_percent"]
    assert red["sprung_acceleration_rms_m_s2"] == pytest.approx(30.0, rel=1e-6)  # 2.0 -> 1.4
    assert red["suspension_deflection_rms_mm"] == pytest.approx(50.0, rel=1e-6)  # 8 -> 4 mm
    assert red["power_total_mean_W"] is None  # the passive baseline has no power to compare


def test_table_markdown_and_figures(logs, tmp_path):
    active, passive = logs
    md = tmp_path / "r.md"
    figs = tmp_path / "figs"
    result = _run(active, passive, "--window", "0.5:1.5", "--markdown", md, "--figures", figs)
    assert result.exit_code == 0, result.output
    assert "sprung-mass acceleration RMS" in result.stdout
    assert "active (active, harmonic)" in result.stdout
    text = md.read_text()
    assert "| sprung-mass acceleration RMS | m/s^2 |" in text and "window 0.5-1.5 s" in text
    rows = [line for line in text.splitlines() if line.startswith("| ")]
    # every table row has the same number of cells (a bare | in a cell would add one)
    assert len({len(line.replace("\\|", "").split("|")) for line in rows}) == 1
    pngs = sorted(p.name for p in figs.iterdir())
    assert pngs == ["inner_loop.png", "operating_points.png", "time_series.png"]
    for p in figs.iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000


def _candump(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


def _rig_cycle(k, t0=1797000000.0):
    """One 5 ms SYNC cycle: drive TPDO1/TPDO2 and rig I/O TPDO1 (encoded by hand from the spec)."""
    t = t0 + 5e-3 * k
    acc = (1000 * (k % 3 - 1)) & 0xFFFF  # -1, 0, +1 m/s^2 in 0.001 m/s^2
    defl = (100 * k) & 0xFFFF  # k mm in 0.01 mm
    cur = (500 if k % 2 else -500) & 0xFFFF  # +-500 per mille of 5.62 A = 2.81 A
    vel = 100000 & 0xFFFFFFFF  # 1000 rpm in 0.01 rpm
    torque = (490 if k % 2 else -490) & 0xFFFF  # per mille of 2.866 N*m

    def le(v, n):
        return v.to_bytes(n, "little").hex().upper()

    return [
        f"({t:.6f}) vcan0 080#",
        f"({t + 120e-6:.6f}) vcan0 181#2700{le(0, 4)}{le(torque, 2)}",
        f"({t + 250e-6:.6f}) vcan0 281#{le(vel, 4)}{le(cur, 2)}0A00",
        f"({t + 380e-6:.6f}) vcan0 182#{le(acc, 2)}{le(defl, 2)}0000{k:02X}",
    ]


def test_can_log_report_counts_frames_and_reports_bad_lines(tmp_path):
    lines = [line for k in range(6) for line in _rig_cycle(k)]
    lines.insert(5, "(1797000000.004000) vcan0 123#DEADBEEF")  # unknown identifier
    lines.insert(7, "(1797000000.004500) vcan0 182#0102")  # rig I/O TPDO1 of wrong length
    lines.insert(9, "this is not a candump line")
    log = _candump(tmp_path / "rig.log", lines)
    result = _run(log, "--json")
    assert result.exit_code == 0, result.output
    (entry,) = json.loads(result.stdout)["logs"]
    assert entry["source"] == "can"
    assert entry["frames"] == {"decoded": 24, "unknown_id": 1, "bad_length": 1}
    m = entry["metrics"]
    # acc cycles -1, 0, +1 m/s^2: RMS about the mean sqrt(2/3)
    assert m["sprung_acceleration_rms_m_s2"] == pytest.approx(math.sqrt(2 / 3), rel=1e-9)
    # deflection 0..5 mm: population std of 0..5 = sqrt(35/12) mm
    assert m["suspension_deflection_rms_mm"] == pytest.approx(math.sqrt(35 / 12), rel=1e-9)
    assert m["iq_peak_A"] == pytest.approx(2.81)
    assert "not a candump line" in result.stderr or "line" in result.stderr
    assert "Traceback" not in result.output


def test_bad_inputs_one_line_each_nonzero_only_when_nothing_usable(logs, tmp_path):
    active, _ = logs
    missing = tmp_path / "missing.mcap"
    result = _run(missing, active, "--json")
    assert result.exit_code == 0
    assert result.stderr.strip() == f"error: {missing}: no such file"
    assert len(json.loads(result.stdout)["logs"]) == 1

    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + os.urandom(64))
    unknown = tmp_path / "x.xyz"
    unknown.write_text("1 2 3\n")
    no_rig = _candump(
        tmp_path / "norig.log", ["(1.000000) vcan0 123#00", "(1.001000) vcan0 456#0102"]
    )
    garbage = _candump(tmp_path / "garbage.log", ["hello", "world"])
    result = _run(missing, junk, unknown, no_rig, garbage)
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 5 and all(line.startswith("error: ") for line in lines), lines
    assert "no rig frames" in lines[3]
    assert "Traceback" not in result.output

    for args, needle in (
        ((active, "--set", "no_such=1"), "no_such"),
        ((active, "--set", "stator_resistance_ohm=abc"), "not a number"),
        ((active, "--window", "3:1"), "--window"),
        ((active, "--window", "50:60"), "after the log's end"),
    ):
        result = _run(*args)
        assert result.exit_code == 2 and needle in result.stderr, args
        assert "Traceback" not in result.output, args


def test_truncated_mcap_reports_what_was_lost_and_the_rest(tmp_path):
    path = tmp_path / "long.mcap"
    t = np.arange(0, 20.0, 1e-3)
    with McapLogWriter(path, chunk_size=32 * 1024) as w:
        w.add_topic(BODY, ["sprung_acceleration_m_s2"])
        w.write_block(BODY.name, t, np.sin(2 * np.pi * 2 * t))
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    result = _run(cut, "--json")
    assert result.exit_code == 0, result.output
    assert result.stderr.startswith("warning: ") and "truncated" in result.stderr
    assert "last complete message at t=" in result.stderr
    (entry,) = json.loads(result.stdout)["logs"]
    assert 3.0 < entry["window_s"][1] < 17.0
    assert entry["metrics"]["sprung_acceleration_rms_m_s2"] == pytest.approx(
        1 / math.sqrt(2), rel=0.01
    )


def test_shared_sample_log_report():
    result = _run(SAMPLE, "--json")
    assert result.exit_code == 0, result.output
    (entry,) = json.loads(result.stdout)["logs"]
    assert entry["frames"] == {"decoded": 5100, "unknown_id": 0, "bad_length": 0}
    # independent decoder's figures, tests/files/rig-2hz-sample.md
    assert entry["metrics"]["sprung_acceleration_rms_m_s2"] == pytest.approx(1.9981, abs=1e-4)
    assert entry["metrics"]["suspension_deflection_rms_mm"] == pytest.approx(10.7652, abs=1e-4)
    assert entry["metrics"]["iq_peak_A"] == pytest.approx(2.355, abs=1e-3)


def test_foxglove_layout_plots_only_signals_our_mcap_files_have():
    from analysis.schema import TOPICS_BY_NAME
    from can_bridge.logfiles import RAW_CAN_TOPIC

    docs = Path(__file__).parent.parent / "docs"
    layout = json.loads((docs / "foxglove-layout.json").read_text())
    panels = layout["configById"]

    def leaves(node):
        if isinstance(node, str):
            return [node]
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel placed, none dangling
    paths = [p["value"] for cfg in panels.values() for p in cfg.get("paths", [])]
    paths += [cfg["xAxisPath"]["value"] for cfg in panels.values() if "xAxisPath" in cfg]
    for path in paths:
        topic, _, fieldname = path.rpartition(".")
        assert topic in TOPICS_BY_NAME and fieldname in TOPICS_BY_NAME[topic].signal_names, path
    for needed in (
        "sprung_acceleration_m_s2",
        "suspension_deflection_m",
        "hss_speed_rad_s",
        "iq_A",
        "electromagnetic_torque_Nm",
        "pmsm_power_W",
    ):
        assert any(p.endswith("." + needed) for p in paths), needed
    # raw frames are in bus logs only: the bus-log layout shows them (tests/test_foxglove.py)
    bus = json.loads((docs / "foxglove-layout-bus.json").read_text())
    assert any(cfg.get("topicPath") == RAW_CAN_TOPIC for cfg in bus["configById"].values())


def test_an_unexpected_failure_on_one_log_is_one_line_and_the_rest_is_reported(logs, monkeypatch):
    import can_bridge.logfiles.load as load_lib

    active, passive = logs
    real = load_lib.load_log

    def flaky(path, **kw):
        if str(path).endswith("passive.mcap"):
            raise RuntimeError("decoder bug")
        return real(path, **kw)

    monkeypatch.setattr(load_lib, "load_log", flaky)
    result = _run(passive, active, "--json")
    assert result.exit_code == 0, result.output
    assert result.stderr.strip() == f"error: {passive}: cannot be read (RuntimeError: decoder bug)"
    logs = json.loads(result.stdout)["logs"]
    assert [os.path.basename(e["path"]) for e in logs] == ["active.mcap"]


def test_a_fifo_is_refused_not_waited_on(tmp_path):
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    result = _run(fifo)
    assert result.exit_code == 2 and "not a regular file" in result.stderr


def test_report_leaves_the_can_bridge_logger_as_it_found_it(tmp_path):
    import logging

    lines = [line for k in range(3) for line in _rig_cycle(k)] + ["garbage line"]
    before = logging.getLogger("can_bridge").level
    result = _run(_candump(tmp_path / "g.log", lines), "--json")
    assert result.exit_code == 0
    assert result.stderr.count("garbage line") == 1  # once, not once per logger
    assert logging.getLogger("can_bridge").level == before


def test_a_can_log_and_its_mcap_conversion_give_the_same_metrics(tmp_path):
    import importlib.util

    if importlib.util.find_spec("pals_cli.convert") is None:
        pytest.skip("pals convert not written yet")
    out = tmp_path / "sample.mcap"
    conv = CliRunner().invoke(cli, ["convert", SAMPLE, str(out)])
    assert conv.exit_code == 0, conv.output
    result = _run(SAMPLE, out, "--json")
    assert result.exit_code == 0, result.output
    can, mcap = json.loads(result.stdout)["logs"]
    assert (can["source"], mcap["source"]) == ("can", "mcap")
    assert mcap["window_s"] == can["window_s"]
    for key, value in can["metrics"].items():
        # both readers keep the times exact after the first frame's whole second (the MCAP's
        # integer log times), so the metrics are equal, not close
        assert mcap["metrics"][key] == value, key


def test_build_report_takes_loaded_logs_and_the_lines_of_those_that_failed(logs, tmp_path):
    """The library measures what the caller loaded (can_bridge.logfiles.load_or_failure gives a
    LoadedLog or a LoadFailure line); the report of loaded logs equals the one of their paths."""
    from analysis.log_tables import LoadedLog, LoadFailure
    from analysis.report import build_report
    from can_bridge.logfiles import load_or_failure
    from pals_cli.report import report_logs

    active, passive = logs
    missing = load_or_failure(tmp_path / "gone.mcap")
    assert isinstance(missing, LoadFailure) and missing.message.endswith("gone.mcap: no such file")
    loaded = [load_or_failure(active), missing]
    assert isinstance(loaded[0], LoadedLog)
    report = build_report(loaded, baseline=load_or_failure(passive), window=(0.5, 1.5))
    assert [r.path for r in report.logs] == [str(active)] and report.problems == [missing.message]
    by_path = report_logs(
        [str(active), str(tmp_path / "gone.mcap")], baseline=str(passive), window=(0.5, 1.5)
    )
    assert by_path.to_json() == report.to_json() and by_path.problems == report.problems
    assert report.logs[0].reduction_percent["sprung_acceleration_rms_m_s2"] == pytest.approx(30.0)


def _two_interface_log(path, cycles=6):
    """_rig_cycle's frames on can0 and, 50 us later, on can1 with the sprung acceleration
    doubled (-2, 0, +2 m/s^2): a second rig bus behind a gateway."""
    rows = []
    for k in range(cycles):
        for line in _rig_cycle(k):
            stamp, _, frame = line.split(" ")
            t = float(stamp.strip("()"))
            rows.append((t, f"({t:.6f}) can0 {frame}"))
            ident, data = frame.split("#")
            if ident == "182":
                acc = 2 * int.from_bytes(bytes.fromhex(data[:4]), "little", signed=True)
                data = acc.to_bytes(2, "little", signed=True).hex().upper() + data[4:]
            rows.append((t + 50e-6, f"({t + 50e-6:.6f}) can1 {ident}#{data}"))
    rows.sort(key=lambda r: r[0])
    return _candump(path, [line for _, line in rows])


def test_channel_option_reads_the_chosen_interface(tmp_path):
    log = _two_interface_log(tmp_path / "two.log")
    rms = math.sqrt(2 / 3)  # acc cycles -1, 0, +1 m/s^2: RMS about the mean
    for channel, expected in (("can0", rms), ("can1", 2 * rms)):
        result = _run(log, "--channel", channel, "--json")
        assert result.exit_code == 0, result.output
        (entry,) = json.loads(result.stdout)["logs"]
        assert entry["frames"] == {"decoded": 24, "unknown_id": 0, "bad_length": 0}, channel
        m = entry["metrics"]
        assert m["sprung_acceleration_rms_m_s2"] == pytest.approx(expected, rel=1e-9), channel
        assert m["suspension_deflection_rms_mm"] == pytest.approx(math.sqrt(35 / 12), rel=1e-9)
    # an MCAP log has no channels to choose: the option leaves it as it is
    mcap = _write_log(tmp_path / "a.mcap", 1.0, 0.01, 2.0)
    plain, chosen = _run(mcap, "--json"), _run(mcap, "--json", "--channel", "can1")
    assert chosen.exit_code == 0 and chosen.stdout == plain.stdout


@pytest.mark.parametrize(
    "extra,message",
    [
        (
            [],
            "the rig's TPDOs are on 2 channels: can0 (18 frames), can1 (18 frames); "
            "choose one (--channel NAME)",
        ),
        (["--channel", "can7"], "no channel 'can7' in the log (its channels: can0, can1)"),
    ],
)
def test_channel_not_chosen_or_missing_is_one_line_and_exit_2(tmp_path, extra, message):
    log = _two_interface_log(tmp_path / "two.log")  # 6 cycles of 3 TPDOs on each channel
    result = _run(log, "--json", *extra)
    assert result.exit_code == 2, result.output
    assert result.stderr.splitlines() == [f"error: {log}: {message}"]
    assert "Traceback" not in result.output and result.stdout == ""


def _parallel_and_serial(args, *parallel):
    """``pals report ARGS`` serially and with ``--parallel`` + ``parallel`` (both as run)."""
    return _run(*args), _run(*args, "--parallel", *parallel)


def _errors(result):
    return [line for line in result.stderr.splitlines() if line.startswith("error:")]


def test_channel_with_parallel_gives_the_serial_report(tmp_path):
    distributed = pytest.importorskip("distributed")
    two = _two_interface_log(tmp_path / "two.log")  # 6 cycles: deflection 0..5 mm
    longer = _two_interface_log(tmp_path / "longer.log", cycles=9)  # deflection 0..8 mm
    rms = math.sqrt(2 / 3)  # acc -1, 0, +1 m/s^2 on can0, twice that on can1: RMS about the mean
    base = [two, longer, "--baseline", two, "--json"]

    # a local cluster of its own (no --scheduler): the interface of every log and the baseline
    serial, par = _parallel_and_serial([*base, "--channel", "can1"])
    assert serial.exit_code == par.exit_code == 0, par.output
    assert "local Dask cluster" in par.stderr and "Traceback" not in par.output
    doc = json.loads(par.stdout)
    assert doc == json.loads(serial.stdout)
    by_name = {os.path.basename(e["path"]): e for e in doc["logs"]}
    for name, cycles in (("two.log", 6), ("longer.log", 9)):
        m = by_name[name]["metrics"]
        assert by_name[name]["frames"]["decoded"] == 4 * cycles, name
        assert m["sprung_acceleration_rms_m_s2"] == pytest.approx(2 * rms, rel=1e-9), name
        # population std of 0, 1, ..., n-1 mm: sqrt((n^2 - 1)/12)
        std = math.sqrt((cycles**2 - 1) / 12)
        assert m["suspension_deflection_rms_mm"] == pytest.approx(std, rel=1e-9), name
    assert by_name["two.log"]["reduction_percent"]["sprung_acceleration_rms_m_s2"] == 0.0

    # a scheduler's workers in other processes: can0, then no channel and a missing one
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    ) as lc:
        address = ("--scheduler", lc.scheduler_address)
        serial, par = _parallel_and_serial([*base, "--channel", "can0"], *address)
        assert serial.exit_code == par.exit_code == 0, par.output
        assert f"report: 3 logs on {lc.scheduler_address}" in par.stderr
        doc = json.loads(par.stdout)
        assert doc == json.loads(serial.stdout)
        for e in doc["logs"]:
            assert e["metrics"]["sprung_acceleration_rms_m_s2"] == pytest.approx(rms, rel=1e-9)
        for extra in ([], ["--channel", "can7"]):
            serial, par = _parallel_and_serial([two, "--json", *extra], *address)
            assert serial.exit_code == par.exit_code == 2, par.output
            assert _errors(par) == _errors(serial) and len(_errors(par)) == 1, extra
            assert par.stdout == "" and "Traceback" not in par.output
