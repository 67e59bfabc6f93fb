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
    first frame); a candump log's are then exact to its last digit (python-can's readers give
    float64 epoch seconds: theirs keep its steps of 2.4e-7 s).
    """
    path = Path(path)
    suffix = check_input(path)
    try:
        if suffix == ".log" and exact_times:
            parsed = read_candump(path, exact_times=True)
        else:
            parsed = FORMATS[suffix][0](path)
    except PermissionError:
        raise LogFormatError(f"{path}: permission denied") from None
    if exact_times and suffix != ".log" and len(parsed.frames):
        origin = float(np.floor(parsed.frames.timestamp[0]))
        if np.isfinite(origin) and origin:
            parsed.frames.timestamp -= origin
            parsed.time_origin_s = origin
    for p in parsed.problems:
        log.warning(p)
    if parsed.unparsed_lines > len(parsed.problems) and suffix == ".log":
        log.warning("%s: %d lines did not parse in all", path, parsed.unparsed_lines)
    return parsed


def write_frames(frames: Frames, path: str | Path, *, name: str | Path | None = None) -> None:
    """Write ``frames`` to ``path`` in the format of its suffix. ``name``: the file name a
    header gives (TRC names its file), when ``path`` is a temporary file renamed to it."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise LogFormatError(
            f"{path}: unknown CAN log format {suffix or '(no suffix)'!r}; "
            f"known: {', '.join(FORMATS)}"
        )
    if path.is_dir():
        raise LogFormatError(f"{path}: is a directory")
    FORMATS[suffix][1](frames, path, None if name is None else Path(name))
