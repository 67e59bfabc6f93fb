"""ASC, BLF, TRC and MF4 logs through python-can's readers and writers (MF4 needs asammdf).

Frames python-can reads but the rig bus cannot carry (CAN FD, a DLC that disagrees with the
data, an identifier out of range, a non-finite time) are skipped and counted as unparsed.
ASC and MF4 writers are dated from the first frame, so absolute times survive a round trip.
Times are read as exactly as each file holds them (:func:`file_times`): the start of the
file (its header's date) and each frame's time after it as integers, not python-can's epoch
float64; the BLF and MF4 writers take them the same way.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import re
import sys
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from analysis.errors import LogFormatError
from can_bridge.decode import FLAG_ERROR, FLAG_REMOTE, MAX_DLC, Frames, channel_name
from can_bridge.logfiles.blf import open_blf
from can_bridge.logfiles.parsed import ParsedLog

log = logging.getLogger(__name__)


def read_python_can(path: Path, *, exact_times: bool = False) -> ParsedLog:
    """The frames of an ASC, BLF, TRC or MF4 log; ``exact_times``: their times after
    ``time_origin_s`` (the first frame's whole second, as :func:`read_frames` says), else
    epoch seconds (the float64 nearest to the file's time either way)."""
    import can

    suffix = path.suffix.lower()
    problems: list[str] = []
    with _ReaderWarnings() as warned:
        parsed = _read(path, suffix, problems, exact_times, can)
        if suffix == ".asc" and _asc_relative(path):
            t = parsed.frames.timestamp
            back = int(np.count_nonzero(np.diff(t) < 0)) if t.size > 1 else 0
            if back and back >= RELATIVE_BACK_FRACTION * (t.size - 1):
                # python-can takes each time as after the trigger block's start; a log whose
                # header says "relative" and whose times then go back at many frames holds the
                # time since the event before (every event line's, frames or not): read again,
                # summed (a few frames out of order are a disordered absolute log: kept)
                warned.lines.clear()  # the second read's warnings only
                warned.unparsed = 0
                parsed = _read(path, suffix, [], exact_times, can, cumulative=True)
                parsed.problems.insert(
                    0,
                    f"{path}: the header says 'timestamps relative' and {back} frame times go "
                    "back when read as times after the trigger block's start: read as times "
                    "since the event before",
                )
    if warned.lines:
        parsed.problems.append(warned.summary(path))
        parsed.unparsed_lines += warned.unparsed
    return parsed


class _ReaderWarnings(contextlib.AbstractContextManager):
    """While python-can reads a file: its readers' warnings (TRC "Failed to parse message",
    ASC "DLC vs Data Length mismatch", asammdf's errors on a damaged MF4, which asammdf's own
    handler would print) collected for one problem line instead of going to stderr one by
    one, and the errors of a half-built reader's finaliser (asammdf's ``MDF4`` of a truncated
    file raises in ``__del__``) logged at debug level, not printed as a traceback by the
    interpreter."""

    #: python-can's log readers log under can.io (can.io.trc, can.io.asc, ...); asammdf under
    #: its name, with a handler of its own
    LOGGERS = ("can.io", "asammdf")

    def __init__(self):
        self.lines: list[str] = []
        self.unparsed = 0

    def __enter__(self):
        handler = _Collect(self)
        self._saved = []
        for name in self.LOGGERS:
            logger = logging.getLogger(name)
            self._saved.append((logger, logger.handlers, logger.propagate))
            logger.handlers, logger.propagate = [handler], False
        self._hook = sys.unraisablehook
        sys.unraisablehook = _debug_unraisable
        return self

    def __exit__(self, exc_type, *exc):
        try:
            if exc_type is not None:
                # a reader that failed to open, left in a cycle by its exception, is finalised
                # here (only then: a full collection costs ~0.1 s in a process with pydrake)
                gc.collect()
        finally:
            sys.unraisablehook = self._hook
            for logger, handlers, propagate in self._saved:
                logger.handlers, logger.propagate = handlers, propagate
        return False

    def summary(self, path: Path) -> str:
        n = len(self.lines)
        return (
            f"{path}: python-can's reader warned {n} time{'s' if n != 1 else ''} "
            f"(first: {self.lines[0]})"
        )


class _Collect(logging.Handler):
    def __init__(self, into: _ReaderWarnings):
        super().__init__(logging.DEBUG)
        self.into = into

    def emit(self, record: logging.LogRecord) -> None:
        if record.levelno < logging.WARNING:
            log.debug("%s: %s", record.name, record.getMessage())
            return
        text = record.getMessage()
        self.into.lines.append(text)
        if "Failed to parse message" in text:
            self.into.unparsed += 1


def _debug_unraisable(unraisable) -> None:
    log.debug(
        "python-can reader finaliser: %s: %s", unraisable.exc_type.__name__, unraisable.exc_value
    )


def _read(
    path: Path, suffix: str, problems: list[str], exact_times: bool, can, cumulative: bool = False
) -> ParsedLog:
    start_s = 0.0  # the start every frame's time is after (BLF, MF4: the header's)
    error = None
    try:
        if suffix == ".blf":
            reader, problems = open_blf(path)
            # python-can adds the header's start to each object's time in float64: 2.4e-7 s
            # steps at epoch times; the frames' times are kept after it instead
            start_s, reader.start_timestamp = reader.start_timestamp, 0.0
        elif suffix == ".asc":
            reader = _after_block_asc_reader(path, cumulative)
        elif suffix == ".trc":
            reader = can.TRCReader(str(path))
        elif suffix == ".mf4":
            if can.io.mf4.asammdf is None:
                raise LogFormatError(f"{path}: reading MF4 needs asammdf (pip install asammdf)")
            reader = can.MF4Reader(str(path))
            start_s, reader._start_timestamp = reader._start_timestamp, 0.0
            start_us = _datetime_us(reader._mdf.header.start_time)
        else:  # pragma: no cover - registry guards this
            raise LogFormatError(f"{path}: no reader for {suffix}")
    except LogFormatError:
        raise
    except Exception as exc:  # python-can raises assorted errors on foreign files
        error = f"{path}: cannot open as {suffix} log: {exc}"
    if error is not None:
        # (raised here, not in the handler: the half-built reader the exception holds is freed
        # first, inside _ReaderWarnings, which keeps its finaliser's errors off stderr)
        raise LogFormatError(error)
    messages = []
    starts: list[float] = []  # ASC: the trigger block's start of each frame [s]
    skipped_fd = 0
    bad_dlc = 0
    bad_field = 0
    try:
        for msg in reader:
            if msg.is_fd or len(msg.data or b"") > MAX_DLC:
                skipped_fd += 1
                continue
            if not (msg.is_remote_frame or msg.is_error_frame) and msg.dlc != len(msg.data or b""):
                # a corrupt line/object: its DLC and its data disagree (python-can keeps both;
                # found by bench/fuzz: TRC "3" with 8 data bytes decoded as an 8-byte frame)
                bad_dlc += 1
                continue
            if not (
                0 <= msg.arbitration_id <= (0x1FFFFFFF if msg.is_extended_id else 0x7FF)
            ) or not np.isfinite(msg.timestamp):
                # python-can's text readers take any hex number as identifier (atheris: a
                # 180-bit TRC identifier overflowed the uint32 column) and any float as time
                bad_field += 1
                continue
            messages.append(msg)
            if suffix == ".asc":
                starts.append(reader.block_start_s)
    except Exception as exc:  # a corrupt object mid-file: keep what came before it
        problems.append(
            f"{path}: read stopped after {len(messages)} frames: {type(exc).__name__}: {exc}"
        )
    finally:
        try:
            reader.stop()
        except Exception:  # noqa: BLE001 - closing a half-read file must not hide the data
            pass
    unparsed = 0
    if skipped_fd:
        unparsed = skipped_fd
        problems.append(f"{skipped_fd} CAN FD frames skipped (the rig bus is classic CAN)")
    if bad_dlc:
        unparsed += bad_dlc
        problems.append(
            f"{bad_dlc} frames whose DLC disagrees with their number of data bytes skipped"
        )
    if bad_field:
        unparsed += bad_field
        problems.append(
            f"{bad_field} frames with an identifier out of range or a timestamp "
            f"that is not a finite number skipped"
        )
    frames = Frames.from_messages(messages)
    rel = frames.timestamp  # [s] after the start(s)
    if suffix == ".asc":
        start = np.rint(np.asarray(starts, dtype=float) * 1e6).astype(np.int64)
        decimals, tolerance = _asc_decimals(path), 1e-3
    elif suffix == ".trc":
        # python-can's TRC times are epoch float64 (its start + the offset [ms] text): the
        # offsets are microseconds (3 decimals of ms), the start to the microsecond
        start_s = float(getattr(reader, "_start_time", 0.0) or 0.0)
        start = np.full(rel.size, round(start_s * 1e6), np.int64)
        rel = rel - start_s
        decimals, tolerance = 6, 0.25
    elif suffix == ".mf4":
        # float64 seconds after the header's start (to the microsecond): whole nanoseconds
        # where they are within 0.05 ns of one (what the writer below writes)
        start = np.full(rel.size, start_us, np.int64)
        decimals, tolerance = 9, 0.05
    else:  # BLF: the header's start to the millisecond, objects in 10 us or 1 ns ticks
        start = np.full(rel.size, round(start_s * 1e6), np.int64)
        decimals, tolerance = 9, 1e-3
    origin = 0.0
    stamps = file_times(start, rel, decimals, tolerance) if rel.size else None
    if stamps is None:
        frames.timestamp = start / 1e6 + rel
    else:
        origin, after = stamps
        frames.timestamp = after if exact_times else origin + after
    names: list[str] = []
    codes: dict = {}
    chan = np.empty(len(messages), np.uint8)
    for k, msg in enumerate(messages):
        code = codes.get(msg.channel)
        if code is None:
            name = channel_name(msg.channel)
            code = codes[msg.channel] = names.index(name) if name in names else len(names)
            if code == len(names):
                if code >= 255:
                    raise LogFormatError(f"{path}: more than 255 channels in one log")
                names.append(name)
        chan[k] = code
    return ParsedLog(
        frames,
        unparsed,
        problems,
        channels=chan if len(names) > 1 else None,
        channel_names=names,
        time_origin_s=origin if exact_times else 0.0,
    )


#: python-can's BLF writer dates a file from 1990 on (631152000 s) [ms]; earlier: no date
_BLF_FIRST_DATE_MS = 631152000 * 1000
#: The largest whole-second origin [s] :func:`file_times` takes (year 2242): its times in
#: integer nanoseconds stay within int64
_MAX_ORIGIN_S = 2**33


def file_times(
    start_us: np.ndarray, after_s: np.ndarray, decimals: int | None, tolerance: float = 1e-3
) -> tuple[float, np.ndarray] | None:
    """Each frame's time from its start (``start_us``, integer microseconds since the epoch:
    a header's date) and its time after that start (``after_s`` [s], float64 of a text with
    ``decimals`` decimals, or of a count of 10^-decimals s ticks; None: float64 seconds):
    (origin [s], the first frame's whole second; the times [s] after it).

    The time after the start is taken as whole ticks where it is within ``tolerance`` ticks of
    one, and the sum made in integers: each time is the file's, correctly rounded, instead of
    an epoch float64's 2.4e-7 s steps. None for an origin outside 0 .. 2^33 s.
    """
    start_us = np.asarray(start_us, dtype=np.int64)
    after_s = np.asarray(after_s, dtype=float)
    first = start_us[0] / 1e6 + after_s[0]
    if not (math.isfinite(first) and 0 <= first < _MAX_ORIGIN_S):
        return None
    if decimals is None:
        origin = float(math.floor(first))
        return origin, (start_us - int(origin) * 10**6) / 1e6 + after_s
    q = max(decimals, 6)  # the resolution of start + after: 10^-q s
    with np.errstate(invalid="ignore", over="ignore"):
        scaled = after_s * 10.0**decimals
        ticks = np.rint(scaled)
        ok = (np.abs(scaled - ticks) <= tolerance) & (
            np.abs(ticks) < 2.0**53 / 10 ** (q - decimals)
        )
    total = start_us * 10 ** (q - 6) + np.where(ok, ticks, 0).astype(np.int64) * 10 ** (
        q - decimals
    )
    ok &= (start_us >= 0) & (start_us < _MAX_ORIGIN_S * 10**6)  # no int64 overflow below
    scale = 10**q
    origin = float(total[0] // scale) if ok[0] else float(math.floor(first))
    after = (total - int(origin) * scale) / float(scale)
    if not ok.all():  # not whole ticks: the float64 sum (as python-can's, after the origin)
        bad = ~ok
        after[bad] = (start_us[bad] - int(origin) * 10**6) / 1e6 + after_s[bad]
    return origin, after


def _datetime_us(when: datetime) -> int:
    """A datetime as integer microseconds since the epoch (naive: local time, as python-can)."""
    if when.tzinfo is None:
        when = when.astimezone()
    return (when - datetime(1970, 1, 1, tzinfo=timezone.utc)) // timedelta(microseconds=1)


#: An ASC frame line's time: digits, a point, its decimals, then a channel number or CANFD
_ASC_TIME = re.compile(rb"^[ \t]*\d+\.(\d+)[ \t]+(?:\d+|CANFD)[ \t]", re.MULTILINE)


def _asc_decimals(path: Path, head_bytes: int = 1 << 20) -> int:
    """The decimals of the frame times in the first ``head_bytes`` of an ASC file (6 without
    any: python-can's and CANoe's); at most 9."""
    with open(path, "rb") as fh:
        head = fh.read(head_bytes)
    found = [len(m.group(1)) for m in _ASC_TIME.finditer(head)]
    return min(max(found), 9) if found else 6


#: share of frames whose time goes back that makes a "timestamps relative" ASC read as times
#: since the event before (a log of deltas goes back at about every other frame)
RELATIVE_BACK_FRACTION = 0.1
#: an ASC header line "base hex|dec timestamps relative"
_ASC_RELATIVE = re.compile(
    rb"^[ \t]*base[ \t]+(?:hex|dec)[ \t]+timestamps[ \t]+relative", re.I | re.M
)
#: an event line's time: seconds and their decimals
_ASC_EVENT_TIME = re.compile(r"^([ \t]*)(\d+)\.(\d{1,9})(?=[ \t])")
_ASC_BLOCK = re.compile(r"^[ \t]*begin[ \t]+triggerblock", re.I)


def _asc_relative(path: Path, head_bytes: int = 1 << 16) -> bool:
    """Whether the ASC file's header declares relative time stamps."""
    with open(path, "rb") as fh:
        return _ASC_RELATIVE.search(fh.read(head_bytes)) is not None


class _SummedTimes:
    """The lines of an ASC file with each event's time (the time since the event before it)
    replaced by the sum since its trigger block's start, exactly (integer nanoseconds), as
    python-can's reader takes them; other lines as they are."""

    def __init__(self, path: Path):
        self._file = open(path, encoding="utf-8")
        self._ns = 0

    def __iter__(self):
        return self

    def __next__(self) -> str:
        line = next(self._file)
        if _ASC_BLOCK.match(line):
            self._ns = 0
            return line
        m = _ASC_EVENT_TIME.match(line)
        if m is None:
            return line
        self._ns += int(m.group(2)) * 10**9 + int(m.group(3).ljust(9, "0"))
        sec, ns = divmod(self._ns, 10**9)
        return f"{m.group(1)}{sec}.{ns:09d}{line[m.end() :]}"

    def close(self) -> None:
        self._file.close()


def _after_block_asc_reader(path: Path, cumulative: bool = False):
    """python-can's ASCReader whose frame times are the time text after its trigger block's
    start (``block_start_s`` [s, Unix time]: the block's date, as python-can reads it);
    ``cumulative``: each event's time text summed from the block's start (:class:`_SummedTimes`)."""
    import can

    class AfterBlockASCReader(can.ASCReader):
        block_start_s = 0.0

        def _datetime_to_timestamp(self, datetime_string: str) -> float:
            # python-can adds what this returns to each time text: kept apart instead
            self.block_start_s = can.ASCReader._datetime_to_timestamp(datetime_string)
            return 0.0

    source = _SummedTimes(path) if cumulative else str(path)
    return AfterBlockASCReader(source, relative_timestamp=False)


def write_python_can(
    frames: Frames, path: Path, name: Path | None = None, time_origin_s: float = 0.0
) -> list[str]:
    """Write ``frames`` (times [s] after ``time_origin_s``, whole seconds) as ASC, BLF, TRC or
    MF4 by the suffix of ``path``; ``name``: the file name a TRC header gives. Returns the
    problem line of the frames the format's writer cannot store (left out), or none."""
    import can

    suffix = path.suffix.lower()
    problems: list[str] = []
    if suffix == ".trc":
        # python-can's TRCWriter has no remote or error frames: it drops each with a warning;
        # left out here instead, counted in one line
        odd = (frames.flags & (FLAG_REMOTE | FLAG_ERROR)) != 0
        if odd.any():
            n_err = int(np.count_nonzero(frames.flags[odd] & FLAG_ERROR))
            problems.append(
                f"{Path(name or path)}: {int(odd.sum())} frames python-can's TRC writer cannot "
                f"store left out ({int(odd.sum()) - n_err} remote, {n_err} error)"
            )
            frames = frames.take(~odd)
    after = frames.timestamp
    first = time_origin_s + float(after[0]) if len(frames) else 0.0
    epoch = frames
    if time_origin_s:
        epoch = Frames(
            after + time_origin_s, frames.arbitration_id, frames.dlc, frames.data, frames.flags
        )
        epoch.channel = frames.channel
    if suffix == ".asc":
        # The ASC header holds the start time to the millisecond: anchor the (microsecond)
        # relative timestamps on a whole millisecond so absolute times survive the round trip.
        start = np.floor(first * 1000) / 1000
        writer = dated_asc_writer(path, start)
        writer.log_event("pals convert", timestamp=start)
    elif suffix == ".blf":
        # dated from its first frame's millisecond (the header's resolution), the objects in
        # whole nanoseconds after it
        origin_ns = int(time_origin_s) * 10**9
        ns = origin_ns + np.rint(after * 1e9).astype(np.int64)
        start_ms = int(ns[0]) // 10**6 if len(frames) else 0
        if start_ms < _BLF_FIRST_DATE_MS:  # no date python-can writes: the times from 0 s
            start_ms = 0
        writer = _exact_blf_writer(path, start_ms)
        epoch = Frames(
            (ns - start_ms * 10**6) / 1e9,
            frames.arbitration_id,
            frames.dlc,
            frames.data,
            frames.flags,
        )
    elif suffix == ".trc":
        writer = can.TRCWriter(str(path), channel=1)  # dated from its first frame
        # the header names the file; a conversion writes a temporary one first
        writer.filepath = str(Path(name or path).resolve())
    elif suffix == ".mf4":
        if can.io.mf4.asammdf is None:
            raise LogFormatError(f"{path}: writing MF4 needs asammdf (pip install asammdf)")
        # dated from its first frame's microsecond; each time float64 seconds after it
        origin_ns = int(time_origin_s) * 10**9
        ns = origin_ns + np.rint(after * 1e9).astype(np.int64)
        start_us = int(ns[0]) // 1000 if len(frames) else 0
        writer = dated_mf4_writer(path, start_us / 1e6, start_us=start_us)
        epoch = Frames(
            (ns - start_us * 1000) / 1e9,
            frames.arbitration_id,
            frames.dlc,
            frames.data,
            frames.flags,
        )
    else:  # pragma: no cover
        raise LogFormatError(f"{path}: no writer for {suffix}")
    epoch.channel = frames.channel
    try:
        for msg in epoch.to_messages():
            msg.channel = None if suffix != ".mf4" else msg.channel
            writer.on_message_received(msg)
    finally:
        writer.stop()
    return problems


def _exact_blf_writer(path: Path, start_ms: int):
    """python-can's BLFWriter dated ``start_ms`` [ms, Unix time] whose frames' times are
    seconds after it, written as whole nanoseconds (python-can's truncates the float64
    difference of epoch seconds: up to 2.4e-7 s off)."""
    import can
    from can.io import blf

    class ExactBLFWriter(can.BLFWriter):
        def _add_object(self, obj_type: int, data: bytes, timestamp: float | None = None):
            # python-can's, with ``timestamp`` [s] after the start and rounded to the ns
            after = self._after_s if timestamp is None else timestamp
            self._after_s = after
            self.stop_timestamp = start_ms / 1000 + after
            ns = max(round(after * 1e9), 0)
            header_size = blf.OBJ_HEADER_BASE_STRUCT.size + blf.OBJ_HEADER_V1_STRUCT.size
            obj_size = header_size + len(data)
            self._buffer.append(
                blf.OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", header_size, 1, obj_size, obj_type)
            )
            self._buffer.append(blf.OBJ_HEADER_V1_STRUCT.pack(blf.TIME_ONE_NANS, 0, 0, ns))
            self._buffer.append(data)
            padding_size = len(data) % 4
            if padding_size:
                self._buffer.append(b"\x00" * padding_size)
            self._buffer_size += obj_size + padding_size
            self.object_count += 1
            if self._buffer_size >= self.max_container_size:
                self._flush()

    writer = ExactBLFWriter(str(path), channel=1)
    writer._after_s = 0.0
    writer.start_timestamp = start_ms / 1000
    return writer


def dated_asc_writer(path: str | Path, start_s: float, channel: int = 1):
    """python-can's ASCWriter whose ``date`` line is ``start_s`` [s, Unix time] (python-can's
    is the moment the file is opened); its ``Begin Triggerblock`` is dated from the first
    frame or event, as python-can dates it."""
    import can

    class DatedASCWriter(can.ASCWriter):
        def __init__(self, file, **kwargs):
            self._date_line = datetime.fromtimestamp(start_s)  # local time, as python-can's
            super().__init__(file, **kwargs)

        def _format_header_datetime(self, dt: datetime) -> str:
            # called first for the date line (from __init__), then for the trigger block
            date, self._date_line = self._date_line, None
            return super()._format_header_datetime(date or dt)

    return DatedASCWriter(str(path), channel=channel)


def dated_mf4_writer(path: str | Path, start_s: float, start_us: int | None = None):
    """python-can's MF4Writer with its header start time at ``start_s`` [s, Unix time].

    python-can's sets the header to the moment the file is opened and stores every frame's
    time relative to it; a log recorded earlier then reads (in asammdf, against the header)
    at large negative times. The header start and the writer's time origin are set together,
    as asammdf's author advises (python-can's GitHub thread "Dealing with negative timestamps -
    MF4Writer"). ``start_us``: the start as integer microseconds instead; the frames' times
    are then given in seconds after it (float64 of small numbers, not of epoch seconds).
    """
    import can

    writer = can.MF4Writer(str(path))
    if start_us is None:
        writer._mdf.header.start_time = datetime.fromtimestamp(start_s, timezone.utc)
        writer._start_time = writer.last_timestamp = start_s
        return writer
    # ``start_us``: the start in integer microseconds, the frames' times seconds after it
    epoch = datetime(1970, 1, 1, tzinfo=timezone.utc)
    writer._mdf.header.start_time = epoch + timedelta(microseconds=start_us)
    writer._start_time = writer.last_timestamp = 0.0
    return writer
