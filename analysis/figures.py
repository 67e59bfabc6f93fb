"""PNG figures of ``pals report --figures DIR``, after the paper's Figs. 13-17 (matplotlib, Agg).

* ``time_series.png`` (Figs. 14, 16, 17): sprung-mass acceleration, suspension deflection
  increment, omega_HSS and i_q over time, every log overlaid.
* ``operating_points.png`` (Fig. 15): T_em against omega_HSS per log, with the rated torque
  K_e*I_rated = 2.866 N*m and the peak torque K_e*I_peak = 0.51*7.5 N*m as bounds; the motoring
  quadrants (T_em*omega_HSS > 0) shaded.
* ``inner_loop.png`` (Fig. 13), when a log has i_q*: i_q and its reference over time.

All plots use the report's window; times are seconds from each log's first sample.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from analysis import schema
from analysis.metrics import select_window
from analysis.report import LogReport
from analysis.schema import TIME

#: Points per line above which a trace is thinned by a stride (keeps PNG rendering fast; a
#: 1 h, 1 kHz log would otherwise draw 3.6 M points per line).
MAX_POINTS = 20000


def _mpl():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _series(report: LogReport, signal: str, scale: float = 1.0):
    loaded = report.loaded
    if loaded is None:
        return None
    df = loaded.topics.get(schema.topic_of(signal))
    if df is None or signal not in df.columns:
        return None
    win, _ = select_window({"x": df}, (report.window_s[0], report.window_s[1]))
    d = win["x"]
    if len(d) == 0:
        return None
    t, v = d[TIME].to_numpy(), d[signal].to_numpy() * scale
    step = max(1, len(t) // MAX_POINTS)
    return t[::step], v[::step]


def time_series_figure(reports: Sequence[LogReport], path: str) -> str | None:
    """Fig. 14-style 2x2 time series; None when no log has any of the four signals."""
    panels = [
        ("sprung_acceleration_m_s2", 1.0, "sprung-mass acceleration [m/s²]"),
        ("suspension_deflection_m", 1000.0, "suspension deflection increment [mm]"),
        ("hss_speed_rad_s", 1.0, "motor speed ω_HSS [rad/s]"),
        ("iq_A", 1.0, "q-axis current i_q [A]"),
    ]
    data = [[_series(r, s, k) for r in reports] for s, k, _ in panels]
    if not any(x is not None for row in data for x in row):
        return None
    plt = _mpl()
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), sharex=True)
    for ax, (sig, _k, ylabel), row in zip(axes.flat, panels, data):
        for r, xy in zip(reports, row):
            if xy is not None:
                ax.plot(xy[0], xy[1], lw=1.0, label=r.label)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        if not any(xy is not None for xy in row):
            ax.text(
                0.5,
                0.5,
                f"{sig} not in the logs",
                ha="center",
                va="center",
                transform=ax.transAxes,
                color="0.5",
            )
    for ax in axes[1]:
        ax.set_xlabel("time from first sample [s]")
    handles, labels = [], []
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="upper center", ncol=min(len(labels), 4), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def operating_points_figure(
    reports: Sequence[LogReport], path: str, *, rated_torque_Nm: float, peak_torque_Nm: float
) -> str | None:
    """Fig. 15-style T_em vs omega_HSS scatter with rated/peak torque bounds."""
    pts = []
    for r in reports:
        w = _series(r, "hss_speed_rad_s")
        tq = _series(r, "electromagnetic_torque_Nm")
        if w is None or tq is None or len(w[0]) != len(tq[0]):
            pts.append(None)
            continue
        pts.append((w[1], tq[1]))
    if not any(p is not None for p in pts):
        return None
    plt = _mpl()
    fig, ax = plt.subplots(figsize=(8, 6))
    wmax = max(np.nanmax(np.abs(p[0])) for p in pts if p is not None)
    wmax = 1.1 * wmax if np.isfinite(wmax) and wmax > 0 else 1.0
    tmax = 1.15 * peak_torque_Nm
    ax.fill_between([0, wmax], 0, tmax, color="tab:red", alpha=0.06, lw=0)
    ax.fill_between([-wmax, 0], -tmax, 0, color="tab:red", alpha=0.06, lw=0)
    ax.text(0.98 * wmax, 0.97 * tmax, "motoring", ha="right", va="top", color="tab:red", alpha=0.7)
    ax.text(
        -0.98 * wmax, -0.97 * tmax, "motoring", ha="left", va="bottom", color="tab:red", alpha=0.7
    )
    ax.text(
        -0.98 * wmax, 0.97 * tmax, "generating", ha="left", va="top", color="tab:green", alpha=0.8
    )
    ax.text(
        0.98 * wmax,
        -0.97 * tmax,
        "generating",
        ha="right",
        va="bottom",
        color="tab:green",
        alpha=0.8,
    )
    for r, p in zip(reports, pts):
        if p is not None:
            ax.plot(p[0], p[1], ".", ms=2.5, alpha=0.6, label=r.label)
    for sign in (1, -1):
        ax.axhline(
            sign * rated_torque_Nm,
            color="k",
            ls="--",
            lw=1.2,
            label=f"rated torque ±{rated_torque_Nm:.3f} N·m" if sign > 0 else None,
        )
        ax.axhline(
            sign * peak_torque_Nm,
            color="k",
            ls="-",
            lw=1.2,
            label=f"peak torque ±{peak_torque_Nm:.3f} N·m" if sign > 0 else None,
        )
    ax.axhline(0, color="0.6", lw=0.6)
    ax.axvline(0, color="0.6", lw=0.6)
    ax.set_xlim(-wmax, wmax)
    ax.set_ylim(-tmax, tmax)
    ax.set_xlabel("motor speed ω_HSS [rad/s]")
    ax.set_ylabel("electromagnetic torque T_em [N·m]")
    ax.set_title("Actuator operating points")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.06), ncol=2, frameon=False, markerscale=4)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def inner_loop_figure(reports: Sequence[LogReport], path: str) -> str | None:
    """Fig. 13-style i_q and i_q* tracking; None when no log has i_q*."""
    pairs = [(r, _series(r, "iq_A"), _series(r, "iq_ref_A")) for r in reports]
    pairs = [p for p in pairs if p[1] is not None and p[2] is not None]
    if not pairs:
        return None
    plt = _mpl()
    fig, axes = plt.subplots(
        len(pairs), 1, figsize=(10, 3.2 * len(pairs)), squeeze=False, sharex=True
    )
    for ax, (r, iq, ref) in zip(axes[:, 0], pairs):
        ax.plot(ref[0], ref[1], lw=1.2, color="k", ls="--", label="reference i_q*")
        ax.plot(iq[0], iq[1], lw=1.0, color="tab:blue", label="actual i_q")
        ax.set_ylabel("q-axis current [A]")
        ax.set_title(r.label, fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
    axes[-1, 0].set_xlabel("time from first sample [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_figures(
    reports: Sequence[LogReport], directory: str, *, rated_torque_Nm: float, peak_torque_Nm: float
) -> list[str]:
    """Write every figure that the logs have data for into ``directory``; their paths."""
    os.makedirs(directory, exist_ok=True)
    out = [
        time_series_figure(reports, os.path.join(directory, "time_series.png")),
        operating_points_figure(
            reports,
            os.path.join(directory, "operating_points.png"),
            rated_torque_Nm=rated_torque_Nm,
            peak_torque_Nm=peak_torque_Nm,
        ),
        inner_loop_figure(reports, os.path.join(directory, "inner_loop.png")),
    ]
    return [p for p in out if p is not None]
