"""Vectorized CAN decoding: frames as numpy arrays, every DBC signal decoded with numpy bit ops.

Frames of a log are held column-wise (:class:`Frames`). :func:`decode_frames` groups them by
identifier and decodes each DBC message's signals from one 64-bit word per frame, taking the
layout (start bit, length, byte order, signedness, scale, offset) from the cantools
``Message``/``Signal`` objects, so the DBC stays the single source of truth. The result is
identical, value for value, to cantools' ``decode_message(..., decode_choices=False)``
(``tests/test_decode.py`` checks this on random payloads).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterable, Iterator

import numpy as np

from can_bridge.dbc import accepted_lengths, load_layout

if TYPE_CHECKING:  # a cantools Database or the import-light can_bridge.dbc.Layout
    from cantools.database.can import Database, Message, Signal

log = logging.getLogger(__name__)

#: Bits of :attr:`Frames.flags`.
FLAG_EXTENDED = 1  #: 29-bit identifier
FLAG_REMOTE = 2  #: remote transmission request (no data)
FLAG_ERROR = 4  #: error frame
FLAG_TX = 8  #: sent by the logging node (candump ``T``, ASC ``Tx``); otherwise received

#: Classic CAN payload size [bytes].
MAX_DLC = 8


@dataclass
class Frames:
    """CAN frames of a log, column-wise.

    ``timestamp`` float64 [s] as in the log (absolute where the log is), ``arbitration_id``
    uint32, ``dlc`` uint8 (data length in bytes, 0..8), ``data`` uint8 [N, 8] with the bytes
    beyond ``dlc`` zero, ``flags`` uint8 (``FLAG_*`` bits). ``channel`` is the bus name of the
    first frame (logs of one bus; a multi-channel log is merged onto it).
    """

    timestamp: np.ndarray
    arbitration_id: np.ndarray
    dlc: np.ndarray
    data: np.ndarray
    flags: np.ndarray
    channel: str = "can0"

    def __post_init__(self) -> None:
        self.timestamp = np.ascontiguousarray(self.timestamp, dtype=np.float64)
        self.arbitration_id = np.ascontiguousarray(self.arbitration_id, dtype=np.uint32)
        self.dlc = np.ascontiguousarray(self.dlc, dtype=np.uint8)
        self.data = np.ascontiguousarray(self.data, dtype=np.uint8).reshape(-1, MAX_DLC)
        self.flags = np.ascontiguousarray(self.flags, dtype=np.uint8)
        n = len(self.timestamp)
        if not (
            len(self.arbitration_id) == len(self.dlc) == len(self.data) == len(self.flags) == n
        ):
            raise ValueError("Frames columns differ in length")

    def __len__(self) -> int:
        return len(self.timestamp)

    @classmethod
    def empty(cls, channel: str = "can0") -> "Frames":
        return cls(
            np.zeros(0),
            np.zeros(0, np.uint32),
            np.zeros(0, np.uint8),
            np.zeros((0, MAX_DLC), np.uint8),
            np.zeros(0, np.uint8),
            channel,
        )

    @classmethod
    def concatenate(cls, parts: list["Frames"], channel: str | None = None) -> "Frames":
        if not parts:
            return cls.empty(channel or "can0")
        return cls(
            np.concatenate([p.timestamp for p in parts]),
            np.concatenate([p.arbitration_id for p in parts]),
            np.concatenate([p.dlc for p in parts]),
            np.concatenate([p.data for p in parts]),
            np.concatenate([p.flags for p in parts]),
            channel or parts[0].channel,
        )

    def take(self, index) -> "Frames":
        """The frames at ``index`` (a boolean mask or integer indices)."""
        return Frames(
            self.timestamp[index],
            self.arbitration_id[index],
            self.dlc[index],
            self.data[index],
            self.flags[index],
            self.channel,
        )

    @classmethod
    def from_messages(cls, messages: Iterable, channel: str | None = None) -> "Frames":
        """Frames from python-can ``can.Message`` objects (CAN FD frames are not classic CAN:
        the caller filters them; here a payload beyond 8 bytes raises ``ValueError``)."""
        ts: list[float] = []
        ids: list[int] = []
        dlcs: list[int] = []
        flags: list[int] = []
        payload = bytearray()
        first_channel = None
        for msg in messages:
            data = bytes(msg.data or b"")
            if len(data) > MAX_DLC:
                raise ValueError(f"frame 0x{msg.arbitration_id:X} has {len(data)} data bytes")
            if first_channel is None and msg.channel is not None:
                first_channel = msg.channel
            ts.append(msg.timestamp)
            ids.append(msg.arbitration_id)
            f = 0
            if msg.is_extended_id:
                f |= FLAG_EXTENDED
            if msg.is_remote_frame:
                f |= FLAG_REMOTE
            if msg.is_error_frame:
                f = FLAG_ERROR  # an error frame has no identifier space (ASC marks it extended)
            if not msg.is_rx:
                f |= FLAG_TX
            flags.append(f)
            # a remote frame has a DLC but no data
            dlcs.append(len(data) if not msg.is_remote_frame else min(msg.dlc, MAX_DLC))
            payload += data.ljust(MAX_DLC, b"\0")
        if channel is None:
            channel = channel_name(first_channel)
        return cls(
            np.array(ts, np.float64),
            np.array(ids, np.uint32),
            np.array(dlcs, np.uint8),
            np.frombuffer(bytes(payload), np.uint8).reshape(-1, MAX_DLC),
            np.array(flags, np.uint8),
            channel,
        )

    def to_messages(self) -> Iterator:
        """python-can ``can.Message`` objects, one per frame, in order."""
        import can

        ts = self.timestamp.tolist()
        ids = self.arbitration_id.tolist()
        dlcs = self.dlc.tolist()
        flags = self.flags.tolist()
        data = self.data.tobytes()
        for i in range(len(ts)):
            f = flags[i]
            remote = bool(f & FLAG_REMOTE)
            yield can.Message(
                timestamp=ts[i],
                arbitration_id=ids[i],
                is_extended_id=bool(f & FLAG_EXTENDED),
                is_remote_frame=remote,
                is_error_frame=bool(f & FLAG_ERROR),
                is_rx=not (f & FLAG_TX),
                dlc=dlcs[i],
                data=None if remote else data[8 * i : 8 * i + dlcs[i]],
                channel=self.channel,
            )


def channel_name(channel) -> str:
    """A python-can message's channel as a name: ``can0`` for none, ``can<N>`` for a number."""
    if channel is None:
        return "can0"
    if isinstance(channel, int) or (isinstance(channel, str) and channel.isdigit()):
        return f"can{channel}"
    return str(channel)


@dataclass
class DecodeResult:
    """Decoded signals and what was skipped.

    ``messages``: message name -> {"time_s": timestamps [s], signal name: values}; integer
    signals without scaling stay int64, scaled ones are float64 in the DBC's (SI) unit.
    ``counts``: "decoded", "unknown_id", "bad_length", "non_data" (remote and error frames) and
    "total"; decoded + unknown_id + bad_length + non_data == total.
    ``problems``: one line per kind of skipped frame.
    """

    messages: dict[str, dict[str, np.ndarray]]
    counts: dict[str, int]
    problems: list[str] = field(default_factory=list)


def _signal_values(word: np.ndarray, signal: Signal, word_be: np.ndarray | None) -> np.ndarray:
    """Values of ``signal`` from the 64-bit payload words (little-endian view ``word``; a
    big-endian view ``word_be`` for Motorola signals), scaled exactly as cantools does
    (``raw * scale + offset``, in that order). In-place steps: two arrays per signal."""
    length = signal.length
    if signal.byte_order == "little_endian":
        shift = signal.start  # DBC start bit of an Intel signal is its LSB
        source = word
    else:
        # Motorola: DBC start bit is the MSB in sawtooth numbering; in the big-endian 64-bit
        # word, byte k bit b (b = 7 MSB) sits at bit 8*(7-k) + b.
        k, b = divmod(signal.start, 8)
        msb = 8 * (7 - k) + b
        shift = msb - length + 1
        source = word_be
    raw = np.right_shift(source, np.uint64(shift)) if shift else source.copy()
    if length < 64:
        raw &= np.uint64((1 << length) - 1)
    if signal.is_float:
        raw = raw.astype(np.uint32).view(np.float32) if length == 32 else raw.view(np.float64)
        with np.errstate(invalid="ignore", over="ignore"):  # NaN/inf payloads stay NaN/inf
            return raw.astype(np.float64) * signal.scale + signal.offset
    if signal.is_signed:
        if length < 64:
            sign = np.uint64(1 << (length - 1))
            raw ^= sign
            raw -= sign  # two's-complement sign extension, wraps in uint64
        raw = raw.view(np.int64)
    elif length < 64:
        raw = raw.view(np.int64)  # fits: value < 2**63
    scale, offset = signal.scale, signal.offset
    if isinstance(scale, int) and isinstance(offset, int):
        # cantools keeps integer arithmetic for integer scale and offset
        if scale == 1 and offset == 0:
            return raw
        return raw * scale + offset
    out = raw.astype(np.float64)
    out *= float(scale)
    if offset:
        out += float(offset)
    return out


def decode_message_frames(message: Message, data: np.ndarray) -> dict[str, np.ndarray]:
    """Every signal of ``message`` from payloads ``data`` (uint8 [n, 8], zero beyond the DLC)."""
    if message.is_multiplexed():
        raise NotImplementedError(f"multiplexed message {message.name} is not supported")
    data = np.ascontiguousarray(data, dtype=np.uint8).reshape(-1, MAX_DLC)
    return _decode_words(message, data.view("<u8").reshape(-1))


def _decode_words(
    message: Message, word: np.ndarray, signals: "set[str] | None" = None
) -> dict[str, np.ndarray]:
    """Every signal of ``message`` (or those in ``signals``) from its payloads as little-endian
    uint64 words."""
    wanted = [s for s in message.signals if signals is None or s.name in signals]
    word_be = None
    if any(s.byte_order != "little_endian" for s in wanted):
        word_be = word.byteswap()
    return {s.name: _signal_values(word, s, word_be) for s in wanted}


#: Frames decoded per block: the temporaries of a block stay in the CPU caches, so on a log of
#: millions of frames each signal costs one pass over memory instead of about eight.
DECODE_BLOCK = 1 << 16


def _decode_rows(
    message: Message,
    rows: np.ndarray,
    words: np.ndarray,
    timestamp: np.ndarray,
    signals: "set[str] | None" = None,
) -> dict[str, np.ndarray]:
    """{"time_s", signal: values} of the frames at ``rows`` (payload ``words``), by blocks."""
    n = rows.size
    if n <= DECODE_BLOCK:
        return {"time_s": timestamp[rows], **_decode_words(message, words[rows], signals)}
    out: dict[str, np.ndarray] = {"time_s": timestamp[rows]}
    for lo in range(0, n, DECODE_BLOCK):
        block = _decode_words(message, words[rows[lo : lo + DECODE_BLOCK]], signals)
        for name, values in block.items():
            if name not in out:  # dtype as the first block decodes it (the same every block)
                out[name] = np.empty(n, values.dtype)
            out[name][lo : lo + values.size] = values
    return out


@dataclass
class DecodeStats:
    """What a decode skipped, mergeable over the chunks of a streamed log.

    ``unknown``: identifier key (29-bit ones with bit 31 set) -> frames; ``bad_length``:
    message index -> [frames, set of data lengths seen]; the lengths each message accepts.
    """

    counts: dict[str, int] = field(
        default_factory=lambda: {
            "decoded": 0,
            "unknown_id": 0,
            "bad_length": 0,
            "non_data": 0,
            "total": 0,
        }
    )
    unknown: dict[int, int] = field(default_factory=dict)
    bad_length: dict[int, list] = field(default_factory=dict)

    def merge(self, other: "DecodeStats") -> None:
        for k, v in other.counts.items():
            self.counts[k] = self.counts.get(k, 0) + v
        for k, v in other.unknown.items():
            self.unknown[k] = self.unknown.get(k, 0) + v
        for k, (n, dlcs) in other.bad_length.items():
            entry = self.bad_length.setdefault(k, [0, set()])
            entry[0] += n
            entry[1] |= dlcs

    def problems(self, db: Database) -> list[str]:
        """One line per kind of skipped frame (the same text for one pass or many chunks)."""
        messages_list = message_order(db)
        problems: list[str] = []
        if self.counts["unknown_id"]:
            uid = sorted(self.unknown)
            shown = ", ".join(_id_text(int(i)) + f" ({int(self.unknown[i])})" for i in uid[:8])
            more = f" and {len(uid) - 8} more" if len(uid) > 8 else ""
            problems.append(
                f"{self.counts['unknown_id']} frames with identifiers outside the DBC "
                f"skipped: {shown}{more}"
            )
        if self.counts["non_data"]:
            problems.append(f"{self.counts['non_data']} remote/error frames skipped")
        for i in sorted(self.bad_length):
            n_bad, dlcs = self.bad_length[i]
            m = messages_list[i]
            lengths = accepted_lengths(m)
            problems.append(
                f"{n_bad} {m.name} (0x{m.frame_id:03X}) frames with {sorted(dlcs)} data "
                f"bytes skipped (expected {' or '.join(map(str, lengths))})"
            )
        return problems


def message_order(db: Database) -> list[Message]:
    """The DBC's messages, 11-bit ones first (the index :class:`DecodeStats` keys by)."""
    return [m for m in db.messages if not m.is_extended_frame] + [
        m for m in db.messages if m.is_extended_frame
    ]


def decode_frames(frames: Frames, db: Database | None = None) -> DecodeResult:
    """Decode every frame of ``frames`` whose identifier is in ``db`` (a cantools Database or a
    :class:`can_bridge.dbc.Layout`; default: the project DBC's layout).

    Frames with identifiers outside the DBC (including every 29-bit identifier, the schema being
    11-bit) are counted as ``unknown_id``; frames whose length is not one the message accepts
    (:func:`can_bridge.dbc.accepted_lengths`) as ``bad_length``; both are skipped.
    """
    db = db if db is not None else load_layout()
    out, stats = decode_frames_stats(frames, db)
    problems = stats.problems(db)
    for p in problems:
        log.info(p)
    return DecodeResult(out, dict(stats.counts), problems)


def decode_frames_stats(
    frames: Frames, db: Database, signals: "set[str] | None" = None
) -> tuple[dict[str, dict[str, np.ndarray]], DecodeStats]:
    """:func:`decode_frames` without the problem texts: (messages, :class:`DecodeStats`), for
    decoding a log chunk by chunk. ``signals``: decode only these (every signal if None; a
    message none of whose signals is wanted still gets its ``time_s``)."""
    n = len(frames)
    non_data = (frames.flags & (FLAG_REMOTE | FLAG_ERROR)) != 0
    extended = (frames.flags & FLAG_EXTENDED) != 0
    # One lookup table per identifier space maps identifier -> message index (-1: unknown).
    messages_list = message_order(db)
    std_messages = [m for m in messages_list if not m.is_extended_frame]
    ext_messages = messages_list[len(std_messages) :]
    if len(messages_list) > 127:
        raise ValueError("more than 127 messages in the DBC")
    ids = frames.arbitration_id
    lut = np.full(0x801, -1, dtype=np.int8)  # index 0x800: every non-11-bit / non-data frame
    for i, m in enumerate(std_messages):
        lut[m.frame_id] = i
    other = non_data | extended
    key = np.minimum(ids, 0x800)
    if other.any():
        key[other] = 0x800
    slot = lut.take(key)
    for i, m in enumerate(ext_messages, start=len(std_messages)):
        slot[extended & ~non_data & (ids == m.frame_id)] = i

    unknown = (slot < 0) & ~non_data
    stats = DecodeStats()
    stats.counts.update(
        {
            "unknown_id": int(np.count_nonzero(unknown)),
            "non_data": int(np.count_nonzero(non_data)),
            "total": n,
        }
    )
    if stats.counts["unknown_id"]:
        uid, ucount = np.unique(
            ids[unknown] | (extended[unknown].astype(np.uint32) << 31), return_counts=True
        )
        stats.unknown = dict(zip(uid.tolist(), ucount.tolist()))

    # Group frames by message: a stable sort of the int8 slots (numpy radix-sorts 8-bit keys)
    # keeps each message's frames in log order.
    order = np.argsort(slot, kind="stable")
    bounds = np.searchsorted(slot[order], np.arange(-1, len(messages_list) + 1))
    words = frames.data.view("<u8").reshape(-1)
    out: dict[str, dict[str, np.ndarray]] = {}
    for i, m in enumerate(messages_list):
        rows = order[bounds[i + 1] : bounds[i + 2]]
        if rows.size == 0:
            continue
        dlc = frames.dlc[rows]
        lengths = accepted_lengths(m)
        ok = dlc == lengths[0] if len(lengths) == 1 else np.isin(dlc, lengths)
        n_bad = int(rows.size - np.count_nonzero(ok))
        if n_bad:
            stats.counts["bad_length"] += n_bad
            # the lengths seen (small ints): bincount, as np.unique's first call imports numpy.ma
            stats.bad_length[i] = [n_bad, set(np.flatnonzero(np.bincount(dlc[~ok])).tolist())]
            rows = rows[ok]
        if rows.size == 0:
            continue
        stats.counts["decoded"] += int(rows.size)
        if m.is_multiplexed():
            raise NotImplementedError(f"multiplexed message {m.name} is not supported")
        out[m.name] = _decode_rows(m, rows, words, frames.timestamp, signals)
    return out, stats


def _id_text(key: int) -> str:
    if key & (1 << 31):
        return f"0x{key & 0x1FFFFFFF:08X}"
    return f"0x{key:03X}"


def identifier_counts(frames: Frames) -> dict[int, int]:
    """Frames per identifier (29-bit identifiers with bit 31 set), for bus statistics."""
    key = frames.arbitration_id | ((frames.flags & FLAG_EXTENDED).astype(np.uint32) << 31)
    uid, cnt = np.unique(key, return_counts=True)
    return dict(zip(uid.tolist(), cnt.tolist()))
