"""Benchmark: a 50 s, 200 Hz rig log through the whole `pals residual` workflow (target <= 2 min).

The log is a CAN log (candump) from tests/residual_logs.py with rail friction in it (plus noise,
quantization and the strut mismatch); every candidate effect is tried, two greedy rounds. Prints
the wall time of the CLI run, the replay count and the time per 50 s replay.

    python bench/bench_residual.py [--effect NAME] [--duration S]
"""

from __future__ import annotations

import argparse
import resource
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

import residual_logs as RL  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--effect", default="rail_friction")
    ap.add_argument("--duration", type=float, default=50.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        log = RL.effect_log(args.effect, Path(d), "can", duration_s=args.duration)
        gen = time.perf_counter() - t0
        t0 = time.perf_counter()
        cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        res = subprocess.run([sys.executable, "-m", "pals_cli.main", "residual", str(log), "--json"],
                             capture_output=True, text=True, cwd=ROOT)
        wall = time.perf_counter() - t0
        cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
        if res.returncode != 0:
            print(res.stderr)
            return 1
        doc = json.loads(res.stdout)
        from drake_systems.parameters import Parameters
        from drake_systems.replay import Replayer, ReplayInputs
        import numpy as np

        n = int(args.duration * 200) + 1
        t = 0.005 * np.arange(n)
        z, iq = RL.inputs(t)
        rp = Replayer(Parameters(), ReplayInputs(0.005, z, iq))
        rp.run()
        t1 = time.process_time()
        for _ in range(5):
            rp.run()
        per = (time.process_time() - t1) / 5
    print(f"log: {args.duration:.0f} s at 200 Hz, effect {args.effect} (generated in {gen:.1f} s)")
    print(f"pals residual (all candidates, CLI incl. start-up): {wall:.1f} s wall  (target <= 120 s: "
          f"{wall / 120:.2f} of it)")
    print(f"  CPU time of that run: {cpu:.1f} s (the wall time is inflated when the 2 cores are shared; "
          f"load average {__import__('os').getloadavg()[0]:.1f})")
    print(f"one replay of the log: {per * 1e3:.0f} ms CPU")
    print(f"findings: {[f['effect'] for f in doc['findings']]}  error {doc['error_before']:.4f} -> {doc['error_after']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
