"""Library side of ``pals simulate``: run the rig model for one configuration, return its data.

Import-light: pydrake is imported inside :func:`run_simulation` only. :class:`SimulationConfig`
(frozen) names everything a run depends on (scheme, road, duration, overrides, seed, log
period, parameter file, engine). :func:`run_simulation` runs it on the fast engine
(:mod:`drake_systems.fast_engine`) or Drake's Simulator (the reference), calling
``progress(t_s, duration_s)`` about 100 times, and returns a :class:`SimulationResult`: one
``(t_s, values[N, n])`` pair per schema topic and the metadata record :data:`METADATA_NAME`
(scheme, road and its spec, duration, seed, package version, every parameter as JSON). Writing
the MCAP file is the caller's (``pals_cli.simulate.write_result``). :func:`build_config_diagram`
and :func:`simulation_result` are its Drake build and its result, for a caller that integrates
on its own (bench/bench_simulate.py).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from analysis.errors import ConfigError
from analysis.parameters import Parameters, load_parameter_file
from analysis.roads import RoadSpec
from analysis.schema import TOPICS_BY_NAME

log = logging.getLogger(__name__)

METADATA_NAME = "pals"
#: ``SimulationConfig.engine`` values (``drake_systems.fast_engine.ENGINES``, without importing it)
ENGINES = ("fast", "drake")
#: 1 kHz logging: 5x the 200 Hz control rate, resolves 28 Hz road content
DEFAULT_LOG_PERIOD_S = 1e-3


@dataclass(frozen=True)
class SimulationConfig:
    """One simulation run. Times in s; ``overrides`` are ``(name, value)`` pairs in SI units.

    ``model_file`` is a JSON parameter file (the ``pals model --json`` document, or a flat
    ``{name: value}`` object); ``overrides`` are applied on top of it. ``seed`` (when given)
    replaces the road's seed (the only random element of a run); the metadata records
    ``road.seed``.
    """

    scheme: str = "passive"
    road: RoadSpec = field(default_factory=RoadSpec)
    duration_s: float = 5.0
    overrides: tuple[tuple[str, float], ...] = ()
    seed: int | None = None
    log_period_s: float = DEFAULT_LOG_PERIOD_S
    model_file: str | None = None
    #: "symbolic" (the plant SymbolicVectorSystem), "numba" (``drake_systems.compiled_plant``) or
    #: None (the Diagram's default for the scheme: ``diagram.build_diagram``); engine "drake" only
    plant_engine: str | None = None
    #: "fast" (``drake_systems.fast_engine``) or "drake" (Drake's Simulator: the reference)
    engine: str = "drake"

    def __post_init__(self):
        if self.seed is not None and int(self.seed) != self.road.seed:
            object.__setattr__(self, "road", dataclasses.replace(self.road, seed=int(self.seed)))
        object.__setattr__(self, "seed", self.road.seed)
        if isinstance(self.overrides, Mapping):
            object.__setattr__(self, "overrides", tuple(sorted(self.overrides.items())))
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(
                f"--duration must be a positive number of seconds, got {self.duration_s!r}"
            )
        if self.plant_engine not in (None, "symbolic", "numba"):
            raise ConfigError(f"--engine must be symbolic or numba, got {self.plant_engine!r}")
        if self.engine not in ENGINES:
            raise ConfigError(f"--engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.engine == "fast" and self.plant_engine is not None:
            raise ConfigError(
                f"plant engine {self.plant_engine!r} is a Drake Simulator plant; "
                f"the fast engine has its own"
            )
        if not (math.isfinite(self.log_period_s) and 0 < self.log_period_s <= self.duration_s):
            raise ConfigError(f"log period must be in (0, duration], got {self.log_period_s!r} s")

    def parameters(self) -> Parameters:
        """Default parameters, then the model file, then the overrides (ConfigError on bad ones)."""
        values: dict[str, float] = {}
        if self.model_file is not None:
            values.update(load_parameter_file(self.model_file))
        values.update(dict(self.overrides))
        try:
            return Parameters().with_overrides(values)
        except KeyError as exc:
            raise ConfigError(f"{exc.args[0]} (see `pals model` for the names)") from None
        except ValueError as exc:
            raise ConfigError(str(exc)) from None


@dataclass
class SimulationResult:
    """Logged signals of one run and its metadata.

    ``topics``: schema topic name -> ``(t_s [N], values [N, n_signals])`` in the topic's signal
    order; ``metadata``: the ``"pals"`` record (str -> str); ``wall_time_s``: simulation time
    (not counting the build); ``build_time_s``: Diagram construction time.
    """

    topics: dict[str, tuple[np.ndarray, np.ndarray]]
    metadata: dict[str, str]
    config: SimulationConfig | None = None
    wall_time_s: float = float("nan")
    build_time_s: float = float("nan")
    #: process CPU time of the simulation (robust on a shared machine)
    cpu_time_s: float = float("nan")
    #: the fast engine's integrator statistics (``fast_engine.simulate_fast``: steps, rejected
    #: steps, derivative evaluations); empty for Drake's Simulator
    engine_stats: dict[str, float] = field(default_factory=dict)

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second (build excluded)."""
        if self.config is None or not self.wall_time_s > 0:
            return float("nan")
        return self.config.duration_s / self.wall_time_s

    def signal(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(t_s, values)`` of one schema signal by name."""
        for topic_name, (t, v) in self.topics.items():
            names = TOPICS_BY_NAME[topic_name].signal_names
            if name in names:
                return t, v[:, names.index(name)]
        raise KeyError(f"signal {name!r} was not logged")


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pals-rig")
    except PackageNotFoundError:
        return "unknown"


def build_metadata(
    config: SimulationConfig, params: Parameters, extra: Mapping[str, str] | None = None
) -> dict[str, str]:
    """The ``"pals"`` metadata record (all values strings; structured ones as JSON)."""
    md = {
        "source": "pals simulate",
        "scheme": config.scheme,
        "road": config.road.label(),
        "road_spec": json.dumps(config.road.as_dict(), sort_keys=True),
        "duration_s": repr(float(config.duration_s)),
        "seed": str(int(config.seed)),
        "log_period_s": repr(float(config.log_period_s)),
        "package_version": package_version(),
        "parameters": json.dumps(params.as_dict(), sort_keys=True),
        "overrides": json.dumps(dict(config.overrides), sort_keys=True),
        "model_file": config.model_file or "",
    }
    if extra:
        md.update({str(k): str(v) for k, v in extra.items()})
    return md


#: Bytes per logged value (a signal or a time stamp at one sample), for the size check before a
#: run: float64 in memory about four times over while the logs are gathered and written (Drake's
#: log with its doubling capacity, the numpy copy, the writer's buffer); on disk at most a JSON
#: number (the MCAP files take about 12 B a value).
MEMORY_BYTES_PER_VALUE = 32
DISK_BYTES_PER_VALUE = 32


def logged_values_per_sample() -> int:
    """Values a run logs per sample, at most: every signal and time stamp of every schema topic."""
    from analysis.schema import TOPICS

    return sum(len(t.signals) + 1 for t in TOPICS)


def run_size_bytes(
    duration_s: float, log_period_s: float = DEFAULT_LOG_PERIOD_S
) -> tuple[float, float]:
    """``(memory, disk)`` [bytes] that one run of ``duration_s`` logged every ``log_period_s``
    needs."""
    values = (duration_s / log_period_s + 1.0) * logged_values_per_sample()
    return values * MEMORY_BYTES_PER_VALUE, values * DISK_BYTES_PER_VALUE


def available_memory_bytes() -> float | None:
    """Memory a new allocation can get without swapping [bytes] (Linux MemAvailable), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def free_disk_bytes(path: str | os.PathLike) -> float | None:
    """Free space [bytes] on the file system that holds ``path`` (its nearest existing parent)."""
    import shutil

    where = Path(path).absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    try:
        return float(shutil.disk_usage(where).free)
    except OSError:
        return None


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000.0 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000.0
    return f"{n:.3g} PB"  # pragma: no cover


def check_room(what: str, memory_B: float, disk_B: float, path: str | os.PathLike | None) -> None:
    """ConfigError (one line) when ``memory_B`` exceeds the available memory or ``disk_B`` the
    free space at ``path``; ``what`` names the cause, e.g. ``"--duration 1e+09 s"``."""
    problems = []
    avail = available_memory_bytes() if memory_B > 0 else None
    if avail is not None and memory_B > avail:
        problems.append(f"about {_size(memory_B)} of memory ({_size(avail)} available)")
    free = free_disk_bytes(path) if path is not None and disk_B > 0 else None
    if free is not None and disk_B > free:
        problems.append(f"about {_size(disk_B)} on disk at {path} ({_size(free)} free)")
    if problems:
        raise ConfigError(f"{what}: the run would need {' and '.join(problems)}; shorten it")


def check_run_size(config: SimulationConfig, out_path: str | os.PathLike | None) -> None:
    """Fail before a run whose logs cannot fit in memory or on disk at ``out_path``."""
    memory, disk = run_size_bytes(config.duration_s, config.log_period_s)
    check_room(
        f"--duration {config.duration_s:g} s",
        memory,
        disk if out_path is not None else 0.0,
        out_path,
    )


def check_output_path(path: str | os.PathLike) -> Path:
    """Fail early (before a long run) when ``path`` cannot be written: ConfigError, one line."""
    out = Path(path)
    if out.suffix.lower() != ".mcap":
        raise ConfigError(f"--out {out}: the output file must end in .mcap")
    if out.is_dir():
        raise ConfigError(f"--out {out}: is a directory")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"--out {out}: directory {parent} does not exist")
    if out.exists() and not os.access(out, os.W_OK):
        raise ConfigError(f"--out {out}: not writable")
    # Probe by creating the writer's own temporary file: permission bits alone do not tell
    # (root, read-only mounts, pseudo file systems).
    probe = Path(str(out) + ".partial")
    try:
        with open(probe, "xb"):
            pass
    except FileExistsError:
        if not os.access(probe, os.W_OK):
            raise ConfigError(f"--out {out}: not writable ({probe} exists)") from None
        return out
    except OSError as exc:
        raise ConfigError(f"--out {out}: not writable ({exc.strerror or exc})") from None
    probe.unlink()
    return out


ProgressFn = Callable[[float, float], None]


def build_config_diagram(config: SimulationConfig, params: Parameters | None = None):
    """The ``diagram.BuiltDiagram`` that :func:`run_simulation` simulates for ``config`` on
    Drake's Simulator (``params``: ``config.parameters()`` unless given)."""
    from drake_systems import diagram as diagram_module

    return diagram_module.build_diagram(
        config.parameters() if params is None else params,
        config.road,
        scheme=config.scheme,
        duration_s=config.duration_s,
        log_period_s=config.log_period_s,
        plant_engine=config.plant_engine,
    )


def simulation_result(
    config: SimulationConfig,
    params: Parameters,
    topics: Mapping[str, tuple[np.ndarray, np.ndarray]],
    engine: str,
    plant_engine: str,
    times_s: tuple[float, float, float],
    engine_stats: Mapping[str, float] | None = None,
    metadata: Mapping[str, str | None] | None = None,
) -> SimulationResult:
    """The :class:`SimulationResult` :func:`run_simulation` makes of a run's ``topics`` (checked
    against the schema), with its metadata; ``times_s``: (build, wall, CPU) [s]. ``metadata``:
    entries that replace pals simulate's in the record (a None value drops one), e.g. the
    ``source`` of another command."""
    build_time, wall, cpu = times_s
    topics = {name: (np.asarray(t, float), np.asarray(v, float)) for name, (t, v) in topics.items()}
    for name, (t, v) in topics.items():
        if name not in TOPICS_BY_NAME or v.shape != (t.size, len(TOPICS_BY_NAME[name].signals)):
            raise RuntimeError(
                f"{engine} engine logged {name} with shape {v.shape}: not the schema's"
            )
    factor = f"{config.duration_s / wall:.3f}" if wall > 0 else "nan"
    md = build_metadata(
        config, params, {"real_time_factor": factor, "engine": engine, "plant_engine": plant_engine}
    )
    for key, value in (metadata or {}).items():
        if value is None:
            md.pop(key, None)
        else:
            md[str(key)] = str(value)
    return SimulationResult(
        topics=topics,
        metadata=md,
        config=config,
        wall_time_s=wall,
        build_time_s=build_time,
        cpu_time_s=cpu,
        engine_stats=dict(engine_stats or {}),
    )


def run_simulation(
    config: SimulationConfig,
    progress: ProgressFn | None = None,
    metadata: Mapping[str, str | None] | None = None,
) -> SimulationResult:
    """Simulate ``config`` on its engine and collect every logged topic.

    ``progress(t_s, duration_s)`` is called about 100 times. ``build_time_s`` is the Diagram
    construction (drake) or the compiled module's load and the law's design (fast).
    ``metadata``: as :func:`simulation_result`'s.
    """
    from drake_systems import diagram as diagram_module

    params = config.parameters()
    engine, prepared, stats = config.engine, None, {}
    if engine == "fast":
        from drake_systems import fast_engine

        t0 = time.perf_counter()
        try:
            prepared = fast_engine.prepare(params, config.scheme)
        except (OSError, ImportError) as exc:
            # a default must not stop a run the Simulator can do (no numba, a read-only cache)
            log.warning("fast engine unavailable (%s): running Drake's Simulator", exc)
            engine = "drake"
    if engine != "fast":  # (the fast engine checks its own schemes without pydrake)
        schemes = tuple(diagram_module.load_schemes())
        if config.scheme not in schemes:
            raise ConfigError(f"unknown scheme {config.scheme!r} (choose {', '.join(schemes)})")

    if engine == "fast":
        build_time = time.perf_counter() - t0
        t1, c1 = time.perf_counter(), time.process_time()
        topics, stats = fast_engine.simulate_fast(
            params,
            config.road,
            config.scheme,
            config.duration_s,
            log_period_s=config.log_period_s,
            progress=progress,
            prepared=prepared,
        )
        plant_engine = fast_engine.PLANT_ENGINE
    else:
        t0 = time.perf_counter()
        built = build_config_diagram(config, params)
        build_time = time.perf_counter() - t0
        t1, c1 = time.perf_counter(), time.process_time()
        topics = diagram_module.simulate(built, config.duration_s, progress=progress)
        plant_engine = built.plant_engine
    wall, cpu = time.perf_counter() - t1, time.process_time() - c1
    log.info(
        "simulated %.3f s in %.3f s wall on the %s engine (build %.3f s)",
        config.duration_s,
        wall,
        engine,
        build_time,
    )
    return simulation_result(
        config, params, topics, engine, plant_engine, (build_time, wall, cpu), stats, metadata
    )
