"""The bridge nodes in one process on python-can's ``virtual`` bus (threads), and by hand.

Each test states a CiA 301 / CiA 402 fact of the bus and checks it on the frames: one period of
command latency, quick stop + EMCY on a lost controller, clamps on spoofed commands, recovery
from bus-off without stale commands, the controller stopping when the drive goes silent.
"""

from __future__ import annotations

import itertools
import threading
import time

import can
import pytest
from bridge_nodes import formats, run_args
from click.testing import CliRunner

from can_bridge.bus import FaultyBus, RigCodec, make_bus
from can_bridge.cia402 import MODE_TORQUE, CommandLimits, EmcyCode, State, state_of_statusword
from can_bridge.controller_node import (
    EXIT_OK,
    EXIT_SAFETY,
    ControllerConfig,
    ControllerNode,
    DeflectionRateLaw,
)
from can_bridge.drive_node import (
    DRIVE_EMCY,
    RIG_TPDO1,
    RPDO1,
    RPDO2,
    TPDO1,
    DriveConfig,
    DriveNode,
    InertiaPlant,
)

CODEC = RigCodec()
_chan = itertools.count()


class RecordingPlant(InertiaPlant):
    """InertiaPlant that records the command of every step with the SYNC's rig counter."""

    def __init__(self):
        super().__init__()
        self.node = None
        self.applied: list[tuple[int, int, float, float]] = []  # (counter, mode, torque, angle)

    def step(self, dt_s, mode, target_torque_Nm, target_lss_angle_rad):
        counter = (self.node.rig_counter - 1) % 256 if self.node is not None else -1
        self.applied.append((counter, mode, target_torque_Nm, target_lss_angle_rad))
        return super().step(dt_s, mode, target_torque_Nm, target_lss_angle_rad)


class Rig:
    """Drive thread + controller on a private virtual channel."""

    def __init__(self, drive_cfg: DriveConfig | None = None, plant=None):
        self.channel = f"pals-test-{next(_chan)}"
        self.plant = plant or RecordingPlant()
        self.dbus = make_bus("virtual", self.channel)
        self.drive = DriveNode(self.dbus, self.plant, drive_cfg or DriveConfig(sync_timeout_s=1.0))
        if isinstance(self.plant, RecordingPlant):
            self.plant.node = self.drive
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.drive.run, args=(self.stop,), daemon=True)
        self.buses = [self.dbus]

    def bus(self):
        b = make_bus("virtual", self.channel)
        self.buses.append(b)
        return b

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5)
        for b in self.buses:
            b.shutdown()


def run_controller(rig: Rig, law=None, bus=None, **cfg) -> tuple:
    cfg.setdefault("timing", "lockstep")
    cfg.setdefault("duration_s", 0.5)
    trace: list = []
    node = ControllerNode(
        bus or rig.bus(), law or DeflectionRateLaw(), ControllerConfig(**cfg), trace=trace
    )
    return node.run(), trace, node


# -- whole-system runs -----------------------------------------------------------------------


def test_lockstep_run_enables_controls_and_shuts_down():
    with Rig() as rig:
        res, trace, _ = run_controller(rig, duration_s=1.0)
        time.sleep(0.05)
    assert res.exit_code == EXIT_OK, res.reason
    assert res.counts["enabled_cycles"] == 200 == len(trace)
    assert res.counts["missing_tpdo_cycles"] == 0 and res.counts["duplicate_tpdo"] == 0
    # the plant ran exactly while enabled plus the shutdown cycles, always with legal commands
    assert 200 <= rig.drive.counts["plant_steps"] <= 205
    # the clean end: shutdown (torque off), then NMT pre-operational
    assert rig.drive.sm.state == State.READY_TO_SWITCH_ON
    assert rig.drive.nmt_drive.state.name == "PRE_OPERATIONAL"
    # the enabling sequence was the standard one: transitions 1, 2, 3, 4
    assert rig.drive.sm.transitions[:4] == [1, 2, 3, 4]


class CounterLaw:
    """Commands a torque that encodes which TPDO it was computed from (its rig counter)."""

    mode = MODE_TORQUE

    def reset(self):
        pass

    def step(self, y):
        return 0.01 * (int(y["rig_io_sample_counter"]) % 50), 0.0


def test_command_computed_from_sync_k_acts_from_sync_k_plus_1():
    plant = RecordingPlant()
    # slew limit out of the way: this test is about timing only
    cfg = DriveConfig(sync_timeout_s=1.0, limits=CommandLimits(torque_slew_Nm_per_s=1e6))
    with Rig(cfg, plant) as rig:
        res, trace, _ = run_controller(rig, law=CounterLaw(), duration_s=0.3)
    assert res.exit_code == EXIT_OK
    by_counter = {int(t["y"]["rig_io_sample_counter"]): t["target_torque_Nm"] for t in trace}
    checked = 0
    for counter, mode, torque, _ in plant.applied:
        prev = (counter - 1) % 256
        if prev in by_counter and counter in by_counter:
            # what the plant applies after SYNC with counter c is the command computed from the
            # TPDO of SYNC c-1 (quantized by the DBC: 0.002866 N*m per unit)
            assert torque == pytest.approx(by_counter[prev], abs=0.0015), counter
            assert torque != pytest.approx(by_counter[counter], abs=0.0015) or by_counter[
                prev
            ] == pytest.approx(by_counter[counter], abs=0.0015)
            checked += 1
    assert checked >= 50


def test_drive_silent_controller_stops_within_heartbeat_timeout():
    # (the drive's own quick stop is not under test: threads share the GIL, so a generous timeout)
    with Rig(DriveConfig(period_s=0.01, sync_timeout_s=0.5)) as rig:
        stopper = threading.Timer(0.6, rig.stop.set)
        stopper.start()
        t0 = time.monotonic()
        res, _, node = run_controller(
            rig, timing="realtime", rate_hz=100, duration_s=5.0, heartbeat_timeout_s=0.35
        )
        stopped_after = time.monotonic() - t0 - 0.6
    assert res.exit_code == EXIT_SAFETY
    assert "TPDOs missing" in res.reason or "heartbeat" in res.reason
    assert stopped_after < 0.35, stopped_after


def test_node_reboot_mid_run_stops_controller():
    with Rig() as rig:
        hostile = rig.bus()
        threading.Timer(
            0.3,
            lambda: hostile.send(
                can.Message(arbitration_id=0x000, data=bytes([0x81, 1]), is_extended_id=False)
            ),
        ).start()
        res, _, _ = run_controller(rig, timing="realtime", rate_hz=100, duration_s=3.0)
    assert res.exit_code == EXIT_SAFETY
    assert "rebooted" in res.reason or "left operation enabled" in res.reason
    assert res.counts["node_reboots"] >= 1 or "left operation enabled" in res.reason


def test_hostile_traffic_rejected_clamped_counted_and_loop_continues():
    plant = RecordingPlant()
    limits = CommandLimits(torque_slew_Nm_per_s=200.0)  # 2 N*m per 10-ms period
    # (threads share the GIL with the flood: the wall-clock quick stop is not under test here)
    with Rig(DriveConfig(period_s=0.01, limits=limits, sync_timeout_s=0.2), plant) as rig:
        hostile = rig.bus()
        stop = threading.Event()
        sent = {"n": 0}

        def attack():
            frames = [
                can.Message(
                    arbitration_id=0x000, data=bytes(8), is_extended_id=False
                ),  # flood, bad length
                can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
                can.Message(arbitration_id=RPDO1, data=b"\x0f\x00\x00", is_extended_id=False),
                can.Message(arbitration_id=0x1ABCDEF, data=b"\x00", is_extended_id=True),
                can.Message(arbitration_id=RPDO1, is_remote_frame=True, is_extended_id=False),
                # spoofed RPDO1: enable operation, 93 N*m target (24x the drive's peak torque)
                CODEC.frame(
                    RPDO1,
                    {"controlword": 0x0F, "target_torque_Nm": 93.0, "target_lss_angle_rad": 100.0},
                ),
                # spoofed RPDO1s in range but alternating: over-slew, beyond the peak torque
                CODEC.frame(
                    RPDO1,
                    {"controlword": 0x0F, "target_torque_Nm": 5.0, "target_lss_angle_rad": 0.0},
                ),
                CODEC.frame(
                    RPDO1,
                    {"controlword": 0x0F, "target_torque_Nm": -5.0, "target_lss_angle_rad": 0.0},
                ),
                CODEC.frame(RPDO2, {"mode_of_operation": 3}),  # no such mode
            ]
            i = 0
            while not stop.is_set():
                hostile.send(frames[i % len(frames)])
                sent["n"] += 1
                i += 1
                time.sleep(0.0003)

        def attack_once_enabled():
            # in-range spoofs carry "enable operation": started before enabling, they would
            # (legitimately: CAN has no authentication) keep the drive from being enabled
            while not rig.drive.sm.torque_enabled and not stop.is_set():
                time.sleep(0.001)
            attack()

        t = threading.Thread(target=attack_once_enabled, daemon=True)
        t.start()
        try:
            # realtime: the spoofed RPDO1s arriving after the controller's own in a period are
            # the ones the drive latches
            res, _, _ = run_controller(rig, timing="realtime", rate_hz=100, duration_s=1.0)
        finally:
            stop.set()
            t.join()
    assert res.exit_code == EXIT_OK, res.reason
    # the loop kept its period (threads share the GIL with the flood here; the process test in
    # test_bridge_netns.py reports the real figure)
    # (a flood thread sleeping 0.3 ms between frames in the same interpreter costs a loaded CI
    # machine up to a fifth of the slots; most must still be kept)
    assert res.counts["skipped_slots"] <= 30
    c = rig.drive.counts
    assert c["bad_length"] > 0 and c["unknown_id"] > 0 and c["extended_id"] > 0
    assert c["non_data"] > 0 and c["bad_mode"] > 0 and c["rpdo1_extra_in_period"] > 0
    assert c["rpdo1_out_of_range"] > 0
    assert rig.drive.guard.counts["torque_range"] > 0 and rig.drive.guard.counts["torque_slew"] > 0
    # the drive never applied an out-of-range or over-slew torque
    dt = rig.drive.cfg.period_s
    prev = 0.0
    for _, mode, torque, _ in plant.applied:
        assert abs(torque) <= limits.max_torque_Nm + 1e-9
        # torque OFF (disable at the end of the run, quick stop) is immediate by design; every
        # other change, including the first step after enabling, is slew-limited
        if torque != 0.0:
            assert abs(torque - prev) <= limits.torque_slew_Nm_per_s * dt + 1e-9
        prev = torque
    assert sent["n"] > 100


def _bus_off_scenario():
    # drive deadline 0.1 s: inside the 0.15 s outage, yet above the in-process stalls
    # (threads sharing one GIL) that a loaded machine shows now and then
    with Rig(DriveConfig(period_s=0.01, sync_timeout_s=0.1)) as rig:
        fb = FaultyBus(rig.bus())
        threading.Timer(0.5, fb.bus_off).start()
        threading.Timer(0.65, fb.recover).start()
        threading.Timer(1.0, lambda: fb.inject_errors(3)).start()
        res, trace, _ = run_controller(
            rig, bus=fb, timing="realtime", rate_hz=100, duration_s=1.5, heartbeat_timeout_s=0.35
        )
    return res, fb, rig


def test_bus_off_recovery_sends_no_stale_commands_and_reenables():
    # Up to 3 runs: a GIL stall of the in-process nodes can trip a wall-clock deadline outside
    # the outage under test (the run then ends in the safe state, exit 3); a run that completes
    # must meet every assertion below, and three stalled runs in a row fail the test.
    for _ in range(3):
        res, fb, rig = _bus_off_scenario()
        if res.exit_code == EXIT_OK:
            break
    assert res.exit_code == EXIT_OK, res.reason
    assert res.counts["bus_off"] == 1 and res.counts["bus_off_cycles"] > 0
    assert fb.stale_sent == 0  # nothing from before / during the outage went out
    assert res.counts["tx_errors"] >= 3
    # the drive quick-stopped during the outage (it lost its controller) and was re-enabled
    assert rig.drive.counts["quick_stops"] >= 1 and res.counts["reenables"] >= 1


def test_faulty_bus_would_send_stale_frames_without_a_flush():
    """The wrapper itself: a node that does not flush gets its queued frames sent late."""
    ch = f"pals-test-{next(_chan)}"
    a, b = make_bus("virtual", ch), make_bus("virtual", ch)
    try:
        fb = FaultyBus(a, tx_queue_len=2)
        fb.bus_off()
        fb.send(can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False))
        fb.send(can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False))
        with pytest.raises(can.CanOperationError):
            fb.send(can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False))
        assert fb.recv(0.01).is_error_frame
        fb.recover()
        assert fb.stale_sent == 2 and b.recv(0.1).arbitration_id == 0x201
    finally:
        a.shutdown()
        b.shutdown()


# -- the drive by hand (deterministic timing) --------------------------------------------------


class ListBus:
    def __init__(self):
        self.sent: list[can.Message] = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def recv(self, timeout=None):
        return None

    def flush_tx_buffer(self):
        pass


def frame(fid, **values):
    return CODEC.frame(fid, values)


def enabled_drive(period=0.005, **cfg):
    bus = ListBus()
    d = DriveNode(bus, InertiaPlant(), DriveConfig(period_s=period, **cfg))
    t = 0.0
    d.poll(t)
    d.handle(frame(0x000, nmt_command=1, nmt_node_id=0), t)
    d.handle(frame(RPDO2, mode_of_operation=10), t)
    for cw in (0x06, 0x07, 0x0F):
        d.handle(frame(RPDO1, controlword=cw, target_torque_Nm=0.0, target_lss_angle_rad=0.0), t)
        t += period
        d.handle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), t)
    assert d.sm.state == State.OPERATION_ENABLED
    return d, bus, t


def sent_emcy(bus):
    return [
        CODEC.decode(DRIVE_EMCY, m.data)["emcy_error_code"]
        for m in bus.sent
        if m.arbitration_id == DRIVE_EMCY
    ]


def last_state(bus):
    sw = [CODEC.decode(TPDO1, m.data)["statusword"] for m in bus.sent if m.arbitration_id == TPDO1]
    return state_of_statusword(int(sw[-1]))


def test_rpdo_timeout_after_three_sync_periods_quick_stop_and_emcy():
    d, bus, t = enabled_drive()
    for k in range(2):
        t += 0.005
        d.handle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), t)
        assert d.sm.state == State.OPERATION_ENABLED and sent_emcy(bus) == []
    t += 0.005
    d.handle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), t)
    assert d.sm.state == State.QUICK_STOP_ACTIVE
    assert sent_emcy(bus) == [EmcyCode.RPDO_TIMEOUT]
    assert last_state(bus) == State.QUICK_STOP_ACTIVE  # said so on the bus in the same cycle
    assert d.applied[1] == 0.0
    # a late RPDO1 with enable operation does not resume torque; disable voltage clears + EMCY 0
    d.handle(frame(RPDO1, controlword=0x0F, target_torque_Nm=1.0, target_lss_angle_rad=0.0), t)
    d.handle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), t + 0.005)
    assert d.sm.state == State.QUICK_STOP_ACTIVE and d.applied[1] == 0.0
    d.handle(frame(RPDO1, controlword=0x00, target_torque_Nm=0.0, target_lss_angle_rad=0.0), t)
    d.handle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), t + 0.01)
    assert d.sm.state == State.SWITCH_ON_DISABLED and sent_emcy(bus)[-1] == EmcyCode.NO_ERROR


def test_no_sync_at_all_quick_stop_within_three_periods_of_wall_clock():
    d, bus, t = enabled_drive(period=0.005)
    d.poll(t + 0.0124)  # 2.5 periods after the last valid RPDO1: still running
    assert d.sm.state == State.OPERATION_ENABLED
    d.poll(t + 0.0126)
    assert d.sm.state == State.QUICK_STOP_ACTIVE
    assert sent_emcy(bus) == [EmcyCode.HEARTBEAT_OR_LIFEGUARD]


def test_rpdo_latched_at_next_sync_not_on_arrival():
    d, bus, t = enabled_drive()
    d.handle(frame(RPDO1, controlword=0x0F, target_torque_Nm=0.5, target_lss_angle_rad=0.0), t)
    assert d.applied[1] == 0.0  # arrived, not yet latched
    d.handle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), t + 0.005)
    assert d.applied[1] == pytest.approx(0.5, abs=0.002)


def test_bad_length_rpdo_rejected_with_inhibited_emcy():
    d, bus, t = enabled_drive()
    for i in range(50):
        d.handle(
            can.Message(arbitration_id=RPDO1, data=b"\x0f\x00", is_extended_id=False), t + i * 1e-3
        )
    assert d.counts["bad_length"] == 50
    assert sent_emcy(bus) == [EmcyCode.PDO_LENGTH]  # inhibit time 100 ms: one EMCY in 50 ms


def test_nmt_stop_with_torque_on_quick_stops():
    d, bus, t = enabled_drive()
    d.handle(frame(0x000, nmt_command=2, nmt_node_id=1), t)
    assert d.sm.state == State.QUICK_STOP_ACTIVE
    assert d.nmt_drive.state.name == "STOPPED"


def test_tpdos_only_when_operational_and_rig_counter_wraps():
    bus = ListBus()
    d = DriveNode(bus, InertiaPlant(), DriveConfig())
    d.poll(0.0)
    d.handle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), 0.0)
    assert not [m for m in bus.sent if m.arbitration_id in (TPDO1, RIG_TPDO1)]
    d.handle(frame(0x000, nmt_command=1, nmt_node_id=2), 0.0)  # start node 2 only
    for k in range(300):
        d.handle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), 0.001 * k)
    counters = [
        CODEC.decode(RIG_TPDO1, m.data)["rig_io_sample_counter"]
        for m in bus.sent
        if m.arbitration_id == RIG_TPDO1
    ]
    assert len(counters) == 300 and counters[255] == 255 and counters[256] == 0
    assert not [m for m in bus.sent if m.arbitration_id == TPDO1]


# -- CLI ---------------------------------------------------------------------------------------


def test_cli_run_virtual_threads_then_report(tmp_path):
    from pals_cli.main import cli

    out = tmp_path / "run"
    r = CliRunner().invoke(cli, run_args(out, 0.5, *formats(".mcap", ".blf")))
    assert r.exit_code == 0, r.output
    assert "100 controlled cycles" in r.output
    from can_bridge.logfiles import load_log

    for name in ("bus.mcap", "bus.blf"):
        loaded = load_log(str(out / name))
        assert len(loaded.topics["/rig/road"]) >= 100
    assert (out / "run.json").exists()


def test_cli_run_rig_plant_engines(tmp_path):
    """`--engine` picks the drive's rig plant; the drive's summary says which one ran, and the
    engines give the same controlled run (the sprung acceleration TPDOs agree to a few bus
    resolutions: the engines integrate the same equations to different accuracies)."""
    pytest.importorskip("pydrake")
    import json

    import numpy as np

    from can_bridge.logfiles import load_log
    from pals_cli.main import cli

    acc = {}
    for engine, expected in [(None, "compiled"), ("symbolic", "symbolic"), ("numba", "numba")]:
        out = tmp_path / expected
        args = [
            "bridge",
            "run",
            "--scheme",
            "torque",
            "--duration",
            "0.3",
            "--out",
            str(out),
            "--format",
            ".mcap",
        ] + (["--engine", engine] if engine else [])
        r = CliRunner().invoke(cli, args)
        assert r.exit_code == 0, r.output
        run = json.loads((out / "run.json").read_text())
        assert run["drive"]["plant_engine"] == expected
        acc[expected] = (
            load_log(str(out / "bus.mcap"))
            .topics["/rig/body"]["sprung_acceleration_m_s2"]
            .to_numpy()
        )
    n = min(len(a) for a in acc.values())
    assert n >= 60 and np.abs(acc["compiled"][:n]).max() > 0.1
    for other in ("symbolic", "numba"):
        np.testing.assert_allclose(acc[other][:n], acc["compiled"][:n], atol=0.01)


def test_default_rig_engine_falls_back_to_drakes_simulator(monkeypatch, caplog):
    pytest.importorskip("pydrake")
    import drake_systems.compiled_stepper as cs
    from analysis.errors import ConfigError
    from pals_cli.bridge_parts import make_plant

    def broken(*a, **k):
        raise OSError("read-only cache directory")

    monkeypatch.setattr(cs, "CompiledRigStepper", broken)
    with caplog.at_level("WARNING"):
        plant = make_plant("rig", "harmonic")
    assert plant.plant_engine == "symbolic" and "compiled plant engine unavailable" in caplog.text
    with pytest.raises(ConfigError, match="compiled plant engine cannot be built"):
        make_plant("rig", "harmonic", engine="compiled")
    with pytest.raises(ConfigError, match="unknown plant engine"):
        make_plant("rig", "harmonic", engine="fast")


@pytest.mark.parametrize(
    "args,needle",
    [
        (
            ["bridge", "run", "--scheme", "torque", "--out", "o", "--engine", "fast"],
            "Invalid value for '--engine'",
        ),
        (
            ["bridge", "controller", "--scheme", "torque", "--rate", "5000"],
            "--rate must be 1..1000",
        ),
        (["bridge", "log", "--interface", "virtual", "--out", "x.txt"], "unknown log format"),
        (
            ["bridge", "drive", "--interface", "nosuch", "--plant", "inertia"],
            "unknown CAN interface",
        ),
        (["bridge", "run", "--scheme", "torque", "--out", "o", "--set", "nope=1"], "nope"),
    ],
)
def test_cli_bad_input_is_one_error_line(args, needle, tmp_path, monkeypatch):
    from pals_cli.main import cli

    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output


# -- equivalence with `pals simulate` ------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("scheme,duration", [("torque", 2.0), ("position", 3.0)])
def test_lockstep_bridge_matches_simulate_within_2_percent(tmp_path, scheme, duration):
    """Same scheme, road and parameters: Table III metrics of the bridge within 2 % of simulate.

    The bridge's samples are the TPDOs (quantized by the schema's scalings); the simulation is
    read at the same SYNC instants.
    """
    pytest.importorskip("pydrake")
    from analysis.roads import parse_road
    from can_bridge.equivalence import (
        compare_metrics,
        controlled_topics,
        quantize_to_bus,
        sync_sampled_topics,
    )
    from can_bridge.run import RunConfig, run_bridge
    from drake_systems.simulate import SimulationConfig, run_simulation
    from pals_cli.bridge_parts import law_for_run, plant_for_run
    from pals_cli.simulate import write_result

    sim = run_simulation(
        SimulationConfig(scheme=scheme, road=parse_road("harmonic"), duration_s=duration + 0.01)
    )
    write_result(sim, tmp_path / "sim.mcap")
    summary = run_bridge(
        RunConfig(
            scheme=scheme,
            road="harmonic",
            duration_s=duration,
            out_dir=str(tmp_path / "br"),
            formats=(".mcap",),
        ),
        plant_factory=plant_for_run,
        law_factory=law_for_run,
    )
    assert summary["exit_code"] == 0, summary["controller"]["reason"]
    sim_topics = sync_sampled_topics(tmp_path / "sim.mcap", 0.005, duration)
    bridge_topics = controlled_topics(tmp_path / "br" / "bus.mcap", 0.005, duration)
    physical = (
        "sprung_acceleration_rms_m_s2",
        "suspension_deflection_rms_mm",
        "iso2631_wk_rms_m_s2",
        "power_total_mean_W",
        "power_motoring_peak_W",
        "iq_peak_A",
        "hss_speed_peak_rad_s",
    )
    raw = compare_metrics(sim_topics, bridge_topics)
    bad = {k: raw[k] for k in physical if raw[k]["diff_percent"] > 2.0}
    assert not bad, bad
    # every metric, the motoring/generating split included (the sign of T_em * omega near zero
    # is where the 2.866 mN*m / 5.62 mA resolution shows), once the simulation is quantized
    quantized = compare_metrics(quantize_to_bus(sim_topics), bridge_topics)
    assert set(quantized) >= set(physical) | {"power_motoring_mean_W", "motoring_fraction"}
    # Position scheme: both drives ramp the CSP target continuously (the bridge's compiled rig
    # plant inside its integrator). The speed overshoot 100 (peak/P95 - 1) is the excess of a
    # ratio near 1, so it magnifies: measured at 3 s, peak/P95 1.0650 vs 1.0635 (0.14 %) is 2.4 %
    # of the overshoot (the same with the simulation at accuracy 1e-6). It gets 5 %, every other
    # metric 2 % (all <= 1.6 %).
    loose = {"hss_speed_overshoot_percent"} if scheme == "position" else set()
    bad = {k: v for k, v in quantized.items() if v["diff_percent"] > (5.0 if k in loose else 2.0)}
    assert not bad, bad
