"""Bridge benchmark over udp_multicast inside a private network namespace (needs root).

Measures and prints (never asserts):

1. 1 kHz real-time soak (``--seconds``, default 20): drive + controller (SCHED_FIFO) + gateway
   logger + a background sender that doubles the rig's bus load. SYNC -> RPDO1 latency p50/p99/max
   as the logger receives them (one receiver's clock for both frames) and as the controller
   measures it (SYNC sent -> RPDO1 sent), SYNC lateness and overruns, frames lost (what each
   sender sent vs what the logger received, by identifier).
2. Lockstep throughput at 200 Hz: controlled cycles per second with the protocol-test plant and
   with the rig plant (its compiled engine in both schemes; Drake's Simulator with the symbolic
   and the numba plant), as a multiple of real time, side by side in one run, with the SYNCs the
   logs hold against those sent and the controller's waits for the logger.
3. ``--equivalence``: ``pals bridge run --lockstep`` vs ``pals simulate``, Table III metrics.
Usage: ``python bench/bench_bridge.py [--seconds 20] [--rate 1000] [--skip-soak] [--equivalence]``
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

from can_bridge.netns import NetworkNamespace

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.append(str(REPO / "tests"))  # after the rest: no shadowing
import bridge_nodes  # noqa: E402  (the node command lines and ready-file wait the tests use)
from bridge_nodes import controller_args, drive_args, logger_args  # noqa: E402

BUS = bridge_nodes.BUS
RT = ["--rt-priority", "50"]

BACKGROUND = textwrap.dedent("""
    import sys, time, json, can
    rate, seconds, out, ready = float(sys.argv[1]), float(sys.argv[2]), sys.argv[3], sys.argv[4]
    bus = can.Bus(interface="udp_multicast", channel="239.74.163.2")
    msg = can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False)
    open(ready, "w").write("ready")
    import signal
    stop = []
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    # bursts once per millisecond (a Python sleep cannot pace single frames at 5 kHz)
    n, t0 = 0, time.perf_counter()
    while not stop:
        t = time.perf_counter()
        if t - t0 >= seconds:
            break
        due = int((t - t0) * rate)
        while n < due:
            bus.send(msg)
            n += 1
        time.sleep(0.001)
    bus.shutdown()
    json.dump({"sent": n}, open(out, "w"))
""")


def bridge(ns: NetworkNamespace, args: list, **kw) -> subprocess.Popen:
    """``pals ARGS`` (a ``bridge`` command line) in the namespace, its stdout discarded
    (summaries go to files)."""
    kw.setdefault("stdout", subprocess.DEVNULL)
    return ns.pals(*args, **kw)


# a ready file the bench waits for: the tests' wait, the bench's timeout, one error line
wait_for = functools.partial(bridge_nodes.wait_for, timeout_s=60.0, error=SystemExit)


def pct(xs, q):
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))] if s else float("nan")


def soak(
    ns: NetworkNamespace,
    tmp: Path,
    rate: float,
    seconds: float,
    sync_timeout: float = 0.05,
    extra_load: float = 1.0,
    plant: str = "inertia",
) -> dict:
    cap = tmp / "soak.log"
    also = ("--rt-priority", "40", "--out", str(tmp / "soak.mcap"))  # and the decoded MCAP
    logger = bridge(ns, logger_args(cap, tmp, *also))
    wait_for(tmp / "log.ready")
    # SYNC timeout 50 ms: a stall of the Python loop must show up as overruns in the figures,
    # not end the soak with a quick stop (the default 2.5 periods = 2.5 ms at 1 kHz)
    timeout = ("--sync-timeout", str(sync_timeout))
    drive = bridge(ns, drive_args(tmp, rate, *RT, *timeout, plant=plant))
    wait_for(tmp / "drive.ready")
    # the rig's bus load at this rate is ~5 frames per period (SYNC, 3 TPDOs, RPDO1): the
    # background sender adds as many 8-byte frames again -> 2x the rig's load
    bg = ns.popen(
        [
            sys.executable,
            "-c",
            BACKGROUND,
            str(5 * rate * extra_load),
            str(seconds + 60),
            str(tmp / "bg.json"),
            str(tmp / "bg.ready"),
        ],
        stdout=None,
        stderr=None,
    )
    wait_for(tmp / "bg.ready")
    # TPDO timeout 20 cycles: likewise, a missed cycle is counted (missing_tpdo_cycles), the
    # soak goes on
    law = "hinf" if plant == "rig" else "test"
    ctl = bridge(
        ns, controller_args(tmp, rate, seconds, *RT, "--tpdo-timeout-periods", "20", law=law)
    )
    ctl.wait(seconds * 3 + 60)
    bg.send_signal(signal.SIGINT)
    bg.wait(60)
    time.sleep(0.3)
    for p in (drive, logger):
        p.send_signal(signal.SIGINT)
    for p in (drive, logger):
        p.wait(60)
    c = json.loads((tmp / "ctl.json").read_text())
    d = json.loads((tmp / "drive.json").read_text())
    lg = json.loads((tmp / "log.json").read_text())
    sent_bg = json.loads((tmp / "bg.json").read_text())["sent"]
    from can_bridge.logfiles import read_frames

    frames = read_frames(cap).frames
    ids = frames.arbitration_id.tolist()
    ts = frames.timestamp.tolist()
    lat, last_sync = [], None
    for fid, t in zip(ids, ts):
        if fid == 0x080:
            last_sync = t
        elif fid == 0x201 and last_sync is not None:
            lat.append(t - last_sync)
            last_sync = None
    got = {k: ids.count(k) for k in (0x080, 0x181, 0x281, 0x182, 0x201, 0x7F0)}
    syncs_sent = c["counts"]["syncs_sent"]
    return {
        "rate_hz": rate,
        "seconds": seconds,
        "controller_exit": c["exit_code"],
        "controller_reason": c["reason"],
        "latency_bus_s": {
            "p50": pct(lat, 50),
            "p99": pct(lat, 99),
            "max": max(lat) if lat else None,
            "n": len(lat),
        },
        "latency_controller_s": c["sync_to_rpdo_s"],
        "sync_lateness_s": c["sync_lateness_s"],
        "overruns": c["counts"]["overruns"],
        "skipped_slots": c["counts"]["skipped_slots"],
        "missing_tpdo_cycles": c["counts"]["missing_tpdo_cycles"],
        "cycles": c["counts"]["cycles"],
        "lost": {
            "sync": syncs_sent - got[0x080],
            "drive_tpdo": d["counts"]["tpdos_sent"] - got[0x181] - got[0x281] - got[0x182],
            "background": sent_bg - got[0x7F0],
        },
        "background_sent": sent_bg,
        "bus_load": lg["bus_load"],
        "drive_quick_stops": d["counts"]["quick_stops"],
        "recoveries": c["counts"].get("recoveries"),
        "late_commands": c["counts"].get("late_commands"),
        "drive_own_stalls": d.get("own_stalls", {}),
        "load_average": os.getloadavg()[0],
    }


def lockstep(
    ns: NetworkNamespace,
    tmp: Path,
    plant: str,
    seconds: float,
    engine: str | None = None,
    scheme: str = "torque",
) -> dict:
    out = tmp / f"lock-{plant}-{engine}-{scheme}"
    p = ns.popen(
        [
            sys.executable,
            "-m",
            "pals_cli.main",
            "bridge",
            "run",
            "--scheme",
            scheme,
            "--plant",
            plant,
            "--law",
            "hinf" if plant == "rig" else "test",
            *(["--engine", engine] if engine else []),
            "--duration",
            str(seconds),
            "--out",
            str(out),
            *BUS,
            *RT,
            "--format",
            ".mcap",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    p.wait(600)
    run = json.loads((out / "run.json").read_text())
    c = run["controller"]
    # controlled cycles per second of the controller's own loop (boot excluded: its wall time
    # starts at the first heartbeat); real time at 200 Hz = 200 cycles/s
    lg = run.get("logger") or {}
    return {
        "plant": plant,
        "engine": (run.get("drive") or {}).get("plant_engine"),
        "scheme": scheme,
        "exit": run["exit_code"],
        "syncs_sent": c["counts"]["syncs_sent"],
        "logged_syncs": sum(
            (part.get("per_id") or {}).get("0x080", 0) for part in (lg, lg.get("startup") or {})
        ),
        "pace": c.get("pace"),
        "load_average": os.getloadavg()[0],
        "cycles": c["counts"]["cycles"],
        "cycles_per_s": c["cycles_per_s"],
        "x_real_time": c["cycles_per_s"] / 200.0,
    }


def equivalence(tmp: Path, scheme: str, seconds: float) -> dict:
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
        SimulationConfig(scheme=scheme, road=parse_road("harmonic"), duration_s=seconds + 0.01)
    )
    write_result(sim, tmp / f"sim-{scheme}.mcap")
    run_bridge(
        RunConfig(
            scheme=scheme, duration_s=seconds, out_dir=str(tmp / f"br-{scheme}"), formats=(".mcap",)
        ),
        plant_factory=plant_for_run,
        law_factory=law_for_run,
    )
    sim = sync_sampled_topics(tmp / f"sim-{scheme}.mcap", 0.005, seconds)
    bridge = controlled_topics(tmp / f"br-{scheme}" / "bus.mcap", 0.005, seconds)
    raw = compare_metrics(sim, bridge)
    quant = compare_metrics(quantize_to_bus(sim), bridge)
    for k, v in raw.items():
        v["diff_quantized_percent"] = quant[k]["diff_percent"]
    return raw


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0, help="soak length [s]")
    ap.add_argument("--rate", type=float, default=1000.0, help="soak SYNC rate [Hz]")
    ap.add_argument(
        "--lockstep-seconds",
        type=float,
        default=300.0,
        help="controlled time of each compiled-engine lockstep run [s]: long enough that "
        "the logger's pace shows (a run of 60 s fits its receive buffer unpaced)",
    )
    ap.add_argument(
        "--reference-seconds",
        type=float,
        default=60.0,
        help="controlled time of the lockstep runs on Drake's Simulator [s]",
    )
    ap.add_argument("--skip-soak", action="store_true")
    ap.add_argument(
        "--soak-plant",
        choices=("inertia", "rig"),
        default="inertia",
        help="drive plant of the soak (rig: the compiled rig model with the H-inf law)",
    )
    ap.add_argument(
        "--extra-load",
        type=float,
        default=1.0,
        help="background frames as a multiple of the rig's own (1: 2x bus load, 0: none)",
    )
    ap.add_argument("--equivalence", action="store_true")
    args = ap.parse_args()
    if os.geteuid() != 0:
        raise SystemExit("needs root (ip netns)")
    ns = NetworkNamespace("pals-bench")
    try:
        with tempfile.TemporaryDirectory() as d:
            tmp = Path(d)
            if not args.skip_soak:
                r = soak(
                    ns,
                    tmp,
                    args.rate,
                    args.seconds,
                    extra_load=args.extra_load,
                    plant=args.soak_plant,
                )
                lb, lc = r["latency_bus_s"], r["latency_controller_s"]
                print(
                    f"soak ({args.soak_plant} plant) {r['seconds']:g} s at {r['rate_hz']:g} Hz "
                    f"({1 + args.extra_load:g}x bus load, "
                    f"load {r['bus_load']['mean'] * 100:.1f} % of 1 Mbit/s without stuffing): "
                    f"controller exit {r['controller_exit']} ({r['controller_reason']})"
                )
                print(
                    f"  SYNC->RPDO1 on the bus: p50 {lb['p50'] * 1e3:.3f} ms, p99 "
                    f"{lb['p99'] * 1e3:.3f} ms, max {lb['max'] * 1e3:.3f} ms over {lb['n']} cycles"
                )
                print(
                    f"  SYNC->RPDO1 in the controller: p50 {lc['p50'] * 1e3:.3f} ms, p99 "
                    f"{lc['p99'] * 1e3:.3f} ms, max {lc['max'] * 1e3:.3f} ms"
                )
                print(
                    f"  SYNC lateness p99 {r['sync_lateness_s']['p99'] * 1e3:.3f} ms, max "
                    f"{r['sync_lateness_s']['max'] * 1e3:.3f} ms; overruns {r['overruns']}, "
                    f"skipped slots {r['skipped_slots']} of {r['cycles']} cycles, cycles with "
                    f"TPDOs missing {r['missing_tpdo_cycles']}; drive quick "
                    f"stops {r['drive_quick_stops']}"
                )
                print(
                    f"  frames lost: SYNC {r['lost']['sync']}, drive/rig TPDOs "
                    f"{r['lost']['drive_tpdo']}, background {r['lost']['background']} of "
                    f"{r['background_sent']}"
                )
                st = r["drive_own_stalls"]
                print(
                    f"  controller late commands {r['late_commands']}, recoveries "
                    f"{r['recoveries']}; drive own stalls {st.get('count')} (longest check gap "
                    f"{st.get('max_check_gap_ms')} ms, blind {st.get('blind_s')} s); load "
                    f"average {r['load_average']:.1f}"
                )
            # side by side in one run: the protocol-test plant (the bus's own ceiling), the rig
            # plant's default compiled engine (both schemes), and Drake's Simulator with the
            # symbolic and the numba plant
            cases = [
                ("inertia", None, "torque"),
                ("rig", "compiled", "torque"),
                ("rig", "compiled", "position"),
                ("rig", "symbolic", "torque"),
                ("rig", "numba", "torque"),
            ]
            base = None
            for plant, engine, scheme in cases:
                seconds = args.reference_seconds if engine in ("symbolic", "numba") else None
                r = lockstep(ns, tmp, plant, seconds or args.lockstep_seconds, engine, scheme)
                base = base or r["cycles_per_s"]
                pace = r["pace"] or {}
                print(
                    f"lockstep 200 Hz, {plant} plant ({r['engine']}), {scheme} scheme: "
                    f"{r['cycles']} cycles, {r['cycles_per_s']:.0f} cycles/s = "
                    f"{r['x_real_time']:.1f}x real time, {r['cycles_per_s'] / base:.2f} of the "
                    f"inertia plant's; logged {r['logged_syncs']} of {r['syncs_sent']} SYNCs, "
                    f"{pace.get('waits', 0)} waits for the logger ({pace.get('waited_s', 0):.1f} "
                    f"s); load average {r['load_average']:.1f} (exit {r['exit']})"
                )
            if args.equivalence:
                for scheme in ("torque", "position"):
                    rows = equivalence(tmp, scheme, 5.0)
                    worst = max(rows.items(), key=lambda kv: kv[1]["diff_percent"])
                    print(
                        f"equivalence {scheme}, harmonic 5 s: worst {worst[0]} "
                        f"{worst[1]['diff_percent']:.2f} %"
                    )
                    for k, v in rows.items():
                        print(
                            f"  {k:38s} simulate {v['simulate']:10.4f}  bridge "
                            f"{v['bridge']:10.4f}  {v['diff_percent']:7.2f} % "
                            f"(vs simulation quantized like the bus: "
                            f"{v['diff_quantized_percent']:.2f} %)"
                        )
    finally:
        ns.close()


if __name__ == "__main__":
    main()
