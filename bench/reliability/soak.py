"""Part ``soak``: the real-time bridge for ``--minutes`` at each of ``--soak-rates``.

2x the rig's bus load plus a background attack (and a baseline without them): frames lost,
SYNC->RPDO latency, overruns, RSS growth of every node.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from reliability.attacks import ATTACK
from reliability.common import load_avg, row
from reliability.rig import Netns, netns_reason, start_rig


def rss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def part_soak(args) -> None:
    for rate in args.soak_rates:
        soak_one(args, rate, True)
    if args.soak_baseline:
        soak_one(args, min(args.soak_rates), False)  # without extra traffic: a baseline


def soak_one(args, rate: int, extra_traffic: bool) -> None:
    reason = netns_reason()
    duration = 60.0 * args.minutes
    print(
        f"soak: {duration:g} s at {rate} Hz"
        + (", 2x bus load + background attack" if extra_traffic else ", rig traffic only"),
        flush=True,
    )
    if reason:
        row("soak", "soak", "-", f"skipped: {reason}", "-", None)
        return
    tmp = Path(tempfile.mkdtemp(prefix="pals-rel-soak-"))
    load_start = load_avg()
    with Netns() as ns:
        # recoveries not capped at the default 3 a minute: the soak measures losses, latency and
        # memory over the whole duration; every quick stop and recovery is counted in the row
        rig = start_rig(
            ns,
            tmp,
            rate,
            duration + 2.0,
            timeout_periods=args.soak_timeout_periods,
            max_recoveries=args.soak_max_recoveries,
        )
        # 2x the rig's load: the rig is SYNC + 3 TPDOs + RPDO1 per period; as many again with
        # identifiers outside the schema, and random ids (never the schema's, so the logger's
        # TPDO counts are the drive's own) every 0.5 ms
        extra = (
            [
                ns.python(ATTACK, "load", str(duration), str(5 * rate)),
                ns.python(ATTACK, "random_bg", str(duration)),
            ]
            if extra_traffic
            else []
        )
        procs = {"logger": rig.logger, "drive": rig.drive, "controller": rig.ctl}
        rss: dict[str, list[int]] = {k: [] for k in procs}
        t_end = time.monotonic() + duration
        time.sleep(min(5.0, duration / 4))
        while time.monotonic() < t_end and rig.ctl.poll() is None:
            for k, p in procs.items():
                v = rss_kb(p.pid)
                if v:
                    rss[k].append(v)
            time.sleep(1.0)
        for p in extra:
            try:
                p.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
        s = rig.finish(timeout_s=60)
    c, d, lg = s["ctl"], s["drive"], s["log"]
    cc = c.get("counts", {})
    lat = c.get("sync_to_rpdo_s", {})
    per_id = lg.get("per_id", {})
    # valid traffic lost: every SYNC the controller sent and every TPDO the drive sent must be
    # in the logger's capture
    syncs_sent = d.get("counts", {}).get("syncs")
    tpdos_sent = d.get("counts", {}).get("tpdos_sent")
    logged_tpdo = sum(per_id.get(k, 0) for k in ("0x181", "0x281", "0x182"))
    lost_tpdo = (tpdos_sent - logged_tpdo) if tpdos_sent is not None else None
    growth = {k: (v[-1] - v[0]) / 1024 for k, v in rss.items() if len(v) >= 2}
    fmt = lambda x: "n/a" if x is None else f"{x * 1e3:.2f} ms"  # noqa: E731
    ran_s = (cc.get("cycles") or 0) / rate
    ctl_syncs = cc.get("syncs_sent")
    lost_sync = (ctl_syncs - per_id.get("0x080", 0)) if ctl_syncs is not None else None
    complete = c.get("exit_code") == 0 and (cc.get("enabled_cycles") or 0) >= 0.99 * duration * rate
    stalls = d.get("own_stalls", {})
    row(
        "soak",
        f"soak {duration:g} s at {rate} Hz" + ("" if extra_traffic else ", no extra traffic"),
        (
            f"2x bus load ({5 * rate} extra frames/s) + random ids every 0.5 ms, {duration:g} s; "
            if extra_traffic
            else f"rig traffic only (baseline), {duration:g} s; "
        )
        + (
            f"RPDO/TPDO deadlines {args.soak_timeout_periods} periods"
            if args.soak_timeout_periods
            else "the nodes' default deadlines (drive 2.5 periods, controller 3 cycles)"
        )
        + f"; drive and controller SCHED_FIFO 50, logger 40; controller recoveries up to "
        f"{args.soak_max_recoveries}/min",
        f"ran {ran_s:.1f} s: cycles {cc.get('cycles')}, enabled {cc.get('enabled_cycles')}; "
        f"TPDOs sent by the drive {tpdos_sent}, in the logger {logged_tpdo} (lost {lost_tpdo}); "
        f"SYNCs sent {ctl_syncs}, seen by the drive {syncs_sent}, logged "
        f"{per_id.get('0x080')} (lost {lost_sync}); SYNC->RPDO p50 {fmt(lat.get('p50'))}, p99 "
        f"{fmt(lat.get('p99'))}, max {fmt(lat.get('max'))}; overruns {cc.get('overruns')}, "
        f"skipped slots {cc.get('skipped_slots')}, missing TPDO cycles "
        f"{cc.get('missing_tpdo_cycles')}, late commands {cc.get('late_commands')}, "
        f"longest command gap {fmt(c.get('max_command_gap_s'))}; drive own stalls "
        f"{stalls.get('count')} (longest check gap "
        f"{stalls.get('max_check_gap_ms')} ms, blind {stalls.get('blind_s')} s), quick stops "
        f"{d.get('counts', {}).get('quick_stops')}, controller recoveries {cc.get('recoveries')}; "
        f"controller exit {c.get('exit_code')} ({c.get('reason')}); "
        f"drive {d.get('cia402_state')} (quick stop: {d.get('quick_stop_reason')}); "
        f"RSS growth "
        + ", ".join(f"{k} {v:+.1f} MB" for k, v in growth.items())
        + f"; load average {load_start} at the start, {load_avg()} at the end",
        "the whole duration; 0 valid frames lost, p99 <= 1 ms, overruns counted, RSS flat",
        complete
        and lost_tpdo == 0
        and lost_sync == 0
        and (lat.get("p99") or 1) <= 1e-3
        and all(abs(v) < 10 for v in growth.values()),
    )
    shutil.rmtree(tmp, ignore_errors=True)
