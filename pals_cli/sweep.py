"""``pals sweep``: parameter studies as Dask tasks; ``pals sweep plot DIR``: their figures.

``pals sweep --scheme torque,position --road iso8608:B,iso8608:C --vary alpha=0.005:0.03:6
--vary epsilon=0.4,0.5,0.7 --out DIR`` runs the cartesian product of the cases (the ``--vary``
grammar is in :mod:`analysis.sweep_cases`), each a full simulate + metrics run, on a local Dask
cluster (one single-threaded worker process per core) or, with ``--scheduler tcp://host:8786``,
on a running cluster. Rows land in ``DIR`` as cases finish; running the same command again
resumes (finished cases are never run twice).

Nothing heavy is imported until the command runs: pydrake only on the workers.
"""

from __future__ import annotations

import importlib
import sys
import time

import click

from analysis.errors import ConfigError
from pals_cli.errors import clean_errors

DEFAULT_RUNNER = "drake_systems.sweep_worker:run_case"


def _split(values: tuple[str, ...]) -> list[str]:
    """Repeated and comma-separated option values, in order, without blanks."""
    return [v.strip() for item in values for v in item.split(",") if v.strip()]


def _load_runner(target: str):
    module_name, sep, attr = target.partition(":")
    if not sep or not module_name or not attr:
        raise ConfigError(f"--runner expects MODULE:FUNCTION, got {target!r}")
    try:
        fn = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"--runner {target}: {exc}") from None
    if not callable(fn):
        raise ConfigError(f"--runner {target}: not callable")
    return fn


def _quiet_dask() -> None:
    """Dask logs every cluster start/stop at INFO to our root handler; keep its warnings only
    (a restarted worker, a lost task), unless ``pals -v`` asked for more."""
    import logging

    import distributed  # noqa: F401 - its import sets its loggers' levels: override after

    if logging.getLogger().getEffectiveLevel() >= logging.WARNING:
        for name in ("distributed", "dask"):
            logging.getLogger(name).setLevel(logging.WARNING)


def _bokeh_note() -> str:
    import importlib.util

    return "" if importlib.util.find_spec("bokeh") else " (its pages need bokeh: pip install bokeh)"


def _fmt_s(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class _Progress:
    """Cases done / failed / remaining and an ETA on stderr.

    A rich bar on a terminal; otherwise one plain line every ``every_s`` seconds (and at the
    end), so logs of batch jobs stay readable.
    """

    def __init__(self, enabled_bar: bool, every_s: float = 5.0):
        self._bar = None
        self._every = every_s
        self._last = 0.0
        self._use_bar = enabled_bar

    def start(self, info) -> None:
        where = {"serial": "in this process", "local": "a local Dask cluster"}.get(
            info.scheduler, info.scheduler
        )
        click.echo(
            f"sweep: {info.total} cases, {info.skipped} already done, {info.to_run} to run "
            f"on {where}"
            + (
                f" ({info.workers} workers, {info.threads} threads)"
                if info.scheduler != "serial"
                else ""
            ),
            err=True,
        )
        if info.dashboard:
            click.echo(f"dask dashboard: {info.dashboard}{_bokeh_note()}", err=True)
        if self._use_bar and info.to_run:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeRemainingColumn,
            )

            self._bar = Progress(
                TextColumn("cases"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[failed]} failed, {task.fields[remaining]} remaining, ETA"),
                TimeRemainingColumn(),
                console=Console(stderr=True),
                transient=False,
            )
            self._task = self._bar.add_task(
                "sweep", total=info.to_run, failed=0, remaining=info.to_run
            )
            self._bar.start()

    def update(self, p) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=p.done, failed=p.failed, remaining=p.remaining)
            return
        now = time.monotonic()
        if p.remaining == 0 or now - self._last >= self._every:
            self._last = now
            click.echo(
                f"progress: {p.done + p.skipped}/{p.total} done ({p.done} this run), "
                f"{p.failed} failed, "
                f"{p.remaining} remaining, ETA {_fmt_s(p.eta_s)}",
                err=True,
            )

    def stop(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def _complete_list(words):
    """Shell completion of a comma-separated option: the choices for the item after the last
    comma."""

    def complete(ctx, param, incomplete: str) -> list[str]:
        head, sep, last = incomplete.rpartition(",")
        return [head + sep + w for w in words(ctx, param, "") if w.startswith(last)]

    return complete


def _scheme_words(ctx, param, incomplete):
    from analysis.sweep_cases import SCHEMES

    return list(SCHEMES)


def _road_words(ctx, param, incomplete):
    from pals_cli.simulate import complete_road

    return complete_road(ctx, param, incomplete)


@click.group(invoke_without_command=True, subcommand_metavar="[plot DIR]")
@click.option(
    "--scheme",
    "schemes",
    multiple=True,
    metavar="S[,S...]",
    shell_complete=_complete_list(_scheme_words),
    help="Control schemes: passive, torque, position (comma-separated or repeated).",
)
@click.option(
    "--road",
    "roads",
    multiple=True,
    metavar="R[,R...]",
    shell_complete=_complete_list(_road_words),
    help="Roads as for `pals simulate` (harmonic, bump, sweep, iso8608:C, iso8608:D:speed=20).",
)
@click.option(
    "--vary",
    "vary",
    multiple=True,
    metavar="NAME=SPEC",
    help="NAME=START:STOP:COUNT, NAME=V1,V2,..., or random with --samples: NAME=~10% "
    "(+-10 % around nominal), NAME=~D (+-D), NAME=LO~HI. NAME: a parameter of "
    "`pals model`, an alias (alpha, eps, m_s, m_u, k_t, k_lss, ...) or the road's speed.",
)
@click.option(
    "--set",
    "set_items",
    multiple=True,
    metavar="NAME=VALUE",
    help="Parameter value for every case (repeatable).",
)
@click.option(
    "--samples",
    type=int,
    default=None,
    help="N seeded random draws of the ~ / LO~HI parameters, per grid point; with grid "
    "options only: N random cases drawn from their ranges instead of the product.",
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Seed of the random draws and of the ISO 8608 road (one road for all cases).",
)
@click.option(
    "--duration",
    "duration_s",
    type=float,
    default=10.0,
    show_default=True,
    help="Simulated time per case [s].",
)
@click.option(
    "--window",
    "window",
    default=None,
    metavar="T0:T1",
    help="Metrics window, seconds from the start (as for `pals report`; default: the whole run).",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Sweep directory (created; rerun the same command on it to resume).",
)
@click.option(
    "--scheduler",
    default=None,
    metavar="ADDRESS",
    help="A running Dask scheduler, e.g. tcp://host:8786 (default: a local cluster).",
)
@click.option(
    "--workers",
    "n_workers",
    type=int,
    default=None,
    help="Worker processes of the local cluster (default: one per core).",
)
@click.option("--serial", is_flag=True, help="Run every case in this process, without Dask.")
@click.option("--csv", "csv", is_flag=True, help="Also write DIR/results.csv.")
@click.option("--retry-failed", is_flag=True, help="Run again the cases recorded as failed.")
@click.option(
    "--dry-run", is_flag=True, help="Print the number of cases and the first few, run nothing."
)
@click.option(
    "--runner",
    default=DEFAULT_RUNNER,
    show_default=True,
    metavar="MODULE:FUNCTION",
    help="Advanced: the function case -> {metric: value} the workers run (must be importable "
    "there); the default runs the fast engine, drake_systems.sweep_worker:run_case_drake "
    "Drake's Simulator (the reference).",
)
@click.pass_context
@clean_errors
def sweep(
    ctx,
    schemes,
    roads,
    vary,
    set_items,
    samples,
    seed,
    duration_s,
    window,
    out_dir,
    scheduler,
    n_workers,
    serial,
    csv,
    retry_failed,
    dry_run,
    runner,
):
    """Run a parameter sweep (simulate + metrics per case) as Dask tasks; results in --out DIR.

    \b
    Example:
      pals sweep --scheme torque,position --road iso8608:B,iso8608:C \\
          --vary alpha=0.005:0.03:6 --vary epsilon=0.4,0.5,0.7 --duration 10 --out out/wear
      pals sweep plot out/wear
    """
    if ctx.invoked_subcommand is not None:
        return
    from analysis.sweep_cases import expand, make_spec
    from analysis.sweep_store import ResultStore
    from pals_cli.sweep_runner import run_sweep

    if not schemes:
        raise ConfigError("give --scheme (e.g. --scheme torque,position)")
    if not roads:
        raise ConfigError("give --road (e.g. --road iso8608:B,iso8608:C)")
    if out_dir is None and not dry_run:
        raise ConfigError("give --out DIR (the sweep directory)")
    if serial and scheduler:
        raise ConfigError("--serial and --scheduler exclude each other")
    if n_workers is not None and (scheduler or serial):
        raise ConfigError("--workers sizes the local cluster: not with --scheduler or --serial")
    if n_workers is not None and n_workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {n_workers}")
    try:
        sets = _parse_sets(set_items)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    window_s = None
    if window is not None:
        from analysis.metrics import parse_window

        window_s = parse_window(window)
    spec = make_spec(
        _split(schemes),
        _split(roads),
        vary,
        sets,
        duration_s=duration_s,
        samples=samples,
        seed=seed,
        window_s=window_s,
    )
    cases = expand(spec)
    _check_cases(cases, duration_s, serial=serial, scheduler=scheduler, n_workers=n_workers)
    if dry_run:
        click.echo(f"{len(cases)} cases")
        for case in cases[:10]:
            click.echo(f"  {case.key}  {case.scheme:8s} {case.road:24s} {dict(case.columns)}")
        if len(cases) > 10:
            click.echo(f"  ... and {len(cases) - 10} more")
        return
    fn = _load_runner(runner)
    _quiet_dask()
    store = ResultStore(out_dir)
    store.create_or_check(spec.describe(), len(cases), version=_version())
    progress = _Progress(enabled_bar=sys.stderr.isatty())
    try:
        summary = run_sweep(
            cases,
            store,
            fn,
            scheduler=scheduler,
            n_workers=n_workers,
            serial=serial,
            retry_failed=retry_failed,
            csv=csv,
            on_start=progress.start,
            on_progress=progress.update,
        )
    finally:
        progress.stop()
    click.echo(
        f"{summary.total} cases: {summary.ok} ok, {summary.failed} failed this run, "
        f"{summary.skipped} already done; {summary.elapsed_s:.1f} s"
        + (f" -> {summary.results_path}" if summary.results_path else "")
    )
    if summary.failed:
        df = store.dataframe()
        bad = df[df["status"] == "error"]
        for _, row in bad.head(5).iterrows():
            click.echo(
                f"failed {row['case_key']} ({row['scheme']}, {row['road']}): {row['error']}",
                err=True,
            )
        if len(bad) > 5:
            click.echo(
                f"... {len(bad) - 5} more failed cases in {out_dir}/results.parquet (column error)",
                err=True,
            )


def _check_cases(
    cases, duration_s: float, *, serial: bool, scheduler: str | None, n_workers: int | None
) -> None:
    """Before any case runs: every case's parameters in their ranges (the same check as
    ``pals simulate --set``), and the cases running at once fit in this machine's memory."""
    import os

    from analysis.parameters import check_values
    from drake_systems.simulate import check_room, run_size_bytes

    checked = set()
    for case in cases:
        if case.overrides in checked:
            continue
        checked.add(case.overrides)
        try:
            check_values(dict(case.overrides), source="--set/--vary")
        except KeyError as exc:
            raise ConfigError(f"{exc.args[0]} (see `pals model` for the names)") from None
    if scheduler is None and cases:  # a remote cluster's memory is not ours to measure
        parallel = 1 if serial else min(len(cases), n_workers or os.cpu_count() or 1)
        memory, _ = run_size_bytes(duration_s)
        at_once = f" ({parallel} cases at once)" if parallel > 1 else ""
        check_room(f"--duration {duration_s:g} s{at_once}", memory * parallel, 0.0, None)


def _parse_sets(items) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--set expects NAME=VALUE, got {item!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"--set {name.strip()}: {value!r} is not a number") from None
    return out


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pals-rig")
    except PackageNotFoundError:
        return "unknown"


@sweep.command("plot")
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option(
    "--out",
    "fig_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Figure directory (default: DIR/figures).",
)
@click.option(
    "--metric", "metrics", multiple=True, help="Only these metrics (repeatable; default: all)."
)
@clean_errors
def plot(directory, fig_dir, metrics):
    """Figures of each metric against each varied parameter, one line per scheme."""
    from analysis.sweep_plot import plot_sweep

    paths = plot_sweep(directory, fig_dir, metrics=metrics or None)
    for p in paths:
        click.echo(str(p))


def parallel_report(
    logs,
    *,
    window,
    baseline,
    overrides,
    keep_frames: bool,
    scheduler: str | None,
    channel: str | None = None,
):
    """``pals report --parallel``: one Dask task per log; where it runs is printed on stderr.
    ``channel``: the interface read of every CAN log (None: the one the rig's TPDOs are on)."""
    from pals_cli.report_parallel import build_report_parallel

    _quiet_dask()

    def on_start(info) -> None:
        where = "a local Dask cluster" if info.scheduler == "local" else info.scheduler
        click.echo(f"report: {info.total} logs on {where} ({info.workers} workers)", err=True)
        if info.dashboard:
            click.echo(f"dask dashboard: {info.dashboard}{_bokeh_note()}", err=True)

    return build_report_parallel(
        list(logs),
        window=window,
        baseline=baseline,
        overrides=overrides,
        keep_frames=keep_frames,
        channel=channel,
        scheduler=scheduler,
        on_start=on_start,
    )
