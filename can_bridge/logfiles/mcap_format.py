"""The pals MCAP layout shared by writer and reader: record opcodes, message record heads,
channel schemas (protobuf and JSON) of a schema topic, the raw CAN channel.

One channel per schema topic (``/rig/body``, ...), each message one sample: ``time_s`` [s] and
one number per signal. ``protobuf`` (the default): ``time_s`` field 1 then one double (with
precision float32: float) per signal, every field written, so a channel's records have one
size. ``json``: a non-finite value is left out of its message (float32 values: the doubles they
widen to). Raw CAN frames on ``/can/raw``. ``log_time`` = ``publish_time`` =
``round(time_s * 1e9)`` ns. docs/mcap.md gives the layout in full.
"""

from __future__ import annotations

import struct
from typing import Any, Sequence

from analysis.schema import TIME, Topic
from can_bridge.logfiles import protobuf_codec as pb

#: message encodings the writer offers (both read back the same)
ENCODINGS = ("protobuf", "json")
DEFAULT_ENCODING = "protobuf"
#: precisions of the signal values (``time_s`` stays float64): float32 halves their bytes, lossy
PRECISIONS = ("float64", "float32")
DEFAULT_PRECISION = "float64"
PROFILE = ""  # the standard profile: no extra conventions a reader must know
RAW_CAN_TOPIC = "/can/raw"
MAGIC = b"\x89MCAP0\r\n"

# Record opcodes of the MCAP spec (https://mcap.dev/spec).
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL = 0x01, 0x02, 0x03, 0x04
OP_MESSAGE, OP_CHUNK = 0x05, 0x06
OP_MESSAGE_INDEX, OP_METADATA, OP_DATA_END = 0x07, 0x0C, 0x0F

RAW_CAN_JSON_SCHEMA = {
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
        "is_remote": {
            "type": "boolean",
            "description": "remote transmission request: no data, dlc = length requested",
        },
        "channel": {"type": "string", "description": "bus/interface name"},
    },
}


def topic_json_schema(topic: Topic, signals: Sequence[str] | None = None) -> dict[str, Any]:
    """Foxglove-plottable JSON schema of one topic: ``time_s`` plus one number per signal.

    One type string per property (Foxglove's JSON-schema parser accepts no type lists); a
    signal absent from a message (non-finite sample) is simply not there.
    """
    chosen = select_signals(topic, signals)
    by_name = {s.name: s for s in topic.signals}
    props: dict[str, Any] = {TIME: {"type": "number", "description": "sample time [s]"}}
    for name in chosen:
        sig = by_name[name]
        props[name] = {
            "type": "number",
            "description": f"{sig.description} [{sig.unit}]; absent when not finite",
        }
    return {
        "type": "object",
        "title": "pals" + topic.name.replace("/", "."),
        "description": topic.description,
        "properties": props,
        "required": [TIME],
    }


def topic_protobuf_schema(
    topic: Topic, signals: Sequence[str] | None = None, precision: str = DEFAULT_PRECISION
) -> tuple[str, bytes]:
    """(message name, FileDescriptorSet) of one topic's protobuf channel: ``time_s`` [s] then one
    double (float32 ``precision``: float) per signal (default: all of the topic's), e.g.
    ``pals.RigBody`` for ``/rig/body``."""
    return pb.topic_schema(topic, select_signals(topic, signals), precision)


def select_signals(topic: Topic, signals: Sequence[str] | None) -> tuple[str, ...]:
    if signals is None:
        return topic.signal_names
    unknown = [s for s in signals if s not in topic.signal_names]
    if unknown:
        raise ValueError(f"signals {unknown} are not in topic {topic.name}")
    return tuple(signals)


MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
MSG_RECORD_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, then MSG_HEAD
HEAD_LEN = MSG_RECORD_HEAD.size  # opcode + record length + message header = 31 bytes
MSG_RECORD_DTYPE = [
    ("op", "u1"),
    ("length", "<u8"),
    ("channel_id", "<u2"),
    ("sequence", "<u4"),
    ("log_time", "<u8"),
    ("publish_time", "<u8"),
]  # packed: MSG_RECORD_HEAD
