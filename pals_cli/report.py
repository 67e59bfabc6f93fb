"""``pals report``: Table III metrics (and more) of MCAP and CAN logs, with figures.

Logs are loaded by ``can_bridge.logfiles`` and measured by ``analysis.report``; never imports
pydrake.
"""

from __future__ import annotations

import json
import sys

import click

from pals_cli.errors import clean_errors, problems_printed_once


def tune_malloc() -> bool:
    """Keep freed memory in the process for reuse (glibc ``mallopt``; elsewhere a no-op).

    A report allocates and frees arrays of a log's length again and again (decoded chunks, per-
    topic columns, metric temporaries). By default glibc hands each large freed block back to
    the kernel and the next allocation faults fresh zeroed pages in: on the bench machine about
    2 ns per byte, a third of the CPU time of a 10-minute log. With blocks up to 32 MiB served
    from the heap and the heap never trimmed, the same pages are reused (peak RSS unchanged;
    ``bench/bench_report.py`` measures both).

    On Linux the process also takes no transparent huge pages (``prctl(PR_SET_THP_DISABLE)``;
    numpy asks for them on every array of 4 MiB or more): the pages a 1-hour log's columns need
    come fresh either way, and on the bench machine (a VM) a fresh 2 MiB page cost far more than
    512 small ones, ~1 s of 3.5 s CPU for the 1-hour log (bench/bench_report.py). Returns whether
    the settings took effect.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3  # <malloc.h>
    ok = mallopt(m_mmap_threshold, 32 << 20)  # glibc's upper limit for this setting
    ok &= mallopt(m_trim_threshold, (1 << 31) - 1)
    ok &= mallopt(m_top_pad, 64 << 20)  # grow the heap in big steps (untouched pages cost nothing)
    if sys.platform.startswith("linux"):
        pr_set_thp_disable = 41  # <linux/prctl.h>, Linux >= 3.15
        ok &= libc.prctl(pr_set_thp_disable, 1, 0, 0, 0) == 0
    return bool(ok)


@click.command("report")
@click.argument("logs", nargs=-1, required=True, type=click.Path(dir_okay=True))
@click.option(
    "--window",
    metavar="T0:T1",
    help="Time window in seconds from each log's first sample (default: whole log).",
)
@click.option(
    "--baseline",
    metavar="LOG",
    type=click.Path(),
    help="Log the reductions are taken against (e.g. the passive run).",
)
@click.option("--json", "as_json", is_flag=True, help="Print JSON to stdout instead of a table.")
@click.option(
    "--markdown",
    metavar="FILE",
    type=click.Path(dir_okay=False),
    help="Also write the table as Markdown to FILE.",
)
@click.option(
    "--figures",
    metavar="DIR",
    type=click.Path(file_okay=False),
    help="Write PNG figures (time series, operating points) into DIR.",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="NAME=VALUE",
    help="Override a model parameter, e.g. stator_resistance_ohm=0.8 (repeatable).",
)
@click.option(
    "--parallel", is_flag=True, help="One Dask task per log (a local cluster, or --scheduler)."
)
@click.option(
    "--scheduler", metavar="ADDRESS", help="Dask scheduler for --parallel, e.g. tcp://host:8786."
)
@click.option(
    "--channel",
    metavar="NAME",
    help="Of a CAN log of several interfaces, read this channel's frames (e.g. can0); "
    "without it, the one the rig's TPDOs are on. Applies to every CAN log given.",
)
@clean_errors
def report(
    logs, window, baseline, as_json, markdown, figures, overrides, parallel, scheduler, channel
):
    """Metrics of each LOG (.mcap, or a CAN log: .log/.asc/.blf/.trc).

    Sprung-mass acceleration RMS, suspension deflection variation RMS, PMSM power
    (motoring/generating/total means, motoring peak), ISO 2631-1 Wk RMS, tyre-load variation,
    speed overshoot, peak i_q and time at the current limit. RMS values are about the mean.
    """
    from analysis.errors import ConfigError
    from analysis.metrics import parse_window
    from analysis.parameters import Parameters, parse_overrides

    tune_malloc()
    try:
        params_over = parse_overrides(list(overrides))
    except (KeyError, ValueError) as exc:
        raise ConfigError(str(exc.args[0] if exc.args else exc)) from None
    win = parse_window(window)

    # can_bridge logs each problem of a CAN log as it reads it; they come back in
    # result.warnings and are printed once below, with the file name.
    with problems_printed_once():
        if parallel or scheduler:
            from pals_cli.sweep import parallel_report

            result = parallel_report(
                logs,
                window=win,
                baseline=baseline,
                overrides=params_over,
                keep_frames=bool(figures),
                scheduler=scheduler,
                channel=channel,
            )
        else:
            from analysis.log_tables import REPORT_SIGNALS

            # without figures only the metrics' signals are decoded (same metrics, less work)
            result = report_logs(
                list(logs),
                window=win,
                baseline=baseline,
                overrides=params_over,
                signals=None if figures else REPORT_SIGNALS,
                channel=channel,
            )
    for p in result.problems:
        click.echo(f"error: {p}", err=True)
    for w in result.warnings:
        click.echo(f"warning: {w}", err=True)
    if not result.logs:
        raise SystemExit(2)

    if as_json:
        click.echo(json.dumps(result.to_json(), indent=2))
    else:
        _print_table(result)
    if markdown:
        with open(markdown, "w", encoding="utf-8") as f:
            f.write(result.to_markdown())
        if not as_json:
            click.echo(f"markdown: {markdown}", err=True)
    if figures:
        from analysis.figures import write_figures

        p = result.logs[0].loaded.parameters if result.logs[0].loaded else Parameters()
        rated = p.torque_constant_Nm_per_A * p.current_limit_continuous_A
        peak = p.torque_constant_Nm_per_A * p.current_limit_peak_A
        shown = (
            [result.baseline]
            if result.baseline and result.baseline.path not in {r.path for r in result.logs}
            else []
        ) + result.logs
        written = write_figures(shown, figures, rated_torque_Nm=rated, peak_torque_Nm=peak)
        for path in written:
            click.echo(f"figure: {path}", err=True)
        if not written:
            click.echo("warning: no figure: the logs have none of the plotted signals", err=True)


def report_logs(paths, *, window=None, baseline=None, overrides=None, signals=None, channel=None):
    """Load each log (``can_bridge.logfiles.load_or_failure``: a log that cannot be used is one
    line) and measure them (``analysis.report.build_report``); returns the Report. ``channel``:
    the channel read of every CAN log of several (None: the one the rig's TPDOs are on)."""
    from analysis.report import build_report
    from can_bridge.logfiles.load import load_or_failure

    def load(path):
        return load_or_failure(path, overrides=overrides, signals=signals, channel=channel)

    base = None if baseline is None else load(baseline)  # first, as its problems are listed
    return build_report([load(p) for p in paths], window=window, baseline=base)


def _print_table(result) -> None:
    from rich.console import Console
    from rich.table import Table

    from analysis.report import metric_rows

    # Piped output (files, CI logs) gets a wide table rather than rich's 80-column default.
    width = None if sys.stdout.isatty() else 72 + 38 * len(result.logs)
    console = Console(file=sys.stdout, soft_wrap=False, width=width)
    title = "pals report" + (f" (reduction vs {result.baseline.label})" if result.baseline else "")
    table = Table(title=title, show_lines=False)
    table.add_column("metric")
    table.add_column("unit")
    for i, r in enumerate(result.logs, 1):
        table.add_column(
            f"{i}. {r.label}\n{r.source}, {r.window_s[0]:g}-{r.window_s[1]:g} s", justify="right"
        )
    for desc, unit, cells in metric_rows(result):
        table.add_row(desc, unit, *cells)
    if any(r.frames is not None for r in result.logs):
        for key in ("decoded", "unknown_id", "bad_length"):
            table.add_row(
                f"CAN frames {key}",
                "1",
                *[str(r.frames.get(key, 0)) if r.frames else "-" for r in result.logs],
            )
    console.print(table)
