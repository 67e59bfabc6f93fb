"""Foxglove opens every MCAP file pals writes: schemas its parser accepts, messages in log-time
order, and layouts whose every path is a field of the files they are for.

The files are real: a ``pals simulate`` run, ``pals convert`` of a rig candump log, and the
gateway logger's MCAP fed with the frames of that log (one flush per frame, as a slow bus makes
it). They are read with the ``mcap`` library's own reader, not with ours.
"""

from __future__ import annotations

import base64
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
            raise UnsupportedSchema(f'Expected "type": "object" for schema {type_name}, '
                                    f"got {json.dumps(schema.get('type'))}")
        props = schema.get("properties")
        if not isinstance(props, dict):  # Object.entries(undefined) throws a TypeError
            raise UnsupportedSchema(f"schema {type_name} has no properties object")
        for name, fs in props.items():
            where = ".".join([*key_path, name])
            if isinstance(fs.get("oneOf"), list):
                if all(isinstance(alt.get("const"), (int, float)) and not isinstance(alt.get("const"), bool)
                       for alt in fs["oneOf"]):
                    fields += [(alt.get("title"), "uint32", False, False) for alt in fs["oneOf"]]
                    fields.append((name, "uint32", False, False))
                    continue
                raise UnsupportedSchema(f"Unsupported type for {where}: oneOf alternatives must "
                                        f"have number values")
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
                    raise UnsupportedSchema(f"Unsupported contentEncoding {json.dumps(enc)} in {where}")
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
                            f"for array item {where}")
                    fields.append((name, "string", True, False))
                elif item_kind in ("number", "integer"):
                    fields.append((name, "float64", True, False))
                elif item_kind == "object":
                    nested = f"{type_name}.{name}"
                    add_fields(item, nested, [*key_path, name])
                    fields.append((name, nested, True, True))
                else:
                    raise UnsupportedSchema(f"Unsupported type {json.dumps(item_kind)} for array "
                                            f"item {where}")
            else:  # "null", a list of types, missing: all rejected
                raise UnsupportedSchema(f"Unsupported type {json.dumps(kind, separators=(',', ':'))} "
                                        f"for {where}")
        datatypes[type_name] = fields

    add_fields(root, root_type_name, [])
    return datatypes


def parse_json_channel(message_encoding: str, schema_name: str, schema_encoding: str,
                       schema_data: bytes) -> dict[str, list[tuple]]:
    """parseChannel for a JSON channel: jsonschema (or no) schema, a JSON object, then the parser."""
    assert message_encoding == "json"
    if schema_encoding != "jsonschema":
        raise UnsupportedSchema(f"Message encoding json with schema encoding '{schema_encoding}' "
                                f"is not supported (expected jsonschema or no schema)")
    schema = json.loads(schema_data.decode()) if schema_data else None
    if schema is None:
        return {}
    if not isinstance(schema, dict):
        raise UnsupportedSchema(f"Invalid schema, expected JSON object, got {type(schema).__name__}")
    return parse_json_schema(schema, schema_name)


def check_value(datatypes: dict, type_name: str, value: dict, where: str) -> None:
    """Every field of a message is one its schema declares, with a value of that type (a plot
    takes numbers; a null or a string there plots nothing)."""
    fields = {f[0]: f for f in datatypes[type_name]}
    assert isinstance(value, dict), where
    for key, x in value.items():
        assert key in fields, f"{where}: field {key} not in the schema"
        _name, kind, is_array, is_complex = fields[key]
        items = x if is_array and kind != "uint8" else [x]
        if is_array:
            assert isinstance(x, (list, str)), f"{where}.{key}"
        for item in items:
            if is_complex:
                check_value(datatypes, kind, item, f"{where}.{key}")
            elif kind == "float64":
                assert isinstance(item, (int, float)) and not isinstance(item, bool) \
                    and math.isfinite(item), f"{where}.{key} = {item!r}"
            elif kind == "bool":
                assert isinstance(item, bool), f"{where}.{key} = {item!r}"
            elif kind == "uint8":
                base64.b64decode(item, validate=True)
            else:
                assert isinstance(item, str), f"{where}.{key} = {item!r}"


def test_the_port_rejects_and_accepts_what_the_typescript_tests_say():
    # cases of parseJsonSchema.test.ts, same commit
    for bad, msg in [({}, 'Expected "type": "object"'), ({"type": 3}, 'Expected "type": "object"'),
                     ({"type": "string"}, 'Expected "type": "object"'),
                     ({"type": "object", "properties": {"x": {"type": "null"}}},
                      'Unsupported type "null" for x'),
                     ({"type": "object", "properties": {"x": {"type": "string", "contentEncoding": "X"}}},
                      'Unsupported contentEncoding "X"'),
                     ({"type": "object", "properties": {"x": {"type": "array", "items": {
                         "type": "string", "contentEncoding": "base64"}}}},
                      'Unsupported contentEncoding "base64" for array item')]:
        with pytest.raises(UnsupportedSchema, match=msg):
            parse_json_schema(bad, "X")
    ok = {"type": "object", "properties": {
        "str": {"type": "string"}, "bin": {"type": "string", "contentEncoding": "base64"},
        "num": {"type": "number"}, "int": {"type": "integer"}, "bool": {"type": "boolean"},
        "nums": {"type": "array", "items": {"type": "number"}},
        "bar": {"type": "object", "properties": {"str": {"type": "string"}}}}}
    assert parse_json_schema(ok, "Foo") == {
        "Foo.bar": [("str", "string", False, False)],
        "Foo": [("str", "string", False, False), ("bin", "uint8", True, False),
                ("num", "float64", False, False), ("int", "float64", False, False),
                ("bool", "bool", False, False), ("nums", "float64", True, False),
                ("bar", "Foo.bar", False, True)]}
    # the schema pals wrote before: Foxglove's "Unsupported type" error
    with pytest.raises(UnsupportedSchema, match=r'Unsupported type \["number","null"\] for x'):
        parse_json_schema({"type": "object", "properties": {"x": {"type": ["number", "null"]}}}, "X")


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
    out = {"simulate": d / "sim.mcap", "convert": d / "conv.mcap", "logger": d / "bus.mcap"}
    result = CliRunner().invoke(cli, ["simulate", "--scheme", "torque", "--road", "bump",
                                      "--duration", "0.4", "--out", str(out["simulate"])])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(cli, ["convert", str(RIG_LOG), str(out["convert"])])
    assert result.exit_code == 0, result.output
    # flush_interval_s=0: every frame flushes, the open cycle's frames are held back
    lg = GatewayLogger([out["logger"]], flush_interval_s=0.0)
    for msg in _frames(RIG_LOG):
        lg.on_message(msg)
    lg.close()
    return out


def _read(path: Path):
    """(channels by topic with their parsed schema, messages in file order) via the mcap library."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        header_profile = reader.get_header().profile
        summary = reader.get_summary()
        messages = [(channel.topic, m.log_time, m.data)
                    for _s, channel, m in reader.iter_messages(log_time_order=False)]
    channels = {}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        channels[channel.topic] = (schema.name, parse_json_channel(
            channel.message_encoding, schema.name, schema.encoding, schema.data))
    return header_profile, channels, messages


@pytest.mark.parametrize("kind", ["simulate", "convert", "logger"])
def test_every_channel_parses_and_every_message_fits_its_schema(files, kind):
    _profile, channels, messages = _read(files[kind])
    assert len(channels) >= 7
    for topic, (name, datatypes) in channels.items():
        assert datatypes, topic  # a schema with fields, not an empty one
    seen = set()
    for topic, _t, data in messages:
        name, datatypes = channels[topic]
        check_value(datatypes, name, json.loads(data), topic)
        seen.add(topic)
    assert seen == set(channels)


@pytest.mark.parametrize("kind", ["simulate", "convert", "logger"])
def test_messages_are_in_log_time_order_with_the_standard_profile(files, kind):
    profile, _channels, messages = _read(files[kind])
    assert profile == ""
    stamps = np.array([t for _topic, t, _d in messages])
    topics = [topic for topic, _t, _d in messages]
    assert stamps.size > 200 and np.all(np.diff(stamps) >= 0)
    # interleaved, not a channel at a time: a channel's messages are not one run
    runs = 1 + sum(a != b for a, b in zip(topics, topics[1:]))
    assert runs > 10 * len(set(topics))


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


@pytest.mark.parametrize("layout_file, kinds", [(SIM_LAYOUT, ["simulate"]),
                                                (BUS_LAYOUT, ["convert", "logger"])])
def test_every_layout_path_is_a_plotted_field_of_its_files(files, layout_file, kinds):
    paths, raw_topics = _layout_paths(json.loads(layout_file.read_text()))
    assert len(paths) >= 10 and raw_topics
    for kind in kinds:
        _profile, channels, messages = _read(files[kind])
        finite: dict[str, set[str]] = {}
        for topic, _t, data in messages:
            finite.setdefault(topic, set()).update(
                k for k, x in json.loads(data).items() if isinstance(x, (int, float)))
        for path in paths:
            topic, _, fieldname = path.rpartition(".")
            assert topic in channels, f"{layout_file.name}: {path}: no channel {topic} in {kind}"
            name, datatypes = channels[topic]
            assert (fieldname, "float64", False, False) in datatypes[name], f"{path} in {kind}"
            assert fieldname in finite[topic], f"{path}: no message of {kind} has a value"
        for topic in raw_topics:
            assert topic in finite, f"{layout_file.name}: raw messages of {topic}: none in {kind}"


def test_the_bus_layout_shows_the_raw_frames_and_the_simulate_layout_the_power():
    sim, _ = _layout_paths(json.loads(SIM_LAYOUT.read_text()))
    bus, bus_raw = _layout_paths(json.loads(BUS_LAYOUT.read_text()))
    assert "/actuator/drive.pmsm_power_W" in sim and "/rig/wheel.tyre_force_N" in sim
    assert "/can/raw" in bus_raw
    for needed in ("sprung_acceleration_m_s2", "suspension_deflection_m", "hss_speed_rad_s", "iq_A",
                   "electromagnetic_torque_Nm"):
        assert any(p.endswith("." + needed) for p in sim) and any(p.endswith("." + needed) for p in bus)
