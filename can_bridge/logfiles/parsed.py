"""What a CAN log reader returns: :class:`ParsedLog` (frames and the lines that did not parse)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from can_bridge.decode import Frames

#: How many unparsed lines are quoted in ``problems`` (all are counted).
MAX_QUOTED_LINES = 10


@dataclass
class ParsedLog:
    """Frames of a log file and the lines that did not parse.

    ``channels``: each frame's index into ``channel_names`` (uint8), None when the log has one
    channel; ``channel_names``: the channels in order of appearance. ``time_origin_s``: whole
    seconds the frames' timestamps are after (0: the timestamps as in the log).
    """

    frames: Frames
    unparsed_lines: int = 0
    problems: list[str] = field(default_factory=list)
    channels: np.ndarray | None = None
    channel_names: list[str] = field(default_factory=list)
    time_origin_s: float = 0.0
