"""The bridge as real processes on ``udp_multicast``, inside a network namespace the test creates.

Multicast never leaves the namespace: each test makes ``pals-test-<pid>-<n>`` with only ``lo``
up and the 224.0.0.0/4 route on it, runs every node with ``ip netns exec``, and deletes the
namespace (killing what is left in it) in teardown. Skipped without root or ``ip netns``.

Faults measured on the bus (the candump capture of a logger in the namespace):
kill -9 the controller -> drive EMCY + quick stop; kill -9 the drive -> controller quick-stop
command and exit 3; hostile traffic from a fourth process during a real-time run.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from bridge_nodes import (
    BUS,
    controller_args,
    drive_args,
    enabled_tpdos,
    formats,
    logger_args,
    run_args,
    wait_for,
)

from can_bridge.bus import RigCodec
from can_bridge.logfiles import read_frames
from can_bridge.netns import NetworkNamespace, unavailable_reason

pytestmark = pytest.mark.netns

REPO = Path(__file__).resolve().parents[1]
CODEC = RigCodec()


_REASON = unavailable_reason()
if _REASON:
    pytestmark = [pytest.mark.netns, pytest.mark.skip(reason=_REASON)]


@pytest.fixture
def ns():
    n = NetworkNamespace("pals-test")
    try:
        yield n
    finally:
        n.close()


RT = ("--rt-priority", "50")  # SCHED_FIFO: other load on the machine must not delay the nodes


def start_nodes(
    ns: NetworkNamespace,
    tmp: Path,
    rate: int,
    duration: float,
    law: str = "test",
    drive_extra: tuple = (),
):
    """Logger (candump capture), drive, controller, all real time; returns the processes."""
    cap = tmp / "cap.log"
    logger = ns.pals(*logger_args(cap, tmp))
    wait_for(tmp / "log.ready")
    drive = ns.pals(*drive_args(tmp, rate, *RT, *drive_extra))
    wait_for(tmp / "drive.ready")
    ctl = ns.pals(*controller_args(tmp, rate, duration, *RT, law=law))
    return cap, logger, drive, ctl


def wait_enabled(cap: Path, frames: int = 40, timeout_s: float = 30.0, ctl=None) -> None:
    """Until the capture shows ``frames`` TPDO1s with operation enabled (logger flushes 4x/s)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if ctl is not None and ctl.poll() is not None:
            out, _ = ctl.communicate()
            raise AssertionError(f"controller exited {ctl.returncode}: {out.decode()[-1500:]}")
        if enabled_tpdos(cap) >= frames:
            return
        time.sleep(0.05)
    raise AssertionError("drive never reported operation enabled")


def frames_of(cap: Path):
    f = read_frames(cap).frames
    return list(f.to_messages())


def start_enabled(
    ns: NetworkNamespace,
    tmp: Path,
    rate: int,
    duration: float,
    drive_extra: tuple = (),
    attempts: int = 3,
):
    """start_nodes + wait_enabled, retried in a fresh directory when the start-up itself fails.

    A stall of a Python node while enabling (first-call overheads, a loaded CI machine) trips the
    drive's 2.5-period wall-clock deadline before anything is under test; the measurement after
    a successful start is not retried. Returns (directory, cap, logger, drive, ctl).
    """
    last: AssertionError | None = None
    for i in range(attempts):
        d = tmp / f"try{i}"
        d.mkdir()
        cap, logger, drive, ctl = start_nodes(ns, d, rate, duration, drive_extra=drive_extra)
        try:
            wait_enabled(cap, ctl=ctl)
            return d, cap, logger, drive, ctl
        except AssertionError as exc:
            last = exc
            stop_all(ctl, drive, logger)
    raise last


def stop_all(*procs):
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()


def run_failure(stdout: bytes | None, stderr: bytes | None, out: Path) -> str:
    """What a failed `pals bridge run` said: its summary line (the controller's reason), the
    end of its stderr, the nodes' reasons, return codes and problems from run.json, and the end
    of the nodes' startup.log, where each was written."""
    parts = [(stdout or b"").decode()[-1000:], (stderr or b"").decode()[-2000:]]
    summary = out / "run.json"
    if summary.is_file():
        run = json.loads(summary.read_text())
        nodes = ("controller", "drive", "logger")
        parts.append(json.dumps({k: (run.get(k) or {}).get("reason") for k in nodes}))
        parts.append(json.dumps({k: run.get(k) for k in ("return_codes", "problems")}))
    startup = out / "startup.log"
    if startup.is_file():
        parts.append(startup.read_text(errors="replace")[-2000:])
    return "\n".join(parts)


def bridge_run(ns, out: Path, *args: str, timeout: float) -> dict:
    """`pals bridge run ARGS` in the namespace; asserts it exited 0 (saying why not) and returns
    its run.json."""
    p = ns.pals(*args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stdout, stderr = p.communicate(timeout=timeout)
    assert p.returncode == 0, run_failure(stdout, stderr, out)
    return json.loads((out / "run.json").read_text())


def test_bridge_run_lockstep_three_processes_then_report(ns, tmp_path):
    out = tmp_path / "run"
    run = bridge_run(ns, out, *run_args(out, 1, *BUS, *formats(".mcap", ".blf")), timeout=120)
    # the logger and the drive were stopped by SIGINT and exited 0 with their files finalised
    assert run["return_codes"] == {"logger": 0, "drive": 0, "controller": 0}
    assert run["controller"]["counts"]["enabled_cycles"] == 200
    assert run["controller"]["counts"]["missing_tpdo_cycles"] == 0
    from can_bridge.logfiles import load_log

    for name in ("bus.mcap", "bus.blf"):
        loaded = load_log(str(out / name))
        assert not loaded.warnings, loaded.warnings
        assert len(loaded.topics["/rig/road"]) >= 200
    assert run["logger"]["rejects"]["unknown_id"] == 0


@pytest.mark.parametrize("scheme", ["torque", "position"])
def test_bridge_run_rig_plant_hinf_three_processes(ns, tmp_path, scheme):
    """The rig model (default compiled engine) and the H-inf scheme as three processes in
    lockstep: every cycle controlled, the drive says which engine ran, the log reports."""
    pytest.importorskip("pydrake")
    out = tmp_path / "run"
    run = bridge_run(
        ns,
        out,
        "bridge",
        "run",
        "--scheme",
        scheme,
        "--duration",
        "1",
        "--out",
        str(out),
        *BUS,
        "--format",
        ".mcap",
        timeout=180,
    )
    assert run["drive"]["plant_engine"] == "compiled"
    assert run["controller"]["counts"]["enabled_cycles"] == 200
    assert run["controller"]["counts"]["missing_tpdo_cycles"] == 0
    assert run["drive"]["counts"]["quick_stops"] == 0
    r = subprocess.run(
        [sys.executable, "-m", "pals_cli.main", "report", str(out / "bus.mcap"), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    text = json.dumps(doc)
    assert "sprung_acceleration_rms_m_s2" in text


def test_kill9_controller_drive_quick_stops_within_3_periods_and_says_so(ns, tmp_path, capsys):
    rate = 50
    period = 1.0 / rate
    d, cap, logger, drive, ctl = start_enabled(ns, tmp_path, rate, 60.0)
    ctl.kill()  # SIGKILL: no shutdown sequence, no last frame
    ctl.wait()
    time.sleep(0.5)
    stop_all(drive, logger)
    msgs = frames_of(cap)
    t_last_cmd = max(m.timestamp for m in msgs if m.arbitration_id == 0x201)
    emcy = [m for m in msgs if m.arbitration_id == 0x081 and m.timestamp > t_last_cmd]
    assert emcy, "no EMCY after the controller died"
    code = CODEC.decode(0x081, emcy[0].data)["emcy_error_code"]
    assert code in (0x8130, 0x8250)
    delay = emcy[0].timestamp - t_last_cmd
    with capsys.disabled():
        print(
            f"\n  kill -9 controller at {rate} Hz: EMCY 0x{int(code):04X} "
            f"{delay * 1e3:.1f} ms = {delay / period:.2f} periods after the last RPDO1"
        )
    assert delay <= 3 * period, delay
    # the drive's summary (it was stopped with SIGINT) says quick stop, zero torque since
    drive_summary = json.loads((d / "drive.json").read_text())
    assert drive_summary["cia402_state"] == "quick_stop_active"
    assert drive_summary["quick_stop_reason"] == "controller_lost"


def test_kill9_drive_controller_stops_within_heartbeat_timeout(ns, tmp_path, capsys):
    # the drive's own quick stop is not under test here: a generous SYNC timeout
    d, cap, logger, drive, ctl = start_enabled(
        ns, tmp_path, 50, 60.0, drive_extra=("--sync-timeout", "1")
    )
    t_kill = time.time()
    drive.kill()
    drive.wait()
    ctl.communicate(timeout=20)
    time.sleep(0.3)
    stop_all(logger)
    assert ctl.returncode == 3
    summary = json.loads((d / "ctl.json").read_text())
    assert "TPDOs missing" in summary["reason"] or "heartbeat" in summary["reason"]
    msgs = frames_of(cap)
    stops = [
        m
        for m in msgs
        if m.arbitration_id == 0x201
        and m.timestamp >= t_kill
        and CODEC.decode(0x201, m.data)["controlword"] == 0x02
    ]
    assert stops, "controller sent no quick stop"
    delay = stops[0].timestamp - t_kill
    with capsys.disabled():
        print(
            f"\n  kill -9 drive: controller quick stop {delay * 1e3:.1f} ms after the kill "
            f"(heartbeat timeout 350 ms): {summary['reason']}"
        )
    assert delay < 0.35


ATTACKER = textwrap.dedent("""
    import random, sys, time, can
    from can_bridge.bus import RigCodec
    codec = RigCodec()
    bus = can.Bus(interface="udp_multicast", channel="239.74.163.2")
    t_end = time.monotonic() + float(sys.argv[1])
    open(sys.argv[2], "w").write("ready")
    rnd = random.Random(1)
    # a second node spoofing RPDO1 with out-of-range targets (in-range over-slew spoofs, which
    # CAN cannot tell from the controller's, are clamped: tests/test_bridge_virtual.py)
    spoofs = [codec.frame(0x201, {"controlword": 0x0F, "target_torque_Nm": tq,
                                  "target_lss_angle_rad": ang})
              for tq, ang in ((90.0, 50.0), (-90.0, 0.0), (0.0, -50.0))]
    flood = can.Message(arbitration_id=0x000, data=bytes(8), is_extended_id=False)
    n = 0
    t = time.monotonic()
    next_rand = next_spoof = t
    import signal
    stop = []
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    while not stop:
        t = time.monotonic()
        if t > t_end:
            break
        bus.send(flood); n += 1                      # highest priority id, every ~0.3 ms
        if t >= next_rand:                           # random id and payload every 0.5 ms
            # random ids, and the TPDO ids the controller consumes; not the drive's RPDOs or NMT:
            # CAN has no authentication, so a random valid controlword or NMT stop really does
            # disable the drive (safe, but it would end the run this test measures)
            fid = rnd.choice([rnd.randrange(0x001, 0x800), 0x181, 0x182, 0x281])
            if fid in (0x201, 0x301):
                fid = 0x7FF
            data = bytes(rnd.randrange(256) for _ in range(rnd.randrange(9)))
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False)); n += 1
            next_rand += 0.0005
        if t >= next_spoof:                          # spoofed RPDO1 every 1 ms
            bus.send(spoofs[n % 3]); n += 1
            next_spoof += 0.001
        time.sleep(0.0003)
    print(n)
""")


def test_hostile_traffic_during_realtime_run(ns, tmp_path, capsys):
    cap = tmp_path / "cap.log"
    logger = ns.pals(*logger_args(cap, tmp_path))
    wait_for(tmp_path / "log.ready")
    # wall-clock watchdog 0.3 s (the SYNC-counted RPDO timeout of 3 periods still applies), and
    # the controller's TPDO timeout as long (15 periods): on 2 cores the flood's process starves
    # the nodes for tens of ms now and then (stalls of ~100 ms seen under other load), and what
    # this test measures is rejection and counting (the timeouts have their own tests)
    drive = ns.pals(*drive_args(tmp_path, 50, *RT, "--sync-timeout", "0.3"))
    wait_for(tmp_path / "drive.ready")
    # the attack runs through the whole controlled run, enabling sequence included
    attacker = ns.python(ATTACKER, "60", str(tmp_path / "attack.ready"))
    wait_for(tmp_path / "attack.ready")
    ctl = ns.pals(*controller_args(tmp_path, 50, 3, *RT, "--tpdo-timeout-periods", "15"))
    ctl.communicate(timeout=60)
    attacker.send_signal(signal.SIGINT)
    out, err = attacker.communicate(timeout=30)
    time.sleep(0.2)
    stop_all(drive, logger)
    c = json.loads((tmp_path / "ctl.json").read_text())
    d = json.loads((tmp_path / "drive.json").read_text())
    lg = json.loads((tmp_path / "log.json").read_text())
    with capsys.disabled():
        print(
            f"\n  hostile: {int(out)} attack frames; controller exit {c['exit_code']} "
            f"({c['reason']}), overruns {c['counts']['overruns']}, skipped slots "
            f"{c['counts']['skipped_slots']}, SYNC lateness p99 "
            f"{(c['sync_lateness_s']['p99'] or 0) * 1e3:.2f} ms; drive rejects "
            f"bad_length {d['counts']['bad_length']} unknown_id {d['counts']['unknown_id']}, "
            f"clamped {d['clamped']}; logger rejects {lg['rejects']}; controller implausible "
            f"{c['implausible_tpdo_by_reason']}, duplicates {c['counts']['duplicate_tpdo']}"
        )
        print("  drive:", json.dumps(d["counts"]), d["quick_stop_reason"])
    assert c["exit_code"] == 0, json.dumps([c["reason"], c["counts"], d], default=str)
    assert c["counts"]["implausible_tpdo"] > 0  # spoofed TPDOs were not acted upon
    assert d["counts"]["bad_length"] > 0 and d["counts"]["unknown_id"] > 0
    assert d["counts"]["rpdo1_out_of_range"] > 0 and d["counts"]["rpdo1_extra_in_period"] == 0
    assert lg["rejects"]["bad_length"] > 0
    # the drive never applied more than its peak torque, whatever was spoofed (the capture
    # cannot tell: the attacker also spoofs drive TPDOs)
    assert d["max_applied_torque_Nm"] <= 7.5 * 0.51 + 1e-9


def test_fast_receive_path_gives_python_cans_frames_and_timestamps(ns):
    code = r"""
import can, time
from can_bridge.bus import FastMulticastBus, make_bus
fast, slow = make_bus("udp_multicast", None), make_bus("udp_multicast", None, fast_receive=False)
tx = make_bus("udp_multicast", None, fast_receive=False)
assert isinstance(fast, FastMulticastBus) and not isinstance(slow, FastMulticastBus)
sent = [can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True),
        can.Message(arbitration_id=0x201, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=0x40, is_error_frame=True, dlc=0, is_extended_id=False)]
for m in sent:
    tx.send(m)
time.sleep(0.2)
assert fast.recv(0.0) is not None
a = [fast.recv(0.5) for _ in sent[1:]]
b = [slow.recv(0.5) for _ in sent]
assert fast.recv(0.0) is None and fast.recv(0.01) is None   # nothing more: timeouts honoured
keys = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "data",
        "is_fd")
for x, y in zip(a, b[1:]):
    assert all(getattr(x, k) == getattr(y, k) for k in keys), (x, y)
    assert abs(x.timestamp - y.timestamp) < 1e-3 and x.timestamp > 1e9   # kernel receive time
print("ok", len(a))
for bus in (fast, slow, tx):
    bus.shutdown()
"""
    p = ns.python(code)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0 and out.decode().startswith("ok 4"), err.decode()[-2000:]


def test_a_node_does_not_receive_its_own_frames_and_others_receive_them(ns):
    code = r"""
import can, socket, time
from can_bridge.bus import drop_own_frames, make_bus
own_ids = (0x000, 0x080, 0x181, 0x7FF)
node = make_bus("udp_multicast", None, own_ids=own_ids)
other = make_bus("udp_multicast", None)
sent = []
for fid in (0x000, 0x001, 0x07F, 0x080, 0x0FF, 0x181, 0x182, 0x7FF):
    for ext in (False, True):
        sent.append(can.Message(arbitration_id=fid, data=bytes(8), is_extended_id=ext))
sent.append(can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=8, is_extended_id=False))
for m in sent:
    node.send(m)
    time.sleep(0.001)
raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)   # this host only
raw.sendto(b"\x8b\xa9timestamp", ("239.74.163.2", node._multicast.port))   # no python-can layout
time.sleep(0.2)
def drain(bus):
    got = []
    while True:
        try:
            m = bus.recv(0.2)
        except can.CanOperationError:
            got.append("unpack error")
            continue
        if m is None:
            return got
        got.append((m.arbitration_id, m.is_extended_id, m.is_remote_frame))
mine, theirs = drain(node), drain(other)
expect = [(m.arbitration_id, m.is_extended_id, m.is_remote_frame) for m in sent]
dropped = [e for e in expect if e[0] in own_ids and not e[1] and not e[2]]
assert theirs == expect + ["unpack error"], theirs
assert mine == [e for e in expect if e not in dropped] + ["unpack error"], mine
assert len(dropped) == 4
assert drop_own_frames(can.Bus(interface="virtual", channel="x"), own_ids) is False
print("ok", len(mine), len(theirs))
for bus in (node, other):
    bus.shutdown()
"""
    p = ns.python(code)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0 and out.decode().startswith("ok 14 18"), err.decode()[-2000:]


#: Table III's rows for the 2 Hz harmonic road (the paper gives the motoring peak for the bump
#: and the sweep only): RMS of the sprung acceleration and of the deflection, mean PMSM power
#: in motoring, generating and in total
TABLE3_HARMONIC = (
    "sprung_acceleration_rms_m_s2",
    "suspension_deflection_rms_mm",
    "power_motoring_mean_W",
    "power_generating_mean_W",
    "power_total_mean_W",
)


def pals_report(path: Path, window: str) -> dict:
    r = subprocess.run(
        [sys.executable, "-m", "pals_cli.main", "report", str(path), "--window", window, "--json"],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)["logs"][0]


def bridge_and_simulate(ns, tmp_path: Path, scheme: str, duration: float) -> tuple[Path, Path]:
    """`pals bridge run --lockstep` (three processes on udp_multicast) and `pals simulate` of the
    same case; returns (the run's directory, the simulate MCAP)."""
    out = tmp_path / "run"
    bridge_run(
        ns,
        out,
        "bridge",
        "run",
        "--lockstep",
        "--scheme",
        scheme,
        "--road",
        "harmonic",
        "--duration",
        str(duration),
        "--out",
        str(out),
        *BUS,
        timeout=300,
    )
    sim = tmp_path / "sim.mcap"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pals_cli.main",
            "simulate",
            "--scheme",
            scheme,
            "--road",
            "harmonic",
            "--duration",
            str(duration),
            "--out",
            str(sim),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    return out, sim


def test_bridge_log_and_simulate_on_one_time_axis_position_scheme(ns, tmp_path, capsys):
    """Both logs put t = 0 at the road's start, so `pals report --window 1:3` of each measures
    the same two seconds; Table III's metrics agree within 2 %. The lockstep log also keeps the
    declared 100 ms heartbeat cycle in its controlled time."""
    pytest.importorskip("pydrake")
    duration = 3.0
    out, sim = bridge_and_simulate(ns, tmp_path, "position", duration)
    bus = pals_report(out / "bus.log", "1:3")
    ref = pals_report(sim, "1:3")
    assert bus["window_s"] == ref["window_s"] == [1.0, 3.0]
    diff = {
        k: 100 * abs(bus["metrics"][k] - ref["metrics"][k]) / abs(ref["metrics"][k])
        for k in TABLE3_HARMONIC
    }
    with capsys.disabled():
        print(
            "\n  window 1:3, bus.log vs simulate [%]: "
            + ", ".join(f"{k} {v:.2f}" for k, v in diff.items())
        )
    assert all(v <= 2.0 for v in diff.values()), (diff, bus["metrics"], ref["metrics"])
    # before: the bus log counted from its first frame (boot-up), 1.8 s ahead of the road
    msgs = frames_of(out / "bus.log")
    assert msgs[0].arbitration_id == 0x080 and msgs[0].timestamp == 0.0
    hb = {
        n: [m.timestamp for m in msgs if m.arbitration_id == 0x700 + n and m.timestamp < duration]
        for n in (1, 2)
    }
    assert {n: len(t) for n, t in hb.items()} == {1: 30, 2: 30}, hb
    assert all(abs(b - a - 0.1) < 1e-6 for t in hb.values() for a, b in zip(t, t[1:])), hb
    run = json.loads((out / "run.json").read_text())
    assert run["logger"]["startup"]["frames"] > 0 and run["logger"]["road_started"]
    # the logger process's last progress report (what `pals bridge run` shows on a terminal):
    # the controlled cycles and the shutdown cycles after them, every frame of the bus files
    progress = json.loads((out / "logger.progress").read_text())
    assert (
        progress["started"]
        and progress["frames"] == run["logger"]["frames"] + run["logger"]["startup"]["frames"]
    )
    assert 600 <= progress["cycles"] <= 610
    assert progress["controlled_s"] == pytest.approx(progress["cycles"] * 0.005)


def test_bridge_log_and_simulate_on_one_time_axis_torque_scheme(ns, tmp_path, capsys):
    """The torque scheme's power changes sign within a SYNC period (the held torque against the
    moving speed), so its mean powers depend on the sampling: `pals simulate` logs at 1 kHz, the
    bus at the 200 Hz SYNC. The simulate log is read at the SYNC instants here; the bus log
    through `pals report --window 1:3` as in the position case."""
    pytest.importorskip("pydrake")
    from analysis.metrics import compute_metrics
    from can_bridge.equivalence import sync_sampled_topics

    duration = 3.0
    out, sim = bridge_and_simulate(ns, tmp_path, "torque", duration)
    bus = pals_report(out / "bus.log", "1:3")
    ref, window = compute_metrics(
        sync_sampled_topics(sim, 0.005, duration + 0.005), current_limit_A=7.5, window=(1.0, 3.0)
    )
    assert bus["window_s"] == list(window) == [1.0, 3.0]
    # the total mean is the difference of the motoring and generating parts: on this window
    # they nearly cancel (+24 / -39 W), so its deviation is taken against their sum of magnitudes
    power_scale = abs(ref["power_motoring_mean_W"]) + abs(ref["power_generating_mean_W"])
    scale = {k: abs(ref[k]) for k in TABLE3_HARMONIC} | {"power_total_mean_W": power_scale}
    diff = {k: 100 * abs(bus["metrics"][k] - ref[k]) / scale[k] for k in TABLE3_HARMONIC}
    with capsys.disabled():
        print(
            f"\n  total mean: bus {bus['metrics']['power_total_mean_W']:.3f} W, simulate "
            f"{ref['power_total_mean_W']:.3f} W"
            "\n  torque, window 1:3, bus.log vs simulate at the SYNC instants [%]: "
            + ", ".join(f"{k} {v:.2f}" for k, v in diff.items())
        )
    assert all(v <= 2.0 for v in diff.values()), (diff, bus["metrics"], ref)


def test_a_lockstep_run_keeps_pace_with_its_logger_and_logs_every_cycle(ns, tmp_path):
    """A lockstep run goes as fast as its nodes, and the logger (no real-time priority) can fall
    behind them: the controller holds its SYNCs while the logger is more than --pace-lag SYNCs
    behind, so the run's logs hold every SYNC it sent. (Unpaced, a 200 s run at 18x real time
    logged 144 s: the receive buffer overflowed.) A lag of 10 makes it wait for the logger's
    progress reports (at most every 10 ms, or 2048 frames, or a flush)."""
    out = tmp_path / "run"
    args = run_args(out, 5, *BUS, *formats(".mcap", ".log", ".blf"), "--pace-lag", "10")
    run = bridge_run(ns, out, *args, timeout=600)
    ctl, lg = run["controller"], run["logger"]
    sent, pace = ctl["counts"]["syncs_sent"], ctl["pace"]
    logged = lg["per_id"]["0x080"] + lg["startup"]["per_id"]["0x080"]
    assert run["problems"] == [] and logged == sent and lg["sync_cycles"] == 1004, (logged, pace)
    assert pace["waits"] >= 1 and pace["max_lag_syncs"] == 10 and pace["gave_up"] is None, pace
    print(f"\n  lockstep 5 s, pace lag 10: {ctl['cycles_per_s'] / 200:.1f}x real time, {pace}")
