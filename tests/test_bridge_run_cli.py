"""`pals bridge run` as a user sees it: one time axis with `pals simulate`, heartbeats at their
declared cycle in lockstep, the output on a terminal and off it, and bad interfaces.

Runs on python-can's in-process ``virtual`` bus (threads) with the protocol-test plant, except
where a node process must die (there: a SocketCAN channel that does not exist, no traffic).
The three-process runs on udp_multicast are in tests/test_bridge_netns.py.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import can
import pytest
from bridge_nodes import formats, run_args
from click.testing import CliRunner

from can_bridge.drive_node import RIG_TPDO1, TPDO1
from can_bridge.logfiles import read_frames
from can_bridge.logger import GatewayLogger, RoadStartLogger, make_logger, operation_enabled
from can_bridge.nmt import RUN_CLOCK_IDLE_S, SYNC_COB_ID, RunClock
from pals_cli.bridge import format_progress
from pals_cli.main import cli

PERIOD_S = 0.005


def run_cli(args: list[str]):
    return CliRunner().invoke(cli, ["bridge", "run", *args])


def run_protocol(out: Path, duration_s, *extra: str):
    """`bridge run` with the protocol-test parts (tests/bridge_nodes.run_args)."""
    return CliRunner().invoke(cli, run_args(out, duration_s, *extra))


def frames(path: Path) -> list[can.Message]:
    return list(read_frames(path).frames.to_messages())


def heartbeat_counts(msgs, t0: float, t1: float) -> dict[int, int]:
    out = {1: 0, 2: 0}
    for m in msgs:
        if 0x701 <= m.arbitration_id <= 0x702 and t0 <= m.timestamp < t1:
            out[m.arbitration_id - 0x700] += 1
    return out


# -- t = 0 at the road's start ------------------------------------------------------------------


@pytest.mark.parametrize("timing", ["--lockstep", "--realtime"])
def test_bus_log_starts_at_the_road_start_and_startup_keeps_the_rest(tmp_path, timing):
    out = tmp_path / "run"
    r = run_protocol(out, 1, timing, *formats(".log", ".mcap"))
    assert r.exit_code == 0, r.output
    bus, startup = frames(out / "bus.log"), frames(out / "startup.log")
    # first frame: the SYNC that opened the first cycle with operation enabled, then its TPDO1
    assert bus[0].arbitration_id == SYNC_COB_ID
    assert bus[1].arbitration_id == TPDO1 and operation_enabled(bytes(bus[1].data))
    # ... and no TPDO1 before it said so: the startup log has the enabling sequence
    assert not any(m.arbitration_id == TPDO1 and operation_enabled(bytes(m.data)) for m in startup)
    assert [m.arbitration_id for m in startup][:2] == [0x701, 0x702]  # boot-up
    assert any(m.arbitration_id == TPDO1 for m in startup)  # enabling
    # no frame lost: the logger saw startup + bus frames
    logger = json.loads((out / "run.json").read_text())["logger"]
    assert logger["frames"] == len(bus) and logger["startup"]["frames"] == len(startup)
    from can_bridge.logfiles import load_log

    loaded = load_log(str(out / "bus.mcap"))
    road = loaded.topics["/rig/road"]
    # t = 0: the plant at rest at the road's start (the inertia plant's road is
    # 13.75 mm sin(4 pi t))
    assert road["time_s"].iloc[0] == 0.0 and road["road_position_m"].iloc[0] == 0.0
    k = int(round(0.0625 / PERIOD_S)) if timing == "--lockstep" else None
    if k is not None:
        # lockstep: sample k at k periods of controlled time; the road's peak at 1/8 s
        assert road["time_s"].iloc[k] == pytest.approx(k * PERIOD_S, abs=1e-9)
        assert road["road_position_m"].iloc[k + 1] == pytest.approx(
            0.01375 * math.sin(4 * math.pi * (k + 1) * PERIOD_S), abs=2e-5
        )


def test_road_start_logger_holds_only_the_current_cycle(tmp_path):
    """Frames go to the startup log as soon as a cycle is known not to be the road's start."""
    lg = make_logger(
        [tmp_path / "bus.log"],
        start_at="enabled",
        startup_outputs=[tmp_path / "startup.log"],
        time_base="sync",
        period_s=PERIOD_S,
    )
    assert isinstance(lg, RoadStartLogger)
    t = [1000.0]

    def msg(fid, data=b""):
        t[0] += 0.001
        return can.Message(timestamp=t[0], arbitration_id=fid, data=data, is_extended_id=False)

    not_enabled = (0x0233).to_bytes(2, "little") + bytes(6)  # switched on
    enabled = (0x0237).to_bytes(2, "little") + bytes(6)  # operation enabled
    sent = [
        msg(0x701, b"\x00"),
        msg(SYNC_COB_ID),
        msg(TPDO1, not_enabled),
        msg(RIG_TPDO1, bytes(7)),
    ]
    for m in sent:
        lg.on_message(m)
    assert len(lg._pending) == 3 and not lg.started
    nxt = msg(SYNC_COB_ID)
    lg.on_message(nxt)  # the previous cycle was not the start: released
    assert lg._pending == [nxt] and lg.startup.stats.frames == 4
    rest = [msg(TPDO1, enabled), msg(RIG_TPDO1, bytes(7)), msg(SYNC_COB_ID), msg(TPDO1, enabled)]
    for m in rest:
        lg.on_message(m)
    summary = lg.close()
    assert summary["road_started"] and summary["frames"] == 5 and summary["startup"]["frames"] == 4
    bus = frames(tmp_path / "bus.log")
    assert [m.arbitration_id for m in bus] == [SYNC_COB_ID, TPDO1, RIG_TPDO1, SYNC_COB_ID, TPDO1]
    # sync time base: t = 0 at the start SYNC, the next SYNC one period later
    assert bus[0].timestamp == 0.0 and bus[3].timestamp == pytest.approx(PERIOD_S, abs=1e-9)
    assert [m.arbitration_id for m in frames(tmp_path / "startup.log")] == [
        0x701,
        SYNC_COB_ID,
        TPDO1,
        RIG_TPDO1,
    ]


def test_road_start_logger_without_enable_keeps_every_frame_in_startup(tmp_path):
    lg = make_logger(
        [tmp_path / "bus.log"], start_at="enabled", startup_outputs=[tmp_path / "startup.log"]
    )
    for i in range(5):
        lg.on_message(
            can.Message(timestamp=10.0 + i, arbitration_id=SYNC_COB_ID, is_extended_id=False)
        )
    summary = lg.close()
    assert not summary["road_started"] and summary["frames"] == 0
    assert summary["startup"]["frames"] == 5 and len(frames(tmp_path / "startup.log")) == 5
    assert isinstance(make_logger([tmp_path / "x.log"]), GatewayLogger)
    with pytest.raises(Exception, match="startup-out"):
        make_logger([tmp_path / "y.log"], start_at="enabled")


# -- heartbeats in lockstep --------------------------------------------------------------------


def test_lockstep_heartbeats_keep_their_declared_cycle_in_controlled_time(tmp_path):
    """3 s of controlled time take well under 3 s of wall clock: the 100 ms producer time counts
    in the run's time, so the log holds 3 s / 0.1 s heartbeats per node over [0, 3) s."""
    out = tmp_path / "run"
    duration = 3.0
    r = run_protocol(out, duration, *formats(".log"))
    assert r.exit_code == 0, r.output
    run = json.loads((out / "run.json").read_text())
    msgs = frames(out / "bus.log")
    counts = heartbeat_counts(msgs, 0.0, duration)
    assert counts == {1: 30, 2: 30}, (counts, run["wall_time_s"])
    assert run["wall_time_s"] < duration  # (the run is faster than real time)
    for node in (1, 2):
        t = [
            m.timestamp for m in msgs if m.arbitration_id == 0x700 + node and m.timestamp < duration
        ]
        # sent before the TPDOs of every 20th SYNC: exactly 100 ms apart in controlled time
        assert all(abs(b - a - 0.1) < 1e-6 for a, b in zip(t, t[1:])), t


def test_run_clock_follows_syncs_and_the_wall_clock_when_they_stop():
    c = RunClock("sync", period_s=0.005, idle_s=0.1)
    assert c.now(50.0) == 50.0
    for i in range(1, 21):  # 20 SYNCs 1 ms apart on the wall clock
        c.on_sync(50.0 + 0.001 * i)
    # before the first SYNC the wall clock (1 ms), then 20 periods, not 20 ms
    assert c.now(50.021) == pytest.approx(50.001 + 20 * 0.005, abs=1e-12)
    assert c.now(50.1) == pytest.approx(50.101, abs=1e-12)  # within idle_s of a SYNC: held
    assert c.now(50.3) == pytest.approx(50.301, abs=1e-12)  # SYNCs stopped: the wall clock
    assert RunClock("wall").now(7.5) == 7.5


def test_run_clock_holds_the_controlled_time_across_a_stall_of_the_process():
    """By default a lockstep clock follows the node's clock only after RUN_CLOCK_IDLE_S without a
    SYNC: a node paused 0.3 s between two SYNCs (a loaded machine) does not move its controlled
    time, so its heartbeats stay 100 ms apart in it; after the run it follows the wall clock."""
    assert RUN_CLOCK_IDLE_S >= 0.5
    c = RunClock("sync", period_s=0.005)
    c.now(10.0)
    c.on_sync(10.0)
    assert c.now(10.3) == pytest.approx(10.005, abs=1e-12)  # the stall
    c.on_sync(10.3)
    assert c.now(10.301) == pytest.approx(10.010, abs=1e-12)
    t_stop = 10.301 + RUN_CLOCK_IDLE_S
    assert c.now(t_stop + 0.1) == pytest.approx(10.010 + RUN_CLOCK_IDLE_S + 0.1, abs=1e-9)


# -- what the command prints --------------------------------------------------------------------


@pytest.mark.parametrize(
    "suffixes, report",
    [
        ([".mcap"], "bus.mcap"),
        ([".log", ".mcap"], "bus.mcap"),  # the MCAP has the decoded signals as well
        ([".asc", ".log"], "bus.asc"),
    ],
)
def test_off_a_terminal_the_output_is_the_one_summary_line(tmp_path, suffixes, report):
    """The line names the files written, and a `pals report` of one that reads."""
    out = tmp_path / "run"
    r = run_protocol(out, 0.5, *formats(*suffixes))
    assert r.exit_code == 0, r.output
    names = ", ".join([f"bus{f}" for f in suffixes] + ["startup.log"])
    assert r.output == (
        f"bridge run: 100 controlled cycles, controller: duration reached; logs in "
        f"{out}: {names} (pals report {out / report})\n"
    )
    assert sorted(
        p.name for p in out.iterdir() if p.suffix not in (".json", ".progress")
    ) == sorted(names.split(", "))
    rep = CliRunner().invoke(cli, ["report", str(out / report), "--json"])
    assert rep.exit_code == 0, rep.output


def test_progress_line_and_its_reports(tmp_path):
    assert format_progress({}, 3.0) == "bridge run: starting, 0 frames"
    assert (
        format_progress({"frames": 12, "started": False}, 3.0) == "bridge run: starting, 12 frames"
    )
    assert (
        format_progress({"frames": 2341, "started": True, "cycles": 456, "controlled_s": 2.28}, 3.0)
        == "bridge run: 456 cycles, 2.28/3 s controlled, 2341 frames"
    )
    from can_bridge.run import RunConfig, run_bridge

    seen: list[dict] = []
    # real time: 1 s of wall clock, so several reports every 0.25 s
    run_bridge(
        RunConfig(
            scheme="torque",
            plant="inertia",
            law="test",
            duration_s=1.0,
            timing="realtime",
            out_dir=str(tmp_path / "run"),
            formats=(".log",),
        ),
        progress=seen.append,
    )
    started = [p for p in seen if p["started"]]
    assert len(started) >= 2, seen
    cycles = [p["cycles"] for p in started]
    assert cycles == sorted(cycles)
    assert all(p["controlled_s"] == pytest.approx(p["cycles"] * PERIOD_S) for p in started)


# -- bad interfaces -----------------------------------------------------------------------------


def test_unknown_interface_is_one_line_before_anything_starts(tmp_path):
    out = tmp_path / "run"
    r = run_cli(["--scheme", "torque", "--out", str(out), "--interface", "nonsense"])
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: unknown CAN interface 'nonsense'")
    # python-can's own list of interfaces
    assert all(name in lines[0] for name in sorted(can.VALID_INTERFACES))
    assert not out.exists()  # no node was started, no file made


def test_a_node_that_dies_early_says_why_in_its_own_words(tmp_path):
    """A known interface whose channel cannot be opened: the logger process exits 2; the run
    prints that process's error line, not "exited with code 2 (see logger.stderr)"."""
    out = tmp_path / "run"
    r = run_cli(
        [
            "--scheme",
            "torque",
            "--plant",
            "inertia",
            "--law",
            "test",
            "--out",
            str(out),
            "--interface",
            "socketcan",
            "--channel",
            "palsnosuch0",
        ]
    )
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1, r.output
    assert lines[0].startswith("error: logger: cannot open CAN bus socketcan/palsnosuch0: ")
    said = (out / "logger.stderr").read_text().strip().splitlines()[-1]
    assert lines[0] == f"error: logger: {said[len('error: ') :]}"
    assert "exited with code" not in r.output and "Traceback" not in r.output


def test_lockstep_controller_loses_a_node_only_when_silent_on_both_clocks():
    """Heartbeat consumer in lockstep: a drive producing on the SYNC count may be 1 s apart on
    the wall clock (a lockstep run slower than real time), one producing on the wall clock may
    be 0.5 s of controlled time apart (one faster): neither is lost; silence on both is."""
    from can_bridge.controller_node import (
        ControllerConfig,
        ControllerNode,
        DeflectionRateLaw,
        _Stop,
    )

    node = ControllerNode(None, DeflectionRateLaw(), ControllerConfig(timing="lockstep"))
    wall = [0.0]
    node.clock = lambda: wall[0]

    def heartbeat(n):
        node._handle(
            can.Message(arbitration_id=0x700 + n, data=b"\x05", is_extended_id=False), wall[0]
        )

    node.hb.start(0.0)
    node.hb_run.start(node.run_clock.now(0.0))
    # slow lockstep: 20 SYNCs (0.1 s controlled) take 1 s of wall clock, a heartbeat each 0.1 s
    for _ in range(10):
        for _ in range(20):
            wall[0] += 0.05
            node.run_clock.on_sync(wall[0])
            node._check_heartbeats(wall[0])
        heartbeat(1), heartbeat(2)
    # fast lockstep, wall-clock producer: 100 SYNCs (0.5 s controlled) in 0.1 s of wall clock
    for _ in range(5):
        for _ in range(100):
            wall[0] += 0.001
            node.run_clock.on_sync(wall[0])
            node._check_heartbeats(wall[0])
        heartbeat(1), heartbeat(2)
    # node 2 goes silent: lost once both 0.35 s of wall clock and of controlled time have passed
    silent_from = wall[0]
    with pytest.raises(_Stop, match=r"heartbeat of node\(s\) \[2\] lost"):
        for _ in range(1000):
            wall[0] += 0.001
            node.run_clock.on_sync(wall[0])
            if round(wall[0] * 1000) % 50 == 0:
                heartbeat(1)
            node._check_heartbeats(wall[0])
    # lost after 0.35 s of wall clock (the controlled time, 5x faster, had long passed)
    assert 0.35 < wall[0] - silent_from <= 0.352, wall[0] - silent_from


def test_model_option_gives_the_nodes_the_model_values_and_set_wins(tmp_path):
    """`--model calibrated` reaches the run as the shipped model's values, `--set` after it."""
    from analysis.parameters import load_parameter_file
    from pals_cli.model import model_path

    out = tmp_path / "run"
    r = run_protocol(
        out, 0.2, *formats(".mcap"), "--model", "calibrated", "--set", "suspension_friction_N=123.5"
    )
    assert r.exit_code == 0, r.output
    model = load_parameter_file(model_path("calibrated"))
    assert "suspension_friction_N" in model and model["suspension_friction_N"] != 123.5
    from can_bridge.logfiles.mcap_reader import read_mcap

    meta = next(iter(read_mcap(out / "bus.mcap").metadata.values()))
    items = meta["set"].split(";")
    values = dict(item.split("=", 1) for item in items)
    assert set(values) == set(model)
    assert float(values["hss_friction_Nm"]) == model["hss_friction_Nm"]
    assert items[-1] == "suspension_friction_N=123.5"  # the later --set wins


def test_model_option_bad_file_is_one_error_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"rail_friction_N": -3}')
    for model in (str(bad), str(tmp_path / "missing.json")):
        r = run_cli(["--scheme", "torque", "--out", str(tmp_path / "run"), "--model", model])
        assert r.exit_code == 2, r.output
        lines = r.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), r.output


def test_first_run_on_a_fresh_cache_controls_every_cycle(tmp_path):
    """A new installation's first `pals bridge run` (nothing compiled yet): the drive's plant
    compiles before the run, not at its first SYNC, where the controller would stop on
    missing TPDOs."""
    import os
    import subprocess
    import sys

    pytest.importorskip("pydrake")
    pytest.importorskip("numba")
    out = tmp_path / "run"
    env = {**os.environ, "PALS_CACHE_DIR": str(tmp_path / "cache")}
    cmd = [sys.executable, "-m", "pals_cli.main", "bridge", "run", "--scheme", "torque"]
    r = subprocess.run(
        [*cmd, "--duration", "1", "--out", str(out), "--format", ".mcap"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    run = json.loads((out / "run.json").read_text())
    assert run["drive"]["plant_engine"] == "compiled"
    assert run["controller"]["counts"]["enabled_cycles"] == 200
    assert run["controller"]["counts"]["missing_tpdo_cycles"] == 0


def test_controller_without_nodes_waits_its_boot_timeout_then_one_line(tmp_path):
    """`pals bridge controller` alone on a bus: after --boot-timeout it names the silent nodes
    in one error line and exits 2, having started nothing."""
    summary = tmp_path / "controller.json"
    r = CliRunner().invoke(
        cli,
        [
            "bridge",
            "controller",
            "--scheme",
            "torque",
            "--law",
            "test",
            "--lockstep",
            "--interface",
            "virtual",
            "--channel",
            "pals-boot-timeout-test",
            "--boot-timeout",
            "0.3",
            "--summary",
            str(summary),
        ],
    )
    assert r.exit_code == 2, r.output
    errors = [line for line in r.output.splitlines() if line.startswith("error:")]
    assert errors == ["error: no heartbeat from node(s) [1, 2] within 0.3 s"]
    assert json.loads(summary.read_text())["counts"]["cycles"] == 0
    bad = CliRunner().invoke(
        cli, ["bridge", "controller", "--scheme", "torque", "--boot-timeout", "0"]
    )
    assert bad.exit_code == 2 and "--boot-timeout" in bad.output
