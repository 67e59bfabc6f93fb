"""Benchmark of `pals report` end to end on a generated rig CAN log, and of MCAP reading.

Prints, measured in one run:

* end-to-end report throughput [frames/s]: parse + decode + align + metrics of a candump ``-L``
  log of the rig schema at 1 kHz SYNC (``build_report`` in a fresh interpreter, whose peak RSS
  is printed too), and the same through the ``pals report --json`` command (with start-up);
* cantools per-frame ``decode_message`` on a slice of the same frames [frames/s] and the ratio;
* MCAP: write and read throughput of a simulate-like log [signal samples/s]
  (samples = messages x signals per message, ``time_s`` not counted).

Targets (issue 3): >= 3 M frames/s end to end, >= 10x cantools, peak memory <= 2 GB for the
1-hour log (~20 M frames: ``--seconds 3600``), MCAP >= 1 M samples/s read.

    python bench/bench_report.py [--seconds 60] [--mcap-seconds 60] [--keep DIR]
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

    acc = np.round(2000 * np.sin(ph) + rng.normal(0, 20, n))          # 0.001 m/s^2
    defl = np.round(1000 * np.sin(ph - 1.0) + rng.normal(0, 5, n))    # 0.01 mm
    road = np.round(1375 * np.sin(ph - 0.3))                           # 0.01 mm
    vel = np.round(60000 * np.cos(ph - 1.0))                           # 0.01 rpm
    cur = np.round(400 * np.sin(ph + 0.5) + rng.normal(0, 3, n))       # per mille of 5.62 A
    pos = np.round(131072 * 40 * 0.01 * np.sin(ph - 1.0))              # motor increments
    torque = np.round(cur * 5.62 * 0.51 / 2.866)                       # per mille of 2.866 N*m

    parts = []

    def add(dt, cob, payload):
        m = payload.shape[0]
        data = np.zeros((m, 8), np.uint8)
        data[:, : payload.shape[1]] = payload
        parts.append((t_sync[:m] + dt, np.full(m, cob), np.full(m, payload.shape[1]), data))

    add(0.0, 0x080, np.zeros((n, 0), np.uint8))
    add(120e-6, 0x181, np.hstack([le(np.full(n, 0x27), 2), le(pos, 4), le(torque, 2)]))
    add(250e-6, 0x281, np.hstack([le(vel, 4), le(cur, 2), le(np.full(n, 10), 1), le(np.zeros(n), 1)]))
    add(380e-6, 0x182, np.hstack([le(acc, 2), le(defl, 2), le(road, 2), le(np.arange(n) % 256, 1)]))
    add(720e-6, 0x201, np.hstack([le(np.full(n, 0x0F), 2), le(np.zeros(n), 4), le(torque, 2)]))
    hb = np.arange(0, n, int(sync_hz / 10))
    for node in (1, 2):
        m = hb.size
        data = np.zeros((m, 8), np.uint8)
        data[:, 0] = 5
        parts.append((t_sync[hb] + 900e-6 + node * 1e-4, np.full(m, 0x700 + node), np.ones(m), data))
    t = np.concatenate([p[0] for p in parts])
    order = np.argsort(t, kind="stable")
    return Frames(t[order], np.concatenate([p[1] for p in parts])[order],
                  np.concatenate([p[2] for p in parts])[order], np.concatenate([p[3] for p in parts])[order],
                  np.zeros(t.size, np.uint8), "can0")


CHILD = """
import json, resource, sys, time
sys.path.insert(0, {repo!r})
t0 = time.perf_counter()
from analysis.report import build_report
import can_bridge.logs
t1 = time.perf_counter()
r = build_report([{path!r}])
dt = time.perf_counter() - t1
assert r.logs, r.problems
print(json.dumps({{"seconds": dt, "import_s": t1 - t0, "maxrss_kB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "frames": r.logs[0].frames, "acc_rms": r.logs[0].metrics["sprung_acceleration_rms_m_s2"]}}))
"""


def bench_can(seconds: float, workdir: str) -> None:
    from can_bridge.logs import write_candump

    t0 = time.perf_counter()
    frames = rig_frames(seconds)
    path = os.path.join(workdir, f"rig-{seconds:g}s.log")
    write_candump(frames, path)
    n = len(frames)
    print(f"generated {n} frames ({seconds:g} s at 1 kHz SYNC), {os.path.getsize(path) / 1e6:.1f} MB "
          f"candump, in {time.perf_counter() - t0:.1f} s")

    out = subprocess.run([sys.executable, "-c", CHILD.format(repo=REPO, path=path)],
                         capture_output=True, text=True, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    e2e = n / res["seconds"]
    print(f"end-to-end build_report (read + parse + decode + align + metrics): {res['seconds']:.2f} s "
          f"= {e2e / 1e6:.2f} M frames/s (+ {res['import_s']:.2f} s of imports, once per process); "
          f"peak RSS {res['maxrss_kB'] / 1024:.0f} MB; frames {res['frames']}")

    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pals_cli.main", "report", path, "--json"], cwd=REPO,
                   capture_output=True, text=True, check=True)
    cli_s = time.perf_counter() - t0
    print(f"`pals report --json` command incl. interpreter start-up: {cli_s:.2f} s = {n / cli_s / 1e6:.2f} M frames/s")

    import cantools

    db = cantools.database.load_file(os.path.join(REPO, "can_bridge", "pals_rig.dbc"))
    m = min(n, 200_000)
    ids, dlc, data = frames.arbitration_id[:m].tolist(), frames.dlc[:m].tolist(), frames.data[:m]
    known = {msg.frame_id for msg in db.messages}
    t0 = time.perf_counter()
    for i in range(m):
        if ids[i] in known:
            try:
                db.decode_message(ids[i], bytes(data[i, : dlc[i]]), decode_choices=False)
            except Exception:
                pass
    ct = m / (time.perf_counter() - t0)
    print(f"cantools decode_message per frame (decode only, {m} frames): {ct / 1e6:.3f} M frames/s; "
          f"end-to-end report is {e2e / ct:.1f}x cantools' decode alone")


def bench_mcap(seconds: float, workdir: str) -> None:
    from analysis.mcap_io import McapLogWriter, read_mcap
    from analysis.schema import BODY, DRIVE, ROAD, SHAFT, SUSPENSION, WHEEL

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
    print(f"MCAP write: {t.size * len(topics)} messages, {n_samples} signal samples in {wt:.2f} s "
          f"= {n_samples / wt / 1e6:.2f} M samples/s ({t.size * len(topics) / wt / 1e3:.0f} k messages/s); "
          f"{os.path.getsize(path) / 1e6:.1f} MB")
    read_mcap(path)  # warm the lazy imports (pandas, pyarrow, zstandard)
    t0 = time.perf_counter()
    log = read_mcap(path)
    rt = time.perf_counter() - t0
    assert all(np.array_equal(log.topics[k].iloc[:, 1:].to_numpy(), v) for k, v in data.items())
    print(f"MCAP read (stream, all channels to DataFrames, bit-exact): {rt:.2f} s = "
          f"{n_samples / rt / 1e6:.2f} M samples/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="CAN log length [s] (3600: the 1-hour log)")
    ap.add_argument("--mcap-seconds", type=float, default=60.0, help="MCAP log length [s] at 1 kHz")
    ap.add_argument("--keep", help="directory to keep the generated logs in")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.keep or tmp
        os.makedirs(workdir, exist_ok=True)
        bench_can(args.seconds, workdir)
        bench_mcap(args.mcap_seconds, workdir)


if __name__ == "__main__":
    main()
