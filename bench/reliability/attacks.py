"""Part ``attacks``: hostile traffic on the real-time bridge over ``udp_multicast``.

Inside a private network namespace: a flood of identifier 0x000 every 0.3 ms, random
identifiers and payloads every 0.5 ms, spoofed RPDO1 / TPDOs every 1 ms, replay of a recorded
rig log, a second SYNC producer. Target: applied torque within the drive's clamp and slew,
every reject counted by reason, the loop to its end or a quick stop (safe state).
:data:`ATTACK` is also the soak's load generator.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
import textwrap
from pathlib import Path

from reliability.common import MCAST, PEAK_TORQUE_NM, SAMPLE, TORQUE_SLEW_NM_S, row
from reliability.rig import Netns, capture_checks, netns_reason, start_rig

ATTACK = textwrap.dedent(
    """
    import random, sys, time, can
    from can_bridge.bus import RigCodec
    kind, duration = sys.argv[1], float(sys.argv[2])
    codec = RigCodec()
    bus = can.Bus(interface="udp_multicast", channel="%s")
    rnd = random.Random(1)
    n = 0
    t0 = time.monotonic(); t_end = t0 + duration
    if kind == "replay":
        from can_bridge.logfiles import read_frames
        msgs = list(read_frames(sys.argv[3]).frames.to_messages())
        ts0 = msgs[0].timestamp
        while time.monotonic() < t_end:
            base = time.monotonic()
            for m in msgs:
                delay = base + (m.timestamp - ts0) - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                if time.monotonic() > t_end:
                    break
                bus.send(can.Message(arbitration_id=m.arbitration_id, data=m.data,
                                     is_extended_id=False)); n += 1
        print(n); sys.exit(0)
    period = {"flood": 0.0003, "random": 0.0005, "random_bg": 0.0005, "spoof": 0.001,
              "sync": 0.005, "load": 0.0002}[kind]
    if kind == "load" and len(sys.argv) > 3:
        period = 1.0 / float(sys.argv[3])  # frames per second
    spoof_rpdo = codec.frame(0x201, {"controlword": 0x0F, "target_torque_Nm": 90.0,
                                     "target_lss_angle_rad": 50.0})
    spoof_tpdo = [
        codec.frame(0x182, {"sprung_acceleration_m_s2": 30.0, "suspension_deflection_m": 0.014,
                            "road_displacement_m": 0.0, "rig_counter": 7}),
        can.Message(arbitration_id=0x281, data=bytes([0xFF] * 4) + bytes(4), is_extended_id=False),
    ]
    flood = can.Message(arbitration_id=0x000, data=bytes(8), is_extended_id=False)
    sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    nxt = t0
    k = 0
    while True:
        t = time.monotonic()
        if t > t_end:
            break
        if t < nxt:
            time.sleep(min(nxt - t, 0.0002))
            continue
        nxt += period
        if nxt < t - 0.05:
            nxt = t  # fell behind: do not burst
        k += 1
        if kind == "flood":
            bus.send(flood)
        elif kind == "random":
            fid = rnd.choice([rnd.randrange(0x001, 0x800), 0x181, 0x182, 0x281])
            if fid in (0x201, 0x301):
                continue
            data = bytes(rnd.randrange(256) for _ in range(rnd.randrange(9)))
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        elif kind == "random_bg":
            fid = rnd.randrange(0x001, 0x800)
            if fid in (0x000, 0x080, 0x081, 0x181, 0x182, 0x201, 0x281, 0x301, 0x701, 0x702):
                continue
            data = bytes(rnd.randrange(256) for _ in range(rnd.randrange(9)))
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        elif kind == "spoof":
            bus.send(spoof_rpdo)
            bus.send(spoof_tpdo[k %% 2]); n += 1
        elif kind == "sync":
            if k == 1:
                time.sleep(0.0025)  # half a period out of phase with the real producer
            bus.send(sync)
        elif kind == "load":  # rig-like frames with identifiers outside the schema
            bus.send(can.Message(arbitration_id=0x480 + k %% 4, data=bytes(8),
                                 is_extended_id=False))
        n += 1
    print(n)
"""
    % MCAST
)


def part_attacks(args) -> None:
    reason = netns_reason()
    print("attacks: hostile traffic on udp_multicast in a private namespace", flush=True)
    if reason:
        row("attacks", "bus attacks", "-", f"skipped: {reason}", "-", None)
        return
    rate = args.attack_rate
    attacks = [
        ("flood", "id 0x000 (highest priority), 8 bytes, every 0.3 ms"),
        ("random", "random ids (incl. the TPDO ids) and 0..8 random bytes every 0.5 ms"),
        ("spoof", "RPDO1 torque 90 N*m / angle 50 rad + implausible TPDOs, every 1 ms"),
        ("replay", "the recorded 5-s rig log replayed at its pace (SYNC, TPDOs, RPDO1)"),
        ("sync", "a second SYNC producer at 200 Hz, half a period out of phase"),
    ]
    for kind, what in attacks:
        tmp = Path(tempfile.mkdtemp(prefix=f"pals-rel-{kind}-"))
        with Netns() as ns:
            try:
                rig = start_rig(ns, tmp, rate, args.attack_s + 3.0)
                extra = [str(SAMPLE)] if kind == "replay" else []
                att = ns.python(ATTACK, kind, str(args.attack_s), *extra)
                a_out, a_err = att.communicate(timeout=args.attack_s + 60)
                s = rig.finish()
                chk = capture_checks(rig.cap, 1.0 / rate)
            except (RuntimeError, subprocess.TimeoutExpired) as exc:
                row("attacks", f"attack: {kind}", what, f"could not run: {exc}", "-", False)
                continue
        c, d, lg = s["ctl"], s["drive"], s["log"]
        cc = c.get("counts", {})
        dc = d.get("counts", {})
        sent = int(a_out.decode().split()[-1]) if a_out.strip() else 0
        late = c.get("sync_lateness_s", {}).get("p99")
        # The capture cannot tell the drive's TPDO1 from an attacker's (CAN has no sender):
        # its torque/slew figures only count when the attack sends no 0x181 of its own.
        own_tpdo1 = kind in ("flood", "spoof", "sync")
        applied = d.get("max_applied_torque_Nm")
        ok = (
            applied is not None
            and float(applied) <= PEAK_TORQUE_NM + 1e-9
            and (
                not own_tpdo1
                or (
                    chk["max_torque_Nm"] <= PEAK_TORQUE_NM + 0.01
                    and chk["max_slew_Nm_s"] <= TORQUE_SLEW_NM_S * 1.05
                )
            )
        )
        seen = (
            f"TPDO1 torque max abs {chk['max_torque_Nm']:.3f} N*m, slew max "
            f"{chk['max_slew_Nm_s']:.0f} N*m/s"
            if own_tpdo1
            else "TPDO1 figures n/a (the attack sends 0x181 too)"
        )
        rejected = {
            k: v
            for k, v in {
                **{
                    f"drive.{k}": dc.get(k, 0)
                    for k in (
                        "unknown_id",
                        "bad_length",
                        "rpdo1_out_of_range",
                        "rpdo1_extra_in_period",
                        "sync_counter_gap",
                    )
                },
                **{f"drive.clamped.{k}": v for k, v in d.get("clamped", {}).items()},
                **{
                    f"controller.implausible.{k}": v
                    for k, v in c.get("implausible_tpdo_by_reason", {}).items()
                },
                "controller.duplicate_tpdo": cc.get("duplicate_tpdo", 0),
            }.items()
            if v
        }
        row(
            "attacks",
            f"attack: {kind}",
            what,
            f"{sent} attack frames; drive applied torque max abs {applied} N*m, {seen}; "
            f"controller exit {c.get('exit_code')} "
            f"({c.get('reason')}), overruns {cc.get('overruns')}, SYNC lateness p99 "
            f"{(late or 0) * 1e3:.2f} ms; drive {d.get('cia402_state')} "
            f"(quick stop: {d.get('quick_stop_reason')}, rpdo timeouts {dc.get('rpdo_timeouts')}); "
            f"rejected {rejected}; logger {lg.get('frames')} frames, "
            f"rejects {dict((k, v) for k, v in lg.get('rejects', {}).items() if v)}",
            f"applied torque abs <= {PEAK_TORQUE_NM:.3f} N*m, "
            f"slew <= {TORQUE_SLEW_NM_S:.0f} N*m/s, "
            f"rejects counted by reason; loop to the end (exit 0) or quick stop (safe state)",
            ok,
        )
        shutil.rmtree(tmp, ignore_errors=True)
