"""Protobuf wire format of the pals MCAP logs: what pals writes and reads.

The encoding is https://protobuf.dev/programming-guides/encoding/; a schema is a
FileDescriptorSet (google/protobuf/descriptor.proto), what Foxglove and the mcap readers expect of
the ``protobuf`` schema encoding. Written here, without the protobuf library (the gateway logger
runs on small boards); the tests check both directions with it. Standard library and numpy only.
"""

from __future__ import annotations

import re
import struct
from typing import TYPE_CHECKING, Any, Sequence

from analysis.schema import TIME, Topic

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np


# -- writing -----------------------------------------------------------------------------------
# Every pals message is a proto3 message written with all its fields, in field-number order, so
# the messages of a channel have one fixed layout (a tag byte before each 8-byte double) and a
# whole block is one numpy array. The schema is a FileDescriptorSet, what Foxglove and the mcap
# readers expect of the "protobuf" schema encoding; non-finite values are written as NaN.

#: FieldDescriptorProto.Type numbers (google/protobuf/descriptor.proto)
DOUBLE, FLOAT, INT64, UINT64, INT32, FIXED64, FIXED32, BOOL = range(1, 9)
STRING, BYTES, UINT32, ENUM, SFIXED32, SFIXED64, SINT32, SINT64 = 9, 12, 13, 14, 15, 16, 17, 18
PACKAGE = "pals"


def varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def field_key(number: int, wire: int) -> bytes:
    """The varint key (tag) of field ``number`` with wire type ``wire``."""
    return varint(number << 3 | wire)


def length_delimited(number: int, data: bytes) -> bytes:
    return field_key(number, 2) + varint(len(data)) + data


def descriptor_set(full_name: str, fields: Sequence[tuple[str, int]]) -> bytes:
    """A FileDescriptorSet of one proto3 message ``full_name`` whose fields are ``(name, type)``,
    numbered from 1 in order."""
    package, _, name = full_name.rpartition(".")
    message = length_delimited(1, name.encode())
    for number, (field_name, field_type) in enumerate(fields, 1):
        message += length_delimited(
            2,
            length_delimited(1, field_name.encode())
            + field_key(3, 0)
            + varint(number)  # number
            + field_key(4, 0)
            + varint(1)  # label: optional
            + field_key(5, 0)
            + varint(field_type),
        )  # type
    file = (
        length_delimited(1, f"{full_name.replace('.', '/')}.proto".encode())
        + length_delimited(2, package.encode())
        + length_delimited(4, message)
        + length_delimited(12, b"proto3")
    )
    return length_delimited(1, file)


def message_name(topic_name: str) -> str:
    """Fully qualified protobuf message name of a topic: ``/rig/body`` -> ``pals.RigBody``."""
    parts = [p for p in re.split(r"[^0-9A-Za-z]+", topic_name) if p]
    return PACKAGE + "." + "".join(p[:1].upper() + p[1:] for p in parts)


#: protobuf type of a signal value by the writer's precision; ``time_s`` is always a double
VALUE_TYPES = {"float64": DOUBLE, "float32": FLOAT}


def topic_schema(
    topic: Topic, signals: Sequence[str], precision: str = "float64"
) -> tuple[str, bytes]:
    """(message name, FileDescriptorSet) of a channel of ``topic`` carrying ``signals``: ``time_s``
    [s] (a double) then one ``double`` (``precision`` float64) or ``float`` (float32) per signal
    (the signal names carry their units)."""
    kind = VALUE_TYPES[precision]
    return (
        message_name(topic.name),
        descriptor_set(message_name(topic.name), [(TIME, DOUBLE), *((n, kind) for n in signals)]),
    )


#: /can/raw in protobuf: (name, type) in field-number order; on the wire the fixed-size fields come
#: first, then channel, then data (any field order is valid protobuf), so only the end varies
RAW_CAN_NAME = "pals.can.RawFrame"
RAW_CAN_FIELDS = (
    ("time_s", DOUBLE),
    ("arbitration_id", FIXED32),
    ("dlc", UINT32),
    ("data", BYTES),
    ("is_extended", BOOL),
    ("is_error", BOOL),
    ("is_remote", BOOL),
    ("channel", STRING),
)
# the 22 bytes before the channel: tag, value for time_s, arbitration_id, dlc, the three flags
RAW_CAN_HEAD = struct.Struct("<BdBIBBBBBBBB")


def encode_raw_can(
    time_s: float,
    arbitration_id: int,
    data: bytes,
    dlc: int,
    is_extended: bool,
    is_error: bool,
    is_remote: bool,
    channel: str,
) -> bytes:
    if not 0 <= dlc < 128 or len(data) >= 128:
        raise ValueError(f"CAN frame dlc {dlc} / {len(data)} data bytes: at most 127")
    return (
        RAW_CAN_HEAD.pack(
            0x09,
            time_s,
            0x15,
            arbitration_id & 0xFFFFFFFF,
            0x18,
            dlc,
            0x28,
            bool(is_extended),
            0x30,
            bool(is_error),
            0x38,
            bool(is_remote),
        )
        + length_delimited(8, channel.encode())
        + length_delimited(4, data)
    )


# -- reading -----------------------------------------------------------------------------------


def _read_varint(buf, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise ValueError("protobuf varint overruns its message")
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def parse(buf) -> list[tuple[int, int, Any]]:
    """The fields of one protobuf message on the wire: (number, wire type, value) in order."""
    out = []
    i, n = 0, len(buf)
    while i < n:
        key, i = _read_varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _read_varint(buf, i)
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
            value, i = bytes(buf[i : i + size]), i + size
        elif wire == 2:
            size, i = _read_varint(buf, i)
            value, i = bytes(buf[i : i + size]), i + size
        else:
            raise ValueError(f"protobuf wire type {wire} is not supported")
        if i > n:
            raise ValueError("protobuf field overruns its message")
        out.append((number, wire, value))
    return out


_FIXED_FORMATS = {
    DOUBLE: "<d",
    FLOAT: "<f",
    FIXED32: "<I",
    SFIXED32: "<i",
    FIXED64: "<Q",
    SFIXED64: "<q",
}
_TEXT = (STRING, BYTES)


def _value(field_type: int, wire: int, value):
    """One wire value as the field's Python value (None when the wire type does not fit)."""
    if field_type in _FIXED_FORMATS:
        fmt = _FIXED_FORMATS[field_type]
        return struct.unpack(fmt, value)[0] if wire == (1 if fmt[1] in "dQq" else 5) else None
    if field_type in _TEXT:
        if wire != 2:
            return None
        return value.decode("utf-8", "replace") if field_type == STRING else value
    if wire != 0:
        return None
    if field_type in (SINT32, SINT64):
        return (value >> 1) ^ -(value & 1)
    if field_type == BOOL:
        return bool(value)
    if field_type in (INT32, INT64, ENUM) and value >= 1 << 63:
        return value - (1 << 64)
    return value


def _default(field_type: int):
    return (
        ""
        if field_type == STRING
        else b""
        if field_type == BYTES
        else (False if field_type == BOOL else 0)
    )


class Plan:
    """How to decode the messages of one protobuf channel, from its schema (a FileDescriptorSet).

    ``fields``: (name, number, type) of the message's singular scalar fields, in declaration
    order. Messages of pals's fixed layout (every field a double or a float, written in number
    order with its tag: ``fixed_size`` bytes) are decoded as one numpy array; any other protobuf
    message field by field. Columns are float64 either way (a float widened exactly).
    """

    def __init__(self, fields: list[tuple[str, int, int]]):
        import numpy as np

        self.fields = fields
        self.fixed_size = None
        if fields and all(t in (DOUBLE, FLOAT) for _n, _num, t in fields):
            order = sorted(fields, key=lambda f: f[1])
            tag_at, tags, offsets, formats, at = [], [], [], [], 0
            for _name, number, t in order:
                size, wire = (8, 1) if t == DOUBLE else (4, 5)
                tag = field_key(number, wire)
                tag_at.extend(range(at, at + len(tag)))
                tags.extend(tag)
                offsets.append(at + len(tag))
                formats.append(f"<f{size}")
                at += len(tag) + size
            self.fixed_size = at
            self.tag_at, self.tags = np.array(tag_at), np.array(tags, np.uint8)
            self.dtype = np.dtype(
                {
                    "names": [f[0] for f in order],
                    "formats": formats,
                    "offsets": offsets,
                    "itemsize": at,
                }
            )

    @classmethod
    def from_schema(cls, name: str, data: bytes) -> "Plan | None":
        """The plan of message ``name`` (fully qualified) of a FileDescriptorSet; None if absent."""
        try:
            for number, _w, file in parse(data):
                if number != 1:
                    continue
                parts = parse(file)
                package = next((v.decode() for k, w, v in parts if k == 2 and w == 2), "")
                for k, w, message in parts:
                    if k != 4 or w != 2:
                        continue
                    desc = parse(message)
                    short = next((v.decode() for kk, ww, v in desc if kk == 1 and ww == 2), "")
                    if (f"{package}.{short}" if package else short) != name.lstrip("."):
                        continue
                    fields = []
                    for kk, ww, field in desc:
                        if kk != 2 or ww != 2:
                            continue
                        f = {fk: fv for fk, _fw, fv in parse(field)}
                        # repeated, group, message
                        if f.get(4, 1) == 3 or f.get(5) in (None, 10, 11):
                            continue
                        fields.append((f.get(1, b"").decode(), int(f.get(3, 0)), int(f[5])))
                    return cls(fields)
        # not a descriptor
        except (ValueError, UnicodeDecodeError, KeyError, AttributeError, TypeError):
            return None
        return None

    def matrix_columns(self, mat) -> "dict[str, np.ndarray] | None":
        """Columns of (n, head + fixed_size) uint8 rows whose last ``fixed_size`` bytes are a
        message (the head: e.g. its MCAP record's), or None unless every message has the layout."""
        import numpy as np

        if self.fixed_size is None or mat.shape[1] < self.fixed_size:
            return None
        head = mat.shape[1] - self.fixed_size  # bytes before each payload (an MCAP record's head)
        if mat.shape[0] and not (mat[:, head + self.tag_at] == self.tags).all():
            return None
        dtype = (
            self.dtype
            if not head
            else np.dtype(
                {
                    "names": self.dtype.names,
                    "formats": [dt for dt, _off in self.dtype.fields.values()],
                    "offsets": [head + off for _dt, off in self.dtype.fields.values()],
                    "itemsize": head + self.fixed_size,
                }
            )
        )
        rec = np.ascontiguousarray(mat).reshape(-1).view(dtype)
        return {name: np.array(rec[name], dtype=float) for name in dtype.names}

    def strided_columns(self, buf, at: int, k: int, step: int) -> "dict[str, np.ndarray] | None":
        """Columns of ``k`` messages of the fixed layout at bytes ``at``, ``at + step``, ... of
        ``buf``, as views of it (no copy; a float field a float32 view); None unless every
        message has the layout."""
        import numpy as np

        if self.fixed_size is None:
            return None
        messages = np.ndarray((k, self.fixed_size), np.uint8, buf, at, (step, 1))
        if not (messages[:, self.tag_at] == self.tags).all():  # every tag byte in place
            return None
        return {
            name: np.ndarray((k,), dt, buf, at + off, (step,))
            for name, (dt, off) in self.dtype.fields.items()
        }

    def records(self, payloads: list[bytes]) -> tuple[list[dict[str, Any]], int]:
        """Field-by-field decode: one dict per decodable message (proto3 defaults for absent
        fields), and the count of undecodable ones."""
        by_number = {num: (name, t) for name, num, t in self.fields}
        defaults = {name: _default(t) for name, _num, t in self.fields}
        out, bad = [], 0
        for p in payloads:
            try:
                rec = dict(defaults)
                for number, wire, value in parse(p):
                    spec = by_number.get(number)
                    if spec is not None:
                        v = _value(spec[1], wire, value)
                        if v is not None:
                            rec[spec[0]] = v
                out.append(rec)
            except (ValueError, struct.error):
                bad += 1
        return out, bad

    def columns(
        self, pieces, path: str, topic: str, warnings: list[str]
    ) -> "dict[str, np.ndarray]":
        """Numeric columns of a channel's pieces (columns from :meth:`strided_columns`, uint8
        matrices of the fixed layout, or lists of payloads), in piece order."""
        import numpy as np

        parts: list[dict[str, np.ndarray]] = []
        bad = 0
        for piece in pieces:
            if isinstance(piece, dict):  # columns already (views of a chunk: strided_columns)
                parts.append(piece)
                continue
            cols = None
            if (
                isinstance(piece, list)
                and self.fixed_size is not None
                and piece
                and all(len(p) == self.fixed_size for p in piece)
            ):
                piece = np.frombuffer(b"".join(piece), np.uint8).reshape(len(piece), -1)
            if not isinstance(piece, list):
                cols = self.matrix_columns(piece)
                if cols is None:
                    piece = [row[piece.shape[1] - self.fixed_size :].tobytes() for row in piece]
            if cols is None:
                records, nbad = self.records(piece)
                bad += nbad
                cols = {}
                for name, _num, t in self.fields:
                    if t in _TEXT:
                        continue
                    cols[name] = np.array([float(r[name]) for r in records], dtype=float)
            parts.append(cols)
        if bad:
            warnings.append(f"{path}: {bad} undecodable protobuf messages on {topic} skipped")
        names = [name for name, _num, t in self.fields if t not in _TEXT]
        if len(parts) == 1:  # one piece (the preallocated columns): no copy
            return {name: np.asarray(parts[0][name], float) for name in names}
        return {
            name: np.concatenate([p[name] for p in parts]).astype(float, copy=False)
            if parts
            else np.zeros(0)
            for name in names
        }


def raw_can_columns(payloads: list[bytes]) -> "dict[str, Any] | None":
    """The ``raw_can`` columns of protobuf frames in the writer's field order (the 22 bytes of
    fixed fields, channel, data: see ``encode_raw_can``), with whole arrays; None when a
    payload is laid out otherwise (another writer: decoded field by field)."""
    import numpy as np

    n = len(payloads)
    if not n:
        return None
    lens = np.fromiter(map(len, payloads), np.int64, n)
    if lens.min() < RAW_CAN_HEAD.size + 4:
        return None
    joined = b"".join(payloads)
    arr = np.frombuffer(joined, np.uint8)
    at = np.cumsum(lens) - lens
    for offset, tag in (
        (0, 0x09),
        (9, 0x15),
        (14, 0x18),
        (16, 0x28),
        (18, 0x30),
        (20, 0x38),
        (22, 0x42),
    ):
        if not (arr[at + offset] == tag).all():
            return None
    if (
        (arr[at + 15] > 0x7F).any()
        or (arr[at + 23] > 0x7F).any()
        or (arr[at[:, None] + np.array([17, 19, 21])] > 1).any()
    ):  # 1-byte varints, bools
        return None
    chan_len = arr[at + 23].astype(np.int64)
    data_at = at + 24 + chan_len
    if (data_at + 2 > at + lens).any() or not (arr[data_at] == 0x22).all():
        return None
    data_len = arr[data_at + 1].astype(np.int64)
    if (data_len > 0x7F).any() or not (26 + chan_len + data_len == lens).all():
        return None

    def field(offset: int, size: int, dtype: str):
        gathered = np.ascontiguousarray(arr[(at + offset)[:, None] + np.arange(size)])
        return gathered.view(dtype).reshape(-1)

    names: dict[bytes, str] = {}
    channel = []
    for a, k in zip((at + 24).tolist(), chan_len.tolist()):
        key = joined[a : a + k]
        name = names.get(key)
        if name is None:
            name = names[key] = key.decode("utf-8", "replace")
        channel.append(name)
    data = [joined[a : a + k] for a, k in zip((data_at + 2).tolist(), data_len.tolist())]
    return {
        "time_s": field(1, 8, "<f8"),
        "arbitration_id": field(10, 4, "<u4").astype(np.int64),
        "dlc": arr[at + 15].astype(np.int64),
        "data": data,
        "is_extended": arr[at + 17].astype(bool),
        "is_error": arr[at + 19].astype(bool),
        "is_remote": arr[at + 21].astype(bool),
        "channel": channel,
    }
