"""``pals convert`` library side: CAN logs between python-can formats, and CAN log -> MCAP.

* ``.log``/``.asc``/``.blf``/``.trc``/``.mf4`` -> any of them: every classic CAN frame, as read
  (:func:`can_bridge.logfiles.read_frames`, :func:`can_bridge.logfiles.write_frames`).
* CAN log -> ``.mcap``: the decoded signals on the schema topics (aligned per topic exactly as
  ``pals report`` aligns them, :func:`analysis.log_tables.can_messages_to_topics`), every raw
  frame on ``/can/raw``, and a ``pals_convert`` metadata record with the source and the frame
  counts. Times in the MCAP stay the log's absolute timestamps [s].
* ``.mcap`` (with ``/can/raw``) -> a CAN log: its raw frames.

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
from can_bridge.decode import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, MAX_DLC, Frames
from can_bridge.logfiles import FORMATS, read_can_log, read_frames, write_frames

log = logging.getLogger(__name__)

MCAP_SUFFIX = ".mcap"
#: Rows per MCAP write call (the writer formats each block as Python objects).
BLOCK_ROWS = 65536


@dataclass
class ConvertResult:
    """What a conversion wrote: ``frames`` raw frames, ``samples`` decoded topic samples (MCAP
    only), ``counts`` as :class:`can_bridge.logfiles.DecodedCanLog` (``unparsed_lines`` etc.),
    ``problems`` one line each, ``topics`` the MCAP topics written."""

    source: str
    output: str
    frames: int
    samples: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    topics: list[str] = field(default_factory=list)


def _suffix(path: Path, role: str) -> str:
    suffix = path.suffix.lower()
    if suffix not in FORMATS and suffix != MCAP_SUFFIX:
        raise LogFormatError(
            f"{path}: unknown {role} format {suffix or '(no suffix)'!r}; known: "
            f"{', '.join([*FORMATS, MCAP_SUFFIX])}"
        )
    return suffix


def convert_log(
    source: str | os.PathLike, output: str | os.PathLike, *, dbc=None, encoding: str = "protobuf"
) -> ConvertResult:
    """Convert ``source`` to ``output``, formats by suffix (see the module docstring)."""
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
            result = _can_to_mcap(src, partial, dbc, encoding)
        else:
            if in_suffix == MCAP_SUFFIX:
                frames, problems, counts = _mcap_raw_frames(src)
            else:
                parsed = read_frames(src)
                frames, problems = parsed.frames, list(parsed.problems)
                counts = {"total": len(frames), "unparsed_lines": parsed.unparsed_lines}
            if len(frames) == 0:
                raise LogFormatError(
                    f"{src}: no CAN frames to convert" + (f" ({problems[0]})" if problems else "")
                )
            write_frames(frames, partial, name=dst)  # a TRC header names the final file
            result = ConvertResult(
                str(src), str(dst), len(frames), counts=counts, problems=problems
            )
        os.replace(partial, dst)
    finally:
        if partial.exists():
            partial.unlink()
    result.output = str(dst)
    return result


def _can_to_mcap(src: Path, out: Path, dbc, encoding: str = "protobuf") -> ConvertResult:
    from analysis import schema
    from analysis.log_tables import can_messages_to_topics  # pandas lives in analysis
    from can_bridge.logfiles.mcap_writer import McapLogWriter

    decoded = read_can_log(src, dbc=dbc)
    t0 = decoded.start_time_s
    if t0 < 0:
        raise LogFormatError(f"{src}: negative timestamps cannot be written to MCAP")
    topics = can_messages_to_topics(decoded.messages, start_time_s=t0)
    decoded.messages = {}  # the topic tables hold the signals now: free the arrays
    raw = decoded.raw
    samples = 0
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
            writer.write_block(
                name, df[schema.TIME].to_numpy() + t0, df[signals].to_numpy(dtype=float)
            )
            samples += len(df)
            del df
        # raw frames in log order, one block per run of the same kind (11-bit, 29-bit, error)
        kind = np.where(
            (raw.flags & FLAG_ERROR) != 0, 2, np.where((raw.flags & FLAG_EXTENDED) != 0, 1, 0)
        )
        edges = np.flatnonzero(np.diff(kind)) + 1
        for lo, hi in zip([0, *edges.tolist()], [*edges.tolist(), len(raw)]):
            if hi <= lo:
                continue
            if kind[lo] == 2:
                for t in raw.timestamp[lo:hi].tolist():
                    writer.write_raw_can(t, 0, b"", is_error=True, channel=raw.channel)
                continue
            for a in range(lo, hi, BLOCK_ROWS):
                b = min(a + BLOCK_ROWS, hi)
                writer.write_raw_can_block(
                    raw.timestamp[a:b],
                    raw.arbitration_id[a:b],
                    raw.data[a:b],
                    raw.dlc[a:b],
                    is_extended=bool(kind[lo] == 1),
                    is_remote=(raw.flags[a:b] & FLAG_REMOTE) != 0,
                    channel=raw.channel,
                )
        writer.add_metadata(
            "pals_convert",
            {
                "source": str(src),
                "start_time_s": repr(t0),
                **{f"frames_{k}": v for k, v in decoded.counts.items()},
            },
        )
    return ConvertResult(
        str(src),
        str(out),
        len(raw),
        samples,
        dict(decoded.counts),
        list(decoded.problems),
        topic_names,
    )


def _mcap_raw_frames(src: Path) -> tuple[Frames, list[str], dict[str, int]]:
    from can_bridge.logfiles.mcap_reader import read_mcap

    mlog = read_mcap(src)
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
    channels = list(raw["channel"])
    channel = str(channels[0]) if channels and channels[0] else "can0"
    frames = Frames(t[order], np.asarray(raw["arbitration_id"])[order], dlc, data, flags, channel)
    return frames, problems, {"total": n, "unparsed_lines": 0}
