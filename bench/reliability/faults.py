"""Part ``faults``: a node that stops, sends late or reboots; bus errors and bus-off.

* the controller stopped (SIGSTOP 0.5 s): the drive's quick stop, then the controller's recovery;
* the controller late (SIGSTOP for 1 period, 20 times, timed by a small SCHED_FIFO injector so
  the injected delay is what was asked for);
* the drive rebooted mid-run (boot-up message);
* bus-off: the virtual-bus tests of the FaultyBus wrapper.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import tempfile
import textwrap
import time
from pathlib import Path

from reliability.common import PY, REPO, load_avg, row
from reliability.rig import Netns, netns_reason, start_rig

LATE_INJECTOR = textwrap.dedent("""
    import os, signal, sys, time, json
    # the fault injector, not the load: SCHED_FIFO above the nodes so that the injected delay
    # is the one asked for (a normal process on a loaded machine oversleeps by milliseconds)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
    except OSError:
        pass
    pid, stop_s = int(sys.argv[1]), float(sys.argv[2])
    n, every_s = int(sys.argv[3]), float(sys.argv[4])
    def until(t):
        while True:
            left = t - time.perf_counter()
            if left <= 0:
                return
            if left > 0.0005:
                time.sleep(left - 0.0005)
    stops = []
    nxt = time.perf_counter()
    for _ in range(n):
        nxt += every_s
        until(nxt)
        t0 = time.perf_counter()
        os.kill(pid, signal.SIGSTOP)
        until(t0 + stop_s)
        os.kill(pid, signal.SIGCONT)
        stops.append(time.perf_counter() - t0)
    print(json.dumps(stops))
""")


#: the drive decides to quick-stop up to one watchdog tick (<= 1 ms) + its drain budget (0.5 ms)
#: before its EMCY is on the bus: an RPDO1 in that window came too late to count
DECISION_S = 1.5e-3


def command_gaps(cap: Path) -> tuple[list[float], list[float]]:
    """From a capture: the times [s] between consecutive RPDO1 (0x201), and for every EMCY of the
    drive's communication deadline (0x8130 / 0x8250) the time [s] since the last RPDO1 before
    the drive's decision (the bus's own view of how late the controller was then)."""
    import bisect

    from can_bridge.logfiles import read_frames

    msgs = list(read_frames(cap).frames.to_messages())
    ts = [m.timestamp for m in msgs if m.arbitration_id == 0x201]
    since = []
    for m in msgs:
        if (
            m.arbitration_id == 0x081
            and len(m.data) >= 2
            and int.from_bytes(bytes(m.data[:2]), "little") in (0x8130, 0x8250)
        ):
            i = bisect.bisect_right(ts, m.timestamp - DECISION_S)
            if i:
                since.append(m.timestamp - ts[i - 1])
    return [b - a for a, b in zip(ts, ts[1:])], since


def part_faults(args) -> None:
    reason = netns_reason()
    print("faults: node stops, sends late, reboots; bus-off", flush=True)
    rate = args.attack_rate
    period = 1.0 / rate
    if reason:
        row("faults", "node faults", "-", f"skipped: {reason}", "-", None)
    else:
        from can_bridge.bus import RigCodec

        codec = RigCodec()
        # 1. the controller stops sending (SIGSTOP): drive quick stop + EMCY within 3 periods
        tmp = Path(tempfile.mkdtemp(prefix="pals-rel-stop-"))
        with Netns() as ns:
            rig = start_rig(ns, tmp, rate, 30.0)
            os.kill(rig.ctl.pid, signal.SIGSTOP)
            time.sleep(0.5)
            os.kill(rig.ctl.pid, signal.SIGCONT)
            time.sleep(1.0)
            rig.ctl.send_signal(signal.SIGINT)
            s = rig.finish()
            from can_bridge.logfiles import read_frames

            msgs = list(read_frames(rig.cap).frames.to_messages())
        rp = [m.timestamp for m in msgs if m.arbitration_id == 0x201]
        gaps = [(b - a, a) for a, b in zip(rp, rp[1:])]
        gap, t_last = max(gaps) if gaps else (0.0, 0.0)
        emcy = [m for m in msgs if m.arbitration_id == 0x081 and m.timestamp > t_last]
        delay = (emcy[0].timestamp - t_last) if emcy else float("inf")
        code = codec.decode(0x081, emcy[0].data)["emcy_error_code"] if emcy else None
        cc = s["ctl"].get("counts", {})
        recovered = cc.get("recoveries", 0) >= 1 and s["ctl"].get("exit_code") == 0
        enabled_after = sum(
            1
            for m in msgs
            if m.arbitration_id == 0x181
            and m.timestamp > t_last + 0.5
            and (int.from_bytes(bytes(m.data[:2]), "little") & 0x6F) == 0x27
        )
        row(
            "faults",
            "controller stops sending (SIGSTOP 0.5 s), then recovers",
            "no SYNC, no RPDO1 from the controller for 0.5 s, then SIGCONT; SIGINT 1 s later",
            f"drive EMCY {f'0x{int(code):04X}' if code is not None else 'none'} "
            f"{delay * 1e3:.1f} ms = {delay / period:.2f} periods after the last RPDO1 (drive "
            f"quick stop: {s['drive'].get('counts', {}).get('quick_stops')}); controller after "
            f"SIGCONT: recoveries {cc.get('recoveries')}, re-enabled and controlled again "
            f"({enabled_after} TPDO1 with operation enabled after the stop), exit "
            f"{s['ctl'].get('exit_code')} ({s['ctl'].get('reason')}); load average {load_avg()}",
            "quick stop within 3 SYNC periods of the last valid command; the controller "
            "recovers (fault reset / re-enable) and ends cleanly",
            delay <= 3 * period + 1e-3 and recovered and enabled_after > 0,
        )
        # 2. the controller sends late: SIGSTOP for 1 period, 20 times (an RT injector)
        tmp = Path(tempfile.mkdtemp(prefix="pals-rel-late-"))
        with Netns() as ns:
            rig = start_rig(ns, tmp, rate, 8.0)
            inj = subprocess.run(
                [PY, "-c", LATE_INJECTOR, str(rig.ctl.pid), str(period), "20", "0.2"],
                capture_output=True,
                text=True,
                timeout=60,
            )
            stops = json.loads(inj.stdout) if inj.returncode == 0 and inj.stdout.strip() else []
            s = rig.finish()
            gaps, qs_after = command_gaps(rig.cap)
        d, c = s["drive"], s["ctl"]
        dc, cc = d.get("counts", {}), c.get("counts", {})
        worst = max(gaps, default=0.0) / period
        deadline = 2.5 * period
        # a quick stop is wrong only if the bus shows the controller was heard within the
        # deadline; the 1-period stop plus what the loaded machine adds can exceed it
        over = sum(g >= deadline for g in gaps)
        false_qs = sum(a < deadline - 1e-3 for a in qs_after)
        row(
            "faults",
            "controller sends late (SIGSTOP 1 period x 20)",
            f"SYNC and RPDO1 delayed by 1 period ({1e3 * period:.1f} ms), 20 times in 4 s",
            (
                f"stops {min(stops) * 1e3:.2f}-{max(stops) * 1e3:.2f} ms; "
                if stops
                else "injector failed; "
            )
            + f"RPDO1 gaps on the bus: longest {worst:.2f} periods, {over} at or beyond the "
            f"deadline (2.5 periods); drive quick stops {dc.get('quick_stops')} (each "
            f"{', '.join(f'{a / period:.2f}' for a in qs_after) or '-'} periods after the last "
            f"RPDO1 on the bus before its decision; within the deadline: {false_qs}), "
            f"rpdo timeouts "
            f"{dc.get('rpdo_timeouts')}, own stalls "
            f"{dc.get('own_stalls')}, state {d.get('cia402_state')}; controller exit "
            f"{c.get('exit_code')} ({c.get('reason')}), late commands {cc.get('late_commands')}, "
            f"overruns {cc.get('overruns')}, skipped slots {cc.get('skipped_slots')}, recoveries "
            f"{cc.get('recoveries')}; load average {load_avg()}",
            "late < 2.5 periods (the drive's deadline): no quick stop; lateness counted; a "
            "quick stop only where the bus shows a gap beyond the deadline, then recovered",
            len(stops) == 20
            and false_qs == 0
            and c.get("exit_code") == 0
            and (dc.get("quick_stops") or 0) <= over
            and (cc.get("recoveries") or 0) >= (dc.get("quick_stops") or 0)
            and (cc.get("late_commands") or 0) >= 1,
        )
        # 3. the drive reboots mid-run (killed and restarted: boot-up message)
        tmp = Path(tempfile.mkdtemp(prefix="pals-rel-boot-"))
        with Netns() as ns:
            rig = start_rig(ns, tmp, rate, 30.0)
            rig.drive.kill()
            rig.drive.wait()
            rig.start_drive("2")
            try:
                rig.ctl.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                pass
            s = rig.finish()
            try:
                s["drive2"] = json.loads((rig.tmp / "drive2.json").read_text())
            except (FileNotFoundError, ValueError):
                s["drive2"] = {}
        c, d2 = s["ctl"], s["drive2"]
        row(
            "faults",
            "drive reboots mid-run",
            "drive process killed and restarted: boot-up 0x701#00 mid-run",
            f"controller exit {c.get('exit_code')} ({c.get('reason')}), node_reboots "
            f"{c.get('counts', {}).get('node_reboots')}; rebooted drive max applied torque "
            f"{d2.get('max_applied_torque_Nm')} N*m, state {d2.get('cia402_state')}",
            "controller stops or re-enables; rebooted drive applies no stale command",
            c.get("exit_code") not in (0, None) or c.get("counts", {}).get("reenables", 0) > 0,
        )
    # 4. bus errors / bus-off: the FaultyBus wrapper tests on the virtual bus
    r = subprocess.run(
        [
            PY,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "tests/test_bridge_virtual.py",
            "-k",
            "bus_off or stale or rpdo_timeout",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    last = (r.stdout.strip().splitlines() or ["?"])[-1]
    row(
        "faults",
        "bus errors / bus-off (FaultyBus)",
        "error frames, bus-off, recovery with queued stale frames (virtual bus)",
        f"tests/test_bridge_virtual.py bus-off/stale/timeout tests: {last}",
        "recovery sends no stale command; quick stop on timeout",
        r.returncode == 0,
    )
