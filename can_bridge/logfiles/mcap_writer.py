"""MCAP writer of pals logs: :class:`McapLogWriter` (``pals simulate``, ``pals convert``, the
gateway logger).

Blocks of samples (whole numpy arrays), single samples and raw CAN frames are held between
flushes, merged by log time and written as chunks compressed with one reused zstd context;
protobuf records are laid out as numpy structured arrays. ``atomic=True`` writes
``<path>.partial`` and renames it on a clean close; ``atomic=False`` writes in place,
unbuffered, so a SIGKILL loses at most what was held since the last flush. No pandas.
"""

from __future__ import annotations

import json
import logging
import math
import os
import struct
import time
import zlib
from typing import TYPE_CHECKING, Any, Mapping, Sequence

from analysis.errors import ConfigError
from analysis.schema import TIME, Topic
from can_bridge.logfiles import protobuf_codec as pb
from can_bridge.logfiles.mcap_format import (
    DEFAULT_ENCODING,
    DEFAULT_PRECISION,
    ENCODINGS,
    HEAD_LEN,
    MSG_HEAD,
    MSG_RECORD_DTYPE,
    MSG_RECORD_HEAD,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    PRECISIONS,
    PROFILE,
    RAW_CAN_JSON_SCHEMA,
    RAW_CAN_TOPIC,
    select_signals,
    topic_json_schema,
)

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

log = logging.getLogger(__name__)

#: zstd level of the chunks: protobuf samples (doubles) compress as well at a fast negative
#: level (half the time of level 1, chunks 3 % larger); JSON text and raw CAN frames need level
#: 1 (a negative level doubles JSON, and makes raw frames 20 % larger); float32 values gain 14 %
#: at level 1 for little time (their records are smaller). docs/mcap.md measures.
ZSTD_LEVELS = {"protobuf": -6, "protobuf-float32": 1, "json": 1, "raw_can": 1}
#: the largest finite float32 [-]: a finite value beyond it has no float32
_FLOAT32_MAX = 3.4028234663852886e38
#: messages encoded and written per step of the merge (bounds the memory of the JSON text)
_MERGE_SLICE = 1 << 15
#: single-message writes held before they are merged and written without waiting for a flush
_MAX_PENDING_SINGLES = 1 << 18


def _ns(time_s: float) -> int:
    """Seconds -> integer nanoseconds (MCAP log_time); negative times are not representable."""
    time_s = float(time_s)
    if not math.isfinite(time_s) or time_s < 0:
        raise ValueError(f"MCAP timestamps must be finite and >= 0 s, got {time_s!r}")
    return round(time_s * 1e9)


def _block_ns(name: str, t: "np.ndarray", log_time_ns=None) -> "np.ndarray":
    """The log times [ns] of a block: ``log_time_ns`` when given (checked), else ``t`` [s]
    rounded."""
    import numpy as np

    if t.size and (not np.all(np.isfinite(t)) or t.min() < 0):
        raise ValueError(f"{name}: sample times must be finite and >= 0 s")
    if log_time_ns is None:
        return np.rint(t * 1e9).astype(np.int64)
    ns = np.asarray(log_time_ns).reshape(-1)
    if ns.shape != t.shape or ns.dtype.kind not in "iu" or (ns.size and ns.min() < 0):
        raise ValueError(f"{name}: log_time_ns must be {t.size} integers >= 0 [ns]")
    return ns.astype(np.int64)


class Float32RangeError(ConfigError, ValueError):
    """A finite value beyond the float32 range with precision float32 (one line in the CLI)."""


def _float32_row(topic_name: str, row: list[float]) -> list[float]:
    """The values rounded to float32 (as Python floats: the doubles they widen to)."""
    if any(abs(x) > _FLOAT32_MAX for x in row if math.isfinite(x)):
        raise Float32RangeError(
            f"{topic_name}: a value beyond the float32 range (+-3.4e38): write it with "
            f"precision float64"
        )
    return list(struct.unpack(f"<{len(row)}f", struct.pack(f"<{len(row)}f", *row)))


def _float32_block(topic_name: str, v: "np.ndarray") -> "np.ndarray":
    """``v`` rounded to float32 (a float32 copy); a finite value beyond its range: ValueError."""
    import numpy as np

    with np.errstate(over="ignore"):
        out = v.astype(np.float32)
    if v.size and np.isinf(out).any() and (np.isinf(out) & np.isfinite(v)).any():
        raise Float32RangeError(
            f"{topic_name}: a value beyond the float32 range (+-3.4e38): write it with "
            f"precision float64"
        )
    return out


def _sample_json(names: Sequence[str], time_s: float, row: Sequence[float]) -> bytes:
    """One sample as a JSON object; non-finite values are left out."""
    body = "".join(f',"{n}":{x!r}' for n, x in zip(names, map(float, row)) if math.isfinite(x))
    return f'{{"{TIME}":{float(time_s)!r}{body}}}'.encode()


class _UnbufferedFile:
    """A write-through file for ``atomic=False``.

    ``mcap.writer.Writer`` wraps any ``RawIOBase`` in a ``BufferedWriter``, whose buffer a SIGKILL
    loses. This thin object is not a ``RawIOBase``, so every finished chunk goes straight to the OS.
    """

    def __init__(self, path: str):
        self._f = open(path, "wb", buffering=0)

    def write(self, data) -> int:
        view = memoryview(data)
        total = 0
        while total < len(view):
            total += self._f.write(view[total:])
        return total

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._f.close()


# -- message records -----------------------------------------------------------------------------
# A protobuf topic message has every field, in field order (protobuf_codec), so each of a
# channel's records has one size and a block of samples is one numpy array, record heads included.


class _Layout:
    """The fixed record layout of one protobuf topic channel: record head, then per field its tag
    and double (the values a float with ``precision`` float32; ``time_s`` always a double).
    ``dtype`` views a record (``itemsize`` bytes) with fields ``log_time``, ``publish_time`` and
    the value names; ``template`` is a record with every constant byte set."""

    def __init__(self, channel_id: int, names: Sequence[str], precision: str = "float64"):
        import numpy as np

        self.names = tuple(names)
        value_size = 4 if precision == "float32" else 8
        payload = bytearray()
        offsets, formats = [], []
        for number in range(1, len(self.names) + 1):
            size = 8 if number == 1 else value_size
            payload += pb.field_key(number, 1 if size == 8 else 5)
            offsets.append(HEAD_LEN + len(payload))
            formats.append(f"<f{size}")
            payload += bytes(size)
        self.payload_size = len(payload)
        self.itemsize = HEAD_LEN + self.payload_size
        head = MSG_RECORD_HEAD.pack(
            OP_MESSAGE, MSG_HEAD.size + self.payload_size, channel_id, 0, 0, 0
        )
        self.template = np.frombuffer(head + bytes(payload), np.uint8)
        self.dtype = np.dtype(
            {
                "names": ["log_time", "publish_time", *self.names],
                "formats": ["<u8", "<u8", *formats],
                "offsets": [15, 23, *offsets],
                "itemsize": self.itemsize,
            }
        )

    def records(self, ns, t, v) -> "np.ndarray":
        """Records of samples ``t`` [s], ``v`` (n, len(names) - 1) at ``ns`` [ns]: (n, itemsize)
        uint8."""
        import numpy as np

        out = np.empty((ns.size, self.itemsize), np.uint8)
        out[:] = self.template
        rec = out.reshape(-1).view(self.dtype)
        rec["log_time"] = ns
        rec["publish_time"] = ns
        rec[self.names[0]] = t
        if v.size and not np.isfinite(v).all():
            v = np.where(np.isfinite(v), v, np.nan)  # inf is a missing sample too: as in JSON
        for j, name in enumerate(self.names[1:]):
            rec[name] = v[:, j]
        return out


def _build_records(cid, stamps, payloads: list[bytes]) -> tuple["np.ndarray", "np.ndarray"]:
    """Message records (flat uint8, record lengths) of ``payloads`` on channel(s) ``cid`` at
    ``stamps`` [ns]."""
    import numpy as np

    n = len(payloads)
    lens = np.fromiter(map(len, payloads), np.int64, n)
    rec_lens = lens + HEAD_LEN
    starts = np.cumsum(rec_lens) - rec_lens
    heads = np.zeros(n, MSG_RECORD_DTYPE)
    heads["op"] = OP_MESSAGE
    heads["length"] = lens + MSG_HEAD.size
    heads["channel_id"] = cid
    heads["log_time"] = stamps
    heads["publish_time"] = stamps
    out = np.empty(int(rec_lens.sum()), np.uint8)
    at_head = (starts[:, None] + np.arange(HEAD_LEN)).reshape(-1)
    is_payload = np.ones(out.size, bool)
    is_payload[at_head] = False
    out[at_head] = heads.view(np.uint8)
    out[is_payload] = np.frombuffer(b"".join(payloads), np.uint8)
    return out, rec_lens


# -- what the writer holds until it merges: one kind per way of writing -------------------------
# ``records(rows)`` gives the message records of those rows: (flat uint8, record lengths), and
# ``fixed`` the record size when every record of the kind has the same (protobuf samples).


class _SampleBlock:
    """``write_block`` samples, kept as the caller's arrays and encoded at the merge."""

    __slots__ = ("channel_id", "names", "t", "v", "ns", "layout", "fixed", "_templates")

    def __init__(
        self, channel_id: int, names: tuple[str, ...], t, v, ns, layout: "_Layout | None" = None
    ):
        self.channel_id, self.names, self.t, self.v, self.ns = channel_id, names, t, v, ns
        self.layout = layout
        self.fixed = layout.itemsize if layout is not None else None
        self._templates: dict[bytes, str] = {}

    def _template(self, mask) -> str:
        key = mask.tobytes()
        tmpl = self._templates.get(key)
        if tmpl is None:
            # %r of a Python float is its shortest round-trip repr, i.e. valid JSON when finite
            tmpl = (
                '{"'
                + TIME
                + '":%r'
                + "".join(f',"{n}":%r' for n, keep in zip(self.names, mask.tolist()) if keep)
                + "}"
            )
            self._templates[key] = tmpl
        return tmpl

    def take(self, rows) -> "_SampleBlock":
        return _SampleBlock(
            self.channel_id, self.names, self.t[rows], self.v[rows], self.ns[rows], self.layout
        )

    def records(self, rows):
        import numpy as np

        if self.layout is not None:
            out = self.layout.records(self.ns[rows], self.t[rows], self.v[rows])
            return out.reshape(-1), np.full(len(rows), self.fixed, np.int64)
        return _build_records(self.channel_id, self.ns[rows], self.encode_json(rows))

    def encode_json(self, rows) -> list[bytes]:
        import numpy as np

        t, v = self.t[rows], self.v[rows]
        finite = np.isfinite(v)
        if finite.all():
            tmpl = self._template(np.ones(len(self.names), bool))
            return [(tmpl % tuple(r)).encode() for r in np.column_stack([t, v]).tolist()]
        # one template per pattern of missing signals (few per block: a signal not yet valid,
        # a frame lost in a cycle), each filled with whole arrays
        patterns, which = np.unique(finite, axis=0, return_inverse=True)
        which = which.reshape(-1)
        out = np.empty(len(rows), dtype=object)
        for k, mask in enumerate(patterns):
            sel = np.flatnonzero(which == k)
            tmpl = self._template(mask)
            out[sel] = [
                (tmpl % tuple(r)).encode()
                for r in np.column_stack([t[sel], v[sel][:, mask]]).tolist()
            ]
        return out.tolist()


class _RawBlock:
    """``write_raw_can_block`` frames, kept as arrays and encoded at the merge."""

    __slots__ = ("channel_id", "t", "ids", "lens", "payload", "ext", "rtr", "chan", "ns", "binary")
    fixed = None

    def __init__(self, channel_id, t, ids, lens, payload, ext, rtr, chan, ns, binary):
        self.channel_id, self.t, self.ids, self.lens = channel_id, t, ids, lens
        self.payload = payload
        self.ext, self.rtr, self.chan, self.ns, self.binary = ext, rtr, chan, ns, binary

    def take(self, rows) -> "_RawBlock":
        return _RawBlock(
            self.channel_id,
            self.t[rows],
            self.ids[rows],
            self.lens[rows],
            self.payload[rows],
            self.ext[rows],
            self.rtr[rows],
            self.chan,
            self.ns[rows],
            self.binary,
        )

    def records(self, rows):
        if self.binary:
            return self._records_protobuf(rows)
        return _build_records(self.channel_id, self.ns[rows], self.encode_json(rows))

    def _records_protobuf(self, rows):
        """Whole-array protobuf: a row of head, channel, data tag and length, data, cut at its
        length (so the records of a block differ only in their data bytes)."""
        import numpy as np

        n = len(rows)
        chan = pb.length_delimited(8, self.chan.encode())
        data_at = HEAD_LEN + pb.RAW_CAN_HEAD.size + len(chan) + 2
        lens = np.where(self.rtr[rows], 0, self.lens[rows])
        if lens.size and (lens.max() >= 128 or self.lens[rows].max() >= 128):
            raise ValueError("CAN frame dlc: at most 127")
        width = data_at + self.payload.shape[1]
        head = np.zeros(
            n,
            [
                ("op", "u1"),
                ("length", "<u8"),
                ("channel_id", "<u2"),
                ("sequence", "<u4"),
                ("log_time", "<u8"),
                ("publish_time", "<u8"),
                ("t_tag", "u1"),
                ("t", "<f8"),
                ("id_tag", "u1"),
                ("id", "<u4"),
                ("dlc_tag", "u1"),
                ("dlc", "u1"),
                ("ext_tag", "u1"),
                ("ext", "u1"),
                ("err_tag", "u1"),
                ("err", "u1"),
                ("rtr_tag", "u1"),
                ("rtr", "u1"),
            ],
        )
        payload_lens = data_at - HEAD_LEN + lens
        head["op"] = OP_MESSAGE
        head["length"] = payload_lens + MSG_HEAD.size
        head["channel_id"] = self.channel_id
        head["log_time"] = head["publish_time"] = self.ns[rows]
        head["t_tag"], head["t"] = 0x09, self.t[rows]
        head["id_tag"], head["id"] = 0x15, self.ids[rows] & 0xFFFFFFFF
        head["dlc_tag"], head["dlc"] = 0x18, self.lens[rows]
        head["ext_tag"], head["ext"] = 0x28, self.ext[rows]
        head["err_tag"] = 0x30
        head["rtr_tag"], head["rtr"] = 0x38, self.rtr[rows]
        mat = np.empty((n, width), np.uint8)
        mat[:, : head.dtype.itemsize] = head.view(np.uint8).reshape(n, -1)
        mat[:, head.dtype.itemsize : data_at - 2] = np.frombuffer(chan, np.uint8)
        mat[:, data_at - 2] = 0x22
        mat[:, data_at - 1] = lens
        mat[:, data_at:] = self.payload[rows]
        rec_lens = data_at + lens
        return mat[np.arange(width) < rec_lens[:, None]], rec_lens

    def encode_json(self, rows) -> list[bytes]:
        out = []
        chan = json.dumps(self.chan)
        t, ids, lens = self.t[rows].tolist(), self.ids[rows].tolist(), self.lens[rows].tolist()
        ext, rtr, payload = self.ext[rows].tolist(), self.rtr[rows].tolist(), self.payload[rows]
        for i, ts in enumerate(t):
            n = lens[i]
            out.append(
                (
                    f'{{"time_s":{ts!r},"arbitration_id":{ids[i]},"dlc":{n},'
                    f'"data":"{"" if rtr[i] else payload[i, :n].tobytes().hex()}",'
                    f'"is_extended":{"true" if ext[i] else "false"},"is_error":false,'
                    f'"is_remote":{"true" if rtr[i] else "false"},"channel":{chan}}}'
                ).encode()
            )
        return out


class _Singles:
    """Messages of one channel written one at a time, already encoded."""

    __slots__ = ("channel_id", "stamps", "payloads")
    fixed = None

    def __init__(self, channel_id: int):
        self.channel_id = channel_id
        self.stamps: list[int] = []
        self.payloads: list[bytes] = []

    @property
    def ns(self):
        import numpy as np

        return np.asarray(self.stamps, dtype=np.int64)

    def take(self, rows) -> "_Singles":
        kept = _Singles(self.channel_id)
        kept.stamps = [self.stamps[i] for i in rows.tolist()]
        kept.payloads = [self.payloads[i] for i in rows.tolist()]
        return kept

    def records(self, rows):
        p = self.payloads
        return _build_records(self.channel_id, self.ns[rows], [p[i] for i in rows.tolist()])


_PACKED_INDEX: Any = None


def _packed_message_index():
    """``mcap.records.MessageIndex`` kept and written as arrays (the library's writes 2 struct
    calls per message: a third of the writer's time)."""
    global _PACKED_INDEX
    if _PACKED_INDEX is None:
        import numpy as np
        from mcap.records import MessageIndex

        class PackedMessageIndex(MessageIndex):
            """``records``: (log_time [ns], offset [bytes]) array pairs, one per write."""

            def write(self, stream) -> None:
                pairs = np.column_stack(
                    [
                        np.concatenate([a for a, _ in self.records]),
                        np.concatenate([b for _, b in self.records]),
                    ]
                )
                body = (
                    struct.pack("<HI", self.channel_id, pairs.nbytes)
                    + pairs.astype("<u8").tobytes()
                )
                stream.write(struct.pack("<BQ", OP_MESSAGE_INDEX, len(body)) + body)

        _PACKED_INDEX = PackedMessageIndex
    return _PACKED_INDEX


class McapLogWriter:
    """Write a pals MCAP log (context manager).

    Messages go to the file in log-time order across channels: what is written between two
    flushes (``flush()``, the flush interval, ``close()``) is held, then merged by log time and
    written. Blocks are held as the caller's arrays (not copied: do not change them before the
    next flush) and encoded slice by slice during the merge, so the JSON text of a long run is
    never in memory at once.

    :param path: output file.
    :param chunk_size: uncompressed chunk size [bytes]; a chunk is the unit a cut-short file loses.
        Default 1 MiB (atomic) or 64 KiB (``atomic=False``).
    :param atomic: write to ``<path>.partial`` and rename to ``path`` on a clean close, so an
        interrupted run never leaves a half-written ``path`` (the ``.partial`` file is removed when
        the ``with`` block raises). ``atomic=False`` writes ``path`` in place, unbuffered, so the
        file is readable after a SIGKILL up to its last flush.
    :param profile: MCAP header profile (default the standard empty profile).
    :param flush_interval_s: before a write, flush what is held when this much wall-clock time
        [s] has passed since the last flush (bounds what a crash of a slow logger loses; a write
        call's own messages are merged with the next ones). Default: 1 s when ``atomic=False``,
        never otherwise; ``math.inf``: never.
    :param compression: ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
    :param encoding: message encoding, ``"protobuf"`` (default: binary, whole arrays, 10-20x
        faster than JSON) or ``"json"`` (text; non-finite values left out). Foxglove reads both.
    :param precision: of the signal values, ``"float64"`` (default, lossless) or ``"float32"``
        (protobuf ``float``: values rounded to float32, a relative error <= 2**-24; a finite value
        beyond the float32 range is a ValueError); ``time_s`` and raw CAN frames stay as they are.
        JSON carries the same rounded values, so both encodings read back identically.
    :param indexed: write the message indexes (16 bytes per message, uncompressed) and the
        chunk indexes (default). ``False``: neither, a smaller file that Foxglove opens with
        its reader of unindexed files (the whole file loaded into memory, at most 1 GB) and
        the mcap library and pals read the same; Foxglove's indexed reader needs both
        (docs/mcap.md).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        chunk_size: int | None = None,
        atomic: bool = True,
        profile: str = PROFILE,
        flush_interval_s: float | None = None,
        compression: str = "zstd",
        encoding: str = DEFAULT_ENCODING,
        precision: str = DEFAULT_PRECISION,
        indexed: bool = True,
    ):
        from mcap.writer import CompressionType, IndexType, Writer

        if encoding not in ENCODINGS:
            raise ValueError(f"unknown message encoding {encoding!r} ({', '.join(ENCODINGS)})")
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r} ({', '.join(PRECISIONS)})")
        self.encoding = encoding
        self.precision = precision

        self.path = os.fspath(path)
        self.atomic = atomic
        self._target = self.path + ".partial" if atomic else self.path
        if chunk_size is None:
            chunk_size = 1024 * 1024 if atomic else 64 * 1024
        if flush_interval_s is None and not atomic:
            flush_interval_s = 1.0
        if flush_interval_s is not None and math.isinf(flush_interval_s):
            flush_interval_s = None
        self._flush_interval_s = flush_interval_s
        try:
            comp = {
                "zstd": CompressionType.ZSTD,
                "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE,
            }[compression]
        except KeyError:
            raise ValueError(f"unknown compression {compression!r} (zstd, lz4, none)") from None
        if atomic:
            self._file: Any = open(self._target, "wb")
        else:
            self._file = _UnbufferedFile(self._target)
        index_types = IndexType.ALL
        if not indexed:  # Foxglove's indexed reader needs both: neither or both
            index_types &= ~(IndexType.MESSAGE | IndexType.CHUNK)
        self.indexed = bool(indexed)
        self._writer = Writer(
            self._file, chunk_size=chunk_size, compression=comp, index_types=index_types
        )
        self._writer.start(profile=profile, library="pals-rig can_bridge.logfiles")
        self._channels: dict[str, tuple[int, tuple[str, ...]]] = {}
        self._raw_can_id: int | None = None
        self._layouts: dict[int, _Layout] = {}  # protobuf topic channels: their record layout
        self._single_packers: dict[int, struct.Struct] = {}
        self._zstd: dict[int, Any] = {}  # the chunk compressors by level (_finish_chunk)
        self._pending: list[Any] = []  # _SampleBlock | _RawBlock | _Singles, in write order
        self._singles: dict[int, _Singles] = {}
        self._n_singles = 0
        self._last_flush = time.monotonic()
        self._closed = False
        self.message_count = 0

    # -- registration ------------------------------------------------------------------------
    def add_topic(self, topic: Topic, signals: Sequence[str] | None = None) -> None:
        """Register a channel named ``topic.name`` carrying ``signals`` (default: all of the
        topic's)."""
        if topic.name in self._channels:
            raise ValueError(f"topic {topic.name} already registered")
        chosen = select_signals(topic, signals)
        if self.encoding == "protobuf":
            name, data = pb.topic_schema(topic, chosen, self.precision)
            schema_id = self._writer.register_schema(name=name, encoding="protobuf", data=data)
            channel_id = self._writer.register_channel(
                topic=topic.name, message_encoding="protobuf", schema_id=schema_id
            )
            self._layouts[channel_id] = _Layout(channel_id, (TIME, *chosen), self.precision)
        else:
            schema = topic_json_schema(topic, chosen)
            schema_id = self._writer.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
            channel_id = self._writer.register_channel(
                topic=topic.name, message_encoding="json", schema_id=schema_id
            )
        self._channels[topic.name] = (channel_id, chosen)

    def signals_of(self, topic_name: str) -> tuple[str, ...]:
        """The signal names, in order, a registered channel carries."""
        return self._channel(topic_name)[1]

    def _channel(self, topic_name: str) -> tuple[int, tuple[str, ...]]:
        try:
            return self._channels[topic_name]
        except KeyError:
            raise ValueError(f"topic {topic_name} is not registered (add_topic first)") from None

    # -- samples -----------------------------------------------------------------------------
    def write(
        self, topic_name: str, time_s: float, values: Mapping[str, float] | Sequence[float]
    ) -> None:
        """One sample of a topic at ``time_s`` [s]: a mapping by signal name or a sequence in
        order."""
        channel_id, names = self._channel(topic_name)
        if isinstance(values, Mapping):
            try:
                row = [values[n] for n in names]
            except KeyError as exc:
                raise ValueError(f"sample for {topic_name} lacks signal {exc.args[0]}") from None
        else:
            row = list(values)
            if len(row) != len(names):
                raise ValueError(
                    f"{topic_name} carries {len(names)} signals, got {len(row)} values"
                )
        ns = _ns(time_s)
        row = [x if math.isfinite(x) else math.nan for x in map(float, row)]
        f32 = self.precision == "float32"
        if f32:
            row = _float32_row(topic_name, row)
        if self.encoding == "protobuf":
            wire, fmt = (5, "f") if f32 else (1, "d")
            packer = self._single_packers.get(channel_id)
            if packer is None:
                packer = struct.Struct("<Bd" + ("B" + fmt) * len(names))
                self._single_packers[channel_id] = packer
            # field k: (k << 3) | wire, one byte for k <= 15
            tags = [0x09, *range(0x10 + wire, 0x10 + wire + 8 * len(names), 8)]
            if len(names) + 1 > 15:
                payload = pb.field_key(1, 1) + struct.pack("<d", float(time_s))
                payload += b"".join(
                    pb.field_key(k, wire) + struct.pack("<" + fmt, x) for k, x in enumerate(row, 2)
                )
            else:
                payload = packer.pack(
                    *(y for pair in zip(tags, [float(time_s), *row]) for y in pair)
                )
        else:
            payload = _sample_json(names, time_s, row)
        self._add_single(channel_id, ns, payload)

    def write_block(
        self, topic_name: str, time_s: "np.ndarray", values: "np.ndarray", log_time_ns=None
    ) -> None:
        """Many samples at once: ``time_s`` shape (N,) [s], ``values`` shape (N, n_signals).
        ``log_time_ns``: the messages' log times [ns, integers] (default ``round(time_s *
        1e9)``, which in float64 steps by 256 ns at epoch times: a converted log gives its own
        exact times)."""
        import numpy as np

        channel_id, names = self._channel(topic_name)
        t = np.asarray(time_s, dtype=float).reshape(-1)
        v = np.asarray(values, dtype=float)
        if v.ndim == 1 and len(names) == 1:
            v = v.reshape(-1, 1)
        if v.shape != (t.size, len(names)):
            raise ValueError(f"{topic_name}: values shape {v.shape} != ({t.size}, {len(names)})")
        if t.size == 0:
            return
        ns = _block_ns(topic_name, t, log_time_ns)
        if self.precision == "float32":
            v = _float32_block(topic_name, v)
        block = _SampleBlock(channel_id, names, t, v, ns, self._layouts.get(channel_id))
        self._add_pending(block, t.size)

    # -- raw CAN -----------------------------------------------------------------------------
    def _raw_channel(self) -> int:
        if self._raw_can_id is None:
            if self.encoding == "protobuf":
                schema_id = self._writer.register_schema(
                    name=pb.RAW_CAN_NAME,
                    encoding="protobuf",
                    data=pb.descriptor_set(pb.RAW_CAN_NAME, pb.RAW_CAN_FIELDS),
                )
            else:
                schema_id = self._writer.register_schema(
                    name=RAW_CAN_JSON_SCHEMA["title"],
                    encoding="jsonschema",
                    data=json.dumps(RAW_CAN_JSON_SCHEMA).encode(),
                )
            self._raw_can_id = self._writer.register_channel(
                topic=RAW_CAN_TOPIC, message_encoding=self.encoding, schema_id=schema_id
            )
        return self._raw_can_id

    def write_raw_can(
        self,
        time_s: float,
        arbitration_id: int,
        data: bytes,
        *,
        is_extended: bool = False,
        is_error: bool = False,
        is_remote: bool = False,
        dlc: int | None = None,
        channel: str = "can0",
        log_time_ns: int | None = None,
    ) -> None:
        """One raw CAN frame on ``/can/raw`` (``dlc``: default the payload's length; a remote
        frame's requested length, its ``data`` being ignored; ``log_time_ns``: as
        :meth:`write_block`'s)."""
        channel_id = self._raw_channel()
        payload = b"" if is_remote else bytes(data)
        length = len(payload) if dlc is None else int(dlc)
        ns = _ns(time_s)
        if log_time_ns is not None:
            ns = int(log_time_ns)
            if ns < 0:
                raise ValueError(f"MCAP log times must be >= 0 ns, got {ns}")
        if self.encoding == "protobuf":
            msg = pb.encode_raw_can(
                float(time_s),
                int(arbitration_id),
                payload,
                length,
                is_extended,
                is_error,
                is_remote,
                str(channel),
            )
        else:
            msg = (
                f'{{"time_s":{float(time_s)!r},"arbitration_id":{int(arbitration_id)},'
                f'"dlc":{length},"data":"{payload.hex()}",'
                f'"is_extended":{"true" if is_extended else "false"},'
                f'"is_error":{"true" if is_error else "false"},'
                f'"is_remote":{"true" if is_remote else "false"},'
                f'"channel":{json.dumps(str(channel))}}}'
            ).encode()
        self._add_single(channel_id, ns, msg)

    def write_raw_can_block(
        self,
        time_s: "np.ndarray",
        arbitration_id: "np.ndarray",
        data: "np.ndarray",
        dlc: "np.ndarray",
        *,
        is_extended: "np.ndarray | bool" = False,
        is_remote: "np.ndarray | bool" = False,
        channel: str = "can0",
        log_time_ns=None,
    ) -> None:
        """Many raw CAN frames: ``data`` shape (N, 8) uint8, only the first ``dlc[i]`` bytes used
        (none of a remote frame's: its ``dlc`` is the length requested); ``log_time_ns``: as
        :meth:`write_block`'s."""
        import numpy as np

        channel_id = self._raw_channel()
        t = np.asarray(time_s, dtype=float).reshape(-1)
        if t.size == 0:
            return
        ns = _block_ns(RAW_CAN_TOPIC, t, log_time_ns)
        block = _RawBlock(
            channel_id,
            t,
            np.asarray(arbitration_id, dtype=np.int64).reshape(-1),
            np.asarray(dlc, dtype=np.int64).reshape(-1),
            np.asarray(data, dtype=np.uint8).reshape(t.size, -1),
            np.broadcast_to(np.asarray(is_extended, dtype=bool), t.shape),
            np.broadcast_to(np.asarray(is_remote, dtype=bool), t.shape),
            str(channel),
            ns,
            self.encoding == "protobuf",
        )
        self._add_pending(block, t.size)

    # -- the merge ---------------------------------------------------------------------------
    def _add_single(self, channel_id: int, ns: int, payload: bytes) -> None:
        self._maybe_flush()
        s = self._singles.get(channel_id)
        if s is None:
            s = self._singles[channel_id] = _Singles(channel_id)
            self._pending.append(s)
        s.stamps.append(ns)
        s.payloads.append(payload)
        self.message_count += 1
        self._n_singles += 1
        if self._n_singles >= _MAX_PENDING_SINGLES:
            self._merge()

    def _add_pending(self, block, n: int) -> None:
        self._maybe_flush()
        self._pending.append(block)
        self.message_count += n

    def _maybe_flush(self) -> None:
        if self._flush_interval_s is not None and self._pending:
            if time.monotonic() - self._last_flush >= self._flush_interval_s:
                self.flush()

    def _merge(self, before_ns: int | None = None) -> None:
        """Write what is held, merged by log time (stable: equal times keep write order); with
        ``before_ns`` only the messages logged before it, the rest stays held."""
        import numpy as np

        blocks, self._pending, self._singles, self._n_singles = self._pending, [], {}, 0
        if not blocks:
            return
        stamps = [b.ns for b in blocks]
        if before_ns is not None:
            kept = [b.take(np.flatnonzero(ns >= before_ns)) for b, ns in zip(blocks, stamps)]
            self._pending = [b for b in kept if b.ns.size]
            self._n_singles = sum(len(b.payloads) for b in self._pending if isinstance(b, _Singles))
            early = [np.flatnonzero(ns < before_ns) for ns in stamps]
            blocks = [
                b.take(rows) if rows.size < ns.size else b
                for b, rows, ns in zip(blocks, early, stamps)
                if rows.size
            ]
            if not blocks:
                return
            stamps = [b.ns for b in blocks]
        if len(blocks) == 1:
            order = np.argsort(stamps[0], kind="stable")
            which = np.zeros(order.size, np.int64)
            rows = order
            merged_ns = stamps[0][order]
        else:
            sizes = np.array([s.size for s in stamps])
            all_ns = np.concatenate(stamps)
            order = np.argsort(all_ns, kind="stable")
            which = np.repeat(np.arange(len(blocks)), sizes)[order]
            rows = order - (np.cumsum(sizes) - sizes)[which]
            merged_ns = all_ns[order]
        cids = np.array([b.channel_id for b in blocks], dtype=np.int64)
        # whole turns of the blocks
        step = max(len(blocks), _MERGE_SLICE - _MERGE_SLICE % len(blocks))
        for lo in range(0, order.size, step):
            hi = min(lo + step, order.size)
            w, r = which[lo:hi], rows[lo:hi]
            flat, rec_lens = self._slice_records(blocks, w, r)
            self._add_messages(cids[w], merged_ns[lo:hi], flat, rec_lens)

    @staticmethod
    def _slice_records(blocks, w, r):
        """The records of one merge slice (message i: row ``r[i]`` of ``blocks[w[i]]``), in
        order."""
        import numpy as np

        present = np.flatnonzero(np.bincount(w)).tolist()  # (np.unique sorts: 5x slower)
        if len(present) == 1:
            return blocks[present[0]].records(r)
        k = len(present)
        period = w[:k]
        if (
            all(blocks[b].fixed for b in present)
            and w.size % k == 0
            and len(set(period.tolist())) == k
            and (w.reshape(-1, k) == period).all()
        ):
            # the channels take turns (samples of every topic at the same instants): each
            # block's records are one column band of a (turns, period bytes) array
            sizes = [blocks[b].fixed for b in period.tolist()]
            out = np.empty((w.size // k, sum(sizes)), np.uint8)
            at = 0
            for j, (b, size) in enumerate(zip(period.tolist(), sizes)):
                flat, _ = blocks[b].records(r[j::k])
                out[:, at : at + size] = flat.reshape(-1, size)
                at += size
            return out.reshape(-1), np.tile(np.array(sizes, np.int64), w.size // k)
        # any interleaving: every block's records, gathered byte by byte into the merged order
        parts, src_start, rec_lens = [], np.empty(w.size, np.int64), np.empty(w.size, np.int64)
        base = 0
        for b in present:
            sel = np.flatnonzero(w == b)
            flat, lens = blocks[b].records(r[sel])
            parts.append(flat)
            src_start[sel] = base + np.cumsum(lens) - lens
            rec_lens[sel] = lens
            base += flat.size
        dst_start = np.cumsum(rec_lens) - rec_lens
        idx = np.repeat(src_start - dst_start, rec_lens) + np.arange(base)
        return np.concatenate(parts)[idx], rec_lens

    def _add_messages(
        self,
        cids: "np.ndarray",
        stamps: "np.ndarray",
        records: "np.ndarray",
        rec_lens: "np.ndarray",
    ) -> None:
        """Append message records (flat uint8, their lengths [bytes]; log_time = publish_time =
        ``stamps[i]`` [ns], channel ``cids[i]``) in order.

        ``mcap.writer.Writer.add_message`` costs ~10 us per message in Python, which would
        dominate ``pals simulate`` (6 topics x 1 kHz). This does the same bookkeeping with whole
        arrays: the same message records, message indexes, chunk boundaries (a chunk is finished
        once it exceeds ``chunk_size``, as the Writer does) and statistics. It uses the Writer's
        private state (mcap 1.x); if that is not there, it falls back to ``add_message``.
        ``tests/test_mcap_io.py`` reads the result back with the mcap library's indexed reader.
        """
        import numpy as np

        n = rec_lens.size
        if not n:
            return
        ends = np.cumsum(rec_lens)
        starts = ends - rec_lens  # record offsets from the first one [bytes]
        w = self._writer
        try:
            cb = w._Writer__chunk_builder
            stats = w._Writer__statistics
            chunk_size = w._Writer__chunk_size
            finalize = w._Writer__finalize_chunk
            cb.record_writer._buffer  # noqa: B018 - probe the private layout once
            index_type = _packed_message_index()
        except AttributeError:  # pragma: no cover - other mcap versions
            cb = None
        if cb is None:  # pragma: no cover
            for cid, stamp, a, b in zip(
                cids.tolist(), stamps.tolist(), starts.tolist(), ends.tolist()
            ):
                w.add_message(cid, stamp, records[a + HEAD_LEN : b].tobytes(), stamp)
            return
        lo, hi = int(stamps.min()), int(stamps.max())
        stats.message_start_time = (
            lo if stats.message_count == 0 else min(lo, stats.message_start_time)
        )
        stats.message_end_time = max(hi, stats.message_end_time)
        per_channel = np.bincount(cids)
        for cid in np.flatnonzero(per_channel).tolist():
            stats.channel_message_counts[cid] += int(per_channel[cid])
        stats.message_count += n
        i = 0
        while i < n:
            buf = cb.record_writer._buffer  # a new BytesIO after every finished chunk
            offset = buf.tell()
            # messages go into this chunk while it is at most chunk_size before them
            j = max(i + 1, int(np.searchsorted(starts, chunk_size - offset + starts[i], "right")))
            size = int(ends[j - 1] - starts[i])
            buf.write(records[starts[i] : ends[j - 1]].data)
            seg_cids, seg_stamps = cids[i:j], stamps[i:j]
            seg_offsets = starts[i:j] - starts[i] + offset
            for cid in np.flatnonzero(np.bincount(seg_cids)).tolist() if self.indexed else ():
                mine = seg_cids == cid
                index = cb.message_indices.get(cid)
                if index is None:
                    index = cb.message_indices[cid] = index_type(channel_id=cid, records=[])
                if isinstance(index, index_type):
                    index.records.append((seg_stamps[mine], seg_offsets[mine]))
                else:  # pragma: no cover - an index the library started (add_message)
                    index.records.extend(zip(seg_stamps[mine].tolist(), seg_offsets[mine].tolist()))
            seg_lo, seg_hi = int(seg_stamps.min()), int(seg_stamps.max())
            cb.message_start_time = (
                seg_lo if cb.num_messages == 0 else min(seg_lo, cb.message_start_time)
            )
            cb.message_end_time = max(seg_hi, cb.message_end_time)
            cb.num_messages += j - i
            if offset + size > chunk_size:
                self._finish_chunk(finalize)
            i = j

    def _finish_chunk(self, finalize) -> None:
        """``Writer.__finalize_chunk`` (``finalize``) with one reused zstd compressor (the
        library compresses each chunk with a new level-3 context) at :data:`ZSTD_LEVELS` of
        the encoding. The same records: chunk, its message indexes, its chunk index."""
        from mcap.records import Chunk, ChunkIndex
        from mcap.writer import CompressionType, IndexType

        w = self._writer
        try:
            if w._Writer__compression != CompressionType.ZSTD:
                return finalize()
            cb, rb, stream = w._Writer__chunk_builder, w._Writer__record_builder, w._Writer__stream
            flush, stats = w._Writer__flush, w._Writer__statistics
            chunk_indices, index_types = w._Writer__chunk_indices, w._Writer__index_types
            crcs = w._Writer__enable_crcs
        except AttributeError:  # pragma: no cover - other mcap versions
            return finalize()
        if cb.num_messages == 0:
            return None
        # a file with raw frames (logger, convert) is compressed for them
        kind = self.encoding
        if kind == "protobuf" and self.precision == "float32":
            kind = "protobuf-float32"
        level = ZSTD_LEVELS["raw_can" if self._raw_can_id is not None else kind]
        ctx = self._zstd.get(level)
        if ctx is None:
            import zstandard

            ctx = self._zstd[level] = zstandard.ZstdCompressor(level=level)
        stats.chunk_count += 1
        data = cb.end()
        packed = ctx.compress(data)
        chunk = Chunk(
            compression="zstd",
            data=packed,
            message_start_time=cb.message_start_time,
            message_end_time=cb.message_end_time,
            uncompressed_crc=zlib.crc32(data) if crcs else 0,
            uncompressed_size=len(data),
        )
        flush()
        start = stream.tell()
        chunk.write(rb)
        index = ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            chunk_start_offset=start,
            chunk_length=rb.count,
            message_index_offsets={},
            message_index_length=0,
            compression="zstd",
            compressed_size=len(packed),
            uncompressed_size=len(data),
        )
        flush()
        index_start = stream.tell()
        if index_types & IndexType.MESSAGE:
            for cid, message_index in cb.message_indices.items():
                index.message_index_offsets[cid] = index_start + rb.count
                message_index.write(rb)
        index.message_index_length = rb.count
        flush()
        chunk_indices.append(index)
        cb.reset()
        return None

    # -- metadata / lifecycle ----------------------------------------------------------------
    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """A metadata record; values that are not ``str`` are stored as ``str(value)``."""
        self._writer.add_metadata(
            str(name), {str(k): v if isinstance(v, str) else str(v) for k, v in data.items()}
        )

    def write_held(self, before_s: float | None = None) -> None:
        """Merge what is held into the chunks (finished as they fill, as the file grows).

        ``before_s`` [s]: only the messages logged before this time; the rest stays held (a
        logger whose open cycle's samples are still to come, with earlier log times than frames
        already received, keeps the file in log-time order this way).
        """
        self._merge(None if before_s is None else _ns(max(float(before_s), 0.0)))

    def flush(self, before_s: float | None = None) -> None:
        """:meth:`write_held`, then finish the open chunk and hand everything to the OS."""
        self.write_held(before_s)
        self._writer.flush()
        self._file.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary and footer; with ``atomic=True`` rename ``<path>.partial`` to
        ``path``."""
        if self._closed:
            return
        self._closed = True
        try:
            self._merge()
            self._writer.finish()
        finally:
            self._file.close()
        if self.atomic:
            os.replace(self._target, self.path)

    def abort(self) -> None:
        """Close without finishing: an atomic writer removes its ``.partial`` file."""
        if self._closed:
            return
        self._closed = True
        self._pending, self._singles = [], {}
        try:
            self._file.close()
        finally:
            if self.atomic:
                try:
                    os.remove(self._target)
                except FileNotFoundError:
                    pass

    def __enter__(self) -> "McapLogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif self.atomic:
            self.abort()
        else:
            # In-place logger: keep what was recorded, properly finished, even on an error.
            self.close()
