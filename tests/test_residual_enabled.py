"""The replay's current where the drive's power stage is off (CiA 402 statusword).

``identify.zero_where_disabled``: 0 A where the last statusword is not "operation enabled"
(mask 0x6F, value 0x27), the measured current elsewhere and before the first statusword.
"""

from __future__ import annotations

import numpy as np

from drake_systems import identify as I


def test_the_current_is_zero_only_where_the_drive_is_not_operation_enabled():
    """Statuswords at 0.1 s steps: switched on (0x23) until 0.2 s, operation enabled (0x27,
    and 0x1627 with voltage, remote and target-reached bits) until 0.5 s, quick stop active
    (0x07) after: the 1 kHz current keeps its values from 0.2 s to 0.5 s (and before the first
    statusword at 0.05 s), 0 elsewhere."""
    t = np.arange(0.0, 0.8, 0.001)
    current = 1.0 + np.sin(t)
    ts = np.array([0.05, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6])
    sw = np.array([0x23, 0x23, 0x27, 0x1627, 0x27, 0x07, 0x07], float)
    out = I.zero_where_disabled(current, t, (ts, sw))
    keep = (t < 0.05) | ((t >= 0.2) & (t < 0.5))
    assert np.array_equal(out[keep], current[keep])
    assert np.all(out[~keep] == 0.0)
    assert I.zero_where_disabled(current, t, None) is current
    enabled = I.zero_where_disabled(current, t, (ts, np.full(ts.size, 0x27, float)))
    assert np.array_equal(enabled, current)
