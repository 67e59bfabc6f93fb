"""The bridge as real-time processes in a private network namespace, for attacks, faults, soak.

:class:`Netns` is ``pals-rel-<pid>-<n>`` (only ``lo``, deleted after); :class:`Rig` starts the
gateway logger (candump capture, SCHED_FIFO 40), the drive (inertia plant) and the controller
(test law) there on ``udp_multicast``; :func:`capture_checks` reads the drive's reported torque
and the SYNC periods back from the capture.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from can_bridge.netns import NetworkNamespace, unavailable_reason

sys.path.append(str(Path(__file__).resolve().parents[2] / "tests"))  # after the rest: no shadowing
import bridge_nodes  # noqa: E402  (the node command lines the tests start too)
from bridge_nodes import controller_args, drive_args, enabled_tpdos, logger_args  # noqa: E402


class Netns(NetworkNamespace):
    """``pals-rel-<pid>-<n>``; every process's stdout and stderr piped (the campaign reads them)."""

    def __init__(self):
        super().__init__("pals-rel")

    def pals(self, *args, **kw) -> subprocess.Popen:
        kw.setdefault("stderr", subprocess.PIPE)
        return super().pals(*args, **kw)


netns_reason = unavailable_reason


LOGGER_RT_PRIORITY = 40


def wait_for(path: Path, timeout_s: float = 60.0) -> None:
    bridge_nodes.wait_for(path, timeout_s, error=RuntimeError)


class Rig:
    """Logger (candump capture), drive and controller as real-time processes in ``ns``."""

    def __init__(
        self,
        ns: Netns,
        tmp: Path,
        rate: int,
        duration_s: float,
        law: str = "test",
        timeout_periods: int | None = None,
        max_recoveries: int | None = None,
    ):
        self.extra_drive = (
            ("--rpdo-timeout-periods", str(timeout_periods)) if timeout_periods else ()
        )
        extra_ctl = ("--tpdo-timeout-periods", str(timeout_periods)) if timeout_periods else ()
        if max_recoveries is not None:
            extra_ctl += ("--max-recoveries", str(max_recoveries))
        self.ns, self.tmp, self.rate = ns, tmp, rate
        self.cap = tmp / "cap.log"
        # the gateway logger holds the only copy of the day's frames: SCHED_FIFO 40, below the
        # drive and controller (50), above the background load
        self.logger = ns.pals(*logger_args(self.cap, tmp, "--rt-priority", str(LOGGER_RT_PRIORITY)))
        wait_for(tmp / "log.ready")
        self.start_drive()
        self.ctl = ns.pals(*controller_args(tmp, rate, duration_s, *extra_ctl, law=law))

    def start_drive(self, tag: str = ""):
        ready = self.tmp / f"drive{tag}.ready"
        self.drive = self.ns.pals(*drive_args(self.tmp, self.rate, *self.extra_drive, tag=tag))
        wait_for(ready)

    def wait_enabled(self, frames: int = 20, timeout_s: float = 60.0) -> None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if enabled_tpdos(self.cap) >= frames:
                return
            if self.ctl.poll() is not None:
                raise RuntimeError(
                    f"controller exited {self.ctl.returncode}: "
                    f"{self.ctl.stderr.read().decode()[-500:]}"
                )
            time.sleep(0.05)
        raise RuntimeError("drive never reported operation enabled")

    def finish(self, timeout_s: float = 120.0) -> dict:
        try:
            self.ctl.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.ctl.send_signal(signal.SIGINT)
            self.ctl.communicate(timeout=30)
        time.sleep(0.3)
        for p in (self.drive, self.logger):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in (self.drive, self.logger):
            try:
                p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()
        out = {}
        for name in ("ctl", "drive", "log"):
            try:
                out[name] = json.loads((self.tmp / f"{name}.json").read_text())
            except (FileNotFoundError, ValueError):
                out[name] = {}
        return out


def start_rig(
    ns: Netns,
    tmp: Path,
    rate: int,
    duration_s: float,
    attempts: int = 2,
    timeout_periods: int | None = None,
    max_recoveries: int | None = None,
) -> Rig:
    """A rig that reached operation enabled; retried once (a loaded machine can miss the
    drive's 3-period RPDO deadline while the nodes start, which ends that run)."""
    for k in range(attempts):
        sub = tmp / f"try{k}"
        sub.mkdir(parents=True, exist_ok=True)
        rig = Rig(
            ns,
            sub,
            rate,
            duration_s,
            timeout_periods=timeout_periods,
            max_recoveries=max_recoveries,
        )
        try:
            rig.wait_enabled()
            return rig
        except RuntimeError:
            for p in (rig.ctl, rig.drive, rig.logger):
                if p.poll() is None:
                    p.kill()
                    p.wait()
            if k == attempts - 1:
                raise
    raise AssertionError("unreachable")


def capture_checks(cap: Path, period_s: float) -> dict:
    """From the logger's capture: the drive's reported torque (range, slew), SYNC periods."""
    from can_bridge.bus import RigCodec
    from can_bridge.logfiles import read_frames

    codec = RigCodec()
    f = read_frames(cap).frames
    msgs = list(f.to_messages())
    tq = [
        (m.timestamp, codec.decode(0x181, m.data)["electromagnetic_torque_Nm"])
        for m in msgs
        if m.arbitration_id == 0x181 and len(m.data) == 8
    ]
    max_t = max((abs(v) for _, v in tq), default=0.0)
    # torque change per SYNC period reported by the drive (applied torque is rate limited)
    slew = max(
        (abs(b[1] - a[1]) / max(b[0] - a[0], period_s) for a, b in zip(tq, tq[1:])), default=0.0
    )
    return {"frames": len(f), "max_torque_Nm": max_t, "max_slew_Nm_s": slew}
