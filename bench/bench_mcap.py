"""Benchmark of the MCAP message encodings, protobuf (the default) against JSON, side by side.

The data: the 50 s passive sweep (``pals simulate --scheme passive --road sweep``, 6 topics at
1 kHz, 300 k messages), simulated here with ``--encoding json`` or given by ``--source``. In
one run, each measurement in a fresh interpreter, best of ``--repeats`` (CPU time is the
process's own, wall time includes waiting on a shared machine): ``McapLogWriter`` writing the
run; ``read_mcap`` (numpy columns) and ``load_log`` (+ the report's DataFrames) of each file;
the whole ``pals report FILE --json`` process and ``pals report --help``; file sizes; raw CAN
``write_raw_can_block`` and ``read_mcap`` of ``--frames`` frames; protobuf with float32 values
(``--precision float32``), also without indexes (``--index none``): write, read, size. Rates
in messages/s, and protobuf / JSON. Goals: writing >= 2 M messages/s, ``pals report`` reading
>= 3 M messages/s, files <= 40 % of the JSON file of the goal's day (21.03 MB; docs/mcap.md).

    python bench/bench_mcap.py [--repeats 3] [--frames 1000000] [--keep DIR] [--source FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENCODINGS = ("protobuf", "json")
#: the JSON file of the sweep on the day the size goal was set (the previous JSON writer) [bytes]
GOAL_BASE_BYTES = 21.03e6

CHILD = r"""
import json, sys, time
sys.path.insert(0, {repo!r})
import numpy as np
from analysis.schema import TOPICS_BY_NAME
from can_bridge.logfiles import McapLogWriter, load_log, read_mcap
import analysis.log_tables, pyarrow.json, zstandard, mcap.writer, mcap.records  # start-up

what, src, out, encoding = {what!r}, {src!r}, {out!r}, {encoding!r}
precision, indexed = {precision!r}, {indexed!r}
if what == "write":
    log = read_mcap(src)
    topics = {{k: (c["time_s"], np.column_stack([v for s, v in c.items() if s != "time_s"]))
              for k, c in log.topics.items()}}
    n = sum(t.size for t, _v in topics.values())
    c0, w0 = time.process_time(), time.perf_counter()
    with McapLogWriter(out, encoding=encoding, precision=precision, indexed=indexed) as w:
        for name, (t, v) in topics.items():
            w.add_topic(TOPICS_BY_NAME[name])
            w.write_block(name, t, v)
elif what == "read":
    c0, w0 = time.process_time(), time.perf_counter()
    log = read_mcap(src)
    n = log.message_count
elif what == "load":
    c0, w0 = time.process_time(), time.perf_counter()
    loaded = load_log(src)
    n = sum(len(df) for df in loaded.topics.values())
elif what == "raw-write":
    n = {frames}
    rng = np.random.default_rng(0)
    t = np.arange(n) * 2e-4
    ids = rng.choice([0x80, 0x181, 0x281, 0x201, 0x701], n)
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    dlc = rng.integers(0, 9, n)
    c0, w0 = time.process_time(), time.perf_counter()
    with McapLogWriter(out, encoding=encoding, atomic=False, flush_interval_s=float("inf")) as w:
        w.write_raw_can_block(t, ids, data, dlc)
elif what == "raw-read":
    c0, w0 = time.process_time(), time.perf_counter()
    log = read_mcap(src)
    n = len(log.raw_can["time_s"])
print(json.dumps({{"n": n, "cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - w0}}))
"""


def child(
    what: str,
    src: str = "",
    out: str = "",
    encoding: str = "protobuf",
    frames: int = 0,
    precision: str = "float64",
    indexed: bool = True,
) -> dict:
    code = CHILD.format(
        repo=REPO,
        what=what,
        src=src,
        out=out,
        encoding=encoding,
        frames=frames,
        precision=precision,
        indexed=indexed,
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    if proc.returncode:
        sys.exit(f"error: {what} {encoding}: {proc.stderr.strip().splitlines()[-1]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def best(runs: list[dict]) -> dict:
    return {
        "n": runs[0]["n"],
        "cpu_s": min(r["cpu_s"] for r in runs),
        "wall_s": min(r["wall_s"] for r in runs),
    }


def whole_process(args: list[str]) -> dict:
    """Wall and CPU time [s] of a ``pals`` command run as the user runs it."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "pals_cli.main", *args], capture_output=True, text=True, cwd=REPO
    )
    wall = time.perf_counter() - w0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode:
        sys.exit(f"error: pals {' '.join(args)}: {proc.stderr.strip()}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu}


def rate(n: int, seconds: float) -> str:
    return f"{n / seconds / 1e6:6.2f} M/s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--frames", type=int, default=1_000_000, help="raw CAN frames to write and read"
    )
    ap.add_argument("--keep", metavar="DIR", help="keep the files in DIR")
    ap.add_argument(
        "--source",
        metavar="FILE",
        help="the data: an MCAP file of that run (default: simulated here)",
    )
    args = ap.parse_args()
    workdir = args.keep or tempfile.mkdtemp(prefix="bench-mcap-")
    os.makedirs(workdir, exist_ok=True)
    src = args.source or os.path.join(workdir, "simulate-json.mcap")
    if not args.source:
        print(
            "pals simulate --scheme passive --road sweep --encoding json (the data, written "
            "once) ...",
            flush=True,
        )
        whole_process(
            [
                "simulate",
                "--scheme",
                "passive",
                "--road",
                "sweep",
                "--encoding",
                "json",
                "--out",
                src,
            ]
        )

    files = {e: os.path.join(workdir, f"sweep-{e}.mcap") for e in ENCODINGS}
    res: dict[str, dict] = {}
    for e in ENCODINGS:
        res[e] = {"write": best([child("write", src, files[e], e) for _ in range(args.repeats)])}
        res[e]["read"] = best([child("read", files[e]) for _ in range(args.repeats)])
        res[e]["load"] = best([child("load", files[e]) for _ in range(args.repeats)])
        runs = [whole_process(["report", files[e], "--json"]) for _ in range(args.repeats)]
        res[e]["report"] = {
            "n": res[e]["read"]["n"],
            "cpu_s": min(r["cpu_s"] for r in runs),
            "wall_s": min(r["wall_s"] for r in runs),
        }
        res[e]["size"] = os.path.getsize(files[e])
        raw = os.path.join(workdir, f"raw-{e}.mcap")
        res[e]["raw-write"] = best(
            [
                child("raw-write", out=raw, encoding=e, frames=args.frames)
                for _ in range(args.repeats)
            ]
        )
        res[e]["raw-read"] = best([child("raw-read", raw) for _ in range(args.repeats)])
        res[e]["raw-size"] = os.path.getsize(raw)
    for key, indexed in (("f32", True), ("f32-bare", False)):
        out = os.path.join(workdir, f"sweep-protobuf-{key}.mcap")
        runs = [
            child("write", src, out, "protobuf", precision="float32", indexed=indexed)
            for _ in range(args.repeats)
        ]
        res[key] = {"write": best(runs)}
        res[key]["read"] = best([child("read", out) for _ in range(args.repeats)])
        res[key]["load"] = best([child("load", out) for _ in range(args.repeats)])
        res[key]["size"] = os.path.getsize(out)
    helps = [whole_process(["report", "--help"]) for _ in range(args.repeats)]
    start_up = {"cpu_s": min(r["cpu_s"] for r in helps), "wall_s": min(r["wall_s"] for r in helps)}
    pb, js = res["protobuf"], res["json"]
    n = pb["write"]["n"]
    print(f"\n50 s passive sweep, {n} messages; best of {args.repeats}, CPU (wall)")
    print(f"{'':34s}{'protobuf':>24s}{'json':>24s}{'protobuf/json':>16s}")
    for key, label in (
        ("write", "McapLogWriter"),
        ("read", "read_mcap"),
        ("load", "load_log (read + DataFrames)"),
        ("report", "pals report, whole process"),
        ("raw-write", f"raw CAN write, {args.frames} frames"),
        ("raw-read", "raw CAN read_mcap"),
    ):
        a, b = pb[key], js[key]
        print(
            f"{label:34s}{rate(a['n'], a['cpu_s'])} ({rate(a['n'], a['wall_s'])})"
            f"{rate(b['n'], b['cpu_s'])} ({rate(b['n'], b['wall_s'])})"
            f"{b['cpu_s'] / a['cpu_s']:12.1f}x"
        )
    print(
        f"{'(pals report --help: start-up)':34s}{start_up['cpu_s']:15.2f} s "
        f"({start_up['wall_s']:.2f} s)"
    )
    print(
        f"{'file size [MB]':34s}{pb['size'] / 1e6:24.2f}{js['size'] / 1e6:24.2f}"
        f"{100 * pb['size'] / js['size']:14.0f} %"
    )
    print(
        f"{'raw CAN file size [MB]':34s}{pb['raw-size'] / 1e6:24.2f}{js['raw-size'] / 1e6:24.2f}"
        f"{100 * pb['raw-size'] / js['raw-size']:14.0f} %"
    )
    f, bare = res["f32"], res["f32-bare"]
    print(
        f"\nprotobuf, --precision float32 (values rounded to float32), CPU (wall)"
        f"{'indexed':>14s}{'--index none':>24s}"
    )
    for key, label in (
        ("write", "McapLogWriter"),
        ("read", "read_mcap"),
        ("load", "load_log (read + DataFrames)"),
    ):
        a, b = f[key], bare[key]
        print(
            f"{label:34s}{rate(a['n'], a['cpu_s'])} ({rate(a['n'], a['wall_s'])})"
            f"{rate(b['n'], b['cpu_s'])} ({rate(b['n'], b['wall_s'])})"
        )
    print(f"{'file size [MB]':34s}{f['size'] / 1e6:24.2f}{bare['size'] / 1e6:24.2f}")
    print(
        f"{'of the goal (21.03 MB JSON)':34s}{100 * f['size'] / GOAL_BASE_BYTES:22.0f} %"
        f"{100 * bare['size'] / GOAL_BASE_BYTES:22.0f} %"
    )
    print(
        f"\nGoals: write >= 2 M messages/s: {rate(n, pb['write']['cpu_s'])} CPU; "
        f"pals report reading >= 3 M messages/s: {rate(n, pb['read']['cpu_s'])} CPU read_mcap, "
        f"{rate(n, pb['report']['cpu_s'])} CPU whole process; "
        f"size <= 40 % of 21.03 MB: {100 * pb['size'] / GOAL_BASE_BYTES:.0f} % "
        f"({100 * pb['size'] / js['size']:.0f} % of today's JSON), float32 "
        f"{100 * f['size'] / GOAL_BASE_BYTES:.0f} %, float32 unindexed "
        f"{100 * bare['size'] / GOAL_BASE_BYTES:.0f} %"
    )
    if not args.keep:
        for name in os.listdir(workdir):
            os.remove(os.path.join(workdir, name))
        os.rmdir(workdir)


if __name__ == "__main__":
    main()
