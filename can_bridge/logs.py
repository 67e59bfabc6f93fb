"""Transitional: the CAN log formats moved to :mod:`can_bridge.logfiles` (one module per job).

This module re-exports the names importers used until they import from there.
"""

from can_bridge.logfiles.candump import (  # noqa: F401
    AUTO_LOADED_BYTES,
    AUTO_MIN_BYTES,
    CHUNK_BYTES,
    ENGINE_ENV,
    ENGINES,
    SCAN_CHUNK_BYTES,
    CandumpParser,
    candump_engine,
    parse_candump_bytes,
    read_candump,
)
from can_bridge.logfiles.candump_writer import (  # noqa: F401
    CANDUMP_SECONDS_DIGITS,
    CandumpWriter,
    candump_line,
    write_candump,
)
from can_bridge.logfiles.decoded import DecodedCanLog, read_can_log  # noqa: F401
from can_bridge.logfiles.parsed import MAX_QUOTED_LINES, ParsedLog  # noqa: F401
from can_bridge.logfiles.python_can_formats import (  # noqa: F401
    dated_asc_writer,
    dated_mf4_writer,
)
from can_bridge.logfiles.registry import FORMATS, read_frames, write_frames  # noqa: F401
