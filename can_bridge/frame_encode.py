"""Rig CAN frames from columns of SI values, encoded through the project's DBC.

:func:`encode_columns` gives the payloads [n, 8] of one DBC message for column-wise values:
each signal saturated to its DBC range, then scaled and rounded as cantools' ``Message.encode``
does (byte-aligned little-endian integer fields, all of ``pals_rig.dbc``'s, vectorised; any
other layout through cantools row by row). :func:`frames_at` assembles the frames of messages
sent at fixed offsets after each sample instant, in bus order. Signals a column set leaves out
are sent as 0; a name the message does not have is an error (``KeyError``).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from can_bridge.dbc import load_dbc
from can_bridge.decode import MAX_DLC, Frames

#: (frame id, offset after the sample instant [s], {signal: values (array of n, or a scalar)})
Row = tuple[int, float, Mapping[str, object]]


def _vectorisable(signal) -> bool:
    return (
        signal.byte_order == "little_endian"
        and not signal.is_float
        and signal.start % 8 == 0
        and signal.length % 8 == 0
        and signal.length <= 56
    )


def encode_columns(message, columns: Mapping[str, object], n: int) -> np.ndarray:
    """Payloads [n, 8] (uint8, bytes past the message's length 0) of a cantools ``message`` for
    ``columns`` of SI values; NaN is sent as 0, values beyond a field's range as its extreme."""
    names = {s.name for s in message.signals}
    unknown = sorted(set(columns) - names)
    if unknown:
        raise KeyError(f"{message.name} has no signal {', '.join(unknown)}")
    values = {}
    for sig in message.signals:
        v = np.broadcast_to(np.asarray(columns.get(sig.name, 0.0), float), (n,))
        v = np.nan_to_num(v, nan=0.0)
        lo = sig.minimum if sig.minimum is not None else -np.inf
        hi = sig.maximum if sig.maximum is not None else np.inf
        values[sig.name] = np.clip(v, lo, hi)
    data = np.zeros((n, MAX_DLC), dtype=np.uint8)
    if all(_vectorisable(s) for s in message.signals):
        for sig in message.signals:
            # cantools: raw = round((value - offset) / scale), Python's round (half to even)
            raw = np.round((values[sig.name] - sig.offset) / sig.scale).astype(np.int64)
            raw &= (1 << sig.length) - 1  # two's complement of signed fields
            for b in range(sig.length // 8):
                data[:, sig.start // 8 + b] = (raw >> (8 * b)) & 0xFF
        return data
    for i in range(n):
        raw = message.encode(
            {k: float(v[i]) for k, v in values.items()}, scaling=True, strict=False
        )
        data[i, : len(raw)] = np.frombuffer(bytes(raw), dtype=np.uint8)
    return data


def frames_at(time_s: np.ndarray, rows: Sequence[Row], t0_s: float = 0.0, db=None) -> Frames:
    """Frames of ``rows`` at every instant of ``time_s`` [s] (plus ``t0_s`` and each row's
    offset), sorted by time (rows of one instant in the given order where offsets tie)."""
    db = db if db is not None else load_dbc()
    t = np.asarray(time_s, float)
    n = t.size
    ts, ids, dlc, data = [], [], [], []
    for frame_id, offset_s, columns in rows:
        msg = db.get_message_by_frame_id(frame_id)
        ts.append(t0_s + t + offset_s)
        ids.append(np.full(n, frame_id, dtype=np.uint32))
        dlc.append(np.full(n, msg.length, dtype=np.uint8))
        data.append(encode_columns(msg, columns, n))
    order = np.argsort(np.concatenate(ts), kind="stable")
    return Frames(
        np.concatenate(ts)[order],
        np.concatenate(ids)[order],
        np.concatenate(dlc)[order],
        np.concatenate(data)[order],
        np.zeros(len(rows) * n, dtype=np.uint8),
    )


def torque_mode_traffic(
    sig: Mapping[str, np.ndarray], t0_s: float = 0.0, with_command: bool = True, db=None
) -> Frames:
    """The rig bus of one torque-mode (mode 10) cycle per sample of ``sig`` (schema signal names,
    SI): SYNC, the drive's TPDO1/TPDO2, the rig I/O's TPDO1 and, ``with_command``, the
    controller's RPDO1 (``target_torque_Nm``) and RPDO2, at the offsets after SYNC a drive on the
    bus shows (0.12-1.8 ms)."""
    k = np.arange(np.asarray(sig["time_s"]).size)
    rows: list[Row] = [
        (0x080, 0.0, {}),
        (
            0x181,
            1.2e-4,
            {
                "statusword": 0x27,
                "lss_angle_rad": sig["lss_angle_rad"],
                "electromagnetic_torque_Nm": sig["electromagnetic_torque_Nm"],
            },
        ),
        (
            0x281,
            2.5e-4,
            {
                "hss_speed_rad_s": sig["hss_speed_rad_s"],
                "iq_A": sig["iq_A"],
                "mode_of_operation_display": 10,
            },
        ),
        (
            0x182,
            3.8e-4,
            {
                "sprung_acceleration_m_s2": sig["sprung_acceleration_m_s2"],
                "suspension_deflection_m": sig["suspension_deflection_m"],
                "road_position_m": sig["road_position_m"],
                "rig_io_sample_counter": k % 256,
            },
        ),
    ]
    if with_command:
        rows += [
            (0x201, 1.6e-3, {"controlword": 0x0F, "target_torque_Nm": sig["target_torque_Nm"]}),
            (0x301, 1.8e-3, {"mode_of_operation": 10}),
        ]
    return frames_at(sig["time_s"], rows, t0_s, db)
