"""The CAN log formats by suffix: :data:`FORMATS`, :func:`read_frames`, :func:`write_frames`."""

from __future__ import annotations

import logging
import stat
from pathlib import Path
from typing import Callable

import numpy as np

from analysis.errors import LogFormatError
from can_bridge.decode import Frames
from can_bridge.logfiles.candump import read_candump
from can_bridge.logfiles.candump_writer import write_candump
from can_bridge.logfiles.parsed import ParsedLog
from can_bridge.logfiles.python_can_formats import read_python_can, write_python_can

log = logging.getLogger(__name__)

#: suffix -> (reader, writer, description)
FORMATS: dict[
    str, tuple[Callable[[Path], ParsedLog], Callable[[Frames, Path, Path | None], None], str]
] = {
    ".log": (
        lambda p: read_candump(p),
        lambda f, p, name=None: write_candump(f, p),
        "candump -L text",
    ),
    ".asc": (read_python_can, write_python_can, "Vector ASCII"),
    ".blf": (read_python_can, write_python_can, "Vector binary logging format"),
    ".trc": (read_python_can, write_python_can, "PEAK trace"),
    ".mf4": (read_python_can, write_python_can, "ASAM MDF 4 bus logging (needs asammdf)"),
}
#: File suffixes of the CAN log formats (MCAP is told by its magic bytes, not by suffix).
CAN_SUFFIXES = tuple(FORMATS)


def check_input(path: Path) -> str:
    if not path.exists():
        raise LogFormatError(f"{path}: no such file")
    if path.is_dir():
        raise LogFormatError(f"{path}: is a directory, not a CAN log")
    if not stat.S_ISREG(path.stat().st_mode):
        # a FIFO or device would block open()/read() forever (found by bench/fuzz)
        raise LogFormatError(f"{path}: not a regular file (FIFO, socket or device), not a CAN log")
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise LogFormatError(
            f"{path}: unknown CAN log format {suffix or '(no suffix)'!r}; "
            f"known: {', '.join(FORMATS)}"
        )
    return suffix


def read_frames(path: str | Path, *, exact_times: bool = False) -> ParsedLog:
    """Every classic CAN frame of the log at ``path`` (format by suffix).

    ``exact_times``: timestamps in seconds after ``time_origin_s`` (the whole second of the
    first frame), exact to the file's resolution: a candump log's to its last digit, ASC's to
    its text's, BLF's to its ticks (10 us or 1 ns), TRC's to the microsecond, MF4's float64
    after its header's start (epoch seconds in float64 step by 2.4e-7 s).
    """
    path = Path(path)
    suffix = check_input(path)
    try:
        if suffix == ".log":
            parsed = read_candump(path, exact_times=exact_times)
        else:
            parsed = read_python_can(path, exact_times=exact_times)
    except PermissionError:
        raise LogFormatError(f"{path}: permission denied") from None
    if exact_times and suffix != ".log" and not parsed.time_origin_s and len(parsed.frames):
        # times the exact reading cannot place (before 1970, beyond 2242): as they are
        origin = float(np.floor(parsed.frames.timestamp[0]))
        if np.isfinite(origin) and origin:
            parsed.frames.timestamp -= origin
            parsed.time_origin_s = origin
    for p in parsed.problems:
        log.warning(p)
    if parsed.unparsed_lines > len(parsed.problems) and suffix == ".log":
        log.warning("%s: %d lines did not parse in all", path, parsed.unparsed_lines)
    return parsed


def write_frames(
    frames: Frames,
    path: str | Path,
    *,
    name: str | Path | None = None,
    time_origin_s: float = 0.0,
) -> list[str]:
    """Write ``frames`` to ``path`` in the format of its suffix. ``name``: the file name a
    header gives (TRC names its file), when ``path`` is a temporary file renamed to it.
    ``time_origin_s``: whole seconds the frames' times are after (:func:`read_frames`'s
    ``exact_times``), so BLF and MF4 are written to their resolution. Returns one problem line
    per kind of frame the format cannot store (left out), none when every frame is written."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise LogFormatError(
            f"{path}: unknown CAN log format {suffix or '(no suffix)'!r}; "
            f"known: {', '.join(FORMATS)}"
        )
    if path.is_dir():
        raise LogFormatError(f"{path}: is a directory")
    name = None if name is None else Path(name)
    if suffix == ".log":
        if time_origin_s:  # microsecond text: the epoch float64's 2.4e-7 s steps round away
            frames = Frames(
                frames.timestamp + time_origin_s,
                frames.arbitration_id,
                frames.dlc,
                frames.data,
                frames.flags,
                frames.channel,
            )
        FORMATS[suffix][1](frames, path, name)
        return []
    return write_python_can(frames, path, name, time_origin_s)
