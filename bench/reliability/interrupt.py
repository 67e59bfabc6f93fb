"""Part ``interrupt``: Ctrl-C (SIGINT) of ``pals simulate`` and ``pals sweep`` at random moments.

Target: no output file that is not complete (temporary names, renamed when complete), no
traceback; an interrupted sweep resumed by the same command completes.
"""

from __future__ import annotations

import random
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from reliability.common import PY, REPO, row


def part_interrupt(args) -> None:
    print("interrupt: Ctrl-C of pals simulate / pals sweep", flush=True)
    rng = random.Random(args.seed + 1)
    from analysis.errors import PalsError
    from can_bridge.logfiles import read_mcap

    results = []
    for k in range(args.interrupt_runs):
        tmp = Path(tempfile.mkdtemp(prefix="pals-rel-int-"))
        out = tmp / "sim.mcap"
        proc = subprocess.Popen(
            [
                PY,
                "-m",
                "pals_cli.main",
                "simulate",
                "--scheme",
                "torque",
                "--duration",
                "20",
                "--out",
                str(out),
            ],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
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
        print(
            f"    simulate SIGINT at {delay:.1f} s: exit {proc.returncode}, output {state}, "
            f"leftovers {leftovers}, stderr {err.strip().splitlines()[-1:]}",
            flush=True,
        )
        shutil.rmtree(tmp, ignore_errors=True)
    row(
        "interrupt",
        "Ctrl-C of pals simulate",
        f"SIGINT at a random moment (2-14 s) of a 20-s simulation, {args.interrupt_runs} runs",
        f"{sum(results)}/{len(results)} left no corrupt or partial file and no traceback",
        "no corrupt output (temporary name, renamed when complete)",
        all(results),
    )
    # sweep: interrupted, then resumed: the store must be consistent
    tmp = Path(tempfile.mkdtemp(prefix="pals-rel-sweep-"))
    cmd = [
        PY,
        "-m",
        "pals_cli.main",
        "sweep",
        "--scheme",
        "passive",
        "--road",
        "harmonic",
        "--vary",
        "alpha=0.005:0.03:8",
        "--duration",
        "5",
        "--out",
        str(tmp / "sw"),
    ]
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
    row(
        "interrupt",
        "Ctrl-C of pals sweep, then resume",
        "SIGINT 6-12 s into an 8-case sweep, then the same command again",
        f"interrupted exit {proc.returncode}"
        f"{'' if interrupted else ' (finished before the SIGINT: nothing tested)'}; "
        f"resumed exit {r2.returncode}; "
        f"temporary files left {partial}; traceback {'yes' if tb else 'no'}",
        "no corrupt output; the rerun completes",
        ok,
    )
    shutil.rmtree(tmp, ignore_errors=True)
