"""Reliability campaign: fuzzed logs, killed and interrupted processes, hostile bus traffic, soak.

    python bench/campaign.py                    # every part at modest sizes, rewrites docs/reliability.md
    python bench/campaign.py --parts kill9 signals --kill-runs 30
    python bench/campaign.py --minutes 10 --fuzz-inputs 10000 --kill-runs 100   # the full campaign

Parts (``--parts``; default all):

* ``fuzz``: ``bench/fuzz/run.py`` on every reader (MCAP, candump, ASC, BLF, TRC, DBC decoder);
* ``kill9``: ``pals bridge log`` (pydrake blocked) writing .mcap/.blf/.log while the 5-s shared
  rig sample is replayed at its recorded pace on python-can's in-process ``virtual`` bus,
  SIGKILLed at a random moment, ``--kill-runs`` times: every file must stay readable; lost bus
  time per kill and format (sent - last readable frame) as a distribution;
* ``signals``: SIGINT and SIGTERM of the same logger: exit 0, every file finalised, summary written;
* ``diskfull``: the logger writing into a tmpfs of a few hundred kB (mounted here, as root):
  one clear error line, non-zero exit, what was written stays readable;
* ``interrupt``: Ctrl-C (SIGINT) of ``pals simulate`` and ``pals sweep`` at random moments:
  no output file that is not complete;
* ``attacks``: real-time bridge (logger, drive, controller as processes) over ``udp_multicast``
  inside a network namespace made here (``pals-rel-<pid>-<n>``, only ``lo``, deleted after):
  flood of identifier 0x000 every 0.3 ms, random identifiers/payloads every 0.5 ms, spoofed
  RPDO1 / TPDOs every 1 ms, replay of a recorded rig log, a second SYNC producer;
* ``faults``: a controller that stops (SIGSTOP 0.5 s: quick stop, then the controller's recovery),
  one that sends late (SIGSTOP for 1 period, 20 times, timed by a small SCHED_FIFO injector so
  the injected delay is what was asked for), a drive that reboots mid-run (boot-up message),
  bus-off (the virtual-bus tests of the FaultyBus wrapper);
* ``soak``: 1 kHz real time with 2x the rig's bus load plus background attack, ``--minutes``
  (default 1): frames lost, SYNC->RPDO latency, overruns, RSS growth of every node.

The drive and controller run with their defaults: SCHED_FIFO 50 with --realtime (see
``can_bridge/realtime.py``), the gateway logger with ``--rt-priority 40``; the load generator and
the attackers run with normal scheduling (they are the load).

Every figure printed is measured in this run; ``docs/reliability.md`` is rewritten from them
(``--no-docs`` keeps it). The machine's load is printed with them: real-time figures on a
shared 2-core machine are upper bounds of what a quiet gateway does.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import itertools
import json
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from can_bridge.netns import NetworkNamespace, unavailable_reason  # noqa: E402
SAMPLE = REPO / "tests" / "files" / "rig-2hz-sample.log"  # 5 s of the rig bus, candump -L
DOC = REPO / "docs" / "reliability.md"
HAND_WRITTEN = "## Running the campaign"  # heading of the document's hand-written tail
PY = sys.executable
MCAST = "239.74.163.2"  # python-can's default udp_multicast group (IPv4), only ever in our netns
PEAK_TORQUE_NM = 7.5 * 0.51  # drive clamp: peak current x K_e (Table II)
TORQUE_SLEW_NM_S = 1000.0  # can_bridge.cia402.Limits default

ROWS: list[dict] = []


def row(part: str, test: str, injects: str, measured: str, target: str, ok: bool | None) -> None:
    ROWS.append({"part": part, "test": test, "injects": injects, "measured": measured,
                 "target": target, "ok": ok})
    mark = {True: "ok  ", False: "FAIL", None: "----"}[ok]
    print(f"  [{mark}] {test}: {measured}   (target: {target})", flush=True)


def pct(xs, q):
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]


# =============================================================================== fuzz

def part_fuzz(args) -> None:
    print(f"fuzz: {args.fuzz_inputs} mutants per format", flush=True)
    out = Path(tempfile.mkdtemp(prefix="pals-rel-fuzz-")) / "fuzz.json"
    cmd = [PY, str(REPO / "bench" / "fuzz" / "run.py"), "--inputs", str(args.fuzz_inputs),
           "--json", str(out)]
    subprocess.run(cmd, cwd=REPO)
    for r in json.loads(out.read_text()):
        c = r["counts"]
        row("fuzz", f"fuzz {r['format']}",
            f"{r['inputs']} inputs: mutants (truncation at boundaries/random, bit flips, "
            f"wrong/huge lengths, duplicate/reorder, time backwards, garbage lines)"
            + (" of frames fed to the decoder" if r["format"] == "dbc" else
               " + an empty file, a directory, a FIFO"),
            f"clean {c['clean']}, partial {c['partial']}, rejected {c['rejected']}, "
            f"crash {c['crash']}, hang {c['hang']}; p50 {r['per_input_ms']['p50']} ms/input",
            "crash 0, hang 0 (limits 5 s, 1 GB per input)", c["crash"] == 0 and c["hang"] == 0)


# =============================================================================== logger processes

FEEDER = textwrap.dedent("""
    import importlib.abc, sys, threading, time
    class BlockPydrake(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "pydrake" or name.startswith("pydrake."):
                raise ImportError("pydrake blocked")
    sys.meta_path.insert(0, BlockPydrake())
    import can
    from can_bridge.logs import read_frames
    sample, progress, channel, loops = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    outs = sys.argv[5:]
    msgs = list(read_frames(sample).frames.to_messages())
    span = msgs[-1].timestamp - msgs[0].timestamp + 0.005
    def feed():
        bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        time.sleep(1.0)  # let the logger open its bus
        t0, ts0 = time.time(), msgs[0].timestamp
        i = 0
        for loop in range(loops):
            for m in msgs:
                ts = m.timestamp + loop * span
                delay = t0 + (ts - ts0) - time.time()
                if delay > 0:
                    time.sleep(delay)
                bus.send(can.Message(timestamp=ts, arbitration_id=m.arbitration_id,
                                     data=m.data, is_extended_id=m.is_extended_id))
                i += 1
                if i % 10 == 0:
                    with open(progress + ".tmp", "w") as fh:
                        fh.write(f"{i} {ts!r}")
                    import os; os.replace(progress + ".tmp", progress)
        with open(progress + ".tmp", "w") as fh:
            fh.write(f"{i} {ts!r} done")
        import os; os.replace(progress + ".tmp", progress)
    threading.Thread(target=feed, daemon=True).start()
    from pals_cli.main import cli
    args = ["bridge", "log", "--interface", "virtual", "--channel", channel]
    for o in outs:
        args += ["--out", o]
    cli(args + ["--summary", outs[0] + ".json"])
""")

_feed_n = itertools.count()


def start_logger(tmp: Path, outs: list[Path], loops: int = 1) -> tuple[subprocess.Popen, Path]:
    progress = tmp / "progress"
    proc = subprocess.Popen([PY, "-c", FEEDER, str(SAMPLE), str(progress),
                             f"rel-{os.getpid()}-{next(_feed_n)}", str(loops), *map(str, outs)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    return proc, progress


def read_progress(progress: Path) -> tuple[int, float, bool]:
    try:
        parts = progress.read_text().split()
        return int(parts[0]), float(parts[1]), len(parts) > 2
    except (FileNotFoundError, ValueError, IndexError):
        return 0, float("nan"), False


def wait_frames(progress: Path, frames: int, timeout_s: float = 60.0) -> tuple[int, float]:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        i, ts, done = read_progress(progress)
        if i >= frames or done:
            return i, ts
        time.sleep(0.005)
    raise RuntimeError("feeder made no progress")


def last_readable(path: Path) -> tuple[float | None, str]:
    """Last frame timestamp [s, as sent] a reader recovers from ``path``, and the problems."""
    from analysis.errors import PalsError

    try:
        if path.suffix == ".mcap":
            from analysis.mcap_io import read_mcap

            m = read_mcap(path)
            if m.raw_can is None or not len(m.raw_can):
                return None, "; ".join(m.warnings) or "no frames"
            return float(m.raw_can["time_s"].max()), "; ".join(m.warnings)
        from can_bridge.logs import read_frames

        p = read_frames(path)
        if not len(p.frames):
            return None, "; ".join(p.problems) or "no frames"
        return float(p.frames.timestamp.max()), "; ".join(p.problems)
    except PalsError as exc:
        return None, str(exc)


def part_kill9(args) -> None:
    from can_bridge.logs import read_frames

    print(f"kill9: {args.kill_runs} runs of `pals bridge log` killed at random moments", flush=True)
    if not SAMPLE.exists():
        row("kill9", "kill -9 logger", "-", f"skipped: {SAMPLE} missing", "-", None)
        return
    t_first = float(read_frames(SAMPLE).frames.timestamp[0])
    n_total = len(read_frames(SAMPLE).frames)
    rng = random.Random(args.seed)
    lost: dict[str, list[float]] = {".mcap": [], ".blf": [], ".log": []}
    unreadable: dict[str, int] = {k: 0 for k in lost}
    for run in range(args.kill_runs):
        tmp = Path(tempfile.mkdtemp(prefix="pals-rel-kill-"))
        outs = [tmp / f"k{s}" for s in lost]
        proc, progress = start_logger(tmp, outs)
        at = rng.randrange(int(0.1 * n_total), int(0.95 * n_total))
        try:
            wait_frames(progress, at)
        except RuntimeError:
            proc.kill()
            print("    feeder stalled:", proc.communicate()[1].decode()[-500:])
            continue
        proc.kill()
        proc.communicate(timeout=30)
        _, ts_sent, _ = read_progress(progress)
        for o in outs:
            last, _why = last_readable(o)
            if last is None:
                unreadable[o.suffix] += 1
                continue
            if o.suffix == ".mcap":  # MCAP raw frames: seconds from the first frame
                last += t_first
            lost[o.suffix].append(max(0.0, ts_sent - last))
        shutil.rmtree(tmp, ignore_errors=True)
        print(f"    run {run + 1}: killed after frame {at}: lost "
              + ", ".join(f"{k} {v[-1]:.3f} s" for k, v in lost.items() if v), flush=True)
    for suffix, xs in lost.items():
        ok = bool(xs) and unreadable[suffix] == 0 and max(xs) <= 1.0
        row("kill9", f"kill -9 logger, {suffix}",
            f"SIGKILL at a random frame of the 5-s rig sample, {args.kill_runs} runs",
            (f"readable {len(xs)}/{len(xs) + unreadable[suffix]}; lost bus time p50 "
             f"{pct(xs, 50):.3f} s, p90 {pct(xs, 90):.3f} s, max {max(xs):.3f} s") if xs else
            f"unreadable {unreadable[suffix]}",
            "every file readable; lost <= one chunk, <= 1 s", ok)


def part_signals(args) -> None:
    print("signals: SIGINT / SIGTERM of `pals bridge log`", flush=True)
    if not SAMPLE.exists():
        return
    for sig in (signal.SIGINT, signal.SIGTERM):
        tmp = Path(tempfile.mkdtemp(prefix="pals-rel-sig-"))
        outs = [tmp / f"g{s}" for s in (".mcap", ".blf", ".log", ".asc", ".trc")]
        proc, progress = start_logger(tmp, outs)
        n, _ = wait_frames(progress, 3000)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
        problems = []
        try:
            summary = json.loads(out)
            side = json.loads((tmp / "g.mcap.json").read_text())
        except (ValueError, FileNotFoundError) as exc:
            summary, side = {}, {}
            problems.append(f"no summary ({exc})")
        frames = summary.get("frames", -1)
        if side.get("frames") != frames:
            problems.append("summary file differs")
        for o in outs:
            if o.suffix == ".mcap":
                from analysis.mcap_io import read_mcap

                m = read_mcap(o)
                got, why = len(m.raw_can) if m.raw_can is not None else 0, m.warnings
                if not m.complete:
                    why = why + ["no footer"]
            else:
                from can_bridge.logs import read_frames

                p = read_frames(o)
                got, why = len(p.frames), p.problems
            if got != frames or why:
                problems.append(f"{o.suffix}: {got} frames {why}")
        ok = proc.returncode == 0 and not problems and frames >= n
        row("signals", f"{signal.Signals(sig).name} logger",
            f"{signal.Signals(sig).name} after {n} frames, writing .mcap .blf .log .asc .trc",
            f"exit {proc.returncode}; {frames} frames in the summary; "
            + ("every file finalised and complete" if not problems else "; ".join(problems)),
            "exit 0, every file finalised, summary written", ok)
        shutil.rmtree(tmp, ignore_errors=True)


def part_diskfull(args) -> None:
    print("diskfull: the logger on a small tmpfs", flush=True)
    mnt = Path(tempfile.mkdtemp(prefix="pals-rel-full-"))
    size_kb = 256
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        row("diskfull", "disk full while logging", f"{size_kb} kB tmpfs",
            f"skipped: cannot mount a tmpfs ({r.stderr.strip()})", "-", None)
        return
    try:
        outs = [mnt / "f.mcap", mnt / "f.blf", mnt / "f.log"]
        tmp = Path(tempfile.mkdtemp(prefix="pals-rel-fullp-"))
        proc, progress = start_logger(tmp, outs, loops=3)
        try:
            out, err = proc.communicate(timeout=60)
            hung = False
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=30)
            hung = True
        err_lines = [ln for ln in err.decode(errors="replace").splitlines() if ln.strip()]
        traceback = any("Traceback" in ln for ln in err_lines)
        readable = {}
        for o in outs:
            last, why = last_readable(o)
            readable[o.suffix] = last is not None
        sent, _, _ = read_progress(progress)
        ok = (proc.returncode not in (0, None) and not traceback and not hung
              and any("error" in ln.lower() for ln in err_lines) and all(readable.values()))
        first_err = next((ln for ln in err_lines if ln.startswith("error:")),
                         next((ln for ln in err_lines if "error" in ln.lower()), "(no error line)"))
        row("diskfull", "disk full while logging",
            f"{size_kb} kB tmpfs, .mcap .blf .log, 15 s of rig traffic ({sent} frames sent)",
            f"exit {proc.returncode}{' after SIGINT (kept running)' if hung else ''}; "
            f"{'traceback; ' if traceback else ''}stderr: {first_err[:120]!r}; readable: "
            + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in readable.items()),
            "one clear error line, exit != 0, written part readable", ok)
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
        shutil.rmtree(mnt, ignore_errors=True)


def part_interrupt(args) -> None:
    print("interrupt: Ctrl-C of pals simulate / pals sweep", flush=True)
    rng = random.Random(args.seed + 1)
    from analysis.errors import PalsError
    from analysis.mcap_io import read_mcap

    results = []
    for k in range(args.interrupt_runs):
        tmp = Path(tempfile.mkdtemp(prefix="pals-rel-int-"))
        out = tmp / "sim.mcap"
        proc = subprocess.Popen([PY, "-m", "pals_cli.main", "simulate", "--scheme", "torque",
                                 "--duration", "20", "--out", str(out)], cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        delay = rng.uniform(2.0, 14.0)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        err = err.decode(errors="replace")
        leftovers = sorted(p.name for p in tmp.iterdir() if p.name != "sim.mcap")
        state = "absent"
        if out.exists():
            try:
                m = read_mcap(out)
                state = "complete" if m.complete and not m.warnings else "CORRUPT"
            except PalsError:
                state = "CORRUPT"
        ok = state != "CORRUPT" and "Traceback" not in err and not leftovers
        results.append(ok)
        print(f"    simulate SIGINT at {delay:.1f} s: exit {proc.returncode}, output {state}, "
              f"leftovers {leftovers}, stderr {err.strip().splitlines()[-1:]}", flush=True)
        shutil.rmtree(tmp, ignore_errors=True)
    row("interrupt", "Ctrl-C of pals simulate",
        f"SIGINT at a random moment (2-14 s) of a 20-s simulation, {args.interrupt_runs} runs",
        f"{sum(results)}/{len(results)} left no corrupt or partial file and no traceback",
        "no corrupt output (temporary name, renamed when complete)", all(results))
    # sweep: interrupted, then resumed: the store must be consistent
    tmp = Path(tempfile.mkdtemp(prefix="pals-rel-sweep-"))
    cmd = [PY, "-m", "pals_cli.main", "sweep", "--scheme", "passive", "--road", "harmonic",
           "--vary", "alpha=0.005:0.03:8", "--duration", "5", "--out", str(tmp / "sw")]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(rng.uniform(6.0, 12.0))
    proc.send_signal(signal.SIGINT)
    try:
        _, err1 = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err1 = proc.communicate()
    r2 = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    tb = "Traceback" in err1.decode(errors="replace") or "Traceback" in r2.stderr
    partial = [p.name for p in (tmp / "sw").rglob("*") if ".tmp" in p.name or ".partial" in p.name]
    interrupted = proc.returncode != 0
    ok = r2.returncode == 0 and not tb and not partial and interrupted
    row("interrupt", "Ctrl-C of pals sweep, then resume",
        "SIGINT 6-12 s into an 8-case sweep, then the same command again",
        f"interrupted exit {proc.returncode}"
        f"{'' if interrupted else ' (finished before the SIGINT: nothing tested)'}; resumed exit {r2.returncode}; "
        f"temporary files left {partial}; traceback {'yes' if tb else 'no'}",
        "no corrupt output; the rerun completes", ok)
    shutil.rmtree(tmp, ignore_errors=True)


# =============================================================================== network namespace

class Netns(NetworkNamespace):
    """``pals-rel-<pid>-<n>``; every process's stdout and stderr piped (the campaign reads them)."""

    def __init__(self):
        super().__init__("pals-rel")

    def pals(self, *args, **kw) -> subprocess.Popen:
        kw.setdefault("stderr", subprocess.PIPE)
        return super().pals(*args, **kw)


netns_reason = unavailable_reason


BUS = ("--interface", "udp_multicast")
LOGGER_RT_PRIORITY = 40


def wait_for(path: Path, timeout_s: float = 60.0) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if path.exists():
            return
        time.sleep(0.02)
    raise RuntimeError(f"{path} did not appear")


def enabled_tpdos(cap: Path) -> int:
    from can_bridge.cia402 import State, state_of_statusword

    if not cap.exists():
        return 0
    n = 0
    for line in cap.read_text(errors="replace").splitlines():
        if " 181#" in line:
            try:
                sw = int.from_bytes(bytes.fromhex(line.split("#")[1][:4]), "little")
            except ValueError:
                continue
            n += state_of_statusword(sw) == State.OPERATION_ENABLED
    return n


class Rig:
    """Logger (candump capture), drive and controller as real-time processes in ``ns``."""

    def __init__(self, ns: Netns, tmp: Path, rate: int, duration_s: float, law: str = "test",
                 timeout_periods: int | None = None, max_recoveries: int | None = None):
        self.extra_drive = (("--rpdo-timeout-periods", str(timeout_periods))
                            if timeout_periods else ())
        extra_ctl = (("--tpdo-timeout-periods", str(timeout_periods)) if timeout_periods else ())
        if max_recoveries is not None:
            extra_ctl += ("--max-recoveries", str(max_recoveries))
        self.ns, self.tmp, self.rate = ns, tmp, rate
        self.cap = tmp / "cap.log"
        # the gateway logger holds the only copy of the day's frames: SCHED_FIFO 40, below the
        # drive and controller (50), above the background load
        self.logger = ns.pals("bridge", "log", *BUS, "--rt-priority", str(LOGGER_RT_PRIORITY),
                              "--out", str(self.cap), "--summary",
                              str(tmp / "log.json"), "--ready-file", str(tmp / "log.ready"))
        wait_for(tmp / "log.ready")
        self.start_drive()
        self.ctl = ns.pals("bridge", "controller", *BUS, "--rate", str(rate), "--scheme", "torque",
                           "--law", law, "--duration", str(duration_s), "--summary",
                           str(tmp / "ctl.json"), *extra_ctl)

    def start_drive(self, tag: str = ""):
        ready = self.tmp / f"drive{tag}.ready"
        self.drive = self.ns.pals("bridge", "drive", *BUS, "--rate", str(self.rate), "--plant",
                                  "inertia", "--summary", str(self.tmp / f"drive{tag}.json"),
                                  "--ready-file", str(ready), *self.extra_drive)
        wait_for(ready)

    def wait_enabled(self, frames: int = 20, timeout_s: float = 60.0) -> None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if enabled_tpdos(self.cap) >= frames:
                return
            if self.ctl.poll() is not None:
                raise RuntimeError(f"controller exited {self.ctl.returncode}: "
                                   f"{self.ctl.stderr.read().decode()[-500:]}")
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


def start_rig(ns: Netns, tmp: Path, rate: int, duration_s: float, attempts: int = 2,
              timeout_periods: int | None = None, max_recoveries: int | None = None) -> Rig:
    """A rig that reached operation enabled; retried once (a loaded machine can miss the
    drive's 3-period RPDO deadline while the nodes start, which ends that run)."""
    for k in range(attempts):
        sub = tmp / f"try{k}"
        sub.mkdir(parents=True, exist_ok=True)
        rig = Rig(ns, sub, rate, duration_s, timeout_periods=timeout_periods,
                  max_recoveries=max_recoveries)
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
    from can_bridge.logs import read_frames

    codec = RigCodec()
    f = read_frames(cap).frames
    msgs = list(f.to_messages())
    tq = [(m.timestamp, codec.decode(0x181, m.data)["electromagnetic_torque_Nm"])
          for m in msgs if m.arbitration_id == 0x181 and len(m.data) == 8]
    max_t = max((abs(v) for _, v in tq), default=0.0)
    # torque change per SYNC period reported by the drive (applied torque is rate limited)
    slew = max((abs(b[1] - a[1]) / max(b[0] - a[0], period_s) for a, b in zip(tq, tq[1:])),
               default=0.0)
    return {"frames": len(f), "max_torque_Nm": max_t, "max_slew_Nm_s": slew}


ATTACK = textwrap.dedent("""
    import random, sys, time, can
    from can_bridge.bus import RigCodec
    kind, duration = sys.argv[1], float(sys.argv[2])
    codec = RigCodec()
    bus = can.Bus(interface="udp_multicast", channel="%s")
    rnd = random.Random(1)
    n = 0
    t0 = time.monotonic(); t_end = t0 + duration
    if kind == "replay":
        from can_bridge.logs import read_frames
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
            bus.send(can.Message(arbitration_id=0x480 + k %% 4, data=bytes(8), is_extended_id=False))
        n += 1
    print(n)
""" % MCAST)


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
        ok = (applied is not None and float(applied) <= PEAK_TORQUE_NM + 1e-9
              and (not own_tpdo1 or (chk["max_torque_Nm"] <= PEAK_TORQUE_NM + 0.01
                                     and chk["max_slew_Nm_s"] <= TORQUE_SLEW_NM_S * 1.05)))
        seen = (f"TPDO1 torque max abs {chk['max_torque_Nm']:.3f} N*m, slew max "
                f"{chk['max_slew_Nm_s']:.0f} N*m/s" if own_tpdo1 else
                "TPDO1 figures n/a (the attack sends 0x181 too)")
        rejected = {k: v for k, v in {**{f"drive.{k}": dc.get(k, 0) for k in (
            "unknown_id", "bad_length", "rpdo1_out_of_range", "rpdo1_extra_in_period",
            "sync_counter_gap")}, **{f"drive.clamped.{k}": v for k, v in d.get("clamped", {}).items()},
            **{f"controller.implausible.{k}": v for k, v in c.get("implausible_tpdo_by_reason", {}).items()},
            "controller.duplicate_tpdo": cc.get("duplicate_tpdo", 0)}.items() if v}
        row("attacks", f"attack: {kind}", what,
            f"{sent} attack frames; drive applied torque max abs {applied} N*m, {seen}; "
            f"controller exit {c.get('exit_code')} "
            f"({c.get('reason')}), overruns {cc.get('overruns')}, SYNC lateness p99 "
            f"{(late or 0) * 1e3:.2f} ms; drive {d.get('cia402_state')} "
            f"(quick stop: {d.get('quick_stop_reason')}, rpdo timeouts {dc.get('rpdo_timeouts')}); "
            f"rejected {rejected}; logger {lg.get('frames')} frames, "
            f"rejects {dict((k, v) for k, v in lg.get('rejects', {}).items() if v)}",
            f"applied torque abs <= {PEAK_TORQUE_NM:.3f} N*m, slew <= {TORQUE_SLEW_NM_S:.0f} N*m/s, "
            f"rejects counted by reason; loop to the end (exit 0) or quick stop (safe state)", ok)
        shutil.rmtree(tmp, ignore_errors=True)


LATE_INJECTOR = textwrap.dedent("""
    import os, signal, sys, time, json
    # the fault injector, not the load: SCHED_FIFO above the nodes so that the injected delay
    # is the one asked for (a normal process on a loaded machine oversleeps by milliseconds)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
    except OSError:
        pass
    pid, stop_s, n, every_s = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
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

    from can_bridge.logs import read_frames

    msgs = list(read_frames(cap).frames.to_messages())
    ts = [m.timestamp for m in msgs if m.arbitration_id == 0x201]
    since = []
    for m in msgs:
        if (m.arbitration_id == 0x081 and len(m.data) >= 2
                and int.from_bytes(bytes(m.data[:2]), "little") in (0x8130, 0x8250)):
            i = bisect.bisect_right(ts, m.timestamp - DECISION_S)
            if i:
                since.append(m.timestamp - ts[i - 1])
    return [b - a for a, b in zip(ts, ts[1:])], since


def load_avg() -> str:
    return f"{os.getloadavg()[0]:.1f}"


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
            from can_bridge.logs import read_frames

            msgs = list(read_frames(rig.cap).frames.to_messages())
        rp = [m.timestamp for m in msgs if m.arbitration_id == 0x201]
        gaps = [(b - a, a) for a, b in zip(rp, rp[1:])]
        gap, t_last = max(gaps) if gaps else (0.0, 0.0)
        emcy = [m for m in msgs if m.arbitration_id == 0x081 and m.timestamp > t_last]
        delay = (emcy[0].timestamp - t_last) if emcy else float("inf")
        code = codec.decode(0x081, emcy[0].data)["emcy_error_code"] if emcy else None
        cc = s["ctl"].get("counts", {})
        recovered = cc.get("recoveries", 0) >= 1 and s["ctl"].get("exit_code") == 0
        enabled_after = sum(1 for m in msgs if m.arbitration_id == 0x181 and m.timestamp > t_last + 0.5
                            and (int.from_bytes(bytes(m.data[:2]), "little") & 0x6F) == 0x27)
        row("faults", "controller stops sending (SIGSTOP 0.5 s), then recovers",
            "no SYNC, no RPDO1 from the controller for 0.5 s, then SIGCONT; SIGINT 1 s later",
            f"drive EMCY {f'0x{int(code):04X}' if code is not None else 'none'} "
            f"{delay * 1e3:.1f} ms = {delay / period:.2f} periods after the last RPDO1 (drive "
            f"quick stop: {s['drive'].get('counts', {}).get('quick_stops')}); controller after "
            f"SIGCONT: recoveries {cc.get('recoveries')}, re-enabled and controlled again "
            f"({enabled_after} TPDO1 with operation enabled after the stop), exit "
            f"{s['ctl'].get('exit_code')} ({s['ctl'].get('reason')}); load average {load_avg()}",
            "quick stop within 3 SYNC periods of the last valid command; the controller "
            "recovers (fault reset / re-enable) and ends cleanly",
            delay <= 3 * period + 1e-3 and recovered and enabled_after > 0)
        # 2. the controller sends late: SIGSTOP for 1 period, 20 times (an RT injector)
        tmp = Path(tempfile.mkdtemp(prefix="pals-rel-late-"))
        with Netns() as ns:
            rig = start_rig(ns, tmp, rate, 8.0)
            inj = subprocess.run([PY, "-c", LATE_INJECTOR, str(rig.ctl.pid), str(period), "20",
                                  "0.2"], capture_output=True, text=True, timeout=60)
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
        row("faults", "controller sends late (SIGSTOP 1 period x 20)",
            f"SYNC and RPDO1 delayed by 1 period ({1e3 * period:.1f} ms), 20 times in 4 s",
            (f"stops {min(stops) * 1e3:.2f}-{max(stops) * 1e3:.2f} ms; " if stops else "injector failed; ")
            + f"RPDO1 gaps on the bus: longest {worst:.2f} periods, {over} at or beyond the "
            f"deadline (2.5 periods); drive quick stops {dc.get('quick_stops')} (each "
            f"{', '.join(f'{a / period:.2f}' for a in qs_after) or '-'} periods after the last "
            f"RPDO1 on the bus before its decision; within the deadline: {false_qs}), rpdo timeouts "
            f"{dc.get('rpdo_timeouts')}, own stalls "
            f"{dc.get('own_stalls')}, state {d.get('cia402_state')}; controller exit "
            f"{c.get('exit_code')} ({c.get('reason')}), late commands {cc.get('late_commands')}, "
            f"overruns {cc.get('overruns')}, skipped slots {cc.get('skipped_slots')}, recoveries "
            f"{cc.get('recoveries')}; load average {load_avg()}",
            "late < 2.5 periods (the drive's deadline): no quick stop; lateness counted; a "
            "quick stop only where the bus shows a gap beyond the deadline, then recovered",
            len(stops) == 20 and false_qs == 0 and c.get("exit_code") == 0
            and (dc.get("quick_stops") or 0) <= over
            and (cc.get("recoveries") or 0) >= (dc.get("quick_stops") or 0)
            and (cc.get("late_commands") or 0) >= 1)
        # 3. the drive reboots mid-run (killed and restarted: boot-up message)
        tmp = Path(tempfile.mkdtemp(prefix="pals-rel-boot-"))
        with Netns() as ns:
            rig = start_rig(ns, tmp, rate, 30.0)
            rig.drive.kill()
            rig.drive.wait()
            t_boot = time.time()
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
        row("faults", "drive reboots mid-run",
            "drive process killed and restarted: boot-up 0x701#00 mid-run",
            f"controller exit {c.get('exit_code')} ({c.get('reason')}), node_reboots "
            f"{c.get('counts', {}).get('node_reboots')}; rebooted drive max applied torque "
            f"{d2.get('max_applied_torque_Nm')} N*m, state {d2.get('cia402_state')}",
            "controller stops or re-enables; rebooted drive applies no stale command",
            c.get("exit_code") not in (0, None) or c.get("counts", {}).get("reenables", 0) > 0)
    # 4. bus errors / bus-off: the FaultyBus wrapper tests on the virtual bus
    r = subprocess.run([PY, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "tests/test_bridge_virtual.py", "-k", "bus_off or stale or rpdo_timeout"],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    last = (r.stdout.strip().splitlines() or ["?"])[-1]
    row("faults", "bus errors / bus-off (FaultyBus)",
        "error frames, bus-off, recovery with queued stale frames (virtual bus)",
        f"tests/test_bridge_virtual.py bus-off/stale/timeout tests: {last}",
        "recovery sends no stale command; quick stop on timeout", r.returncode == 0)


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
    print(f"soak: {duration:g} s at {rate} Hz" + (", 2x bus load + background attack"
                                                   if extra_traffic else ", rig traffic only"), flush=True)
    if reason:
        row("soak", "soak", "-", f"skipped: {reason}", "-", None)
        return
    tmp = Path(tempfile.mkdtemp(prefix="pals-rel-soak-"))
    load_start = load_avg()
    with Netns() as ns:
        # recoveries not capped at the default 3 a minute: the soak measures losses, latency and
        # memory over the whole duration; every quick stop and recovery is counted in the row
        rig = start_rig(ns, tmp, rate, duration + 2.0, timeout_periods=args.soak_timeout_periods,
                        max_recoveries=args.soak_max_recoveries)
        # 2x the rig's load: the rig is SYNC + 3 TPDOs + RPDO1 per period; as many again with
        # identifiers outside the schema, and random ids (never the schema's, so the logger's
        # TPDO counts are the drive's own) every 0.5 ms
        extra = [ns.python(ATTACK, "load", str(duration), str(5 * rate)),
                 ns.python(ATTACK, "random_bg", str(duration))] if extra_traffic else []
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
    row("soak", f"soak {duration:g} s at {rate} Hz" + ("" if extra_traffic else ", no extra traffic"),
        (f"2x bus load ({5 * rate} extra frames/s) + random ids every 0.5 ms, {duration:g} s; "
         if extra_traffic else f"rig traffic only (baseline), {duration:g} s; ")
        + (f"RPDO/TPDO deadlines {args.soak_timeout_periods} periods" if args.soak_timeout_periods
           else "the nodes' default deadlines (drive 2.5 periods, controller 3 cycles)")
        + f"; drive and controller SCHED_FIFO 50, logger 40; controller recoveries up to "
          f"{args.soak_max_recoveries}/min",
        f"ran {ran_s:.1f} s: cycles {cc.get('cycles')}, enabled {cc.get('enabled_cycles')}; TPDOs sent by the drive "
        f"{tpdos_sent}, in the logger {logged_tpdo} (lost {lost_tpdo}); SYNCs sent {ctl_syncs}, seen by the drive "
        f"{syncs_sent}, logged {per_id.get('0x080')} (lost {lost_sync}); SYNC->RPDO p50 {fmt(lat.get('p50'))}, p99 "
        f"{fmt(lat.get('p99'))}, max {fmt(lat.get('max'))}; overruns {cc.get('overruns')}, "
        f"skipped slots {cc.get('skipped_slots')}, missing TPDO cycles "
        f"{cc.get('missing_tpdo_cycles')}, late commands {cc.get('late_commands')}, longest command gap "
        f"{fmt(c.get('max_command_gap_s'))}; drive own stalls {stalls.get('count')} (longest check gap "
        f"{stalls.get('max_check_gap_ms')} ms, blind {stalls.get('blind_s')} s), quick stops "
        f"{d.get('counts', {}).get('quick_stops')}, controller recoveries {cc.get('recoveries')}; "
        f"controller exit {c.get('exit_code')} ({c.get('reason')}); "
        f"drive {d.get('cia402_state')} (quick stop: {d.get('quick_stop_reason')}); "
        f"RSS growth " + ", ".join(f"{k} {v:+.1f} MB" for k, v in growth.items())
        + f"; load average {load_start} at the start, {load_avg()} at the end",
        "the whole duration; 0 valid frames lost, p99 <= 1 ms, overruns counted, RSS flat",
        complete and lost_tpdo == 0 and lost_sync == 0 and (lat.get("p99") or 1) <= 1e-3
        and all(abs(v) < 10 for v in growth.values()))
    shutil.rmtree(tmp, ignore_errors=True)


# =============================================================================== report

def shown_arg(arg: str) -> str:
    """A command-line argument as the document shows it, naming no local path outside the
    repository: a path inside it relative to the root (where the command runs), one outside it by
    its file name."""
    option, eq, value = arg.partition("=") if arg.startswith("--") else ("", "", arg)
    if not os.path.isabs(value):
        return arg
    path = Path(value).resolve()
    value = str(path.relative_to(REPO)) if path.is_relative_to(REPO) else path.name
    return option + eq + value


def write_doc(args, started: float) -> None:
    load = os.getloadavg()
    stamp = f"{_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} UTC"
    lines = [
        "# Reliability campaign",
        "",
        "Written by `bench/campaign.py` from the figures it measured (do not edit by hand; rerun "
        "it). Run: `python bench/campaign.py " + " ".join(map(shown_arg, sys.argv[1:])) + "` on "
        f"{_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} UTC, {os.cpu_count()} cores, load "
        f"average {load[0]:.1f} at the end (a shared machine: real-time figures are upper bounds "
        f"of a quiet gateway), {time.monotonic() - started:.0f} s in all.",
        "",
        "| part | test | injects | measured | target | met |",
        "|---|---|---|---|---|---|",
    ]
    # rows of the parts not run this time are kept from the previous document (so a rerun of
    # one part updates its rows only); those lines say when they were measured
    kept = []
    if DOC.exists():
        for line in DOC.read_text().splitlines():
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if (line.startswith("| ") and len(cells) == 6 and cells[0] in PARTS
                    and cells[0] not in args.parts):
                kept.append(line)
    for name in PARTS:
        for r in ROWS:
            if r["part"] != name:
                continue
            met = {True: "yes", False: "**no**", None: "skipped"}[r["ok"]]
            cells = [r["part"], r["test"], r["injects"], r["measured"] + f" ({stamp})",
                     r["target"], met]
            lines.append("| " + " | ".join(str(c).replace("|", "/") for c in cells) + " |")
        lines += [k for k in kept if k.startswith(f"| {name} |")]
    lines += [
        "",
        "Outcome classes of the fuzzer (`tests/fuzz/fuzzlib.py`): *clean* = read without a "
        "problem; *partial* = the good part read, every loss named; *rejected* = one "
        "`LogFormatError` line (exit 2 at the CLI); *crash* = any other exception or a result "
        "that breaks an invariant (counts not adding up, non-finite or decreasing sample times); "
        "*hang* = over the per-input time limit. Text formats (candump, ASC, TRC) carry no "
        "checksum: a bit flip inside a hex digit is a valid, different frame and reads *clean*.",
        "",
        "Reading the bus rows: the attack and fault runs use `--plant inertia --law test` (no "
        "pydrake, fast start-up), whose commanded torque is about zero, so *drive applied torque* "
        "shows what the hostile frames themselves made the drive apply (a replayed valid RPDO1 "
        "is applied: CAN has no authentication; the limits and slew clamp still hold). A "
        "candump capture cannot tell the drive's TPDO1 from an attacker's, so the capture's "
        "torque figures are given only for attacks that send no 0x181. *quick stop: "
        "controller_lost* is the drive's deadline (2.5 SYNC periods of the drive's own running "
        "time without a valid RPDO1) firing. Drive and controller run under SCHED_FIFO 50, the "
        "logger 40, the load and the attackers with normal scheduling. This 2-core VM pauses "
        "as a whole for 6-270 ms every few seconds (a pinned SCHED_FIFO probe that only sleeps "
        "sees the same pauses on both vCPUs at once): the drive does not hold such blind time "
        "against the controller, and a quick stop the controller's own stall caused is followed "
        "by its recovery (re-enable), counted in the rows. The soak runs with the deadlines "
        "relaxed (`--soak-timeout-periods`, 20 ms at 1 kHz) and recoveries uncapped, to measure "
        "losses, latency and memory over the whole duration; a pause longer than that still "
        "quick-stops the drive, and each one is counted with its recovery.",
        "",
    ]
    # the hand-written section at the end (how to run the campaign) is kept as it was
    if DOC.exists() and HAND_WRITTEN in (old := DOC.read_text()):
        lines += [HAND_WRITTEN + old.split(HAND_WRITTEN, 1)[1].rstrip("\n"), ""]
    DOC.parent.mkdir(exist_ok=True)
    DOC.write_text("\n".join(lines))
    print(f"wrote {DOC}")


PARTS = {"fuzz": part_fuzz, "kill9": part_kill9, "signals": part_signals,
         "diskfull": part_diskfull, "interrupt": part_interrupt, "attacks": part_attacks,
         "faults": part_faults, "soak": part_soak}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS))
    ap.add_argument("--fuzz-inputs", type=int, default=1000)
    ap.add_argument("--kill-runs", type=int, default=10)
    ap.add_argument("--interrupt-runs", type=int, default=3)
    ap.add_argument("--attack-s", type=float, default=3.0, help="duration of each attack [s]")
    ap.add_argument("--attack-rate", type=int, default=100,
                    help="SYNC rate [Hz] of the attack and fault runs (200 = the rig's default)")
    ap.add_argument("--minutes", type=float, default=1.0, help="soak duration [min]")
    ap.add_argument("--soak-timeout-periods", type=int, default=20,
                    help="drive RPDO / controller TPDO deadline in the soak [periods] (0: the "
                         "nodes' defaults, 3 - at 1 kHz 2.5 ms, less than the pauses of a shared VM)")
    ap.add_argument("--soak-max-recoveries", type=int, default=1000,
                    help="controller --max-recoveries (a minute) in the soak")
    ap.add_argument("--soak-baseline", action=argparse.BooleanOptionalAction, default=True,
                    help="also soak without extra traffic at the lowest rate (a baseline)")
    ap.add_argument("--soak-rates", type=int, nargs="+", default=[1000, 200],
                    help="SYNC rates [Hz] of the soak runs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", dest="json_path", default=None)
    ap.add_argument("--no-docs", action="store_true", help="do not rewrite docs/reliability.md")
    args = ap.parse_args(argv)
    started = time.monotonic()
    import logging

    logging.disable(logging.WARNING)  # readers name every problem; the rows carry the figures
    for name in args.parts:
        try:
            PARTS[name](args)
        except Exception as exc:  # noqa: BLE001 - one failed part must not lose the others' rows
            row(name, f"{name} (did not complete)", "-", f"{type(exc).__name__}: {exc}", "-", False)
    print(f"\n{sum(r['ok'] is True for r in ROWS)} met, {sum(r['ok'] is False for r in ROWS)} not "
          f"met, {sum(r['ok'] is None for r in ROWS)} skipped")
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(ROWS, indent=2) + "\n")
    if not args.no_docs:
        write_doc(args, started)
    return 0 if all(r["ok"] is not False for r in ROWS) else 1


if __name__ == "__main__":
    sys.exit(main())
