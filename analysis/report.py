"""Library side of ``pals report``: loaded logs -> metrics per log, reductions, JSON, Markdown.

:func:`build_report` takes the logs as loaded (``analysis.log_tables.LoadedLog``, or the
``LoadFailure`` line of one that could not be: ``can_bridge.logfiles.load_or_failure`` gives
either), computes :func:`analysis.metrics.compute_metrics` over the window of each, and, with
a baseline, the percentage reduction of each metric. A log that cannot be used becomes one
line in ``Report.problems``; the caller decides the exit status (non-zero only when no log is
usable).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from typing import Any, Sequence

from analysis.errors import LogFormatError, PalsError
from analysis.log_tables import LoadedLog, LoadFailure
from analysis.metrics import METRICS, compute_metrics, log_end_s, reduction_percent

log = logging.getLogger(__name__)

#: The CAN frame counts the JSON ``frames`` object carries (README, ``pals report --json``).
FRAME_KEYS = ("decoded", "unknown_id", "bad_length")


@dataclass
class LogReport:
    """Metrics of one log over ``window_s`` = [t0, t1] s from its first sample."""

    path: str
    source: str
    window_s: tuple[float, float]
    metrics: dict[str, float]
    label: str
    reduction_percent: dict[str, float] | None = None
    frames: dict[str, int] | None = None
    warnings: list[str] = field(default_factory=list)
    loaded: LoadedLog | None = field(default=None, repr=False)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "path": self.path,
            "source": self.source,
            "window_s": [_clean(self.window_s[0]), _clean(self.window_s[1])],
            "metrics": {k: _clean(v) for k, v in self.metrics.items()},
        }
        if self.reduction_percent is not None:
            out["reduction_percent"] = {k: _clean(v) for k, v in self.reduction_percent.items()}
        if self.frames is not None:
            out["frames"] = {k: int(self.frames.get(k, 0)) for k in FRAME_KEYS}
        return out


@dataclass
class Report:
    logs: list[LogReport]
    baseline: LogReport | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def warnings(self) -> list[str]:
        items = list(self.baseline.warnings) if self.baseline else []
        for r in self.logs:
            items += r.warnings
        return items

    def to_json(self) -> dict[str, Any]:
        """``{"logs": [...]}`` exactly as the README states it (NaN -> null)."""
        return {"logs": [r.to_json() for r in self.logs]}

    def to_markdown(self) -> str:
        return to_markdown(self)


def _clean(x: Any) -> Any:
    """JSON-safe number: NaN/inf -> None; numpy scalars -> Python floats."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def label_of(loaded: LoadedLog) -> str:
    """Legend label: the file's stem, with scheme/road from a simulate log's metadata."""
    stem = os.path.splitext(os.path.basename(loaded.path))[0]
    rec = loaded.metadata.get("pals", {})
    bits = [rec[k] for k in ("scheme", "road") if rec.get(k)]
    return f"{stem} ({', '.join(bits)})" if bits else stem


def measure_log(loaded: LoadedLog, window: tuple[float, float | None] | None = None) -> LogReport:
    """The metrics of one loaded log over ``window`` [s from its first sample] (None: whole).

    Raises PalsError when the window starts at or after the log's end, LogFormatError (naming
    the file) when the window holds too few samples for the metrics.
    """
    path = loaded.path
    limit = loaded.parameters.current_limit_peak_A
    end = log_end_s(loaded.topics) if loaded.end_s is None else loaded.end_s
    if window is not None and window[0] >= end:
        raise PalsError(
            f"{path}: window starts at {window[0]:g} s, at or after the log's end ({end:g} s)"
        )
    try:
        values, window_s = compute_metrics(
            loaded.topics, current_limit_A=limit, window=window, end_s=loaded.end_s
        )
    except LogFormatError as exc:  # the metrics cannot know which file the samples came from
        raise LogFormatError(f"{path}: {exc}") from None
    return LogReport(
        path=path,
        source=loaded.source,
        window_s=window_s,
        metrics=values,
        label=label_of(loaded),
        frames=loaded.frames,
        warnings=list(loaded.warnings),
        loaded=loaded,
    )


#: What :func:`build_report` takes per log: a loaded log or the line of one that failed.
ReportInput = "LoadedLog | LoadFailure"


def _entry(item, window) -> tuple[LogReport | None, str | None]:
    """One log's report, or the one line saying why there is none."""
    from analysis.errors import ConfigError

    if not isinstance(item, (LoadedLog, LoadFailure)):
        # paths are loaded by the caller (e.g. pals_cli.report.report_logs), not here
        raise TypeError(f"build_report takes loaded logs, not {type(item).__name__}")
    if isinstance(item, LoadFailure):
        return None, item.message
    try:
        return measure_log(item, window), None
    except ConfigError:
        raise
    except PalsError as exc:
        return None, str(exc)
    except Exception as exc:  # noqa: BLE001 - one line per unusable log, never a traceback
        log.debug("measuring %s failed", item.path, exc_info=True)
        return None, f"{item.path}: cannot be measured ({type(exc).__name__}: {exc})"


def build_report(
    logs: Sequence[ReportInput],
    *,
    window: tuple[float, float | None] | None = None,
    baseline: ReportInput | None = None,
) -> Report:
    """Metrics of every usable log of ``logs`` over ``window`` [s from each log's first sample]
    (None: whole), and reductions against ``baseline``; an unusable log is one problem line."""
    report = Report(logs=[])
    if baseline is not None:
        entry, problem = _entry(baseline, window)
        report.baseline = entry
        if problem:
            report.problems.append(f"baseline {problem}")
    for item in logs:
        entry, problem = _entry(item, window)
        if entry is not None:
            report.logs.append(entry)
        else:
            report.problems.append(problem)
    if report.baseline is not None:
        for r in report.logs:
            r.reduction_percent = reduction_percent(r.metrics, report.baseline.metrics)
    return report


def _fmt(x: float | None, unit: str) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    if unit == "s" or abs(x) >= 100:
        return f"{x:.1f}" if abs(x) >= 100 else f"{x:.3f}"
    return f"{x:.3g}" if abs(x) < 1 else f"{x:.2f}"


def metric_rows(report: Report) -> list[tuple[str, str, list[str]]]:
    """(description, unit, one cell per log) rows, reductions in brackets (like Table III)."""
    rows = []
    for key, (unit, desc) in METRICS.items():
        cells = []
        for r in report.logs:
            cell = _fmt(r.metrics.get(key), unit)
            red = r.reduction_percent.get(key) if r.reduction_percent else None
            if red is not None and math.isfinite(red) and cell != "-":
                cell += f" ({red:.1f}%)"
            cells.append(cell)
        rows.append((desc, unit, cells))
    return rows


def to_markdown(report: Report) -> str:
    """The metrics table as GitHub Markdown, with the definitions it uses."""
    lines = ["# pals report", ""]
    for i, r in enumerate(report.logs, 1):
        frames = ""
        if r.frames is not None:
            frames = (
                f"; CAN frames: {r.frames.get('decoded', 0)} decoded, "
                f"{r.frames.get('unknown_id', 0)} unknown id, "
                f"{r.frames.get('bad_length', 0)} bad length"
            )
        lines.append(
            f"{i}. `{r.path}` ({r.source}), window {r.window_s[0]:g}-{r.window_s[1]:g} s{frames}"
        )
    if report.baseline is not None:
        lines.append(
            f"\nBaseline: `{report.baseline.path}`; percentages in brackets are the "
            f"reduction 100*(baseline - value)/|baseline|."
        )
    labels = " | ".join(f"{i}. {r.label}" for i, r in enumerate(report.logs, 1))
    lines += ["", "| metric | unit | " + labels + " |", "|---|---|" + "---|" * len(report.logs)]
    for desc, unit, cells in metric_rows(report):
        desc = desc.replace("|", "\\|")  # |omega| would end the cell
        lines.append(f"| {desc} | {unit} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Definitions: RMS values are about the mean over the window. PMSM power "
        "P = T_em*omega_HSS + 1.5*R_s*i_q^2; motoring samples have T_em*omega_HSS > 0, "
        "generating samples < 0; the motoring/generating means average P over those "
        "samples, the total mean over all samples, the peak is the largest P among motoring "
        "samples. Speed overshoot = 100*(max|omega_HSS| / P95|omega_HSS| - 1). Current "
        "limit: |i_q| >= 98 % of the peak limit.",
    ]
    if report.problems or report.warnings:
        lines += ["", "Problems:", ""] + [f"- {p}" for p in report.problems + report.warnings]
    return "\n".join(lines) + "\n"
