"""Road (cam) profiles under the tyre: the paper's three test cases and ISO 8608 random roads.

numpy only: every layer reads road specs and regenerates profiles without Drake; the Drake
source that plays a profile is :func:`drake_systems.road.add_road_source`. The road is the cam
displacement ``z_r`` under the tyre, up positive, in metres, starting from 0 at t = 0 (the rig at
static equilibrium) with zero velocity, so no case kicks the model with a velocity step.
:class:`RoadSpec` is a case (``harmonic``, ``bump``, ``sweep``, ``iso8608:<class>``; each one's
definition is in its docstring), :func:`parse_road` reads the ``--road`` text, :func:`road_at`
evaluates a profile and its velocity at any times, :func:`road_profile` samples it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from analysis.errors import ConfigError

KINDS = ("harmonic", "bump", "sweep", "iso8608")
ISO_CLASSES = "ABCDEFGH"
#: ISO 8608 reference spatial frequency n0 [cycles/m] and class-A geometric-mean G_d(n0) [m^3];
#: each further class multiplies G_d(n0) by 4 (a factor 2 in amplitude).
ISO_N0_CYCLES_PER_M = 0.1
ISO_GD_A_M3 = 16e-6
ISO_WAVINESS = 2.0
#: Spatial band of the standard's classification [cycles/m].
ISO_BAND_CYCLES_PER_M = (0.011, 2.83)
#: Minimum spatial period of the generated random road [m] (power of two for the FFT).
ISO_MIN_ROAD_LENGTH_M = 1024.0

BUMP_SPEED_M_S = 10.0 / 3.6  #: 10 km/h (Section V.B)
ISO_SPEED_M_S = 10.0  #: chosen default for random roads (36 km/h)


@dataclass(frozen=True)
class RoadSpec:
    """A road case; every length in m, time in s, frequency in Hz, speed in m/s.

    ``height_m`` is the peak-to-peak amplitude of ``harmonic`` / ``sweep`` and the height of
    ``bump``; ``speed_m_s`` = None takes the case's default (10 km/h for the bump, 10 m/s for
    ISO roads; unused by harmonic and sweep, which are time-domain cam motions). The cases
    (Section V of the paper):

    * ``harmonic``: 2 Hz, 2.75 cm peak-to-peak, ``z_r = w(t) (H/2) sin(2 pi f t)`` with a
      half-cosine ramp ``w`` over the first ``ramp_s`` (0.5 s, one period at 2 Hz). Zero mean:
      the rig's cam excursion is centred on the equilibrium, so the static deflection does not
      drift.
    * ``bump``: smoothed (1 - cos) bump, 2.75 cm high, 1.4 m long, crossed at 10 km/h; it starts
      at ``start_s`` = 0.2 s and lasts 1.4 m / 2.78 m/s = 0.504 s, inside the paper's 0-1 s
      metric window (Table III) with the response settling after it.
    * ``sweep``: linear chirp 0 -> 2.5 Hz over 50 s, 2.75 cm peak-to-peak; the phase is the
      integral of the instantaneous frequency, ``phi = 2 pi (f0 t + (f1 - f0) t^2 / (2 T))``,
      beyond T the frequency stays at f1. The frequency is 0 at t = 0: no ramp needed.
    * ``iso8608:<class>``: ISO 8608 random road of class A..H at the class's geometric-mean
      displacement PSD ``G_d(n) = G_d(n0) (n/n0)^-w`` (n0 = 0.1 cycles/m, waviness w = 2),
      spatial frequencies 0.011..2.83 cycles/m (the standard's band), driven over at
      ``speed_m_s`` (default 10 m/s: the band maps to 0.11-28 Hz, body and wheel-hop modes).
      Sinusoid superposition with deterministic amplitudes ``sqrt(2 G_d(n_k) dn)`` and seeded
      uniform random phases on a spatial grid of period ``L >= 1024 m`` (dn = 1/L; an inverse
      real FFT), a function of distance only, so one seed gives the same road for any duration
      up to L / speed; faded in with the same half-cosine ramp (``ramp_s``).
    """

    kind: str = "harmonic"
    height_m: float = 0.0275
    frequency_hz: float = 2.0  #: harmonic
    ramp_s: float = 0.5  #: harmonic / iso8608 fade-in
    bump_length_m: float = 1.4
    start_s: float = 0.2  #: bump start time
    sweep_start_hz: float = 0.0
    sweep_end_hz: float = 2.5
    sweep_duration_s: float = 50.0
    iso_class: str = "C"
    speed_m_s: float | None = None
    seed: int = 0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(
                f"unknown road kind {self.kind!r} (choose harmonic, bump, sweep or iso8608:A..H)"
            )
        if self.iso_class not in tuple(ISO_CLASSES):
            raise ConfigError(f"unknown ISO 8608 class {self.iso_class!r} (choose one of A..H)")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"road option {f.name} must be finite, got {v!r}")
        positive = ["bump_length_m", "sweep_duration_s"]
        if self.speed_m_s is not None:
            positive.append("speed_m_s")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ConfigError(f"road option {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("ramp_s", "start_s", "frequency_hz", "sweep_start_hz", "sweep_end_hz"):
            if getattr(self, name) < 0:
                raise ConfigError(f"road option {name} must be >= 0, got {getattr(self, name)!r}")

    @property
    def speed(self) -> float:
        """Vehicle speed [m/s] actually used (the case default when ``speed_m_s`` is None)."""
        if self.speed_m_s is not None:
            return float(self.speed_m_s)
        return ISO_SPEED_M_S if self.kind == "iso8608" else BUMP_SPEED_M_S

    @property
    def iso_gd_n0_m3(self) -> float:
        """Geometric-mean G_d(n0) [m^3] of the ISO class (A 16e-6, B 64e-6, ... H 262144e-6)."""
        return ISO_GD_A_M3 * 4.0 ** ISO_CLASSES.index(self.iso_class)

    def label(self) -> str:
        """The ``--road`` text that gives back this spec (non-default options included)."""
        head = f"iso8608:{self.iso_class}" if self.kind == "iso8608" else self.kind
        default = RoadSpec(kind=self.kind, iso_class=self.iso_class)
        extra = [
            f"{f.name}={getattr(self, f.name)}"
            for f in dataclasses.fields(self)
            if f.name not in ("kind", "iso_class")
            and getattr(self, f.name) != getattr(default, f.name)
        ]
        return ":".join([head, *extra])

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["speed_m_s"] = self.speed
        return d


_FIELDS = {f.name: f for f in dataclasses.fields(RoadSpec)}
#: short option names accepted in ``--road`` text, mapped to RoadSpec fields
_ALIASES = {
    "speed": "speed_m_s",
    "height": "height_m",
    "amplitude": "height_m",
    "frequency": "frequency_hz",
    "freq": "frequency_hz",
    "ramp": "ramp_s",
    "length": "bump_length_m",
    "start": "start_s",
    "f0": "sweep_start_hz",
    "f1": "sweep_end_hz",
    "sweep_duration": "sweep_duration_s",
    "seed": "seed",
}


def parse_road(text: str, seed: int | None = None) -> RoadSpec:
    """``harmonic``, ``bump``, ``sweep``, ``iso8608:C`` with optional ``:name=value`` options.

    Options are RoadSpec field names or the short aliases ``speed``, ``height``, ``frequency``,
    ``ramp``, ``length``, ``start``, ``f0``, ``f1``, ``sweep_duration``, ``seed``, e.g.
    ``iso8608:D:speed=20`` or ``bump:speed=5``. ``seed`` (if given) sets the random-road seed
    unless the text sets one. Anything else raises :class:`ConfigError` with one line.
    """
    parts = [p.strip() for p in str(text).strip().split(":")]
    kind = parts[0].lower()
    if kind not in KINDS:
        raise ConfigError(f"unknown road {text!r} (choose harmonic, bump, sweep or iso8608:A..H)")
    rest = parts[1:]
    values: dict = {"kind": kind}
    if kind == "iso8608":
        if not rest or "=" in rest[0]:
            raise ConfigError(f"road {text!r}: give the ISO 8608 class, e.g. iso8608:C")
        values["iso_class"] = rest[0].upper()
        if values["iso_class"] not in tuple(ISO_CLASSES):
            raise ConfigError(
                f"road {text!r}: unknown ISO 8608 class {rest[0]!r} (choose one of A..H)"
            )
        rest = rest[1:]
    if seed is not None:
        values["seed"] = int(seed)
    for item in rest:
        name, sep, raw = item.partition("=")
        name = name.strip().lower()
        field_name = _ALIASES.get(name, name)
        if not sep or field_name not in _FIELDS or field_name in ("kind", "iso_class"):
            raise ConfigError(f"road {text!r}: unknown option {item!r}")
        try:
            values[field_name] = int(raw) if field_name == "seed" else float(raw)
        except ValueError:
            raise ConfigError(f"road {text!r}: {name}={raw!r} is not a number") from None
    return RoadSpec(**values)


# ------------------------------------------------------------------------------------------
# profiles (numpy)


def _ramp(t: np.ndarray, ramp_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Half-cosine fade-in w(t) in [0, 1] over ramp_s and its derivative [1/s]."""
    if ramp_s <= 0:
        return np.ones_like(t), np.zeros_like(t)
    u = np.clip(t / ramp_s, 0.0, 1.0)
    w = 0.5 * (1.0 - np.cos(np.pi * u))
    dw = np.where((t > 0) & (t < ramp_s), 0.5 * np.pi / ramp_s * np.sin(np.pi * u), 0.0)
    return w, dw


def sweep_frequency_hz(spec: RoadSpec, t: np.ndarray) -> np.ndarray:
    """Instantaneous frequency of the sweep [Hz] (linear over sweep_duration_s, then held)."""
    tt = np.minimum(np.asarray(t, dtype=float), spec.sweep_duration_s)
    return (
        spec.sweep_start_hz + (spec.sweep_end_hz - spec.sweep_start_hz) * tt / spec.sweep_duration_s
    )


def _sweep_phase(spec: RoadSpec, t: np.ndarray) -> np.ndarray:
    T, f0, f1 = spec.sweep_duration_s, spec.sweep_start_hz, spec.sweep_end_hz
    tt = np.minimum(t, T)
    phase = 2.0 * np.pi * (f0 * tt + 0.5 * (f1 - f0) * tt * tt / T)
    return phase + 2.0 * np.pi * f1 * np.maximum(t - T, 0.0)


def iso_spatial_profile(spec: RoadSpec, x_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ISO 8608 road height [m] and slope dz/dx [1] at distances x_m (periodic, see module doc)."""
    x = np.asarray(x_m, dtype=float)
    length = ISO_MIN_ROAD_LENGTH_M
    while length < float(np.max(x, initial=0.0)):
        length *= 2.0
    dn = 1.0 / length
    n_lo, n_hi = ISO_BAND_CYCLES_PER_M
    # Grid of 8 points per shortest wavelength; the profile between grid points is evaluated by
    # cubic Hermite interpolation using the exact slope, accurate to ~1e-4 of the amplitude.
    n_grid = int(2 ** math.ceil(math.log2(length * n_hi * 8.0)))
    k = np.arange(n_grid // 2 + 1)
    n = k * dn
    band = (n >= n_lo) & (n <= n_hi)
    gd = np.zeros_like(n)
    gd[band] = spec.iso_gd_n0_m3 * (n[band] / ISO_N0_CYCLES_PER_M) ** (-ISO_WAVINESS)
    amp = np.sqrt(2.0 * gd * dn)  # one-sided PSD G_d -> cosine amplitude of each component
    rng = np.random.default_rng(spec.seed)
    phase = rng.uniform(0.0, 2.0 * np.pi, size=n.size)
    coef = amp * np.exp(1j * phase)
    # z(x) = sum_k amp_k cos(2 pi n_k x + phase_k) = Re sum coef_k e^{i 2 pi n_k x}: irfft * N / 2
    scale = n_grid / 2.0
    z_grid = np.fft.irfft(coef, n=n_grid) * scale
    s_grid = np.fft.irfft(coef * (2j * np.pi * n), n=n_grid) * scale
    dx = length / n_grid
    pos = np.mod(x, length) / dx
    i0 = np.floor(pos).astype(int) % n_grid
    i1 = (i0 + 1) % n_grid
    u = pos - np.floor(pos)
    h00, h10, h01, h11 = (
        2 * u**3 - 3 * u**2 + 1,
        u**3 - 2 * u**2 + u,
        -2 * u**3 + 3 * u**2,
        u**3 - u**2,
    )
    z = h00 * z_grid[i0] + h10 * dx * s_grid[i0] + h01 * z_grid[i1] + h11 * dx * s_grid[i1]
    d00, d10, d01, d11 = 6 * u**2 - 6 * u, 3 * u**2 - 4 * u + 1, -6 * u**2 + 6 * u, 3 * u**2 - 2 * u
    s = (d00 * z_grid[i0] + d01 * z_grid[i1]) / dx + d10 * s_grid[i0] + d11 * s_grid[i1]
    return z, s


def road_at(spec: RoadSpec, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Road displacement z_r [m] and velocity dz_r/dt [m/s] at times t_s [s] (t < 0 gives 0)."""
    t = np.asarray(t_s, dtype=float)
    tp = np.maximum(t, 0.0)
    half = 0.5 * spec.height_m
    if spec.kind == "harmonic":
        w, dw = _ramp(tp, spec.ramp_s)
        om = 2.0 * np.pi * spec.frequency_hz
        z = w * half * np.sin(om * tp)
        zd = dw * half * np.sin(om * tp) + w * half * om * np.cos(om * tp)
    elif spec.kind == "sweep":
        ph = _sweep_phase(spec, tp)
        z = half * np.sin(ph)
        zd = half * np.cos(ph) * 2.0 * np.pi * sweep_frequency_hz(spec, tp)
    elif spec.kind == "bump":
        v, length = spec.speed, spec.bump_length_m
        x = v * (tp - spec.start_s)
        inside = (x > 0.0) & (x < length)
        z = np.where(inside, half * (1.0 - np.cos(2.0 * np.pi * x / length)), 0.0)
        zd = np.where(
            inside, half * 2.0 * np.pi * v / length * np.sin(2.0 * np.pi * x / length), 0.0
        )
    else:  # iso8608
        v = spec.speed
        zx, sx = iso_spatial_profile(spec, v * tp)
        w, dw = _ramp(tp, spec.ramp_s)
        z = w * zx
        zd = dw * zx + w * sx * v
    before = t < 0
    return np.where(before, 0.0, z), np.where(before, 0.0, zd)


def road_profile(
    spec: RoadSpec, duration_s: float, dt_s: float = 1e-3
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples ``(t [s], z_r [m], dz_r/dt [m/s])`` on 0, dt, ..., duration (inclusive)."""
    if not (duration_s > 0 and dt_s > 0 and math.isfinite(duration_s) and math.isfinite(dt_s)):
        raise ConfigError(
            f"road profile needs duration > 0 and dt > 0, got {duration_s!r}, {dt_s!r}"
        )
    n = int(math.ceil(duration_s / dt_s - 1e-9))
    t = np.arange(n + 1) * dt_s
    z, zd = road_at(spec, t)
    return t, z, zd
