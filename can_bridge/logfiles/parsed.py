"""What a CAN log reader returns: :class:`ParsedLog` (frames and the lines that did not parse)."""

from __future__ import annotations

from dataclasses import dataclass, field

from can_bridge.decode import Frames

#: How many unparsed lines are quoted in ``problems`` (all are counted).
MAX_QUOTED_LINES = 10


@dataclass
class ParsedLog:
    """Frames of a log file and the lines that did not parse."""

    frames: Frames
    unparsed_lines: int = 0
    problems: list[str] = field(default_factory=list)
