"""Benchmark: the 50 s swept-sine road, full fidelity: the fast engine vs Drake's Simulator vs
scipy ``solve_ivp`` (``drake_systems.reference``, matched accuracy, passive only).

Prints, measured in this one run on this machine: real-time factors (per wall and CPU second)
of whole ``pals simulate`` processes and of in-process integration for each engine and scheme,
start-up figures, their ratios against the goals, and the accuracy match between the engines
(``--tight``: both against Drake at accuracy 1e-6); first, the fast engine's per-state error
norm against one rtol for every state, side by side (``--norm-repeats``). CPU time is the
robust figure on a shared machine. What each figure includes: docs/fast-engine.md.

Usage: ``python bench/bench_simulate.py [--duration 50] [--road sweep] [--method RK45]
[--schemes passive,torque,position] [--scheme-duration 10] [--tight] [--engines symbolic,numba]
[--no-processes] [--only-engines] [--norm-repeats 7]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from analysis.roads import parse_road  # noqa: E402
from drake_systems.fast_engine import (  # noqa: E402
    DEFAULT_ATOL,
    DEFAULT_RTOL,
    RTOL_SCALE,
    rtol_vector,
)
from drake_systems.reference import ReferenceModel, solve  # noqa: E402
from drake_systems.simulate import (  # noqa: E402
    SimulationConfig,
    build_config_diagram,
    run_simulation,
    simulation_result,
)

COMPARED = (
    "sprung_acceleration_m_s2",
    "suspension_deflection_m",
    "tyre_force_N",
    "hss_speed_rad_s",
    "iq_A",
    "rocker_torque_Nm",
    "backlash_angle_rad",
)
#: The 0/+-1 contact flag's RMS counts samples in contact (a discontinuous functional of the run):
#: reported, but not part of the continuous-signal accuracy figure.
COUNTING_SIGNALS = ("backlash_contact",)
TIGHT_ACCURACY, TIGHT_MAX_STEP_S = 1e-6, 2e-4


def rms(x: np.ndarray) -> float:
    """RMS about the mean (the variation the paper's Table III reports)."""
    return float(np.sqrt(np.mean((x - np.mean(x)) ** 2)))


def run_drake(
    config: SimulationConfig, accuracy: float | None = None, max_step_s: float | None = None
):
    """What ``run_simulation`` does on Drake's Simulator (its build, simulate, collect the logs,
    its result), plus integrator statistics; ``accuracy`` and ``max_step_s`` [s] its own."""
    from drake_systems import diagram as dg

    params = config.parameters()
    t0 = time.perf_counter()
    built = build_config_diagram(config, params)
    build = time.perf_counter() - t0
    t1, c1 = time.perf_counter(), time.process_time()
    sim = dg.make_simulator(
        built,
        accuracy=accuracy or dg.DEFAULT_ACCURACY,
        max_step_s=max_step_s or dg.DEFAULT_MAX_STEP_S,
    )
    sim.AdvanceTo(config.duration_s)
    context = sim.get_context()
    topics = {}
    for name, sink in built.loggers.items():
        data = sink.FindLog(context)
        topics[name] = (np.array(data.sample_times()), np.array(data.data()).T)
    wall, cpu = time.perf_counter() - t1, time.process_time() - c1
    integ = sim.get_integrator()
    stats = {
        "integrator": dg.DEFAULT_INTEGRATOR,
        "accuracy": accuracy or dg.DEFAULT_ACCURACY,
        "steps": integ.get_num_steps_taken(),
        "derivative_evaluations": integ.get_num_derivative_evaluations(),
        "rejected_steps": integ.get_num_step_shrinkages_from_error_control(),
        "smallest_step_s": integ.get_smallest_adapted_step_size_taken(),
    }
    result = simulation_result(
        config, params, topics, "drake", built.plant_engine, (build, wall, cpu)
    )
    return result, stats


def print_drake(label: str, result, stats) -> None:
    d = result.config.duration_s
    n_deriv = stats["derivative_evaluations"]
    print(
        f"Drake {label}: {d:g} s of {result.config.road.label()} in {result.wall_time_s:.2f} s "
        "wall, "
        f"{result.cpu_time_s:.2f} s CPU (build {result.build_time_s:.2f} s): "
        f"{d / result.wall_time_s:.2f}x real time wall, {d / result.cpu_time_s:.2f}x CPU"
    )
    print(
        f"    {stats['integrator']} accuracy {stats['accuracy']:g}: {stats['steps']} steps "
        f"({stats['rejected_steps']} rejected), {n_deriv} derivative evaluations "
        f"({result.cpu_time_s / max(n_deriv, 1) * 1e6:.1f} us CPU each, logging included), "
        f"smallest step {stats['smallest_step_s']:.2g} s"
    )
    sys.stdout.flush()


def rms_differences(topics, reference) -> list[tuple[str, float, float, float]]:
    """(signal, RMS here, RMS in ``reference``, relative difference) for every logged signal."""
    from analysis.schema import TOPICS_BY_NAME

    rows = []
    for name, (t_ref, v_ref) in reference.items():
        if name not in topics or name not in TOPICS_BY_NAME:
            continue
        _, v = topics[name]
        n = min(len(v), len(v_ref))
        for i, signal in enumerate(TOPICS_BY_NAME[name].signal_names):
            a, b = rms(v[:n, i]), rms(v_ref[:n, i])
            if max(a, b) > 1e-12:
                rows.append((signal, a, b, abs(a - b) / max(abs(b), 1e-300)))
    return rows


def table3_metrics(topics, current_limit_A: float) -> dict[str, float]:
    import pandas as pd

    from analysis.metrics import compute_metrics
    from analysis.schema import TIME, TOPICS_BY_NAME

    frames = {
        name: pd.DataFrame(
            {TIME: t, **{s: v[:, i] for i, s in enumerate(TOPICS_BY_NAME[name].signal_names)}}
        )
        for name, (t, v) in topics.items()
        if name in TOPICS_BY_NAME
    }
    return compute_metrics(frames, current_limit_A=current_limit_A)[0]


def reference_topics(model, sol, topic_names) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The solve_ivp run as logged topics (every signal of each topic; the command is constant)."""
    from analysis.schema import TOPICS_BY_NAME
    from drake_systems.drive import DRIVE_COMMAND_NAMES

    command = dict(zip(DRIVE_COMMAND_NAMES, model.command))
    evals = [model.evaluate(float(t), x.tolist()) for t, x in zip(sol.t, sol.y.T)]
    out = {}
    for name in topic_names:
        names = TOPICS_BY_NAME[name].signal_names
        if all(n in evals[0] or n in command for n in names):
            out[name] = (
                sol.t,
                np.array(
                    [[float(ev[n]) if n in ev else command[n] for n in names] for ev in evals]
                ),
            )
    return out


def print_accuracy(label: str, topics, reference, current_limit_A: float) -> None:
    rows = rms_differences(topics, reference)
    continuous = [r for r in rows if r[0] not in COUNTING_SIGNALS]
    worst = max(continuous, key=lambda r: r[3])
    counting = ", ".join(f"{r[0]} {r[3]:.1e}" for r in rows if r[0] in COUNTING_SIGNALS)
    print(
        f"  {label}: worst RMS difference of {len(continuous)} continuous signals {worst[3]:.2e} "
        f"({worst[0]}); "
        f"{counting or 'no counting signal'}"
    )
    m, m_ref = table3_metrics(topics, current_limit_A), table3_metrics(reference, current_limit_A)
    diffs = sorted(
        (
            (abs(m[k] - m_ref[k]) / abs(m_ref[k]), k)
            for k in m_ref
            if np.isfinite(m_ref[k]) and abs(m_ref[k]) > 1e-12 and np.isfinite(m[k])
        ),
        reverse=True,
    )
    within = sum(1 for d, _ in diffs if d <= 5e-3)
    print(
        f"    Table III metrics within 0.5 %: {within} of {len(diffs)}; largest: "
        + ", ".join(f"{k} {d:.1e}" for d, k in diffs[:3])
    )


SUMMARY = re.compile(r"simulated in ([0-9.]+) s \(([0-9.]+)x real time, build ([0-9.]+) s\)")


#: A ``pals`` child that reports, on its last stderr line, its CPU time [s] and the wall time
#: since its parent started it (``$BENCH_T0``) at the first step of the integrator, and
#: whether the run took the kernels built ahead of time (``drake_systems.engine_aot``)
FIRST_STEP_CHILD = """
import atexit, os, sys, time
import drake_systems.fast_engine as fe
marks, entry = {}, fe.entry_point
def hooked(f):
    g = entry(f)
    def first(*a):
        marks.setdefault('first', (time.process_time(), time.time()))
        return g(*a)
    return first
fe.entry_point = hooked
def report():
    c, w = marks.get('first', (float('nan'), float('nan')))
    aot = any(m.startswith('pals_aot_') for m in sys.modules)
    sys.stderr.write(f"FIRST {c} {w - float(os.environ['BENCH_T0'])} {int(aot)}\\n")
atexit.register(report)
from pals_cli.main import cli
sys.exit(cli())
"""
#: A child timing a warm start: ``import drake_systems.fast_engine`` to a prepared run [s CPU]
WARM_START_CHILD = """
import sys, time
c0 = time.process_time()
import drake_systems.fast_engine as fe
from analysis.parameters import Parameters
prepared = fe.prepare(Parameters(), sys.argv[1])
print(time.process_time() - c0, int('numba' in sys.modules))
"""


def simulate_args(scheme: str, road: str, duration_s: float, out: str, *extra: str) -> list:
    """``pals simulate`` of ``scheme`` on ``road`` for ``duration_s`` [s] into ``out``."""
    return [
        "simulate",
        "--scheme",
        scheme,
        "--road",
        road,
        "--duration",
        str(duration_s),
        *extra,
        "--out",
        out,
    ]


def run_process(args: list[str], env: dict | None = None) -> dict[str, float]:
    """One ``pals`` process: wall and CPU [s] (the child's user + system time), what its
    summary line says (in-process simulation and build [s]), and when its first step ran
    (``first_cpu``/``first_wall`` [s] after its start; ``aot``: on the ahead-of-time build)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", FIRST_STEP_CHILD, *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {}), "BENCH_T0": repr(time.time())},
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"pals {' '.join(args)} failed: {proc.stderr.strip()[-400:]}")
    m = SUMMARY.search(proc.stdout)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    first = [ln.split() for ln in proc.stderr.splitlines() if ln.startswith("FIRST ")]
    first_cpu, first_wall, aot = (float(v) for v in first[-1][1:]) if first else (math.nan,) * 3
    return {
        "wall": wall,
        "cpu": cpu,
        "sim": float(m.group(1)) if m else math.nan,
        "build": float(m.group(3)) if m else math.nan,
        "first_cpu": first_cpu,
        "first_wall": first_wall,
        "aot": aot,
    }


def start_up(schemes: list[str], duration: float, road_text: str, repeats: int = 3) -> None:
    """Warm start (import to a prepared run, CPU) and the first step's time after process start
    of ``pals simulate`` (CPU and wall), on the ahead-of-time build and on the JIT module
    (``PALS_ENGINE_AOT=0``): the best of ``repeats`` processes each."""
    print("Start-up of a warm `pals simulate` (best of %d processes, CPU s):" % repeats)
    with tempfile.TemporaryDirectory() as tmp:
        for label, env in (
            ("ahead-of-time build", {}),
            ("JIT module (numba)", {"PALS_ENGINE_AOT": "0"}),
        ):
            for scheme in schemes:
                warm = []
                for _ in range(repeats):
                    out = subprocess.run(
                        [sys.executable, "-c", WARM_START_CHILD, scheme],
                        capture_output=True,
                        text=True,
                        check=True,
                        env={**os.environ, **env},
                    ).stdout.split()
                    warm.append((float(out[0]), out[1] == "1"))
                runs = [
                    run_process(
                        simulate_args(scheme, road_text, duration, os.path.join(tmp, "s.mcap")), env
                    )
                    for _ in range(repeats)
                ]
                best = min(runs, key=lambda r: r["first_cpu"])
                print(
                    f"  {label:<20} {scheme:<9} warm start {min(w for w, _ in warm):.3f} s "
                    f"(numba imported: {'yes' if warm[0][1] else 'no'}; goal <= 0.3 s) | first "
                    f"step {best['first_cpu']:.3f} s CPU, {best['first_wall']:.3f} s wall after "
                    f"start (goal <= 0.6 s) | whole process {min(r['cpu'] for r in runs):.2f} s "
                    f"CPU | ahead-of-time kernels: {'yes' if best['aot'] else 'no'}"
                )
    sys.stdout.flush()


def run_fast(config: SimulationConfig):
    """``run_simulation`` on the fast engine (the compiled module loaded before the clock starts,
    as the build is for Drake) and the integrator's statistics."""
    result = run_simulation(dataclasses.replace(config, engine="fast"))
    if result.metadata["engine"] != "fast":
        raise RuntimeError("the fast engine is unavailable (see the warning above)")
    return result, result.engine_stats


def error_norms_side_by_side(road_text: str, duration: float, schemes: list[str], repeats: int):
    """The fast engine's error norm (``fast_engine.RTOL_SCALE``: per-state rtol) against one
    rtol for every state (the norm before it), in-process on the same compiled module,
    alternating runs, the best of ``repeats`` CPU times each; with the accuracy of both
    against a tight fast run (rtol 1e-10) and the ratios."""
    from analysis.parameters import Parameters
    from drake_systems import fast_engine

    road, params = parse_road(road_text), Parameters()
    norms = (("one rtol", {}), ("per-state rtol", None))
    print(
        f"Fast engine error norms side by side: {duration:g} s of {road.label()}, rtol "
        f"{DEFAULT_RTOL:g} (per state: x{max(RTOL_SCALE.values()):g} for "
        f"{', '.join(RTOL_SCALE)}), best of {repeats} alternating in-process runs (CPU s)"
    )
    for scheme in schemes:
        prepared = fast_engine.prepare(params, scheme)
        best, stats, topics = {}, {}, {}
        for _ in range(repeats):
            for label, scale in norms:
                c0 = time.process_time()
                topics[label], stats[label] = fast_engine.simulate_fast(
                    params, road, scheme, duration, prepared=prepared, rtol_scale=scale
                )
                best[label] = min(best.get(label, math.inf), time.process_time() - c0)
        tight, _ = fast_engine.simulate_fast(
            params, road, scheme, duration, prepared=prepared, rtol=1e-10, atol=1e-13
        )
        (a, _), (b, _) = norms
        for label, _ in norms:
            rows = rms_differences(topics[label], tight)
            worst = max((r for r in rows if r[0] not in COUNTING_SIGNALS), key=lambda r: r[3])
            st = stats[label]
            print(
                f"  {scheme:<9} {label:<15} {best[label]:.3f} s CPU "
                f"({duration / best[label]:6.1f}x real time), "
                f"{int(st['derivative_evaluations'])} evaluations, {int(st['steps'])} steps "
                f"({int(st['rejected_steps'])} rejected); worst continuous RMS vs rtol 1e-10 "
                f"{worst[3]:.1e} ({worst[0]})"
            )
        ev = stats[a]["derivative_evaluations"] / stats[b]["derivative_evaluations"]
        print(
            f"  {scheme:<9} ratio one / per-state: CPU {best[a] / best[b]:.2f}x, "
            f"evaluations {ev:.2f}x (load average {os.getloadavg()[0]:.1f})"
        )
        sys.stdout.flush()
    print()


#: A child timing the fast engine of the tree it runs in (sys.argv[1]) in-process: per scheme,
#: the best of sys.argv[5] CPU times (the run alone), its integrator statistics, and the CPU of
#: its prepare (with an empty cache: the cold compile, pydrake and the model imported before),
#: as JSON
REVISION_CHILD = """
import json, os, sys, time
sys.path.insert(0, sys.argv[1])
import pydrake.symbolic, drake_systems.diagram, drake_systems.hinf_law
from analysis.parameters import Parameters
from analysis.roads import parse_road
from drake_systems import fast_engine as fe
params, road, duration = Parameters(), parse_road(sys.argv[2]), float(sys.argv[3])
out = {}
for scheme in sys.argv[4].split(","):
    c0 = time.process_time()
    prepared = fe.prepare(params, scheme)
    out[scheme] = {"prepare": time.process_time() - c0}
    best = float("inf")
    for _ in range(int(sys.argv[5])):
        c0 = time.process_time()
        _, stats = fe.simulate_fast(params, road, scheme, duration, prepared=prepared)
        best = min(best, time.process_time() - c0)
    out[scheme].update({"cpu": best, **stats})
print(json.dumps(out))
"""


def revisions_side_by_side(
    rev: str, road_text: str, duration: float, schemes: list[str], repeats: int, rounds: int = 2
) -> None:
    """The fast engine of git revision ``rev`` (its tree from ``git archive``) against the
    working tree's, each with a fresh ``PALS_CACHE_DIR``: the cold compile (the first child's
    prepare, CPU), then in-process runs in child processes alternating between the two, the
    order reversed every round (``rounds`` each, the best of ``repeats`` runs a scheme in each),
    both on the JIT module: CPU s, evaluations, steps and the ratios."""
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    road = parse_road(road_text)
    with tempfile.TemporaryDirectory() as tmp:
        tree = os.path.join(tmp, "tree")
        os.makedirs(tree)
        archive = subprocess.run(
            ["git", "-C", root, "archive", rev], capture_output=True, check=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", tree], input=archive, check=True)
        sides = {
            rev: (tree, {"PALS_CACHE_DIR": os.path.join(tmp, "cache-rev")}),
            "working tree": (root, {"PALS_CACHE_DIR": os.path.join(tmp, "cache")}),
        }

        def child(side: str, runs: int) -> dict:
            path, env = sides[side]
            proc = subprocess.run(
                [sys.executable, "-c", REVISION_CHILD, path, road_text, repr(duration)]
                + [",".join(schemes), str(runs)],
                capture_output=True,
                text=True,
                cwd=path,
                env={**os.environ, "PALS_ENGINE_AOT": "0", **env},
            )
            if proc.returncode != 0:
                raise RuntimeError(f"{side}: {proc.stderr.strip()[-400:]}")
            return json.loads(proc.stdout.strip().splitlines()[-1])

        cold = {side: child(side, 1)[schemes[0]]["prepare"] for side in sides}
        best: dict = {}
        load = [os.getloadavg()[0]]
        for n in range(rounds):  # ABBA...: the one run first gains ~5 % (measured)
            for side in list(sides)[:: 1 if n % 2 == 0 else -1]:
                for scheme, r in child(side, repeats).items():
                    kept = best.setdefault(side, {}).get(scheme)
                    if kept is None or r["cpu"] < kept["cpu"]:
                        best[side][scheme] = r
            load.append(os.getloadavg()[0])
    print(
        f"Fast engine of {rev} vs the working tree's: {duration:g} s of {road.label()}, "
        f"in-process, {rounds} child processes each (ABBA...), the best of {repeats} runs "
        f"(CPU s; load average {min(load):.1f}-{max(load):.1f})"
    )
    print(
        "  cold compile (generation and compile, fresh cache, pydrake and the model imported "
        "before; CPU; "
        "goal <= 10 s): " + ", ".join(f"{side} {t:.2f} s" for side, t in cold.items())
    )
    for scheme in schemes:
        for side in sides:
            r = best[side][scheme]
            print(
                f"  {scheme:<9} {side:<14} {r['cpu']:.3f} s CPU ({duration / r['cpu']:6.1f}x real "
                f"time), {int(r['derivative_evaluations'])} evaluations, {int(r['steps'])} steps "
                f"({int(r['rejected_steps'])} rejected), "
                f"{r['cpu'] / r['derivative_evaluations'] * 1e9:.0f} ns CPU each"
            )
        a, b = (best[side][scheme] for side in sides)
        print(
            f"  {scheme:<9} ratio {rev} / working tree: CPU {a['cpu'] / b['cpu']:.2f}x, "
            f"evaluations {a['derivative_evaluations'] / b['derivative_evaluations']:.2f}x"
        )
    print()
    sys.stdout.flush()


def engines_side_by_side(
    road_text: str, duration: float, schemes: list[str], processes: bool, tight: bool
) -> list:
    """The fast engine and Drake's Simulator per scheme: whole processes and in-process runs."""
    road = parse_road(road_text)
    print(
        f"Fast engine vs Drake's Simulator: {duration:g} s of {road.label()} per scheme "
        f"(x real time = simulated s per wall / CPU s)"
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        if processes:  # the compiled module (one per model structure), its ahead-of-time build
            # (in the process: not racing the runs below) and the laws made once
            for scheme in schemes:
                run_process(
                    [
                        "simulate",
                        "--scheme",
                        scheme,
                        "--duration",
                        "0.01",
                        "--out",
                        os.path.join(tmp, "warm.mcap"),
                    ],
                    {"PALS_ENGINE_AOT": "sync"},
                )
        for scheme in schemes:
            row = {"scheme": scheme}
            for engine in ("drake", "fast"):
                if processes:
                    out = os.path.join(tmp, f"{scheme}-{engine}.mcap")
                    row[f"{engine}_process"] = run_process(
                        simulate_args(scheme, road_text, duration, out, "--engine", engine)
                    )
                config = SimulationConfig(
                    scheme=scheme, road=road, duration_s=duration, engine=engine
                )
                if engine == "drake":
                    r, st = run_drake(config)
                else:  # the best of 3 (a run is short: the machine's other load moves one)
                    r, st = min(
                        (run_fast(config) for _ in range(3)), key=lambda rs: rs[0].cpu_time_s
                    )
                row[engine] = (r, st)
            rows.append(row)
            _print_engine_row(row, duration)
        _print_goals(rows, duration)
        if tight:
            print(
                f"\nAgainst Drake at accuracy {TIGHT_ACCURACY:g}, steps <= {TIGHT_MAX_STEP_S:g} s:"
            )
            params = SimulationConfig().parameters()
            for row in rows:
                config = SimulationConfig(scheme=row["scheme"], road=road, duration_s=duration)
                ref, ref_stats = run_drake(config, TIGHT_ACCURACY, TIGHT_MAX_STEP_S)
                print(
                    f"  {row['scheme']} (tight run: {ref_stats['steps']} steps, "
                    f"{ref.cpu_time_s:.1f} s CPU)"
                )
                for engine in ("fast", "drake"):
                    print_accuracy(
                        f"  {engine}",
                        row[engine][0].topics,
                        ref.topics,
                        params.current_limit_peak_A,
                    )
    print()
    return rows


#: The goals (x real time, CPU): whole process per scheme, in-process for every scheme
WHOLE_PROCESS_GOAL = {"passive": 50.0, "torque": 25.0, "position": 25.0}
IN_PROCESS_GOAL = 150.0


def _print_goals(rows, duration: float) -> None:
    print("  goals (CPU time):")
    for row in rows:
        scheme, (rf, _) = row["scheme"], row["fast"]
        inproc = duration / rf.cpu_time_s
        line = (
            f"    {scheme:<9} in-process {inproc:6.1f}x (>= {IN_PROCESS_GOAL:g}x: "
            f"{'met' if inproc >= IN_PROCESS_GOAL else 'NOT met'})"
        )
        if "fast_process" in row:
            whole, goal = (
                duration / row["fast_process"]["cpu"],
                WHOLE_PROCESS_GOAL.get(scheme, 25.0),
            )
            verdict = "met" if whole >= goal else "NOT met"
            line += f"; whole process {whole:6.1f}x (>= {goal:g}x: {verdict})"
        print(line)
    sys.stdout.flush()


def _print_engine_row(row, duration: float) -> None:
    def rtf(t):
        return duration / t if t > 0 else math.nan

    scheme = row["scheme"]
    (rd, sd), (rf, sf) = row["drake"], row["fast"]
    if "drake_process" in row:
        pd_, pf = row["drake_process"], row["fast_process"]
        print(
            f"  {scheme:<9} whole process  drake {pd_['wall']:6.2f} s wall "
            f"{rtf(pd_['wall']):7.1f}x, "
            f"{pd_['cpu']:6.2f} s CPU {rtf(pd_['cpu']):7.1f}x | fast {pf['wall']:6.2f} s wall "
            f"{rtf(pf['wall']):7.1f}x, {pf['cpu']:6.2f} s CPU {rtf(pf['cpu']):7.1f}x | fast/drake "
            f"{pd_['wall'] / pf['wall']:5.1f}x wall, {pd_['cpu'] / pf['cpu']:5.1f}x CPU"
        )
    print(
        f"  {scheme:<9} in-process     drake {rd.wall_time_s:6.2f} s wall "
        f"{rtf(rd.wall_time_s):7.1f}x, "
        f"{rd.cpu_time_s:6.2f} s CPU {rtf(rd.cpu_time_s):7.1f}x | fast {rf.wall_time_s:6.2f} s "
        "wall "
        f"{rtf(rf.wall_time_s):7.1f}x, {rf.cpu_time_s:6.2f} s CPU {rtf(rf.cpu_time_s):7.1f}x | "
        "fast/drake "
        f"{rd.wall_time_s / rf.wall_time_s:5.1f}x wall, {rd.cpu_time_s / rf.cpu_time_s:5.1f}x CPU"
    )
    print(
        f"  {'':<9} steps          drake {sd['steps']} RK3 ({sd['derivative_evaluations']} "
        "derivative "
        f"evaluations) | fast {int(sf['steps'])} Tsit5 ({int(sf['derivative_evaluations'])}); "
        f"load/build: drake {rd.build_time_s:.2f} s, fast {rf.build_time_s:.2f} s"
    )
    sys.stdout.flush()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--duration",
        type=float,
        default=50.0,
        help="simulated time [s] (default 50: the whole sweep)",
    )
    ap.add_argument("--road", default="sweep")
    ap.add_argument("--method", default="RK45", help="solve_ivp method (RK45, LSODA, Radau, ...)")
    ap.add_argument(
        "--rtol",
        type=float,
        default=DEFAULT_RTOL,
        help="solve_ivp rtol (default: the fast engine's, matched accuracy; scaled per state "
        "as the fast engine's, fast_engine.RTOL_SCALE)",
    )
    ap.add_argument(
        "--atol",
        type=float,
        default=DEFAULT_ATOL,
        help="solve_ivp atol (default: the fast engine's)",
    )
    ap.add_argument(
        "--schemes",
        default="passive,torque,position",
        help="schemes to time in Drake (passive is always run; it is the one raced against "
        "solve_ivp)",
    )
    ap.add_argument(
        "--scheme-duration",
        type=float,
        default=10.0,
        help="simulated time [s] of the torque/position runs",
    )
    ap.add_argument(
        "--tight",
        action="store_true",
        help=f"also run Drake at accuracy {TIGHT_ACCURACY:g} and compare both solvers with it",
    )
    ap.add_argument(
        "--engines",
        default="symbolic,numba",
        help="plant engines to time on the passive run (first: used for --tight and the schemes)",
    )
    ap.add_argument(
        "--no-processes",
        action="store_true",
        help="time the fast engine and Drake in this process only (no whole pals processes)",
    )
    ap.add_argument(
        "--only-engines",
        action="store_true",
        help="only the fast engine vs Drake table and the start-up (no plant engines, solve_ivp "
        "or scheme runs)",
    )
    ap.add_argument(
        "--norm-repeats",
        type=int,
        default=7,
        help="runs of each error norm in the side-by-side of the fast engine's norms (0: none)",
    )
    ap.add_argument(
        "--against",
        default="",
        help="a git revision whose fast engine is timed against the working tree's first "
        "(alternating child processes; e.g. HEAD for uncommitted changes)",
    )
    ap.add_argument(
        "--against-repeats",
        type=int,
        default=5,
        help="in-process runs a scheme in each child process of --against",
    )
    ap.add_argument(
        "--only-startup",
        action="store_true",
        help="only the start-up figures (warm start, first step, whole process)",
    )
    args = ap.parse_args(argv)
    engines = [e for e in args.engines.split(",") if e]
    all_schemes = ["passive"] + [s for s in args.schemes.split(",") if s and s != "passive"]
    if args.only_startup:
        start_up(all_schemes, args.duration, args.road)
        return 0
    if args.against:
        revisions_side_by_side(
            args.against, args.road, args.duration, all_schemes, args.against_repeats, 4
        )
    if args.norm_repeats > 0:
        error_norms_side_by_side(args.road, args.duration, all_schemes, args.norm_repeats)
    side = engines_side_by_side(
        args.road, args.duration, all_schemes, not args.no_processes, args.tight
    )
    if not args.no_processes:
        start_up(all_schemes, args.duration, args.road)
    if args.only_engines:
        return 0

    road = parse_road(args.road)
    runs = {}
    for engine in engines:
        config = SimulationConfig(road=road, duration_s=args.duration, plant_engine=engine)
        if engine == "numba":  # compile (or load numba's cache) before the timed run
            from drake_systems.compiled_plant import compiled_plant
            from drake_systems.diagram import PASSIVE_COMMAND

            compiled_plant(config.parameters(), PASSIVE_COMMAND)
        r, st = run_drake(config)
        print_drake(f"passive ({engine} plant)", r, st)
        runs[engine] = (r, st)
    params = config.parameters()
    result, stats = runs[engines[0]]
    drake_rtf = args.duration / result.wall_time_s

    model = ReferenceModel(params, config.road, args.duration)
    t_log = np.round(np.arange(0.0, args.duration + 1e-9, config.log_period_s), 9)
    t0, c0 = time.perf_counter(), time.process_time()
    # the fast engine's error norm: rtol scaled per state (scipy takes an rtol per component)
    sol = solve(
        model,
        args.duration,
        t_eval=t_log,
        method=args.method,
        rtol=rtol_vector(args.rtol),
        atol=args.atol,
    )
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if sol.status != 0:
        print(f"solve_ivp failed: {sol.message}")
        return 1
    scipy_rtf, scipy_cpu_rtf = args.duration / wall, args.duration / cpu
    print(
        f"solve_ivp: {args.method} rtol {args.rtol:g} atol {args.atol:g}, {sol.nfev} "
        f"right-hand-side evaluations in {wall:.2f} s wall, "
        f"{cpu:.2f} s CPU: {scipy_rtf:.2f}x real time ({cpu / max(sol.nfev, 1) * 1e6:.1f} us CPU "
        "each)"
    )

    ref = model.signals(sol.t, sol.y.T, COMPARED)
    worst_of = {}
    for engine, (r, _) in runs.items():
        print(f"\nRMS outputs (about the mean), Drake ({engine} plant) vs solve_ivp:")
        worst = 0.0
        for i, name in enumerate(COMPARED):
            t_d, v_d = r.signal(name)
            a, b = rms(v_d), rms(ref[:, i])
            rel = abs(a - b) / max(abs(b), 1e-300)
            worst = max(worst, rel if b > 1e-12 else 0.0)
            print(f"  {name:<28} {a:14.6g} {b:14.6g}   rel. diff {rel:.2e}")
        worst_of[engine] = worst
    if len(runs) > 1:
        print(f"\nRMS agreement between the engines ({engines[0]} vs the others):")
        for engine in engines[1:]:
            for name in COMPARED:
                a, b = rms(result.signal(name)[1]), rms(runs[engine][0].signal(name)[1])
                d = rms(result.signal(name)[1] - runs[engine][0].signal(name)[1])
                print(
                    f"  {engine}: {name:<28} RMS rel. diff {abs(a - b) / max(abs(a), 1e-300):.2e}, "
                    f"RMS of the difference / RMS {d / max(a, 1e-300):.2e}"
                )
    worst = worst_of[engines[0]]

    if args.tight:
        tight, tight_stats = run_drake(config, TIGHT_ACCURACY, TIGHT_MAX_STEP_S)
        print(
            f"\nAgainst Drake at accuracy {TIGHT_ACCURACY:g}, steps <= {TIGHT_MAX_STEP_S:g} s "
            f"({tight_stats['steps']} steps, {tight.cpu_time_s:.1f} s CPU):"
        )
        print_accuracy(
            f"Drake {stats['integrator']} {stats['accuracy']:g}",
            result.topics,
            tight.topics,
            params.current_limit_peak_A,
        )
        scipy_topics = reference_topics(model, sol, list(tight.topics))
        print_accuracy(
            f"solve_ivp {args.method} rtol {args.rtol:g} ({', '.join(scipy_topics)})",
            scipy_topics,
            {k: tight.topics[k] for k in scipy_topics},
            params.current_limit_peak_A,
        )

    schemes = [s for s in args.schemes.split(",") if s and s != "passive"]
    scheme_rtf = {}
    if schemes:
        print()
    for scheme in schemes:
        r, st = run_drake(
            SimulationConfig(scheme=scheme, road=road, duration_s=args.scheme_duration)
        )
        print_drake(scheme, r, st)
        scheme_rtf[scheme] = (
            args.scheme_duration / r.wall_time_s,
            args.scheme_duration / r.cpu_time_s,
        )

    ratio = drake_rtf / scipy_rtf
    print(
        "\n                              wall clock   CPU time (other load on the machine excluded)"
    )
    for engine, (r, _) in runs.items():
        w, c = args.duration / r.wall_time_s, args.duration / r.cpu_time_s
        print(
            f"Drake real-time factor      {w:8.2f}x   {c:8.2f}x   (passive, {engine} plant, full "
            "fidelity; "
            f"target >= 20x: {'met' if c >= 20 else 'NOT met'})"
        )
    for scheme, (w, c) in scheme_rtf.items():
        print(f"  {scheme:<25} {w:8.2f}x   {c:8.2f}x   ({args.scheme_duration:g} s)")
    print(f"solve_ivp real-time factor  {scipy_rtf:8.2f}x   {scipy_cpu_rtf:8.2f}x")
    for engine, (r, _) in runs.items():
        w, c = (
            (args.duration / r.wall_time_s) / scipy_rtf,
            (args.duration / r.cpu_time_s) / scipy_cpu_rtf,
        )
        print(
            f"Drake / solve_ivp           {w:8.2f}x   {c:8.2f}x   ({engine} plant; target >= 5x: "
            f"{'met' if c >= 5 else 'NOT met'})"
        )
    fast_passive = side[0]["fast"][0]
    w, c = args.duration / fast_passive.wall_time_s, args.duration / fast_passive.cpu_time_s
    print(f"fast engine real-time factor{w:8.2f}x   {c:8.2f}x   (passive, in-process)")
    print(
        f"fast engine / solve_ivp     {w / scipy_rtf:8.2f}x   {c / scipy_cpu_rtf:8.2f}x   (target "
        ">= 20x: "
        f"{'met' if c / scipy_cpu_rtf >= 20 else 'NOT met'})"
    )
    for engine, (r, _) in runs.items():
        print(
            f"fast engine / Drake         {r.wall_time_s / fast_passive.wall_time_s:8.2f}x   "
            f"{r.cpu_time_s / fast_passive.cpu_time_s:8.2f}x   (passive, Drake with the {engine} "
            "plant)"
        )
    for engine in engines:
        print(
            f"largest RMS relative difference Drake ({engine}) vs solve_ivp {worst_of[engine]:.2e}"
        )
    fast_rms = [
        abs(rms(fast_passive.signal(n)[1]) - rms(ref[:, i])) / max(rms(ref[:, i]), 1e-300)
        for i, n in enumerate(COMPARED)
        if rms(ref[:, i]) > 1e-12
    ]
    print(f"largest RMS relative difference fast engine vs solve_ivp {max(fast_rms):.2e}")
    return 0 if math.isfinite(ratio) else 1


if __name__ == "__main__":
    sys.exit(main())
