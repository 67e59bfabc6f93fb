"""Library side of ``pals simulate``: run the rig Diagram for one configuration, write its MCAP.

Import-light: pydrake is imported inside :func:`run_simulation` only, so configurations,
parameter files and the MCAP writer are usable without Drake.

* :class:`SimulationConfig` (frozen) names everything a run depends on: scheme, road, duration,
  parameter overrides, seed, log period, optional parameter file.
* :func:`run_simulation` builds the Diagram with :func:`drake_systems.diagram.build_diagram`,
  advances it in slices (calling ``progress(t_s, duration_s)`` between them, never per step)
  and returns a :class:`SimulationResult`: one ``(t_s, values[N, n])`` pair per schema topic,
  plus the metadata record.
* :func:`write_mcap` writes one MCAP file: one channel per schema topic (JSON schema, ns
  timestamps, via :class:`analysis.mcap_io.McapLogWriter`, atomically) and the metadata record
  ``"pals"``: scheme, road (label and full spec as JSON), duration, seed, package version and
  every parameter value (JSON).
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
from analysis.schema import TOPICS_BY_NAME
from drake_systems.parameters import Parameters
from drake_systems.road import RoadSpec

log = logging.getLogger(__name__)

METADATA_NAME = "pals"
DEFAULT_LOG_PERIOD_S = 1e-3  #: 1 kHz logging: 5x the 200 Hz control rate, resolves 28 Hz road content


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
    #: None (the Diagram's default for the scheme: ``diagram.build_diagram``)
    plant_engine: str | None = None

    def __post_init__(self):
        if self.seed is not None and int(self.seed) != self.road.seed:
            object.__setattr__(self, "road", dataclasses.replace(self.road, seed=int(self.seed)))
        object.__setattr__(self, "seed", self.road.seed)
        if isinstance(self.overrides, Mapping):
            object.__setattr__(self, "overrides", tuple(sorted(self.overrides.items())))
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"--duration must be a positive number of seconds, got {self.duration_s!r}")
        if self.plant_engine not in (None, "symbolic", "numba"):
            raise ConfigError(f"--engine must be symbolic or numba, got {self.plant_engine!r}")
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


def load_parameter_file(path: str | os.PathLike) -> dict[str, float]:
    """Parameter values from a JSON file: ``{"parameters": {name: {"value": v} | v}}`` or ``{name: v}``.

    Raises ConfigError (one line) for unreadable JSON, unknown names or non-numeric values;
    OSError (missing file, permissions) propagates for the CLI to report.
    """
    text = Path(path).read_text()
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"{path}: not a JSON parameter file ({exc})") from None
    rows = doc.get("parameters", doc) if isinstance(doc, dict) else None
    if not isinstance(rows, dict):
        raise ConfigError(f"{path}: expected an object of parameters")
    known = {f.name for f in dataclasses.fields(Parameters)}
    out: dict[str, float] = {}
    for name, row in rows.items():
        value = row.get("value") if isinstance(row, dict) else row
        if name not in known:
            raise ConfigError(f"{path}: unknown parameter {name!r}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{path}: parameter {name!r} must be a finite number, got {value!r}")
        out[name] = float(value)
    return out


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
    cpu_time_s: float = float("nan")  #: process CPU time of the simulation (robust on a shared machine)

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


def build_metadata(config: SimulationConfig, params: Parameters, extra: Mapping[str, str] | None = None) -> dict[str, str]:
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


def write_mcap(result: SimulationResult, path: str | os.PathLike) -> Path:
    """Write ``result`` to ``path`` (atomically: ``<path>.partial`` renamed on success)."""
    from analysis.mcap_io import McapLogWriter

    out = Path(path)
    with McapLogWriter(out, atomic=True) as writer:
        writer.add_metadata(METADATA_NAME, result.metadata)
        for topic_name, (t, values) in result.topics.items():
            writer.add_topic(TOPICS_BY_NAME[topic_name])
            writer.write_block(topic_name, t, values)
    return out


ProgressFn = Callable[[float, float], None]


def run_simulation(config: SimulationConfig, progress: ProgressFn | None = None) -> SimulationResult:
    """Build the Diagram for ``config``, simulate ``duration_s`` and collect every logged topic.

    ``progress(t_s, duration_s)`` is called about 100 times (between ``AdvanceTo`` slices).
    """
    from drake_systems import diagram as diagram_module

    params = config.parameters()
    # control schemes register themselves into SCHEMES when drake_systems.controllers imports
    getattr(diagram_module, "_register_optional_schemes", lambda: None)()
    schemes = tuple(diagram_module.SCHEMES)
    if config.scheme not in schemes:
        raise ConfigError(f"unknown scheme {config.scheme!r} (choose {', '.join(schemes)})")

    t0 = time.perf_counter()
    built = diagram_module.build_diagram(
        params, config.road, scheme=config.scheme, duration_s=config.duration_s,
        log_period_s=config.log_period_s, plant_engine=config.plant_engine,
    )
    build_time = time.perf_counter() - t0
    t1, c1 = time.perf_counter(), time.process_time()
    topics = diagram_module.simulate(built, config.duration_s, progress=progress)
    wall, cpu = time.perf_counter() - t1, time.process_time() - c1
    log.info("simulated %.3f s in %.3f s wall (build %.3f s)", config.duration_s, wall, build_time)
    topics = {name: (np.asarray(t, float), np.asarray(v, float)) for name, (t, v) in topics.items()}
    for name, (t, v) in topics.items():
        if name not in TOPICS_BY_NAME or v.shape != (t.size, len(TOPICS_BY_NAME[name].signals)):
            raise RuntimeError(f"diagram logged {name} with shape {v.shape}: not the schema's")
    md = build_metadata(config, params, {"real_time_factor": f"{config.duration_s / wall:.3f}" if wall > 0 else "nan",
                                         "plant_engine": built.plant_engine})
    return SimulationResult(topics=topics, metadata=md, config=config, wall_time_s=wall, build_time_s=build_time,
                            cpu_time_s=cpu)
