"""candump ``-L`` text written: whole frame arrays (:func:`write_candump`, vectorized) and
message by message (:class:`CandumpWriter`, a python-can listener), the same lines."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from can_bridge.decode import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, Frames
from can_bridge.logfiles.candump_layout import CAN_ERR_BUSERROR, CAN_ERR_FLAG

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


def candump_line(
    timestamp: float,
    channel: str,
    arbitration_id: int,
    data: bytes = b"",
    *,
    dlc: int | None = None,
    is_extended_id: bool = False,
    is_remote_frame: bool = False,
    is_error_frame: bool = False,
) -> str:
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
        self.file.write(
            candump_line(
                msg.timestamp or 0.0,
                str(channel),
                msg.arbitration_id,
                bytes(msg.data or b""),
                dlc=msg.dlc,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
            )
        )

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
    n_int = np.maximum(
        1 + (whole[:, None] >= pow10[None, :-1]).sum(axis=1), CANDUMP_SECONDS_DIGITS
    )  # zero-padded as candump pads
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
        keep.append(
            np.broadcast_to(np.asarray(mask).reshape(n if np.ndim(mask) else 1, -1), values.shape)
        )

    put(ord("("))
    put(ord("-"), neg)
    put(
        (idig + 48).astype(np.uint8),
        np.arange(int_digits)[None, :] >= (int_digits - n_int)[:, None],
    )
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
