"""candump ``-L`` lines parsed with numpy passes: one row of bytes per line, fields at the fixed
columns of the line's layout (:class:`Layout`).

:func:`parse_layout` reads every row of one layout at once and says which rows it could not
read exactly as the per-line parser would (those go to :func:`can_bridge.logfiles.candump.
parse_line`). The constants of the text format (error-frame bits) live here too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from can_bridge.decode import FLAG_ERROR, FLAG_EXTENDED, FLAG_TX, MAX_DLC

CAN_ERR_FLAG = 0x20000000  # linux/can/error.h, as candump writes error frames
CAN_ERR_BUSERROR = 0x00000080
_TICKS_EXACT = 1 << 53  #: timestamps in units of their last digit up to here are exact floats

_HEX = np.full(256, 255, dtype=np.uint8)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEX[_c] = 10 + _i


@dataclass(frozen=True)
class Layout:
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
    def of(cls, line: bytes) -> "Layout | None":
        try:
            close = line.index(b")")
            dot = line.index(b".", 0, close)
            sp2 = line.index(b" ", close + 2)
            hsh = line.index(b"#", sp2)
        except ValueError:
            return None
        if line[:1] != b"(" or line[close + 1 : close + 2] != b" " or hsh - sp2 - 1 not in (3, 8):
            return None
        chan = line[close + 2 : sp2]
        if not chan or min(chan) < 33 or max(chan) > 126:
            # a tab or control character splits the line elsewhere in python-can's str.split:
            # such lines are the per-line parser's
            return None
        return cls(dot, close, chan, hsh - sp2 - 1)


def row_any(mask: np.ndarray) -> np.ndarray:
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
        padded[:, col : col + b.shape[1]] = b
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
_CHAR_HI = np.array(
    [
        [
            int.from_bytes(bytes([0x80] * min(max(k - 8 * j, 0), 8)).ljust(8, b"\0"), "little")
            for j in range(2)
        ]
        for k in range(17)
    ],
    np.uint64,
)
_BYTE_MASK = np.array(
    [int.from_bytes(bytes([0xFF] * k).ljust(8, b"\0"), "little") for k in range(MAX_DLC + 1)],
    np.uint64,
)


def _hex_payload(chars: np.ndarray, ndig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(payload uint8 [n, 8] zero beyond the DLC, all-hex bool) of ``chars`` (uint8 [n, 16], the
    hex text after '#', characters past ``ndig`` ignored): nibbles by one table lookup per
    character, then checked and paired into bytes eight at a time as uint64 words (SWAR)."""
    k = np.clip(ndig, 0, 2 * MAX_DLC)
    # bytes.translate: a C loop over the bytes (np.take would widen the indices to int64 first)
    nib = np.frombuffer(
        np.ascontiguousarray(chars).tobytes().translate(_HEX_BYTES), "<u8"
    ).copy()  # 255: not hex; a copy: written in place below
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


def parse_layout(rows: np.ndarray, lengths: np.ndarray, lay: Layout, origin_s: int = 0):
    """Vectorized parse of ``rows`` (uint8 [n, >= lay.width], one line per row; bytes past the
    line's end belong to the next line) assuming layout ``lay``.

    Every column up to '#' is checked against a fixed character (class) and a newline never
    matches one, so a line shorter than the layout fails; data columns past the end are masked
    by the line length. Returns (ok mask, timestamp [s after ``origin_s``, whole seconds,
    subtracted exactly in integers], id, dlc, data, flags).
    """
    n = len(rows)
    sp2 = lay.close + 2 + len(lay.chan)
    # fixed characters: '(' and ') chan ' and '#'
    template = b") " + lay.chan + b" "
    width = -(-len(template) // 8) * 8  # compared as uint64 words, zero-padded
    fixed = np.zeros((n, width), np.uint8)
    fixed[:, : len(template)] = rows[:, lay.close : sp2 + 1]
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
        return (
            ok,
            *(np.zeros(n, t) for t in (np.float64, np.uint32, np.uint8)),
            np.zeros((n, MAX_DLC), np.uint8),
            np.zeros(n, np.uint8),
        )
    # the digits without the dot are the timestamp in units of 10**-n_frac s
    ticks, digits_ok = _decimal_ascii(rows[:, 1 : lay.dot], rows[:, lay.dot + 1 : lay.close])
    ok &= digits_ok
    # below 2**53 ticks both operands are exact and the one division rounds correctly; beyond,
    # the int -> float conversion would round first (double rounding): per-line parser (float())
    ok &= ticks <= _TICKS_EXACT
    if origin_s:
        ticks = ticks - origin_s * 10**n_frac
    timestamp = ticks / 10.0**n_frac
    # identifier
    idh = np.frombuffer(
        np.ascontiguousarray(rows[:, sp2 + 1 : lay.hash]).tobytes().translate(_HEX_BYTES), np.uint8
    ).reshape(n, -1)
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
    data, hex_ok = _hex_payload(rows[:, start : start + 2 * MAX_DLC], ndig)
    ok &= hex_ok
    dlc = (np.clip(ndig, 0, 2 * MAX_DLC) // 2).astype(np.uint8)
    if lay.id_len == 8 and err.any():  # python-can keeps no payload or direction of an error frame
        dlc[err] = 0
        data[err] = 0
        flags[err] = FLAG_ERROR
    return ok, timestamp, ident, dlc, data, flags
