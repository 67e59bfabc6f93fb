"""Foxglove opens every MCAP file pals writes: schemas its parser accepts, messages in log-time
order, and layouts whose every path is a field of the files they are for.

The files are real: a ``pals simulate`` run, ``pals convert`` of a rig candump log, and the
gateway logger's MCAP fed with the frames of that log (one flush per frame, as a slow bus makes
it), each in both message encodings (protobuf, the default, and ``--encoding json``), and the
simulate run with ``--precision float32`` (also with ``--index none``). They are read with the
``mcap`` library's own reader, not with ours, and protobuf messages decoded with the protobuf
library; which of Foxglove's readers opens each file follows its own choice (ported below).
"""

from __future__ import annotations

import base64
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

REPO = Path(__file__).resolve().parent.parent
RIG_LOG = REPO / "tests" / "files" / "rig_small.log"
SIM_LAYOUT = REPO / "docs" / "foxglove-layout.json"
BUS_LAYOUT = REPO / "docs" / "foxglove-layout-bus.json"


# -- a port of Foxglove's JSON-schema parser ------------------------------------------------
# parseJsonSchema and the "json" branch of parseChannel, from the foxglove/mcap repository,
# typescript/support/src/parseJsonSchema.ts and parseChannel.ts at commit
# 11c2385f1576f1f27faf9f935913da660e8f13b2 (the last before they moved into Foxglove's own
# mcap-support package, which Foxglove uses to open JSON channels). Same checks, same order,
# same messages; a field becomes (name, type, is_array, is_complex).


class UnsupportedSchema(ValueError):
    pass


def parse_json_schema(root: dict, root_type_name: str) -> dict[str, list[tuple]]:
    """datatypes: type name -> field definitions; raises what parseJsonSchema throws."""
    datatypes: dict[str, list[tuple]] = {}

    def add_fields(schema: dict, type_name: str, key_path: list[str]) -> None:
        fields: list[tuple] = []
        if schema.get("type") != "object":
            raise UnsupportedSchema(
                f'Expected "type": "object" for schema {type_name}, '
                f"got {json.dumps(schema.get('type'))}"
            )
        props = schema.get("properties")
        if not isinstance(props, dict):  # Object.entries(undefined) throws a TypeError
            raise UnsupportedSchema(f"schema {type_name} has no properties object")
        for name, fs in props.items():
            where = ".".join([*key_path, name])
            if isinstance(fs.get("oneOf"), list):
                if all(
                    isinstance(alt.get("const"), (int, float))
                    and not isinstance(alt.get("const"), bool)
                    for alt in fs["oneOf"]
                ):
                    fields += [(alt.get("title"), "uint32", False, False) for alt in fs["oneOf"]]
                    fields.append((name, "uint32", False, False))
                    continue
                raise UnsupportedSchema(
                    f"Unsupported type for {where}: oneOf alternatives must have number values"
                )
            kind = fs.get("type")
            if kind == "boolean":
                fields.append((name, "bool", False, False))
            elif kind == "string":
                enc = fs.get("contentEncoding")
                if enc is None:
                    fields.append((name, "string", False, False))
                elif enc == "base64":
                    fields.append((name, "uint8", True, False))
                else:
                    raise UnsupportedSchema(
                        f"Unsupported contentEncoding {json.dumps(enc)} in {where}"
                    )
            elif kind in ("number", "integer"):
                fields.append((name, "float64", False, False))
            elif kind == "object":
                nested = f"{type_name}.{name}"
                add_fields(fs, nested, [*key_path, name])
                fields.append((name, nested, False, True))
            elif kind == "array":
                item = fs.get("items")
                item_kind = item.get("type") if isinstance(item, dict) else None
                if item_kind == "boolean":
                    fields.append((name, "bool", True, False))
                elif item_kind == "string":
                    if item.get("contentEncoding") is not None:
                        raise UnsupportedSchema(
                            f"Unsupported contentEncoding {json.dumps(item['contentEncoding'])} "
                            f"for array item {where}"
                        )
                    fields.append((name, "string", True, False))
                elif item_kind in ("number", "integer"):
                    fields.append((name, "float64", True, False))
                elif item_kind == "object":
                    nested = f"{type_name}.{name}"
                    add_fields(item, nested, [*key_path, name])
                    fields.append((name, nested, True, True))
                else:
                    raise UnsupportedSchema(
                        f"Unsupported type {json.dumps(item_kind)} for array item {where}"
                    )
            else:  # "null", a list of types, missing: all rejected
                shown = "undefined" if kind is None else json.dumps(kind, separators=(",", ":"))
                raise UnsupportedSchema(f"Unsupported type {shown} for {where}")
        datatypes[type_name] = fields

    add_fields(root, root_type_name, [])
    return datatypes


def parse_json_channel(
    message_encoding: str, schema_name: str, schema_encoding: str, schema_data: bytes
) -> dict[str, list[tuple]]:
    """parseChannel for a JSON channel: jsonschema (or no) schema, a JSON object, then the
    parser."""
    assert message_encoding == "json"
    if schema_encoding != "jsonschema":
        raise UnsupportedSchema(
            f"Message encoding json with schema encoding '{schema_encoding}' "
            f"is not supported (expected jsonschema or no schema)"
        )
    schema = json.loads(schema_data.decode()) if schema_data else None
    if schema is None:
        return {}
    if not isinstance(schema, dict):
        raise UnsupportedSchema(
            f"Invalid schema, expected JSON object, got {type(schema).__name__}"
        )
    return parse_json_schema(schema, schema_name)


# -- a port of Foxglove's protobuf channel parser ---------------------------------------------
# parseProtobufSchema and protobufDefinitionsToDatatypes of the foxglove/mcap repository,
# typescript/support/src (commit 3dacc7b82e44db2443f0541ce54ef4da70d70d1a): the schema is a
# FileDescriptorSet, the schema name the fully qualified message type (lookupType throws when it
# is not there), a field becomes (name, type, is_array, is_complex) with the scalar types mapped
# to ROS primitives, bytes to a uint8 array. The messages are decoded with google.protobuf, all
# fields with their defaults (toObject's ``defaults: true``).

_PB_PRIMITIVE = {
    "TYPE_DOUBLE": "float64",
    "TYPE_FLOAT": "float32",
    "TYPE_INT32": "int32",
    "TYPE_SINT32": "int32",
    "TYPE_SFIXED32": "int32",
    "TYPE_UINT32": "uint32",
    "TYPE_FIXED32": "uint32",
    "TYPE_INT64": "int64",
    "TYPE_SINT64": "int64",
    "TYPE_SFIXED64": "int64",
    "TYPE_UINT64": "uint64",
    "TYPE_FIXED64": "uint64",
    "TYPE_BOOL": "bool",
    "TYPE_STRING": "string",
}


def parse_protobuf_channel(schema_name: str, schema_encoding: str, schema_data: bytes):
    """(datatypes, deserialize) of a protobuf channel; raises what parseChannel throws."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from google.protobuf.descriptor import FieldDescriptor

    if schema_encoding != "protobuf":
        raise UnsupportedSchema(
            f"Message encoding protobuf with schema encoding "
            f"'{schema_encoding}' is not supported (expected protobuf)"
        )
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(schema_data).file:
        pool.Add(file)
    try:
        root = pool.FindMessageTypeByName(schema_name)
    except KeyError:
        raise UnsupportedSchema(f"no type {schema_name} in the schema") from None
    names = {v: k for k, v in vars(FieldDescriptor).items() if k.startswith("TYPE_")}
    datatypes: dict[str, list[tuple]] = {}

    def add(desc) -> None:
        fields: list[tuple] = []
        datatypes[desc.full_name] = fields
        for f in desc.fields:
            repeated = f.is_repeated if hasattr(f, "is_repeated") else f.label == f.LABEL_REPEATED
            if f.enum_type is not None:
                fields += [(v.name, "int32", False, False) for v in f.enum_type.values]
                fields.append((f.name, "int32", False, False))
            elif f.message_type is not None:
                fields.append((f.name, f.message_type.full_name, repeated, True))
                if f.message_type.full_name not in datatypes:
                    add(f.message_type)
            elif f.type == FieldDescriptor.TYPE_BYTES:
                assert not repeated, "Repeated bytes are not currently supported"
                fields.append((f.name, "uint8", True, False))
            else:
                fields.append((f.name, _PB_PRIMITIVE[names[f.type]], repeated, False))

    add(root)
    cls = message_factory.GetMessageClass(root)

    def deserialize(data: bytes) -> dict:
        msg = cls.FromString(data)
        return {f.name: getattr(msg, f.name) for f in root.fields}

    return datatypes, deserialize


def check_value(
    datatypes: dict, type_name: str, value: dict, where: str, binary: bool = False
) -> None:
    """Every field of a message is one its schema declares, with a value of that type (a plot
    takes numbers; a null or a string there plots nothing). ``binary``: a protobuf message."""
    fields = {f[0]: f for f in datatypes[type_name]}
    assert isinstance(value, dict), where
    for key, x in value.items():
        assert key in fields, f"{where}: field {key} not in the schema"
        _name, kind, is_array, is_complex = fields[key]
        items = x if is_array and kind != "uint8" else [x]
        if is_array and kind == "uint8" and binary:  # protobuf bytes
            assert isinstance(x, bytes), f"{where}.{key}"
            continue
        if is_array:
            assert isinstance(x, (list, str)), f"{where}.{key}"
        for item in items:
            if is_complex:
                check_value(datatypes, kind, item, f"{where}.{key}", binary)
            elif kind in ("float64", "float32"):  # JSON numbers are finite; NaN plots as a gap
                assert (
                    isinstance(item, (int, float))
                    and not isinstance(item, bool)
                    and (math.isfinite(item) or (binary and math.isnan(item)))
                ), f"{where}.{key} = {item!r}"
            elif kind == "uint32":
                assert isinstance(item, int) and 0 <= item < 1 << 32, f"{where}.{key} = {item!r}"
            elif kind == "bool":
                assert isinstance(item, bool), f"{where}.{key} = {item!r}"
            elif kind == "uint8":
                base64.b64decode(item, validate=True)
            else:
                assert isinstance(item, str), f"{where}.{key} = {item!r}"


def test_the_port_rejects_and_accepts_what_the_typescript_tests_say():
    # cases of parseJsonSchema.test.ts, same commit
    for bad, msg in [
        ({}, 'Expected "type": "object"'),
        ({"type": 3}, 'Expected "type": "object"'),
        ({"type": "string"}, 'Expected "type": "object"'),
        (
            {"type": "object", "properties": {"x": {"type": "null"}}},
            'Unsupported type "null" for x',
        ),
        (
            {"type": "object", "properties": {"x": {"type": "string", "contentEncoding": "X"}}},
            'Unsupported contentEncoding "X"',
        ),
        (
            {
                "type": "object",
                "properties": {
                    "x": {"type": "array", "items": {"type": "string", "contentEncoding": "base64"}}
                },
            },
            'Unsupported contentEncoding "base64" for array item',
        ),
    ]:
        with pytest.raises(UnsupportedSchema, match=msg):
            parse_json_schema(bad, "X")
    ok = {
        "type": "object",
        "properties": {
            "str": {"type": "string"},
            "bin": {"type": "string", "contentEncoding": "base64"},
            "num": {"type": "number"},
            "int": {"type": "integer"},
            "bool": {"type": "boolean"},
            "nums": {"type": "array", "items": {"type": "number"}},
            "bar": {"type": "object", "properties": {"str": {"type": "string"}}},
        },
    }
    assert parse_json_schema(ok, "Foo") == {
        "Foo.bar": [("str", "string", False, False)],
        "Foo": [
            ("str", "string", False, False),
            ("bin", "uint8", True, False),
            ("num", "float64", False, False),
            ("int", "float64", False, False),
            ("bool", "bool", False, False),
            ("nums", "float64", True, False),
            ("bar", "Foo.bar", False, True),
        ],
    }
    # the schema pals wrote before: Foxglove's "Unsupported type" error
    with pytest.raises(UnsupportedSchema, match=r'Unsupported type \["number","null"\] for x'):
        parse_json_schema(
            {"type": "object", "properties": {"x": {"type": ["number", "null"]}}}, "X"
        )


def test_the_protobuf_port_takes_the_pals_schemas_and_rejects_a_wrong_name():
    from analysis.schema import BODY, DRIVE
    from can_bridge.logfiles import RAW_CAN_TOPIC, McapLogWriter, topic_protobuf_schema

    name, data = topic_protobuf_schema(DRIVE, ["iq_A", "hss_speed_rad_s"])
    assert name == "pals.ActuatorDrive"
    datatypes, deserialize = parse_protobuf_channel(name, "protobuf", data)
    assert datatypes == {
        name: [
            ("time_s", "float64", False, False),
            ("iq_A", "float64", False, False),
            ("hss_speed_rad_s", "float64", False, False),
        ]
    }
    # field k (1, 2, 3) of wire type 1 (64-bit): tag 8k + 1, then the little-endian double
    assert deserialize(
        bytes([9])
        + np.float64(0.5).tobytes()
        + bytes([17])
        + np.float64(-2.0).tobytes()
        + bytes([25])
        + np.float64(np.nan).tobytes()
    ) == {"time_s": 0.5, "iq_A": -2.0, "hss_speed_rad_s": pytest.approx(np.nan, nan_ok=True)}
    with pytest.raises(UnsupportedSchema, match="no type pals.RigBody"):
        parse_protobuf_channel("pals.RigBody", "protobuf", data)  # a schema name not in the set
    with pytest.raises(UnsupportedSchema, match="schema encoding 'jsonschema'"):
        parse_protobuf_channel(name, "jsonschema", data)
    assert topic_protobuf_schema(BODY)[0] == "pals.RigBody"
    # /can/raw: the frame's fields with Foxglove's types (bytes: a uint8 array)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "raw.mcap"
        with McapLogWriter(path) as w:
            w.write_raw_can(0.0, 0x181, b"\x01")
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    (channel,) = summary.channels.values()
    schema = summary.schemas[channel.schema_id]
    assert channel.topic == RAW_CAN_TOPIC
    assert (schema.name, schema.encoding) == ("pals.can.RawFrame", "protobuf")
    datatypes, _ = parse_protobuf_channel(schema.name, schema.encoding, schema.data)
    assert datatypes["pals.can.RawFrame"] == [
        ("time_s", "float64", False, False),
        ("arbitration_id", "uint32", False, False),
        ("dlc", "uint32", False, False),
        ("data", "uint8", True, False),
        ("is_extended", "bool", False, False),
        ("is_error", "bool", False, False),
        ("is_remote", "bool", False, False),
        ("channel", "string", False, False),
    ]


# -- the real files ----------------------------------------------------------------------------


def _frames(path: Path):
    import can

    with can.CanutilsLogReader(str(path)) as reader:
        return list(reader)


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    from can_bridge.logger import GatewayLogger
    from pals_cli.main import cli

    d = tmp_path_factory.mktemp("foxglove")
    out = {}

    def simulate(path: Path, *options: str) -> None:  # 0.4 s of the torque scheme on the bump
        args = ["simulate", "--scheme", "torque", "--road", "bump", "--duration", "0.4"]
        result = CliRunner().invoke(cli, [*args, "--out", str(path), *options])
        assert result.exit_code == 0, result.output

    for encoding, tail in (("protobuf", ""), ("json", "-json")):
        out.update(
            {
                f"simulate{tail}": d / f"sim{tail}.mcap",
                f"convert{tail}": d / f"conv{tail}.mcap",
                f"logger{tail}": d / f"bus{tail}.mcap",
            }
        )
        simulate(out[f"simulate{tail}"], "--encoding", encoding)
        result = CliRunner().invoke(
            cli, ["convert", str(RIG_LOG), str(out[f"convert{tail}"]), "--encoding", encoding]
        )
        assert result.exit_code == 0, result.output
        # flush_interval_s=0: every frame flushes, the open cycle's frames are held back
        lg = GatewayLogger([out[f"logger{tail}"]], flush_interval_s=0.0, mcap_encoding=encoding)
        for msg in _frames(RIG_LOG):
            lg.on_message(msg)
        lg.close()
    # float32 values (--precision float32), in both encodings; and without indexes
    for encoding, tail, index in (
        ("protobuf", "", "full"),
        ("json", "-json", "full"),
        ("protobuf", "-unindexed", "none"),
    ):
        out[f"simulate-f32{tail}"] = d / f"sim-f32{tail}.mcap"
        simulate(
            out[f"simulate-f32{tail}"], "--encoding", encoding, "--precision", "float32",
            "--index", index,
        )  # fmt: skip
    # the simulate run's samples again, with small chunks, single writes and blocks interleaved,
    # in two halves with a flush between that holds back what is not yet due
    from mcap_read import read_mcap_tables

    from analysis.schema import TOPICS_BY_NAME
    from can_bridge.logfiles import McapLogWriter

    sim = read_mcap_tables(out["simulate"])
    out["chunky"] = d / "chunky.mcap"
    with McapLogWriter(out["chunky"], chunk_size=2048) as w:
        for name in sim.topics:
            w.add_topic(TOPICS_BY_NAME[name])
        for half in (0, 1):
            for k, (name, df) in enumerate(sim.topics.items()):
                df = df[(df["time_s"] >= 0.2) == bool(half)]
                t, v = df["time_s"].to_numpy(), df.drop(columns="time_s").to_numpy()
                if k % 2:
                    for i in range(0, len(t), 7):
                        w.write(name, t[i], v[i])
                else:
                    w.write_block(name, t, v)
                w.write_raw_can(0.2 * half + 0.01 * k, 0x181, bytes([k]))
            w.flush(before_s=0.15)
    return out


def _read(path: Path):
    """(profile, channels by topic: (schema name, parsed schema, is protobuf), messages in file
    order: (topic, log time, decoded value)) via the mcap library, protobuf via google.protobuf."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        header_profile = reader.get_header().profile
        summary = reader.get_summary()
        raw = [
            (channel.topic, m.log_time, m.data)
            for _s, channel, m in reader.iter_messages(log_time_order=False)
        ]
    channels, decoders = {}, {}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        if channel.message_encoding == "protobuf":
            datatypes, decoders[channel.topic] = parse_protobuf_channel(
                schema.name, schema.encoding, schema.data
            )
        else:
            datatypes = parse_json_channel(
                channel.message_encoding, schema.name, schema.encoding, schema.data
            )
            decoders[channel.topic] = json.loads
        channels[channel.topic] = (schema.name, datatypes, channel.message_encoding == "protobuf")
    messages = [(topic, t, decoders[topic](data)) for topic, t, data in raw]
    return header_profile, channels, messages


KINDS = [
    "simulate",
    "convert",
    "logger",
    "simulate-json",
    "convert-json",
    "logger-json",
    "simulate-f32",
    "simulate-f32-json",
    "simulate-f32-unindexed",
]


@pytest.mark.parametrize("kind", KINDS)
def test_every_channel_parses_and_every_message_fits_its_schema(files, kind):
    _profile, channels, messages = _read(files[kind])
    assert len(channels) >= 7
    for topic, (name, datatypes, binary) in channels.items():
        assert datatypes, topic  # a schema with fields, not an empty one
        assert binary == (not kind.endswith("-json")), topic
    seen = set()
    for topic, _t, value in messages:
        name, datatypes, binary = channels[topic]
        check_value(datatypes, name, value, topic, binary)
        seen.add(topic)
    assert seen == set(channels)


@pytest.mark.parametrize("kind", KINDS)
def test_messages_are_in_log_time_order_with_the_standard_profile(files, kind):
    profile, _channels, messages = _read(files[kind])
    assert profile == ""
    stamps = np.array([t for _topic, t, _d in messages])
    topics = [topic for topic, _t, _d in messages]
    assert stamps.size > 200 and np.all(np.diff(stamps) >= 0)
    # interleaved, not a channel at a time: a channel's messages are not one run
    runs = 1 + sum(a != b for a, b in zip(topics, topics[1:]))
    assert runs > 10 * len(set(topics))


def test_float32_files_carry_the_rounded_values_of_the_same_run(files):
    """What Foxglove decodes of a --precision float32 run (both encodings) is the float32
    nearest to each value of the float64 run, time_s the same double."""
    _p, _c, full = _read(files["simulate"])
    for kind in ("simulate-f32", "simulate-f32-json", "simulate-f32-unindexed"):
        _p, _c, rounded = _read(files[kind])
        assert [(topic, t) for topic, t, _v in rounded] == [(topic, t) for topic, t, _v in full]
        for (topic, _t, a), (_topic, _t2, b) in zip(full, rounded):
            assert b["time_s"] == a["time_s"], topic
            for name, x in a.items():
                if name == "time_s":
                    continue
                want = float(np.float32(x))
                got = b.get(name, math.nan)  # JSON leaves a non-finite value out
                assert got == want or (math.isnan(want) and math.isnan(got)), (
                    f"{kind} {topic}.{name}: {got!r} != {want!r}"
                )


# -- a port of the mcap CLI's doctor ----------------------------------------------------------
# The checks of rust/cli/src/commands/doctor.rs in the foxglove/mcap repository (commit
# 95d0673564eac0b27fd9a8616083fdd47c4c2ec7) that apply to the records pals writes, with the
# message order strict (doctor's --strict-message-order; an error, not a warning); plus the
# message indexes, which doctor leaves to the readers: every message of a chunk indexed, at its
# offset and log time, and a chunk index per chunk; or (``indexed=False``) neither kind of index
# (Foxglove's indexed reader needs both: see foxglove_reader). (The CLI is on no registry.)


def doctor(path: Path, indexed: bool = True) -> list[str]:
    import io

    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk, ChunkIndex, MessageIndex, Schema, Statistics
    from mcap.stream_reader import get_chunk_data_stream

    data = path.read_bytes()
    errors: list[str] = []
    schemas, channels, summary_channels, summary_schemas = set(), {}, set(), set()
    chunks: dict[int, Chunk] = {}
    chunk_indexes: list[ChunkIndex] = []
    statistics: list[Statistics] = []
    count, lo, hi, per_channel = 0, None, None, {}
    last_chunk: tuple[bytes, dict[int, set]] | None = None
    per_chunk: list[tuple[set, set]] = []  # (channels with messages, channels indexed)
    n_message_indexes = 0
    data_end = footer = in_summary = False
    pos = 8
    assert data[:8] == b"\x89MCAP0\r\n"
    while pos < len(data) - 8:
        op, length = data[pos], int.from_bytes(data[pos + 1 : pos + 9], "little")
        body = data[pos + 9 : pos + 9 + length]
        stream = ReadDataStream(io.BytesIO(body))
        if op == 0x03:
            sid = Schema.read(stream).id
            (summary_schemas if in_summary else schemas).add(sid)
        elif op == 0x04:
            ch = Channel.read(stream)
            if in_summary:
                summary_channels.add(ch.id)
            else:
                channels[ch.id] = ch
        elif op == 0x06:
            chunk = Chunk.read(stream)
            chunks[pos] = chunk
            cstream, clen = get_chunk_data_stream(chunk, validate_crc=True)
            raw = cstream.read(clen)
            seen: dict[int, set] = {}
            cmin = cmax = None
            i = 0
            while i < len(raw):
                rop, rlen = raw[i], int.from_bytes(raw[i + 1 : i + 9], "little")
                rbody = raw[i + 9 : i + 9 + rlen]
                if rop == 0x03:
                    schemas.add(Schema.read(ReadDataStream(io.BytesIO(rbody))).id)
                elif rop == 0x04:
                    ch = Channel.read(ReadDataStream(io.BytesIO(rbody)))
                    channels[ch.id] = ch
                    if ch.schema_id and ch.schema_id not in schemas:
                        errors.append(f"Channel ({ch.id}) with unknown Schema ({ch.schema_id})")
                elif rop == 0x05:
                    cid = int.from_bytes(rbody[0:2], "little")
                    log_time = int.from_bytes(rbody[6:14], "little")
                    if cid not in channels:
                        errors.append(f"Message for channel {cid} before a channel record")
                    if hi is not None and log_time < hi:
                        errors.append(
                            f"Message.log_time {log_time} on {channels[cid].topic!r} "
                            f"is less than the latest log time {hi}"
                        )
                    seen.setdefault(cid, set()).add((log_time, i))
                    cmin = log_time if cmin is None else min(cmin, log_time)
                    cmax = log_time if cmax is None else max(cmax, log_time)
                    lo = log_time if lo is None else min(lo, log_time)
                    hi = log_time if hi is None else max(hi, log_time)
                    count += 1
                    per_channel[cid] = per_channel.get(cid, 0) + 1
                else:
                    errors.append(f"Illegal record in chunk: opcode {rop:#x}")
                i += 9 + rlen
            if cmin is not None and (cmin, cmax) != (
                chunk.message_start_time,
                chunk.message_end_time,
            ):
                errors.append(
                    f"Chunk at {pos}: message times {chunk.message_start_time}.."
                    f"{chunk.message_end_time}, messages {cmin}..{cmax}"
                )
            last_chunk = (raw, seen)
            per_chunk.append((set(seen), set()))
        elif op == 0x07:
            index = MessageIndex.read(stream)
            n_message_indexes += 1
            raw, seen = last_chunk
            per_chunk[-1][1].add(index.channel_id)
            entries = set(index.records)
            if entries != seen.get(index.channel_id, set()):
                errors.append(
                    f"MessageIndex of channel {index.channel_id}: {len(entries)} entries "
                    f"for {len(seen.get(index.channel_id, ()))} messages, or not at them"
                )
            stamps = [t for t, _o in index.records]
            if stamps != sorted(stamps):
                errors.append(f"MessageIndex of channel {index.channel_id} not in log-time order")
        elif op == 0x0F:
            data_end, in_summary = True, True
        elif op == 0x08:
            chunk_indexes.append(ChunkIndex.read(stream))
        elif op == 0x0B:
            statistics.append(Statistics.read(stream))
        elif op == 0x02:
            footer = True
        pos += 9 + length
    if not data_end:
        errors.append("File does not contain a DataEnd record")
    if not footer:
        errors.append("File does not contain a Footer record")
    for ci in chunk_indexes:
        chunk = chunks.get(ci.chunk_start_offset)
        if chunk is None:
            errors.append(f"Chunk index points to offset {ci.chunk_start_offset}: no chunk there")
            continue
        if (
            chunk.message_start_time,
            chunk.message_end_time,
            chunk.compression,
            len(chunk.data),
            chunk.uncompressed_size,
        ) != (
            ci.message_start_time,
            ci.message_end_time,
            ci.compression,
            ci.compressed_size,
            ci.uncompressed_size,
        ):
            errors.append(f"Chunk at offset {ci.chunk_start_offset} differs from its chunk index")
    if indexed and len(chunk_indexes) != len(chunks):
        errors.append(f"{len(chunks)} chunks, {len(chunk_indexes)} chunk indexes")
    if indexed:
        for k, (with_messages, with_index) in enumerate(per_chunk):
            if with_messages - with_index:
                errors.append(f"Chunk {k}: channels {with_messages - with_index} not indexed")
    elif n_message_indexes or chunk_indexes:
        errors.append(
            f"unindexed file with {n_message_indexes} message indexes, "
            f"{len(chunk_indexes)} chunk indexes"
        )
    if len(statistics) != 1:
        errors.append(f"{len(statistics)} Statistics records")
    else:
        st = statistics[0]
        if (st.message_count, st.message_start_time, st.message_end_time) != (count, lo, hi):
            errors.append(
                f"Statistics: {st.message_count} messages {st.message_start_time}.."
                f"{st.message_end_time}; found {count} {lo}..{hi}"
            )
        if dict(st.channel_message_counts) != per_channel:
            errors.append(
                f"Statistics.channel_message_counts {dict(st.channel_message_counts)} "
                f"!= {per_channel}"
            )
    for cid in per_channel:
        if cid not in summary_channels:
            errors.append(f"channel ({cid}) not duplicated in summary section")
        elif channels[cid].schema_id and channels[cid].schema_id not in summary_schemas:
            errors.append(f"schema ({channels[cid].schema_id}) not duplicated in summary section")
    return errors


def test_the_doctor_port_finds_what_it_checks(tmp_path):
    """The checker on a file written a channel at a time by the mcap library itself."""
    from mcap.writer import Writer

    path = tmp_path / "unordered.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=256)
        w.start(profile="", library="test")
        sid = w.register_schema("x", "jsonschema", b"{}")
        a, b = w.register_channel("/a", "json", sid), w.register_channel("/b", "json", sid)
        for cid in (a, b):
            for i in range(20):
                w.add_message(cid, i * 1000, b"{}", i * 1000)
        w.finish()
    errors = doctor(path)
    assert errors and all("is less than the latest log time" in e for e in errors)
    assert len(errors) == 19  # /b's messages but its last, against /a's last at 19000


@pytest.mark.parametrize("kind", [*KINDS, "chunky"])
def test_the_mcap_doctor_checks_pass(files, kind):
    assert doctor(files[kind], indexed=not kind.endswith("unindexed")) == []


def test_the_doctor_port_holds_the_indexes_to_all_or_nothing(files, tmp_path):
    from mcap.writer import IndexType, Writer

    errors = doctor(files["simulate-f32-unindexed"])  # checked as an indexed file
    assert errors[0] == "1 chunks, 0 chunk indexes"
    assert errors[1].startswith("Chunk 0: channels {") and len(errors) == 2
    _profile, channels, _messages = _read(files["simulate-f32"])  # one chunk: an index each
    assert doctor(files["simulate-f32"], indexed=False) == [
        f"unindexed file with {len(channels)} message indexes, 1 chunk indexes"
    ]
    path = tmp_path / "chunk-index-only.mcap"
    with open(path, "wb") as f:
        w = Writer(f, index_types=IndexType.ALL & ~IndexType.MESSAGE)
        w.start(profile="", library="test")
        cid = w.register_channel("/a", "json", w.register_schema("x", "jsonschema", b"{}"))
        w.add_message(cid, 1000, b"{}", 1000)
        w.finish()
    assert doctor(path) == ["Chunk 0: channels {1} not indexed"]


# -- a port of Foxglove's choice of MCAP reader ---------------------------------------------
# Foxglove opens an MCAP file with @mcap/core's McapIndexedReader when its summary has chunk
# indexes and channels (tryCreateIndexedReader of McapIterableSource, Foxglove studio 1.x), else
# with McapUnindexedIterableSource, which loads the whole file into memory and refuses files over
# 1 GB ("unindexed files are limited to 1GB"). The indexed reader's ChunkCursor (typescript/core/
# src/ChunkCursor.ts, commit 95d0673564eac0b27fd9a8616083fdd47c4c2ec7) throws for a chunk index
# without message indexes whose times are not 0, and reads of a chunk only the messages its
# message index records list: a chunk's channel without one shows nothing.


class FoxgloveCannotRead(Exception):
    pass


def foxglove_reader(path: Path) -> tuple[str, int]:
    """("indexed" | "unindexed", messages Foxglove reaches): what Foxglove would open ``path``
    with and how many messages it would show; raises what it would throw."""
    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import MessageIndex

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        if summary is None or not summary.chunk_indexes or not summary.channels:
            if path.stat().st_size > 1024**3:
                raise FoxgloveCannotRead("Unable to open unindexed MCAP file")
            f.seek(0)
            return "unindexed", sum(1 for _ in make_reader(f).iter_messages())
        reached = 0
        for ci in summary.chunk_indexes:
            if ci.message_index_length == 0:
                if ci.message_start_time != 0 or ci.message_end_time != 0:
                    raise FoxgloveCannotRead(
                        "Encountered a chunk index without message indexes and non-zero start "
                        "and end times"
                    )
                continue
            if not ci.message_index_offsets:
                continue
            f.seek(min(ci.message_index_offsets.values()))
            region = f.read(ci.message_index_length)
            at = 0
            while at < len(region):  # parseRecord over the region; what is left over throws
                if at + 9 > len(region):
                    raise FoxgloveCannotRead("bytes remaining in message index section")
                op, length = region[at], int.from_bytes(region[at + 1 : at + 9], "little")
                body = region[at + 9 : at + 9 + length]
                if op == 0x07:
                    index = MessageIndex.read(ReadDataStream(io.BytesIO(body)))
                    reached += len(index.records)
                at += 9 + length
    return "indexed", reached


@pytest.mark.parametrize("kind", KINDS)
def test_foxglove_reaches_every_message_by_the_index_or_without_one(files, kind):
    from mcap.reader import make_reader

    with open(files[kind], "rb") as f:
        total = make_reader(f).get_summary().statistics.message_count
    expected = "unindexed" if kind.endswith("unindexed") else "indexed"
    assert foxglove_reader(files[kind]) == (expected, total)


def test_the_foxglove_reader_port_throws_for_chunk_indexes_without_message_indexes(tmp_path):
    from mcap.writer import IndexType, Writer

    for index_types, expected in (
        (IndexType.ALL, ("indexed", 1)),
        (IndexType.ALL & ~IndexType.MESSAGE, None),
        (IndexType.ALL & ~(IndexType.MESSAGE | IndexType.CHUNK), ("unindexed", 1)),
    ):
        path = tmp_path / f"{index_types.value}.mcap"
        with open(path, "wb") as f:
            w = Writer(f, index_types=index_types)
            w.start(profile="", library="test")
            cid = w.register_channel("/a", "json", w.register_schema("x", "jsonschema", b"{}"))
            w.add_message(cid, 1000, b"{}", 1000)
            w.finish()
        if expected is None:
            with pytest.raises(FoxgloveCannotRead, match="without message indexes"):
                foxglove_reader(path)
        else:
            assert foxglove_reader(path) == expected


def _layout_paths(layout: dict) -> tuple[list[str], list[str]]:
    """(message paths "topic.field" of every plot series and x axis, raw-message topics)."""
    panels = layout["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel placed, none dangling
    paths = [p["value"] for cfg in panels.values() for p in cfg.get("paths", [])]
    paths += [cfg["xAxisPath"]["value"] for cfg in panels.values() if "xAxisPath" in cfg]
    topics = [cfg["topicPath"] for cfg in panels.values() if "topicPath" in cfg]
    return paths, topics


@pytest.mark.parametrize(
    "layout_file, kinds",
    [
        (
            SIM_LAYOUT,
            [
                "simulate",
                "simulate-json",
                "simulate-f32",
                "simulate-f32-json",
                "simulate-f32-unindexed",
            ],
        ),
        (BUS_LAYOUT, ["convert", "logger", "convert-json", "logger-json"]),
    ],
)
def test_every_layout_path_is_a_plotted_field_of_its_files(files, layout_file, kinds):
    paths, raw_topics = _layout_paths(json.loads(layout_file.read_text()))
    assert len(paths) >= 10 and raw_topics
    for kind in kinds:
        _profile, channels, messages = _read(files[kind])
        finite: dict[str, set[str]] = {}
        for topic, _t, value in messages:
            finite.setdefault(topic, set()).update(
                k for k, x in value.items() if isinstance(x, (int, float)) and math.isfinite(x)
            )
        for path in paths:
            topic, _, fieldname = path.rpartition(".")
            assert topic in channels, f"{layout_file.name}: {path}: no channel {topic} in {kind}"
            name, datatypes, _binary = channels[topic]
            # a plotted number: a double, or with --precision float32 a protobuf float
            kinds = {(f[0], f[1]) for f in datatypes[name] if not f[2] and not f[3]}
            number = "float32" if kind in ("simulate-f32", "simulate-f32-unindexed") else "float64"
            assert (fieldname, number) in kinds, f"{path} in {kind}"
            assert fieldname in finite[topic], f"{path}: no message of {kind} has a value"
        for topic in raw_topics:
            assert topic in finite, f"{layout_file.name}: raw messages of {topic}: none in {kind}"


def test_the_bus_layout_shows_the_raw_frames_and_the_simulate_layout_the_power():
    sim, _ = _layout_paths(json.loads(SIM_LAYOUT.read_text()))
    bus, bus_raw = _layout_paths(json.loads(BUS_LAYOUT.read_text()))
    assert "/actuator/drive.pmsm_power_W" in sim and "/rig/wheel.tyre_force_N" in sim
    assert "/can/raw" in bus_raw
    for needed in (
        "sprung_acceleration_m_s2",
        "suspension_deflection_m",
        "hss_speed_rad_s",
        "iq_A",
        "electromagnetic_torque_Nm",
    ):
        assert any(p.endswith("." + needed) for p in sim)
        assert any(p.endswith("." + needed) for p in bus)


@pytest.mark.parametrize("args, encoding", [([], "protobuf"), (["--encoding", "json"], "json")])
def test_pals_bridge_log_writes_the_encoding_asked(tmp_path, args, encoding):
    from mcap.reader import make_reader

    from pals_cli.main import cli

    out = tmp_path / "bus.mcap"
    result = CliRunner().invoke(
        cli,
        [
            "bridge",
            "log",
            "--interface",
            "virtual",
            "--channel",
            f"fox-{encoding}",
            "--duration",
            "0.1",
            "--out",
            str(out),
            *args,
        ],
    )
    assert result.exit_code == 0, result.output
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert len(summary.channels) >= 5
    assert {c.message_encoding for c in summary.channels.values()} == {encoding}
    schema_encoding = "protobuf" if encoding == "protobuf" else "jsonschema"
    assert {s.encoding for s in summary.schemas.values()} == {schema_encoding}
