"""Parts ``kill9``, ``signals``, ``diskfull``: the gateway logger killed, stopped, starved of disk.

``pals bridge log`` (pydrake blocked) writes .mcap/.blf/.log while the 5-s shared rig sample is
replayed at its recorded pace on python-can's in-process ``virtual`` bus:

* ``kill9``: SIGKILLed at a random frame, ``--kill-runs`` times: every file must stay readable;
  lost bus time per kill and format (sent - last readable frame) as a distribution;
* ``signals``: SIGINT and SIGTERM: exit 0, every file finalised, summary written;
* ``diskfull``: writing into a tmpfs of a few hundred kB (mounted here, as root): one clear
  error line, non-zero exit, what was written stays readable.
"""

from __future__ import annotations

import itertools
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from reliability.common import REPO, SAMPLE, pct, row

sys.path.append(str(REPO / "tests"))  # after the rest: no shadowing
import log_feeder  # noqa: E402  (the logger fed the sample, as tests/test_logger.py runs it)
from log_feeder import read_progress  # noqa: E402

_feed_n = itertools.count()


def start_logger(tmp: Path, outs: list[Path], loops: int = 1) -> tuple[subprocess.Popen, Path]:
    progress = tmp / "progress"
    channel = f"rel-{os.getpid()}-{next(_feed_n)}"
    return log_feeder.start(SAMPLE, outs, progress, channel, loops), progress


def wait_frames(progress: Path, frames: int, timeout_s: float = 60.0) -> tuple[int, float]:
    return log_feeder.wait_frames(progress, frames, timeout_s, error=RuntimeError)


def last_readable(path: Path) -> tuple[float | None, str]:
    """Last frame timestamp [s, as sent] a reader recovers from ``path``, and the problems."""
    from analysis.errors import PalsError

    try:
        if path.suffix == ".mcap":
            from can_bridge.logfiles import read_mcap

            m = read_mcap(path)
            if m.raw_can is None or not len(m.raw_can):
                return None, "; ".join(m.warnings) or "no frames"
            return float(m.raw_can["time_s"].max()), "; ".join(m.warnings)
        from can_bridge.logfiles import read_frames

        p = read_frames(path)
        if not len(p.frames):
            return None, "; ".join(p.problems) or "no frames"
        return float(p.frames.timestamp.max()), "; ".join(p.problems)
    except PalsError as exc:
        return None, str(exc)


def part_kill9(args) -> None:
    from can_bridge.logfiles import read_frames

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
        print(
            f"    run {run + 1}: killed after frame {at}: lost "
            + ", ".join(f"{k} {v[-1]:.3f} s" for k, v in lost.items() if v),
            flush=True,
        )
    for suffix, xs in lost.items():
        ok = bool(xs) and unreadable[suffix] == 0 and max(xs) <= 1.0
        row(
            "kill9",
            f"kill -9 logger, {suffix}",
            f"SIGKILL at a random frame of the 5-s rig sample, {args.kill_runs} runs",
            (
                f"readable {len(xs)}/{len(xs) + unreadable[suffix]}; lost bus time p50 "
                f"{pct(xs, 50):.3f} s, p90 {pct(xs, 90):.3f} s, max {max(xs):.3f} s"
            )
            if xs
            else f"unreadable {unreadable[suffix]}",
            "every file readable; lost <= one chunk, <= 1 s",
            ok,
        )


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
                from can_bridge.logfiles import read_mcap

                m = read_mcap(o)
                got = len(m.raw_can["time_s"]) if m.raw_can is not None else 0
                why = m.warnings
                if not m.complete:
                    why = why + ["no footer"]
            else:
                from can_bridge.logfiles import read_frames

                p = read_frames(o)
                got, why = len(p.frames), p.problems
            if got != frames or why:
                problems.append(f"{o.suffix}: {got} frames {why}")
        ok = proc.returncode == 0 and not problems and frames >= n
        row(
            "signals",
            f"{signal.Signals(sig).name} logger",
            f"{signal.Signals(sig).name} after {n} frames, writing .mcap .blf .log .asc .trc",
            f"exit {proc.returncode}; {frames} frames in the summary; "
            + ("every file finalised and complete" if not problems else "; ".join(problems)),
            "exit 0, every file finalised, summary written",
            ok,
        )
        shutil.rmtree(tmp, ignore_errors=True)


def part_diskfull(args) -> None:
    print("diskfull: the logger on a small tmpfs", flush=True)
    mnt = Path(tempfile.mkdtemp(prefix="pals-rel-full-"))
    size_kb = 256
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        row(
            "diskfull",
            "disk full while logging",
            f"{size_kb} kB tmpfs",
            f"skipped: cannot mount a tmpfs ({r.stderr.strip()})",
            "-",
            None,
        )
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
        ok = (
            proc.returncode not in (0, None)
            and not traceback
            and not hung
            and any("error" in ln.lower() for ln in err_lines)
            and all(readable.values())
        )
        first_err = next(
            (ln for ln in err_lines if ln.startswith("error:")),
            next((ln for ln in err_lines if "error" in ln.lower()), "(no error line)"),
        )
        row(
            "diskfull",
            "disk full while logging",
            f"{size_kb} kB tmpfs, .mcap .blf .log, 15 s of rig traffic ({sent} frames sent)",
            f"exit {proc.returncode}{' after SIGINT (kept running)' if hung else ''}; "
            f"{'traceback; ' if traceback else ''}stderr: {first_err[:120]!r}; readable: "
            + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in readable.items()),
            "one clear error line, exit != 0, written part readable",
            ok,
        )
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
        shutil.rmtree(mnt, ignore_errors=True)
