"""candump ``-L`` text (``.log``) read: :class:`CandumpParser`, :func:`read_candump`.

Large inputs are scanned by a numba-compiled scanner (:mod:`can_bridge.logfiles.candump_kernel`,
4 MiB at a time), others (or without numba) by numpy passes per line layout
(:mod:`can_bridge.logfiles.candump_layout`, 1 MiB at a time); ``PALS_CANDUMP_PARSER`` chooses
(:func:`candump_engine`). Lines either leaves go through :func:`parse_line` (python-can's
rules); lines that do not parse are counted and quoted with their line numbers, never fatal
while good frames remain. Timestamps are seconds as the log has them, or (``exact_times``)
seconds after the whole second of the first frame, exact to the text's last digit. Each frame's
channel is kept as a code (``ParsedLog.channels``).
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import numpy as np

from can_bridge.decode import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, FLAG_TX, MAX_DLC, Frames
from can_bridge.logfiles.candump_layout import (
    CAN_ERR_BUSERROR,
    CAN_ERR_FLAG,
    Layout,
    parse_layout,
)
from can_bridge.logfiles.parsed import MAX_QUOTED_LINES, ParsedLog

log = logging.getLogger(__name__)

#: Bytes of candump text parsed per numpy pass (bounds memory on multi-GB logs).
CHUNK_BYTES = 1 << 20
#: The same for the compiled scanner: its block is decoded at once, and the decoder's per-call
#: overhead is paid per block (25 k frames: 28 ns/frame; 100 k: 20 ns/frame, bench machine).
SCAN_CHUNK_BYTES = 4 << 20
_SCAN_FEED_LIMIT = 16 << 20  # larger inputs are scanned in parts (its arrays: ~10x the input)


def parse_line(line: bytes, origin_s: int = 0):
    """One candump ``-L`` line the way python-can's CanutilsLogReader reads it.

    Returns (timestamp, id, dlc, data bytes, flags, channel) or raises ValueError with a reason.
    ``origin_s``: whole seconds subtracted from the timestamp (exactly, for ``DIGITS.DIGITS``).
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
    if origin_s:
        timestamp = _after_origin(ts_text[1:-1], timestamp, origin_s)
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


def _after_origin(text: str, value: float, origin_s: int) -> float:
    """``text`` (whose float is ``value``) minus ``origin_s`` [s]: for ``DIGITS.DIGITS`` in
    integers, then one division, as the scanner and the numpy passes compute it."""
    whole, dot, frac = text.partition(".")
    if dot and whole.isdigit() and frac.isdigit() and len(whole) + len(frac) <= 18:
        ticks = int(whole + frac)
        if ticks <= 1 << 53:
            return float(ticks - origin_s * 10 ** len(frac)) / 10.0 ** len(frac)
    return value - origin_s


def _first_time(chunk, max_lines: int) -> tuple[float | None, int]:
    """(timestamp of the first of the first ``max_lines`` lines of ``chunk`` that parses, or
    None; lines looked at)."""
    lines = bytes(chunk).split(b"\n", max_lines)[:max_lines]
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            return parse_line(line)[0], k + 1
        except (ValueError, UnicodeDecodeError):
            continue
    return None, len(lines) - (lines[-1:] == [b""])


#: Lines searched for the first frame's time (``exact_times``); none parses: the origin is 0 s
_ORIGIN_PEEK_LINES = 1000

#: Environment variable choosing the candump parser: "auto" (the default), "numba" (the compiled
#: scanner, can_bridge.logfiles.candump_kernel) or "numpy" (vectorized passes per line layout).
#: Both give the same frames, problems and line numbers (tests/test_candump_engines.py).
ENGINE_ENV = "PALS_CANDUMP_PARSER"
ENGINES = ("auto", "numba", "numpy")
#: "auto" takes the scanner for inputs of at least this size [bytes] (once it is loaded in the
#: process: of at least AUTO_LOADED_BYTES). Loading numba and its compiled scanner from the cache
#: costs ~0.6 s CPU (numba's start-up imports scipy.linalg); the scanner saves ~3.5 ns per byte
#: of text against the numpy passes. build_report CPU on the bench machine, numba / numpy:
#: 127 MB 0.76 / 0.64 s, 170 MB 0.81 / 0.89 s, 255 MB 1.1 / 1.37 s, 765 MB (1 h) 2.3 / 3.9 s.
AUTO_MIN_BYTES = 160 << 20
AUTO_LOADED_BYTES = 1 << 20
#: can_bridge.logfiles.candump_kernel once imported; False: numba is not available
_KERNEL_MODULE = None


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
            from can_bridge.logfiles import candump_kernel

            candump_kernel.warm_up()
        except ImportError as exc:  # numba missing: the numpy passes read the same
            log.debug("candump scanner unavailable (%s): numpy parser", exc)
            _KERNEL_MODULE = False
        except Exception as exc:  # noqa: BLE001 - numba failed to compile or load the scanner
            log.warning(
                "candump scanner failed to load (%s: %s): numpy parser", type(exc).__name__, exc
            )
            _KERNEL_MODULE = False
        else:
            _KERNEL_MODULE = candump_kernel
        finally:
            if collecting:
                gc.enable()
    return _KERNEL_MODULE or None


def _merge_rows(n: int) -> tuple[np.ndarray, ...]:
    """Zeroed rows for ``n`` lines, filled by several layout passes and the per-line parser:
    (ts [s], ids, dlc, data [n, 8], flags, done, channel code)."""
    return (
        np.zeros(n),
        np.zeros(n, np.uint32),
        np.zeros(n, np.uint8),
        np.zeros((n, MAX_DLC), np.uint8),
        np.zeros(n, np.uint8),
        np.zeros(n, bool),
        np.zeros(n, np.uint8),
    )


class CandumpParser:
    """Incremental candump ``-L`` parser: feed byte chunks that end at line boundaries."""

    def __init__(
        self,
        stream: bool = False,
        engine: str | None = None,
        size_hint: int | None = None,
        exact_times: bool = False,
    ) -> None:
        #: stream: frames are not accumulated; :meth:`take` hands out each fed chunk's frames
        self.stream = stream
        #: exact_times: timestamps are seconds after :attr:`time_origin_s` (the whole second of
        #: the first frame), exact to the text's last digit (epoch seconds in float64 are not:
        #: steps of 2.4e-7 s at 1.8e9 s)
        self.exact_times = exact_times
        self.time_origin_s: int | None = None if exact_times else 0
        self._peeked = 0  # lines searched for the first frame's time so far
        #: channel names in order of appearance; frames carry an index into it
        self.channel_names: list[str] = []
        self._chan_code: dict = {}  # channel name (bytes, str or packed uint64) -> index
        #: channel codes of the frames the last :meth:`take` gave (stream mode)
        self.last_channels: np.ndarray | None = None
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
        self.layouts: list[Layout] = []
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
        new = {
            "timestamp": np.empty(n_frames, np.float64),
            "arbitration_id": np.empty(n_frames, np.uint32),
            "dlc": np.empty(n_frames, np.uint8),
            "data": np.empty((n_frames, MAX_DLC), np.uint8),
            "flags": np.empty(n_frames, np.uint8),
            "channel": np.empty(n_frames, np.uint8),
        }
        for k, v in self._cols.items():
            new[k][: self._n] = v[: self._n]
        self._cols, self._cap = new, n_frames

    def _append(self, ts, ids, dlc, data, flags, chan, order_hint=None) -> None:
        m = len(ts)
        if m == 0:
            return
        if self.stream:
            self._pending.append((ts, ids, dlc, data, flags, chan))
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
        c["channel"][lo:hi] = chan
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
        if self.time_origin_s is None:
            first, looked = _first_time(chunk, _ORIGIN_PEEK_LINES - self._peeked)
            self._peeked += looked
            if first is not None:
                self.time_origin_s = math.floor(first)
            elif self._peeked >= _ORIGIN_PEEK_LINES:
                self.time_origin_s = 0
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

    def _code(self, chan: str | bytes) -> int:
        """The index of channel ``chan`` in :attr:`channel_names` (added when new)."""
        code = self._chan_code.get(chan)
        if code is None:
            name = chan if isinstance(chan, str) else chan.decode("ascii", "replace")
            if name in self.channel_names:
                code = self.channel_names.index(name)
            else:
                if len(self.channel_names) >= 255:
                    raise ValueError("more than 255 channels in one log")
                code = len(self.channel_names)
                self.channel_names.append(name)
            self._chan_code[chan] = code
        return code

    def _codes_of_runs(self, run_at: np.ndarray, run_word: np.ndarray, nf: int, chunk):
        """Channel codes of ``nf`` frames of ``chunk`` from the scanner's channel runs (first
        frame, :func:`.candump_kernel.channel_word`), codes in order of appearance."""
        if run_at.size <= 1:
            code = self._word_code(int(run_word[0]), chunk) if run_at.size else 0
            return np.full(nf, code, np.uint8)
        codes = np.empty(run_word.size, np.uint8)
        rest = np.arange(run_word.size)
        while rest.size:  # the few channels in order of appearance (np.unique imports numpy.ma)
            w = run_word[rest[0]]
            same = run_word[rest] == w
            codes[rest[same]] = self._word_code(int(w), chunk)
            rest = rest[~same]
        return np.repeat(codes, np.diff(np.append(run_at, nf)))

    def _word_code(self, word: int, chunk) -> int:
        code = self._chan_code.get(word)
        if code is not None:
            return code
        if word >> 63 == 0:  # the name's bytes
            code = self._code(word.to_bytes(8, "little").rstrip(b"\0"))
        else:  # a hashed long name: found on the chunk's lines (once per channel)
            for line in bytes(chunk).split(b"\n"):
                parts = line.split(b" ", 2)
                if len(parts) == 3 and self._kernel.channel_word(parts[1]) == word:
                    code = self._code(parts[1])
                    break
            else:  # pragma: no cover - the scanner only gives words of the chunk's lines
                raise ValueError("a channel word of no line")
        self._chan_code[word] = code
        return code

    def _note_channel(self, chan: str | bytes) -> None:
        """The log's channel: that of its first frame (as ``Frames.from_messages``)."""
        if self.channel is None:
            self.channel = chan if isinstance(chan, str) else chan.decode("ascii", "replace")

    def _feed_kernel(self, chunk) -> None:
        """:meth:`feed` through the compiled scanner (:mod:`.candump_kernel`), the lines
        it leaves through the per-line parser."""
        kern = self._kernel
        a = np.frombuffer(chunk, np.uint8)
        if a.flags.writeable:  # one compiled variant only (read-only input, as from bytes)
            a = a.view()
            a.flags.writeable = False
        n = a.size
        cap = n // 13 + 1  # a frame line has at least 13 bytes: "(0.0) c 080#\n"
        ts, ids = np.empty(cap), np.empty(cap, np.uint32)
        dlc, words = np.empty(cap, np.uint8), np.empty(cap, np.uint64)
        flags = np.empty(cap, np.uint8)
        run_at, run_word = np.empty(cap, np.int64), np.empty(cap, np.uint64)
        scap = n // 2 + 1  # a non-empty line has at least 2 bytes
        if self._slow_scratch is None or self._slow_scratch[0].size < scap:
            self._slow_scratch = (np.empty(scap, np.int64), np.empty(scap, np.int64))
        slow_start, slow_at = self._slow_scratch
        origin = self.time_origin_s or 0
        nf, ns, nl, first, n_back, n_equal, nruns = kern.scan_lines(
            a,
            0,
            n,
            kern.hex_table(),
            kern.pow10(),
            kern.pow10i(),
            origin,
            ts,
            ids,
            dlc,
            words,
            flags,
            run_at,
            run_word,
            slow_start,
            slow_at,
        )
        first_line = self.lines_seen + 1
        self.lines_seen += nl
        ts, ids, dlc, words, flags = ts[:nf], ids[:nf], dlc[:nf], words[:nf], flags[:nf]
        chan = self._codes_of_runs(run_at[:nruns], run_word[:nruns], nf, chunk)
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
                    slow_rows.append((at, parse_line(line, origin)))
                except (ValueError, UnicodeDecodeError) as exc:
                    self._reject(
                        line_no(s) if len(self.problems) < MAX_QUOTED_LINES else 0,
                        line,
                        str(exc).split("\n")[0],
                    )
        if self.channel is None:
            if slow_rows and (slow_rows[0][0] == 0 or first < 0):
                self._note_channel(slow_rows[0][1][5])
            elif first >= 0:
                raw = chunk if isinstance(chunk, bytes) else bytes(chunk)
                close = raw.index(b") ", first)
                self._note_channel(raw[close + 2 : raw.index(b" ", close + 2)])
        data = words.view(np.uint8).reshape(-1, MAX_DLC)
        if slow_rows:
            m = len(slow_rows)
            total = nf + m
            dest = np.array([r[0] for r in slow_rows], np.int64) + np.arange(m)
            keep = np.ones(total, bool)
            keep[dest] = False
            merged = []
            for col in (ts, ids, dlc, data, flags, chan):
                out = np.zeros((total,) + col.shape[1:], col.dtype)
                out[keep] = col
                merged.append(out)
            for j, (_at, (t, i, d, payload, f, ch)) in enumerate(slow_rows):
                k = int(dest[j])
                merged[0][k], merged[1][k], merged[2][k], merged[4][k] = t, i, d, f
                merged[3][k, : len(payload)] = np.frombuffer(payload, np.uint8)
                merged[5][k] = self._code(ch)
            ts, ids, dlc, data, flags, chan = merged
        self._append(ts, ids, dlc, data, flags, chan, None if slow_rows else (n_back, n_equal))

    def _feed_numpy(self, chunk) -> None:
        """:meth:`feed` with numpy passes per line layout (the fallback without numba)."""
        a = np.frombuffer(chunk, np.uint8)
        origin = self.time_origin_s or 0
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
        out = None  # _merge_rows(n), allocated once a chunk needs merging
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
                    cand = Layout.of(bytes(a[s : s + int(lengths[k])]))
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
            ok, t, i, d, dd, f = parse_layout(rows, lengths[pending], lay, origin)
            if out is None and attempt == 0 and ok.all():
                # the usual case: one layout for the whole chunk, no merging
                self._note_channel(lay.chan)
                self._append(t, i, d, dd, f, np.full(t.size, self._code(lay.chan), np.uint8))
                return
            if out is None:
                out = _merge_rows(n)
            sel = pending[ok]
            for dst, src in zip(out, (t, i, d, dd, f)):
                dst[sel] = src[ok]
            out[5][sel] = True
            out[6][sel] = self._code(lay.chan)
            if sel.size and (first_chan is None or sel[0] < first_chan[0]):
                first_chan = (int(sel[0]), lay.chan)
            pending = pending[~ok]
        if out is None:
            out = _merge_rows(n)
        ts, ids, dlc, data, flags, done, chan = out
        for k in pending.tolist():
            s = int(starts[k])
            line = bytes(a[s : s + int(lengths[k])])
            if not line.strip():
                continue
            line_no = first_line + (k if line_index is None else int(line_index[k]))
            try:
                t, i, d, payload, f, ch = parse_line(line, origin)
            except (ValueError, UnicodeDecodeError) as exc:
                self._reject(line_no, line, str(exc).split("\n")[0])
                continue
            ts[k], ids[k], dlc[k], flags[k], chan[k] = t, i, d, f, self._code(ch)
            data[k, : len(payload)] = np.frombuffer(payload, np.uint8)
            done[k] = True
            if first_chan is None or k < first_chan[0]:
                first_chan = (k, ch)
        if first_chan is not None:
            self._note_channel(first_chan[1])
        if not done.all():
            ts, ids, dlc, data, flags = ts[done], ids[done], dlc[done], data[done], flags[done]
            chan = chan[done]
        self._append(ts, ids, dlc, data, flags, chan)

    def take(self) -> Frames:
        """The frames fed since the last call (stream mode), in order."""
        parts, self._pending = self._pending, []
        hints, self._hints = self._hints, []
        self.order_hint = hints[0] if len(hints) == 1 else None
        chan = self.channel or "can0"
        if not parts:
            self.last_channels = np.zeros(0, np.uint8)
            return Frames.empty(chan)
        if len(parts) == 1:
            self.last_channels = parts[0][5]
            return Frames(*parts[0][:5], chan)
        self.last_channels = np.concatenate([p[5] for p in parts])
        return Frames(*(np.concatenate([p[k] for p in parts]) for k in range(5)), chan)

    def result(self) -> ParsedLog:
        if self._n == 0:
            frames = Frames.empty(self.channel or "can0")
        else:
            c = self._cols
            if self._n < self._cap:  # give back the unused tail (a copy only if > 10 % spare)
                keep = (
                    (lambda a: a[: self._n].copy())
                    if self._cap > 1.1 * self._n
                    else (lambda a: a[: self._n])
                )
                c = {k: keep(v) for k, v in c.items()}
            frames = Frames(
                c["timestamp"],
                c["arbitration_id"],
                c["dlc"],
                c["data"],
                c["flags"],
                self.channel or "can0",
            )
        channels = None
        if len(self.channel_names) > 1:
            channels = self._cols["channel"][: self._n].copy()
        return ParsedLog(
            frames,
            self.unparsed,
            list(self.problems),
            channels=channels,
            channel_names=list(self.channel_names),
            time_origin_s=float(self.time_origin_s or 0),
        )


def parse_candump_bytes(
    text: bytes, engine: str | None = None, exact_times: bool = False
) -> ParsedLog:
    """Parse candump ``-L`` text held in memory (``engine``: see :func:`candump_engine`;
    ``exact_times``: see :class:`CandumpParser`)."""
    parser = CandumpParser(engine=engine, size_hint=len(text), exact_times=exact_times)
    parser.feed(text)
    return parser.result()


def read_candump(
    path: str | Path,
    chunk_bytes: int | None = None,
    engine: str | None = None,
    exact_times: bool = False,
) -> ParsedLog:
    """Parse a candump ``-L`` file chunk by chunk (memory stays ~ a few times ``chunk_bytes``
    plus the frame arrays; ``engine``: see :func:`candump_engine`; ``exact_times``: timestamps
    after ``ParsedLog.time_origin_s``, see :class:`CandumpParser`)."""
    parser = CandumpParser(engine=engine, size_hint=os.path.getsize(path), exact_times=exact_times)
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
