"""Transitional: the MCAP writer and reader moved to :mod:`can_bridge.logfiles` (the layer of
every log format). This module re-exports them for the importers that have not moved yet;
:func:`read_mcap` gives the DataFrames it gave (:func:`analysis.log_tables.mcap_tables`).
"""

from __future__ import annotations

import os

from can_bridge.logfiles.mcap_format import (  # noqa: F401
    DEFAULT_ENCODING,
    ENCODINGS,
    MAGIC,
    PROFILE,
    RAW_CAN_TOPIC,
    topic_json_schema,
    topic_protobuf_schema,
)
from can_bridge.logfiles.mcap_writer import McapLogWriter  # noqa: F401


def read_mcap(path: str | os.PathLike, *, include_raw_can: bool = True):
    """:func:`can_bridge.logfiles.read_mcap` with DataFrames (an ``McapTables``)."""
    from analysis.log_tables import mcap_tables
    from can_bridge.logfiles.mcap_reader import read_mcap as read_columns

    return mcap_tables(read_columns(path, include_raw_can=include_raw_can))
