"""Table III metrics and more, as pure functions of arrays / per-topic DataFrames.

``compute_metrics`` takes a log's topics (``analysis.schema``) over a window and returns every
key of ``METRICS`` (unit, description): all over the samples inside the window, NaN samples
ignored; a metric whose signal is not in the log, or that has no qualifying samples, is NaN
(JSON ``null``). Each metric's exact definition is in the docstring of the function computing
it; ``reduction_percent`` compares with a baseline log (positive = smaller than the baseline,
the paper's "reduction over the passive case"). Definitions and their reading (the power modes,
the speed overshoot, the current limit): docs/table3.md, "The metrics".
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np
import pandas as pd

from analysis import schema
from analysis.errors import ConfigError, LogFormatError
from analysis.iso2631 import wk_weighted_rms
from analysis.schema import TIME

#: Fraction of the current limit from which a sample counts as "at the limit".
CURRENT_LIMIT_FRACTION = 0.98

#: metric key -> (unit, short description) in report order. The JSON ``metrics`` object holds
#: exactly these keys.
METRICS: dict[str, tuple[str, str]] = {
    "sprung_acceleration_rms_m_s2": ("m/s^2", "sprung-mass acceleration RMS"),
    "suspension_deflection_rms_mm": ("mm", "suspension deflection variation RMS"),
    "power_motoring_mean_W": ("W", "PMSM power, mean over motoring samples"),
    "power_generating_mean_W": ("W", "PMSM power, mean over generating samples"),
    "power_total_mean_W": ("W", "PMSM power, mean over all samples"),
    "power_motoring_peak_W": ("W", "PMSM power, peak in motoring"),
    "motoring_fraction": ("1", "share of samples in motoring mode"),
    "iso2631_wk_rms_m_s2": ("m/s^2", "ISO 2631-1 Wk-weighted acceleration RMS"),
    "tyre_load_rms_N": ("N", "tyre load variation RMS"),
    "tyre_load_relative_rms": ("1", "tyre load variation RMS / mean load"),
    "hss_speed_peak_rad_s": ("rad/s", "peak |omega_HSS|"),
    "hss_speed_overshoot_percent": ("%", "speed overshoot, peak over P95 of |omega_HSS|"),
    "iq_peak_A": ("A", "peak |i_q|"),
    "time_at_current_limit_s": ("s", "time with |i_q| >= 98 % of the peak current limit"),
    "current_limit_fraction": ("1", "share of samples at the current limit"),
}

NAN = float("nan")


def _finite(x) -> np.ndarray:
    """The finite samples of ``x`` (``x`` itself, not a copy, when all are: callers only read)."""
    a = np.asarray(x, dtype=float).reshape(-1)
    ok = np.isfinite(a)
    return a if ok.all() else a[ok]


def _both_finite(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a`` and ``b`` where both are finite (the arrays themselves when all are)."""
    ok = np.isfinite(a) & np.isfinite(b)
    return (a, b) if ok.all() else (a[ok], b[ok])


def rms_about_mean(x) -> float:
    """sqrt(mean((x - mean x)^2)) of the finite samples (NaN when there are none)."""
    a = _finite(x)
    if a.size == 0:
        return NAN
    return float(np.sqrt(np.mean((a - a.mean()) ** 2)))


def sprung_acceleration_rms(acceleration_m_s2) -> float:
    """Sprung-mass acceleration RMS about the mean [m/s^2]."""
    return rms_about_mean(acceleration_m_s2)


def suspension_deflection_rms_mm(deflection_m) -> float:
    """Suspension deflection variation: RMS about the mean of l_s - l_s0, in [mm]."""
    return 1000.0 * rms_about_mean(deflection_m)


def power_metrics(power_W, torque_Nm, speed_rad_s) -> dict[str, float]:
    """Motoring/generating/total mean and motoring peak of the PMSM power ``power_W`` [W].

    The mode of a sample follows the sign of the mechanical power ``torque_Nm*speed_rad_s``:
    motoring > 0, generating < 0 (so near standstill a generating sample can have P > 0: copper
    loss above the recovered power). Means over the motoring samples, the generating samples and
    all samples; the peak over the motoring samples; ``motoring_fraction`` their share (1)."""
    p = np.asarray(power_W, dtype=float).reshape(-1)
    mech = np.asarray(torque_Nm, dtype=float).reshape(-1) * np.asarray(
        speed_rad_s, dtype=float
    ).reshape(-1)
    p, mech = _both_finite(p, mech)
    motoring, generating = mech > 0, mech < 0
    return {
        "power_motoring_mean_W": float(p[motoring].mean()) if motoring.any() else NAN,
        "power_generating_mean_W": float(p[generating].mean()) if generating.any() else NAN,
        "power_total_mean_W": float(p.mean()) if p.size else NAN,
        "power_motoring_peak_W": float(p[motoring].max()) if motoring.any() else NAN,
        "motoring_fraction": float(motoring.mean()) if p.size else NAN,
    }


def airgap_power_metrics(torque_Nm, speed_rad_s) -> dict[str, float]:
    """:func:`power_metrics` of the mechanical (air-gap) power T_em*omega_HSS [W]: what the rig
    computes from its current transducers (T_em = K_e i_q) and encoder, the paper's reading of
    "PMSM power" (docs/table3-active-gap.md)."""
    torque = np.asarray(torque_Nm, dtype=float).reshape(-1)
    speed = np.asarray(speed_rad_s, dtype=float).reshape(-1)
    return power_metrics(torque * speed, torque, speed)


def airgap_power_in_window(
    time_s, torque_Nm, speed_rad_s, window_s: tuple[float, float]
) -> dict[str, float]:
    """:func:`airgap_power_metrics` over the samples with ``window_s[0] <= t <= window_s[1]``
    [s] (inclusive, as ``pals report``): the power figures as the paper reads "PMSM power"."""
    t = np.asarray(time_s, dtype=float).reshape(-1)
    m = (t >= window_s[0]) & (t <= window_s[1])
    torque = np.asarray(torque_Nm, dtype=float).reshape(-1)
    speed = np.asarray(speed_rad_s, dtype=float).reshape(-1)
    return airgap_power_metrics(torque[m], speed[m])


def uniform_samples(time_s, values) -> tuple[np.ndarray, float]:
    """Finite samples on a uniform grid at the median sample period: (values, fs [Hz]).

    Jittered timestamps (CAN logs) are linearly interpolated onto the grid; a record already
    uniform to 1e-6 of its period is returned as it is.
    """
    t = np.asarray(time_s, dtype=float).reshape(-1)
    v = np.asarray(values, dtype=float).reshape(-1)
    t, v = _both_finite(t, v)
    if t.size < 2:
        return v, NAN
    d = np.diff(t)
    positive = d > 0
    dt = float(np.median(d if positive.all() else d[positive])) if positive.any() else NAN
    if not math.isfinite(dt):
        return v, NAN
    d -= dt  # |d - dt| in place: d is not needed any more
    np.abs(d, out=d)
    if np.all(d <= 1e-6 * dt):
        return v, 1.0 / dt
    n_grid = math.floor((t[-1] - t[0]) / dt) + 1
    if n_grid > 100 * t.size + 1000:
        # One corrupt timestamp (a flipped digit: 1797000000.1 -> 179700000000000.1) made the
        # span ~1e14 s: the grid would need petabytes (found by bench/fuzz). Gaps of >99 % of
        # the record leave nothing to weight either.
        raise LogFormatError(
            f"sample times span {t[-1] - t[0]:.6g} s at a {dt:.3g} s period "
            f"for only {t.size} samples: a corrupt timestamp or a gap of over "
            f"99 % of the record"
        )
    # t[0] + dt * k, built in place (int -> float is exact here, so the same values)
    grid = np.arange(n_grid, dtype=np.float64)
    grid *= dt
    grid += t[0]
    return np.interp(grid, t, v), 1.0 / dt


def iso2631_wk_rms(time_s, acceleration_m_s2) -> float:
    """ISO 2631-1 W_k-weighted RMS acceleration [m/s^2]."""
    v, fs = uniform_samples(time_s, acceleration_m_s2)
    if v.size < 2 or not math.isfinite(fs):
        return NAN
    return wk_weighted_rms(v, fs)


def tyre_load_metrics(tyre_force_N) -> dict[str, float]:
    """Tyre load variation RMS [N] and relative to the mean load (1)."""
    f = _finite(tyre_force_N)
    if f.size == 0:
        return {"tyre_load_rms_N": NAN, "tyre_load_relative_rms": NAN}
    rms = rms_about_mean(f)
    mean = float(f.mean())
    return {"tyre_load_rms_N": rms, "tyre_load_relative_rms": rms / mean if mean > 0 else NAN}


def speed_metrics(speed_rad_s) -> dict[str, float]:
    """Peak |omega_HSS| [rad/s] and overshoot 100*(peak / P95 - 1) [%], P95 the 95th
    percentile of |omega_HSS| (a sinusoid gives 0.3 %; backlash spikes tens of percent)."""
    w = np.abs(_finite(speed_rad_s))
    if w.size == 0:
        return {"hss_speed_peak_rad_s": NAN, "hss_speed_overshoot_percent": NAN}
    peak = float(w.max())
    p95 = float(np.percentile(w, 95.0))
    return {
        "hss_speed_peak_rad_s": peak,
        "hss_speed_overshoot_percent": 100.0 * (peak / p95 - 1.0) if p95 > 0 else NAN,
    }


def sweep_local_overshoot_percent(
    time_s, speed_rad_s, sweep_duration_s: float, n_windows: int = 8
) -> float:
    """Mean over ``n_windows`` equal windows of the last 80 % of a sweep record (``time_s`` [s]
    from 0 to ``sweep_duration_s`` [s]) of the omega_HSS overshoot of :func:`speed_metrics`
    (peak over P95 of |omega_HSS|, in %); windows giving NaN are left out, NaN if all do.

    Per window the sweep's amplitude is nearly constant, so this measures the overshoots of the
    speed variation, not the amplitude growth the whole-record figure sees (docs/table3.md)."""
    t = np.asarray(time_s, dtype=float).reshape(-1)
    w = np.asarray(speed_rad_s, dtype=float).reshape(-1)
    edges = np.linspace(0.2 * sweep_duration_s, sweep_duration_s, n_windows + 1)
    values = [
        speed_metrics(w[(t >= a) & (t < b)])["hss_speed_overshoot_percent"]
        for a, b in zip(edges, edges[1:])
    ]
    values = [v for v in values if math.isfinite(v)]
    return float(np.mean(values)) if values else NAN


def current_metrics(
    time_s, iq_A, current_limit_A: float, fraction: float = CURRENT_LIMIT_FRACTION
) -> dict[str, float]:
    """Peak |i_q| [A]; time [s] and share of samples with |i_q| >= fraction * limit.

    Each sample stands for the interval to the next one (the last: the median interval);
    intervals longer than twice the median (gaps in the log) count as one median interval.
    """
    t = np.asarray(time_s, dtype=float).reshape(-1)
    i = np.asarray(iq_A, dtype=float).reshape(-1)
    t, i = _both_finite(t, i)
    i = np.abs(i)
    if i.size == 0:
        return {"iq_peak_A": NAN, "time_at_current_limit_s": NAN, "current_limit_fraction": NAN}
    at = i >= fraction * current_limit_A
    k = np.flatnonzero(at)  # the samples at the limit (few): their intervals only
    if t.size > 1:
        d = np.diff(t)
        med = float(np.median(d))
        dt = d[np.minimum(k, d.size - 1)]
        dt = np.where(dt > 2.0 * med, med, dt)
        dt[k == d.size] = med  # the last sample
    else:
        dt = np.zeros(k.size)
    return {
        "iq_peak_A": float(i.max()),
        "time_at_current_limit_s": float(dt.sum()),
        "current_limit_fraction": float(at.mean()),
    }


# --------------------------------------------------------------------------------------
# Windows and whole logs
# --------------------------------------------------------------------------------------


def parse_window(text: str | None) -> tuple[float, float | None] | None:
    """``"T0:T1"`` (either side may be empty) -> (t0, t1 or None) [s]; ConfigError if malformed."""
    if text is None or text == "":
        return None
    start, sep, end = text.partition(":")
    if not sep:
        raise ConfigError(f"--window expects T0:T1 in seconds, got {text!r}")
    try:
        t0 = float(start) if start.strip() else 0.0
        t1 = float(end) if end.strip() else None
    except ValueError:
        raise ConfigError(f"--window expects T0:T1 in seconds, got {text!r}") from None
    if not math.isfinite(t0) or t0 < 0 or (t1 is not None and (not math.isfinite(t1) or t1 <= t0)):
        raise ConfigError(f"--window {text!r}: need 0 <= T0 < T1")
    return t0, t1


def log_end_s(topics: Mapping[str, pd.DataFrame]) -> float:
    return max((float(df[TIME].iloc[-1]) for df in topics.values() if len(df)), default=0.0)


def select_window(
    topics: Mapping[str, pd.DataFrame],
    window: tuple[float, float | None] | None,
    *,
    end_s: float | None = None,
) -> tuple[dict[str, pd.DataFrame], tuple[float, float]]:
    """Rows with t0 <= time_s <= t1 of every topic, and the window clipped to the log [s]
    (its end ``end_s``, default that of ``topics``)."""
    end = log_end_s(topics) if end_s is None else end_s
    t0, t1 = (0.0, None) if window is None else window
    t1 = end if t1 is None else min(t1, end)
    out = {}
    for name, df in topics.items():
        tt = df[TIME].to_numpy()
        mask = (tt >= t0) & (tt <= t1)
        out[name] = df.loc[mask].reset_index(drop=True) if not mask.all() else df
    return out, (float(t0), float(max(t1, t0)))


def _col(topics: Mapping[str, pd.DataFrame], signal: str) -> pd.DataFrame | None:
    df = topics.get(schema.topic_of(signal))
    if df is None or signal not in df.columns or len(df) == 0:
        return None
    return df


def compute_metrics(
    topics: Mapping[str, pd.DataFrame],
    *,
    current_limit_A: float,
    window: tuple[float, float | None] | None = None,
    end_s: float | None = None,
) -> tuple[dict[str, float], tuple[float, float]]:
    """Every metric of :data:`METRICS` for one log's topics, and the window used [s]
    (``end_s``: the log's end when ``topics`` hold only some of its signals)."""
    win, window_s = select_window(topics, window, end_s=end_s)
    m: dict[str, float] = {k: NAN for k in METRICS}
    body = _col(win, "sprung_acceleration_m_s2")
    if body is not None:
        m["sprung_acceleration_rms_m_s2"] = sprung_acceleration_rms(
            body["sprung_acceleration_m_s2"]
        )
        m["iso2631_wk_rms_m_s2"] = iso2631_wk_rms(body[TIME], body["sprung_acceleration_m_s2"])
    susp = _col(win, "suspension_deflection_m")
    if susp is not None:
        m["suspension_deflection_rms_mm"] = suspension_deflection_rms_mm(
            susp["suspension_deflection_m"]
        )
    drive = _col(win, "pmsm_power_W")
    if drive is not None and {"electromagnetic_torque_Nm", "hss_speed_rad_s"} <= set(drive.columns):
        m.update(
            power_metrics(
                drive["pmsm_power_W"], drive["electromagnetic_torque_Nm"], drive["hss_speed_rad_s"]
            )
        )
    wheel = _col(win, "tyre_force_N")
    if wheel is not None:
        m.update(tyre_load_metrics(wheel["tyre_force_N"]))
    speed = _col(win, "hss_speed_rad_s")
    if speed is not None:
        m.update(speed_metrics(speed["hss_speed_rad_s"]))
    iq = _col(win, "iq_A")
    if iq is not None:
        m.update(current_metrics(iq[TIME], iq["iq_A"], current_limit_A))
    return m, window_s


def reduction_percent(
    metrics: Mapping[str, float], baseline: Mapping[str, float]
) -> dict[str, float]:
    """100*(baseline - value)/|baseline| per metric; NaN where undefined.

    Undefined: either value NaN, a zero baseline, or value and baseline of opposite sign (a
    "reduction" of a mean power from -0.01 W to +9 W says nothing).
    """
    out = {}
    for k in METRICS:
        v, b = metrics.get(k, NAN), baseline.get(k, NAN)
        ok = (
            v is not None
            and b is not None
            and math.isfinite(v)
            and math.isfinite(b)
            and b != 0
            and (v == 0 or (v > 0) == (b > 0))
        )
        out[k] = 100.0 * (b - v) / abs(b) if ok else NAN
    return out
