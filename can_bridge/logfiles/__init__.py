"""Every log file format of the rig, one module per job.

* candump ``-L`` text: :mod:`.candump` (reader), :mod:`.candump_writer`, with the numpy passes
  (:mod:`.candump_layout`) and the compiled scanner (:mod:`.candump_kernel`);
* BLF (damaged files too): :mod:`.blf`; ASC/BLF/TRC/MF4 via python-can: :mod:`.python_can_formats`;
* the registry by suffix (:func:`read_frames`, :func:`write_frames`, :data:`FORMATS`):
  :mod:`.registry`; decoding through the DBC with ordering checks (:func:`read_can_log`):
  :mod:`.decoded`;
* MCAP: :mod:`.mcap_format` (layout, schemas), :mod:`.mcap_writer`, :mod:`.mcap_reader`
  (recovering, numpy columns), :mod:`.protobuf_codec`;
* any log into per-topic tables (:func:`load_log`): :mod:`.load`.

This package imports only ``analysis`` (never pydrake, never pandas).
"""

import importlib

#: public name -> the submodule that defines it; loaded on first use (PEP 562), so importing
#: one format (e.g. the MCAP writer) does not load every other
_HOMES = {
    "CAN_SUFFIXES": "registry",
    "ENCODINGS": "mcap_format",
    "FORMATS": "registry",
    "MAGIC": "mcap_format",
    "RAW_CAN_TOPIC": "mcap_format",
    "DecodedCanLog": "decoded",
    "McapLog": "mcap_reader",
    "McapLogWriter": "mcap_writer",
    "ParsedLog": "parsed",
    "detect_format": "load",
    "load_log": "load",
    "load_or_failure": "load",
    "read_can_log": "decoded",
    "read_frames": "registry",
    "read_mcap": "mcap_reader",
    "topic_json_schema": "mcap_format",
    "topic_protobuf_schema": "mcap_format",
    "write_frames": "registry",
}

__all__ = [
    "CAN_SUFFIXES",
    "ENCODINGS",
    "FORMATS",
    "MAGIC",
    "RAW_CAN_TOPIC",
    "DecodedCanLog",
    "McapLog",
    "McapLogWriter",
    "ParsedLog",
    "detect_format",
    "load_log",
    "load_or_failure",
    "read_can_log",
    "read_frames",
    "read_mcap",
    "topic_json_schema",
    "topic_protobuf_schema",
    "write_frames",
]


def __getattr__(name: str):
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{home}"), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
