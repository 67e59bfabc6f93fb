"""Benchmark: parse + decode of a 1 kHz rig CAN log (candump -L), ours vs python-can + cantools
vs asammdf, measured in one run. Prints frames/s, the ratios and the peak memory of each.

    python bench/bench_decode.py --minutes 10          # ~3 M frames; 60: the 1-hour log

The log follows tests/files/can-schema.md at a 1 kHz SYNC (SYNC, drive TPDO1/2, rig I/O TPDO1,
RPDO1 per period, heartbeats every 100 ms); each measurement runs in a fresh subprocess (its
peak RSS is its own). (a) ours: ``can_bridge.logfiles.read_can_log``, and the ``pals report``
pipeline (``pals_cli.report.report_logs``); (b) python-can ``CanutilsLogReader`` + cantools
``decode_message`` per frame on the first ``--reference-frames`` frames; (c) asammdf
``MDF.extract_bus_logging`` on an MF4 of the first ``--mf4-frames`` frames (python-can's
MF4Writer layout, :func:`write_mf4_bulk`), compared with (a).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def make_frames(minutes: float, rate_hz: float = 1000.0, t0: float = 1797000000.0):
    from can_bridge.decode import Frames

    n = int(round(minutes * 60 * rate_hz))
    k = np.arange(n)
    t = t0 + k / rate_hz
    rng = np.random.default_rng(1)
    # a 2 Hz road and a plausible rig response, quantized like the schema
    w = 2 * math.pi * 2.0 * (k / rate_hz)
    acc = np.round(2000 * np.sin(w + 0.3) + rng.normal(0, 50, n)).astype(np.int16)
    defl = np.round(1100 * np.sin(w) + rng.normal(0, 5, n)).astype(np.int16)
    road = np.round(1375 * np.sin(w)).astype(np.int16)
    iq = np.round(300 * np.sin(w + 1.0) + rng.normal(0, 5, n)).astype(np.int16)
    vel = np.round(150000 * np.cos(w)).astype(np.int32)
    pos = np.round(40000 * np.sin(w)).astype(np.int32)

    def payload(*cols):
        return np.concatenate(
            [np.ascontiguousarray(c).view(np.uint8).reshape(n, -1) for c in cols], axis=1
        )

    u16 = lambda v: np.full(n, v, np.uint16)  # noqa: E731
    u8 = lambda v: np.full(n, v, np.uint8)  # noqa: E731
    groups = [
        (0.0, 0x080, np.zeros((n, 0), np.uint8)),
        (120e-6, 0x181, payload(u16(0x27), pos, iq)),
        (250e-6, 0x281, payload(vel, iq, u8(10), u8(0))),
        (380e-6, 0x182, payload(acc, defl, road, (k % 256).astype(np.uint8))),
        (720e-6, 0x201, payload(u16(0x0F), np.zeros(n, np.int32), (iq // 2).astype(np.int16))),
    ]
    ts, ids, dlc, data = [], [], [], []
    for dt, ident, p in groups:
        ts.append(t + dt)
        ids.append(np.full(n, ident))
        dlc.append(np.full(n, p.shape[1]))
        d = np.zeros((n, 8), np.uint8)
        d[:, : p.shape[1]] = p
        data.append(d)
    hb = k[k % int(rate_hz / 10) == 0]
    for dt, ident in ((920e-6, 0x701), (950e-6, 0x702)):
        ts.append(t[hb] + dt)
        ids.append(np.full(hb.size, ident))
        dlc.append(np.ones(hb.size))
        d = np.zeros((hb.size, 8), np.uint8)
        d[:, 0] = 5
        data.append(d)
    ts = np.concatenate(ts)
    order = np.argsort(ts, kind="stable")
    return Frames(
        ts[order],
        np.concatenate(ids)[order],
        np.concatenate(dlc)[order],
        np.concatenate(data)[order],
        np.zeros(ts.size),
        "can0",
    )


def _peak_mb() -> float:
    """Peak resident memory of this process [MB]: VmHWM (reset by exec, unlike ru_maxrss,
    which a child inherits from the forking parent)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _Clock:
    """Wall and CPU seconds of a block (the bench machine may be shared: CPU time is this
    process's own work, wall time includes waiting for a core)."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.w
        self.cpu = time.process_time() - self.c


def stage_ours(path: str, repeats: int = 3) -> dict:
    """read_can_log ``repeats`` times (best and median: the machine may be shared), then parse
    and decode separately once. The peak RSS is that of one read_can_log (results are freed
    between runs)."""
    from can_bridge.decode import decode_frames
    from can_bridge.logfiles import read_can_log, read_frames

    walls, cpus = [], []
    for _ in range(repeats):
        with _Clock() as total:
            log = read_can_log(path)
        walls.append(total.wall)
        cpus.append(total.cpu)
        counts = dict(log.counts)
        del log
    peak = _peak_mb()
    with _Clock() as parse:
        parsed = read_frames(path)
    with _Clock() as decode:
        decode_frames(parsed.frames)
    return {
        "frames": counts["total"],
        "decoded": counts["decoded"],
        "parse_s": parse.wall,
        "parse_cpu_s": parse.cpu,
        "decode_s": decode.wall,
        "decode_cpu_s": decode.cpu,
        "read_can_log_s": min(walls),
        "read_can_log_median_s": float(np.median(walls)),
        "read_can_log_cpu_s": min(cpus),
        "peak_mb": peak,
    }


def stage_report(path: str) -> dict:
    try:
        import analysis.report  # noqa: F401 - its imports (pandas) are start-up, not the pipeline
        import can_bridge.logfiles.load  # noqa: F401
        from pals_cli.report import report_logs
    except ImportError as exc:
        return {"skipped": f"pals_cli.report not available ({exc})"}
    with _Clock() as c:
        report_logs([path])
    return {"report_s": c.wall, "report_cpu_s": c.cpu, "peak_mb": _peak_mb()}


def stage_cantools(path: str, limit: int) -> dict:
    import can
    import cantools

    from can_bridge.dbc import DBC_PATH

    db = cantools.database.load_file(str(DBC_PATH))
    known = {m.frame_id: m for m in db.messages}
    n = decoded = 0
    clock = _Clock().__enter__()
    for msg in can.CanutilsLogReader(path):
        n += 1
        m = known.get(msg.arbitration_id)
        if m is not None and len(msg.data) in (m.length, 0 if m.frame_id == 0x80 else m.length):
            m.decode(bytes(msg.data), decode_choices=False, allow_truncated=True)
            decoded += 1
        if n >= limit:
            break
    clock.__exit__()
    return {
        "frames": n,
        "decoded": decoded,
        "seconds": clock.wall,
        "cpu_s": clock.cpu,
        "peak_mb": _peak_mb(),
    }


def write_mf4_bulk(frames, path, block: int = 1 << 17) -> None:
    """An MF4 of data ``frames`` as python-can's ``MF4Writer`` writes it, block by block.

    The writer's own ``on_message_received`` appends one record at a time to its asammdf MDF
    (~0.1 ms per frame: 5 minutes for 3 M frames); this appends the same records (its
    ``CAN_DataFrame`` structure, timestamps relative to the writer's start time) 128 k at a time
    to the writer's MDF, so the reference can be measured on millions of frames. Remote and
    error frames are not written (the generated rig logs have none).
    """
    import can
    from can.io.mf4 import STD_DTYPE

    writer = can.MF4Writer(str(path))
    try:
        for lo in range(0, len(frames), block):
            f = frames.take(slice(lo, lo + block))
            rec = np.zeros(len(f), STD_DTYPE)
            rec["CAN_DataFrame.ID"] = f.arbitration_id
            rec["CAN_DataFrame.IDE"] = (f.flags & 1) != 0  # FLAG_EXTENDED
            rec["CAN_DataFrame.Dir"] = (f.flags & 8) != 0  # FLAG_TX: 1 = sent
            rec["CAN_DataFrame.DLC"] = f.dlc
            rec["CAN_DataFrame.DataLength"] = f.dlc
            rec["CAN_DataFrame.DataBytes"][:, : f.data.shape[1]] = f.data
            writer._mdf.extend(0, [(f.timestamp - writer._start_time, None), (rec, None)])
    finally:
        writer.stop()


def stage_asammdf(mf4: str) -> dict:
    try:
        from asammdf import MDF
    except ImportError:
        return {"skipped": "asammdf not installed"}
    from can_bridge.dbc import DBC_PATH

    with _Clock() as c:
        mdf = MDF(mf4)
        out = mdf.extract_bus_logging({"CAN": [(str(DBC_PATH), 0)]})
        # touch every decoded sample, as a report would
        n_samples = sum(
            out.get(ch.name, group=gi).samples.size
            for gi, g in enumerate(out.groups)
            for ch in g.channels[1:]
        )
    return {
        "seconds": c.wall,
        "cpu_s": c.cpu,
        "groups": len(out.groups),
        "samples": n_samples,
        "peak_mb": _peak_mb(),
    }


def _run(stage: str, *args) -> dict:
    proc = subprocess.run(
        [sys.executable, __file__, "--stage", stage, *map(str, args)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr else "failed"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="log length at 1 kHz [min]")
    ap.add_argument(
        "--reference-frames",
        type=int,
        default=300_000,
        help="frames for the slow references (cantools, asammdf)",
    )
    ap.add_argument(
        "--mf4-frames",
        type=int,
        default=2_000_000,
        help="frames of the MF4 for asammdf (its rate per frame falls with the size: "
        "1.1 M/s CPU at 0.3 M frames, 0.8 M/s at 3 M on the bench machine)",
    )
    ap.add_argument("--keep", metavar="DIR", help="keep the generated logs in DIR")
    ap.add_argument("--stage", help=argparse.SUPPRESS)
    ap.add_argument("args", nargs="*", help=argparse.SUPPRESS)
    opts = ap.parse_args()
    if opts.stage:
        fn = {
            "ours": stage_ours,
            "report": stage_report,
            "cantools": stage_cantools,
            "asammdf": stage_asammdf,
        }[opts.stage]
        args = [int(a) if a.isdigit() else a for a in opts.args]
        print(json.dumps(fn(*args)))
        return

    from can_bridge.logfiles import write_frames

    workdir = Path(opts.keep or tempfile.mkdtemp(prefix="pals-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    log_path = workdir / f"rig-1khz-{opts.minutes:g}min.log"
    t = time.perf_counter()
    frames = make_frames(opts.minutes)
    write_frames(frames, log_path)
    size_mb = os.path.getsize(log_path) / 1e6
    print(
        f"generated {len(frames):,} frames ({opts.minutes:g} min at 1 kHz), "
        f"{size_mb:.0f} MB candump text, in {time.perf_counter() - t:.1f} s: {log_path}"
    )
    ref_n = min(opts.reference_frames, len(frames))
    mf4_path = workdir / "rig-ref.mf4"
    mf4_ok = True
    mf4_n = 0
    try:
        import asammdf  # noqa: F401

        mf4_n = min(opts.mf4_frames, len(frames))
        t = time.perf_counter()
        write_mf4_bulk(frames.take(slice(0, mf4_n)), mf4_path)
        print(f"wrote the MF4 of {mf4_n:,} frames for asammdf in {time.perf_counter() - t:.1f} s")
    except ImportError:
        mf4_ok = False
    del frames

    ours = _run("ours", log_path)
    report = _run("report", log_path)
    ref = _run("cantools", log_path, ref_n)
    mdf = _run("asammdf", mf4_path) if mf4_ok else {"skipped": "asammdf not installed"}

    n = ours["frames"]
    ours_rate = n / ours["read_can_log_s"]
    ours_cpu = n / ours["read_can_log_cpu_s"]

    def rates(frames, wall, cpu):
        return f"{frames / wall / 1e6:.2f} M frames/s wall, {frames / cpu / 1e6:.2f} M/s CPU"

    print(
        f"(a) ours read_can_log (best of 3; median wall "
        f"{n / ours['read_can_log_median_s'] / 1e6:.2f} M/s): "
        f"{rates(n, ours['read_can_log_s'], ours['read_can_log_cpu_s'])}"
        f"  [parse {rates(n, ours['parse_s'], ours['parse_cpu_s'])}; decode "
        f"{rates(n, ours['decode_s'], ours['decode_cpu_s'])}]  {n:,} frames, "
        f"peak RSS {ours['peak_mb']:.0f} MB"
    )
    if "report_s" in report:
        print(
            f"    pals report pipeline (pals_cli.report.report_logs): "
            f"{rates(n, report['report_s'], report['report_cpu_s'])}, "
            f"peak RSS {report['peak_mb']:.0f} MB"
        )
    else:
        print(f"    pals report pipeline: {report}")
    if "seconds" in ref:
        ref_rate, ref_cpu = ref["frames"] / ref["seconds"], ref["frames"] / ref["cpu_s"]
        print(
            f"(b) python-can CanutilsLogReader + cantools decode_message: "
            f"{rates(ref['frames'], ref['seconds'], ref['cpu_s'])} ({ref['frames']:,} frames, "
            f"peak RSS {ref['peak_mb']:.0f} MB) -> ours {ours_rate / ref_rate:.1f}x wall, "
            f"{ours_cpu / ref_cpu:.1f}x CPU"
        )
    else:
        print(f"(b) cantools: {ref}")
    if "seconds" in mdf:
        mdf_rate, mdf_cpu = mf4_n / mdf["seconds"], mf4_n / mdf["cpu_s"]
        print(
            f"(c) asammdf MDF + extract_bus_logging (MF4 of {mf4_n:,} frames): "
            f"{rates(mf4_n, mdf['seconds'], mdf['cpu_s'])}, peak RSS {mdf['peak_mb']:.0f} MB"
            f" -> ours {ours_rate / mdf_rate:.1f}x wall, {ours_cpu / mdf_cpu:.1f}x CPU"
        )
    else:
        print(f"(c) asammdf: {mdf}")
    if not opts.keep:
        for p in workdir.iterdir():
            p.unlink()
        workdir.rmdir()


if __name__ == "__main__":
    main()
