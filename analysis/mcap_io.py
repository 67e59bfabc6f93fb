"""MCAP logs of the PALS rig: a writer for ``pals simulate`` / the gateway logger, and a stream reader.

Layout of a pals MCAP file (the standard empty profile ``""``):

* one channel per schema topic (:mod:`analysis.schema`), named like the topic (``/rig/body``),
  JSON message encoding, with a JSON schema Foxglove can plot: an object with ``time_s`` and one
  ``"type": "number"`` property per signal. Every message is one sample of the whole topic (or of
  the subset of signals the channel was registered with).
* raw CAN frames on ``/can/raw`` (fields ``time_s``, ``arbitration_id``, ``dlc``, ``data`` as a hex
  string, ``is_extended``, ``is_error``, ``is_remote``, ``channel``; a remote frame has no data,
  its ``dlc`` is the requested length; a file without ``is_remote`` reads as data frames).
* metadata records (``name`` -> str:str dict), e.g. scheme, road, parameters, package version.
* ``log_time`` = ``publish_time`` = ``round(time_s * 1e9)`` integer nanoseconds; messages are in
  log-time order across channels (the writer merges what it is given between flushes).

A non-finite value (NaN, +-inf: a signal missing from that sample) is left out of its message:
JSON has no NaN, and a ``null`` is not a number to a JSON-schema consumer. Plots skip the sample;
the reader gives NaN for it, and for a schema property no message carries. Files of older pals
versions (``"type": ["number", "null"]``, ``null`` values, profile ``"pals"``) read the same.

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

from analysis.errors import LogFormatError
from analysis.schema import TIME, Topic

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np
    import pandas as pd

log = logging.getLogger(__name__)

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


# -- what the writer holds until it merges: one kind per way of writing -------------------------

class _SampleBlock:
    """``write_block`` samples, kept as the caller's arrays and encoded at the merge."""

    __slots__ = ("channel_id", "names", "t", "v", "ns", "_templates")

    def __init__(self, channel_id: int, names: tuple[str, ...], t, v, ns):
        self.channel_id, self.names, self.t, self.v, self.ns = channel_id, names, t, v, ns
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
        return _SampleBlock(self.channel_id, self.names, self.t[rows], self.v[rows], self.ns[rows])

    def encode(self, rows) -> list[bytes]:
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

    __slots__ = ("channel_id", "t", "ids", "lens", "payload", "ext", "rtr", "chan", "ns")

    def __init__(self, channel_id, t, ids, lens, payload, ext, rtr, chan, ns):
        self.channel_id, self.t, self.ids, self.lens, self.payload = channel_id, t, ids, lens, payload
        self.ext, self.rtr, self.chan, self.ns = ext, rtr, chan, ns

    def take(self, rows) -> "_RawBlock":
        return _RawBlock(self.channel_id, self.t[rows], self.ids[rows], self.lens[rows],
                         self.payload[rows], self.ext[rows], self.rtr[rows], self.chan, self.ns[rows])

    def encode(self, rows) -> list[bytes]:
        out = []
        chan = self.chan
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
        kept.payloads = self.encode(rows)
        return kept

    def encode(self, rows) -> list[bytes]:
        p = self.payloads
        return [p[i] for i in rows.tolist()]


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
    ):
        from mcap.writer import CompressionType, Writer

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
        self._add_single(channel_id, ns, _sample_json(names, time_s, row))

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
        self._add_pending(_SampleBlock(channel_id, names, t, v, ns), t.size)

    # -- raw CAN -----------------------------------------------------------------------------
    def _raw_channel(self) -> int:
        if self._raw_can_id is None:
            schema_id = self._writer.register_schema(
                name=_RAW_CAN_SCHEMA["title"], encoding="jsonschema",
                data=json.dumps(_RAW_CAN_SCHEMA).encode())
            self._raw_can_id = self._writer.register_channel(
                topic=RAW_CAN_TOPIC, message_encoding="json", schema_id=schema_id)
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
        msg = (f'{{"time_s":{float(time_s)!r},"arbitration_id":{int(arbitration_id)},'
               f'"dlc":{length},"data":"{payload.hex()}",'
               f'"is_extended":{"true" if is_extended else "false"},'
               f'"is_error":{"true" if is_error else "false"},'
               f'"is_remote":{"true" if is_remote else "false"},"channel":{json.dumps(str(channel))}}}')
        self._add_single(channel_id, ns, msg.encode())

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
            json.dumps(str(channel)), ns)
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
        for lo in range(0, order.size, _MERGE_SLICE):
            hi = min(lo + _MERGE_SLICE, order.size)
            w, r = which[lo:hi], rows[lo:hi]
            present = np.unique(w).tolist()
            if len(present) == 1:
                payloads = blocks[present[0]].encode(r)
            else:
                out = np.empty(hi - lo, dtype=object)
                for k in present:
                    sel = np.flatnonzero(w == k)
                    out[sel] = blocks[k].encode(r[sel])
                payloads = out.tolist()
            self._add_messages(cids[w], merged_ns[lo:hi], payloads)

    def _add_messages(self, cids: "np.ndarray", stamps: "np.ndarray", payloads: list[bytes]) -> None:
        """Append messages (log_time = publish_time = ``stamps[i]`` [ns], channel ``cids[i]``) in order.

        ``mcap.writer.Writer.add_message`` costs ~10 us per message in Python, which would
        dominate ``pals simulate`` (6 topics x 1 kHz). This does the same bookkeeping with whole
        arrays: the same message records (headers packed by numpy), message indexes, chunk
        boundaries (a chunk is finished once it exceeds ``chunk_size``, as the Writer does) and
        statistics. It uses the Writer's private state (mcap 1.x); if that is not there, it falls
        back to ``add_message``. ``tests/test_mcap_io.py`` reads the result back with the mcap
        library's indexed reader.
        """
        import numpy as np

        if not payloads:
            return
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
            for cid, stamp, data in zip(cids.tolist(), stamps.tolist(), payloads):
                w.add_message(cid, stamp, data, stamp)
            return
        n = len(payloads)
        lo, hi = int(stamps.min()), int(stamps.max())
        stats.message_start_time = lo if stats.message_count == 0 else min(lo, stats.message_start_time)
        stats.message_end_time = max(hi, stats.message_end_time)
        for cid, count in zip(*(x.tolist() for x in np.unique(cids, return_counts=True))):
            stats.channel_message_counts[cid] += count
        stats.message_count += n
        lens = np.fromiter(map(len, payloads), np.int64, n)
        ends = np.cumsum(lens + _HEAD_LEN)
        starts = ends - (lens + _HEAD_LEN)  # record offsets from the first one [bytes]
        i = 0
        while i < n:
            buf = cb.record_writer._buffer  # a new BytesIO after every finished chunk
            offset = buf.tell()
            # messages go into this chunk while it is at most chunk_size before them
            j = max(i + 1, int(np.searchsorted(starts, chunk_size - offset + starts[i], "right")))
            local = starts[i:j] - starts[i]
            size = int(ends[j - 1] - starts[i])
            heads = np.zeros(j - i, _MSG_RECORD_DTYPE)
            heads["op"] = _OP_MESSAGE
            heads["length"] = lens[i:j] + _MSG_HEAD.size
            heads["channel_id"] = cids[i:j]
            heads["log_time"] = stamps[i:j]
            heads["publish_time"] = stamps[i:j]
            record = np.empty(size, np.uint8)
            at_head = (local[:, None] + np.arange(_HEAD_LEN)).reshape(-1)
            is_payload = np.ones(size, bool)
            is_payload[at_head] = False
            record[at_head] = heads.view(np.uint8)
            record[is_payload] = np.frombuffer(b"".join(payloads[i:j]), np.uint8)
            buf.write(record.data)
            seg_cids, seg_stamps, seg_offsets = cids[i:j], stamps[i:j], local + offset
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
                finalize()
            i = j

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
    """Messages of one channel as NDJSON fragments (one payload per line) plus their log times."""

    __slots__ = ("topic", "encoding", "schema_id", "pieces", "count", "times", "keep", "skipped",
                 "skipped_first_ns")

    def __init__(self, topic: str, encoding: str, schema_id: int, keep: bool = True):
        self.topic, self.encoding, self.schema_id = topic, encoding, schema_id
        self.pieces: list[bytes] = []  #: NDJSON fragments, joined with b"\n" at the end
        self.count = 0  #: messages in ``pieces``
        self.times: list[Any] = []  #: log_time [ns] arrays/lists, in the order of ``pieces``
        self.keep = keep  #: False: count the messages, keep nothing (raw CAN not wanted)
        self.skipped = 0
        self.skipped_first_ns: int | None = None

    def add(self, payloads: list[bytes], log_times: list[int]) -> None:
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


def _decompress(compression: str, data: memoryview, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def read_mcap(path: str | os.PathLike, *, include_raw_can: bool = True) -> McapLog:
    """Read a pals (or any JSON-encoded) MCAP file sequentially into DataFrames.

    The file is framed record by record from the start (the summary is never needed), so a file
    cut short keeps every complete chunk; a corrupt chunk (bad CRC, undecodable) is skipped when
    the record framing around it is intact. Every loss is one line in ``warnings``.

    Raises :class:`LogFormatError` when the file is not MCAP, or when nothing usable remains.
    Channels with other message encodings than JSON are skipped with a warning.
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
            channels[cid] = _Channel(topic, enc, sid, keep=include_raw_can or topic != RAW_CAN_TOPIC)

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
                    raw = _decompress(compression, data, usize)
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
                        raw, channels, on_schema, on_channel, n_messages, last_time_ns)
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


def _read_chunk(raw: bytes, channels: dict[int, _Channel], on_schema, on_channel,
                n_messages: int, last_time_ns: int | None) -> tuple[int, int | None]:
    """Dispatch the records of one decompressed chunk.

    The chunk is framed completely before any message is kept, so a chunk whose records overrun
    it (``_Short``) contributes nothing. Chunks of JSON-object messages only (what pals writes)
    take the vectorized path; anything else the per-record loop.
    """
    fast = _vector_chunk(raw, channels)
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



def _vector_chunk(raw: bytes, channels: dict[int, _Channel]):
    """numpy framing of a chunk whose records are all messages with a JSON-object payload.

    Candidate record starts are bytes 0x05 followed, 31 bytes on, by ``{"``. The candidates are
    accepted only if they chain exactly from byte 0 to the chunk's end (each start + 9 + its
    length is the next start), which is then the chunk's one true framing; otherwise None and
    the caller frames record by record. Each channel's payloads become one NDJSON fragment, one
    payload a line.
    """
    import numpy as np

    n = len(raw)
    if n < _HEAD_LEN + 2:
        return None
    arr = np.frombuffer(raw, dtype=np.uint8)
    cand = np.flatnonzero(arr[: n - _HEAD_LEN - 1] == _OP_MESSAGE)
    cand = cand[(arr[cand + _HEAD_LEN] == 0x7B) & (arr[cand + _HEAD_LEN + 1] == 0x22)]  # '{"'
    if cand.size == 0 or cand[0] != 0:
        return None

    def u64_at(offsets):
        idx = offsets[:, None] + np.arange(8)
        return np.ascontiguousarray(arr[idx]).view("<u8").reshape(-1)

    lengths = u64_at(cand + 1)
    if np.any(lengths > n):
        return None
    ends = cand + 9 + lengths.astype(np.int64)
    if ends[-1] != n or np.any(ends[:-1] != cand[1:]) or np.any(lengths < _MSG_HEAD.size + 2):
        return None
    cids = arr[cand + 9].astype(np.int64) | (arr[cand + 10].astype(np.int64) << 8)
    log_times = u64_at(cand + 15).astype(np.int64)
    # Every channel's payloads become one NDJSON piece, one payload a line (slicing the bytes
    # in Python is cheaper than a numpy gather of interleaved channels).
    text = raw.replace(b"\n", b" ")  # newlines inside payloads are JSON whitespace
    pstarts, pends = (cand + _HEAD_LEN).tolist(), ends.tolist()
    perm = np.argsort(cids, kind="stable")
    ucids, firsts, counts = np.unique(cids[perm], return_index=True, return_counts=True)
    count = 0
    for cid, i0, k in zip(ucids.tolist(), firsts.tolist(), counts.tolist()):
        ch = channels.get(cid)
        if ch is None:
            continue
        mine = perm[i0:i0 + k]
        if not ch.keep:
            ch.skip_many(log_times[mine])
            continue
        ch.pieces.append(b"\n".join([text[pstarts[i]:pends[i]] for i in mine.tolist()]))
        ch.count += k
        ch.times.append(log_times[mine])
        count += k
    return count, int(log_times.max())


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
        if ch.encoding != "json":
            warnings.append(f"{path}: channel {ch.topic} has encoding {ch.encoding!r}, skipped")
            continue
        log_times = ch.log_times()
        if ch.topic == RAW_CAN_TOPIC:
            records = _json_records(path, ch, warnings)
            if records:
                raw_can = _raw_can_frame(records, log_times)
            continue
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
    data = [bytes.fromhex(h) if isinstance(h, str) else b"" for h in col("data", "")]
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
