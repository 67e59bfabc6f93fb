"""Cases of a parameter sweep: the ``--vary`` grammar, expansion, and the stable key of a case.

``--vary NAME=SPEC``; NAME: a :class:`~analysis.parameters.Parameters` field, one of
:data:`ALIASES`, or a road option such as ``speed``::

    START:STOP:COUNT   COUNT values from START to STOP inclusive (numpy.linspace)    grid
    V1,V2,...          the listed values (one value is a one-point grid)              grid
    ~P%  /  ~D         uniform within +-P % / +-D of the nominal value                random
    LO~HI              uniform between LO and HI                                      random

Grid options form the cartesian product with every scheme and road; random options need
``--samples N`` (N seeded draws, the same draws for every grid point, scheme and road). With
``--samples`` and grid options only, N cases drawn from their ranges instead. A case's key is a
SHA-256 of its canonical JSON, values at 12 significant digits (docs/sweep.md). Standard
library + numpy only: the client expands and hashes, the workers get plain values.
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from analysis.errors import ConfigError
from analysis.parameters import Parameters
from analysis.roads import parse_road

#: Short names accepted by ``--vary`` / ``--set`` in sweeps -> Parameters field.
ALIASES = {
    "alpha": "backlash_half_gap_rad",
    "eps": "epsilon",
    "m_s": "sprung_mass_kg",
    "m_u": "unsprung_mass_kg",
    "k_sd": "strut_stiffness_N_per_m",
    "c_sd": "strut_damping_Ns_per_m",
    "k_t": "tyre_stiffness_N_per_m",
    "c_t": "tyre_damping_Ns_per_m",
    "k_lss": "lss_stiffness_Nm_per_rad",
    "c_lss": "lss_damping_Nms_per_rad",
    "f_rail": "rail_friction_N",
    "mu_plate": "plate_friction_coefficient",
}

#: Road options that ``--vary`` accepts (they become ``:name=value`` in the case's road text).
ROAD_OPTIONS = {
    "speed": "speed_m_s",
    "speed_m_s": "speed_m_s",
    "height": "height_m",
    "height_m": "height_m",
}

SCHEMES = ("passive", "torque", "position")

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def _norm(value: float) -> float:
    """12 significant digits: kills linspace noise, keeps every value a user can type."""
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"sweep values must be finite, got {value!r}")
    return float(f"{v:.12g}")


def parameter_defaults() -> dict[str, float]:
    return Parameters().as_dict()


def resolve_name(name: str) -> tuple[str, str]:
    """``(target, field)``: target ``"param"`` (Parameters field) or ``"road"`` (road option)."""
    raw = name.strip()
    fields = parameter_defaults()
    if raw in fields:
        return "param", raw
    if raw.lower() in ALIASES:
        return "param", ALIASES[raw.lower()]
    if raw.lower() in ROAD_OPTIONS:
        return "road", ROAD_OPTIONS[raw.lower()]
    close = difflib.get_close_matches(raw, [*fields, *ALIASES, *ROAD_OPTIONS], n=3)
    hint = (
        f" (did you mean {', '.join(close)}?)"
        if close
        else " (see `pals model` for parameter names)"
    )
    raise ConfigError(f"unknown sweep parameter {raw!r}{hint}")


@dataclass(frozen=True)
class VarySpec:
    """One ``--vary`` option. ``kind``: ``grid`` (``values``), ``around`` or ``uniform``
    (random)."""

    name: str  #: resolved field name (Parameters field or RoadSpec field)
    target: str  #: "param" or "road"
    kind: str  #: "grid", "around" (+- relative or absolute), "uniform" (lo..hi)
    values: tuple[float, ...] = ()  #: grid values
    low: float = 0.0  #: uniform lower bound
    high: float = 0.0  #: uniform upper bound
    half_width: float = 0.0  #: around: +- half width (relative fraction if relative)
    relative: bool = False
    continuous: bool = False  #: grid from START:STOP:COUNT (a range), not a list of values
    text: str = ""  #: the option as typed

    @property
    def random(self) -> bool:
        return self.kind != "grid"

    def draw(self, rng: np.random.Generator, nominal: float) -> float:
        if self.kind == "grid":  # random design over a grid: the range uniformly, a list by choice
            if self.continuous:
                return _norm(rng.uniform(min(self.values), max(self.values)))
            return self.values[int(rng.integers(len(self.values)))]
        if self.kind == "uniform":
            return _norm(rng.uniform(self.low, self.high))
        width = self.half_width * abs(nominal) if self.relative else self.half_width
        return _norm(nominal + rng.uniform(-width, width))

    def describe(self) -> dict[str, Any]:
        d = {"name": self.name, "target": self.target, "kind": self.kind, "text": self.text}
        if self.kind == "grid":
            d["values"] = list(self.values)
        elif self.kind == "uniform":
            d.update(low=self.low, high=self.high)
        else:
            d.update(half_width=self.half_width, relative=self.relative)
        return d


def parse_vary(text: str) -> VarySpec:
    """Parse one ``NAME=SPEC`` (grammar in the module docstring); :class:`ConfigError` if bad."""
    name, sep, spec = str(text).partition("=")
    if not sep or not name.strip() or not spec.strip():
        raise ConfigError(f"--vary expects NAME=SPEC (e.g. alpha=0.005:0.03:6), got {text!r}")
    target, field_name = resolve_name(name)
    spec = spec.strip().replace(" ", "")
    base = dict(name=field_name, target=target, text=str(text))
    m = re.fullmatch(rf"~({_NUMBER})(%?)", spec)
    if m:
        width = float(m.group(1))
        if not (width >= 0 and math.isfinite(width)):
            raise ConfigError(f"--vary {text!r}: the +- width must be a finite number >= 0")
        relative = bool(m.group(2))
        return VarySpec(
            kind="around",
            half_width=width / 100.0 if relative else width,
            relative=relative,
            **base,
        )
    m = re.fullmatch(rf"({_NUMBER})~({_NUMBER})", spec)
    if m:
        lo, hi = float(m.group(1)), float(m.group(2))
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ConfigError(f"--vary {text!r}: LO~HI needs finite LO <= HI")
        return VarySpec(kind="uniform", low=lo, high=hi, **base)
    m = re.fullmatch(rf"({_NUMBER}):({_NUMBER}):(\d+)", spec)
    if m:
        start, stop, count = float(m.group(1)), float(m.group(2)), int(m.group(3))
        if count < 1:
            raise ConfigError(f"--vary {text!r}: COUNT must be >= 1")
        values = np.linspace(start, stop, count) if count > 1 else np.array([start])
        return VarySpec(
            kind="grid", values=_unique(_norm(v) for v in values), continuous=count > 1, **base
        )
    items = [s for s in spec.split(",")]
    try:
        values = tuple(_norm(float(s)) for s in items)
    except ValueError:
        raise ConfigError(
            f"--vary {text!r}: expected START:STOP:COUNT, V1,V2,..., ~P%, ~D or LO~HI"
        ) from None
    return VarySpec(kind="grid", values=_unique(values), **base)


def _unique(values: Iterable[float]) -> tuple[float, ...]:
    return tuple(dict.fromkeys(values))


@dataclass(frozen=True)
class SweepCase:
    """One simulate + metrics run, as plain picklable values (no Drake objects).

    ``road`` is the ``--road`` text (with any varied road options appended, e.g.
    ``iso8608:B:speed_m_s=20.0``); ``overrides`` the sorted ``(Parameters field, value)`` pairs that
    differ from the defaults *by request* (``--set`` and ``--vary``); ``sample`` the Monte-Carlo
    draw index (not part of the key: the physics is).
    """

    scheme: str
    road: str
    duration_s: float
    overrides: tuple[tuple[str, float], ...] = ()
    seed: int = 0
    sample: int | None = None
    #: varied values by column
    columns: tuple[tuple[str, float], ...] = field(default=(), compare=False)
    window_s: tuple[float, float | None] | None = None  #: metrics window [s] (None: the whole run)

    @property
    def key(self) -> str:
        """Stable 16-hex-digit key (first 64 bits of SHA-256 of the canonical JSON)."""
        return hashlib.sha256(self.canonical().encode()).hexdigest()[:16]

    def canonical(self) -> str:
        doc = {
            "scheme": self.scheme,
            "road": self.road,
            "duration_s": float(self.duration_s),
            "seed": int(self.seed),
            "overrides": {k: float(v) for k, v in sorted(self.overrides)},
        }
        if self.window_s is not None:  # absent for the whole run, so those keys never change
            doc["window_s"] = [
                float(self.window_s[0]),
                None if self.window_s[1] is None else float(self.window_s[1]),
            ]
        return json.dumps(doc, sort_keys=True, separators=(",", ":"))

    @property
    def overrides_dict(self) -> dict[str, float]:
        return dict(self.overrides)

    def row(self) -> dict[str, Any]:
        """The case's columns of a result row: key, scheme, road, duration, seed, sample, params."""
        row: dict[str, Any] = {
            "case_key": self.key,
            "scheme": self.scheme,
            "road": self.road,
            "duration_s": float(self.duration_s),
            "seed": int(self.seed),
            "sample": -1 if self.sample is None else int(self.sample),
        }
        row.update(dict(self.overrides))
        row.update(dict(self.columns))
        return row


@dataclass(frozen=True)
class SweepSpec:
    """Everything that defines a sweep's set of cases (not how it is executed)."""

    schemes: tuple[str, ...]
    roads: tuple[str, ...]
    vary: tuple[VarySpec, ...] = ()
    base: tuple[tuple[str, float], ...] = ()  #: ``--set`` overrides applied to every case
    duration_s: float = 10.0
    samples: int | None = None
    seed: int = 0
    window_s: tuple[float, float | None] | None = None  #: metrics window [s]

    def __post_init__(self):
        if not self.schemes:
            raise ConfigError("give at least one --scheme")
        for s in self.schemes:
            if s not in SCHEMES:
                raise ConfigError(f"unknown scheme {s!r} (choose {', '.join(SCHEMES)})")
        if not self.roads:
            raise ConfigError("give at least one --road")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"--duration must be > 0 s, got {self.duration_s!r}")
        names = [v.name for v in self.vary]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ConfigError(f"--vary names {', '.join(sorted(dup))} more than once")
        clash = set(names) & {k for k, _ in self.base}
        if clash:
            raise ConfigError(f"{', '.join(sorted(clash))} is both --set and --vary")
        has_random = any(v.random for v in self.vary)
        if has_random and not self.samples:
            raise ConfigError("random --vary (~P%, ~D or LO~HI) needs --samples N")
        if self.samples is not None and self.samples < 1:
            raise ConfigError(f"--samples must be >= 1, got {self.samples}")

    @property
    def random_design(self) -> bool:
        """``--samples`` with grid options only: N random cases instead of the product."""
        return bool(self.samples) and not any(v.random for v in self.vary)

    @property
    def varied_columns(self) -> tuple[str, ...]:
        """Result-table column of each varied quantity (Parameters field or road option)."""
        return tuple(v.name for v in self.vary)

    def describe(self) -> dict[str, Any]:
        """JSON-able description; two sweeps with equal descriptions have the same cases."""
        return {
            "schemes": list(self.schemes),
            "roads": list(self.roads),
            "vary": [v.describe() for v in self.vary],
            "set": {k: v for k, v in self.base},
            "duration_s": self.duration_s,
            "samples": self.samples,
            "seed": self.seed,
            **({"window_s": list(self.window_s)} if self.window_s is not None else {}),
        }


def make_spec(
    schemes: Iterable[str],
    roads: Iterable[str],
    vary: Iterable[str] = (),
    sets: dict[str, float] | None = None,
    duration_s: float = 10.0,
    samples: int | None = None,
    seed: int = 0,
    window_s: tuple[float, float | None] | None = None,
) -> SweepSpec:
    """Build a :class:`SweepSpec` from option texts (``--vary`` strings, ``--set`` dict).

    Roads are checked with :func:`analysis.roads.parse_road`, so a typo fails before any
    worker starts.
    """
    base: dict[str, float] = {}
    for name, value in (sets or {}).items():
        target, field_name = resolve_name(name)
        if target != "param":
            raise ConfigError(
                f"--set {name}: road options go in the --road text (e.g. iso8608:C:speed=20)"
            )
        base[field_name] = _norm(value)
    road_list = tuple(r.strip() for r in roads if r.strip())
    for r in road_list:
        _check_road(r)
    return SweepSpec(
        schemes=tuple(s.strip().lower() for s in schemes if s.strip()),
        roads=road_list,
        vary=tuple(parse_vary(v) for v in vary),
        base=tuple(sorted(base.items())),
        duration_s=float(duration_s),
        samples=samples,
        seed=int(seed),
        window_s=window_s,
    )


def _check_road(text: str) -> None:
    parse_road(text)


def expand(spec: SweepSpec) -> list[SweepCase]:
    """Every case of ``spec``, in a deterministic order (scheme, grid..., sample, road)."""
    defaults = parameter_defaults()
    base = dict(spec.base)
    if spec.random_design:  # every option drawn: START:STOP:COUNT uniformly, V1,V2,... by choice
        grid, rand = [], sorted(spec.vary, key=lambda v: v.name)
    else:
        grid = [v for v in spec.vary if not v.random]
        rand = sorted((v for v in spec.vary if v.random), key=lambda v: v.name)
    draws: list[dict[str, float]] = [{}]
    if rand:
        rng = np.random.default_rng(spec.seed)
        draws = []
        for _ in range(spec.samples or 1):
            draw = {}
            for v in rand:
                nominal = (
                    base.get(v.name, defaults.get(v.name, 0.0))
                    if v.target == "param"
                    else _road_nominal(spec, v)
                )
                draw[v.name] = v.draw(rng, nominal)
            draws.append(draw)
    by_name = {v.name: v for v in spec.vary}
    cases: list[SweepCase] = []
    seen: set[str] = set()
    # roads innermost: consecutive cases then share their parameters, so a worker can reuse its
    # Diagram and only swap the road (drake_systems.sweep_worker)
    for scheme in spec.schemes:
        for point in itertools.product(*(v.values for v in grid)):
            for i, draw in enumerate(draws):
                for road in spec.roads:
                    values = {**dict(zip((v.name for v in grid), point)), **draw}
                    params = dict(base)
                    road_opts = []
                    for name, value in values.items():
                        if by_name[name].target == "param":
                            params[name] = value
                        else:
                            road_opts.append(f"{name}={value!r}")
                    case = SweepCase(
                        scheme=scheme,
                        road=":".join([road, *road_opts]),
                        duration_s=spec.duration_s,
                        overrides=tuple(sorted(params.items())),
                        seed=spec.seed,
                        sample=i if rand else None,
                        columns=tuple(sorted(values.items())),
                        window_s=spec.window_s,
                    )
                    if case.key not in seen:
                        seen.add(case.key)
                        cases.append(case)
    return cases


def _road_nominal(spec: SweepSpec, v: VarySpec) -> float:
    """Nominal road option for ``~`` draws: the first road's value (e.g. its speed)."""
    road = parse_road(spec.roads[0])
    return road.speed if v.name == "speed_m_s" else float(getattr(road, v.name))


def case_from_dict(d: dict[str, Any]) -> SweepCase:
    """Inverse of ``dataclasses.asdict`` (for cases that crossed a JSON boundary)."""
    return SweepCase(
        scheme=d["scheme"],
        road=d["road"],
        duration_s=float(d["duration_s"]),
        overrides=tuple((k, float(v)) for k, v in d.get("overrides", ())),
        seed=int(d.get("seed", 0)),
        sample=d.get("sample"),
        columns=tuple((k, float(v)) for k, v in d.get("columns", ())),
        window_s=tuple(d["window_s"]) if d.get("window_s") is not None else None,
    )


__all__ = [
    "ALIASES",
    "ROAD_OPTIONS",
    "SCHEMES",
    "SweepCase",
    "SweepSpec",
    "VarySpec",
    "case_from_dict",
    "expand",
    "make_spec",
    "parse_vary",
    "resolve_name",
]
