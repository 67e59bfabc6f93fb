"""``pals convert`` library side: CAN logs between python-can formats, and CAN log -> MCAP.

* ``.log``/``.asc``/``.blf``/``.trc``/``.mf4`` -> any of them: every classic CAN frame, as read
  (:func:`can_bridge.logfiles.read_frames`, :func:`can_bridge.logfiles.write_frames`).
* CAN log -> ``.mcap``: the decoded signals on the schema topics (the loader's cleaned read of
  one channel, aligned per topic as ``pals report`` aligns them), every raw frame of the source
  on ``/can/raw`` (all channels, repeats, times as logged), and a ``pals_convert`` metadata
  record with the source, the channel and the frame counts. Times stay absolute [s].
* ``.mcap`` (with ``/can/raw``) -> a CAN log: its raw frames, each on its own channel.

The output is written to ``<out>.partial`` and renamed on success, so a failed conversion
never leaves a half-written file under the requested name.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from analysis.errors import LogFormatError
from can_bridge.dbc import load_layout
from can_bridge.decode import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, MAX_DLC, Frames
from can_bridge.logfiles import FORMATS, read_frames, write_frames
from can_bridge.logfiles.decoded import decode_parsed, require_channel

log = logging.getLogger(__name__)

MCAP_SUFFIX = ".mcap"
#: Rows per MCAP write call (the writer formats each block as Python objects).
BLOCK_ROWS = 65536


@dataclass
class ConvertResult:
    """What a conversion wrote: ``frames`` raw frames, ``samples`` decoded topic samples (MCAP
    only), ``counts`` as :class:`can_bridge.logfiles.DecodedCanLog` (``unparsed_lines`` etc.),
    ``problems`` one line each, ``topics`` the MCAP topics written, ``channel`` the channel
    decoded (MCAP output) or written (``channel=`` to a CAN log), None: all of them."""

    source: str
    output: str
    frames: int
    samples: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    topics: list[str] = field(default_factory=list)
    channel: str | None = None


def _suffix(path: Path, role: str) -> str:
    suffix = path.suffix.lower()
    if suffix not in FORMATS and suffix != MCAP_SUFFIX:
        raise LogFormatError(
            f"{path}: unknown {role} format {suffix or '(no suffix)'!r}; known: "
            f"{', '.join([*FORMATS, MCAP_SUFFIX])}"
        )
    return suffix


def convert_log(
    source: str | os.PathLike,
    output: str | os.PathLike,
    *,
    dbc=None,
    encoding: str = "protobuf",
    channel: str | None = None,
) -> ConvertResult:
    """Convert ``source`` to ``output``, formats by suffix (see the module docstring).

    ``channel``: of a log of several interfaces, to MCAP: decode this channel's frames (without
    it: the one the rig's TPDOs are on, :func:`can_bridge.logfiles.decoded.choose_channel`),
    ``/can/raw`` keeps every channel's; to a CAN log: write only this channel's frames.
    LogFormatError when the log has no such channel.
    """
    src, dst = Path(source), Path(output)
    if not src.exists():
        raise LogFormatError(f"{src}: no such file")
    if src.is_dir():
        raise LogFormatError(f"{src}: is a directory, not a CAN log")
    in_suffix, out_suffix = _suffix(src, "input"), _suffix(dst, "output")
    if dst.exists() and src.resolve() == dst.resolve():
        raise LogFormatError(f"{dst}: output is the input file")
    if dst.is_dir():
        raise LogFormatError(f"{dst}: is a directory")
    if dst.parent and not dst.parent.exists():
        raise LogFormatError(f"{dst.parent}: output directory does not exist")
    if in_suffix == MCAP_SUFFIX and out_suffix == MCAP_SUFFIX:
        raise LogFormatError("MCAP -> MCAP is not a conversion; copy the file")

    # the writers pick the format from the suffix: keep it on the temporary file
    partial = dst.with_name(f"{dst.stem}.partial{dst.suffix}")
    try:
        if out_suffix == MCAP_SUFFIX:
            result = _can_to_mcap(src, partial, dbc, encoding, channel)
        else:
            if in_suffix == MCAP_SUFFIX:
                frames, codes, names, problems, counts, origin = _mcap_raw_frames(src)
            else:
                # times after the whole second of the first frame, as exact as the file has them
                parsed = read_frames(src, exact_times=True)
                frames, problems = parsed.frames, list(parsed.problems)
                origin = parsed.time_origin_s
                codes, names = parsed.channels, parsed.channel_names or [frames.channel]
                counts = {"total": len(frames), "unparsed_lines": parsed.unparsed_lines}
            if len(frames) == 0:
                raise LogFormatError(
                    f"{src}: no CAN frames to convert" + (f" ({problems[0]})" if problems else "")
                )
            if channel is not None:
                frames, codes, names = _one_channel(src, frames, codes, names, channel)
            problems += _write_channels(frames, codes, names, partial, dst, origin)
            result = ConvertResult(
                str(src), str(dst), len(frames), counts=counts, problems=problems, channel=channel
            )
        os.replace(partial, dst)
    finally:
        if partial.exists():
            partial.unlink()
    result.output = str(dst)
    return result


def _one_channel(src: Path, frames: Frames, codes, names: list[str], channel: str):
    """The frames of ``channel`` only: (frames, codes None, [channel])."""
    require_channel(src, names, channel)
    if codes is not None:
        frames = frames.take(codes == names.index(channel))
    frames.channel = channel
    return frames, None, [channel]


def _write_channels(
    frames: Frames, codes, names: list[str], out: Path, dst: Path, origin_s: float = 0.0
) -> list[str]:
    """Write ``frames`` (``codes``: each frame's index into ``names``, None: one channel; times
    after ``origin_s``) to ``out`` in the format of its suffix; a candump log names each
    frame's own channel. Returns the problem line of a format whose writer merges the channels
    onto one."""
    if codes is None or len(names) < 2:
        frames.channel = names[0] if names else frames.channel
        # a TRC header names the final file
        return write_frames(frames, out, name=dst, time_origin_s=origin_s)
    if out.suffix.lower() != ".log":
        left_out = write_frames(frames, out, name=dst, time_origin_s=origin_s)
        return [
            f"{dst}: the {out.suffix.lower()} writer keeps one channel: the frames of "
            f"{', '.join(sorted(names))} are written on one"
        ] + left_out
    # each channel's lines by the vectorized writer, put back in the frames' order
    lines: list[bytes] = [b""] * len(frames)
    for k, name in enumerate(names):
        rows = np.flatnonzero(codes == k)
        if not rows.size:
            continue
        part = frames.take(rows)
        part.channel = name
        write_frames(part, out, time_origin_s=origin_s)
        for i, line in zip(rows.tolist(), out.read_bytes().splitlines(keepends=True)):
            lines[i] = line
    out.write_bytes(b"".join(lines))
    return []


def _can_to_mcap(
    src: Path, out: Path, dbc, encoding: str = "protobuf", channel: str | None = None
) -> ConvertResult:
    # the source is read once: /can/raw gets every frame as the source has it (all channels,
    # repeats, times as logged), the topics the loader's cleaned read of one channel (repeats
    # dropped, clock steps split) of the same frames
    parsed = read_frames(src, exact_times=True)
    db = dbc if hasattr(dbc, "messages") else load_layout(dbc)
    decoded = decode_parsed(src, parsed, db, keep_raw=False, channel=channel)
    return write_can_mcap(src, out, decoded, parsed, encoding)


def write_can_mcap(
    src: Path, out: Path, decoded, parsed, encoding: str = "protobuf"
) -> ConvertResult:
    """The MCAP file of a CAN log: the topics of ``decoded`` (a
    :class:`can_bridge.logfiles.DecodedCanLog`) and every frame of ``parsed`` (its
    :class:`can_bridge.logfiles.ParsedLog`) on ``/can/raw``, both read with ``exact_times``.

    Each message's log time is the source's time in integer nanoseconds (the whole-second
    origin plus the exact time after it), its ``time_s`` the float64 nearest to it.
    """
    from analysis import schema
    from analysis.log_tables import can_messages_to_topics  # pandas lives in analysis
    from can_bridge.logfiles.mcap_writer import McapLogWriter

    origin = float(decoded.time_origin_s)
    t0 = decoded.start_time_s
    raw = parsed.frames
    if origin + t0 < 0 or (len(raw) and origin + float(raw.timestamp.min()) < 0):
        raise LogFormatError(f"{src}: negative timestamps cannot be written to MCAP")
    names = parsed.channel_names or [raw.channel]
    codes = parsed.channels if parsed.channels is not None else np.zeros(len(raw), np.uint8)
    topics = can_messages_to_topics(decoded.messages, start_time_s=t0)
    decoded.messages = {}  # the topic tables hold the signals now: free the arrays
    samples = 0
    stamps = _Stamps(origin)
    # one merge at the end: every channel's messages in log-time order (no interval flushes)
    with McapLogWriter(
        out, atomic=False, flush_interval_s=float("inf"), encoding=encoding
    ) as writer:
        topic_names = sorted(topics)
        for name in list(topics):
            df = topics.pop(name)  # the writer holds the arrays until it merges: free the table
            topic = schema.TOPICS_BY_NAME[name]
            signals = [c for c in df.columns if c != schema.TIME]
            writer.add_topic(topic, signals)
            # back to the log's absolute time: raw frames and signals share one clock; the
            # writer encodes slice by slice (bounded memory of the JSON text)
            time_s, ns = stamps(df[schema.TIME].to_numpy() + t0)
            writer.write_block(name, time_s, df[signals].to_numpy(dtype=float), log_time_ns=ns)
            samples += len(df)
            del df
        _write_raw(writer, raw, codes, names, stamps)
        meta = {"source": str(src), "start_time_s": repr(origin + t0)}
        if decoded.channel is not None:
            meta["channel"] = decoded.channel
        meta.update({f"frames_{k}": v for k, v in decoded.counts.items()})
        writer.add_metadata("pals_convert", meta)
    return ConvertResult(
        str(src),
        str(out),
        len(raw),
        samples,
        dict(decoded.counts),
        list(decoded.problems),
        topic_names,
        decoded.channel,
    )


class _Stamps:
    """Times [s] after a whole-second origin -> (float64 epoch seconds, integer ns)."""

    def __init__(self, origin_s: float) -> None:
        self.origin_s = origin_s
        self.origin_ns = int(origin_s) * 10**9

    def __call__(self, after_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # the sources' times are whole nanoseconds (or coarser) after the origin
        rel_ns = np.rint(np.asarray(after_s, dtype=float) * 1e9).astype(np.int64)
        return self.origin_s + rel_ns / 1e9, self.origin_ns + rel_ns


def _write_raw(writer, raw: Frames, codes: np.ndarray, names: list[str], stamps) -> None:
    """Every frame of ``raw`` on ``/can/raw``, each named by its channel (``codes``: index into
    ``names``): per run of the same kind (11-bit, 29-bit, error) in log order, one block per
    channel of the run (the writer merges by log time; equal times keep the write order).
    ``stamps``: the frames' times after the origin -> (time_s, log time [ns])."""
    kind = np.where(
        (raw.flags & FLAG_ERROR) != 0, 2, np.where((raw.flags & FLAG_EXTENDED) != 0, 1, 0)
    )
    edges = np.flatnonzero(np.diff(kind)) + 1
    for lo, hi in zip([0, *edges.tolist()], [*edges.tolist(), len(raw)]):
        if hi <= lo:
            continue
        run = codes[lo:hi]
        for k, name in enumerate(names):
            rows = lo + np.flatnonzero(run == k) if len(names) > 1 else np.arange(lo, hi)
            if not rows.size:
                continue
            if kind[lo] == 2:
                time_s, ns = stamps(raw.timestamp[rows])
                for t, n in zip(time_s.tolist(), ns.tolist()):
                    writer.write_raw_can(t, 0, b"", is_error=True, channel=name, log_time_ns=n)
                continue
            for a in range(0, rows.size, BLOCK_ROWS):
                r = rows[a : a + BLOCK_ROWS]
                time_s, ns = stamps(raw.timestamp[r])
                writer.write_raw_can_block(
                    time_s,
                    raw.arbitration_id[r],
                    raw.data[r],
                    raw.dlc[r],
                    is_extended=bool(kind[lo] == 1),
                    is_remote=(raw.flags[r] & FLAG_REMOTE) != 0,
                    channel=name,
                    log_time_ns=ns,
                )


def _mcap_raw_frames(src: Path):
    """The ``/can/raw`` frames of an MCAP file in time order: (frames, each frame's index into
    the channel names or None for one channel, the names, problems, counts, the whole seconds
    the frames' times are after)."""
    from can_bridge.logfiles.mcap_reader import read_mcap

    mlog = read_mcap(src, exact_times=True)
    raw = mlog.raw_can
    problems = list(mlog.warnings)
    if raw is None or len(raw["time_s"]) == 0:
        raise LogFormatError(f"{src}: MCAP has no raw CAN frames (/can/raw) to convert")
    t = np.asarray(raw["time_s"], dtype=float)
    order = np.argsort(t, kind="stable")
    data_list = list(raw["data"])  # once (per frame it made the conversion quadratic)
    payloads = [data_list[k] for k in order.tolist()]
    n = len(order)
    data = np.zeros((n, MAX_DLC), np.uint8)
    for i, payload in enumerate(payloads):
        payload = bytes(payload or b"")[:MAX_DLC]
        data[i, : len(payload)] = np.frombuffer(payload, np.uint8)
    dlc = np.minimum(np.asarray(raw["dlc"], dtype=np.int64)[order], MAX_DLC)
    flags = np.where(np.asarray(raw["is_extended"], dtype=bool)[order], FLAG_EXTENDED, 0)
    if "is_remote" in raw:  # absent in files written before the field existed
        flags = np.where(
            np.asarray(raw["is_remote"], dtype=bool)[order], flags | FLAG_REMOTE, flags
        )
    flags = np.where(np.asarray(raw["is_error"], dtype=bool)[order], FLAG_ERROR, flags)
    labels = [str(c) if c else "can0" for c in raw["channel"]]
    names = list(dict.fromkeys(labels[k] for k in order.tolist()))  # in order of appearance
    codes = None
    if len(names) > 255:
        raise LogFormatError(f"{src}: more than 255 channels in one log")
    if len(names) > 1:
        index = {name: k for k, name in enumerate(names)}
        codes = np.array([index[c] for c in labels], np.uint8)[order]
    frames = Frames(t[order], np.asarray(raw["arbitration_id"])[order], dlc, data, flags, names[0])
    counts = {"total": n, "unparsed_lines": 0}
    return frames, codes, names, problems, counts, mlog.time_origin_s
