"""MCAP logs of the PALS rig: a writer for ``pals simulate`` / the gateway logger, and a stream reader.

Layout of a pals MCAP file (the standard empty profile ``""``):

* one channel per schema topic (:mod:`analysis.schema`), named like the topic (``/rig/body``).
  Every message is one sample of the whole topic (or of the subset of signals the channel was
  registered with): ``time_s`` [s] and one number per signal, named as the signal (its unit in
  its name). Two message encodings, both read natively by Foxglove and read the same here:

  - ``protobuf`` (the default): schema a FileDescriptorSet of one proto3 message
    (``pals.RigBody`` for ``/rig/body``), ``time_s`` field 1 then one ``double`` per signal;
    every field is written, in field order, so a channel's messages have one fixed size and a
    block of samples is one numpy array. A non-finite value (a signal missing from that
    sample) is written as NaN; Foxglove's plots leave a gap.
  - ``json``: a JSON schema (an object with ``time_s`` and one ``"type": "number"`` property
    per signal). A non-finite value is left out of its message: JSON has no NaN, and a ``null``
    is not a number to a JSON-schema consumer. The reader gives NaN for it, and for a schema
    property no message carries.

* raw CAN frames on ``/can/raw`` (fields ``time_s``, ``arbitration_id``, ``dlc``, ``data``,
  ``is_extended``, ``is_error``, ``is_remote``, ``channel``; ``data`` is hex text in JSON, bytes
  in protobuf; a remote frame has no data, its ``dlc`` is the requested length; a file without
  ``is_remote`` reads as data frames).
* metadata records (``name`` -> str:str dict), e.g. scheme, road, parameters, package version.
* ``log_time`` = ``publish_time`` = ``round(time_s * 1e9)`` integer nanoseconds; messages are in
  log-time order across channels (the writer merges what it is given between flushes).

Files of older pals versions (JSON only; ``"type": ["number", "null"]``, ``null`` values, profile
``"pals"``) read the same.

The writer imports no pandas (the gateway logger runs on small boards); the reader imports pandas
lazily inside :func:`read_mcap`. The reader frames the file's records itself, sequentially, and
never needs the summary section, so a file cut short (power loss, SIGKILL of a logger writing
with ``atomic=False``) still yields every complete chunk; what was lost is named in
``McapLog.warnings``.
"""

from __future__ import annotations

import json
import logging
import math
import mmap
import os
import stat
import struct
import time
import zlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping, Sequence

from analysis import mcap_protobuf as pb
from analysis.errors import LogFormatError
from analysis.schema import TIME, Topic

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np
    import pandas as pd

log = logging.getLogger(__name__)

#: message encodings the writer offers (both read back the same)
ENCODINGS = ("protobuf", "json")
DEFAULT_ENCODING = "protobuf"
PROFILE = ""  # the standard profile: no extra conventions a reader must know
RAW_CAN_TOPIC = "/can/raw"
_MAGIC = b"\x89MCAP0\r\n"

# Record opcodes of the MCAP spec (https://mcap.dev/spec).
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_METADATA, _OP_DATA_END = 0x07, 0x0C, 0x0F

#: messages encoded and written per step of the merge (bounds the memory of the JSON text)
_MERGE_SLICE = 1 << 15
#: single-message writes held before they are merged and written without waiting for a flush
_MAX_PENDING_SINGLES = 1 << 18

_RAW_CAN_FIELDS = ("time_s", "arbitration_id", "dlc", "data", "is_extended", "is_error", "is_remote",
                   "channel")
_RAW_CAN_SCHEMA = {
    "type": "object",
    "title": "pals.can.RawFrame",
    "description": "One raw CAN frame as seen on the bus.",
    "properties": {
        "time_s": {"type": "number", "description": "frame timestamp [s]"},
        "arbitration_id": {"type": "integer", "description": "CAN identifier"},
        "dlc": {"type": "integer", "description": "data length code [bytes]"},
        "data": {"type": "string", "description": "payload, hex, 2 characters per byte"},
        "is_extended": {"type": "boolean", "description": "29-bit identifier"},
        "is_error": {"type": "boolean", "description": "error frame"},
        "is_remote": {"type": "boolean",
                      "description": "remote transmission request: no data, dlc = length requested"},
        "channel": {"type": "string", "description": "bus/interface name"},
    },
}


def topic_json_schema(topic: Topic, signals: Sequence[str] | None = None) -> dict[str, Any]:
    """Foxglove-plottable JSON schema of one topic: ``time_s`` plus one number per signal.

    One type string per property (Foxglove's JSON-schema parser accepts no type lists); a
    signal absent from a message (non-finite sample) is simply not there.
    """
    chosen = _select_signals(topic, signals)
    by_name = {s.name: s for s in topic.signals}
    props: dict[str, Any] = {TIME: {"type": "number", "description": "sample time [s]"}}
    for name in chosen:
        sig = by_name[name]
        props[name] = {"type": "number",
                       "description": f"{sig.description} [{sig.unit}]; absent when not finite"}
    return {
        "type": "object",
        "title": "pals" + topic.name.replace("/", "."),
        "description": topic.description,
        "properties": props,
        "required": [TIME],
    }


def topic_protobuf_schema(topic: Topic, signals: Sequence[str] | None = None) -> tuple[str, bytes]:
    """(message name, FileDescriptorSet) of one topic's protobuf channel: ``time_s`` [s] then one
    double per signal (default: all of the topic's), e.g. ``pals.RigBody`` for ``/rig/body``."""
    return pb.topic_schema(topic, _select_signals(topic, signals))


def _select_signals(topic: Topic, signals: Sequence[str] | None) -> tuple[str, ...]:
    if signals is None:
        return topic.signal_names
    unknown = [s for s in signals if s not in topic.signal_names]
    if unknown:
        raise ValueError(f"signals {unknown} are not in topic {topic.name}")
    return tuple(signals)


def _ns(time_s: float) -> int:
    """Seconds -> integer nanoseconds (MCAP log_time); negative times are not representable."""
    time_s = float(time_s)
    if not math.isfinite(time_s) or time_s < 0:
        raise ValueError(f"MCAP timestamps must be finite and >= 0 s, got {time_s!r}")
    return round(time_s * 1e9)


def _block_ns(name: str, t: "np.ndarray") -> "np.ndarray":
    import numpy as np

    if t.size and (not np.all(np.isfinite(t)) or t.min() < 0):
        raise ValueError(f"{name}: sample times must be finite and >= 0 s")
    return np.rint(t * 1e9).astype(np.int64)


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
# A protobuf topic message has every field, in field order (analysis.mcap_protobuf), so each of a
# channel's records has one size and a block of samples is one numpy array, record heads included.

class _Layout:
    """The fixed record layout of one protobuf topic channel: record head, then per field its tag
    and double. ``dtype`` views a record (``itemsize`` bytes) with fields ``log_time``,
    ``publish_time`` and the value names; ``template`` is a record with every constant byte set."""

    def __init__(self, channel_id: int, names: Sequence[str]):
        import numpy as np

        self.names = tuple(names)
        payload = bytearray()
        offsets = []
        for number in range(1, len(self.names) + 1):
            payload += pb.field_key(number, 1)
            offsets.append(_HEAD_LEN + len(payload))
            payload += bytes(8)
        self.payload_size = len(payload)
        self.itemsize = _HEAD_LEN + self.payload_size
        head = _MSG_RECORD_HEAD.pack(_OP_MESSAGE, _MSG_HEAD.size + self.payload_size, channel_id, 0, 0, 0)
        self.template = np.frombuffer(head + bytes(payload), np.uint8)
        self.dtype = np.dtype({"names": ["log_time", "publish_time", *self.names],
                               "formats": ["<u8", "<u8"] + ["<f8"] * len(self.names),
                               "offsets": [15, 23, *offsets], "itemsize": self.itemsize})

    def records(self, ns, t, v) -> "np.ndarray":
        """Records of samples ``t`` [s], ``v`` (n, len(names) - 1) at ``ns`` [ns]: (n, itemsize) uint8."""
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
    """Message records (flat uint8, record lengths) of ``payloads`` on channel(s) ``cid`` at ``stamps`` [ns]."""
    import numpy as np

    n = len(payloads)
    lens = np.fromiter(map(len, payloads), np.int64, n)
    rec_lens = lens + _HEAD_LEN
    starts = np.cumsum(rec_lens) - rec_lens
    heads = np.zeros(n, _MSG_RECORD_DTYPE)
    heads["op"] = _OP_MESSAGE
    heads["length"] = lens + _MSG_HEAD.size
    heads["channel_id"] = cid
    heads["log_time"] = stamps
    heads["publish_time"] = stamps
    out = np.empty(int(rec_lens.sum()), np.uint8)
    at_head = (starts[:, None] + np.arange(_HEAD_LEN)).reshape(-1)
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

    def __init__(self, channel_id: int, names: tuple[str, ...], t, v, ns, layout: "_Layout | None" = None):
        self.channel_id, self.names, self.t, self.v, self.ns = channel_id, names, t, v, ns
        self.layout = layout
        self.fixed = layout.itemsize if layout is not None else None
        self._templates: dict[bytes, str] = {}

    def _template(self, mask) -> str:
        key = mask.tobytes()
        tmpl = self._templates.get(key)
        if tmpl is None:
            # %r of a Python float is its shortest round-trip repr, i.e. valid JSON when finite
            tmpl = ('{"' + TIME + '":%r'
                    + "".join(f',"{n}":%r' for n, keep in zip(self.names, mask.tolist()) if keep) + "}")
            self._templates[key] = tmpl
        return tmpl

    def take(self, rows) -> "_SampleBlock":
        return _SampleBlock(self.channel_id, self.names, self.t[rows], self.v[rows], self.ns[rows], self.layout)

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
            out[sel] = [(tmpl % tuple(r)).encode()
                        for r in np.column_stack([t[sel], v[sel][:, mask]]).tolist()]
        return out.tolist()


class _RawBlock:
    """``write_raw_can_block`` frames, kept as arrays and encoded at the merge."""

    __slots__ = ("channel_id", "t", "ids", "lens", "payload", "ext", "rtr", "chan", "ns", "binary")
    fixed = None

    def __init__(self, channel_id, t, ids, lens, payload, ext, rtr, chan, ns, binary):
        self.channel_id, self.t, self.ids, self.lens, self.payload = channel_id, t, ids, lens, payload
        self.ext, self.rtr, self.chan, self.ns, self.binary = ext, rtr, chan, ns, binary

    def take(self, rows) -> "_RawBlock":
        return _RawBlock(self.channel_id, self.t[rows], self.ids[rows], self.lens[rows],
                         self.payload[rows], self.ext[rows], self.rtr[rows], self.chan, self.ns[rows],
                         self.binary)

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
        data_at = _HEAD_LEN + pb.RAW_CAN_HEAD.size + len(chan) + 2
        lens = np.where(self.rtr[rows], 0, self.lens[rows])
        if lens.size and (lens.max() >= 128 or self.lens[rows].max() >= 128):
            raise ValueError("CAN frame dlc: at most 127")
        width = data_at + self.payload.shape[1]
        head = np.zeros(n, [("op", "u1"), ("length", "<u8"), ("channel_id", "<u2"), ("sequence", "<u4"),
                            ("log_time", "<u8"), ("publish_time", "<u8"), ("t_tag", "u1"), ("t", "<f8"),
                            ("id_tag", "u1"), ("id", "<u4"), ("dlc_tag", "u1"), ("dlc", "u1"),
                            ("ext_tag", "u1"), ("ext", "u1"), ("err_tag", "u1"), ("err", "u1"),
                            ("rtr_tag", "u1"), ("rtr", "u1")])
        payload_lens = data_at - _HEAD_LEN + lens
        head["op"] = _OP_MESSAGE
        head["length"] = payload_lens + _MSG_HEAD.size
        head["channel_id"] = self.channel_id
        head["log_time"] = head["publish_time"] = self.ns[rows]
        head["t_tag"], head["t"] = 0x09, self.t[rows]
        head["id_tag"], head["id"] = 0x15, self.ids[rows] & 0xFFFFFFFF
        head["dlc_tag"], head["dlc"] = 0x18, self.lens[rows]
        head["ext_tag"], head["ext"] = 0x28, self.ext[rows]
        head["err_tag"] = 0x30
        head["rtr_tag"], head["rtr"] = 0x38, self.rtr[rows]
        mat = np.empty((n, width), np.uint8)
        mat[:, :head.dtype.itemsize] = head.view(np.uint8).reshape(n, -1)
        mat[:, head.dtype.itemsize:data_at - 2] = np.frombuffer(chan, np.uint8)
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
                (f'{{"time_s":{ts!r},"arbitration_id":{ids[i]},"dlc":{n},'
                 f'"data":"{"" if rtr[i] else payload[i, :n].tobytes().hex()}",'
                 f'"is_extended":{"true" if ext[i] else "false"},"is_error":false,'
                 f'"is_remote":{"true" if rtr[i] else "false"},"channel":{chan}}}').encode())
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
                pairs = np.column_stack([np.concatenate([a for a, _ in self.records]),
                                         np.concatenate([b for _, b in self.records])])
                body = struct.pack("<HI", self.channel_id, pairs.nbytes) + pairs.astype("<u8").tobytes()
                stream.write(struct.pack("<BQ", _OP_MESSAGE_INDEX, len(body)) + body)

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
    :param encoding: message encoding, ``"protobuf"`` (default: binary, whole arrays, a third of
        the JSON file) or ``"json"`` (text; non-finite values left out). Foxglove reads both.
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
    ):
        from mcap.writer import CompressionType, Writer

        if encoding not in ENCODINGS:
            raise ValueError(f"unknown message encoding {encoding!r} ({', '.join(ENCODINGS)})")
        self.encoding = encoding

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
            comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                    "none": CompressionType.NONE}[compression]
        except KeyError:
            raise ValueError(f"unknown compression {compression!r} (zstd, lz4, none)") from None
        if atomic:
            self._file: Any = open(self._target, "wb")
        else:
            self._file = _UnbufferedFile(self._target)
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp)
        self._writer.start(profile=profile, library="pals-rig analysis.mcap_io")
        self._channels: dict[str, tuple[int, tuple[str, ...]]] = {}
        self._raw_can_id: int | None = None
        self._layouts: dict[int, _Layout] = {}  # protobuf topic channels: their record layout
        self._single_packers: dict[int, struct.Struct] = {}
        self._zstd: Any = None  # the chunk compressor (_finish_chunk)
        self._pending: list[Any] = []  # _SampleBlock | _RawBlock | _Singles, in write order
        self._singles: dict[int, _Singles] = {}
        self._n_singles = 0
        self._last_flush = time.monotonic()
        self._closed = False
        self.message_count = 0

    # -- registration ------------------------------------------------------------------------
    def add_topic(self, topic: Topic, signals: Sequence[str] | None = None) -> None:
        """Register a channel named ``topic.name`` carrying ``signals`` (default: all of the topic's)."""
        if topic.name in self._channels:
            raise ValueError(f"topic {topic.name} already registered")
        chosen = _select_signals(topic, signals)
        if self.encoding == "protobuf":
            name, data = pb.topic_schema(topic, chosen)
            schema_id = self._writer.register_schema(name=name, encoding="protobuf", data=data)
            channel_id = self._writer.register_channel(
                topic=topic.name, message_encoding="protobuf", schema_id=schema_id)
            self._layouts[channel_id] = _Layout(channel_id, (TIME, *chosen))
        else:
            schema = topic_json_schema(topic, chosen)
            schema_id = self._writer.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())
            channel_id = self._writer.register_channel(
                topic=topic.name, message_encoding="json", schema_id=schema_id)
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
    def write(self, topic_name: str, time_s: float,
              values: Mapping[str, float] | Sequence[float]) -> None:
        """One sample of a topic at ``time_s`` [s]: a mapping by signal name or a sequence in order."""
        channel_id, names = self._channel(topic_name)
        if isinstance(values, Mapping):
            try:
                row = [values[n] for n in names]
            except KeyError as exc:
                raise ValueError(f"sample for {topic_name} lacks signal {exc.args[0]}") from None
        else:
            row = list(values)
            if len(row) != len(names):
                raise ValueError(f"{topic_name} carries {len(names)} signals, got {len(row)} values")
        ns = _ns(time_s)
        if self.encoding == "protobuf":
            row = [x if math.isfinite(x) else math.nan for x in map(float, row)]
            packer = self._single_packers.get(channel_id)
            if packer is None:
                packer = self._single_packers[channel_id] = struct.Struct("<" + "Bd" * (len(names) + 1))
            tags = range(0x09, 0x09 + 8 * (len(names) + 1), 8)  # field k: (k << 3) | 1, k <= 15
            if len(names) + 1 > 15:
                payload = b"".join(pb.field_key(k, 1) + struct.pack("<d", x)
                                   for k, x in enumerate([float(time_s), *row], 1))
            else:
                payload = packer.pack(*(y for pair in zip(tags, [float(time_s), *row]) for y in pair))
        else:
            payload = _sample_json(names, time_s, row)
        self._add_single(channel_id, ns, payload)

    def write_block(self, topic_name: str, time_s: "np.ndarray", values: "np.ndarray") -> None:
        """Many samples at once: ``time_s`` shape (N,) [s], ``values`` shape (N, n_signals)."""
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
        ns = _block_ns(topic_name, t)
        self._add_pending(_SampleBlock(channel_id, names, t, v, ns, self._layouts.get(channel_id)), t.size)

    # -- raw CAN -----------------------------------------------------------------------------
    def _raw_channel(self) -> int:
        if self._raw_can_id is None:
            if self.encoding == "protobuf":
                schema_id = self._writer.register_schema(
                    name=pb.RAW_CAN_NAME, encoding="protobuf",
                    data=pb.descriptor_set(pb.RAW_CAN_NAME, pb.RAW_CAN_FIELDS))
            else:
                schema_id = self._writer.register_schema(
                    name=_RAW_CAN_SCHEMA["title"], encoding="jsonschema",
                    data=json.dumps(_RAW_CAN_SCHEMA).encode())
            self._raw_can_id = self._writer.register_channel(
                topic=RAW_CAN_TOPIC, message_encoding=self.encoding, schema_id=schema_id)
        return self._raw_can_id

    def write_raw_can(self, time_s: float, arbitration_id: int, data: bytes, *,
                      is_extended: bool = False, is_error: bool = False, is_remote: bool = False,
                      dlc: int | None = None, channel: str = "can0") -> None:
        """One raw CAN frame on ``/can/raw`` (``dlc``: default the payload's length; a remote
        frame's requested length, its ``data`` being ignored)."""
        channel_id = self._raw_channel()
        payload = b"" if is_remote else bytes(data)
        length = len(payload) if dlc is None else int(dlc)
        ns = _ns(time_s)
        if self.encoding == "protobuf":
            msg = pb.encode_raw_can(float(time_s), int(arbitration_id), payload, length, is_extended,
                                    is_error, is_remote, str(channel))
        else:
            msg = (f'{{"time_s":{float(time_s)!r},"arbitration_id":{int(arbitration_id)},'
                   f'"dlc":{length},"data":"{payload.hex()}",'
                   f'"is_extended":{"true" if is_extended else "false"},'
                   f'"is_error":{"true" if is_error else "false"},'
                   f'"is_remote":{"true" if is_remote else "false"},"channel":{json.dumps(str(channel))}}}'
                   ).encode()
        self._add_single(channel_id, ns, msg)

    def write_raw_can_block(self, time_s: "np.ndarray", arbitration_id: "np.ndarray",
                            data: "np.ndarray", dlc: "np.ndarray", *,
                            is_extended: "np.ndarray | bool" = False,
                            is_remote: "np.ndarray | bool" = False, channel: str = "can0") -> None:
        """Many raw CAN frames: ``data`` shape (N, 8) uint8, only the first ``dlc[i]`` bytes used
        (none of a remote frame's: its ``dlc`` is the length requested)."""
        import numpy as np

        channel_id = self._raw_channel()
        t = np.asarray(time_s, dtype=float).reshape(-1)
        if t.size == 0:
            return
        ns = _block_ns(RAW_CAN_TOPIC, t)
        block = _RawBlock(
            channel_id, t,
            np.asarray(arbitration_id, dtype=np.int64).reshape(-1),
            np.asarray(dlc, dtype=np.int64).reshape(-1),
            np.asarray(data, dtype=np.uint8).reshape(t.size, -1),
            np.broadcast_to(np.asarray(is_extended, dtype=bool), t.shape),
            np.broadcast_to(np.asarray(is_remote, dtype=bool), t.shape),
            str(channel), ns, self.encoding == "protobuf")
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
            blocks = [b.take(rows) if rows.size < ns.size else b
                      for b, rows, ns in zip(blocks, early, stamps) if rows.size]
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
        step = max(len(blocks), _MERGE_SLICE - _MERGE_SLICE % len(blocks))  # whole turns of the blocks
        for lo in range(0, order.size, step):
            hi = min(lo + step, order.size)
            w, r = which[lo:hi], rows[lo:hi]
            flat, rec_lens = self._slice_records(blocks, w, r)
            self._add_messages(cids[w], merged_ns[lo:hi], flat, rec_lens)

    @staticmethod
    def _slice_records(blocks, w, r):
        """The records of one merge slice (message i: row ``r[i]`` of ``blocks[w[i]]``), in order."""
        import numpy as np

        present = np.unique(w).tolist()
        if len(present) == 1:
            return blocks[present[0]].records(r)
        k = len(present)
        period = w[:k]
        if (all(blocks[b].fixed for b in present) and w.size % k == 0
                and np.unique(period).size == k and (w.reshape(-1, k) == period).all()):
            # the channels take turns (samples of every topic at the same instants): each
            # block's records are one column band of a (turns, period bytes) array
            sizes = [blocks[b].fixed for b in period.tolist()]
            out = np.empty((w.size // k, sum(sizes)), np.uint8)
            at = 0
            for j, (b, size) in enumerate(zip(period.tolist(), sizes)):
                flat, _ = blocks[b].records(r[j::k])
                out[:, at:at + size] = flat.reshape(-1, size)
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

    def _add_messages(self, cids: "np.ndarray", stamps: "np.ndarray", records: "np.ndarray",
                      rec_lens: "np.ndarray") -> None:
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
            for cid, stamp, a, b in zip(cids.tolist(), stamps.tolist(), starts.tolist(), ends.tolist()):
                w.add_message(cid, stamp, records[a + _HEAD_LEN:b].tobytes(), stamp)
            return
        lo, hi = int(stamps.min()), int(stamps.max())
        stats.message_start_time = lo if stats.message_count == 0 else min(lo, stats.message_start_time)
        stats.message_end_time = max(hi, stats.message_end_time)
        for cid, count in zip(*(x.tolist() for x in np.unique(cids, return_counts=True))):
            stats.channel_message_counts[cid] += count
        stats.message_count += n
        i = 0
        while i < n:
            buf = cb.record_writer._buffer  # a new BytesIO after every finished chunk
            offset = buf.tell()
            # messages go into this chunk while it is at most chunk_size before them
            j = max(i + 1, int(np.searchsorted(starts, chunk_size - offset + starts[i], "right")))
            size = int(ends[j - 1] - starts[i])
            buf.write(records[starts[i]:ends[j - 1]].data)
            seg_cids, seg_stamps, seg_offsets = cids[i:j], stamps[i:j], starts[i:j] - starts[i] + offset
            for cid in np.unique(seg_cids).tolist():
                mine = seg_cids == cid
                index = cb.message_indices.get(cid)
                if index is None:
                    index = cb.message_indices[cid] = index_type(channel_id=cid, records=[])
                if isinstance(index, index_type):
                    index.records.append((seg_stamps[mine], seg_offsets[mine]))
                else:  # pragma: no cover - an index the library started (add_message)
                    index.records.extend(zip(seg_stamps[mine].tolist(), seg_offsets[mine].tolist()))
            seg_lo, seg_hi = int(seg_stamps.min()), int(seg_stamps.max())
            cb.message_start_time = seg_lo if cb.num_messages == 0 else min(seg_lo, cb.message_start_time)
            cb.message_end_time = max(seg_hi, cb.message_end_time)
            cb.num_messages += j - i
            if offset + size > chunk_size:
                self._finish_chunk(finalize)
            i = j

    def _finish_chunk(self, finalize) -> None:
        """``Writer.__finalize_chunk`` (``finalize``) with one reused zstd compressor at level 1:
        the library compresses each chunk with a new level-3 context, half the writer's time
        for a file 1 % smaller. The same records: chunk, its message indexes, its chunk index."""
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
        if self._zstd is None:
            import zstandard

            self._zstd = zstandard.ZstdCompressor(level=1)
        stats.chunk_count += 1
        data = cb.end()
        packed = self._zstd.compress(data)
        chunk = Chunk(compression="zstd", data=packed, message_start_time=cb.message_start_time,
                      message_end_time=cb.message_end_time,
                      uncompressed_crc=zlib.crc32(data) if crcs else 0, uncompressed_size=len(data))
        flush()
        start = stream.tell()
        chunk.write(rb)
        index = ChunkIndex(message_start_time=chunk.message_start_time,
                           message_end_time=chunk.message_end_time, chunk_start_offset=start,
                           chunk_length=rb.count, message_index_offsets={}, message_index_length=0,
                           compression="zstd", compressed_size=len(packed),
                           uncompressed_size=len(data))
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
        self._writer.add_metadata(str(name), {str(k): v if isinstance(v, str) else str(v)
                                              for k, v in data.items()})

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
        """Write the summary and footer; with ``atomic=True`` rename ``<path>.partial`` to ``path``."""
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



# ======================================================================================
# Reader
# ======================================================================================

@dataclass
class McapLog:
    """What :func:`read_mcap` recovered from one file.

    ``topics``: channel topic -> DataFrame with ``time_s`` [s, as recorded] and one column per
    signal; ``metadata``: record name -> dict; ``raw_can``: DataFrame of ``/can/raw`` frames
    (columns ``time_s``, ``arbitration_id``, ``dlc``, ``data`` (bytes), ``is_extended``,
    ``is_error``, ``is_remote``, ``channel``) or None; ``warnings``: one line per problem (what was lost).
    """

    topics: dict[str, "pd.DataFrame"]
    metadata: dict[str, dict[str, str]]
    raw_can: "pd.DataFrame | None"
    warnings: list[str] = field(default_factory=list)
    profile: str = ""
    message_count: int = 0
    complete: bool = True  #: True when the footer was reached (file not cut short)
    raw_can_count: int = 0  #: frames on ``/can/raw`` (decoded into ``raw_can`` or not)
    raw_can_start_time_s: float | None = None  #: first ``/can/raw`` log_time [s]


_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_REC = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_MSG_RECORD_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, then _MSG_HEAD
_HEAD_LEN = _MSG_RECORD_HEAD.size  # opcode + record length + message header = 31 bytes
_MSG_RECORD_DTYPE = [("op", "u1"), ("length", "<u8"), ("channel_id", "<u2"), ("sequence", "<u4"),
                     ("log_time", "<u8"), ("publish_time", "<u8")]  # packed: _MSG_RECORD_HEAD


class _Buf:
    """Bounds-checked little-endian reader over one bytes object (a record body)."""

    __slots__ = ("b", "i")

    def __init__(self, b: bytes | memoryview, i: int = 0):
        self.b, self.i = b, i

    def take(self, n: int) -> memoryview:
        if n < 0 or self.i + n > len(self.b):
            raise _Short()
        v = memoryview(self.b)[self.i:self.i + n]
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

    __slots__ = ("topic", "encoding", "schema_id", "pieces", "count", "times", "keep", "skipped",
                 "skipped_first_ns", "plan")

    def __init__(self, topic: str, encoding: str, schema_id: int, keep: bool = True,
                 plan: "pb.Plan | None" = None):
        self.topic, self.encoding, self.schema_id = topic, encoding, schema_id
        self.plan = plan
        self.pieces: list[Any] = []  #: NDJSON fragments, joined with b"\n" at the end (JSON)
        self.count = 0  #: messages in ``pieces``
        self.times: list[Any] = []  #: log_time [ns] arrays/lists, in the order of ``pieces``
        self.keep = keep  #: False: count the messages, keep nothing (raw CAN not wanted)
        self.skipped = 0
        self.skipped_first_ns: int | None = None

    def add(self, payloads: list[bytes], log_times: list[int]) -> None:
        if self.plan is not None:
            self.pieces.append(list(payloads))
            self.count += len(payloads)
            self.times.append(log_times)
            return
        # JSON allows newlines only as whitespace (raw newlines in strings are invalid), so
        # replacing them by spaces keeps each payload on its one NDJSON line.
        self.pieces.append(b"\n".join(p.replace(b"\n", b" ") if b"\n" in p else p for p in payloads))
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


def _decompress(compression: str, data: memoryview, size: int, contexts: dict) -> bytes:
    """One chunk's records; ``contexts`` keeps the zstd decompressor of one read (not shared
    between threads) for its next chunks."""
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        ctx = contexts.get("zstd")
        if ctx is None:
            import zstandard

            ctx = contexts["zstd"] = zstandard.ZstdDecompressor()
        return ctx.decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def read_mcap(path: str | os.PathLike, *, include_raw_can: bool = True) -> McapLog:
    """Read a pals (or any JSON- or protobuf-encoded) MCAP file sequentially into DataFrames.

    The file is framed record by record from the start (the summary is never needed), so a file
    cut short keeps every complete chunk; a corrupt chunk (bad CRC, undecodable) is skipped when
    the record framing around it is intact. Every loss is one line in ``warnings``.

    Raises :class:`LogFormatError` when the file is not MCAP, or when nothing usable remains.
    Channels with other message encodings than JSON and protobuf are skipped with a warning.
    ``include_raw_can=False`` counts the ``/can/raw`` frames (``McapLog.raw_can_count``,
    ``raw_can_start_time_s``) without decoding them (``raw_can`` is None): what the report
    needs from a converted CAN log, at a fraction of the time and memory.
    """
    path = os.fspath(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise LogFormatError(f"{path}: no such file") from None
    if not stat.S_ISREG(mode):
        # a directory fails open() with a traceback, a FIFO blocks it forever (bench/fuzz)
        kind = "a directory" if stat.S_ISDIR(mode) else "not a regular file (FIFO, socket or device)"
        raise LogFormatError(f"{path}: {kind}, not an MCAP file")
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        # A memory map reads the file through the page cache instead of a private copy.
        buf: Any = f.read() if size < 4096 else mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        return _read_buffer(path, buf, include_raw_can)
    finally:
        if isinstance(buf, mmap.mmap):
            try:
                buf.close()
            except BufferError:  # a view still exported: the map goes with the garbage collector
                pass


def _read_buffer(path: str, buf: Any, include_raw_can: bool) -> McapLog:
    if len(buf) < len(_MAGIC) or buf[:len(_MAGIC)] != _MAGIC:
        raise LogFormatError(f"{path}: not an MCAP file (bad magic)")

    schemas: dict[int, tuple[str, str, bytes]] = {}  # id -> name, encoding, data
    channels: dict[int, _Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    warnings: list[str] = []
    profile = ""
    complete = False
    last_time_ns: int | None = None
    n_messages = 0
    pos = len(_MAGIC)
    size = len(buf)
    view = memoryview(buf)
    contexts: dict[str, Any] = {}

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
            channels[cid] = _Channel(topic, enc, sid, keep=include_raw_can or topic != RAW_CAN_TOPIC,
                                     plan=plan)

    def on_message(body: memoryview) -> None:
        nonlocal n_messages, last_time_ns
        if len(body) < _MSG_HEAD.size:
            raise _Short()
        cid, _seq, log_time, _pub = _MSG_HEAD.unpack_from(body)
        ch = channels.get(cid)
        if ch is None:
            return
        if not ch.keep:
            ch.skip_many([log_time])
            return
        ch.add([bytes(body[_MSG_HEAD.size:])], [log_time])
        n_messages += 1
        last_time_ns = log_time if last_time_ns is None else max(last_time_ns, log_time)

    def lost_at(where: int, what: str) -> str:
        tail = ("no complete message before it" if last_time_ns is None
                else f"last complete message at t={last_time_ns * 1e-9:.6f} s")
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
            warnings.append(lost_at(pos, f"truncated inside a record (opcode 0x{op:02x}, "
                                         f"{length} bytes declared, {size - start} present)"))
            break
        body = view[start:start + length]
        next_pos = start + length
        try:
            if op == _OP_CHUNK:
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
                        raw, channels, on_schema, on_channel, n_messages, last_time_ns,
                        _indexed_offsets(view, next_pos, size))
                except _Short:
                    warnings.append(lost_at(pos, "corrupt chunk skipped (records overrun the chunk)"))
                    pos = next_pos
                    continue
            elif op == _OP_MESSAGE:
                on_message(body)
            elif op == _OP_SCHEMA:
                on_schema(_Buf(body))
            elif op == _OP_CHANNEL:
                on_channel(_Buf(body))
            elif op == _OP_METADATA:
                b = _Buf(body)
                name = b.string()
                metadata[name] = b.string_map()
            elif op == _OP_HEADER:
                b = _Buf(body)
                profile = b.string()
            elif op == _OP_DATA_END:
                pass
            elif op == _OP_FOOTER:
                complete = True
                break
            elif op == 0:
                raise ValueError("invalid opcode 0x00")
            # other opcodes (indexes, statistics, attachments, summary) are not needed
        except (_Short, UnicodeDecodeError, ValueError, struct.error) as exc:
            what = "corrupt record" if not isinstance(exc, _Short) else "record shorter than its fields"
            warnings.append(lost_at(pos, f"{what} (opcode 0x{op:02x}); reading stopped"))
            break
        pos = next_pos

    if not complete and n_messages == 0 and not metadata:
        raise LogFormatError(warnings[-1] if warnings else f"{path}: empty MCAP file")
    return _build_log(path, channels, schemas, metadata, warnings, profile, n_messages, complete)


def _indexed_offsets(view: memoryview, pos: int, size: int) -> "np.ndarray | None":
    """The message offsets [bytes into the chunk's records] the message index records at
    ``pos`` (right after their chunk) give, sorted; None when there are none (a file cut short,
    a writer without them) or they are malformed. Only a hint: the framing checks them."""
    import numpy as np

    parts = []
    while pos + 9 <= size and view[pos] == _OP_MESSAGE_INDEX:
        _op, length = _REC.unpack_from(view, pos)
        body = pos + 9
        if length < 6 or body + length > size:
            return None
        (pairs,) = _U32.unpack_from(view, body + 2)
        if pairs % 16 or 6 + pairs > length:
            return None
        parts.append(np.frombuffer(bytes(view[body + 6:body + 6 + pairs]), "<u8")[1::2])
        pos = body + length
    if not parts:
        return None
    return np.sort(np.concatenate(parts).astype(np.int64))  # sorted as signed: bounds checked at the ends


def _read_chunk(raw: bytes, channels: dict[int, _Channel], on_schema, on_channel,
                n_messages: int, last_time_ns: int | None,
                offsets: "np.ndarray | None" = None) -> tuple[int, int | None]:
    """Dispatch the records of one decompressed chunk.

    The chunk is framed completely before any message is kept, so a chunk whose records overrun
    it (``_Short``) contributes nothing. Chunks of JSON-object messages only (what pals writes)
    take the vectorized path; anything else the per-record loop.
    """
    # the schemas and channels a chunk starts with (the first chunk, a new channel) are
    # dispatched first: the vectorized path takes the messages after them
    n, start, view = len(raw), 0, memoryview(raw)
    while start + 9 <= n and raw[start] in (_OP_SCHEMA, _OP_CHANNEL):
        op, length = _REC.unpack_from(raw, start)
        if start + 9 + length > n:
            raise _Short()
        (on_channel if op == _OP_CHANNEL else on_schema)(_Buf(view[start + 9:start + 9 + length]))
        start += 9 + length
    fast = _vector_chunk(raw, channels, start, offsets)
    if fast is not None:
        count, latest = fast
    else:
        count, latest = _loop_chunk(raw, channels, on_schema, on_channel)
    n_messages += count
    if latest is not None:
        last_time_ns = latest if last_time_ns is None else max(last_time_ns, latest)
    return n_messages, last_time_ns


def _loop_chunk(raw: bytes, channels: dict[int, _Channel], on_schema, on_channel):
    """Per-record framing of one chunk (channels/schemas inside, foreign payloads)."""
    n = len(raw)
    rec = _REC.unpack_from
    head = _MSG_HEAD.unpack_from
    messages: list[tuple[int, int]] = []  # (body start, body end)
    others: list[tuple[int, int, int]] = []
    i = 0
    while i < n:
        if i + 9 > n:
            raise _Short()
        op, length = rec(raw, i)
        start = i + 9
        i = start + length
        if i > n or (op == _OP_MESSAGE and length < _MSG_HEAD.size):
            raise _Short()
        if op == _OP_MESSAGE:
            messages.append((start, i))
        elif op in (_OP_CHANNEL, _OP_SCHEMA):
            others.append((op, start, i))
    view = memoryview(raw)
    for op, start, end in others:
        (on_channel if op == _OP_CHANNEL else on_schema)(_Buf(view[start:end]))
    per: dict[int, tuple[list[bytes], list[int]]] = {}
    latest = None
    count = 0
    for start, end in messages:
        cid, _seq, log_time, _pub = head(raw, start)
        if cid not in channels:
            continue
        payloads, times = per.setdefault(cid, ([], []))
        payloads.append(raw[start + 22:end])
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



def _vector_chunk(raw: bytes, channels: dict[int, _Channel], start: int = 0,
                  offsets: "np.ndarray | None" = None):
    """numpy framing of a chunk whose records from ``start`` on are all messages of known
    channels, with a JSON-object payload or a protobuf one starting with field 1 as a double
    (pals's layouts).

    Candidate record starts are bytes 0x05 with a record length below 4 GiB, a known channel
    id, and, 31 bytes on, ``{"`` or the tag 0x09. The candidates are accepted only if they chain
    exactly from ``start`` to the chunk's end (each start + 9 + its length is the next start),
    which is then the chunk's one true framing; otherwise None and the caller frames record by
    record. The chunk's message indexes (``offsets``), when there, are the candidates tried
    first: no scan of the chunk. Each JSON channel's payloads become one NDJSON fragment, one payload a line; a
    protobuf channel's fixed-size records one (messages, bytes) matrix.
    """
    import numpy as np
    from numpy.lib.stride_tricks import as_strided

    n = len(raw)
    if n < start + _HEAD_LEN + 2:
        return None
    arr = np.frombuffer(raw, dtype=np.uint8)
    known = np.zeros(1 << 16, bool)
    known[list(channels)] = True

    def chained(cand):
        """(cand, lengths, ends) if the candidates frame the chunk from ``start`` exactly."""
        if cand.size == 0 or cand[0] != start or cand[-1] > n - _HEAD_LEN - 2:
            return None
        lengths = arr[cand + 1].astype(np.int64)  # the high 4 bytes are 0 (checked before)
        for byte in (1, 2, 3):
            lengths |= arr[cand + 1 + byte].astype(np.int64) << (8 * byte)
        ends = cand + 9 + lengths
        if ends[-1] != n or np.any(ends[:-1] != cand[1:]) or np.any(lengths < _MSG_HEAD.size + 2):
            return None
        return cand, lengths, ends

    def plausible(cand):
        """Message opcode, a length below 4 GiB, a known channel."""
        return ((arr[cand] == _OP_MESSAGE) & ((arr[cand + 5] | arr[cand + 6] | arr[cand + 7] | arr[cand + 8]) == 0)
                & known[arr[cand + 9].astype(np.int64) | (arr[cand + 10].astype(np.int64) << 8)])

    framed = None
    if offsets is not None and offsets.size and offsets[0] == start and offsets[-1] <= n - _HEAD_LEN - 2:
        if plausible(offsets).all():
            framed = chained(offsets)
    if framed is None:
        cand = np.flatnonzero(arr[start: n - _HEAD_LEN - 1] == _OP_MESSAGE) + start
        first, second = arr[cand + _HEAD_LEN], arr[cand + _HEAD_LEN + 1]
        cand = cand[((first == 0x7B) & (second == 0x22)) | (first == 0x09)]  # '{"' or field 1, double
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
        groups = [(cid, perm[i0:i0 + k]) for cid, i0, k in zip(ucids.tolist(), firsts.tolist(), counts.tolist())]
    count, latest = 0, None
    for cid, mine in groups:
        ch = channels[cid]
        k = mine.size
        pos = cand[mine]
        size = ch.plan.fixed_size if ch.plan is not None else None
        if size is not None and ch.keep and (lengths[mine] == _MSG_HEAD.size + size).all():
            # fixed-size records: equally spaced ones (channels taking turns) are one strided
            # view, the others gathered byte by byte
            width = _HEAD_LEN + size
            step = int(pos[1] - pos[0]) if k > 1 else width
            if step >= width and (k == 1 or (np.diff(pos) == step).all()):
                recs = as_strided(arr[pos[0]:], shape=(k, width), strides=(step, 1)).copy()
            else:
                recs = arr[pos[:, None] + np.arange(width)]
            times = np.ascontiguousarray(recs[:, 15:23]).view("<u8").reshape(-1).astype(np.int64)
            ch.pieces.append(recs)
            ch.count += k
            ch.times.append(times)
            count += k
        else:
            times = u64_at(pos + 15).astype(np.int64)
            if not ch.keep:
                ch.skip_many(times)
            elif ch.plan is not None:
                ch.add([raw[a:b] for a, b in zip((pos + _HEAD_LEN).tolist(), ends[mine].tolist())], times)
                count += k
            else:
                # every JSON channel's payloads become one NDJSON piece, one payload a line
                # (slicing the bytes in Python is cheaper than a numpy gather of interleaved
                # channels); newlines inside payloads are JSON whitespace
                if text is None:
                    text = raw.replace(b"\n", b" ")
                ch.pieces.append(b"\n".join([text[a:b] for a, b in zip(
                    (pos + _HEAD_LEN).tolist(), ends[mine].tolist())]))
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


def _build_log(path, channels, schemas, metadata, warnings, profile, n_messages,
               complete) -> McapLog:
    import numpy as np
    import pandas as pd

    topics: dict[str, pd.DataFrame] = {}
    raw_can = None
    for ch in channels.values():
        if not ch.count:
            continue
        if ch.encoding == "protobuf" and ch.plan is None:
            warnings.append(f"{path}: channel {ch.topic}: protobuf without a readable schema, skipped")
            continue
        if ch.encoding not in ("json", "protobuf"):
            warnings.append(f"{path}: channel {ch.topic} has encoding {ch.encoding!r}, skipped")
            continue
        log_times = ch.log_times()
        if ch.topic == RAW_CAN_TOPIC:
            if ch.plan is not None:
                payloads = [p for piece in ch.pieces for p in (
                    piece if isinstance(piece, list) else [row[_HEAD_LEN:].tobytes() for row in piece])]
                ch.pieces = []
                cols = pb.raw_can_columns(payloads)
                if cols is not None:
                    raw_can = pd.DataFrame(cols)
                    continue
                records, bad = ch.plan.records(payloads)
                if bad:
                    warnings.append(f"{path}: {bad} undecodable protobuf messages on {ch.topic} skipped")
            else:
                records = _json_records(path, ch, warnings)
            if records:
                raw_can = _raw_can_frame(records, log_times)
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
            cols = {**{k: cols.pop(k) if k in cols else np.full(rows, np.nan)
                       for k in declared if k in cols or k != TIME}, **cols}
        if TIME not in cols:
            if any(len(c) != len(log_times) for c in cols.values()):
                warnings.append(f"{path}: channel {ch.topic} has no time_s field and undecodable "
                                f"messages: skipped")
                continue
            cols = {TIME: log_times * 1e-9, **cols}
        else:
            cols = {TIME: cols.pop(TIME), **cols}
        df = pd.DataFrame(cols, copy=False)  # no consolidation copy of every column
        if len(df) > 1 and not df[TIME].is_monotonic_increasing:
            df = df.sort_values(TIME, kind="stable").reset_index(drop=True)
        topics[ch.topic] = df
    raw_count, raw_first = 0, None
    for ch in channels.values():
        if ch.topic == RAW_CAN_TOPIC:
            raw_count += ch.count + ch.skipped
            t = ch.log_times()
            firsts = [x for x in (int(t.min()) if t.size else None, ch.skipped_first_ns) if x is not None]
            if firsts:
                raw_first = min(firsts) if raw_first is None else min(raw_first, *firsts)
    return McapLog(topics=topics, metadata=metadata, raw_can=raw_can, warnings=warnings,
                   profile=profile, message_count=n_messages, complete=complete,
                   raw_can_count=raw_count,
                   raw_can_start_time_s=None if raw_first is None else raw_first * 1e-9)


def _json_columns_arrow(ndjson: bytes, count: int) -> "dict[str, np.ndarray] | None":
    """Numeric columns of ``count`` JSON-object lines via pyarrow's C++ JSON reader."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.json as pj

    try:
        table = pj.read_json(pa.BufferReader(ndjson),
                             read_options=pj.ReadOptions(block_size=1 << 22))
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


def _raw_can_frame(records: list[dict], log_times) -> "pd.DataFrame":
    import numpy as np
    import pandas as pd

    def col(name, default):
        return [r.get(name, default) for r in records]

    t = np.array(col("time_s", None), dtype=float)
    missing = np.isnan(t)
    if missing.any() and len(log_times) == len(t):
        t[missing] = log_times[missing] * 1e-9
    data = [bytes.fromhex(h) if isinstance(h, str) else h if isinstance(h, bytes) else b""
            for h in col("data", "")]
    return pd.DataFrame({
        "time_s": t,
        "arbitration_id": np.array(col("arbitration_id", 0), dtype=np.int64),
        "dlc": np.array(col("dlc", 0), dtype=np.int64),
        "data": data,
        "is_extended": np.array(col("is_extended", False), dtype=bool),
        "is_error": np.array(col("is_error", False), dtype=bool),
        "is_remote": np.array(col("is_remote", False), dtype=bool),  # older files: data frames
        "channel": col("channel", ""),
    })
