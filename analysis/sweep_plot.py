"""Figures of a sweep: each metric against each varied parameter, one line per scheme.

For a grid parameter the line is the metric's mean over everything else that varies (other grid
parameters, Monte-Carlo draws), with a shaded band from its minimum to its maximum, so e.g. "RMS
acceleration against alpha" still shows how much epsilon or the mass spread moves it. A random
(``~`` / ``LO~HI``) parameter has no grid: its cases are drawn as points. With several roads,
each road has its own line style. Failed cases are left out (their count is in the title).

matplotlib through its object API (``Figure`` + Agg canvas): no pyplot state, no display needed.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from pathlib import Path
from typing import Iterable

from analysis.errors import ConfigError
from analysis.parameters import Parameters
from analysis.sweep_store import BOOKKEEPING, ResultStore

log = logging.getLogger(__name__)

#: Columns that describe a case rather than measure it.
CASE_COLUMNS = ("case_key", "scheme", "road", "duration_s", "seed", "sample")
#: Run statistics the default runner adds to each row (not plotted as metrics).
RUN_COLUMNS = ("sim_wall_s", "build_s")
SCHEME_COLORS = {"passive": "0.35", "torque": "tab:blue", "position": "tab:red"}
ROAD_STYLES = ("-", "--", ":", "-.")

_UNIT_SUFFIXES = [
    ("_m_s2", "m/s²"),
    ("_m_s", "m/s"),
    ("_rad_s2", "rad/s²"),
    ("_rad_s", "rad/s"),
    ("_N_per_m", "N/m"),
    ("_Ns_per_m", "N·s/m"),
    ("_Nm_per_rad", "N·m/rad"),
    ("_Nms_per_rad", "N·m·s/rad"),
    ("_kgm2", "kg·m²"),
    ("_percent", "%"),
    ("_rad", "rad"),
    ("_mm", "mm"),
    ("_kg", "kg"),
    ("_Nm", "N·m"),
    ("_W", "W"),
    ("_A", "A"),
    ("_V", "V"),
    ("_N", "N"),
    ("_s", "s"),
    ("_m", "m"),
    ("_hz", "Hz"),
    ("_Hz", "Hz"),
]


def unit_label(name: str) -> str:
    """``sprung_acceleration_rms_m_s2`` -> ``sprung acceleration rms [m/s²]`` (unit from the
    suffix)."""
    for suffix, unit in _UNIT_SUFFIXES:
        if name.endswith(suffix):
            return f"{name[: -len(suffix)].replace('_', ' ')} [{unit}]"
    return name.replace("_", " ")


def _param_label(name: str) -> str:
    meta = {f.name: f.metadata for f in dataclasses.fields(Parameters)}
    if name in meta:
        desc = meta[name]["description"].split(",")[0]
        return f"{desc} ({name}) [{meta[name]['unit']}]"
    return unit_label(name)


def metric_columns(df, varied: Iterable[str]) -> list[str]:
    """Numeric columns that are measurements (not case description, bookkeeping or parameters)."""
    import pandas as pd

    skip = set(CASE_COLUMNS) | set(RUN_COLUMNS) | set(BOOKKEEPING) | set(varied)
    skip |= set(Parameters().as_dict())
    out = []
    for c in df.columns:
        if c in skip or c.startswith("speed_m_s") or c.startswith("height_m"):
            continue
        col = pd.to_numeric(df[c], errors="coerce") if df[c].dtype == object else df[c]
        if (
            pd.api.types.is_numeric_dtype(col)
            and not pd.api.types.is_bool_dtype(col)
            and col.notna().any()
        ):
            out.append(c)
    return out


def plot_sweep(
    directory, fig_dir=None, metrics: Iterable[str] | None = None, dpi: int = 110
) -> list[Path]:
    """Write ``<metric>__vs__<parameter>.png`` for every metric and varied parameter.

    Returns the written paths. :class:`ConfigError` if ``directory`` is not a sweep or has no
    successful case.
    """
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    store = ResultStore(directory)
    manifest = store.manifest()
    if manifest is None:
        raise ConfigError(f"{directory}: not a sweep directory (no sweep.json)")
    df_all = store.dataframe()
    if df_all.empty:
        raise ConfigError(f"{directory}: no finished case yet")
    df = df_all[df_all["status"] == "ok"]
    n_failed = int((df_all["status"] != "ok").sum())
    if df.empty:
        raise ConfigError(
            f"{directory}: every case failed ({n_failed}); see the error column of results.parquet"
        )
    vary = manifest["spec"].get("vary", [])
    varied = [v["name"] for v in vary]
    random_design = bool(manifest["spec"].get("samples")) and all(v["kind"] == "grid" for v in vary)
    random = {v["name"] for v in vary if v["kind"] != "grid" or random_design}
    names = metric_columns(df, varied)
    if metrics:
        unknown = [m for m in metrics if m not in names]
        if unknown:
            raise ConfigError(f"unknown metric {unknown[0]!r} (have: {', '.join(names)})")
        names = list(metrics)
    if not names:
        raise ConfigError(f"{directory}: the results hold no numeric metric")
    xs = varied or ["scheme"]
    out = Path(fig_dir) if fig_dir else Path(directory) / "figures"
    out.mkdir(parents=True, exist_ok=True)
    schemes = list(dict.fromkeys(df["scheme"]))
    road_col = "road"
    if any(v["target"] == "road" for v in vary):
        # a varied road option (speed) makes every road text distinct: group by the road without it
        names_varied = {v["name"] for v in vary if v["target"] == "road"}
        df = df.assign(
            _road=df["road"].map(
                lambda r: ":".join(p for p in r.split(":") if p.split("=")[0] not in names_varied)
            )
        )
        road_col = "_road"
    roads = list(dict.fromkeys(df[road_col]))
    paths = []
    for metric in names:
        y_all = df[metric].astype(float)
        for x in xs:
            fig = Figure(figsize=(7.0, 4.4), layout="constrained")
            FigureCanvasAgg(fig)
            ax = fig.add_subplot()
            others = [v for v in varied if v != x]
            if x == "scheme":
                means = df.groupby("scheme", sort=False)[metric].mean()
                ax.bar(
                    range(len(means)),
                    means.values,
                    color=[SCHEME_COLORS.get(s, "tab:green") for s in means.index],
                )
                ax.set_xticks(range(len(means)), list(means.index))
                ax.set_xlabel("scheme")
            else:
                for si, scheme in enumerate(schemes):
                    for ri, road in enumerate(roads):
                        sub = df[(df["scheme"] == scheme) & (df[road_col] == road)]
                        if sub.empty:
                            continue
                        label = scheme if len(roads) == 1 else f"{scheme}, {road}"
                        color = SCHEME_COLORS.get(scheme, f"C{si + 3}")
                        style = ROAD_STYLES[ri % len(ROAD_STYLES)]
                        if x in random:
                            ax.plot(
                                sub[x],
                                sub[metric].astype(float),
                                ls="none",
                                marker="o",
                                ms=4,
                                alpha=0.7,
                                color=color,
                                mfc=color if ri == 0 else "none",
                                label=label,
                            )
                            continue
                        g = sub.groupby(x)[metric].agg(["mean", "min", "max"]).sort_index()
                        ax.plot(
                            g.index, g["mean"], ls=style, marker="o", ms=4, color=color, label=label
                        )
                        if (g["max"] > g["min"]).any():
                            ax.fill_between(
                                g.index, g["min"], g["max"], color=color, alpha=0.15, lw=0
                            )
                ax.set_xlabel(_param_label(x))
                ax.legend(fontsize="small")
            ax.set_ylabel(unit_label(metric))
            ax.grid(True, alpha=0.3)
            note = []
            if others and x not in random:
                note.append(f"mean over {', '.join(others)}; band min–max")
            if n_failed:
                note.append(f"{n_failed} failed case{'s' if n_failed > 1 else ''} omitted")
            title = f"{unit_label(metric).split(' [')[0]} vs {x}"
            ax.set_title(title + (f"\n({'; '.join(note)})" if note else ""), fontsize="medium")
            if not np.isfinite(y_all).any():
                log.warning("%s has no finite value", metric)
            path = out / f"{_safe(metric)}__vs__{_safe(x)}.png"
            fig.savefig(path, dpi=dpi)
            paths.append(path)
    return paths


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)
