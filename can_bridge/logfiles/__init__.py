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

from can_bridge.logfiles.decoded import DecodedCanLog, read_can_log
from can_bridge.logfiles.load import detect_format, load_log, load_or_failure
from can_bridge.logfiles.mcap_format import (
    ENCODINGS,
    MAGIC,
    RAW_CAN_TOPIC,
    topic_json_schema,
    topic_protobuf_schema,
)
from can_bridge.logfiles.mcap_reader import McapLog, read_mcap
from can_bridge.logfiles.mcap_writer import McapLogWriter
from can_bridge.logfiles.parsed import ParsedLog
from can_bridge.logfiles.registry import CAN_SUFFIXES, FORMATS, read_frames, write_frames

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
