"""The candump ``-L`` line scanner compiled with numba (imported lazily by :mod:`.candump`).

One pass over a block of whole lines: each line of the regular shape
``(DIGITS.DIGITS) CHANNEL III#HEX[ R|T]`` (11-bit identifier in 3 hex digits, 29-bit or error
frame in 8) becomes a frame; every other non-empty line is handed back by its offset to the
per-line parser with python-can's rules (:func:`.candump.parse_line`). A line is accepted only
where that parser gives the same frame: a timestamp of at most 18 digits below 2**53 units of
its last digit (``ticks / 10**n_frac`` is then the correctly rounded ``float()``); a printable
channel without space; an identifier in range, or an error frame (``CAN_ERR_FLAG |
CAN_ERR_BUSERROR``: no identifier, payload or direction); 0..8 payload bytes of hex digits; a
direction `` R``/`` T``; one ``\\r`` before the newline. Remote frames, CAN FD and the rest go
to the per-line parser. Compiled with ``nogil=True`` (a thread can scan beside the decoding)
and ``cache=True`` (once per machine, into ``__pycache__``).
"""

from __future__ import annotations

import numba
import numpy as np

# bits of can_bridge.decode.Frames.flags and of linux/can/error.h (repeated: this module must not
# import the rest of the package into numba's typing)
_FLAG_EXTENDED = 1
_FLAG_ERROR = 4
_FLAG_TX = 8
_CAN_ERR_FLAG = 0x20000000
_CAN_ERR_BUSERROR = 0x00000080
_TICKS_EXACT = 1 << 53
# a channel name of up to 8 bytes is packed into a uint64 (top bit clear: printable ASCII); a
# longer one is its 64-bit FNV-1a hash with the top bit set (channel_word gives both)
_FNV_OFFSET = np.uint64(0xCBF29CE484222325)
_FNV_PRIME = np.uint64(0x100000001B3)
_LONG_NAME = np.uint64(1 << 63)

_HEX_TABLE = np.full(256, 255, np.uint8)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEX_TABLE[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEX_TABLE[_c] = 10 + _i
_POW10 = np.array([10.0**k for k in range(19)])  # exact in float64 up to 10**22
_POW10I = np.array([10**k for k in range(19)], np.int64)


@numba.njit(cache=True, nogil=True, boundscheck=False)
def scan_lines(
    buf,
    lo,
    hi,
    hexv,
    pow10,
    pow10i,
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
):
    """Scan the lines of ``buf[lo:hi]`` (uint8; ``buf[hi - 1]`` must be ``\\n``).

    Frames go to ``ts`` (seconds after ``origin``, a whole number of seconds: the subtraction
    is exact in integers)/``ids``/``dlc``/``words`` (payload as little-endian uint64)/``flags``
    from index 0, each run of frames of one channel (as :func:`channel_word` gives it) as its
    first frame's index in ``run_at`` and its word in ``run_word`` (room for
    ``(hi - lo) // 13 + 1``: a frame line has at least 13 bytes); each non-empty line left to
    the per-line parser gets its start offset in ``slow_start`` and the number of frames before
    it in ``slow_at`` (room for ``(hi - lo) // 2 + 1``).
    Returns (frames, lines for the per-line parser, newlines seen, start offset of the first
    frame's line or -1, frames earlier than the one before, frames at the time of the one
    before, channel runs): the order counts spare the order checks a pass over the timestamps.
    """
    first = -1
    nruns = 0
    last_word = np.uint64(0)
    n_back = 0  # frames earlier than the frame before them
    n_equal = 0  # frames at the time of the frame before them
    prev = -np.inf
    nf = 0
    ns = 0
    nl = 0
    i = lo
    while i < hi:
        s = i
        c = buf[i]
        if c == 10:  # empty line: skipped, as python-can does
            nl += 1
            i += 1
            continue
        if c == 13 and buf[i + 1] == 10:  # "\r\n" alone: empty too
            nl += 1
            i += 2
            continue
        good = False
        while True:  # one pass; "break" leaves it with good False (per-line parser)
            if c != 40:  # '('
                break
            i += 1
            ticks = 0
            nd = 0
            c = buf[i]
            while 48 <= c <= 57:
                ticks = ticks * 10 + (c - 48)
                nd += 1
                i += 1
                c = buf[i]
            if c != 46 or nd == 0:  # '.'
                break
            i += 1
            c = buf[i]
            nfrac = 0
            while 48 <= c <= 57:
                ticks = ticks * 10 + (c - 48)
                nfrac += 1
                i += 1
                c = buf[i]
            if c != 41 or nfrac == 0 or nd + nfrac > 18 or ticks > _TICKS_EXACT:  # ')'
                break
            if buf[i + 1] != 32:
                break
            i += 2
            c = buf[i]
            cs = i
            cword = np.uint64(0)
            while 33 <= c <= 126:  # printable, no space
                if i - cs < 8:
                    cword |= np.uint64(c) << np.uint64(8 * (i - cs))
                i += 1
                c = buf[i]
            if c != 32 or i == cs:
                break
            if i - cs > 8:  # a long name: its hash (rare; off the common path)
                fnv = _FNV_OFFSET
                for m in range(cs, i):
                    fnv = (fnv ^ np.uint64(buf[m])) * _FNV_PRIME
                cword = fnv | _LONG_NAME
            i += 1
            ident = 0
            nid = 0
            v = hexv[buf[i]]
            while v < 16 and nid < 9:
                ident = (ident << 4) | v
                nid += 1
                i += 1
                v = hexv[buf[i]]
            if buf[i] != 35 or (nid != 3 and nid != 8):  # '#'
                break
            i += 1
            word = np.uint64(0)
            nb = 0
            while True:
                h = hexv[buf[i]]
                if h >= 16:
                    break
                lw = hexv[buf[i + 1]]
                if lw >= 16 or nb == 8:
                    nb = 9  # odd digit count, bad digit or over 8 bytes
                    break
                word |= np.uint64((h << 4) | lw) << np.uint64(8 * nb)
                nb += 1
                i += 2
            if nb > 8:
                break
            c = buf[i]
            tx = False
            if c == 32:
                d = buf[i + 1]
                if d == 84:  # 'T'
                    tx = True
                elif d != 82:  # 'R'
                    break
                i += 2
                c = buf[i]
            if c == 13:
                i += 1
                c = buf[i]
            if c != 10:
                break
            if nid == 3:
                if ident > 0x7FF:
                    break
                f = 0
            elif (ident & _CAN_ERR_FLAG) != 0 and (ident & _CAN_ERR_BUSERROR) != 0:
                f = _FLAG_ERROR
                ident = 0
                nb = 0
                word = np.uint64(0)
                tx = False  # python-can gives an error frame no direction either
            elif ident > 0x1FFFFFFF:
                break
            else:
                f = _FLAG_EXTENDED
            if tx:
                f |= _FLAG_TX
            if nf == 0:
                first = s
            if origin != 0:
                ticks -= origin * pow10i[nfrac]
            t = ticks / pow10[nfrac]
            if t < prev:
                n_back += 1
            elif t == prev:
                n_equal += 1
            prev = t
            ts[nf] = t
            ids[nf] = ident
            dlc[nf] = nb
            words[nf] = word
            flags[nf] = f
            if nruns == 0 or cword != last_word:
                run_at[nruns] = nf
                run_word[nruns] = cword
                nruns += 1
                last_word = cword
            nf += 1
            good = True
            break
        if good:
            nl += 1
            i += 1
            continue
        # to the per-line parser: find the line's end
        while buf[i] != 10:
            i += 1
        slow_start[ns] = s
        slow_at[ns] = nf
        ns += 1
        nl += 1
        i += 1
    return nf, ns, nl, first, n_back, n_equal, nruns


def warm_up() -> None:
    """Load (or, the first time on a machine, compile) :func:`scan_lines` now."""
    text = np.frombuffer(b"(1.0) c 123#00\n", np.uint8)
    out = [np.empty(2, t) for t in (np.float64, np.uint32, np.uint8, np.uint64, np.uint8)]
    scan_lines(
        text,
        0,
        text.size,
        _HEX_TABLE,
        _POW10,
        _POW10I,
        0,
        *out,
        np.empty(2, np.int64),
        np.empty(2, np.uint64),
        np.empty(9, np.int64),
        np.empty(9, np.int64),
    )


def channel_word(name: bytes) -> int:
    """The uint64 :func:`scan_lines` gives a line on channel ``name``."""
    if len(name) <= 8:
        return int.from_bytes(name, "little")
    h = int(_FNV_OFFSET)
    for c in name:
        h = ((h ^ c) * int(_FNV_PRIME)) & ((1 << 64) - 1)
    return h | (1 << 63)


def hex_table() -> np.ndarray:
    return _HEX_TABLE


def pow10() -> np.ndarray:
    return _POW10


def pow10i() -> np.ndarray:
    return _POW10I
