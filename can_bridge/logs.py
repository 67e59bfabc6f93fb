"""CAN log files: readers and writers by suffix, and :func:`read_can_log` (frames + decoded signals).

* candump ``-L`` text (``.log``), the bulk format of the gateway: for large logs scanned line by
  line by a numba-compiled scanner (``can_bridge.candump_kernel``, 4 MiB at a time), otherwise
  or without numba parsed with numpy over the raw bytes, 1 MiB at a time (one row of bytes per
  line, fields at the fixed columns of the line's layout; a line of another layout teaches the
  parser that layout); ``PALS_CANDUMP_PARSER`` chooses (:func:`candump_engine`). Lines either
  leaves go through a per-line parser with python-can's rules, and lines that do not parse at
  all are counted and reported with their line numbers, never fatal while good frames remain.
  ``bench/bench_report.py`` and ``bench/bench_decode.py`` measure them against python-can's
  reader + cantools and asammdf.
* Vector ``.asc``, ``.blf``, PEAK ``.trc`` and ASAM ``.mf4`` (needs asammdf) through
  python-can's readers and writers. A truncated BLF yields every complete object container.

Timestamps are seconds as the log has them (absolute Unix time for the gateway's logs).
"""

from __future__ import annotations

import logging
import os
import stat
import struct
import zlib
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from analysis.errors import LogFormatError
from can_bridge.decode import (
    FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, FLAG_TX, MAX_DLC, DecodeResult, DecodeStats, Frames,
    decode_frames, decode_frames_stats, message_order,
)
from can_bridge.dbc import load_layout

log = logging.getLogger(__name__)

#: How many unparsed lines are quoted in ``problems`` (all are counted).
MAX_QUOTED_LINES = 10
#: Bytes of candump text parsed per numpy pass (bounds memory on multi-GB logs).
CHUNK_BYTES = 1 << 20
#: The same for the compiled scanner: its block is decoded at once, and the decoder's per-call
#: overhead is paid per block (25 k frames: 28 ns/frame; 100 k: 20 ns/frame, bench machine).
SCAN_CHUNK_BYTES = 4 << 20
_SCAN_FEED_LIMIT = 16 << 20  # larger inputs are scanned in parts (its arrays: ~10x the input)

CAN_ERR_FLAG = 0x20000000  # linux/can/error.h, as candump writes error frames
CAN_ERR_BUSERROR = 0x00000080
_TICKS_EXACT = 1 << 53  #: timestamps in units of their last digit up to here are exact floats

_HEX = np.full(256, 255, dtype=np.uint8)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEX[_c] = 10 + _i


@dataclass
class ParsedLog:
    """Frames of a log file and the lines that did not parse."""

    frames: Frames
    unparsed_lines: int = 0
    problems: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- candump -L text

@dataclass(frozen=True)
class _Layout:
    """Columns of one candump ``-L`` line shape: ``(SSSS.FFFFFF) chan III#DDDD[ R]``."""

    dot: int  # column of the timestamp's '.'
    close: int  # column of ')'
    chan: bytes  # channel name
    id_len: int  # 3 (11-bit) or 8 (29-bit / error frame)

    @property
    def hash(self) -> int:
        return self.close + 2 + len(self.chan) + 1 + self.id_len

    @property
    def width(self) -> int:
        # '#' + up to 16 hex digits + " R"
        return self.hash + 1 + 2 * MAX_DLC + 2

    @classmethod
    def of(cls, line: bytes) -> "_Layout | None":
        try:
            close = line.index(b")")
            dot = line.index(b".", 0, close)
            sp2 = line.index(b" ", close + 2)
            hsh = line.index(b"#", sp2)
        except ValueError:
            return None
        if line[:1] != b"(" or line[close + 1: close + 2] != b" " or hsh - sp2 - 1 not in (3, 8):
            return None
        chan = line[close + 2: sp2]
        if not chan or min(chan) < 33 or max(chan) > 126:
            # a tab or control character splits the line elsewhere in python-can's str.split:
            # such lines are the per-line parser's
            return None
        return cls(dot, close, chan, hsh - sp2 - 1)


def _row_any(mask: np.ndarray) -> np.ndarray:
    """``mask.any(axis=1)`` for a bool [n, k] array, eight columns at a time as uint64 words
    (numpy's axis-1 reduction over short rows is ~20x slower)."""
    mask = np.ascontiguousarray(mask)
    n, k = mask.shape
    full = k - k % 8
    acc = np.zeros(n, np.uint64)
    if full:
        words = mask[:, :full].copy().view(np.uint64) if full != k else mask.view(np.uint64)
        for j in range(words.shape[1]):
            acc |= words[:, j]
    out = acc != 0
    for j in range(full, k):
        out |= mask[:, j]
    return out


_LO8 = np.uint64(0x00FF00FF00FF00FF)
_LO16 = np.uint64(0x0000FFFF0000FFFF)
_LO32 = np.uint64(0x00000000FFFFFFFF)


def _u64(byte: int) -> np.uint64:
    """``byte`` repeated in the eight bytes of a uint64 (SWAR constants)."""
    return np.uint64(int.from_bytes(bytes([byte]) * 8, "little"))


_B80 = _u64(0x80)
_HEX_BYTES = _HEX.tobytes()  #: the same table for bytes.translate
_N0F = np.uint64(0x000F000F000F000F)


def _decimal_ascii(*blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(value int64, all-digits bool) of the rows of ASCII digits ``blocks`` (uint8 [n, k_i])
    written one after the other (at most 18 digits in all): the digit check and the value
    eight characters at a time as uint64 words (SWAR), no per-character arrays."""
    n = len(blocks[0])
    k = sum(b.shape[1] for b in blocks)
    words = -(-k // 8)
    padded = np.full((n, 8 * words), ord("0"), np.uint8)  # leading '0's keep the value
    col = 8 * words - k
    for b in blocks:
        padded[:, col: col + b.shape[1]] = b
        col += b.shape[1]
    value = np.zeros(n, np.uint64)
    good = np.ones(n, bool)
    for w in np.ascontiguousarray(padded.view("<u8").T):  # contiguous words, in-place steps
        # digit values; a byte that is no digit leaves a value >= 10 (or, below '0', a borrow
        # whose byte has its top bit set): 0x76 added sets the top bit of exactly those
        w -= _u64(0x30)
        flag = w + _u64(0x76)
        flag |= w
        flag &= _B80
        good &= flag == 0
        v = w & _LO8
        v *= np.uint64(10)
        w >>= np.uint64(8)
        w &= _LO8
        v += w  # 2-digit lanes
        w = v & _LO16
        w *= np.uint64(100)
        v >>= np.uint64(16)
        v &= _LO16
        v += w  # 4-digit lanes
        w = v & _LO32
        w *= np.uint64(10000)
        v >>= np.uint64(32)
        v += w  # the word's 8 digits
        value *= np.uint64(100_000_000)
        value += v
    return value.view(np.int64), good


#: uint64 with 0x80 in the bytes of the first k characters / 0xFF in the first k bytes
_CHAR_HI = np.array([[int.from_bytes(bytes([0x80] * min(max(k - 8 * j, 0), 8)).ljust(8, b"\0"),
                                     "little") for j in range(2)] for k in range(17)], np.uint64)
_BYTE_MASK = np.array([int.from_bytes(bytes([0xFF] * k).ljust(8, b"\0"), "little")
                       for k in range(MAX_DLC + 1)], np.uint64)


def _hex_payload(chars: np.ndarray, ndig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(payload uint8 [n, 8] zero beyond the DLC, all-hex bool) of ``chars`` (uint8 [n, 16], the
    hex text after '#', characters past ``ndig`` ignored): nibbles by one table lookup per
    character, then checked and paired into bytes eight at a time as uint64 words (SWAR)."""
    k = np.clip(ndig, 0, 2 * MAX_DLC)
    # bytes.translate: a C loop over the bytes (np.take would widen the indices to int64 first)
    nib = np.frombuffer(np.ascontiguousarray(chars).tobytes().translate(_HEX_BYTES),
                        "<u8").copy()  # 255: not hex; a copy: written in place below
    inside = _CHAR_HI.take(k, axis=0).reshape(-1)  # 0x80 in the characters of the payload
    bad = (nib & ((inside >> np.uint64(7)) * np.uint64(0xF0))).reshape(-1, 2)
    good = (bad[:, 0] | bad[:, 1]) == 0
    # a byte of the payload from its two characters (first = high nibble) in each 16-bit lane
    b = (nib & _N0F) << np.uint64(4)
    nib >>= np.uint64(8)
    nib &= _N0F
    b |= nib
    b |= b >> np.uint64(8)
    b &= _LO16
    b |= b >> np.uint64(16)
    b &= _LO32
    b = b.reshape(-1, 2)
    word = b[:, 1] << np.uint64(32)
    word |= b[:, 0]
    word &= _BYTE_MASK.take(k // 2)
    return word.view(np.uint8).reshape(-1, MAX_DLC), good


def _parse_layout(rows: np.ndarray, lengths: np.ndarray, lay: _Layout):
    """Vectorized parse of ``rows`` (uint8 [n, >= lay.width], one line per row; bytes past the
    line's end belong to the next line) assuming layout ``lay``.

    Every column up to '#' is checked against a fixed character (class) and a newline never
    matches one, so a line shorter than the layout fails; data columns past the end are masked
    by the line length. Returns (ok mask, timestamp, id, dlc, data, flags).
    """
    n = len(rows)
    sp2 = lay.close + 2 + len(lay.chan)
    # fixed characters: '(' and ') chan ' and '#'
    template = b") " + lay.chan + b" "
    width = -(-len(template) // 8) * 8  # compared as uint64 words, zero-padded
    fixed = np.zeros((n, width), np.uint8)
    fixed[:, : len(template)] = rows[:, lay.close: sp2 + 1]
    want = np.frombuffer(template.ljust(width, b"\0"), "<u8")
    words = fixed.view("<u8")
    ok = words[:, 0] == want[0]
    for j in range(1, len(want)):
        ok &= words[:, j] == want[j]
    ok &= rows[:, 0] == ord("(")
    ok &= rows[:, lay.hash] == ord("#")
    # timestamp: whole and fraction digits as integers, combined exactly in int64 and divided
    # once, so the result is the correctly rounded float of the text (while < 2**53 ticks)
    ok &= rows[:, lay.dot] == ord(".")
    n_frac = lay.close - lay.dot - 1
    if lay.dot - 1 + n_frac > 18:
        ok[:] = False  # beyond int64: leave such lines to the per-line parser
        return ok, *(np.zeros(n, t) for t in (np.float64, np.uint32, np.uint8)), \
            np.zeros((n, MAX_DLC), np.uint8), np.zeros(n, np.uint8)
    # the digits without the dot are the timestamp in units of 10**-n_frac s
    ticks, digits_ok = _decimal_ascii(rows[:, 1: lay.dot], rows[:, lay.dot + 1: lay.close])
    ok &= digits_ok
    # below 2**53 ticks both operands are exact and the one division rounds correctly; beyond,
    # the int -> float conversion would round first (double rounding): per-line parser (float())
    ok &= ticks <= _TICKS_EXACT
    timestamp = ticks / 10.0 ** n_frac
    # identifier
    idh = np.frombuffer(np.ascontiguousarray(rows[:, sp2 + 1: lay.hash]).tobytes()
                        .translate(_HEX_BYTES), np.uint8).reshape(n, -1)
    ident = np.zeros(n, np.uint32)
    seen = np.zeros(n, np.uint8)  # OR of the nibbles: > 15 iff one is not hex (255)
    for j in range(lay.id_len):
        ident = (ident << np.uint32(4)) | (idh[:, j] & np.uint8(15))
        seen |= idh[:, j]
    ok &= seen < 16
    flags = np.zeros(n, np.uint8)
    if lay.id_len == 8:
        err = ((ident & CAN_ERR_FLAG) != 0) & ((ident & CAN_ERR_BUSERROR) != 0)
        flags[:] = FLAG_EXTENDED
        flags[err] = FLAG_ERROR
        ok &= err | (ident <= 0x1FFFFFFF)  # out of range: the per-line parser rejects it
        ident[err] = 0
    else:
        ok &= ident <= 0x7FF
    # data: from '#'+1 to the end of the line, minus an optional " R"/" T" direction suffix
    start = lay.hash + 1
    safe_len = np.clip(lengths, 2, rows.shape[1])
    idx = np.arange(n)
    suffix = rows[idx, safe_len - 2] == ord(" ")
    if suffix.any():
        direction = rows[idx, safe_len - 1]
        ok &= ~suffix | (direction == ord("R")) | (direction == ord("T"))
        flags[suffix & (direction == ord("T"))] |= FLAG_TX
    ndig = lengths - start - 2 * suffix
    ok &= (ndig >= 0) & (ndig <= 2 * MAX_DLC) & (ndig % 2 == 0)
    data, hex_ok = _hex_payload(rows[:, start: start + 2 * MAX_DLC], ndig)
    ok &= hex_ok
    dlc = (np.clip(ndig, 0, 2 * MAX_DLC) // 2).astype(np.uint8)
    if lay.id_len == 8 and err.any():  # python-can keeps no payload or direction of an error frame
        dlc[err] = 0
        data[err] = 0
        flags[err] = FLAG_ERROR
    return ok, timestamp, ident, dlc, data, flags


def _parse_line_slow(line: bytes):
    """One candump ``-L`` line the way python-can's CanutilsLogReader reads it.

    Returns (timestamp, id, dlc, data bytes, flags, channel) or raises ValueError with a reason.
    """
    text = line.decode("ascii", errors="strict").strip()
    parts = text.split()
    direction = None
    if len(parts) == 4 and parts[3] in ("R", "T", "r", "t"):
        direction = parts.pop().upper()
    if len(parts) != 3:
        raise ValueError("expected '(timestamp) channel id#data'")
    ts_text, channel, frame = parts
    if not (ts_text.startswith("(") and ts_text.endswith(")")):
        raise ValueError("timestamp not in parentheses")
    timestamp = float(ts_text[1:-1])
    if not np.isfinite(timestamp):
        raise ValueError("timestamp not finite")
    id_text, sep, payload = frame.partition("#")
    if not sep or not id_text:
        raise ValueError("no 'id#data'")
    ident = int(id_text, 16)
    flags = FLAG_TX if direction == "T" else 0
    if len(id_text) > 3:
        flags |= FLAG_EXTENDED
    if payload.startswith("#"):
        raise ValueError("CAN FD frame (the rig bus is classic CAN)")
    if payload[:1] in ("R", "r"):
        flags |= FLAG_REMOTE
        dlc = int(payload[1:]) if len(payload) > 1 else 0
        if not 0 <= dlc <= MAX_DLC:
            raise ValueError("remote frame DLC out of range")
        data = b""
    else:
        if len(payload) % 2 or len(payload) > 2 * MAX_DLC:
            raise ValueError("payload is not 0..8 hex bytes")
        data = bytes.fromhex(payload)
        dlc = len(data)
    if ident & CAN_ERR_FLAG and ident & CAN_ERR_BUSERROR:
        # as python-can: an error frame without identifier, payload, remote bit or direction
        flags = FLAG_ERROR
        ident, dlc, data = 0, 0, b""
    if ident > 0x1FFFFFFF or (not flags & FLAG_EXTENDED and ident > 0x7FF):
        raise ValueError("identifier out of range")
    return timestamp, ident, dlc, data, flags, channel


#: Environment variable choosing the candump parser: "auto" (the default), "numba" (the compiled
#: scanner, can_bridge.candump_kernel) or "numpy" (vectorized passes per line layout). Both give
#: the same frames, problems and line numbers (tests/test_candump_engines.py).
ENGINE_ENV = "PALS_CANDUMP_PARSER"
ENGINES = ("auto", "numba", "numpy")
#: "auto" takes the scanner for inputs of at least this size [bytes] (once it is loaded in the
#: process: of at least AUTO_LOADED_BYTES). Loading numba and its compiled scanner from the cache
#: costs ~0.6 s CPU (numba's start-up imports scipy.linalg); the scanner saves ~3.5 ns per byte
#: of text against the numpy passes. build_report CPU on the bench machine, numba / numpy:
#: 127 MB 0.76 / 0.64 s, 170 MB 0.81 / 0.89 s, 255 MB 1.1 / 1.37 s, 765 MB (1 h) 2.3 / 3.9 s.
AUTO_MIN_BYTES = 160 << 20
AUTO_LOADED_BYTES = 1 << 20
_KERNEL_MODULE = None  # can_bridge.candump_kernel once imported; False: numba is not available


def candump_engine(engine: str | None = None, size_hint: int | None = None) -> str:
    """The parser a :class:`CandumpParser` built with these arguments uses ("numba" or "numpy").

    ``engine`` None: the environment's ``PALS_CANDUMP_PARSER``, else "auto": the scanner where
    numba imports and the input (``size_hint`` [bytes], None: unknown) is large enough.
    """
    return "numba" if _candump_kernel(engine, size_hint) is not None else "numpy"


def _candump_kernel(engine: str | None, size_hint: int | None = None):
    global _KERNEL_MODULE
    choice = (engine or os.environ.get(ENGINE_ENV) or "auto").strip().lower()
    if choice not in ENGINES:
        from analysis.errors import ConfigError

        raise ConfigError(f"{ENGINE_ENV}={choice!r}: expected one of {', '.join(ENGINES)}")
    if choice == "numpy":
        return None
    if choice == "auto":
        floor = AUTO_LOADED_BYTES if _KERNEL_MODULE else AUTO_MIN_BYTES
        if _KERNEL_MODULE is False or size_hint is None or size_hint < floor:
            return None
    if _KERNEL_MODULE is None:
        import gc

        # numba's start-up makes ~10^5 long-lived objects: the cyclic collector's passes over
        # them are wasted (~60 ms); it is off while numba loads and the scanner comes from the cache
        collecting = gc.isenabled()
        gc.disable()
        try:
            from can_bridge import candump_kernel

            candump_kernel.warm_up()
        except ImportError as exc:  # numba missing: the numpy passes read the same
            log.debug("candump scanner unavailable (%s): numpy parser", exc)
            _KERNEL_MODULE = False
        except Exception as exc:  # noqa: BLE001 - numba failed to compile or load the scanner
            log.warning("candump scanner failed to load (%s: %s): numpy parser",
                        type(exc).__name__, exc)
            _KERNEL_MODULE = False
        else:
            _KERNEL_MODULE = candump_kernel
        finally:
            if collecting:
                gc.enable()
    return _KERNEL_MODULE or None


class CandumpParser:
    """Incremental candump ``-L`` parser: feed byte chunks that end at line boundaries."""

    def __init__(self, stream: bool = False, engine: str | None = None,
                 size_hint: int | None = None) -> None:
        #: stream: frames are not accumulated; :meth:`take` hands out each fed chunk's frames
        self.stream = stream
        #: the compiled scanner module, or None: numpy passes (see :func:`candump_engine`;
        #: ``size_hint``: bytes of text to come, for "auto")
        self._kernel = _candump_kernel(engine, size_hint)
        self.engine = "numpy" if self._kernel is None else "numba"
        self._slow_scratch: tuple[np.ndarray, np.ndarray] | None = None
        self._pending: list[tuple] = []
        self._hints: list[tuple[int, int] | None] = []
        #: (frames earlier than the one before, frames at its time) of the frames the last
        #: :meth:`take` gave, when the scanner counted them; else None
        self.order_hint: tuple[int, int] | None = None
        self.layouts: list[_Layout] = []
        self.lines_seen = 0
        self.unparsed = 0
        self.problems: list[str] = []
        self.channel: str | None = None
        # Frames accumulate in arrays that grow geometrically (no list of chunks to
        # concatenate at the end: that would hold every frame twice at the peak).
        self._n = 0
        self._cap = 0
        self._cols: dict[str, np.ndarray] = {}

    def reserve(self, n_frames: int) -> None:
        """Make room for ``n_frames`` frames in all (e.g. estimated from the file size)."""
        if n_frames <= self._cap:
            return
        new = {"timestamp": np.empty(n_frames, np.float64),
               "arbitration_id": np.empty(n_frames, np.uint32),
               "dlc": np.empty(n_frames, np.uint8),
               "data": np.empty((n_frames, MAX_DLC), np.uint8),
               "flags": np.empty(n_frames, np.uint8)}
        for k, v in self._cols.items():
            new[k][: self._n] = v[: self._n]
        self._cols, self._cap = new, n_frames

    def _append(self, ts, ids, dlc, data, flags, order_hint=None) -> None:
        m = len(ts)
        if m == 0:
            return
        if self.stream:
            self._pending.append((ts, ids, dlc, data, flags))
            self._hints.append(order_hint)
            return
        if self._n + m > self._cap:
            self.reserve(max(self._n + m, int(self._cap * 1.5) + 1024))
        lo, hi = self._n, self._n + m
        c = self._cols
        c["timestamp"][lo:hi] = ts
        c["arbitration_id"][lo:hi] = ids
        c["dlc"][lo:hi] = dlc
        c["data"][lo:hi] = data
        c["flags"][lo:hi] = flags
        self._n = hi

    def _reject(self, line_no: int, line: bytes, reason: str) -> None:
        self.unparsed += 1
        if len(self.problems) < MAX_QUOTED_LINES:
            shown = line[:60].decode("ascii", errors="replace")
            self.problems.append(f"line {line_no}: cannot parse {shown!r} ({reason})")

    def feed(self, chunk: bytes) -> None:
        """Parse ``chunk`` (whole lines; a last line without newline is accepted)."""
        if not chunk:
            return
        if chunk[-1:] != b"\n":  # bytes or a memoryview of a reused buffer (streamed reads)
            chunk = bytes(chunk) + b"\n"
        if self._kernel is None:
            self._feed_numpy(chunk)
        elif len(chunk) <= _SCAN_FEED_LIMIT:
            self._feed_kernel(chunk)
        else:  # the scanner's output arrays are sized by its input: whole lines, 16 MiB a time
            text = bytes(chunk)
            lo = 0
            while lo < len(text):
                hi = text.rfind(b"\n", lo, lo + _SCAN_FEED_LIMIT) + 1
                if hi <= lo:  # one line longer than the limit
                    hi = text.index(b"\n", lo) + 1
                self._feed_kernel(text[lo:hi])
                lo = hi

    def _note_channel(self, chan: str | bytes) -> None:
        """The log's channel: that of its first frame (as ``Frames.from_messages``)."""
        if self.channel is None:
            self.channel = chan if isinstance(chan, str) else chan.decode("ascii", "replace")

    def _feed_kernel(self, chunk) -> None:
        """:meth:`feed` through the compiled scanner (``can_bridge.candump_kernel``), the lines
        it leaves through the per-line parser."""
        kern = self._kernel
        a = np.frombuffer(chunk, np.uint8)
        if a.flags.writeable:  # one compiled variant only (read-only input, as from bytes)
            a = a.view()
            a.flags.writeable = False
        n = a.size
        cap = n // 13 + 1  # a frame line has at least 13 bytes: "(0.0) c 080#\n"
        ts, ids = np.empty(cap), np.empty(cap, np.uint32)
        dlc, words, flags = np.empty(cap, np.uint8), np.empty(cap, np.uint64), np.empty(cap, np.uint8)
        scap = n // 2 + 1  # a non-empty line has at least 2 bytes
        if self._slow_scratch is None or self._slow_scratch[0].size < scap:
            self._slow_scratch = (np.empty(scap, np.int64), np.empty(scap, np.int64))
        slow_start, slow_at = self._slow_scratch
        nf, ns, nl, first, n_back, n_equal = kern.scan_lines(
            a, 0, n, kern.hex_table(), kern.pow10(), ts, ids, dlc, words, flags, slow_start, slow_at)
        first_line = self.lines_seen + 1
        self.lines_seen += nl
        ts, ids, dlc, words, flags = ts[:nf], ids[:nf], dlc[:nf], words[:nf], flags[:nf]
        slow_rows = []  # (frames of the scanner before it, parsed line)
        if ns:
            raw = chunk if isinstance(chunk, bytes) else bytes(chunk)
            cursor = [0, 0]  # (offset, newlines before it): line numbers counted once, forward

            def line_no(s: int) -> int:
                cursor[1] += raw.count(b"\n", cursor[0], s)
                cursor[0] = s
                return first_line + cursor[1]

            for s, at in zip(slow_start[:ns].tolist(), slow_at[:ns].tolist()):
                e = raw.index(b"\n", s)
                if e > s and raw[e - 1] == 13:
                    e -= 1
                line = raw[s:e]
                if not line.strip():
                    continue
                try:
                    slow_rows.append((at, _parse_line_slow(line)))
                except (ValueError, UnicodeDecodeError) as exc:
                    self._reject(line_no(s) if len(self.problems) < MAX_QUOTED_LINES else 0,
                                 line, str(exc).split("\n")[0])
        if self.channel is None:
            if slow_rows and (slow_rows[0][0] == 0 or first < 0):
                self._note_channel(slow_rows[0][1][5])
            elif first >= 0:
                raw = chunk if isinstance(chunk, bytes) else bytes(chunk)
                close = raw.index(b") ", first)
                self._note_channel(raw[close + 2: raw.index(b" ", close + 2)])
        data = words.view(np.uint8).reshape(-1, MAX_DLC)
        if slow_rows:
            m = len(slow_rows)
            total = nf + m
            dest = np.array([r[0] for r in slow_rows], np.int64) + np.arange(m)
            keep = np.ones(total, bool)
            keep[dest] = False
            merged = []
            for col in (ts, ids, dlc, data, flags):
                out = np.zeros((total,) + col.shape[1:], col.dtype)
                out[keep] = col
                merged.append(out)
            for j, (_at, (t, i, d, payload, f, _chan)) in enumerate(slow_rows):
                k = int(dest[j])
                merged[0][k], merged[1][k], merged[2][k], merged[4][k] = t, i, d, f
                merged[3][k, : len(payload)] = np.frombuffer(payload, np.uint8)
            ts, ids, dlc, data, flags = merged
        self._append(ts, ids, dlc, data, flags, None if slow_rows else (n_back, n_equal))

    def _feed_numpy(self, chunk) -> None:
        """:meth:`feed` with numpy passes per line layout (the fallback without numba)."""
        a = np.frombuffer(chunk, np.uint8)
        ends = np.flatnonzero(a == 10)
        starts = np.empty_like(ends)
        starts[0] = 0
        starts[1:] = ends[:-1] + 1
        first_line = self.lines_seen + 1
        self.lines_seen += len(ends)
        cr = a[np.maximum(ends - 1, 0)] == 13
        if cr.any():
            ends = ends - (cr & (ends > starts))
        lengths = ends - starts
        keep = lengths > 0  # python-can skips empty lines too
        line_index = None  # line number - first_line of each kept line, when lines were dropped
        if not keep.all():
            line_index = np.flatnonzero(keep)
            starts, lengths = starts[keep], lengths[keep]
        n = len(starts)
        if n == 0:
            return
        out = None  # (ts, ids, dlc, data, flags, done), allocated once a chunk needs merging
        first_chan: tuple[int, bytes | str] | None = None  # (line, channel) of the first frame
        pending = np.arange(n)
        # numpy passes, one per line layout; a new layout is learned from the first pending line
        # that has a recognisable, not yet known layout
        for attempt in range(8):
            if pending.size == 0:
                break
            if attempt >= len(self.layouts):
                if pending.size < 64 and attempt > 0:
                    break  # a handful of odd lines: per-line parser
                lay = None
                for k in pending[:16].tolist():
                    s = int(starts[k])
                    cand = _Layout.of(bytes(a[s: s + int(lengths[k])]))
                    if cand is not None and cand not in self.layouts:
                        lay = cand
                        break
                if lay is None:
                    break
                self.layouts.append(lay)
            lay = self.layouts[attempt]
            width = lay.width
            padded = np.concatenate([a, np.zeros(width, np.uint8)])
            # Bytes past a line's end belong to the next line: every column up to '#' is
            # checked against a fixed character, and the newline never matches one, so a short
            # line fails; data columns past the end are masked by the line length.
            rows = np.lib.stride_tricks.sliding_window_view(padded, width)[starts[pending]]
            ok, t, i, d, dd, f = _parse_layout(rows, lengths[pending], lay)
            if out is None and attempt == 0 and ok.all():
                # the usual case: one layout for the whole chunk, no merging
                self._note_channel(lay.chan)
                self._append(t, i, d, dd, f)
                return
            if out is None:
                out = (np.zeros(n), np.zeros(n, np.uint32), np.zeros(n, np.uint8),
                       np.zeros((n, MAX_DLC), np.uint8), np.zeros(n, np.uint8), np.zeros(n, bool))
            sel = pending[ok]
            for dst, src in zip(out, (t, i, d, dd, f)):
                dst[sel] = src[ok]
            out[5][sel] = True
            if sel.size and (first_chan is None or sel[0] < first_chan[0]):
                first_chan = (int(sel[0]), lay.chan)
            pending = pending[~ok]
        if out is None:
            out = (np.zeros(n), np.zeros(n, np.uint32), np.zeros(n, np.uint8),
                   np.zeros((n, MAX_DLC), np.uint8), np.zeros(n, np.uint8), np.zeros(n, bool))
        ts, ids, dlc, data, flags, done = out
        for k in pending.tolist():
            s = int(starts[k])
            line = bytes(a[s: s + int(lengths[k])])
            if not line.strip():
                continue
            line_no = first_line + (k if line_index is None else int(line_index[k]))
            try:
                t, i, d, payload, f, chan = _parse_line_slow(line)
            except (ValueError, UnicodeDecodeError) as exc:
                self._reject(line_no, line, str(exc).split("\n")[0])
                continue
            ts[k], ids[k], dlc[k], flags[k] = t, i, d, f
            data[k, : len(payload)] = np.frombuffer(payload, np.uint8)
            done[k] = True
            if first_chan is None or k < first_chan[0]:
                first_chan = (k, chan)
        if first_chan is not None:
            self._note_channel(first_chan[1])
        if not done.all():
            ts, ids, dlc, data, flags = ts[done], ids[done], dlc[done], data[done], flags[done]
        self._append(ts, ids, dlc, data, flags)

    def take(self) -> Frames:
        """The frames fed since the last call (stream mode), in order."""
        parts, self._pending = self._pending, []
        hints, self._hints = self._hints, []
        self.order_hint = hints[0] if len(hints) == 1 else None
        chan = self.channel or "can0"
        if not parts:
            return Frames.empty(chan)
        if len(parts) == 1:
            return Frames(*parts[0], chan)
        return Frames(*(np.concatenate([p[k] for p in parts]) for k in range(5)), chan)

    def result(self) -> ParsedLog:
        if self._n == 0:
            frames = Frames.empty(self.channel or "can0")
        else:
            c = self._cols
            if self._n < self._cap:  # give back the unused tail (a copy only if > 10 % spare)
                keep = (lambda a: a[: self._n].copy()) if self._cap > 1.1 * self._n else \
                    (lambda a: a[: self._n])
                c = {k: keep(v) for k, v in c.items()}
            frames = Frames(c["timestamp"], c["arbitration_id"], c["dlc"], c["data"], c["flags"],
                            self.channel or "can0")
        return ParsedLog(frames, self.unparsed, list(self.problems))


def parse_candump_bytes(text: bytes, engine: str | None = None) -> ParsedLog:
    """Parse candump ``-L`` text held in memory (``engine``: see :func:`candump_engine`)."""
    parser = CandumpParser(engine=engine, size_hint=len(text))
    parser.feed(text)
    return parser.result()


def read_candump(path: str | Path, chunk_bytes: int | None = None,
                 engine: str | None = None) -> ParsedLog:
    """Parse a candump ``-L`` file chunk by chunk (memory stays ~ a few times ``chunk_bytes``
    plus the frame arrays; ``engine``: see :func:`candump_engine`)."""
    parser = CandumpParser(engine=engine, size_hint=os.path.getsize(path))
    chunk_bytes = chunk_bytes or (SCAN_CHUNK_BYTES if parser.engine == "numba" else CHUNK_BYTES)
    tail = b""
    with open(path, "rb") as fh:
        first = True
        while True:
            block = fh.read(chunk_bytes)
            if not block:
                break
            if first:  # frames ~ file size / line length of the first block, +2 %
                first = False
                lines = block.count(b"\n") or 1
                size = os.fstat(fh.fileno()).st_size
                parser.reserve(int(size / (len(block) / lines) * 1.02) + 16)
            block = tail + block
            cut = block.rfind(b"\n") + 1
            if cut == 0:
                tail = block
                continue
            tail = block[cut:]
            parser.feed(block[:cut])
    parser.feed(tail)
    return parser.result()


#: Digits of whole seconds candump -L writes at least (``(%010lu.%06lu)``, can-utils candump.c).
CANDUMP_SECONDS_DIGITS = 10


def write_candump(frames: Frames, path: str | Path) -> None:
    """Write the lines can-utils' ``candump -L`` writes: ``(SSSSSSSSSS.UUUUUU) chan ID#DATA``.

    Whole seconds zero-padded to 10 digits, microseconds (rounded as ``%f`` rounds), 3 / 8 upper
    hex digits for 11- / 29-bit identifiers, upper-case payload, ``R`` (``R<dlc>``) for remote
    frames, no direction column (candump adds one only with ``-x``). The bridge's logger writes
    the same lines one at a time (:class:`CandumpWriter`).

    Vectorized: every line is laid out in fixed slots of a byte matrix and the unused slots
    are dropped in one boolean compaction.
    """
    path = Path(path)
    with open(path, "wb") as fh:
        for lo in range(0, len(frames), 1 << 20):
            fh.write(_candump_bytes(frames.take(slice(lo, lo + (1 << 20)))))


def candump_line(timestamp: float, channel: str, arbitration_id: int, data: bytes = b"", *,
                 dlc: int | None = None, is_extended_id: bool = False,
                 is_remote_frame: bool = False, is_error_frame: bool = False) -> str:
    """One ``candump -L`` line (with its newline), the form of :func:`write_candump`."""
    sign = "-" if timestamp < 0 else ""
    # '%0*.6f' pads the whole seconds with zeros; the rounding is '%f''s (of the exact value)
    stamp = f"{sign}{abs(timestamp):0{CANDUMP_SECONDS_DIGITS + 7}.6f}"
    if is_error_frame:
        return f"({stamp}) {channel} {CAN_ERR_FLAG | CAN_ERR_BUSERROR:08X}#\n"
    ident = f"{arbitration_id:08X}" if is_extended_id else f"{arbitration_id:03X}"
    if is_remote_frame:
        n = len(data) if dlc is None else dlc
        return f"({stamp}) {channel} {ident}#R{n if n else ''}\n"
    return f"({stamp}) {channel} {ident}#{bytes(data).hex().upper()}\n"


class CandumpWriter:
    """candump ``-L`` text written message by message: a python-can listener
    (``on_message_received``, ``stop``, ``file``) with the lines of :func:`write_candump`.

    ``channel``: the interface name of a message without one (an integer channel n is
    written ``can<n>``, as python-can's CanutilsLogWriter writes it).
    """

    def __init__(self, path: str | Path, channel: str = "can0"):
        self.channel = channel
        self.file = open(path, "w", encoding="ascii", newline="\n")

    def on_message_received(self, msg) -> None:
        channel = self.channel if msg.channel is None else msg.channel
        if isinstance(channel, int) or str(channel).isdigit():
            channel = f"can{channel}"
        self.file.write(candump_line(
            msg.timestamp or 0.0, str(channel), msg.arbitration_id, bytes(msg.data or b""),
            dlc=msg.dlc, is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
            is_error_frame=msg.is_error_frame))

    def stop(self) -> None:
        if not self.file.closed:
            self.file.close()


def _candump_bytes(frames: Frames) -> bytes:
    n = len(frames)
    if n == 0:
        return b""
    hexd = np.frombuffer(b"0123456789ABCDEF", np.uint8)
    chan = np.frombuffer(frames.channel.encode("ascii"), np.uint8)
    # '%f' of the timestamp: whole seconds and microseconds as integers. ts - floor(ts) is
    # exact; its scaling by 1e6 is not, so values within 1e-6 us of a rounding boundary are
    # formatted by Python's '%f' itself (correct rounding of the exact binary value).
    ts = frames.timestamp
    neg = ts < 0
    mag = np.abs(ts)
    whole_f = np.floor(mag)
    scaled = (mag - whole_f) * 1e6
    frac = np.floor(scaled + 0.5)
    whole = whole_f.astype(np.int64)
    carry = frac >= 1_000_000
    whole[carry] += 1
    frac[carry] = 0
    frac = frac.astype(np.int64)
    for k in np.flatnonzero(np.abs(scaled - np.floor(scaled) - 0.5) < 1e-6).tolist():
        w, f = (f"{mag[k]:f}").split(".")
        whole[k], frac[k] = int(w), int(f)
    int_digits = 19  # 10**18 is the largest power of ten in int64
    pow10 = 10 ** np.arange(int_digits - 1, -1, -1, dtype=np.int64)
    idig = (whole[:, None] // pow10[None, :]) % 10
    n_int = np.maximum(1 + (whole[:, None] >= pow10[None, :-1]).sum(axis=1),
                       CANDUMP_SECONDS_DIGITS)  # zero-padded as candump pads
    fdig = (frac[:, None] // (10 ** np.arange(5, -1, -1, dtype=np.int64))[None, :]) % 10
    err = (frames.flags & FLAG_ERROR) != 0
    wide = ((frames.flags & FLAG_EXTENDED) != 0) | err
    rtr = (frames.flags & FLAG_REMOTE) != 0
    ids = np.where(err, CAN_ERR_FLAG | CAN_ERR_BUSERROR, frames.arbitration_id).astype(np.int64)
    id_nib = (ids[:, None] >> np.arange(28, -4, -4, dtype=np.int64)[None, :]) & 15
    data_nib = np.empty((n, 16), np.int64)
    data_nib[:, 0::2] = frames.data >> 4
    data_nib[:, 1::2] = frames.data & 15

    cols: list[np.ndarray] = []
    keep: list[np.ndarray] = []

    def put(values, mask=True):
        values = np.asarray(values, np.uint8)
        if values.ndim == 0:
            values = np.full((n, 1), values, np.uint8)
        elif values.ndim == 1:
            values = np.broadcast_to(values[None, :], (n, len(values)))
        cols.append(values)
        keep.append(np.broadcast_to(np.asarray(mask).reshape(n if np.ndim(mask) else 1, -1),
                                    values.shape))

    put(ord("("))
    put(ord("-"), neg)
    put((idig + 48).astype(np.uint8), np.arange(int_digits)[None, :] >= (int_digits - n_int)[:, None])
    put(ord("."))
    put((fdig + 48).astype(np.uint8))
    put(np.frombuffer(b") ", np.uint8))
    if chan.size:
        put(chan)
    put(ord(" "))
    put(hexd[id_nib], np.where(wide[:, None], True, np.arange(8)[None, :] >= 5))
    put(ord("#"))
    put(ord("R"), rtr)
    put(frames.dlc[:, None] + np.uint8(48), rtr & (frames.dlc > 0))  # "R3": remote, DLC 3
    put(hexd[data_nib], ~rtr[:, None] & (np.arange(16)[None, :] < 2 * frames.dlc[:, None]))
    put(ord("\n"))
    matrix = np.concatenate(cols, axis=1)
    mask = np.concatenate([np.broadcast_to(k, c.shape) for k, c in zip(keep, cols)], axis=1)
    return matrix[mask].tobytes()


# --------------------------------------------------------------------------- python-can formats

def _blf_complete_length(path: Path) -> tuple[int, int]:
    """(bytes up to the end of the last complete BLF object, file size)."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(8)
        if len(head) < 8 or head[:4] != b"LOGG":
            raise LogFormatError(f"{path}: not a BLF file (no LOGG signature)")
        (header_size,) = struct.unpack_from("<I", head, 4)
        pos = header_size
        while pos + 16 <= size:
            fh.seek(pos)
            obj = fh.read(16)
            if obj[:4] != b"LOBJ":
                break
            (obj_size,) = struct.unpack_from("<I", obj, 8)
            if obj_size < 16:
                break
            end = pos + obj_size + obj_size % 4
            if end > size + obj_size % 4 or pos + obj_size > size:
                break
            pos = min(end, size)
    return pos, size


#: Largest decompressed BLF container accepted [bytes] (writers use 128 KiB; a zlib bomb stops here).
BLF_MAX_CONTAINER_BYTES = 64 << 20


def _blf_first_bad_container(path: Path, end: int) -> tuple[int, str] | None:
    """(offset, reason) of the first object container, before byte ``end``, that python-can's
    BLFReader must not see, else None.

    Its inner-object loop never advances past an object whose size is below the 16-byte object
    header (size 0: the same object forever, a hang that fills memory; found by atheris), and
    it decompresses a container without bound. This walks the inner objects the way it does
    (objects may continue into the next container) and stops at the first such container.
    """
    with open(path, "rb") as fh:
        head = fh.read(8)
        pos = struct.unpack_from("<I", head, 4)[0] if len(head) >= 8 else end
        tail = b""
        while pos + 16 <= end:
            fh.seek(pos)
            obj = fh.read(16)
            (obj_size,) = struct.unpack_from("<I", obj, 8)
            (obj_type,) = struct.unpack_from("<I", obj, 12)
            if obj_size < 16:
                break  # _blf_complete_length ends the file here
            body = fh.read(obj_size - 16)
            here = pos
            pos += obj_size + obj_size % 4
            if obj_type != 10 or len(body) < 16:  # LOG_CONTAINER (method u16, 6 pad, size u32 ...)
                continue
            (method,) = struct.unpack_from("<H", body, 0)
            if method == 0:
                data = body[16:]
            elif method == 2:
                z = zlib.decompressobj()
                try:
                    data = z.decompress(body[16:], BLF_MAX_CONTAINER_BYTES)
                except zlib.error as exc:
                    return here, f"container does not decompress: {exc}"
                if z.unconsumed_tail:
                    return here, f"container inflates beyond {BLF_MAX_CONTAINER_BYTES} bytes"
            else:
                continue  # python-can skips unknown compression methods itself
            data = tail + data
            i = 0
            while True:
                j = data.find(b"LOBJ", i, i + 8)
                if j < 0:
                    break  # python-can stops (or raises) here: no hang
                if j + 16 > len(data):
                    i = j
                    break
                (size,) = struct.unpack_from("<I", data, j + 8)
                if size < 16:
                    return here, f"an object declares {size} bytes, less than its header"
                if j + size > len(data):
                    i = j
                    break
                i = j + size
            tail = data[i:]
    return None


def _read_blf(path: Path) -> tuple[Iterable, list[str]]:
    import io

    import can

    complete, size = _blf_complete_length(path)
    problems = []
    bad = _blf_first_bad_container(path, complete)
    if bad is not None:
        complete = bad[0]
        problems.append(f"{path}: corrupt BLF object container at byte {bad[0]} ({bad[1]}): "
                        f"reading stopped there, {size - bad[0]} bytes ignored")
    with open(path, "rb") as fh:
        head = fh.read(32)
    declared = struct.unpack_from("<Q", head, 16)[0] if len(head) >= 24 else 0  # file size
    if complete == size and declared > size:
        # cut exactly at a container boundary: only the header's file size tells (bench/fuzz)
        problems.append(f"{path}: truncated BLF, the header gives {declared} bytes, the file has "
                        f"{size}: the containers after byte {size} are lost")
    if complete < size:
        if bad is None:
            problems.append(f"{path}: truncated BLF, {size - complete} bytes after the last "
                            f"complete object container ignored")
        with open(path, "rb") as fh:
            buf = io.BytesIO(fh.read(complete))
        return can.BLFReader(buf), problems
    return can.BLFReader(str(path)), problems


def _read_python_can(path: Path) -> ParsedLog:
    import can

    suffix = path.suffix.lower()
    problems: list[str] = []
    try:
        if suffix == ".blf":
            reader, problems = _read_blf(path)
        elif suffix == ".asc":
            reader = can.ASCReader(str(path), relative_timestamp=False)
        elif suffix == ".trc":
            reader = can.TRCReader(str(path))
        elif suffix == ".mf4":
            if can.io.mf4.asammdf is None:
                raise LogFormatError(f"{path}: reading MF4 needs asammdf (pip install asammdf)")
            reader = can.MF4Reader(str(path))
        else:  # pragma: no cover - registry guards this
            raise LogFormatError(f"{path}: no reader for {suffix}")
    except LogFormatError:
        raise
    except Exception as exc:  # python-can raises assorted errors on foreign files
        raise LogFormatError(f"{path}: cannot open as {suffix} log: {exc}") from None
    messages = []
    skipped_fd = 0
    bad_dlc = 0
    bad_field = 0
    try:
        for msg in reader:
            if msg.is_fd or len(msg.data or b"") > MAX_DLC:
                skipped_fd += 1
                continue
            if not (msg.is_remote_frame or msg.is_error_frame) and msg.dlc != len(msg.data or b""):
                # a corrupt line/object: its DLC and its data disagree (python-can keeps both;
                # found by bench/fuzz: TRC "3" with 8 data bytes decoded as an 8-byte frame)
                bad_dlc += 1
                continue
            if not (0 <= msg.arbitration_id <= (0x1FFFFFFF if msg.is_extended_id else 0x7FF)) \
                    or not np.isfinite(msg.timestamp):
                # python-can's text readers take any hex number as identifier (atheris: a
                # 180-bit TRC identifier overflowed the uint32 column) and any float as time
                bad_field += 1
                continue
            messages.append(msg)
    except Exception as exc:  # a corrupt object mid-file: keep what came before it
        problems.append(f"{path}: read stopped after {len(messages)} frames: "
                        f"{type(exc).__name__}: {exc}")
    finally:
        try:
            reader.stop()
        except Exception:  # noqa: BLE001 - closing a half-read file must not hide the data
            pass
    unparsed = 0
    if skipped_fd:
        unparsed = skipped_fd
        problems.append(f"{skipped_fd} CAN FD frames skipped (the rig bus is classic CAN)")
    if bad_dlc:
        unparsed += bad_dlc
        problems.append(f"{bad_dlc} frames whose DLC disagrees with their number of data bytes "
                        f"skipped")
    if bad_field:
        unparsed += bad_field
        problems.append(f"{bad_field} frames with an identifier out of range or a timestamp "
                        f"that is not a finite number skipped")
    return ParsedLog(Frames.from_messages(messages), unparsed, problems)


def _write_python_can(frames: Frames, path: Path, name: Path | None = None) -> None:
    import can

    suffix = path.suffix.lower()
    first = float(frames.timestamp[0]) if len(frames) else 0.0
    if suffix == ".asc":
        # The ASC header holds the start time to the millisecond: anchor the (microsecond)
        # relative timestamps on a whole millisecond so absolute times survive the round trip.
        start = np.floor(first * 1000) / 1000
        writer = dated_asc_writer(path, start)
        writer.log_event("pals convert", timestamp=start)
    elif suffix == ".blf":
        writer = can.BLFWriter(str(path), channel=1)  # dated from its first frame
    elif suffix == ".trc":
        writer = can.TRCWriter(str(path), channel=1)  # dated from its first frame
        # the header names the file; a conversion writes a temporary one first
        writer.filepath = str(Path(name or path).resolve())
    elif suffix == ".mf4":
        if can.io.mf4.asammdf is None:
            raise LogFormatError(f"{path}: writing MF4 needs asammdf (pip install asammdf)")
        writer = dated_mf4_writer(path, first)
    else:  # pragma: no cover
        raise LogFormatError(f"{path}: no writer for {suffix}")
    try:
        for msg in frames.to_messages():
            msg.channel = None if suffix != ".mf4" else msg.channel
            writer.on_message_received(msg)
    finally:
        writer.stop()


def dated_asc_writer(path: str | Path, start_s: float, channel: int = 1):
    """python-can's ASCWriter whose ``date`` line is ``start_s`` [s, Unix time] (python-can's
    is the moment the file is opened); its ``Begin Triggerblock`` is dated from the first
    frame or event, as python-can dates it."""
    import can

    class DatedASCWriter(can.ASCWriter):
        def __init__(self, file, **kwargs):
            self._date_line = datetime.fromtimestamp(start_s)  # local time, as python-can's
            super().__init__(file, **kwargs)

        def _format_header_datetime(self, dt: datetime) -> str:
            # called first for the date line (from __init__), then for the trigger block
            date, self._date_line = self._date_line, None
            return super()._format_header_datetime(date or dt)

    return DatedASCWriter(str(path), channel=channel)


def dated_mf4_writer(path: str | Path, start_s: float):
    """python-can's MF4Writer with its header start time at ``start_s`` [s, Unix time].

    python-can's sets the header to the moment the file is opened and stores every frame's
    time relative to it; a log recorded earlier then reads (in asammdf, against the header)
    at large negative times. The header start and the writer's time origin are set together,
    as asammdf's author advises (python-can's GitHub thread "Dealing with negative timestamps -
    MF4Writer").
    """
    import can

    writer = can.MF4Writer(str(path))
    writer._mdf.header.start_time = datetime.fromtimestamp(start_s, timezone.utc)
    writer._start_time = writer.last_timestamp = start_s
    return writer


#: suffix -> (reader, writer, description)
FORMATS: dict[str, tuple[Callable[[Path], ParsedLog], Callable[[Frames, Path, Path | None], None],
                         str]] = {
    ".log": (lambda p: read_candump(p), lambda f, p, name=None: write_candump(f, p),
             "candump -L text"),
    ".asc": (_read_python_can, _write_python_can, "Vector ASCII"),
    ".blf": (_read_python_can, _write_python_can, "Vector binary logging format"),
    ".trc": (_read_python_can, _write_python_can, "PEAK trace"),
    ".mf4": (_read_python_can, _write_python_can, "ASAM MDF 4 bus logging (needs asammdf)"),
}


def _check_input(path: Path) -> str:
    if not path.exists():
        raise LogFormatError(f"{path}: no such file")
    if path.is_dir():
        raise LogFormatError(f"{path}: is a directory, not a CAN log")
    if not stat.S_ISREG(path.stat().st_mode):
        # a FIFO or device would block open()/read() forever (found by bench/fuzz)
        raise LogFormatError(f"{path}: not a regular file (FIFO, socket or device), not a CAN log")
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise LogFormatError(f"{path}: unknown CAN log format {suffix or '(no suffix)'!r}; "
                             f"known: {', '.join(FORMATS)}")
    return suffix


def read_frames(path: str | Path) -> ParsedLog:
    """Every classic CAN frame of the log at ``path`` (format by suffix)."""
    path = Path(path)
    suffix = _check_input(path)
    try:
        parsed = FORMATS[suffix][0](path)
    except PermissionError:
        raise LogFormatError(f"{path}: permission denied") from None
    for p in parsed.problems:
        log.warning(p)
    if parsed.unparsed_lines > len(parsed.problems) and suffix == ".log":
        log.warning("%s: %d lines did not parse in all", path, parsed.unparsed_lines)
    return parsed


def write_frames(frames: Frames, path: str | Path, *, name: str | Path | None = None) -> None:
    """Write ``frames`` to ``path`` in the format of its suffix. ``name``: the file name a
    header gives (TRC names its file), when ``path`` is a temporary file renamed to it."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise LogFormatError(f"{path}: unknown CAN log format {suffix or '(no suffix)'!r}; "
                             f"known: {', '.join(FORMATS)}")
    if path.is_dir():
        raise LogFormatError(f"{path}: is a directory")
    FORMATS[suffix][1](frames, path, None if name is None else Path(name))


@dataclass
class DecodedCanLog:
    """A CAN log decoded through the DBC.

    ``messages``: message name -> {"time_s": absolute timestamps [s] as in the log, signal:
    values in the DBC's SI units}. ``counts``: "total" frames read, of which "decoded",
    "unknown_id" (identifier not in the DBC), "bad_length" (wrong data length for the
    identifier), "non_data" (remote/error frames); and "unparsed_lines" (text lines or file
    records that are no frame at all, not part of "total"). ``problems``: one human-readable
    line per problem. ``start_time_s``: first frame's timestamp [s]. ``raw``: the frames
    (None when read with ``keep_raw=False``). ``spans``: see the field.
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


def read_can_log(path: str | Path, *, dbc=None, keep_raw: bool = True,
                 signals: Iterable[str] | None = None) -> DecodedCanLog:
    """Read and decode a rig CAN log (``.log``, ``.asc``, ``.blf``, ``.trc``, ``.mf4``).

    ``dbc``: a cantools Database or DBC path (default: the project's ``pals_rig.dbc``).
    ``keep_raw=False``: the frames are not needed (``raw`` is None); a candump log is then
    parsed and decoded chunk by chunk into per-message arrays, so the frames of the whole log
    are never held at once (peak memory ~ the decoded signals; same result, see
    :func:`_read_candump_streamed`). ``signals``: decode only these signal names; a message
    with none of them is left out of ``messages`` (its frames are in ``spans``); None: all.
    ``messages`` are in the DBC's order (:func:`can_bridge.decode.message_order`) either way.
    Raises LogFormatError for a missing file, a directory, an unknown suffix, a log without
    frames or without a single frame of the DBC.
    """
    path = Path(path)
    # the default layout comes without importing cantools (pals_rig_layout.json)
    db = dbc if hasattr(dbc, "messages") else load_layout(dbc)
    wanted = None if signals is None else set(signals)
    if not keep_raw and _check_input(path) == ".log":
        streamed = _read_candump_streamed(path, db, wanted)
        if streamed is not None:
            return streamed
    if wanted is not None:
        db_full = db
    parsed = read_frames(path)
    frames = parsed.frames
    _require_frames(path, len(frames), parsed.unparsed_lines, parsed.problems)
    if wanted is None:
        result = decode_frames(frames, db)
    else:
        msgs, stats = decode_frames_stats(frames, db_full, wanted)
        result = DecodeResult(msgs, dict(stats.counts), stats.problems(db_full))
    _require_rig_frames(path, len(frames), result.counts["decoded"])
    counts = dict(result.counts)
    counts["unparsed_lines"] = parsed.unparsed_lines
    problems = _parse_problems(parsed.unparsed_lines, parsed.problems)
    problems += result.problems
    problems += _order_problems(path, frames)
    dbm = {m.name: m for m in db.messages}
    spans = {name: (int(sigs["time_s"].size), float(np.max(sigs["time_s"])),
                    tuple(sg.name for sg in dbm[name].signals) if name in dbm else tuple(sigs))
             for name, sigs in result.messages.items() if sigs["time_s"].size}
    messages = result.messages
    if wanted is not None:  # as the streamed read: a message without a wanted signal is counted
        messages = {name: sigs for name, sigs in messages.items() if len(sigs) > 1}
    return DecodedCanLog(messages, counts, problems, float(frames.timestamp[0]),
                         frames if keep_raw else None, spans)


def _require_frames(path: Path, total: int, unparsed: int, parse_problems: list[str]) -> None:
    """``LogFormatError`` for a log with no CAN frame at all (naming the first unparsed line)."""
    if total == 0:
        why = f" ({unparsed} lines did not parse)" if unparsed else ""
        first = f": {parse_problems[0]}" if parse_problems else ""
        raise LogFormatError(f"{path}: no CAN frames in the log{why}{first}")


def _require_rig_frames(path: Path, total: int, decoded: int) -> None:
    if decoded == 0:
        raise LogFormatError(f"{path}: no rig frames: none of its {total} frames has an "
                             f"identifier and length of the rig CAN schema")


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
        out.append(f"{path}: {back.size} frames have a timestamp earlier than the frame before "
                   f"them (first: frame {k + 1} at {t[k]:.6f} s after {t[k - 1]:.6f} s)")
    if len(t) > 1:
        # Exact repeats share a timestamp. In a time-ordered log those are runs of equal
        # timestamps, usually none: only their frames are sorted and compared (a full lexsort
        # of an 18 M-frame log would cost as much as parsing it).
        words = frames.data.view("<u8").reshape(-1)
        if back.size:
            cand = np.arange(len(t))
        else:
            eq = np.flatnonzero(np.diff(t) == 0)
            cand = np.unique(np.concatenate([eq, eq + 1])) if eq.size else eq
        n_dup = 0
        if cand.size > 1:
            ct, cid, cdlc, cw = (t[cand], frames.arbitration_id[cand], frames.dlc[cand],
                                 words[cand])
            order = np.lexsort((cw, cdlc, cid, ct))
            ct, cid, cdlc, cw = ct[order], cid[order], cdlc[order], cw[order]
            same = ((np.diff(ct) == 0) & (np.diff(cid) == 0) & (np.diff(cdlc) == 0)
                    & (np.diff(cw) == 0))
            n_dup = int(np.count_nonzero(same))
        if n_dup:
            out.append(f"{path}: {n_dup} frames repeat an earlier frame exactly (same time, "
                       f"identifier and data)")
    return out



def _count_repeats(t, ids, dlc, words) -> int:
    """Frames equal (time, identifier, length, payload) to another frame of the arrays."""
    if t.size < 2:
        return 0
    order = np.lexsort((words, dlc, ids, t))
    t, ids, dlc, words = t[order], ids[order], dlc[order], words[order]
    same = ((np.diff(t) == 0) & (np.diff(ids) == 0) & (np.diff(dlc) == 0)
            & (np.diff(words) == 0))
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
        cand = np.unique(np.concatenate([eq, eq + 1])) if eq.size else eq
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
        return [f"{path}: {self.n_dup} frames repeat an earlier frame exactly (same time, "
                f"identifier and data)"]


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
                cols[sig][lo: lo + m] = v
            self.n[name] = lo + m

    def result(self, names: list[str]) -> dict[str, dict[str, np.ndarray]]:
        """The arrays, messages in the order of ``names`` (the DBC's, as one pass gives)."""
        out = {}
        for name in sorted(self.cols, key=names.index):
            cols = self.cols[name]
            n = self.n[name]
            # give back the unused tail; a copy (one column at a time) only if > 10 % spare
            out[name] = {sig: (v[:n].copy() if len(v) > 1.1 * n else v[:n])
                         for sig, v in cols.items()}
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
            got = fh.readinto(view[k: k + chunk_bytes])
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


def _read_candump_streamed(path: Path, db, signals: set[str] | None,
                           chunk_bytes: int | None = None) -> DecodedCanLog | None:
    """:func:`read_can_log` of a candump file without holding its frames: each chunk of text is
    parsed, checked for order and repeats, and decoded into the growing per-message arrays.

    Returns the same counts, problems (in the same order) and messages as the one-piece path;
    None when the log has frames out of time order (the caller reads it in one piece).
    """
    size = os.path.getsize(path)
    parser = CandumpParser(stream=True, size_hint=size)
    chunk_bytes = chunk_bytes or (SCAN_CHUNK_BYTES if parser.engine == "numba" else CHUNK_BYTES)
    order = _StreamOrder()
    stats = DecodeStats()
    columns = _Columns(partial=signals is not None)
    first_ts: float | None = None
    per_line = [0.0]  # mean line length [bytes] of the first block, for the estimates
    chunk_frames = [0]  # frames of the chunk being decoded

    def estimate(m_in_chunk: int) -> int:
        # the message's share of the chunk's frames, over the whole file, +2 %
        frames_total = size / max(per_line[0], 1.0)
        share = m_in_chunk / max(chunk_frames[0], 1)
        return int(share * frames_total * 1.02) + 4096

    def process(frames: Frames, hint) -> None:
        nonlocal first_ts
        if len(frames) == 0:
            return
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
            if order.back:
                break
    finally:
        blocks.close()
    if order.back:
        log.debug("%s: frames out of time order: read in one piece", path)
        return None

    # as read_frames: the parse problems are logged as they are found
    for p in parser.problems:
        log.warning(p)
    if parser.unparsed > len(parser.problems):
        log.warning("%s: %d lines did not parse in all", path, parser.unparsed)
    total = stats.counts["total"]
    _require_frames(path, total, parser.unparsed, parser.problems)
    _require_rig_frames(path, total, stats.counts["decoded"])
    counts = dict(stats.counts)
    counts["unparsed_lines"] = parser.unparsed
    problems = _parse_problems(parser.unparsed, parser.problems)
    decode_problems = stats.problems(db)
    for p in decode_problems:
        log.info(p)
    problems += decode_problems
    problems += order.problems(path)
    names = [m.name for m in message_order(db)]
    dbm = {m.name: m for m in db.messages}
    spans = {name: (columns.n[name], columns.t_max[name],
                    tuple(sg.name for sg in dbm[name].signals))
             for name in sorted(columns.n, key=names.index)}
    return DecodedCanLog(columns.result(names), counts, problems, float(first_ts), None, spans)
