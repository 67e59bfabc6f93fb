"""``pals report --parallel``: many logs through the sweep's Dask engine, one table for all.

Each log is one task: the worker loads it (``can_bridge.logfiles.load_or_failure``) and
measures it with :func:`analysis.report.build_report` (the serial path's own code, on a one-log
list), and sends back only the :class:`~analysis.report.LogReport`, not the log's DataFrames,
unless figures need them. The client puts the rows back in the order of the paths and takes
the reductions against the baseline, as the serial report does, so both give the same
:class:`~analysis.report.Report` (tests hold it).
"""

from __future__ import annotations

import logging
import os
from typing import Any, Callable, Mapping, Sequence

from analysis.metrics import reduction_percent
from analysis.report import LogReport, Report, build_report
from pals_cli.sweep_runner import SweepInfo, parallel_map

#: (path, window [s], overrides, keep frames, CAN channel or None: the rig's TPDOs' one)
Job = tuple[str, Any, dict[str, float], bool, str | None]


def _measure(job: Job) -> tuple[LogReport | None, list[str]]:
    """Worker side: ``(LogReport or None, problems)`` of one log."""
    from analysis.log_tables import REPORT_SIGNALS
    from can_bridge.logfiles.load import load_or_failure

    path, window, overrides, keep_frames, channel = job
    # each problem of a CAN log is logged as it is read and also returned in the report's
    # warnings, which the client prints once; keep the worker's stderr for real trouble (the
    # level restored after: an in-process worker keeps its caller's logging)
    bridge_log = logging.getLogger("can_bridge")
    saved = bridge_log.level
    bridge_log.setLevel(logging.ERROR)
    try:
        # as the serial report: without figures only the metrics' signals are decoded
        signals = None if keep_frames else REPORT_SIGNALS
        loaded = load_or_failure(path, overrides=overrides, signals=signals, channel=channel)
        one = build_report([loaded], window=window)
    finally:
        bridge_log.setLevel(saved)
    log = one.logs[0] if one.logs else None
    if log is not None and not keep_frames:
        log.loaded = None  # the DataFrames stay on the worker
    return log, list(one.problems)


def build_report_parallel(
    paths: Sequence[str | os.PathLike],
    *,
    window=None,
    baseline: str | os.PathLike | None = None,
    overrides: Mapping[str, float] | None = None,
    keep_frames: bool = False,
    channel: str | None = None,
    scheduler: str | None = None,
    n_workers: int | None = None,
    client: Any = None,
    on_start: Callable[[SweepInfo], None] | None = None,
    on_done: Callable[[int, int], None] | None = None,
) -> Report:
    """The serial report of ``paths`` (``pals_cli.report.report_logs``) with one Dask task per
    log and one for the baseline; ``window`` = (t0, t1) s or None for the whole log.

    ``keep_frames``: return each log's loaded DataFrames too (``--figures`` needs them).
    ``channel``: the channel read of every CAN log of several, the baseline's too (None: the one
    the rig's TPDOs are on), as in the serial report.
    """
    every = (window, dict(overrides or {}), keep_frames, channel)
    jobs: list[Job] = [(os.fspath(p), *every) for p in paths]
    if baseline is not None:
        jobs.append((os.fspath(baseline), *every))
    results = parallel_map(
        _measure,
        jobs,
        scheduler=scheduler,
        client=client,
        n_workers=n_workers,
        on_start=on_start,
        on_done=on_done,
    )
    report = Report(logs=[])
    if baseline is not None:
        base, problems = results.pop()
        report.baseline = base
        report.problems += [f"baseline {p}" for p in problems]
    for log, problems in results:
        report.problems += problems
        if log is not None:
            report.logs.append(log)
    if report.baseline is not None:
        for r in report.logs:
            r.reduction_percent = reduction_percent(r.metrics, report.baseline.metrics)
    return report
