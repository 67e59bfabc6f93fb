"""Wall time of the full 9-case `pals table3` (goal: <= 60 s on this machine).

Prints each case's simulated duration, wall time and real-time factor, the total, and the ratio
to the 60 s goal. Also the H-inf synthesis time without and with the cache. No assertions.
``--calibrated``: instead, the whole ``pals table3 --calibrated`` process twice in an empty
cache directory (cold: H-inf synthesis and engines; then cached), wall and CPU time each (goal
<= 30 s cold, <= 10 s cached).

``--split2``: the 9 cases with the check split's model (the shipped model's report, "split2"),
counted on that split (calibration: the harmonic road; validation: bump and sweep).

    python bench/bench_table3.py [--quick] [--calibrated] [--split2]
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

from pals_cli.table3 import run_table3


def calibrated_process(quick: bool) -> None:
    import resource
    import subprocess

    cmd = [sys.executable, "-m", "pals_cli.main", "table3", "--calibrated", "--json"]
    cmd += ["--quick"] if quick else []
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "PALS_CACHE_DIR": cache}
        for label in ("cold", "cached"):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            print(
                f"pals table3 --calibrated{' --quick' if quick else ''}, {label}: "
                f"wall {wall:.1f} s, CPU {cpu:.1f} s"
            )


def split2() -> None:
    import json
    from pathlib import Path

    from analysis import table3 as t3
    from analysis.table3_text import figure_lines
    from pals_cli.model import model_path

    doc = json.loads(Path(model_path("calibrated")).read_text())
    values = doc["report"]["split2"]["model"]
    results = run_table3(values)
    by = {(r["case"].road, r["case"].scheme): r for r in results}
    print(f"check split model {values}")
    print("\n".join(figure_lines(by, split="harmonic")))
    for split in ("harmonic", "primary"):
        a = t3.paper_agreement(results, split=split)
        print(
            f"{split}: calibration {a['sets']['calibration']}, "
            f"validation {a['sets']['validation']}, "
            f"orderings {a['orderings_kept']}/{a['orderings']}, broken {a['broken']}"
        )


def main() -> None:
    quick = "--quick" in sys.argv
    if "--split2" in sys.argv:
        split2()
        return
    if "--calibrated" in sys.argv:
        calibrated_process(quick)
        return
    with tempfile.TemporaryDirectory() as cache:
        os.environ["PALS_CACHE_DIR"] = cache
        from drake_systems import hinf

        t0 = time.perf_counter()
        hinf.design("torque"), hinf.design("position")
        t1 = time.perf_counter()
        hinf.design("torque"), hinf.design("position")
        t2 = time.perf_counter()
        print(
            f"H-inf synthesis + verification, both schemes: {t1 - t0:.2f} s; "
            f"from the cache: {t2 - t1:.3f} s"
        )
        t0 = time.perf_counter()
        results = run_table3(quick=quick)
        total = time.perf_counter() - t0
    for r in results:
        c = r["case"]
        print(
            f"{c.road:<9} {c.scheme:<9} {c.duration_s:6.1f} s simulated in {r['wall_s']:7.2f} s "
            f"({c.duration_s / r['wall_s']:6.2f}x real time)"
        )
    print(
        f"total {total:.1f} s for {'quick' if quick else 'full'} table3; "
        f"ratio to the 60 s goal: {total / 60.0:.2f}"
    )


if __name__ == "__main__":
    main()
