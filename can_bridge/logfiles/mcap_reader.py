"""Recovering MCAP reader: :func:`read_mcap` -> :class:`McapLog` of numpy columns per channel.

The file's records are framed from the start (the summary is never needed), so a file cut
short (power loss, a SIGKILL of a logger) keeps every complete chunk, and a corrupt chunk is
skipped when the framing around it holds; each loss is one line in ``McapLog.warnings``.
Protobuf channels of fixed-size records come out as one matrix per chunk; JSON channels through
pyarrow's JSON reader (a careful per-message path when that fails). Files of older pals
versions (JSON only, ``null`` values, profile ``"pals"``) read the same. No pandas: tables are
built from the columns in ``analysis``.
"""

from __future__ import annotations

import json
import logging
import mmap
import os
import stat
import struct
import zlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from analysis.errors import LogFormatError
from analysis.schema import TIME
from can_bridge.logfiles import protobuf_codec as pb
from can_bridge.logfiles.mcap_format import (
    HEAD_LEN,
    MAGIC,
    MSG_HEAD,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_SCHEMA,
    RAW_CAN_TOPIC,
)

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

log = logging.getLogger(__name__)

#: Columns of one channel: name -> array of equal length, ``time_s`` first.
Columns = dict[str, Any]


@dataclass
class McapLog:
    """What :func:`read_mcap` recovered from one file.

    ``topics``: channel topic -> columns (``time_s`` [s, as recorded, ascending] first, then one
    float64 array per signal in the channel's order); ``metadata``: record name -> dict;
    ``raw_can``: the ``/can/raw`` frames as columns (``time_s``, ``arbitration_id``, ``dlc``,
    ``data`` (list of bytes), ``is_extended``, ``is_error``, ``is_remote``, ``channel`` (list
    of str)) or None; ``warnings``: one line per problem (what was lost).
    ``time_origin_s``: see :func:`read_mcap`'s ``exact_times``.
    ``analysis.log_tables.mcap_tables`` makes DataFrames of them.
    """

    topics: dict[str, Columns]
    metadata: dict[str, dict[str, str]]
    raw_can: Columns | None
    warnings: list[str] = field(default_factory=list)
    profile: str = ""
    message_count: int = 0
    complete: bool = True  #: True when the footer was reached (file not cut short)
    raw_can_count: int = 0  #: frames on ``/can/raw`` (decoded into ``raw_can`` or not)
    raw_can_start_time_s: float | None = None  #: first ``/can/raw`` log_time [s]
    #: whole seconds every time [s] above is after (0.0 unless read with ``exact_times``)
    time_origin_s: float = 0.0


_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_REC = struct.Struct("<BQ")


class _Buf:
    """Bounds-checked little-endian reader over one bytes object (a record body)."""

    __slots__ = ("b", "i")

    def __init__(self, b: bytes | memoryview, i: int = 0):
        self.b, self.i = b, i

    def take(self, n: int) -> memoryview:
        if n < 0 or self.i + n > len(self.b):
            raise _Short()
        v = memoryview(self.b)[self.i : self.i + n]
        self.i += n
        return v

    def u16(self) -> int:
        return struct.unpack_from("<H", self.take(2))[0]

    def u32(self) -> int:
        return _U32.unpack_from(self.take(4))[0]

    def u64(self) -> int:
        return _U64.unpack_from(self.take(8))[0]

    def string(self) -> str:
        return bytes(self.take(self.u32())).decode("utf-8")

    def string_map(self) -> dict[str, str]:
        end = self.u32() + self.i
        out: dict[str, str] = {}
        while self.i < end:
            k = self.string()
            out[k] = self.string()
        return out


class _Short(Exception):
    """A record body shorter than its fields."""


class _Channel:
    """Messages of one channel plus their log times: NDJSON fragments (one payload per line) of a
    JSON channel; of a protobuf one (``plan``), uint8 matrices of fixed-layout messages or lists
    of payloads."""

    __slots__ = (
        "topic",
        "encoding",
        "schema_id",
        "pieces",
        "count",
        "times",
        "keep",
        "skipped",
        "skipped_first_ns",
        "plan",
        "out",
        "n_out",
        "capacity",
        "need_times",
        "keep_times",
        "first_s",
    )

    def __init__(
        self,
        topic: str,
        encoding: str,
        schema_id: int,
        keep: bool = True,
        plan: "pb.Plan | None" = None,
        exact: bool = False,
    ):
        self.topic, self.encoding, self.schema_id = topic, encoding, schema_id
        self.plan = plan
        self.pieces: list[Any] = []  #: NDJSON fragments, joined with b"\n" at the end (JSON)
        self.count = 0  #: messages in ``pieces``
        self.times: list[Any] = []  #: log_time [ns] arrays/lists, in the order of ``pieces``
        self.keep = keep  #: False: count the messages, keep nothing (raw CAN not wanted)
        self.skipped = 0
        self.skipped_first_ns: int | None = None
        #: final columns preallocated from the file's statistics (fixed-layout protobuf):
        #: chunks are copied straight into them; ``n_out`` rows filled
        self.out: dict[str, Any] | None = None
        self.n_out = 0
        self.capacity = 0  #: messages the statistics give (0: unknown)
        #: log times are kept only where a message may lack ``time_s`` (or for raw frames)
        self.need_times = (
            plan is None or TIME not in {f[0] for f in plan.fields} or topic == RAW_CAN_TOPIC
        )
        #: log times kept for every message (``exact_times``), else only where needed
        self.keep_times = self.need_times or exact
        self.first_s: float | None = None  #: time_s of the first fixed-layout record [s]

    def spill(self) -> None:
        """The preallocated columns so far become a piece (before a piece of another kind)."""
        if self.out is not None:
            if self.n_out:
                self.pieces.append({k: v[: self.n_out] for k, v in self.out.items()})
            self.out, self.n_out, self.capacity = None, 0, 0

    def add_strided(self, cols: dict[str, Any], k: int) -> None:
        """``k`` messages as column views of a chunk buffer about to be reused: copied."""
        import numpy as np

        if self.out is None and not self.pieces and self.capacity >= k:
            self.out = {name: np.empty(self.capacity) for name in cols}
        if self.out is not None and self.n_out + k <= self.capacity:
            lo = self.n_out
            for name, v in cols.items():
                self.out[name][lo : lo + k] = v
            self.n_out += k
        else:
            self.spill()
            self.pieces.append({name: np.array(v) for name, v in cols.items()})
        self.count += k

    def add(self, payloads: list[bytes], log_times: list[int]) -> None:
        self.spill()
        if self.plan is not None:
            self.pieces.append(list(payloads))
            self.count += len(payloads)
            self.times.append(log_times)
            return
        # JSON allows newlines only as whitespace (raw newlines in strings are invalid), so
        # replacing them by spaces keeps each payload on its one NDJSON line.
        self.pieces.append(
            b"\n".join(p.replace(b"\n", b" ") if b"\n" in p else p for p in payloads)
        )
        self.count += len(payloads)
        self.times.append(log_times)

    def skip_many(self, log_times) -> None:
        if len(log_times):
            first = int(min(log_times))
            self.skipped += len(log_times)
            if self.skipped_first_ns is None or first < self.skipped_first_ns:
                self.skipped_first_ns = first

    def lines(self) -> list[bytes]:
        """Every payload (whitespace-padded), in order: the careful paths' input."""
        return [line for line in b"\n".join(self.pieces).split(b"\n") if line.strip()]

    def log_times(self):
        import numpy as np

        parts = [np.asarray(t, dtype=np.int64) for t in self.times]
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)


#: Largest chunk [bytes] decompressed into the reused buffer (writers use 64 KiB to 1 MiB; a
#: bogus size in a corrupt chunk must not allocate and zero-fill gigabytes up front).
_REUSED_CHUNK_BYTES = 64 << 20


def _decompress(compression: str, data: memoryview, size: int, contexts: dict):
    """One chunk's records; ``contexts`` keeps the zstd decompressor of one read (not shared
    between threads) and its output buffer for the next chunks.

    A zstd chunk is decompressed into that one reused buffer (a memoryview of it is returned,
    valid until the next chunk): fresh pages cost a cold process ~1 ns per byte, a third of
    the read. The caller copies what it keeps.
    """
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        ctx = contexts.get("zstd")
        if ctx is None:
            import zstandard

            ctx = contexts["zstd"] = zstandard.ZstdDecompressor()
        if size > _REUSED_CHUNK_BYTES:  # an odd chunk size: its own output, as zstd sizes it
            return ctx.decompress(data, max_output_size=size)
        buf = contexts.get("buf")
        if buf is None or len(buf) < size + 1:
            buf = contexts["buf"] = bytearray(max(size + 1, 2 * len(buf or b"")))
        out = memoryview(buf)
        got = 0
        with ctx.stream_reader(data, read_across_frames=True) as reader:
            while got <= size:  # one byte more than declared: a longer chunk is a mismatch
                n = reader.readinto(out[got : size + 1])
                if not n:
                    break
                got += n
        return out[:got]
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def read_mcap(
    path: str | os.PathLike, *, include_raw_can: bool = True, exact_times: bool = False
) -> McapLog:
    """Read a pals (or any JSON- or protobuf-encoded) MCAP file sequentially into DataFrames.

    The file is framed record by record from the start (the summary is never needed), so a file
    cut short keeps every complete chunk; a corrupt chunk (bad CRC, undecodable) is skipped when
    the record framing around it is intact. Every loss is one line in ``warnings``.

    Raises :class:`LogFormatError` when the file is not MCAP, or when nothing usable remains.
    Channels with other message encodings than JSON and protobuf are skipped with a warning.
    ``include_raw_can=False`` counts the ``/can/raw`` frames (``McapLog.raw_can_count``,
    ``raw_can_start_time_s``) without decoding them (``raw_can`` is None): what the report
    needs from a converted CAN log, at a fraction of the time and memory.
    ``exact_times``: every time [s] after ``time_origin_s``, the first time's whole second;
    a message's time is its integer log time's where ``time_s`` is the float64 nearest to it
    (epoch ``time_s`` steps by 2.4e-7 s, a converted log's log times are exact), else
    ``time_s`` minus the origin. Times from 0 s (``pals simulate``) read the same either way.
    """
    path = os.fspath(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise LogFormatError(f"{path}: no such file") from None
    if not stat.S_ISREG(mode):
        # a directory fails open() with a traceback, a FIFO blocks it forever (bench/fuzz)
        kind = (
            "a directory" if stat.S_ISDIR(mode) else "not a regular file (FIFO, socket or device)"
        )
        raise LogFormatError(f"{path}: {kind}, not an MCAP file")
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        # A memory map reads the file through the page cache instead of a private copy.
        buf: Any = f.read() if size < 4096 else mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        return _read_buffer(path, buf, include_raw_can, exact_times)
    finally:
        if isinstance(buf, mmap.mmap):
            try:
                buf.close()
            except BufferError:  # a view still exported: the map goes with the garbage collector
                pass


def _read_buffer(path: str, buf: Any, include_raw_can: bool, exact: bool = False) -> McapLog:
    if len(buf) < len(MAGIC) or buf[: len(MAGIC)] != MAGIC:
        raise LogFormatError(f"{path}: not an MCAP file (bad magic)")

    schemas: dict[int, tuple[str, str, bytes]] = {}  # id -> name, encoding, data
    channels: dict[int, _Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    warnings: list[str] = []
    profile = ""
    complete = False
    last_time_ns: int | None = None
    n_messages = 0
    pos = len(MAGIC)
    size = len(buf)
    view = memoryview(buf)
    contexts: dict[str, Any] = {}
    counts = _statistics_counts(view, size)  # messages per channel: a hint for preallocation

    def on_schema(b: _Buf) -> None:
        sid = b.u16()
        name = b.string()
        enc = b.string()
        schemas[sid] = (name, enc, bytes(b.take(b.u32())))

    def on_channel(b: _Buf) -> None:
        cid = b.u16()
        sid = b.u16()
        topic = b.string()
        enc = b.string()
        if cid not in channels:
            plan = None
            schema = schemas.get(sid)
            if enc == "protobuf" and schema is not None and schema[1] == "protobuf":
                plan = pb.Plan.from_schema(schema[0], schema[2])
            ch = channels[cid] = _Channel(
                topic,
                enc,
                sid,
                keep=include_raw_can or topic != RAW_CAN_TOPIC,
                plan=plan,
                exact=exact,
            )
            if plan is not None and plan.fixed_size and ch.keep and not ch.need_times:
                # at most the messages the file could hold: a corrupt count allocates nothing big
                ch.capacity = min(counts.get(cid, 0), size // (HEAD_LEN + plan.fixed_size) * 64)

    def on_message(body: memoryview) -> None:
        nonlocal n_messages, last_time_ns
        if len(body) < MSG_HEAD.size:
            raise _Short()
        cid, _seq, log_time, _pub = MSG_HEAD.unpack_from(body)
        ch = channels.get(cid)
        if ch is None:
            return
        if not ch.keep:
            ch.skip_many([log_time])
            return
        ch.add([bytes(body[MSG_HEAD.size :])], [log_time])
        n_messages += 1
        last_time_ns = log_time if last_time_ns is None else max(last_time_ns, log_time)

    def lost_at(where: int, what: str) -> str:
        tail = (
            "no complete message before it"
            if last_time_ns is None
            else f"last complete message at t={last_time_ns * 1e-9:.6f} s"
        )
        return f"{path}: {what} at byte {where} of {size}: {tail}"

    while True:
        if pos == size:
            warnings.append(lost_at(pos, "truncated (no footer)"))
            break
        if pos + _REC.size > size:
            warnings.append(lost_at(pos, "truncated inside a record header"))
            break
        op, length = _REC.unpack_from(view, pos)
        start = pos + _REC.size
        if length > size - start:
            warnings.append(
                lost_at(
                    pos,
                    f"truncated inside a record (opcode 0x{op:02x}, "
                    f"{length} bytes declared, {size - start} present)",
                )
            )
            break
        body = view[start : start + length]
        next_pos = start + length
        try:
            if op == OP_CHUNK:
                b = _Buf(body)
                b.u64(), b.u64()
                usize = b.u64()
                crc = b.u32()
                compression = b.string()
                data = b.take(b.u64())
                try:
                    raw = _decompress(compression, data, usize, contexts)
                    if crc and zlib.crc32(raw) != crc:
                        raise ValueError("CRC mismatch")
                    if len(raw) != usize:
                        raise ValueError("size mismatch")
                except Exception as exc:  # zstd/lz4 errors have no common base class
                    warnings.append(lost_at(pos, f"corrupt chunk skipped ({exc})"))
                    pos = next_pos
                    continue
                try:
                    n_messages, last_time_ns = _read_chunk(
                        raw,
                        channels,
                        on_schema,
                        on_channel,
                        n_messages,
                        last_time_ns,
                        _indexed_offsets(view, next_pos, size),
                    )
                    if isinstance(raw, memoryview):
                        try:
                            raw.release()  # its buffer is the next chunk's
                        except BufferError:  # pragma: no cover - a view kept by mistake
                            contexts.pop("buf", None)  # the next chunk gets a new buffer
                except _Short:
                    warnings.append(
                        lost_at(pos, "corrupt chunk skipped (records overrun the chunk)")
                    )
                    pos = next_pos
                    continue
            elif op == OP_MESSAGE:
                on_message(body)
            elif op == OP_SCHEMA:
                on_schema(_Buf(body))
            elif op == OP_CHANNEL:
                on_channel(_Buf(body))
            elif op == OP_METADATA:
                b = _Buf(body)
                name = b.string()
                metadata[name] = b.string_map()
            elif op == OP_HEADER:
                b = _Buf(body)
                profile = b.string()
            elif op == OP_DATA_END:
                pass
            elif op == OP_FOOTER:
                complete = True
                break
            elif op == 0:
                raise ValueError("invalid opcode 0x00")
            # other opcodes (indexes, statistics, attachments, summary) are not needed
        except (_Short, UnicodeDecodeError, ValueError, struct.error) as exc:
            what = (
                "corrupt record"
                if not isinstance(exc, _Short)
                else "record shorter than its fields"
            )
            warnings.append(lost_at(pos, f"{what} (opcode 0x{op:02x}); reading stopped"))
            break
        pos = next_pos

    if not complete and n_messages == 0 and not metadata:
        raise LogFormatError(warnings[-1] if warnings else f"{path}: empty MCAP file")
    return _build_log(
        path, channels, schemas, metadata, warnings, profile, n_messages, complete, exact
    )


_OP_STATISTICS = 0x0B


def _statistics_counts(view: memoryview, size: int) -> dict[int, int]:
    """Messages per channel id from the summary's statistics record, or {} (no footer, no
    statistics, anything malformed). Only a hint: the chunks are read whatever it says."""
    try:
        foot = size - len(MAGIC) - 29  # footer record: opcode, length 20, 2 x u64, u32
        if (
            foot < len(MAGIC)
            or bytes(view[size - len(MAGIC) :]) != MAGIC
            or view[foot] != OP_FOOTER
        ):
            return {}
        (summary,) = _U64.unpack_from(view, foot + 9)
        pos = summary
        while summary and len(MAGIC) <= pos < foot:
            op, length = _REC.unpack_from(view, pos)
            if op == _OP_STATISTICS:
                b = _Buf(view[pos + 9 : pos + 9 + length])
                b.take(8 + 2 + 4 + 4 + 4 + 4 + 8 + 8)
                end = b.u32() + b.i
                counts = {}
                while b.i < end:
                    cid = b.u16()
                    counts[cid] = b.u64()
                return counts
            pos += 9 + length
    except (_Short, struct.error, IndexError):
        pass
    return {}


def _indexed_offsets(view: memoryview, pos: int, size: int) -> "np.ndarray | None":
    """The message offsets [bytes into the chunk's records] the message index records at
    ``pos`` (right after their chunk) give, sorted; None when there are none (a file cut short,
    a writer without them) or they are malformed. Only a hint: the framing checks them."""
    import numpy as np

    parts = []
    while pos + 9 <= size and view[pos] == OP_MESSAGE_INDEX:
        _op, length = _REC.unpack_from(view, pos)
        body = pos + 9
        if length < 6 or body + length > size:
            return None
        (pairs,) = _U32.unpack_from(view, body + 2)
        if pairs % 16 or 6 + pairs > length:
            return None
        parts.append(np.frombuffer(bytes(view[body + 6 : body + 6 + pairs]), "<u8")[1::2])
        pos = body + length
    if not parts:
        return None
    # sorted as signed: bounds checked at the ends
    return np.sort(np.concatenate(parts).astype(np.int64))


def _read_chunk(
    raw: bytes,
    channels: dict[int, _Channel],
    on_schema,
    on_channel,
    n_messages: int,
    last_time_ns: int | None,
    offsets: "np.ndarray | None" = None,
) -> tuple[int, int | None]:
    """Dispatch the records of one decompressed chunk.

    The chunk is framed completely before any message is kept, so a chunk whose records overrun
    it (``_Short``) contributes nothing. Chunks of JSON-object messages only (what pals writes)
    take the vectorized path; anything else the per-record loop.
    """
    # the schemas and channels a chunk starts with (the first chunk, a new channel) are
    # dispatched first: the vectorized path takes the messages after them
    n, start, view = len(raw), 0, memoryview(raw)
    while start + 9 <= n and raw[start] in (OP_SCHEMA, OP_CHANNEL):
        op, length = _REC.unpack_from(raw, start)
        if start + 9 + length > n:
            raise _Short()
        body = _Buf(bytes(view[start + 9 : start + 9 + length]))
        (on_channel if op == OP_CHANNEL else on_schema)(body)
        start += 9 + length
    fast = _vector_chunk(raw, channels, start, offsets)
    if fast is not None:
        count, latest = fast
    else:
        count, latest = _loop_chunk(bytes(raw), channels, on_schema, on_channel)
    n_messages += count
    if latest is not None:
        last_time_ns = latest if last_time_ns is None else max(last_time_ns, latest)
    return n_messages, last_time_ns


def _loop_chunk(raw: bytes, channels: dict[int, _Channel], on_schema, on_channel):
    """Per-record framing of one chunk (channels/schemas inside, foreign payloads)."""
    n = len(raw)
    rec = _REC.unpack_from
    head = MSG_HEAD.unpack_from
    messages: list[tuple[int, int]] = []  # (body start, body end)
    others: list[tuple[int, int, int]] = []
    i = 0
    while i < n:
        if i + 9 > n:
            raise _Short()
        op, length = rec(raw, i)
        start = i + 9
        i = start + length
        if i > n or (op == OP_MESSAGE and length < MSG_HEAD.size):
            raise _Short()
        if op == OP_MESSAGE:
            messages.append((start, i))
        elif op in (OP_CHANNEL, OP_SCHEMA):
            others.append((op, start, i))
    view = memoryview(raw)
    for op, start, end in others:
        (on_channel if op == OP_CHANNEL else on_schema)(_Buf(view[start:end]))
    per: dict[int, tuple[list[bytes], list[int]]] = {}
    latest = None
    count = 0
    for start, end in messages:
        cid, _seq, log_time, _pub = head(raw, start)
        if cid not in channels:
            continue
        payloads, times = per.setdefault(cid, ([], []))
        payloads.append(raw[start + 22 : end])
        times.append(log_time)
    for cid, (payloads, times) in per.items():
        ch = channels[cid]
        if ch.keep:
            ch.add(payloads, times)
            count += len(times)
        else:
            ch.skip_many(times)
        top = max(times)
        latest = top if latest is None else max(latest, top)
    return count, latest


def _vector_chunk(
    raw: bytes, channels: dict[int, _Channel], start: int = 0, offsets: "np.ndarray | None" = None
):
    """numpy framing of a chunk whose records from ``start`` on are all messages of known
    channels, with a JSON-object payload or a protobuf one starting with field 1 as a double
    (pals's layouts).

    Candidate record starts are bytes 0x05 with a record length below 4 GiB, a known channel
    id, and, 31 bytes on, ``{"`` or the tag 0x09. The candidates are accepted only if they chain
    exactly from ``start`` to the chunk's end (each start + 9 + its length is the next start),
    which is then the chunk's one true framing; otherwise None and the caller frames record by
    record. The chunk's message indexes (``offsets``), when there, are the candidates tried
    first: no scan of the chunk. Each JSON channel's payloads become one NDJSON fragment, one
    payload a line; a protobuf channel's fixed-size records are copied out as columns.
    """
    import numpy as np

    n = len(raw)
    if n < start + HEAD_LEN + 2:
        return None
    arr = np.frombuffer(raw, dtype=np.uint8)
    known = np.zeros(1 << 16, bool)
    known[list(channels)] = True

    def chained(cand):
        """(cand, lengths, ends) if the candidates frame the chunk from ``start`` exactly."""
        if cand.size == 0 or cand[0] != start or cand[-1] > n - HEAD_LEN - 2:
            return None
        lengths = arr[cand + 1].astype(np.int64)  # the high 4 bytes are 0 (checked before)
        for byte in (1, 2, 3):
            lengths |= arr[cand + 1 + byte].astype(np.int64) << (8 * byte)
        ends = cand + 9 + lengths
        if ends[-1] != n or np.any(ends[:-1] != cand[1:]) or np.any(lengths < MSG_HEAD.size + 2):
            return None
        return cand, lengths, ends

    def plausible(cand):
        """Message opcode, a length below 4 GiB, a known channel."""
        high = arr[cand + 5] | arr[cand + 6] | arr[cand + 7] | arr[cand + 8]
        return (
            (arr[cand] == OP_MESSAGE)
            & (high == 0)
            & known[arr[cand + 9].astype(np.int64) | (arr[cand + 10].astype(np.int64) << 8)]
        )

    framed = None
    if (
        offsets is not None
        and offsets.size
        and offsets[0] == start
        and offsets[-1] <= n - HEAD_LEN - 2
    ):
        if plausible(offsets).all():
            framed = chained(offsets)
    if framed is None:
        cand = np.flatnonzero(arr[start : n - HEAD_LEN - 1] == OP_MESSAGE) + start
        first, second = arr[cand + HEAD_LEN], arr[cand + HEAD_LEN + 1]
        # '{"' or field 1, a double
        cand = cand[((first == 0x7B) & (second == 0x22)) | (first == 0x09)]
        framed = chained(cand[plausible(cand)])
    if framed is None:
        return None
    cand, lengths, ends = framed

    def u64_at(at):
        idx = at[:, None] + np.arange(8)
        return np.ascontiguousarray(arr[idx]).view("<u8").reshape(-1)

    cids = arr[cand + 9].astype(np.int64) | (arr[cand + 10].astype(np.int64) << 8)
    text = None
    present = np.flatnonzero(np.bincount(cids)).tolist()
    if len(present) <= 16:  # a few channels: one mask each is cheaper than a sort
        groups = [(cid, np.flatnonzero(cids == cid)) for cid in present]
    else:
        perm = np.argsort(cids, kind="stable")
        ucids, firsts, counts = np.unique(cids[perm], return_index=True, return_counts=True)
        groups = [
            (cid, perm[i0 : i0 + k])
            for cid, i0, k in zip(ucids.tolist(), firsts.tolist(), counts.tolist())
        ]
    count, latest = 0, None
    for cid, mine in groups:
        ch = channels[cid]
        k = mine.size
        pos = cand[mine]
        size = ch.plan.fixed_size if ch.plan is not None else None
        if size is not None and ch.keep and (lengths[mine] == MSG_HEAD.size + size).all():
            # fixed-size records: equally spaced ones (channels taking turns) are one strided
            # view, the others gathered byte by byte
            width = HEAD_LEN + size
            step = int(pos[1] - pos[0]) if k > 1 else width
            piece = None
            if step >= width and (k == 1 or (np.diff(pos) == step).all()):
                # equally spaced (channels taking turns): columns are strided views of the
                # chunk, copied once, into the channel's final columns (a cold process pays
                # ~2 ns per fresh byte: no intermediate copies)
                at = int(pos[0])
                piece = ch.plan.strided_columns(raw, at + HEAD_LEN, k, step)
                stamps = np.ndarray((k,), "<u8", raw, at + 15, (step,))
            if piece is not None:
                ch.add_strided(piece, k)
                # exact times need the log times only of a channel whose times start after
                # 1 s (a file from 0 s keeps its times as they are)
                if ch.keep_times and ch.first_s is None and TIME in piece:
                    ch.first_s = float(piece[TIME][0])
                if ch.need_times or (ch.keep_times and (ch.first_s or 0.0) >= _ORIGIN_RANGE_S[0]):
                    ch.times.append(stamps.astype(np.int64))
                times = stamps
            else:
                piece = arr[pos[:, None] + np.arange(width)]
                times = np.ascontiguousarray(piece[:, 15:23]).view("<u8").reshape(-1)
                times = times.astype(np.int64)
                ch.spill()
                ch.pieces.append(piece)
                ch.count += k
                ch.times.append(times)
            count += k
        else:
            times = u64_at(pos + 15).astype(np.int64)
            if not ch.keep:
                ch.skip_many(times)
            elif ch.plan is not None:
                ch.add(
                    [
                        bytes(raw[a:b])
                        for a, b in zip((pos + HEAD_LEN).tolist(), ends[mine].tolist())
                    ],
                    times,
                )
                count += k
            else:
                # every JSON channel's payloads become one NDJSON piece, one payload a line
                # (slicing the bytes in Python is cheaper than a numpy gather of interleaved
                # channels); newlines inside payloads are JSON whitespace
                if text is None:
                    text = bytes(raw).replace(b"\n", b" ")
                ch.pieces.append(
                    b"\n".join(
                        [text[a:b] for a, b in zip((pos + HEAD_LEN).tolist(), ends[mine].tolist())]
                    )
                )
                ch.count += k
                ch.times.append(times)
                count += k
        top = int(times.max())
        latest = top if latest is None else max(latest, top)
    return count, latest


def _schema_numbers(schema: tuple[str, str, bytes] | None) -> list[str]:
    """The numeric properties a JSON schema declares, in its order ([] if none or not JSON)."""
    if schema is None or schema[1] != "jsonschema":
        return []
    try:
        props = json.loads(schema[2]).get("properties", {})
    except (ValueError, AttributeError, UnicodeDecodeError):
        return []
    if not isinstance(props, dict):
        return []
    numbers = []
    for name, spec in props.items():
        kind = spec.get("type") if isinstance(spec, dict) else None
        kinds = kind if isinstance(kind, list) else [kind]
        if "number" in kinds or "integer" in kinds:
            numbers.append(name)
    return numbers


def _build_log(
    path, channels, schemas, metadata, warnings, profile, n_messages, complete, exact=False
) -> McapLog:
    import numpy as np

    topics: dict[str, Columns] = {}
    raw_can = None
    stamps: dict[str, Any] = {}  # exact: topic -> log times [ns] of its rows (None: unknown)
    for ch in channels.values():
        if not ch.count:
            continue
        if ch.encoding == "protobuf" and ch.plan is None:
            warnings.append(
                f"{path}: channel {ch.topic}: protobuf without a readable schema, skipped"
            )
            continue
        if ch.encoding not in ("json", "protobuf"):
            warnings.append(f"{path}: channel {ch.topic} has encoding {ch.encoding!r}, skipped")
            continue
        ch.spill()
        if ch.topic == RAW_CAN_TOPIC:
            log_times = ch.log_times()
            if ch.plan is not None:
                payloads = [
                    p
                    for piece in ch.pieces
                    for p in (
                        piece
                        if isinstance(piece, list)
                        else [row[HEAD_LEN:].tobytes() for row in piece]
                    )
                ]
                ch.pieces = []
                cols = pb.raw_can_columns(payloads)
                if cols is not None:
                    raw_can = dict(cols)
                    stamps[ch.topic] = log_times
                    continue
                records, bad = ch.plan.records(payloads)
                if bad:
                    warnings.append(
                        f"{path}: {bad} undecodable protobuf messages on {ch.topic} skipped"
                    )
            else:
                records = _json_records(path, ch, warnings)
            if records:
                raw_can = raw_can_columns(records, log_times)
                stamps[ch.topic] = log_times
            continue
        if ch.plan is not None:
            cols = ch.plan.columns(ch.pieces, path, ch.topic, warnings)
            ch.pieces = []
        else:
            cols = _json_columns_arrow(b"\n".join(ch.pieces), ch.count)
            if cols is None:
                cols = _json_columns_py(path, ch, warnings)
        if not cols:
            continue
        # a signal left out of every message (never finite) is still a column, in schema order
        declared = _schema_numbers(schemas.get(ch.schema_id))
        if declared:
            rows = len(next(iter(cols.values())))
            cols = {
                **{
                    k: cols.pop(k) if k in cols else np.full(rows, np.nan)
                    for k in declared
                    if k in cols or k != TIME
                },
                **cols,
            }
        if TIME not in cols:
            log_times = ch.log_times()
            if any(len(c) != len(log_times) for c in cols.values()):
                warnings.append(
                    f"{path}: channel {ch.topic} has no time_s field and undecodable "
                    f"messages: skipped"
                )
                continue
            cols = {TIME: log_times * 1e-9, **cols}
        else:
            cols = {TIME: cols.pop(TIME), **cols}
        t = cols[TIME]
        lt = ch.log_times() if exact else None
        if t.size > 1 and not bool(np.all(t[1:] >= t[:-1])):  # NaN times sort last, as pandas'
            order = np.argsort(t, kind="stable")
            cols = {k: np.asarray(v)[order] for k, v in cols.items()}
            if lt is not None and lt.size == t.size:
                lt = lt[order]
        topics[ch.topic] = cols
        stamps[ch.topic] = lt
    raw_count, raw_first = 0, None
    for ch in channels.values():
        if ch.topic == RAW_CAN_TOPIC:
            raw_count += ch.count + ch.skipped
            t = ch.log_times()
            firsts = [
                x for x in (int(t.min()) if t.size else None, ch.skipped_first_ns) if x is not None
            ]
            if firsts:
                raw_first = min(firsts) if raw_first is None else min(raw_first, *firsts)
    mlog = McapLog(
        topics=topics,
        metadata=metadata,
        raw_can=raw_can,
        warnings=warnings,
        profile=profile,
        message_count=n_messages,
        complete=complete,
        raw_can_count=raw_count,
        raw_can_start_time_s=None if raw_first is None else raw_first * 1e-9,
    )
    if exact:
        _after_origin(mlog, stamps, raw_first)
    return mlog


#: Origins [s] the exact times take: at least a second (times from 0 s are kept as they are),
#: below 2^33 s (year 2242; integer nanoseconds then stay far within int64)
_ORIGIN_RANGE_S = (1.0, float(2**33))


def _after_origin(mlog: McapLog, stamps: dict, raw_first_ns: int | None) -> None:
    """``mlog``'s times made seconds after the whole second of its first time
    (``time_origin_s``), each from its log time where ``time_s`` is the float64 nearest to it
    (:func:`read_mcap`, ``exact_times``), in place."""
    import numpy as np

    cols_by_topic = dict(mlog.topics)
    if mlog.raw_can is not None:
        cols_by_topic[RAW_CAN_TOPIC] = mlog.raw_can
    firsts = []
    for cols in cols_by_topic.values():
        t = np.asarray(cols[TIME], dtype=float)
        if t.size and np.isfinite(t[0]):  # topics are sorted (raw frames mostly are)
            firsts.append(float(min(t[0], np.min(t)) if cols is mlog.raw_can else t[0]))
        elif t.size and np.isfinite(t).any():
            firsts.append(float(np.nanmin(t[np.isfinite(t)])))
    if raw_first_ns is not None:
        firsts.append(raw_first_ns * 1e-9)
    if not firsts:
        return
    origin = float(np.floor(min(firsts)))
    if not _ORIGIN_RANGE_S[0] <= origin < _ORIGIN_RANGE_S[1]:
        return
    origin_ns = int(origin) * 10**9
    for topic, cols in cols_by_topic.items():
        t = np.asarray(cols[TIME], dtype=float)
        after = t - origin
        ns = stamps.get(topic)
        if ns is not None and ns.size == t.size:
            rel_ns = ns - origin_ns
            exact = rel_ns / 1e9
            # the log time is the message's time where time_s is the float64 nearest to it
            # (within half a spacing of time_s, and the roundings of the two differences;
            # whole ns within 2^53 ns of the origin convert to float64 exactly)
            tol = 0.5 * np.spacing(t) + np.spacing(np.abs(after)) + np.spacing(np.abs(exact))
            ok = (np.abs(rel_ns) < 2**53) & (np.abs(after - exact) <= tol)
            after[ok] = exact[ok]
        cols[TIME] = after
    if raw_first_ns is not None:
        mlog.raw_can_start_time_s = (raw_first_ns - origin_ns) / 1e9
    mlog.time_origin_s = origin


def _json_columns_arrow(ndjson: bytes, count: int) -> "dict[str, np.ndarray] | None":
    """Numeric columns of ``count`` JSON-object lines via pyarrow's C++ JSON reader."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.json as pj

    try:
        table = pj.read_json(
            pa.BufferReader(ndjson), read_options=pj.ReadOptions(block_size=1 << 22)
        )
    except (pa.ArrowException, ValueError):
        return None
    if table.num_rows != count:
        return None
    cols: dict[str, np.ndarray] = {}
    for name, column in zip(table.column_names, table.columns):
        if pa.types.is_null(column.type):
            cols[name] = np.full(table.num_rows, np.nan)
        elif pa.types.is_integer(column.type) or pa.types.is_floating(column.type):
            cols[name] = column.to_numpy().astype(float, copy=False)
        else:
            return None  # a non-numeric field: let the careful path report it
    return cols


def _json_records(path: str, ch: _Channel, warnings: list[str]) -> list[dict]:
    lines = ch.lines()
    try:
        records = json.loads(b"[" + b",".join(lines) + b"]")
    except ValueError:
        records = []
        bad = 0
        for p in lines:
            try:
                records.append(json.loads(p))
            except ValueError:
                bad += 1
        warnings.append(f"{path}: {bad} undecodable JSON messages on {ch.topic} skipped")
    return [r for r in records if isinstance(r, dict)]


def _json_columns_py(path: str, ch: _Channel, warnings: list[str]) -> "dict[str, np.ndarray]":
    """The careful path: per-message json, union of keys, non-numeric fields reported."""
    import numpy as np

    records = _json_records(path, ch, warnings)
    if not records:
        return {}
    keys = list(records[0].keys())
    seen = set(keys)
    for r in records:
        if r.keys() != seen:
            for k in r:
                if k not in seen:
                    seen.add(k)
                    keys.append(k)
    cols: dict[str, np.ndarray] = {}
    for k in keys:
        try:
            cols[k] = np.array([r.get(k) for r in records], dtype=float)
        except (TypeError, ValueError):
            warnings.append(f"{path}: field {k} of {ch.topic} is not numeric, skipped")
    return cols


def raw_can_columns(records: list[dict], log_times) -> Columns:
    """``/can/raw`` columns of decoded messages (dicts); a missing ``time_s`` is the log time."""
    import numpy as np

    def col(name, default):
        return [r.get(name, default) for r in records]

    t = np.array(col("time_s", None), dtype=float)
    missing = np.isnan(t)
    if missing.any() and len(log_times) == len(t):
        t[missing] = log_times[missing] * 1e-9
    data = [
        bytes.fromhex(h) if isinstance(h, str) else h if isinstance(h, bytes) else b""
        for h in col("data", "")
    ]
    return {
        "time_s": t,
        "arbitration_id": np.array(col("arbitration_id", 0), dtype=np.int64),
        "dlc": np.array(col("dlc", 0), dtype=np.int64),
        "data": data,
        "is_extended": np.array(col("is_extended", False), dtype=bool),
        "is_error": np.array(col("is_error", False), dtype=bool),
        "is_remote": np.array(col("is_remote", False), dtype=bool),  # older files: data frames
        "channel": col("channel", ""),
    }
