"""can_bridge.frame_encode: the vectorised DBC encoder is cantools' encoder, frame for frame."""

import numpy as np
import pytest

from can_bridge.dbc import load_dbc
from can_bridge.decode import decode_frames
from can_bridge.frame_encode import encode_columns, frames_at


def _random_columns(msg, rng, n):
    cols = {}
    for s in msg.signals:
        lo = s.minimum if s.minimum is not None else -1e3
        hi = s.maximum if s.maximum is not None else 1e3
        span = hi - lo
        # within the range, beyond it (saturated) and exactly on half a step (rounding)
        v = rng.uniform(lo - 0.1 * span, hi + 0.1 * span, n)
        v[:5] = (np.arange(5) + 0.5) * s.scale + s.offset
        v[5] = np.nan
        cols[s.name] = v
    return cols


@pytest.mark.parametrize("frame_id", [m.frame_id for m in load_dbc().messages])
def test_payloads_are_cantools_encode_of_the_saturated_values(frame_id):
    msg = load_dbc().get_message_by_frame_id(frame_id)
    n = 64
    cols = _random_columns(msg, np.random.default_rng(frame_id), n)
    data = encode_columns(msg, cols, n)
    for i in range(n):
        values = {}
        for s in msg.signals:
            v = 0.0 if np.isnan(cols[s.name][i]) else float(cols[s.name][i])
            values[s.name] = min(max(v, s.minimum), s.maximum)
        want = bytes(msg.encode(values, scaling=True, strict=False))
        assert bytes(data[i, : msg.length]) == want, (msg.name, i, values)
        assert not data[i, msg.length :].any()


def test_a_signal_the_message_lacks_is_an_error():
    msg = load_dbc().get_message_by_frame_id(0x080)  # SYNC: no signals (no counter)
    with pytest.raises(KeyError, match="sync_counter"):
        encode_columns(msg, {"sync_counter": np.ones(3)}, 3)


def test_frames_decode_back_to_the_quantized_values_in_bus_order():
    t = np.arange(10) / 200.0
    rows = (
        (0x080, 0.0, {}),
        (
            0x182,
            3.8e-4,
            {"sprung_acceleration_m_s2": np.linspace(-1, 1, 10), "rig_io_sample_counter": 7},
        ),
    )
    frames = frames_at(t, rows, t0_s=100.0)
    assert list(frames.arbitration_id[:4]) == [0x080, 0x182, 0x080, 0x182]
    assert np.allclose(frames.timestamp[1::2], 100.0 + t + 3.8e-4)
    dec = decode_frames(frames, load_dbc()).messages
    acc = next(m for m in dec.values() if "sprung_acceleration_m_s2" in m)[
        "sprung_acceleration_m_s2"
    ]
    assert np.allclose(acc, np.round(np.linspace(-1, 1, 10) / 1e-3) * 1e-3)


@pytest.mark.parametrize("with_command", [True, False])
def test_torque_mode_traffic_is_one_cycle_per_sample_in_bus_order(with_command):
    from can_bridge.frame_encode import torque_mode_traffic

    n = 20
    t = np.arange(n) / 200.0
    sig = {
        "time_s": t,
        "lss_angle_rad": np.linspace(-0.01, 0.01, n),
        "electromagnetic_torque_Nm": np.linspace(-1.0, 1.0, n),
        "hss_speed_rad_s": np.linspace(-50.0, 50.0, n),
        "iq_A": np.linspace(-2.0, 2.0, n),
        "sprung_acceleration_m_s2": np.linspace(-3.0, 3.0, n),
        "suspension_deflection_m": np.linspace(-0.02, 0.02, n),
        "road_position_m": np.linspace(0.0, 0.01, n),
        "target_torque_Nm": np.linspace(0.5, -0.5, n),
    }
    frames = torque_mode_traffic(sig, t0_s=10.0, with_command=with_command)
    cycle = [0x080, 0x181, 0x281, 0x182] + ([0x201, 0x301] if with_command else [])
    assert list(frames.arbitration_id) == cycle * n
    assert np.all(np.diff(frames.timestamp) > 0)
    dec = decode_frames(frames, load_dbc()).messages
    got = {name: col for m in dec.values() for name, col in m.items()}
    for name in ("iq_A", "hss_speed_rad_s", "sprung_acceleration_m_s2") + (
        ("target_torque_Nm",) if with_command else ()
    ):
        assert np.allclose(got[name], sig[name], atol=0.02 * np.abs(sig[name]).max()), name
    assert list(got["rig_io_sample_counter"]) == list(range(n))
    assert ("target_torque_Nm" in got) == with_command
