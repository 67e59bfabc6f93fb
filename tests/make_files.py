"""Make the small CAN log files in tests/files/ (run: python tests/make_files.py).

Deterministic (seeded), so ``tests/test_convert.py`` can check the committed files are what
this script makes. ``rig_small.log``: 20 SYNC periods of the rig bus at 200 Hz in the schema
of tests/files/can-schema.md. ``rig_small_bad.log``: the same with a line that does not
parse, a frame with an identifier outside the schema and a rig I/O frame of wrong length.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FILES = Path(__file__).with_name("files")
T0 = 1797000000.0
PERIOD_S = 0.005  # 200 Hz SYNC


def rig_small_text(n_cycles: int = 20) -> bytes:
    rng = np.random.default_rng(2026)
    lines = []
    for k in range(n_cycles):
        us = round((T0 + k * PERIOD_S) * 1e6)

        def line(dt_us, ident, payload):
            t = us + dt_us
            stamp = f"({t // 1_000_000}.{t % 1_000_000:06d})"
            return f"{stamp} vcan0 {ident:03X}#{payload.hex().upper()}\n"

        acc = int(rng.integers(-3000, 3000))  # 0.001 m/s^2
        defl = int(rng.integers(-1500, 1500))  # 0.01 mm
        road = int(rng.integers(-1375, 1375))
        iq = int(rng.integers(-400, 400))  # per mille of 5.62 A
        vel = int(rng.integers(-200000, 200000))  # 0.01 rpm
        pos = int(rng.integers(-50000, 50000))  # increments
        lines.append(line(0, 0x080, b""))
        lines.append(
            line(
                120,
                0x181,
                (0x27).to_bytes(2, "little")
                + pos.to_bytes(4, "little", signed=True)
                + (iq * 2866 // 2866).to_bytes(2, "little", signed=True),
            )
        )
        lines.append(
            line(
                250,
                0x281,
                vel.to_bytes(4, "little", signed=True)
                + iq.to_bytes(2, "little", signed=True)
                + bytes([10, 0]),
            )
        )
        lines.append(
            line(
                380,
                0x182,
                acc.to_bytes(2, "little", signed=True)
                + defl.to_bytes(2, "little", signed=True)
                + road.to_bytes(2, "little", signed=True)
                + bytes([k % 256]),
            )
        )
        lines.append(
            line(
                720,
                0x201,
                (0x0F).to_bytes(2, "little")
                + bytes(4)
                + (iq // 2).to_bytes(2, "little", signed=True),
            )
        )
        if k % 20 == 0:
            lines.append(line(920, 0x701, b"\x05"))
            lines.append(line(1020, 0x702, b"\x05"))
    return "".join(lines).encode("ascii")


def rig_small_bad_text() -> bytes:
    lines = rig_small_text().splitlines(keepends=True)

    def after(i: int, frame: str) -> bytes:  # a frame 1 us after line i
        stamp = lines[i].split(b")")[0][1:].decode()
        whole, frac = stamp.split(".")
        return f"({whole}.{int(frac) + 1:06d}) vcan0 {frame}\n".encode()

    lines.insert(3, b"this line is not candump\n")
    lines.insert(10, after(9, "123#0102"))  # identifier outside the schema
    lines.insert(20, after(19, "182#0000000000000000"))  # rig I/O TPDO1 with 8 bytes, not 7
    return b"".join(lines)


def make() -> dict[str, bytes]:
    return {"rig_small.log": rig_small_text(), "rig_small_bad.log": rig_small_bad_text()}


if __name__ == "__main__":
    FILES.mkdir(exist_ok=True)
    for name, data in make().items():
        (FILES / name).write_bytes(data)
