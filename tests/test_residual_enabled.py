"""The replay's current where the drive's power stage is off (CiA 402 statusword).

``identify.zero_where_disabled``: 0 A at a sample that ends an interval the drive spent outside
"operation enabled" (mask 0x6F, value 0x27), by the statusword of the SYNC before the sample;
the measured current elsewhere and before the first statusword.
"""

from __future__ import annotations

import numpy as np
import pytest

from analysis.parameters import Parameters
from analysis.schema import MODE_TORQUE, TIME
from can_bridge.logfiles import load_log
from can_bridge.run import RunConfig, run_bridge
from drake_systems import identify as I


def test_the_current_is_zero_only_where_the_drive_is_not_operation_enabled():
    """Statuswords at 0.1 s steps: switched on (0x23) until 0.2 s, operation enabled (0x27,
    and 0x1627 with voltage, remote and target-reached bits) until 0.5 s, quick stop active
    (0x07) after: the 1 kHz current keeps its values from 0.2 s to 0.5 s (and before the first
    statusword at 0.05 s), 0 elsewhere; a sample is judged by the statusword in force half a
    sample step (0.5 ms) before it, the first statusword by its own."""
    t = np.arange(0.0, 0.8, 0.001)
    current = 1.0 + np.sin(t)
    ts = np.array([0.05, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6])
    sw = np.array([0x23, 0x23, 0x27, 0x1627, 0x27, 0x07, 0x07], float)
    out = I.zero_where_disabled(current, t, (ts, sw))
    keep = (t < 0.0495) | ((t > 0.2004) & (t < 0.5004))
    assert np.array_equal(out[keep], current[keep])
    assert np.all(out[~keep] == 0.0)
    assert I.zero_where_disabled(current, t, None) is current
    enabled = I.zero_where_disabled(current, t, (ts, np.full(ts.size, 0x27, float)))
    assert np.array_equal(enabled, current)


def _bridge_cycle_log(status_offset_s: float, enabled: np.ndarray):
    """SYNC-cadence samples as ``pals bridge`` logs them (can_bridge/drive_node.py): at SYNC k
    the drive latches the controlword received in the period before, its TPDO1 carries the
    statusword of the state it entered (``status_offset_s`` after the SYNC) and the samples
    (the grid of the rig I/O TPDO1, 0.269 ms after the SYNC) the state at the SYNC instant,
    the end of the period before. The power stage is on over [SYNC k, SYNC k+1) while
    ``enabled[k]``; the current is 1 A at the end of an enabled period and 0 otherwise."""
    period = 5e-3
    k = np.arange(enabled.size)
    t = k * period + 0.269e-3
    ts = k * period + status_offset_s
    sw = np.where(enabled, 0x27, 0x07).astype(float)
    on_before = np.concatenate([[enabled[0]], enabled[:-1]])  # the period that ends at SYNC k
    return t, np.where(on_before, 1.0, 0.0), (ts, sw)


def test_the_current_at_the_sync_where_the_drive_disables_is_kept():
    """The bridge's last enabled period [SYNC 9, SYNC 10) carries current; at SYNC 10 the drive
    reports quick stop and the current at that instant (the end of the enabled period, 1 A),
    which the replay keeps (its current over [SYNC 9, SYNC 10) ramps to that sample's); from
    sample 11 on the stage was off over the sample's whole interval: 0 A. Enabled again at
    SYNC 15: sample 15 ends an interval with the stage off (0), 16 on carry current. The same
    with the drive's TPDO1 before or after the rig I/O's frame in the cycle."""
    enabled = np.ones(20, bool)
    enabled[10:15] = False
    for offset in (0.047e-3, 0.4e-3):
        t, true_current, status = _bridge_cycle_log(offset, enabled)
        noisy = np.where(true_current > 0.0, true_current, 0.004)  # the sensor's noise when off
        out = I.zero_where_disabled(noisy, t, status)
        assert np.array_equal(out, true_current), (offset, out)


class _ConstantTorque:
    """A law of the controller node's protocol: 0.5 N*m in torque mode every cycle."""

    mode = MODE_TORQUE

    def reset(self) -> None:
        pass

    def step(self, y):
        return 0.5, 0.0


def test_a_bridge_logs_last_enabled_current_reaches_the_replay(tmp_path):
    """A bridge run (virtual bus, lockstep, the protocol-test inertia plant, a constant 0.5 N*m
    law) ends with the controller's shutdown: the drive's first TPDOs saying it left operation
    enabled carry the current of the last enabled period, 0.5 / K_e = 0.98 A, which
    ``identify.prepare`` keeps; the samples after it (the stage off over their whole period,
    the plant's current 0) are 0 A."""
    cfg = RunConfig(
        scheme="torque",
        plant="inertia",
        law="test",
        duration_s=0.3,
        out_dir=str(tmp_path),
        formats=(".log",),
    )
    summary = run_bridge(cfg, law_factory=lambda cfg, overrides: _ConstantTorque())
    assert summary["exit_code"] == 0, summary["problems"]
    loaded = load_log(tmp_path / "bus.log")
    data = I.prepare(loaded, Parameters())
    status, current = loaded.signal("statusword"), loaded.signal("iq_A")
    sw = np.round(status["statusword"].to_numpy(float)).astype(int)
    on = (sw & I.OPERATION_ENABLED[0]) == I.OPERATION_ENABLED[1]
    first_off = int(np.flatnonzero(on[:-1] & ~on[1:])[0]) + 1  # the shutdown's SYNC
    iq_at = current["iq_A"].to_numpy(float)[first_off]
    assert iq_at == pytest.approx(0.5 / 0.51, abs=5.62e-3)  # the CAN step of the current
    t_off = status[TIME].to_numpy(float)[first_off] - status[TIME].to_numpy(float)[0]
    k = int(np.argmin(np.abs(data.time_s - t_off)))  # that SYNC's sample on the replay's grid
    assert data.iq_A[k] == pytest.approx(iq_at, rel=0.03)
    assert np.all(data.iq_A[k + 1 :] == 0.0)
