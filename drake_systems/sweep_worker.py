"""The worker side of ``pals sweep``: one case -> simulate -> metrics.

:func:`run_case` (the default runner of :func:`pals_cli.sweep_runner.run_sweep`) runs a plain
:class:`analysis.sweep_cases.SweepCase` in a Dask worker process on the fast engine
(:mod:`drake_systems.fast_engine`): one compiled module per model structure, loaded once per
process and shared by every parameter set, each case only filling its parameter vector (and,
for a scheme, designing its law). :func:`run_case_drake` runs the same case on Drake's
Simulator (the reference, ``--runner drake_systems.sweep_worker:run_case_drake``), keeping the
last :data:`CACHE_SIZE` built Diagrams per process: cases that differ only by road reuse one
(trajectory swapped in place, Context reset: bit for bit a fresh run). A scheme without a fast
law runs on Drake either way. Metrics are the report's
(:func:`analysis.sweep_metrics.metrics_from_topics`) over the case's window; no MCAP is written.
Measurements and the Diagram cache's memory behaviour: docs/performance.md.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: Built Diagrams kept per worker process by :func:`run_case_drake` (each a few MB; LRU).
CACHE_SIZE = 2

_CACHE: "OrderedDict[tuple, _Entry]" = OrderedDict()
STATS = {"builds": 0, "reuses": 0, "road_updates": 0, "fast": 0}


@dataclass
class _Entry:
    built: Any  #: drake_systems.diagram.BuiltDiagram
    simulator: Any
    road: Any  #: the RoadSpec whose trajectory the road source holds


def config_of(case, engine: str = "fast"):
    """The :class:`~drake_systems.simulate.SimulationConfig` of a sweep case (validated):
    ``engine`` "fast", or "drake" (the Simulator with the symbolic plant: the numba plant
    compiles per parameter set); a scheme without a fast law runs on "drake"."""
    from analysis.roads import parse_road
    from drake_systems.fast_engine import FAST_SCHEMES
    from drake_systems.simulate import SimulationConfig

    road = parse_road(case.road, seed=case.seed)
    fast = engine == "fast" and case.scheme in FAST_SCHEMES
    return SimulationConfig(
        scheme=case.scheme,
        road=road,
        duration_s=float(case.duration_s),
        overrides=tuple(case.overrides),
        seed=int(case.seed),
        engine="fast" if fast else "drake",
        plant_engine=None if fast else "symbolic",
    )


def _structural_key(config) -> tuple:
    return (
        config.scheme,
        float(config.duration_s),
        float(config.log_period_s),
        tuple(sorted(config.overrides)),
    )


def _road_trajectory(spec, duration_s: float):
    """The trajectory :func:`drake_systems.road.add_road_source` builds (same knots, same 0.1 s
    tail)."""
    from pydrake.trajectories import PiecewisePolynomial

    from analysis.roads import road_profile

    t, z, zd = road_profile(spec, duration_s + 0.1)
    return PiecewisePolynomial.CubicHermite(t, z.reshape(1, -1), zd.reshape(1, -1))


def _reset(entry: _Entry) -> None:
    """Context back to a fresh run's: defaults, t = 0, equilibrium, empty logs, new integrator."""
    from pydrake.systems.analysis import ResetIntegratorFromFlags

    from drake_systems import diagram as D

    built, sim = entry.built, entry.simulator
    ctx = sim.get_mutable_context()
    built.diagram.SetDefaultContext(ctx)
    ctx.SetTime(0.0)
    built.initial_state(ctx)
    for sink in built.loggers.values():
        sink.FindMutableLog(ctx).Clear()
    integ = ResetIntegratorFromFlags(sim, D.DEFAULT_INTEGRATOR, D.DEFAULT_MAX_STEP_S)
    if D.DEFAULT_INTEGRATOR in D.ERROR_CONTROLLED:
        integ.set_target_accuracy(D.DEFAULT_ACCURACY)
    sim.Initialize()


def _entry_for(config) -> _Entry:
    from drake_systems import diagram as D

    key = _structural_key(config)
    entry = _CACHE.get(key)
    if entry is not None:
        _CACHE.move_to_end(key)
        STATS["reuses"] += 1
        if entry.road != config.road:
            entry.built.systems["road"].UpdateTrajectory(
                _road_trajectory(config.road, config.duration_s)
            )
            entry.road = config.road
            STATS["road_updates"] += 1
        _reset(entry)
        return entry
    built = D.build_diagram(
        config.parameters(),
        config.road,
        scheme=config.scheme,
        duration_s=config.duration_s,
        log_period_s=config.log_period_s,
        plant_engine=config.plant_engine,
    )
    entry = _Entry(built, D.make_simulator(built), config.road)
    STATS["builds"] += 1
    _CACHE[key] = entry
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)
    return entry


#: pals sweep's metadata record: pals simulate's with its own source and no real-time factor
#: (and, on Drake's Simulator, no plant engine)
SWEEP_METADATA = {"source": "pals sweep", "real_time_factor": None}


def simulate_case(case, engine: str = "fast"):
    """Simulate one case (:func:`config_of`): a :class:`SimulationResult`."""
    from drake_systems.diagram import check_kinematics_range
    from drake_systems.simulate import run_simulation, simulation_result

    config = config_of(case, engine)
    if config.engine == "fast":
        result = run_simulation(config, metadata=SWEEP_METADATA)
        STATS["fast"] += result.metadata["engine"] == "fast"
        return result
    t0 = time.perf_counter()
    n_before = STATS["builds"]
    entry = _entry_for(config)
    t1, c1 = time.perf_counter(), time.process_time()
    sim = entry.simulator
    sim.AdvanceTo(config.duration_s)
    wall, cpu = time.perf_counter() - t1, time.process_time() - c1
    ctx = sim.get_context()
    topics = {}
    for name, sink in entry.built.loggers.items():
        data = sink.FindLog(ctx)  # copied: the next case of this Diagram clears the log
        topics[name] = (np.array(data.sample_times()), np.array(data.data()).T)
    check_kinematics_range(entry.built.params, topics)
    build = (t1 - t0) if STATS["builds"] > n_before else 0.0
    return simulation_result(
        config,
        entry.built.params,
        topics,
        "drake",
        entry.built.plant_engine,
        (build, wall, cpu),
        metadata={**SWEEP_METADATA, "plant_engine": None},
    )


def run_case(case) -> dict[str, Any]:
    """The default sweep runner: simulate ``case`` on the fast engine and return the report's
    metrics (flat dict) with the run's and the preparation's wall time [s]."""
    return _run(case, "fast")


def run_case_drake(case) -> dict[str, Any]:
    """:func:`run_case` on Drake's Simulator (the reference)."""
    return _run(case, "drake")


def _run(case, engine: str) -> dict[str, Any]:
    result = simulate_case(case, engine)
    metrics = _metrics(result, getattr(case, "window_s", None))
    metrics["sim_wall_s"] = float(result.wall_time_s)
    metrics["build_s"] = float(result.build_time_s)
    return metrics


def _metrics(result, window=None) -> dict[str, Any]:
    from analysis.sweep_metrics import metrics_from_topics

    limit = result.config.parameters().current_limit_peak_A
    return metrics_from_topics(result.topics, current_limit_A=limit, window=window)


def clear_cache() -> None:
    """Drop every cached Diagram of this process (tests; memory)."""
    _CACHE.clear()
