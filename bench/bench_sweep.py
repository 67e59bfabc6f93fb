"""Benchmark of the ``pals sweep`` engine on this machine, measured in one run. Prints:

(a) throughput: one sweep of real cases on a LocalCluster of 1 and of 2 worker processes
    (warmed first; cluster start-up reported apart), cases/s and the ratio (target >= 1.7x);
(b) per-case overhead (scheduling + result writing) as % of one 10 s simulation (target
    <= 5 %): engine only (a runner returning a fixed row) and in situ (10 s simulations, the
    case loop's wall time minus the runners' own);
(c) the 100-case sweep (backlash gap x sprung mass, passive, 50 s swept sine) on 2 new local
    workers: wall time to the last row (goal <= 60 s), CPU time, compiled engines per worker.
What each part measures and why: docs/sweep.md. The load average is printed.

    python bench/bench_sweep.py                      # ~3 min on 2 cores
    python bench/bench_sweep.py --cases 12 --duration 3 --scheme torque
    python bench/bench_sweep.py --only-big           # (c) only
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from analysis.sweep_cases import expand, make_spec  # noqa: E402
from analysis.sweep_store import ResultStore  # noqa: E402
from pals_cli.sweep_runner import run_sweep  # noqa: E402


def _warm():
    import analysis.sweep_metrics  # noqa: F401
    import drake_systems.sweep_worker  # noqa: F401
    from analysis.parameters import Parameters
    from drake_systems import fast_engine

    fast_engine.engine_module(Parameters())  # the compiled engine loaded, as after a first case

    return os.getpid()


FIXED_ROW = {f"metric_{i}": float(i) / 7.0 for i in range(16)}


def noop_runner(case):
    return dict(FIXED_ROW)


def timed_sweep(cases, runner, n_workers: int, label: str, tmp: Path) -> dict:
    from distributed import Client, LocalCluster

    store = ResultStore(tmp / label)
    store.create_or_check({"bench": label}, len(cases))
    marks = {}
    t0 = time.perf_counter()
    with (
        LocalCluster(
            n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as lc,
        Client(lc) as client,
    ):
        client.wait_for_workers(n_workers)
        client.run(_warm)
        t_ready = time.perf_counter()

        def on_start(info):
            marks["start"] = time.perf_counter()

        def on_progress(p):
            marks["end"] = time.perf_counter()

        summary = run_sweep(
            cases, store, runner, client=client, on_start=on_start, on_progress=on_progress
        )
    t_total = time.perf_counter() - t0
    loop = marks["end"] - marks["start"]
    assert summary.ok == len(cases), f"{label}: {summary.failed} cases failed"
    return {
        "cases": len(cases),
        "loop_s": loop,
        "startup_s": t_ready - t0,
        "total_s": t_total,
        "cases_per_s": len(cases) / loop,
        "runner_s": summary.runtimes_s,
    }


def _worker_state():
    import time as _time

    from drake_systems import fast_engine

    return _time.process_time(), len(fast_engine._MODULES)


def big_sweep(n_cases: int, duration: float, tmp: Path) -> None:
    """(c): ``n_cases`` passive 50 s sweep cases, each its own parameter set, on 2 new workers."""
    from distributed import Client, LocalCluster

    n_alpha = max(1, n_cases // 2)
    spec = make_spec(
        ["passive"], ["sweep"], [f"alpha=0.005:0.03:{n_alpha}", "m_s=300,340"], duration_s=duration
    )
    cases = expand(spec)[:n_cases]
    store = ResultStore(tmp / "big")
    store.create_or_check({"bench": "big"}, len(cases))
    t0 = time.perf_counter()
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as lc,
        Client(lc) as client,
    ):
        client.wait_for_workers(2)
        t_ready = time.perf_counter()
        cpu0 = {w: v[0] for w, v in client.run(_worker_state).items()}
        summary = run_sweep(cases, store, _runner(), client=client)
        t_end = time.perf_counter()
        after = client.run(_worker_state)
    assert summary.ok == len(cases), f"big sweep: {summary.failed} cases failed"
    cpu = sum(v[0] - cpu0[w] for w, v in after.items())
    wall = t_end - t0
    print(
        f"\n(c) {len(cases)} cases of {duration:g} s (passive, 50 s sweep road, {len(cases)} "
        "parameter sets), "
        f"2 workers: {wall:.1f} s wall from the cluster's start ({t_ready - t0:.1f} s of it "
        "starting the "
        f"cluster; goal <= 60 s: {'met' if wall <= 60 else 'NOT met'}); workers' CPU {cpu:.1f} s "
        f"({cpu / len(cases):.2f} s a case); mean case {statistics.mean(summary.runtimes_s):.2f} "
        "s wall; "
        f"compiled engines loaded per worker: {sorted(v[1] for v in after.values())}"
    )
    sys.stdout.flush()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=16, help="cases in the throughput sweep")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated s per throughput case")
    ap.add_argument("--scheme", default="passive,torque", help="schemes of the throughput sweep")
    ap.add_argument(
        "--noop-cases", type=int, default=200, help="cases of the engine-only overhead run"
    )
    ap.add_argument(
        "--insitu-cases", type=int, default=3, help="10 s cases of the in-situ overhead run"
    )
    ap.add_argument("--sim-duration", type=float, default=10.0, help="the reference simulation [s]")
    ap.add_argument("--big-cases", type=int, default=100, help="cases of the (c) sweep")
    ap.add_argument("--big-duration", type=float, default=50.0, help="simulated s per (c) case")
    ap.add_argument("--only-big", action="store_true", help="run (c) only")
    args = ap.parse_args()

    print(
        f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} "
        f"{os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} (1/5/15 min)"
    )
    if args.only_big:
        with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp_s:
            big_sweep(args.big_cases, args.big_duration, Path(tmp_s))
        return
    schemes = [s for s in args.scheme.split(",") if s]
    n_alpha = max(1, -(-args.cases // len(schemes)))
    spec = make_spec(
        schemes, ["iso8608:C"], [f"alpha=0.005:0.03:{n_alpha}"], duration_s=args.duration
    )
    cases = expand(spec)[: args.cases]

    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp_s:
        tmp = Path(tmp_s)
        # (a) throughput, 1 vs 2 workers
        one = timed_sweep(cases, _runner(), 1, "w1", tmp)
        two = timed_sweep(cases, _runner(), 2, "w2", tmp)
        ratio = two["cases_per_s"] / one["cases_per_s"]
        cold = (len(cases) / two["total_s"]) / (len(cases) / one["total_s"])
        print(
            f"\n(a) throughput: {len(cases)} cases ({', '.join(schemes)}; iso8608:C; "
            f"{args.duration:g} s each)"
        )
        for name, r in (("1 worker ", one), ("2 workers", two)):
            print(
                f"  {name}: {r['cases_per_s']:.3f} cases/s (case loop {r['loop_s']:.1f} s; "
                f"cluster start + warm-up {r['startup_s']:.1f} s; mean case "
                f"{statistics.mean(r['runner_s']):.2f} s)"
            )
        print(
            f"  ratio 2 workers / 1 worker: {ratio:.2f}x (target >= 1.7x); with start-up "
            f"included: {cold:.2f}x"
        )

        # reference: one 10 s simulation's wall time (warm, in this process, as a worker runs it)
        from drake_systems import sweep_worker as W

        ref_cases = expand(
            make_spec(["passive"], ["iso8608:C"], ["alpha=0.01"], duration_s=args.sim_duration)
        )
        W.run_case(ref_cases[0])  # build + warm
        t = time.perf_counter()
        W.run_case(ref_cases[0])  # reuse: the steady state of a sweep
        sim10 = time.perf_counter() - t

        # (b1) engine only
        noop_spec = make_spec(
            ["passive"], ["iso8608:C"], [f"alpha=0.005:0.03:{args.noop_cases}"], duration_s=1.0
        )
        noop = timed_sweep(expand(noop_spec), noop_runner, 1, "noop", tmp)
        per_case = noop["loop_s"] / noop["cases"]
        # (b2) in situ
        situ_spec = make_spec(
            ["passive"],
            ["iso8608:C"],
            [f"alpha=0.005:0.03:{args.insitu_cases}"],
            duration_s=args.sim_duration,
        )
        situ = timed_sweep(expand(situ_spec), _runner(), 1, "situ", tmp)
        # the first case includes the worker's Diagram build; overhead excludes runner time anyway
        gap = (situ["loop_s"] - sum(situ["runner_s"])) / situ["cases"]
        print(
            f"\n(b) per-case overhead vs one {args.sim_duration:g} s simulation ({sim10:.2f} s "
            "wall, passive, warm):"
        )
        print(
            f"  engine only ({noop['cases']} no-op cases, 1 worker): {1e3 * per_case:.1f} ms/case "
            f"= {100 * per_case / sim10:.2f} % (target <= 5 %)"
        )
        print(
            f"  in situ ({situ['cases']} x {args.sim_duration:g} s cases, 1 worker): "
            f"{1e3 * gap:.1f} ms/case "
            f"not hidden = {100 * gap / sim10:.2f} %"
        )
        big_sweep(args.big_cases, args.big_duration, tmp)


def _runner():
    from drake_systems.sweep_worker import run_case

    return run_case


if __name__ == "__main__":
    main()
