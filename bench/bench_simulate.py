"""Benchmark: the 50 s swept-sine road, full fidelity, Drake Diagram vs scipy ``solve_ivp``.

Prints, measured in this one run on this machine:

* the Drake real-time factor (simulated s per wall-clock s, Diagram build excluded, MCAP
  writing excluded) of what ``drake_systems.simulate.run_simulation`` runs (the Diagram's
  default integrator, 1 kHz logging), with the integrator's step statistics;
* the ``solve_ivp`` real-time factor of the same equations (``drake_systems.reference``: H1a's
  rig/shaft/drive functions evaluated with scalar math, wired as the Diagram wires them);
* their ratio, against the targets (>= 20x real time, >= 5x solve_ivp);
* the relative differences of the RMS outputs of the two runs (the accuracy match): both use a
  relative tolerance of 1e-4 (Drake ``accuracy``, scipy ``rtol``), max step 2 ms.

Usage: ``python bench/bench_simulate.py [--duration 50] [--method RK45] [--road sweep]``.
Single-threaded by construction (both solvers run on one core).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from drake_systems.reference import ReferenceModel, solve  # noqa: E402
from drake_systems.road import parse_road  # noqa: E402
from drake_systems.simulate import SimulationConfig  # noqa: E402

COMPARED = (
    "sprung_acceleration_m_s2", "suspension_deflection_m", "tyre_force_N", "hss_speed_rad_s", "iq_A",
    "rocker_torque_Nm", "backlash_angle_rad",
)


def rms(x: np.ndarray) -> float:
    """RMS about the mean (the variation the paper's Table III reports)."""
    return float(np.sqrt(np.mean((x - np.mean(x)) ** 2)))


def run_drake(config: SimulationConfig):
    """What ``run_simulation`` does (build, simulate, collect the logs), plus integrator statistics."""
    from drake_systems import diagram as dg
    from drake_systems.simulate import SimulationResult, build_metadata

    params = config.parameters()
    t0 = time.perf_counter()
    built = dg.build_diagram(params, config.road, scheme=config.scheme, duration_s=config.duration_s,
                             log_period_s=config.log_period_s)
    build = time.perf_counter() - t0
    t1, c1 = time.perf_counter(), time.process_time()
    sim = dg.make_simulator(built)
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
        "steps": integ.get_num_steps_taken(),
        "derivative_evaluations": integ.get_num_derivative_evaluations(),
        "smallest_step_s": integ.get_smallest_adapted_step_size_taken(),
    }
    result = SimulationResult(topics=topics, metadata=build_metadata(config, params), config=config,
                              wall_time_s=wall, build_time_s=build, cpu_time_s=cpu)
    return result, stats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=50.0, help="simulated time [s] (default 50: the whole sweep)")
    ap.add_argument("--road", default="sweep")
    ap.add_argument("--method", default="RK45", help="solve_ivp method (RK45, LSODA, Radau, ...)")
    ap.add_argument("--rtol", type=float, default=1e-4)
    args = ap.parse_args(argv)

    config = SimulationConfig(road=parse_road(args.road), duration_s=args.duration)
    params = config.parameters()

    result, stats = run_drake(config)
    drake_rtf = result.real_time_factor
    drake_cpu_rtf = args.duration / result.cpu_time_s
    print(f"Drake:     {args.duration:g} s of {config.road.label()} in {result.wall_time_s:.2f} s wall, "
          f"{result.cpu_time_s:.2f} s CPU (build {result.build_time_s:.2f} s): {drake_rtf:.2f}x real time")
    n_deriv = stats["derivative_evaluations"]
    print(f"           {stats['integrator']}, {stats['steps']} steps, {n_deriv} derivative evaluations "
          f"({result.cpu_time_s / max(n_deriv, 1) * 1e6:.1f} us CPU each, logging included), "
          f"smallest step {stats['smallest_step_s']:.2g} s")
    sys.stdout.flush()

    model = ReferenceModel(params, config.road, args.duration)
    t_log = np.round(np.arange(0.0, args.duration + 1e-9, config.log_period_s), 9)
    t0, c0 = time.perf_counter(), time.process_time()
    sol = solve(model, args.duration, t_eval=t_log, method=args.method, rtol=args.rtol, atol=args.rtol * 1e-4)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if sol.status != 0:
        print(f"solve_ivp failed: {sol.message}")
        return 1
    scipy_rtf, scipy_cpu_rtf = args.duration / wall, args.duration / cpu
    print(f"solve_ivp: {args.method} rtol {args.rtol:g}, {sol.nfev} right-hand-side evaluations in {wall:.2f} s wall, "
          f"{cpu:.2f} s CPU: {scipy_rtf:.2f}x real time ({cpu / max(sol.nfev, 1) * 1e6:.1f} us CPU each)")

    ref = model.signals(sol.t, sol.y.T, COMPARED)
    print("\nRMS outputs (about the mean), Drake vs solve_ivp:")
    worst = 0.0
    for i, name in enumerate(COMPARED):
        t_d, v_d = result.signal(name)
        a, b = rms(v_d), rms(ref[:, i])
        rel = abs(a - b) / max(abs(b), 1e-300)
        worst = max(worst, rel if b > 1e-12 else 0.0)
        print(f"  {name:<28} {a:14.6g} {b:14.6g}   rel. diff {rel:.2e}")

    ratio, cpu_ratio = drake_rtf / scipy_rtf, drake_cpu_rtf / scipy_cpu_rtf
    print("\n                              wall clock   CPU time (other load on the machine excluded)")
    print(f"Drake real-time factor      {drake_rtf:8.2f}x   {drake_cpu_rtf:8.2f}x   (target >= 20x: "
          f"{'met' if drake_rtf >= 20 else 'NOT met'})")
    print(f"solve_ivp real-time factor  {scipy_rtf:8.2f}x   {scipy_cpu_rtf:8.2f}x")
    print(f"Drake / solve_ivp           {ratio:8.2f}x   {cpu_ratio:8.2f}x   (target >= 5x: {'met' if ratio >= 5 else 'NOT met'})")
    print(f"largest RMS relative difference {worst:.2e}")
    return 0 if math.isfinite(ratio) else 1


if __name__ == "__main__":
    sys.exit(main())
