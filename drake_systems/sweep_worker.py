"""The worker side of ``pals sweep``: one case -> simulate -> metrics, with a per-process diagram cache.

:func:`run_case` is the default case runner of :func:`analysis.sweep.run_sweep`. It runs in a
Dask worker process and receives a plain :class:`analysis.sweep_cases.SweepCase` (no Drake
object ever crosses a process boundary); it builds Drake objects itself.

Build once, reset between cases
-------------------------------
Every Parameters value is *baked into* the Diagram: the rig, kinematics, shaft and drive are
``SymbolicVectorSystem`` / ``AffineSystem`` built from the numbers (``drake_systems.rig``,
``diagram.add_plant``), and the torque/position schemes hold an H-inf law synthesized from them
(``drake_systems.hinf``). None are numeric Drake parameters of a Context, so a new parameter set
needs a new Diagram. The road is different: it is one C++ ``TrajectorySource`` named "road"
whose trajectory can be replaced in place (``UpdateTrajectory``).

So each worker process keeps a small LRU cache (:data:`CACHE_SIZE` entries, module level: it
lives as long as the worker process) of built Diagrams + Simulators keyed by
``(scheme, duration, log period, parameter overrides)``. A case whose key is cached reuses that
Diagram: the road trajectory is swapped if the road differs, the Context is reset to its
defaults (discrete controller and hold states too), time to 0, the rig to static equilibrium,
every logger's log cleared, and a fresh integrator is installed (same type, accuracy and max
step as :func:`drake_systems.diagram.make_simulator`, so a reused run equals a fresh one to the
last bit: tests hold it). Cases are expanded with the road varying fastest, so sweeps over roads,
speeds or seeds rebuild only when the parameters change; Python LeafSystems (the scheme) are then
created once per parameter set, not once per case, and an evicted Diagram is dropped for good.

The scheme's Python LeafSystem keeps its Diagram alive after the cache lets go of it (pybind
reference cycles): measured here ~1.7 MB per torque-scheme build, none for passive, i.e. ~600
parameter sets per GB per worker. The local cluster of ``pals sweep`` therefore runs its workers
with memory *pausing* off (``analysis.sweep.dask_client``): a worker whose held memory reaches
the nanny's limit (95 % of its share of RAM) is restarted with an empty cache, and its case is
rescheduled, rather than paused forever on memory that never frees. (A worker restarting
itself between cases was tried: with Dask keeping results on the worker until the client
gathers them it lost results and could hang, so it is not done.)

Metrics are the report's (:func:`analysis.metrics.compute_metrics` through
:func:`analysis.sweep_metrics.metrics_from_topics`), computed from the in-memory result over the
case's window (default: the whole run): no MCAP file is written per case.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: Built Diagrams kept per worker process (each a few MB; LRU).
CACHE_SIZE = 2

_CACHE: "OrderedDict[tuple, _Entry]" = OrderedDict()
STATS = {"builds": 0, "reuses": 0, "road_updates": 0}


@dataclass
class _Entry:
    built: Any  #: drake_systems.diagram.BuiltDiagram
    simulator: Any
    road: Any  #: the RoadSpec whose trajectory the road source holds


def config_of(case):
    """The :class:`~drake_systems.simulate.SimulationConfig` of a sweep case (validated)."""
    from drake_systems.road import parse_road
    from drake_systems.simulate import SimulationConfig

    road = parse_road(case.road, seed=case.seed)
    return SimulationConfig(
        scheme=case.scheme, road=road, duration_s=float(case.duration_s),
        overrides=tuple(case.overrides), seed=int(case.seed),
        # A sweep builds one Diagram per parameter set: the numba plant compiles each new set
        # once (~3 s, far more than a case's run), so sweep cases use the symbolic plant.
        plant_engine="symbolic",
    )


def _structural_key(config) -> tuple:
    return (config.scheme, float(config.duration_s), float(config.log_period_s), tuple(sorted(config.overrides)))


def _road_trajectory(spec, duration_s: float):
    """The trajectory :func:`drake_systems.road.add_road_source` builds (same knots, same 0.1 s tail)."""
    from pydrake.trajectories import PiecewisePolynomial

    from drake_systems.road import road_profile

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
            entry.built.systems["road"].UpdateTrajectory(_road_trajectory(config.road, config.duration_s))
            entry.road = config.road
            STATS["road_updates"] += 1
        _reset(entry)
        return entry
    built = D.build_diagram(config.parameters(), config.road, scheme=config.scheme,
                            duration_s=config.duration_s, log_period_s=config.log_period_s,
                            plant_engine=config.plant_engine)
    entry = _Entry(built, D.make_simulator(built), config.road)
    STATS["builds"] += 1
    _CACHE[key] = entry
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)
    return entry


def simulate_case(case):
    """Simulate one case on this process's cached Diagram: a :class:`SimulationResult`."""
    from drake_systems.simulate import SimulationResult, build_metadata

    config = config_of(case)
    t0 = time.perf_counter()
    n_before = STATS["builds"]
    entry = _entry_for(config)
    t1 = time.perf_counter()
    sim = entry.simulator
    sim.AdvanceTo(config.duration_s)
    wall = time.perf_counter() - t1
    ctx = sim.get_context()
    topics = {}
    for name, sink in entry.built.loggers.items():
        data = sink.FindLog(ctx)
        topics[name] = (np.array(data.sample_times(), dtype=float), np.array(data.data(), dtype=float).T)
    md = build_metadata(config, entry.built.params, {"source": "pals sweep"})
    result = SimulationResult(topics=topics, metadata=md, config=config, wall_time_s=wall,
                              build_time_s=(t1 - t0) if STATS["builds"] > n_before else 0.0)
    return result


def run_case(case) -> dict[str, Any]:
    """The default sweep runner: simulate ``case`` and return the report's metrics (flat dict)."""
    result = simulate_case(case)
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
