"""Any rig log into per-topic tables: :func:`load_log` (``pals report``, ``pals residual``).

An MCAP file (told by its magic bytes) or a CAN log (by suffix) is read here and handed, as
numpy columns, to ``analysis.log_tables``, which builds the DataFrames (pandas is imported
there, when a log is loaded). :func:`load_or_failure` turns one log's failure into one line.
"""

from __future__ import annotations

import logging
import os
from typing import TYPE_CHECKING, Iterable, Mapping

from analysis.errors import LogFormatError
from can_bridge.logfiles.mcap_format import MAGIC
from can_bridge.logfiles.registry import CAN_SUFFIXES

if TYPE_CHECKING:  # pragma: no cover
    from analysis.log_tables import LoadedLog, LoadFailure

log = logging.getLogger(__name__)


def detect_format(path: str) -> str:
    """``"mcap"`` (by the file's magic bytes) or ``"can"`` (by suffix); LogFormatError otherwise."""
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head == MAGIC:
        return "mcap"
    suffix = os.path.splitext(path)[1].lower()
    if suffix == ".mcap":
        raise LogFormatError(f"{path}: not an MCAP file (bad magic)")
    if suffix in CAN_SUFFIXES:
        return "can"
    raise LogFormatError(
        f"{path}: unknown log format {suffix or '(no suffix)'!r} "
        f"(expected .mcap or a CAN log: {', '.join(CAN_SUFFIXES)})"
    )


def load_log(
    path: str | os.PathLike,
    *,
    overrides: Mapping[str, float] | None = None,
    signals: Iterable[str] | None = None,
    channel: str | None = None,
) -> "LoadedLog":
    """Read one MCAP or CAN log into per-topic DataFrames (``analysis.log_tables.LoadedLog``).

    ``overrides``: parameter name -> value (SI), e.g. ``{"stator_resistance_ohm": 0.8}``.
    ``signals``: for a CAN log, decode only these signals plus the measured ones of their
    topics (the tables of the signals kept are the same as with all), e.g.
    ``analysis.log_tables.REPORT_SIGNALS``; None: all. An MCAP log is always read whole.
    ``channel``: of a CAN log of several channels, read this one (see
    ``can_bridge.logfiles.decoded.choose_channel``); ignored for MCAP.
    Raises LogFormatError (one line, naming the file) when nothing usable is in it; losses
    that leave usable data are returned in ``warnings``.
    """
    from analysis.log_tables import finish_loaded, tables_of_can, tables_of_mcap, with_measured

    path = os.fspath(path)
    if not os.path.exists(path):
        raise LogFormatError(f"{path}: no such file")
    if os.path.isdir(path):
        raise LogFormatError(f"{path}: is a directory, not a log")
    if not os.path.isfile(path):  # opening a FIFO would block forever: never a hang
        raise LogFormatError(f"{path}: not a regular file (FIFO, socket or device), not a log")
    if detect_format(path) == "mcap":
        from can_bridge.logfiles.mcap_reader import read_mcap

        # raw CAN frames (``pals convert`` output) are not needed for the tables: only counted;
        # exact_times: as a CAN log's (a converted log's integer log times, not epoch float64)
        mlog = read_mcap(path, include_raw_can=False, exact_times=True)
        loaded = tables_of_mcap(path, mlog)
        loaded.start_time_s += mlog.time_origin_s
    else:
        from can_bridge.logfiles.decoded import read_can_log

        wanted = None if signals is None else with_measured(signals)
        # keep_raw=False: a candump log is decoded chunk by chunk, its frames never held at once;
        # exact_times: times after the first frame's whole second, so that the tables' times
        # from the first sample keep the log's microseconds (epoch float64: 2.4e-7 s steps)
        decoded = read_can_log(
            path, keep_raw=False, signals=wanted, channel=channel, exact_times=True
        )
        loaded = tables_of_can(path, decoded, wanted)
        loaded.start_time_s += decoded.time_origin_s
    return finish_loaded(loaded, overrides)


def load_or_failure(
    path: str | os.PathLike,
    *,
    overrides: Mapping[str, float] | None = None,
    signals: Iterable[str] | None = None,
    channel: str | None = None,
) -> "LoadedLog | LoadFailure":
    """:func:`load_log`, or the one line saying why the log cannot be used.

    Besides the domain errors, any other failure while reading one log (an OS error, a bug
    tripped by a strange file) becomes that log's line, so the other logs of a report are still
    read; the traceback goes to the debug log. A bad option (ConfigError) is raised.
    """
    from analysis.errors import ConfigError, PalsError
    from analysis.log_tables import LoadFailure

    path = os.fspath(path)
    try:
        return load_log(path, overrides=overrides, signals=signals, channel=channel)
    except ConfigError:
        raise  # a bad option is not one log's problem
    except PalsError as exc:
        return LoadFailure(path, str(exc))
    except OSError as exc:
        return LoadFailure(path, f"{path}: {exc.strerror or exc}")
    except Exception as exc:  # noqa: BLE001 - one line per unusable log, never a traceback
        log.debug("reading %s failed", path, exc_info=True)
        return LoadFailure(path, f"{path}: cannot be read ({type(exc).__name__}: {exc})")
