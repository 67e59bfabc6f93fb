"""A rig CAN log decoded through the DBC, with ordering checks: :func:`read_can_log`.

Before decoding: one channel is chosen (:func:`choose_channel`), frames repeated within
:data:`REPEAT_WINDOW_S` are dropped, and the clock's steps back (:func:`split_clock_steps`)
split the log, each named in ``problems``. Frames out of time order and exact repeats further
apart are kept but named. A candump log read without its frames (``keep_raw=False``) is parsed
and decoded chunk by chunk (:func:`read_candump_streamed`): peak memory ~ the decoded signals,
the same result. docs/mcap.md (the loader) says why each rule is as it is.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from analysis.errors import LogFormatError
from analysis.schema import CAN_MEASURED
from can_bridge.dbc import load_layout
from can_bridge.decode import (
    FLAG_TX,
    DecodeResult,
    DecodeStats,
    Frames,
    decode_frames,
    decode_frames_stats,
    message_order,
)
from can_bridge.logfiles.candump import CHUNK_BYTES, SCAN_CHUNK_BYTES, CandumpParser
from can_bridge.logfiles.parsed import MAX_QUOTED_LINES
from can_bridge.logfiles.registry import check_input, read_frames

log = logging.getLogger(__name__)

#: A frame with the identifier, flags, length and data of one of the REPEAT_LAG frames before
#: it, at most this far in time from it [s], is a repeat (a logger on two sockets, a bridge
#: echo) and dropped: a tenth of the rig's shortest SYNC period (1 kHz), where a cyclic PDO
#: cannot genuinely come twice
REPEAT_WINDOW_S = 1e-4
REPEAT_LAG = 4
#: A frame earlier than the latest before it (in file order) by more than STEP_BACK_PERIODS
#: SYNC periods and STEP_BACK_MIN_S [s] is a step back of the logger's clock (an NTP
#: correction): the frames after it are moved to SPLIT_GAP_S [s] after the latest before it,
#: in file order, so the stretches do not interleave and the log is split by a gap there
STEP_BACK_PERIODS = 4.0
STEP_BACK_MIN_S = 0.01
SPLIT_GAP_S = 1.0
_MAX_STEPS = 100  # more steps back than this: the rest is left as it is (sorted downstream)
_STEP_WINDOW = 16  # frames each side of a drop whose medians must differ by a step
#: A channel carries the rig when its frames of the rig's measured TPDOs are at least this
#: share of the busiest channel's
RIG_CHANNEL_SHARE = 0.1
_NOT_TX = np.uint8(0xFF ^ FLAG_TX)  # flags of an 11-bit data frame, sent or received


@dataclass
class DecodedCanLog:
    """A CAN log decoded through the DBC.

    ``messages``: message name -> {"time_s": absolute timestamps [s] as in the log, signal:
    values in the DBC's SI units}. ``counts``: "total" frames read, of which "decoded",
    "unknown_id" (identifier not in the DBC), "bad_length" (wrong data length for the
    identifier), "non_data" (remote/error frames); and "unparsed_lines" (text lines or file
    records that are no frame at all, not part of "total"). ``problems``: one human-readable
    line per problem; "repeated" and "other_channels" (frames dropped before decoding, in
    "total") when there are any. ``start_time_s``: first frame's timestamp [s]. ``raw``: the
    frames decoded, after the choice of channel, the repeats dropped and the clock steps moved
    (None when read with ``keep_raw=False``). ``spans``: see the field. ``time_origin_s``: whole
    seconds every time [s] of ``messages``, ``start_time_s``, ``raw`` and ``spans`` is after
    (0.0 unless read with ``exact_times``). ``channel``: the channel read.
    """

    messages: dict[str, dict[str, np.ndarray]]
    counts: dict[str, int]
    problems: list[str]
    start_time_s: float
    raw: Frames | None
    #: message name -> (frames decoded, latest timestamp [s], the message's signal names in
    #: the DBC), for every decoded message, also those left out of ``messages`` when only
    #: some ``signals`` were asked for (the log's end is computed as if all were decoded)
    spans: dict[str, tuple[int, float, tuple[str, ...]]] = field(default_factory=dict)
    time_origin_s: float = 0.0
    channel: str | None = None


def read_can_log(
    path: str | Path,
    *,
    dbc=None,
    keep_raw: bool = True,
    signals: Iterable[str] | None = None,
    channel: str | None = None,
    exact_times: bool = False,
) -> DecodedCanLog:
    """Read and decode a rig CAN log (``.log``, ``.asc``, ``.blf``, ``.trc``, ``.mf4``).

    ``dbc``: a cantools Database or DBC path (default: the project's ``pals_rig.dbc``).
    ``keep_raw=False``: the frames are not needed (``raw`` is None); a candump log is then
    parsed and decoded chunk by chunk into per-message arrays, so the frames of the whole log
    are never held at once (peak memory ~ the decoded signals; same result, see
    :func:`read_candump_streamed`). ``signals``: decode only these signal names; a message
    with none of them is left out of ``messages`` (its frames are in ``spans``); None: all.
    ``messages`` are in the DBC's order (:func:`can_bridge.decode.message_order`) either way.
    ``channel``: read only this channel of a log of several (see :func:`choose_channel`).
    ``exact_times``: times after the whole second of the first frame (``time_origin_s``), a
    candump log's exact to its last digit (epoch seconds in float64 step by 2.4e-7 s).
    Raises LogFormatError for a missing file, a directory, an unknown suffix, a log without
    frames or without a single frame of the DBC, a channel not in the log, or the rig on
    several channels and none chosen.
    """
    path = Path(path)
    # the default layout comes without importing cantools (pals_rig_layout.json)
    db = dbc if hasattr(dbc, "messages") else load_layout(dbc)
    wanted = None if signals is None else set(signals)
    if not keep_raw and check_input(path) == ".log":
        streamed = read_candump_streamed(path, db, wanted, channel=channel, exact_times=exact_times)
        if streamed is not None:
            return streamed
    parsed = read_frames(path, exact_times=exact_times)
    return decode_parsed(path, parsed, db, keep_raw=keep_raw, signals=wanted, channel=channel)


def decode_parsed(
    path: str | Path,
    parsed,
    db,
    *,
    keep_raw: bool = True,
    signals: Iterable[str] | None = None,
    channel: str | None = None,
) -> DecodedCanLog:
    """:func:`read_can_log` of frames already read (``parsed``: a :class:`ParsedLog` of
    :func:`read_frames`; ``db``: a cantools Database or the layout :func:`load_layout` gives).

    ``parsed`` is left as it was (the channel choice, the repeats and the clock steps make new
    arrays), so a caller can also write its frames as read (``pals convert``'s ``/can/raw``).
    """
    path = Path(path)
    wanted = None if signals is None else set(signals)
    frames = parsed.frames
    _require_frames(path, len(frames), parsed.unparsed_lines, parsed.problems)
    origin = parsed.time_origin_s
    clean_problems: list[str] = []
    frames, chosen, n_other = choose_channel(path, parsed, db, channel, clean_problems)
    repeat = repeat_mask(frames)
    n_repeated = int(np.count_nonzero(repeat))
    if n_repeated:
        frames = frames.take(~repeat)
        clean_problems.append(_repeat_problem(path, n_repeated))
    frames, steps = split_clock_steps(frames)
    if steps:
        clean_problems.append(_step_problem(path, steps, origin))
    if wanted is None:
        result = decode_frames(frames, db)
    else:
        msgs, stats = decode_frames_stats(frames, db, wanted)
        result = DecodeResult(msgs, dict(stats.counts), stats.problems(db))
    _require_rig_frames(path, len(frames), result.counts["decoded"])
    counts = _with_dropped(dict(result.counts), n_repeated, n_other)
    counts["unparsed_lines"] = parsed.unparsed_lines
    problems = _parse_problems(parsed.unparsed_lines, parsed.problems)
    for p in clean_problems:
        log.info(p)
    problems += clean_problems
    problems += result.problems
    problems += _order_problems(path, frames)
    dbm = {m.name: m for m in db.messages}
    spans = {
        name: (
            int(sigs["time_s"].size),
            float(np.max(sigs["time_s"])),
            tuple(sg.name for sg in dbm[name].signals) if name in dbm else tuple(sigs),
        )
        for name, sigs in result.messages.items()
        if sigs["time_s"].size
    }
    messages = result.messages
    if wanted is not None:  # as the streamed read: a message without a wanted signal is counted
        messages = {name: sigs for name, sigs in messages.items() if len(sigs) > 1}
    return DecodedCanLog(
        messages,
        counts,
        problems,
        float(frames.timestamp[0]),
        frames if keep_raw else None,
        spans,
        origin,
        chosen,
    )


def _with_dropped(counts: dict[str, int], n_repeated: int, n_other: int) -> dict[str, int]:
    """The decode counts with the frames dropped before decoding (in "total")."""
    if n_repeated:
        counts["repeated"] = n_repeated
    if n_other:
        counts["other_channels"] = n_other
    counts["total"] = counts.get("total", 0) + n_repeated + n_other
    return counts


def rig_frame_ids(db) -> np.ndarray:
    """Identifiers of the DBC's messages that carry a measured rig signal (the TPDOs)."""
    ids = [m.frame_id for m in db.messages if any(s.name in CAN_MEASURED for s in m.signals)]
    return np.array(sorted(ids), np.uint32)


def require_channel(path: Path, names: list[str], channel: str) -> None:
    """LogFormatError (one line, naming the log's channels) when ``channel`` is not in
    ``names``."""
    if channel not in names:
        raise LogFormatError(
            f"{path}: no channel {channel!r} in the log (its channels: "
            f"{', '.join(sorted(names)) or 'none'})"
        )


def choose_channel(
    path: Path, parsed, db, channel: str | None, problems: list[str]
) -> tuple[Frames, str | None, int]:
    """The frames of one channel of ``parsed`` (a :class:`ParsedLog`): (frames, the channel's
    name, frames of other channels left out).

    ``channel`` given: that one (LogFormatError when the log has no such channel). Else, a log
    of one channel: all of it; of several: the one channel carrying the rig's measured TPDOs
    (:data:`RIG_CHANNEL_SHARE`), with a line in ``problems`` naming the channels left out;
    LogFormatError naming them when several carry it; all merged when none does.
    """
    names = parsed.channel_names
    codes = parsed.channels
    frames = parsed.frames
    if channel is not None:
        require_channel(path, names, channel)
        if codes is None:
            return frames, channel, 0
        keep = codes == names.index(channel)
        return frames.take(keep), channel, int(len(frames) - np.count_nonzero(keep))
    if codes is None:
        return frames, (names[0] if names else None), 0
    per_channel = np.bincount(codes, minlength=len(names))
    rig = np.isin(frames.arbitration_id, rig_frame_ids(db)) & ((frames.flags & _NOT_TX) == 0)
    rig_per_channel = np.bincount(codes[rig], minlength=len(names))
    top = int(rig_per_channel.max())
    if top == 0:
        return frames, None, 0
    carrying = [k for k in range(len(names)) if rig_per_channel[k] >= RIG_CHANNEL_SHARE * top]
    if len(carrying) > 1:
        listed = ", ".join(
            f"{names[k]} ({int(rig_per_channel[k])} frames)"
            for k in sorted(carrying, key=names.__getitem__)
        )
        raise LogFormatError(
            f"{path}: the rig's TPDOs are on {len(carrying)} channels: {listed}; choose one "
            f"(--channel NAME)"
        )
    (k,) = carrying
    keep = codes == k
    others = ", ".join(
        f"{names[j]} ({int(per_channel[j])} frames)"
        for j in sorted(range(len(names)), key=names.__getitem__)
        if j != k
    )
    problems.append(f"{path}: channel {names[k]} read (the rig's TPDOs); ignored: {others}")
    return frames.take(keep), names[k], int(len(frames) - np.count_nonzero(keep))


def repeat_mask(frames: Frames, carry: Frames | None = None) -> np.ndarray:
    """Which frames repeat one of the :data:`REPEAT_LAG` frames before them (same identifier,
    flags, length and data, within :data:`REPEAT_WINDOW_S`); ``carry``: the frames before
    ``frames`` (the last REPEAT_LAG of the previous chunk of a stream)."""
    rep = _repeats_within(frames)
    if carry is not None and len(carry) and len(frames):
        # a frame repeating one of ``carry`` is among the first REPEAT_LAG (no copy of the chunk)
        m = min(REPEAT_LAG, len(frames))
        head = Frames.concatenate([carry, frames.take(slice(0, m))])
        rep[:m] |= _repeats_within(head)[len(carry) :]
    return rep


def _repeats_within(frames: Frames) -> np.ndarray:
    n = len(frames)
    rep = np.zeros(n, bool)
    if n < 2:
        return rep
    t, ids = frames.timestamp, frames.arbitration_id
    words = frames.data.view("<u8").reshape(-1)
    for j in range(1, min(REPEAT_LAG, n - 1) + 1):
        k = np.flatnonzero(ids[j:] == ids[:-j])
        if not k.size:
            continue
        kj = k + j
        same = (
            (words[kj] == words[k])
            & (frames.dlc[kj] == frames.dlc[k])
            & (frames.flags[kj] == frames.flags[k])
            & (np.abs(t[kj] - t[k]) <= REPEAT_WINDOW_S)
        )
        rep[kj[same]] = True
    return rep


def _repeat_problem(path: Path, n: int) -> str:
    return (
        f"{path}: {n} frames repeat an earlier frame (same identifier and data within "
        f"{REPEAT_WINDOW_S * 1e3:g} ms: logged twice): dropped"
    )


def _cycle_period(frames: Frames) -> float:
    """The median interval [s] of the log's most frequent identifier (its SYNC, on the rig's
    bus), over its first 10 000 frames in file order; nan without one."""
    ids = frames.arbitration_id[:200_000]
    std = (frames.flags[: ids.size] & _NOT_TX) == 0  # 11-bit data frames
    if np.count_nonzero(std) < 2:
        return float("nan")
    top = np.bincount(ids[std].astype(np.intp)).argmax()
    t = frames.timestamp[: ids.size][std & (ids == top)][:10_000]
    d = np.diff(t)
    d = d[d > 0]
    return float(np.median(d)) if d.size else float("nan")


def split_clock_steps(frames: Frames) -> tuple[Frames, list[tuple[int, float, float, float]]]:
    """Frames whose clock steps back (file order) by more than :data:`STEP_BACK_PERIODS`
    cycle periods and :data:`STEP_BACK_MIN_S`: each later stretch moved to start
    :data:`SPLIT_GAP_S` after the latest frame before it. A step is a drop from one frame to
    the next that the median of the :data:`_STEP_WINDOW` frames after it keeps against the
    median of those before (a frame or two out of place is no step). Returns (frames, steps:
    (frame index, step back [s], time before, time after [s] as logged)); the frames
    unchanged without one."""
    t = frames.timestamp
    if t.size < 2:
        return frames, []
    drops = np.flatnonzero(np.diff(t) < -STEP_BACK_MIN_S) + 1
    if not drops.size:
        return frames, []
    period = _cycle_period(frames)
    limit = max(STEP_BACK_PERIODS * period if np.isfinite(period) else 0.0, STEP_BACK_MIN_S)
    steps: list[tuple[int, float, float, float]] = []
    w = _STEP_WINDOW
    for k in drops.tolist():
        if t[k - 1] - t[k] <= limit:
            continue
        before = float(np.median(t[max(k - w, 0) : k]))
        after = float(np.median(t[k : k + w]))
        if before - after > limit:
            steps.append((k, float(t[k - 1] - t[k]), float(t[k - 1]), float(t[k])))
            if len(steps) == _MAX_STEPS:
                break
    if not steps:
        return frames, []
    new_t = t.copy()
    bounds = [k for k, *_ in steps] + [t.size]
    for a, b in zip(bounds[:-1], bounds[1:]):
        latest = float(new_t[:a].max())
        new_t[a:b] += latest + SPLIT_GAP_S - float(t[a:b].min())
    out = Frames(
        new_t, frames.arbitration_id, frames.dlc, frames.data, frames.flags, frames.channel
    )
    return out, steps


def _step_problem(path: Path, steps, origin_s: float) -> str:
    k, back, before, after = steps[0]
    more = f" (and {len(steps) - 1} more steps back)" if len(steps) > 1 else ""
    return (
        f"{path}: the clock steps back {back:.3f} s at frame {k + 1} (from "
        f"{origin_s + before:.6f} s to {origin_s + after:.6f} s){more}: the log is split "
        f"there, the frames after it kept in file order, moved to {SPLIT_GAP_S:g} s after the "
        f"ones before"
    )


def _require_frames(path: Path, total: int, unparsed: int, parse_problems: list[str]) -> None:
    """``LogFormatError`` for a log with no CAN frame at all (naming the first unparsed line)."""
    if total == 0:
        why = f" ({unparsed} lines did not parse)" if unparsed else ""
        first = f": {parse_problems[0]}" if parse_problems else ""
        raise LogFormatError(f"{path}: no CAN frames in the log{why}{first}")


def _require_rig_frames(path: Path, total: int, decoded: int) -> None:
    if decoded == 0:
        raise LogFormatError(
            f"{path}: no rig frames: none of its {total} frames has an "
            f"identifier and length of the rig CAN schema"
        )


def _parse_problems(unparsed: int, parse_problems: list[str]) -> list[str]:
    """The quoted unparsed lines, plus the total when more did not parse than are quoted."""
    problems = list(parse_problems)
    if unparsed > MAX_QUOTED_LINES:
        problems.append(f"{unparsed} lines did not parse in all (first {MAX_QUOTED_LINES} shown)")
    return problems


def _order_problems(path: Path, frames: Frames) -> list[str]:
    """Frames out of time order and exact repeats: kept (a merged multi-bus log can be out of
    order by a few microseconds), but named, so a log edited, spliced or replayed into itself
    does not pass silently (found by bench/fuzz: reordered/duplicated records read clean)."""
    out = []
    t = frames.timestamp
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        k = int(back[0]) + 1
        out.append(
            f"{path}: {back.size} frames have a timestamp earlier than the frame before "
            f"them (first: frame {k + 1} at {t[k]:.6f} s after {t[k - 1]:.6f} s)"
        )
    if len(t) > 1:
        # Exact repeats share a timestamp. In a time-ordered log those are runs of equal
        # timestamps, usually none: only their frames are sorted and compared (a full lexsort
        # of an 18 M-frame log would cost as much as parsing it).
        words = frames.data.view("<u8").reshape(-1)
        if back.size:
            cand = np.arange(len(t))
        else:
            eq = np.flatnonzero(np.diff(t) == 0)
            cand = _and_next(eq)
        n_dup = 0
        if cand.size > 1:
            ct, cid, cdlc, cw = (
                t[cand],
                frames.arbitration_id[cand],
                frames.dlc[cand],
                words[cand],
            )
            order = np.lexsort((cw, cdlc, cid, ct))
            ct, cid, cdlc, cw = ct[order], cid[order], cdlc[order], cw[order]
            same = (
                (np.diff(ct) == 0) & (np.diff(cid) == 0) & (np.diff(cdlc) == 0) & (np.diff(cw) == 0)
            )
            n_dup = int(np.count_nonzero(same))
        if n_dup:
            out.append(
                f"{path}: {n_dup} frames repeat an earlier frame exactly (same time, "
                f"identifier and data)"
            )
    return out


def _and_next(eq: np.ndarray) -> np.ndarray:
    """The sorted union of the sorted indices ``eq`` and ``eq + 1``, without ``np.unique``
    (whose first call imports numpy.ma: ~25 ms of a report's start)."""
    if not eq.size:
        return eq
    both = np.sort(np.concatenate([eq, eq + 1]))
    keep = np.empty(both.size, bool)
    keep[0] = True
    np.not_equal(both[1:], both[:-1], out=keep[1:])
    return both[keep]


def _count_repeats(t, ids, dlc, words) -> int:
    """Frames equal (time, identifier, length, payload) to another frame of the arrays."""
    if t.size < 2:
        return 0
    order = np.lexsort((words, dlc, ids, t))
    t, ids, dlc, words = t[order], ids[order], dlc[order], words[order]
    same = (np.diff(t) == 0) & (np.diff(ids) == 0) & (np.diff(dlc) == 0) & (np.diff(words) == 0)
    return int(np.count_nonzero(same))


class _StreamOrder:
    """:func:`_order_problems` over a log fed chunk by chunk.

    Repeats are counted within each run of equal timestamps; a run that spans chunks is
    carried over (``carry``: the frames at the last timestamp of the chunks so far). A frame
    earlier than the one before it sets ``back``: the caller then reads the log in one piece
    (out-of-order logs compare every frame, which a stream cannot).
    """

    def __init__(self) -> None:
        self.back = False
        self.n_dup = 0
        self.carry: tuple | None = None

    def update(self, frames: Frames, hint: tuple[int, int] | None = None) -> None:
        """``hint``: (frames earlier than the one before, frames at its time) within ``frames``,
        when the parser counted them (:attr:`CandumpParser.order_hint`)."""
        t = frames.timestamp
        if t.size == 0 or self.back:
            return
        back = hint[0] > 0 if hint is not None else bool((np.diff(t) < 0).any())
        if (self.carry is not None and t[0] < self.carry[0][0]) or back:
            self.back = True
            return
        ids, dlc = frames.arbitration_id, frames.dlc
        words = frames.data.view("<u8").reshape(-1)
        if hint is not None and hint[1] == 0:
            eq = np.zeros(0, np.intp)
        else:
            eq = np.flatnonzero(np.diff(t) == 0)
        cand = _and_next(eq)
        carry = self.carry
        joined = carry is not None and t[0] == carry[0][0]
        if joined:
            k = int(np.searchsorted(t, t[0], side="right"))  # leading frames of the carried run
            group = tuple(np.concatenate([c, a[:k]]) for c, a in zip(carry, (t, ids, dlc, words)))
            self.n_dup += _count_repeats(*group) - _count_repeats(*carry)
            cand = cand[cand >= k]
        if cand.size > 1:
            self.n_dup += _count_repeats(t[cand], ids[cand], dlc[cand], words[cand])
        j = int(np.searchsorted(t, t[-1], side="left"))
        tail = (t[j:].copy(), ids[j:].copy(), dlc[j:].copy(), words[j:].copy())
        if joined and j == 0:
            tail = tuple(np.concatenate([c, a]) for c, a in zip(carry, tail))
        self.carry = tail

    def problems(self, path: Path) -> list[str]:
        if not self.n_dup:
            return []
        return [
            f"{path}: {self.n_dup} frames repeat an earlier frame exactly (same time, "
            f"identifier and data)"
        ]


class _Columns:
    """Per-message signal arrays growing chunk by chunk, preallocated from an estimate.
    ``partial``: only some signals are decoded; a message with none of them is only counted
    (its frames go to the spans, not to the arrays)."""

    def __init__(self, partial: bool = False) -> None:
        self.partial = partial
        self.n: dict[str, int] = {}
        self.t_max: dict[str, float] = {}
        self.cols: dict[str, dict[str, np.ndarray]] = {}

    def add(self, messages: dict[str, dict[str, np.ndarray]], estimate: Callable[[int], int]):
        for name, sigs in messages.items():
            m = len(sigs["time_s"])
            t_max = float(np.max(sigs["time_s"]))
            self.t_max[name] = max(self.t_max.get(name, t_max), t_max)
            # only time_s: no wanted signal when decoding some (a message without any signal,
            # SYNC, is kept when decoding all)
            if self.partial and len(sigs) == 1:
                self.n[name] = self.n.get(name, 0) + m
                continue
            lo = self.n.get(name, 0)
            cols = self.cols.setdefault(name, {})
            cap = len(next(iter(cols.values()))) if cols else 0
            if lo + m > cap:
                new_cap = max(lo + m, estimate(m) if not cols else int(cap * 1.25) + 4096)
                for sig, v in sigs.items():
                    grown = np.empty(new_cap, v.dtype)
                    if sig in cols:
                        grown[:lo] = cols[sig][:lo]
                    cols[sig] = grown
            for sig, v in sigs.items():
                cols[sig][lo : lo + m] = v
            self.n[name] = lo + m

    def result(self, names: list[str]) -> dict[str, dict[str, np.ndarray]]:
        """The arrays, messages in the order of ``names`` (the DBC's, as one pass gives)."""
        out = {}
        for name in sorted(self.cols, key=names.index):
            cols = self.cols[name]
            n = self.n[name]
            # give back the unused tail; a copy (one column at a time) only if > 10 % spare
            out[name] = {
                sig: (v[:n].copy() if len(v) > 1.1 * n else v[:n]) for sig, v in cols.items()
            }
            cols.clear()
        return out


def _line_blocks(path: Path, chunk_bytes: int, per_line: list[float]) -> Iterator[memoryview]:
    """Blocks of whole lines of the file at ``path``, about ``chunk_bytes`` each; the last may
    end without a newline. Each block is a view of one reused buffer, valid until the next
    (the unfinished last line of a block moves to its front and the next block is read in after
    it: no copies to join and cut). ``per_line[0]``: set to the mean line length [bytes] of the
    first block."""
    spare = 1 << 12
    buf = bytearray(chunk_bytes + spare)
    view = memoryview(buf)
    tail = b""
    with open(path, "rb") as fh:
        while True:
            if len(tail) > spare:  # a very long unfinished line (junk): grow the buffer
                spare = 2 * len(tail)
                view.release()
                buf = bytearray(chunk_bytes + spare)
                view = memoryview(buf)
            k = len(tail)
            buf[:k] = tail
            got = fh.readinto(view[k : k + chunk_bytes])
            if not got:
                break
            end = k + got
            if not per_line[0]:
                per_line[0] = got / (buf.count(b"\n", k, end) or 1)
            cut = buf.rfind(b"\n", 0, end) + 1
            tail = bytes(view[cut:end])
            if cut == 0:
                continue
            yield view[:cut]
    view.release()
    if tail:
        yield memoryview(tail)


def read_candump_streamed(
    path: Path,
    db,
    signals: set[str] | None,
    chunk_bytes: int | None = None,
    *,
    channel: str | None = None,
    exact_times: bool = False,
) -> DecodedCanLog | None:
    """:func:`read_can_log` of a candump file without holding its frames: each chunk of text is
    parsed, checked for order and repeats, and decoded into the growing per-message arrays.

    Returns the same counts, problems (in the same order) and messages as the one-piece path;
    None when the log has frames out of time order or a second channel and no ``channel``
    chosen (the caller reads it in one piece).
    """
    size = os.path.getsize(path)
    parser = CandumpParser(stream=True, size_hint=size, exact_times=exact_times)
    chunk_bytes = chunk_bytes or (SCAN_CHUNK_BYTES if parser.engine == "numba" else CHUNK_BYTES)
    order = _StreamOrder()
    stats = DecodeStats()
    columns = _Columns(partial=signals is not None)
    first_ts: float | None = None
    per_line = [0.0]  # mean line length [bytes] of the first block, for the estimates
    chunk_frames = [0]  # frames of the chunk being decoded
    carry: Frames | None = None  # the last REPEAT_LAG frames of the channel read, for repeats
    dropped = {"repeated": 0, "other": 0}
    give_up = [False]  # a second channel and none chosen: read in one piece

    def estimate(m_in_chunk: int) -> int:
        # the message's share of the chunk's frames, over the whole file, +2 %
        frames_total = size / max(per_line[0], 1.0)
        share = m_in_chunk / max(chunk_frames[0], 1)
        return int(share * frames_total * 1.02) + 4096

    def process(frames: Frames, hint) -> None:
        nonlocal first_ts, carry
        names = parser.channel_names
        if channel is not None:
            keep = parser.last_channels == (names.index(channel) if channel in names else 255)
            if not keep.all():
                dropped["other"] += len(frames) - int(np.count_nonzero(keep))
                frames = frames.take(keep)
        elif channel is None and len(names) > 1:
            give_up[0] = True
            return
        if len(frames) == 0:
            return
        tail = frames.take(slice(max(len(frames) - REPEAT_LAG, 0), None))
        if carry is not None and len(carry) < REPEAT_LAG:  # a chunk of fewer frames than that
            tail = Frames.concatenate([carry, tail]).take(slice(-REPEAT_LAG, None))
        repeat = repeat_mask(frames, carry)
        carry = tail
        if repeat.any():
            dropped["repeated"] += int(np.count_nonzero(repeat))
            frames = frames.take(~repeat)
            hint = None
        if first_ts is None:
            first_ts = float(frames.timestamp[0])
        order.update(frames, hint)
        if order.back:
            return
        chunk_frames[0] = len(frames)
        messages, chunk_stats = decode_frames_stats(frames, db, signals)
        stats.merge(chunk_stats)
        columns.add(messages, estimate)

    blocks = _line_blocks(path, chunk_bytes, per_line)
    try:
        for block in blocks:
            parser.feed(block)
            process(parser.take(), parser.order_hint)
            if order.back or give_up[0]:
                break
    finally:
        blocks.close()
    if order.back:
        log.debug("%s: frames out of time order: read in one piece", path)
        return None
    if give_up[0]:
        log.debug("%s: frames of several channels: read in one piece", path)
        return None

    # as read_frames: the parse problems are logged as they are found
    for p in parser.problems:
        log.warning(p)
    if parser.unparsed > len(parser.problems):
        log.warning("%s: %d lines did not parse in all", path, parser.unparsed)
    total = stats.counts["total"]
    n_read = total + dropped["repeated"] + dropped["other"]
    _require_frames(path, n_read, parser.unparsed, parser.problems)
    if channel is not None:
        require_channel(path, parser.channel_names, channel)
    _require_rig_frames(path, total, stats.counts["decoded"])
    counts = _with_dropped(dict(stats.counts), dropped["repeated"], dropped["other"])
    counts["unparsed_lines"] = parser.unparsed
    problems = _parse_problems(parser.unparsed, parser.problems)
    if dropped["repeated"]:
        problems.append(_repeat_problem(path, dropped["repeated"]))
        log.info(problems[-1])
    decode_problems = stats.problems(db)
    for p in decode_problems:
        log.info(p)
    problems += decode_problems
    problems += order.problems(path)
    names = [m.name for m in message_order(db)]
    dbm = {m.name: m for m in db.messages}
    spans = {
        name: (columns.n[name], columns.t_max[name], tuple(sg.name for sg in dbm[name].signals))
        for name in sorted(columns.n, key=names.index)
    }
    chosen = channel if channel is not None else (parser.channel_names or [None])[0]
    return DecodedCanLog(
        columns.result(names),
        counts,
        problems,
        float(first_ts),
        None,
        spans,
        float(parser.time_origin_s or 0),
        chosen,
    )
