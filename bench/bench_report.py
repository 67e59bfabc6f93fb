"""Benchmark of `pals report` end to end on a generated rig CAN log, and of MCAP reading.

Measured in one run, each measurement in a fresh interpreter (its peak RSS is its own): the
end-to-end report [frames/s, wall and CPU] of a candump ``-L`` log of the rig schema at 1 kHz
SYNC (``report_logs`` as ``pals report`` calls it, best of ``--repeats``), its peak RSS and
imports, with either candump parser (``PALS_CANDUMP_PARSER``), with ``--all-signals`` every
signal decoded, the ``pals report --json`` and ``--help`` commands; python-can + cantools per
frame on ``--reference-frames`` frames; asammdf on an MF4 of ``--mf4-frames`` frames; MCAP
writing and a first (cold) read of a simulate-like log [messages/s and signal samples/s].
Targets: >= 3 M frames/s end to end, >= 10x cantools, >= 3x asammdf, <= 2 GB for the 1-hour
log (``--minutes 60``), MCAP >= 3 M messages/s read. CPU time is this process's own work,
wall time includes waiting on a shared machine.

    python bench/bench_report.py [--minutes 1] [--log FILE] [--mcap-seconds 60] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
sys.path.insert(0, os.path.join(REPO, "bench"))


def rig_frames(seconds: float, sync_hz: float = 1000.0, seed: int = 0):
    """Frames of the rig bus: per SYNC: SYNC, drive TPDO1+TPDO2, rig I/O TPDO1, RPDO1; heartbeats
    of nodes 1 and 2 every 100 ms. Signals: a 2 Hz harmonic response with noise."""
    from can_bridge.decode import Frames

    rng = np.random.default_rng(seed)
    n = int(seconds * sync_hz)
    t_sync = 1797000000.0 + np.arange(n) / sync_hz
    ph = 2 * np.pi * 2.0 * (t_sync - t_sync[0])

    def le(values, width):
        v = np.asarray(values).astype(np.int64) & ((1 << (8 * width)) - 1)
        return ((v[:, None] >> (8 * np.arange(width))) & 0xFF).astype(np.uint8)

    acc = np.round(2000 * np.sin(ph) + rng.normal(0, 20, n))  # 0.001 m/s^2
    defl = np.round(1000 * np.sin(ph - 1.0) + rng.normal(0, 5, n))  # 0.01 mm
    road = np.round(1375 * np.sin(ph - 0.3))  # 0.01 mm
    vel = np.round(60000 * np.cos(ph - 1.0))  # 0.01 rpm
    cur = np.round(400 * np.sin(ph + 0.5) + rng.normal(0, 3, n))  # per mille of 5.62 A
    pos = np.round(131072 * 40 * 0.01 * np.sin(ph - 1.0))  # motor increments
    torque = np.round(cur * 5.62 * 0.51 / 2.866)  # per mille of 2.866 N*m

    parts = []

    def add(dt, cob, payload):
        m = payload.shape[0]
        data = np.zeros((m, 8), np.uint8)
        data[:, : payload.shape[1]] = payload
        parts.append((t_sync[:m] + dt, np.full(m, cob), np.full(m, payload.shape[1]), data))

    add(0.0, 0x080, np.zeros((n, 0), np.uint8))
    add(120e-6, 0x181, np.hstack([le(np.full(n, 0x27), 2), le(pos, 4), le(torque, 2)]))
    add(
        250e-6,
        0x281,
        np.hstack([le(vel, 4), le(cur, 2), le(np.full(n, 10), 1), le(np.zeros(n), 1)]),
    )
    add(380e-6, 0x182, np.hstack([le(acc, 2), le(defl, 2), le(road, 2), le(np.arange(n) % 256, 1)]))
    add(720e-6, 0x201, np.hstack([le(np.full(n, 0x0F), 2), le(np.zeros(n), 4), le(torque, 2)]))
    hb = np.arange(0, n, int(sync_hz / 10))
    for node in (1, 2):
        m = hb.size
        data = np.zeros((m, 8), np.uint8)
        data[:, 0] = 5
        parts.append(
            (t_sync[hb] + 900e-6 + node * 1e-4, np.full(m, 0x700 + node), np.ones(m), data)
        )
    t = np.concatenate([p[0] for p in parts])
    order = np.argsort(t, kind="stable")
    return Frames(
        t[order],
        np.concatenate([p[1] for p in parts])[order],
        np.concatenate([p[2] for p in parts])[order],
        np.concatenate([p[3] for p in parts])[order],
        np.zeros(t.size, np.uint8),
        "can0",
    )


CHILD = """
import json, sys, time
sys.path.insert(0, {repo!r})
w0, c0 = time.perf_counter(), time.process_time()
tuned = False
if {tune!r}:
    from pals_cli.report import tune_malloc  # as the `pals report` command does
    tuned = tune_malloc()
import analysis.report  # imported before the clock, as before report_logs loaded it lazily
import can_bridge.logfiles.load
from pals_cli.report import report_logs
from analysis.log_tables import REPORT_SIGNALS
import can_bridge.logfiles.candump
imp = time.perf_counter() - w0
w1, c1 = time.perf_counter(), time.process_time()
r = report_logs([{path!r}], signals=None if {all_signals!r} else REPORT_SIGNALS)
wall, cpu = time.perf_counter() - w1, time.process_time() - c1
import os
engine = can_bridge.logfiles.candump.candump_engine(size_hint=os.path.getsize({path!r}))
assert r.logs, r.problems
peak = 0.0
for line in open("/proc/self/status"):
    if line.startswith("VmHWM:"):
        peak = int(line.split()[1]) / 1024.0
print(json.dumps({{"seconds": wall, "cpu_s": cpu, "import_s": imp, "peak_mb": peak,
                  "pydrake": "pydrake" in sys.modules, "frames": r.logs[0].frames, "tuned": tuned,
                  "engine": engine, "numba": "numba" in sys.modules,
                  "report": r.to_json()}}))
"""


def _child(
    path: str, all_signals: bool = False, tune: bool = True, parser: str | None = None
) -> dict:
    """``report_logs`` in a fresh interpreter; ``parser``: PALS_CANDUMP_PARSER for it (None:
    as the environment has it, normally unset = "auto")."""
    env = dict(os.environ)
    if parser is not None:
        env["PALS_CANDUMP_PARSER"] = parser
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            CHILD.format(repo=REPO, path=path, all_signals=all_signals, tune=tune),
        ],
        capture_output=True,
        text=True,
        check=True,
        env=env,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _stage(stage: str, *args) -> dict:
    """One stage of bench/bench_decode.py (cantools, asammdf) in a fresh interpreter."""
    proc = subprocess.run(
        [
            sys.executable,
            os.path.join(REPO, "bench", "bench_decode.py"),
            "--stage",
            stage,
            *map(str, args),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _best(runs: list[dict], n: int) -> tuple[dict, float, float, str]:
    """The fastest of ``runs`` (dicts with "seconds" and "cpu_s"), its rates over ``n`` frames
    [frames/s wall, CPU] and every run's wall time, for the printout (best of: the machine may
    be shared, both sides measured alike)."""
    best = min(runs, key=lambda r: r["seconds"])
    walls = ", ".join(f"{r['seconds']:.2f}" for r in runs)
    return best, n / best["seconds"], n / best["cpu_s"], walls


def bench_can(
    minutes: float,
    workdir: str,
    log: str | None,
    reference_frames: int,
    mf4_frames: int,
    all_signals: bool,
    repeats: int = 2,
) -> None:
    from can_bridge.logfiles import read_frames
    from can_bridge.logfiles.candump_writer import write_candump

    t0 = time.perf_counter()
    if log:
        path = log
        frames = None
        print(f"log {path}: {os.path.getsize(path) / 1e6:.1f} MB candump")
    else:
        frames = rig_frames(minutes * 60.0)
        path = os.path.join(workdir, f"rig-{minutes:g}min.log")
        write_candump(frames, path)
        print(
            f"generated {len(frames)} frames ({minutes:g} min at 1 kHz SYNC), "
            f"{os.path.getsize(path) / 1e6:.1f} MB candump, in {time.perf_counter() - t0:.1f} s"
        )

    runs = [_child(path) for _ in range(max(1, repeats))]
    res, e2e, e2e_cpu, walls = _best(runs, runs[0]["frames"]["total"])
    n = res["frames"]["total"]
    print(
        f"end-to-end report_logs (read + parse + decode + align + metrics, the metrics' "
        f"signals; best of {len(runs)}: {walls} s): {res['seconds']:.2f} s wall, "
        f"{res['cpu_s']:.2f} s CPU = {e2e / 1e6:.2f} M frames/s wall, "
        f"{e2e_cpu / 1e6:.2f} M frames/s CPU; peak RSS {res['peak_mb']:.0f} MB; candump "
        f"parser {res['engine']} (loading numba counted in the time); imports "
        f"{res['import_s']:.2f} s (pydrake imported: {res['pydrake']}; malloc tuned as "
        f"`pals report` does: {res['tuned']}); {n} frames {res['frames']}"
    )
    other = "numpy" if res["engine"] == "numba" else "numba"
    alt = _child(path, parser=other)
    same = alt["report"] == res["report"]
    print(
        f"  with the {other} candump parser (PALS_CANDUMP_PARSER={other}): "
        f"{n / alt['seconds'] / 1e6:.2f} M frames/s wall, {n / alt['cpu_s'] / 1e6:.2f} M/s CPU "
        f"({alt['seconds']:.2f} s, {alt['cpu_s']:.2f} s CPU), peak RSS {alt['peak_mb']:.0f} MB; "
        f"same JSON: {same}"
    )
    plain = _child(path, tune=False)
    print(
        f"  without the malloc tuning: {n / plain['seconds'] / 1e6:.2f} M frames/s wall, "
        f"{n / plain['cpu_s'] / 1e6:.2f} M/s CPU, peak RSS {plain['peak_mb']:.0f} MB"
    )
    if all_signals:
        full = _child(path, all_signals=True)
        same = full["report"] == res["report"]
        print(
            f"  every signal decoded (--figures path): {n / full['seconds'] / 1e6:.2f} "
            f"M frames/s wall, {n / full['cpu_s'] / 1e6:.2f} M/s CPU, peak RSS "
            f"{full['peak_mb']:.0f} MB; same JSON: {same}"
        )

    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "pals_cli.main", "report", path, "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    cli_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "pals_cli.main", "report", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    help_s = time.perf_counter() - t0
    print(
        f"`pals report --json` incl. interpreter start-up: {cli_s:.2f} s wall = "
        f"{n / cli_s / 1e6:.2f} M frames/s; `pals report --help` (start-up alone): "
        f"{help_s:.2f} s"
    )

    # references on the first frames of the same log (their rates are per frame)
    if frames is None:
        frames = read_frames(path).frames
    m = min(len(frames), reference_frames)
    ref = _stage("cantools", path, m)
    if "seconds" in ref:
        rate, rate_cpu = ref["frames"] / ref["seconds"], ref["frames"] / ref["cpu_s"]
        print(
            f"python-can CanutilsLogReader + cantools decode_message per frame ({ref['frames']} "
            f"frames): {rate / 1e6:.3f} M frames/s wall, {rate_cpu / 1e6:.3f} M/s CPU -> "
            f"end to end is {e2e / rate:.1f}x wall, {e2e_cpu / rate_cpu:.1f}x CPU"
        )
    else:
        print(f"cantools reference: {ref}")
    import cantools

    db = cantools.database.load_file(os.path.join(REPO, "can_bridge", "pals_rig.dbc"))
    ids, dlc, data = frames.arbitration_id[:m].tolist(), frames.dlc[:m].tolist(), frames.data[:m]
    known = {msg.frame_id for msg in db.messages}
    c0 = time.process_time()
    for i in range(m):
        if ids[i] in known:
            try:
                db.decode_message(ids[i], bytes(data[i, : dlc[i]]), decode_choices=False)
            except Exception:
                pass
    ct_cpu = m / (time.process_time() - c0)
    print(
        f"cantools decode_message alone (no parsing, {m} frames): {ct_cpu / 1e6:.3f} M frames/s "
        f"CPU -> end to end is {e2e_cpu / ct_cpu:.1f}x CPU"
    )

    try:
        import asammdf  # noqa: F401
    except ImportError:
        print("asammdf: not installed (pip install asammdf, the 'mf4' extra): no comparison")
        return
    from bench_decode import write_mf4_bulk

    k = min(len(frames), mf4_frames)
    mf4 = os.path.join(workdir, "rig-ref.mf4")
    t0 = time.perf_counter()
    write_mf4_bulk(frames.take(slice(0, k)), mf4)
    written = time.perf_counter() - t0
    del frames
    # best of as many runs as ours had: the machine may be shared, both sides alike
    mdfs = [_stage("asammdf", mf4) for _ in range(max(1, repeats))]
    good = [m for m in mdfs if "seconds" in m]
    if good:
        mdf, rate, rate_cpu, walls = _best(good, k)
        print(
            f"asammdf MDF + extract_bus_logging (MF4 of {k} frames in python-can's MF4Writer "
            f"layout, written in {written:.1f} s; best of {len(good)}: {walls} s): "
            f"{mdf['seconds']:.2f} s wall, {mdf['cpu_s']:.2f} s CPU = {rate / 1e6:.3f} "
            f"M frames/s wall, {rate_cpu / 1e6:.3f} M/s CPU, peak RSS {mdf['peak_mb']:.0f} MB "
            f"-> end to end is {e2e / rate:.1f}x wall, {e2e_cpu / rate_cpu:.1f}x CPU"
        )
    else:
        print(f"asammdf: {mdfs[0]}")
    os.unlink(mf4)


def bench_mcap(seconds: float, workdir: str) -> None:
    from analysis.log_tables import mcap_tables
    from analysis.schema import BODY, DRIVE, ROAD, SHAFT, SUSPENSION, WHEEL
    from can_bridge.logfiles import McapLogWriter, read_mcap

    topics = (BODY, WHEEL, SUSPENSION, ROAD, SHAFT, DRIVE)
    t = np.arange(0, seconds, 1e-3)
    rng = np.random.default_rng(1)
    data = {tp.name: rng.standard_normal((t.size, len(tp.signals))) for tp in topics}
    n_samples = sum(v.size for v in data.values())
    path = os.path.join(workdir, "sim.mcap")
    t0 = time.perf_counter()
    with McapLogWriter(path) as w:
        for tp in topics:
            w.add_topic(tp)
            w.write_block(tp.name, t, data[tp.name])
    wt = time.perf_counter() - t0
    print(
        f"MCAP write: {t.size * len(topics)} messages, {n_samples} signal samples in "
        f"{wt:.2f} s "
        f"= {n_samples / wt / 1e6:.2f} M samples/s "
        f"({t.size * len(topics) / wt / 1e6:.2f} M messages/s); "
        f"{os.path.getsize(path) / 1e6:.1f} MB"
    )
    import mcap.records  # noqa: F401 - the lazy imports are start-up, not reading
    import pyarrow.json  # noqa: F401
    import zstandard  # noqa: F401

    t0, c0 = time.perf_counter(), time.process_time()
    log = mcap_tables(read_mcap(path))  # the first read of the file: cold, as `pals report`'s
    rt, rc = time.perf_counter() - t0, time.process_time() - c0
    n_messages = t.size * len(topics)
    assert all(np.array_equal(log.topics[k].iloc[:, 1:].to_numpy(), v) for k, v in data.items())
    print(
        f"MCAP first read (all channels to DataFrames, bit-exact): {rt:.2f} s wall, "
        f"{rc:.2f} s CPU = {n_messages / rc / 1e6:.2f} M messages/s CPU "
        f"({n_messages / rt / 1e6:.2f} wall), {n_samples / rc / 1e6:.2f} M samples/s CPU"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--minutes",
        type=float,
        default=1.0,
        help="CAN log length [min] at 1 kHz SYNC (60: the 1-hour log)",
    )
    ap.add_argument("--seconds", type=float, help=argparse.SUPPRESS)  # older spelling
    ap.add_argument("--log", help="an existing candump log to use instead of generating one")
    ap.add_argument(
        "--reference-frames",
        type=int,
        default=200_000,
        help="frames for the per-frame cantools reference",
    )
    ap.add_argument(
        "--mf4-frames",
        type=int,
        default=2_000_000,
        help="frames of the MF4 for asammdf (its rate per frame falls with the size)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=2,
        help="runs of the end-to-end report and of asammdf; the best of each is compared",
    )
    ap.add_argument(
        "--all-signals",
        action="store_true",
        help="also time the report with every signal decoded (the --figures path)",
    )
    ap.add_argument("--mcap-seconds", type=float, default=60.0, help="MCAP log length [s] at 1 kHz")
    ap.add_argument("--keep", help="directory to keep the generated logs in")
    args = ap.parse_args()
    minutes = args.seconds / 60.0 if args.seconds else args.minutes
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.keep or tmp
        os.makedirs(workdir, exist_ok=True)
        bench_can(
            minutes,
            workdir,
            args.log,
            args.reference_frames,
            args.mf4_frames,
            args.all_signals,
            args.repeats,
        )
        bench_mcap(args.mcap_seconds, workdir)


if __name__ == "__main__":
    main()
