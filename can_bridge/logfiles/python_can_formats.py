"""ASC, BLF, TRC and MF4 logs through python-can's readers and writers (MF4 needs asammdf).

Frames python-can reads but the rig bus cannot carry (CAN FD, a DLC that disagrees with the
data, an identifier out of range, a non-finite time) are skipped and counted as unparsed.
ASC and MF4 writers are dated from the first frame, so absolute times survive a round trip.
"""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from analysis.errors import LogFormatError
from can_bridge.decode import MAX_DLC, Frames
from can_bridge.logfiles.blf import open_blf
from can_bridge.logfiles.parsed import ParsedLog


def read_python_can(path: Path) -> ParsedLog:
    import can

    suffix = path.suffix.lower()
    problems: list[str] = []
    try:
        if suffix == ".blf":
            reader, problems = open_blf(path)
        elif suffix == ".asc":
            reader = can.ASCReader(str(path), relative_timestamp=False)
        elif suffix == ".trc":
            reader = can.TRCReader(str(path))
        elif suffix == ".mf4":
            if can.io.mf4.asammdf is None:
                raise LogFormatError(f"{path}: reading MF4 needs asammdf (pip install asammdf)")
            reader = can.MF4Reader(str(path))
        else:  # pragma: no cover - registry guards this
            raise LogFormatError(f"{path}: no reader for {suffix}")
    except LogFormatError:
        raise
    except Exception as exc:  # python-can raises assorted errors on foreign files
        raise LogFormatError(f"{path}: cannot open as {suffix} log: {exc}") from None
    messages = []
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
    names: list[str] = []
    codes: dict = {}
    chan = np.empty(len(messages), np.uint8)
    for k, msg in enumerate(messages):
        code = codes.get(msg.channel)
        if code is None:
            name = _channel_label(msg.channel)
            code = codes[msg.channel] = names.index(name) if name in names else len(names)
            if code == len(names):
                if code >= 255:
                    raise LogFormatError(f"{path}: more than 255 channels in one log")
                names.append(name)
        chan[k] = code
    return ParsedLog(
        frames, unparsed, problems, channels=chan if len(names) > 1 else None, channel_names=names
    )


def _channel_label(channel) -> str:
    """A python-can message's channel as a name (as ``Frames.from_messages`` names it)."""
    if channel is None:
        return "can0"
    if isinstance(channel, int) or (isinstance(channel, str) and channel.isdigit()):
        return f"can{channel}"
    return str(channel)


def write_python_can(frames: Frames, path: Path, name: Path | None = None) -> None:
    import can

    suffix = path.suffix.lower()
    first = float(frames.timestamp[0]) if len(frames) else 0.0
    if suffix == ".asc":
        # The ASC header holds the start time to the millisecond: anchor the (microsecond)
        # relative timestamps on a whole millisecond so absolute times survive the round trip.
        start = np.floor(first * 1000) / 1000
        writer = dated_asc_writer(path, start)
        writer.log_event("pals convert", timestamp=start)
    elif suffix == ".blf":
        writer = can.BLFWriter(str(path), channel=1)  # dated from its first frame
    elif suffix == ".trc":
        writer = can.TRCWriter(str(path), channel=1)  # dated from its first frame
        # the header names the file; a conversion writes a temporary one first
        writer.filepath = str(Path(name or path).resolve())
    elif suffix == ".mf4":
        if can.io.mf4.asammdf is None:
            raise LogFormatError(f"{path}: writing MF4 needs asammdf (pip install asammdf)")
        writer = dated_mf4_writer(path, first)
    else:  # pragma: no cover
        raise LogFormatError(f"{path}: no writer for {suffix}")
    try:
        for msg in frames.to_messages():
            msg.channel = None if suffix != ".mf4" else msg.channel
            writer.on_message_received(msg)
    finally:
        writer.stop()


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


def dated_mf4_writer(path: str | Path, start_s: float):
    """python-can's MF4Writer with its header start time at ``start_s`` [s, Unix time].

    python-can's sets the header to the moment the file is opened and stores every frame's
    time relative to it; a log recorded earlier then reads (in asammdf, against the header)
    at large negative times. The header start and the writer's time origin are set together,
    as asammdf's author advises (python-can's GitHub thread "Dealing with negative timestamps -
    MF4Writer").
    """
    import can

    writer = can.MF4Writer(str(path))
    writer._mdf.header.start_time = datetime.fromtimestamp(start_s, timezone.utc)
    writer._start_time = writer.last_timestamp = start_s
    return writer
