"""The sweep engine: cases as ``dask.distributed`` tasks, rows into a :class:`ResultStore`.

:func:`run_sweep` runs every case of a sweep not yet in the store, each as
:func:`execute_case` ``(runner, case)`` on a worker (the runner: a picklable callable
``SweepCase -> {metric: value}``, e.g. ``drake_systems.sweep_worker.run_case``). The client
writes each row the moment its task finishes; a runner's exception is an ``"error"`` row and the
sweep goes on; a case that kills its worker also when run alone is an ``"error"`` row too.
Clusters: a new LocalCluster (one single-threaded worker process per core), a running scheduler
by address, or ``serial=True`` (this process, no Dask). One process per sweep directory at a
time. :func:`parallel_map` is the same cluster choice for ``[fn(x) for x in items]``.
The execution model in detail (window, re-runs, suspects, memory): docs/sweep.md.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import socket
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from analysis.errors import ConfigError, PalsError
from analysis.sweep_cases import SweepCase
from analysis.sweep_store import ResultStore

log = logging.getLogger(__name__)

Runner = Callable[[SweepCase], dict[str, Any]]


@dataclass
class SweepProgress:
    """Counts after each finished case of this run (``skipped``: already in the store)."""

    total: int
    skipped: int
    done: int = 0  #: finished in this run, ok or error
    failed: int = 0  #: of ``done``, with status "error"
    elapsed_s: float = 0.0
    last: dict[str, Any] | None = None  #: the row just written

    @property
    def remaining(self) -> int:
        return self.total - self.skipped - self.done

    @property
    def eta_s(self) -> float | None:
        """Remaining cases at this run's mean finishing rate (None before the first case)."""
        if self.done == 0:
            return None
        return self.remaining * self.elapsed_s / self.done


@dataclass
class SweepInfo:
    """What the run executes on, reported once before the first case."""

    total: int
    skipped: int
    to_run: int
    scheduler: str  #: "serial", "local" or the address given
    workers: int = 0
    threads: int = 0
    dashboard: str | None = None


@dataclass
class SweepSummary:
    total: int
    skipped: int
    ok: int
    failed: int
    elapsed_s: float
    results_path: str | None = None
    info: SweepInfo | None = None
    runtimes_s: list[float] = field(default_factory=list)  #: runner wall time of each case run


def _flatten(metrics: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, name + "."))
        elif v is None or isinstance(v, (bool, int, float, str)):
            out[name] = v
        elif hasattr(v, "item") and getattr(v, "ndim", 1) == 0:  # numpy scalar
            out[name] = v.item()
        else:
            out[name] = str(v)
    return out


def _now() -> str:
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1e6):06d}Z"


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


def execute_case(runner: Runner, case: SweepCase) -> dict[str, Any]:
    """Run one case (on a worker): its row, with status "ok" or "error" and the runner's time."""
    t0 = time.perf_counter()
    row = case.row()
    try:
        metrics = runner(case)
        if not isinstance(metrics, dict):
            raise TypeError(f"case runner returned {type(metrics).__name__}, not a dict of metrics")
        flat = _flatten(metrics)
        for name, value in flat.items():
            row[f"metric_{name}" if name in row else name] = value
        row.update(status="ok", error=None)
    except Exception as exc:  # noqa: BLE001 - a failing case is data, the sweep goes on
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" (at {tb[-1].filename}:{tb[-1].lineno})" if tb else ""
        row.update(status="error", error=f"{type(exc).__name__}: {exc}{where}")
        log.debug("case %s failed", case.key, exc_info=True)
    row["runtime_s"] = time.perf_counter() - t0
    row["worker"] = _worker_name()
    row["finished_at"] = _now()
    return row


def _failed_row(case: SweepCase, error: str) -> dict[str, Any]:
    row = case.row()
    row.update(status="error", error=error, runtime_s=math.nan, worker=None, finished_at=_now())
    return row


def run_sweep(
    cases: Iterable[SweepCase],
    store: ResultStore,
    runner: Runner,
    *,
    scheduler: str | None = None,
    client: Any = None,
    n_workers: int | None = None,
    serial: bool = False,
    retry_failed: bool = False,
    csv: bool = False,
    on_start: Callable[[SweepInfo], None] | None = None,
    on_progress: Callable[[SweepProgress], None] | None = None,
    window: int | None = None,
) -> SweepSummary:
    """Run every case not yet in ``store``; return counts. Rows are written as cases finish.

    ``scheduler``: None for a new LocalCluster of ``n_workers`` single-threaded processes
    (default: one per core), or the address of a running scheduler; ``client``: an existing
    ``distributed.Client`` to use (and leave open) instead. ``serial``: no Dask.
    ``retry_failed``: run again the cases recorded with status "error".
    """
    cases = list(cases)
    with store.lock():
        done_before = store.finished()
        skip = {k for k, s in done_before.items() if s == "ok" or not retry_failed}
        todo = [c for c in cases if c.key not in skip]
        skipped = len(cases) - len(todo)
        progress = SweepProgress(total=len(cases), skipped=skipped)
        summary = SweepSummary(total=len(cases), skipped=skipped, ok=0, failed=0, elapsed_s=0.0)
        t0 = time.perf_counter()

        def record(row: dict[str, Any]) -> None:
            store.write(row)
            progress.done += 1
            if row["status"] == "ok":
                summary.ok += 1
            else:
                progress.failed += 1
                summary.failed += 1
            if isinstance(row.get("runtime_s"), float) and math.isfinite(row["runtime_s"]):
                summary.runtimes_s.append(row["runtime_s"])
            progress.elapsed_s = time.perf_counter() - t0
            progress.last = row
            if on_progress:
                on_progress(progress)

        try:
            if serial or not todo:
                info = SweepInfo(len(cases), skipped, len(todo), "serial", workers=1, threads=1)
                summary.info = info
                if on_start:
                    on_start(info)
                for case in todo:
                    record(execute_case(runner, case))
            else:
                _run_dask(
                    todo,
                    runner,
                    record,
                    scheduler,
                    client,
                    n_workers,
                    window,
                    summary,
                    on_start,
                    len(cases),
                    skipped,
                )
        finally:
            summary.elapsed_s = time.perf_counter() - t0
            if progress.done or store.finished():
                path = store.consolidate(csv=csv)
                summary.results_path = str(path) if path else None
        return summary


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, client: Any = None, n_workers: int | None = None):
    """A ``distributed.Client``: ``client`` as given (left open), one connected to ``scheduler``,
    or one on a new LocalCluster of ``n_workers`` single-threaded processes (default: one per
    core). Whatever this opens it closes on exit."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:  # pragma: no cover - dask[distributed] is a dependency
        raise ConfigError(
            "the parallel engine needs dask[distributed] (pip install 'dask[distributed]')"
        ) from None
    if client is not None:
        yield client
        return
    if scheduler:
        try:
            own = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        with own:
            yield own
        return
    workers = n_workers or os.cpu_count() or 1
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    import dask

    # No memory pausing: a worker whose memory is held by Diagrams that never free (see
    # drake_systems.sweep_worker) would pause for good; at the terminate threshold its nanny
    # restarts it instead and its case runs again elsewhere.
    with (
        dask.config.set({"distributed.worker.memory.pause": False}),
        LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",  # any free port: several sweeps may run at once
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as own,
    ):
        yield own


def _dashboard(client) -> str | None:
    services = client.scheduler_info().get("services", {})
    return client.dashboard_link if "dashboard" in services else None


def parallel_map(
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    *,
    scheduler: str | None = None,
    client: Any = None,
    n_workers: int | None = None,
    on_start: Callable[[SweepInfo], None] | None = None,
    on_done: Callable[[int, int], None] | None = None,
) -> list[Any]:
    """``[fn(x) for x in items]`` as Dask tasks (same cluster choice as :func:`run_sweep`).

    Results come back in the order of ``items``; an exception of ``fn`` propagates (wrap ``fn``
    to turn failures into values). ``on_done(done, total)`` is called as tasks finish.
    """
    from distributed import as_completed

    items = list(items)
    with dask_client(scheduler, client, n_workers) as c:
        nthreads = c.nthreads()
        if on_start:
            on_start(
                SweepInfo(
                    len(items),
                    0,
                    len(items),
                    scheduler or "local",
                    workers=len(nthreads),
                    threads=sum(nthreads.values()),
                    dashboard=_dashboard(c),
                )
            )
        futures = [c.submit(fn, x, pure=False) for x in items]
        index = {f.key: i for i, f in enumerate(futures)}
        out: list[Any] = [None] * len(items)
        for n, future in enumerate(as_completed(futures), 1):
            out[index[future.key]] = future.result()
            future.release()
            if on_done:
                on_done(n, len(items))
    return out


def _run_dask(
    todo,
    runner,
    record,
    scheduler,
    given_client,
    n_workers,
    window,
    summary,
    on_start,
    total,
    skipped,
) -> None:
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    if given_client is not None:
        scheduler = given_client.scheduler.address
    with dask_client(scheduler, given_client, n_workers) as client:
        nthreads = client.nthreads()
        info = SweepInfo(
            total,
            skipped,
            len(todo),
            scheduler or "local",
            workers=len(nthreads),
            threads=sum(nthreads.values()),
            dashboard=_dashboard(client),
        )
        summary.info = info
        if on_start:
            on_start(info)

        pending = list(reversed(todo))  # pop() from the end keeps the case order
        by_key: dict[str, SweepCase] = {}
        resubmitted: dict[str, int] = {}
        threads = {"n": info.threads, "checked": time.monotonic()}

        attempts: dict[str, int] = {}

        def submit(case: SweepCase):
            # a fresh task key per attempt: a resubmission must never meet the scheduler's
            # record of the failed attempt (release is asynchronous)
            n = attempts[case.key] = attempts.get(case.key, 0) + 1
            key = f"case-{case.key}" if n == 1 else f"case-{case.key}-{n}"
            by_key[key] = case
            return client.submit(execute_case, runner, case, key=key, pure=False)

        def width() -> int:
            if window:
                return window
            if time.monotonic() - threads["checked"] > 5.0:  # workers may join or leave
                threads.update(n=sum(client.nthreads().values()), checked=time.monotonic())
            return 2 * max(1, threads["n"]) + 2

        suspects: list[SweepCase] = []
        AGAIN = None

        def outcome(future, case: SweepCase, isolated: bool):
            """The row of a finished future, or AGAIN when the case must be submitted again."""
            try:
                return future.result()
            except KilledWorker as exc:
                if not isolated:
                    # a case queued on a worker that another case killed is blamed too: run
                    # every suspect again alone at the end, and record only a repeat offender
                    suspects.append(case)
                    return AGAIN
                return _failed_row(
                    case,
                    f"KilledWorker: {exc} (workers died each time they ran this case, "
                    "also when it ran alone)",
                )
            except Exception as exc:  # noqa: BLE001
                # the task itself failed, outside the runner (e.g. unpicklable)
                if future.status == "error":
                    return _failed_row(
                        case,
                        f"{type(exc).__name__}: {exc} (the task failed outside the case runner)",
                    )
                if resubmitted.get(case.key, 0) >= 2:
                    raise PalsError(
                        f"lost the Dask cluster ({type(exc).__name__}: {exc}); rerun to resume"
                    ) from None
                # lost or cancelled, not failed (scheduler restart, a client-side hiccup): again
                log.warning("case %s: %s: %s; resubmitting", case.key, type(exc).__name__, exc)
                resubmitted[case.key] = resubmitted.get(case.key, 0) + 1
                if not isolated:
                    pending.append(case)
                return AGAIN

        flight = as_completed([submit(pending.pop()) for _ in range(min(width(), len(pending)))])
        for future in flight:
            case = by_key.pop(future.key)
            row = outcome(future, case, isolated=False)
            future.release()
            if row is not AGAIN:
                record(row)
            while pending and flight.count() < width():
                flight.add(submit(pending.pop()))
        for case in suspects:  # one at a time, nothing else in flight
            row = AGAIN
            while row is AGAIN:
                future = submit(case)
                next(iter(as_completed([future])))
                by_key.pop(future.key)
                row = outcome(future, case, isolated=True)
                future.release()
            record(row)
