"""Residual diagnostics of a replayed log, in the manner of MATLAB's ``resid``.

For every measured signal y and its prediction y_hat (same uniform grid): ``normalised_rms``
(RMS(y - y_hat) / RMS(y about its mean); ``pals residual``'s error is its mean over the
signals), ``spectrum`` (Welch PSD of the residual and its peak frequency), ``whiteness``
(autocorrelation for lags 1..K against the 99 % bounds +-2.576/sqrt(N) of white noise),
``cross_correlation`` of the residual with each input and model state (same bounds), and
``effective_samples`` (what a coloured residual is worth in independent samples). Numbers come
from :func:`diagnose`; :func:`write_figures` draws them (matplotlib, Agg).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from analysis.schema import unit_of

log = logging.getLogger(__name__)

#: Two-sided 99 % quantile of the standard normal: the whiteness/independence bound is Z99/sqrt(N).
Z99 = 2.5758293035489004
DEFAULT_MAX_LAG_S = 0.5


def rms(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def rms_about_mean(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean((x - x.mean()) ** 2))) if x.size else float("nan")


def normalised_rms(measured, predicted) -> float:
    """RMS(measured - predicted) / RMS(measured about its mean) [1] (NaN samples skipped)."""
    m, p = np.asarray(measured, float), np.asarray(predicted, float)
    ok = np.isfinite(m) & np.isfinite(p)
    if not ok.any():
        return float("nan")
    scale = rms_about_mean(m[ok])
    if not scale > 0:
        return float("nan")
    return rms(m[ok] - p[ok]) / scale


def autocorrelation(x, max_lag: int) -> np.ndarray:
    """r(k) = sum x_t x_{t+k} / sum x_t^2 for k = 0..max_lag (mean removed; FFT)."""
    x = np.asarray(x, float)
    x = x - x.mean()
    n = x.size
    nfft = 1 << int(math.ceil(math.log2(2 * n)))
    f = np.fft.rfft(x, nfft)
    ac = np.fft.irfft(f * np.conj(f), nfft)[: max_lag + 1]
    return ac / ac[0] if ac[0] > 0 else np.zeros(max_lag + 1)


def cross_correlation(x, u, max_lag: int) -> np.ndarray:
    """r_xu(k) = sum x_{t+k} u_t / sqrt(sum x^2 sum u^2), k = -max_lag..max_lag (means removed)."""
    x = np.asarray(x, float) - np.mean(x)
    u = np.asarray(u, float) - np.mean(u)
    n = x.size
    nfft = 1 << int(math.ceil(math.log2(2 * n)))
    c = np.fft.irfft(np.fft.rfft(x, nfft) * np.conj(np.fft.rfft(u, nfft)), nfft)
    den = math.sqrt(float(np.sum(x * x) * np.sum(u * u)))
    lags = np.concatenate([c[nfft - max_lag :], c[: max_lag + 1]])
    return lags / den if den > 0 else np.zeros(2 * max_lag + 1)


def spectrum(x, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD of ``x``: (frequency [Hz], PSD [unit^2/Hz])."""
    from scipy.signal import welch

    x = np.asarray(x, float)
    nper = int(min(x.size, max(16, 2 ** int(math.log2(max(x.size // 4, 16))))))
    return welch(x - x.mean(), fs=1.0 / dt_s, nperseg=nper)


def effective_samples(x, max_lag: int | None = None) -> float:
    """N / (1 + 2 sum r(k)) over the initial positive autocorrelation (Bartlett): how many
    independent samples a correlated residual is worth (for the tests and priors of
    ``drake_systems.identify``)."""
    x = np.asarray(x, float)
    n = x.size
    if n < 4:
        return float(n)
    r = autocorrelation(x, min(max_lag or n // 4, n - 1))
    s = 0.0
    for v in r[1:]:
        if v <= 0:
            break
        s += v
    return float(max(2.0, n / (1.0 + 2.0 * s)))


@dataclass
class SignalDiagnostics:
    """Numbers for one signal (see the module docstring)."""

    name: str
    normalised_rms: float
    residual_rms: float
    measured_rms: float
    residual_mean: float
    peak_frequency_hz: float
    whiteness_fraction_outside: float  #: fraction of lags 1..K with |r(k)| > 99 % bound
    whiteness_max: float
    bound_99: float
    cross: dict[str, dict[str, float]] = field(default_factory=dict)
    #: arrays for the figures (not in the JSON)
    arrays: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def as_dict(self) -> dict:
        return {
            "normalised_rms": self.normalised_rms,
            "residual_rms": self.residual_rms,
            "measured_rms": self.measured_rms,
            "residual_mean": self.residual_mean,
            "peak_frequency_hz": self.peak_frequency_hz,
            "whiteness": {
                "fraction_outside_99": self.whiteness_fraction_outside,
                "max_abs_autocorrelation": self.whiteness_max,
                "bound_99": self.bound_99,
            },
            "cross_correlation": self.cross,
        }


def diagnose(
    time_s: np.ndarray,
    measured: Mapping[str, np.ndarray],
    predicted: Mapping[str, np.ndarray],
    regressors: Mapping[str, np.ndarray] | None = None,
    max_lag_s: float = DEFAULT_MAX_LAG_S,
) -> dict[str, SignalDiagnostics]:
    """Diagnostics per measured signal; ``regressors``: inputs and model states (name -> array)."""
    t = np.asarray(time_s, float)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    out: dict[str, SignalDiagnostics] = {}
    for name, y in measured.items():
        y = np.asarray(y, float)
        yh = np.asarray(predicted[name], float)
        ok = np.isfinite(y) & np.isfinite(yh)
        r = (y - yh)[ok]
        n = r.size
        if n < 8:
            continue
        k = int(max(1, min(n // 4, round(max_lag_s / dt))))
        bound = Z99 / math.sqrt(n)
        ac = autocorrelation(r, k)
        f, psd = spectrum(r, dt)
        cross = {}
        cc_arrays = {}
        for rname, u in (regressors or {}).items():
            u = np.asarray(u, float)[ok]
            if not np.isfinite(u).all() or np.ptp(u) == 0:
                continue
            cc = cross_correlation(r, u, k)
            i = int(np.argmax(np.abs(cc)))
            cross[rname] = {
                "peak": float(cc[i]),
                "lag_s": float((i - k) * dt),
                "outside_99": bool(abs(cc[i]) > bound),
            }
            cc_arrays[rname] = cc
        out[name] = SignalDiagnostics(
            name=name,
            normalised_rms=normalised_rms(y, yh),
            residual_rms=rms(r),
            measured_rms=rms_about_mean(y[ok]),
            residual_mean=float(r.mean()),
            peak_frequency_hz=float(f[int(np.argmax(psd))]) if psd.size else float("nan"),
            whiteness_fraction_outside=float(np.mean(np.abs(ac[1:]) > bound)),
            whiteness_max=float(np.max(np.abs(ac[1:]))),
            bound_99=bound,
            cross=cross,
            arrays={
                "time_s": t[ok],
                "measured": y[ok],
                "predicted": yh[ok],
                "residual": r,
                "frequency_hz": f,
                "psd": psd,
                "lags_s": np.arange(k + 1) * dt,
                "autocorrelation": ac,
                "cross_lags_s": np.arange(-k, k + 1) * dt,
                **{f"cross:{n_}": v for n_, v in cc_arrays.items()},
            },
        )
    return out


def mean_error(errors: Mapping[str, float]) -> float:
    vals = [v for v in errors.values() if np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def write_figures(
    directory: str | os.PathLike,
    before: Mapping[str, SignalDiagnostics],
    after: Mapping[str, SignalDiagnostics] | None = None,
    title: str = "",
) -> list[str]:
    """One PNG per signal (time overlay, residual PSD, autocorrelation with 99 % bounds,
    cross-correlations with the inputs/states); ``after``: the model with the findings added."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(directory, exist_ok=True)
    paths = []
    for name, d in before.items():
        a = (after or {}).get(name)
        fig, ax = plt.subplots(2, 2, figsize=(12, 7))
        arr = d.arrays
        ax[0, 0].plot(arr["time_s"], arr["measured"], "k", lw=0.8, label="measured")
        ax[0, 0].plot(
            arr["time_s"],
            arr["predicted"],
            "C0",
            lw=0.8,
            label=f"declared ({d.normalised_rms:.3f})",
        )
        if a is not None:
            ax[0, 0].plot(
                a.arrays["time_s"],
                a.arrays["predicted"],
                "C3",
                lw=0.8,
                label=f"with findings ({a.normalised_rms:.3f})",
            )
        try:
            unit = unit_of(name)
        except KeyError:
            unit = "1"
        ax[0, 0].set_xlabel("time [s]")
        ax[0, 0].set_ylabel(f"{name} [{unit}]")
        ax[0, 0].set_title(name)
        ax[0, 0].legend(fontsize=8)
        ax[0, 1].semilogy(arr["frequency_hz"], arr["psd"] + 1e-30, "C0", label="declared")
        if a is not None:
            ax[0, 1].semilogy(
                a.arrays["frequency_hz"], a.arrays["psd"] + 1e-30, "C3", label="with findings"
            )
        ax[0, 1].set_xlabel("frequency [Hz]")
        ax[0, 1].set_ylabel(f"residual PSD [({unit})^2/Hz]")
        ax[0, 1].set_title("residual PSD")
        ax[0, 1].legend(fontsize=8)
        for diag, colour, label in ((d, "C0", "declared"), (a, "C3", "with findings")):
            if diag is None:
                continue
            ax[1, 0].plot(
                diag.arrays["lags_s"][1:],
                diag.arrays["autocorrelation"][1:],
                colour,
                lw=0.8,
                label=label,
            )
        ax[1, 0].axhline(d.bound_99, color="k", ls="--", lw=0.6)
        ax[1, 0].axhline(-d.bound_99, color="k", ls="--", lw=0.6, label="99 % bounds")
        ax[1, 0].set_xlabel("lag [s]")
        ax[1, 0].set_ylabel("autocorrelation [1]")
        ax[1, 0].set_title("residual autocorrelation (whiteness)")
        ax[1, 0].legend(fontsize=8)
        src = a if a is not None else d
        for key, v in src.arrays.items():
            if key.startswith("cross:"):
                ax[1, 1].plot(src.arrays["cross_lags_s"], v, lw=0.8, label=key[6:])
        ax[1, 1].axhline(src.bound_99, color="k", ls="--", lw=0.6)
        ax[1, 1].axhline(-src.bound_99, color="k", ls="--", lw=0.6)
        ax[1, 1].set_xlabel("lag [s]")
        ax[1, 1].set_ylabel("normalised cross-correlation [1]")
        ax[1, 1].set_title(
            "residual cross-correlation" + (" (with findings)" if a is not None else "")
        )
        ax[1, 1].legend(fontsize=7)
        if title:
            fig.suptitle(title)
        fig.tight_layout()
        path = os.path.join(os.fspath(directory), f"residual_{name}.png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths


def write_candidate_figure(
    directory: str | os.PathLike, rows: list[dict], min_score: float, min_rms_reduction: float = 0.0
) -> str:
    """Bar chart of every candidate's score per greedy round (accepted ones marked): the held-out
    score of the judged candidates, the screening score of the others."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(directory, exist_ok=True)
    rounds = sorted({r["round"] for r in rows}) or [1]
    n_max = max(sum(r["round"] == rnd for r in rows) for rnd in rounds) if rows else 1
    # constrained layout: the long effect names and the titles stay inside the figure
    fig, axes = plt.subplots(
        1,
        len(rounds),
        figsize=(7.5 * len(rounds), 0.28 * max(n_max, 8) + 2.0),
        squeeze=False,
        layout="constrained",
    )
    for ax, rnd in zip(axes[0], rounds):
        sel = [r for r in rows if r["round"] == rnd]
        y = np.arange(len(sel))
        scores = [max(r["score"], -0.5) for r in sel]
        colours = ["C3" if r["accepted"] else "C0" for r in sel]
        ax.barh(y, scores, color=colours)
        ax.set_yticks(
            y,
            [f"{r['effect']} (dRMS {r.get('rms_reduction', float('nan')):.3f})" for r in sel],
            fontsize=7,
        )
        ax.axvline(min_score, color="k", ls="--", lw=0.7)
        ax.set_xlabel("score (relative reduction of squared error;\nheld-out for the judged)")
        ax.set_title(f"round {rnd}")
        ax.invert_yaxis()
    fig.suptitle(
        "Candidate effects: held-out score per greedy round (red: accepted, which also needs\n"
        f"score >= {min_score:g}, dRMS >= {min_rms_reduction:g}, dBIC < 0, the F-test, a value "
        "outside its nominal band and both folds agreeing on it; scores below -0.5 drawn at -0.5)",
        fontsize=9,
    )
    path = os.path.join(os.fspath(directory), "residual_candidates.png")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
