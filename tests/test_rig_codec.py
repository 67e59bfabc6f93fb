"""RigCodec's struct layouts against cantools: the same payload bytes for any values (in range,
beyond it, NaN, on a rounding half-step, missing), the same values and value types for any
payload (short ones padded, longer ones cut), for every message of the project's DBC that has
one; the others (EMCY's 40-bit field) go through cantools."""

from __future__ import annotations

import math
import random

import pytest

from can_bridge.bus import RigCodec

FAST, REFERENCE = RigCodec(), RigCodec(fast=False)
FAST_IDS = sorted(FAST._fast)


def test_every_byte_aligned_message_has_a_layout_and_emcy_does_not():
    assert FAST_IDS == [0x000, 0x080, 0x181, 0x182, 0x201, 0x281, 0x301, 0x701, 0x702]
    assert REFERENCE._fast == {}


def _values(msg, rng: random.Random) -> dict:
    out = {}
    for sig in msg.signals:
        lo, hi, scale = sig.minimum, sig.maximum, sig.scale
        kind = rng.randrange(8)
        if kind == 0:
            v = math.nan
        elif kind == 1:
            v = lo - rng.random() * 10 * abs(lo or 1.0)
        elif kind == 2:
            v = hi + rng.random() * 10 * abs(hi or 1.0)
        elif kind == 3:  # half a raw step: Python's round, half to even, as cantools
            v = (rng.randrange(-50, 50) + 0.5) * scale + sig.offset
        elif kind == 4:
            v = rng.choice([lo, hi, 0.0])
        elif kind == 5:
            continue  # missing: sent as 0
        elif kind == 6:
            v = int(rng.uniform(max(lo, -1e6), min(hi, 1e6)))
        else:
            v = rng.uniform(lo, hi)
        out[sig.name] = v
    return out


@pytest.mark.parametrize("fid", FAST_IDS, ids=hex)
def test_encode_gives_cantools_bytes(fid):
    msg = FAST.message(fid)
    rng = random.Random(fid)
    for _ in range(3000):
        v = _values(msg, rng)
        assert FAST.encode(fid, v) == REFERENCE.encode(fid, v), v
        f = FAST.frame(fid, v)
        assert bytes(f.data) == REFERENCE.encode(fid, v) and f.arbitration_id == fid


@pytest.mark.parametrize("fid", FAST_IDS, ids=hex)
def test_decode_gives_cantools_values_and_types(fid):
    rng = random.Random(1000 + fid)
    n = FAST.message(fid).length
    payloads = [bytes(n), b"\xff" * n, bytes(range(n))]
    payloads += [bytes(rng.randrange(256) for _ in range(n)) for _ in range(3000)]
    payloads += [p[: rng.randrange(n + 1)] for p in payloads[:200]]  # short: padded with 0
    payloads += [p + b"\x01" for p in payloads[:50]] if n < 8 else []  # a byte past the length
    for p in payloads:
        got, ref = FAST.decode(fid, p), REFERENCE.decode(fid, p)
        assert got == ref and [type(x) for x in got.values()] == [type(ref[k]) for k in got], (
            p.hex()
        )


def test_emcy_still_goes_through_cantools():
    v = {"emcy_error_code": 0x8130, "emcy_error_register": 0x11, "emcy_vendor_data": 2**40 + 5}
    assert FAST.encode(0x081, v) == REFERENCE.encode(0x081, v)
    assert FAST.decode(0x081, FAST.encode(0x081, v))["emcy_vendor_data"] == 2**40 - 1
