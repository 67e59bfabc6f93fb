"""The replay's integration written out in Python, for the replay kernels' tests: inputs linear
in each sample interval, classic RK4 with ``n_sub`` substeps, the state at each sample."""

from __future__ import annotations

import numpy as np


def rk4_replay(f, dt, n_sub, z, iq, x0):
    """(states [n, 7], f at each sample [n, 7]) of dx/dt = f(x, z_r, zdot_r, i_q) driven by the
    road ``z`` [m] and current ``iq`` [A] sampled every ``dt`` [s], from ``x0``."""
    x, h, n = np.array(x0, float), dt / n_sub, len(z)
    states, slopes = np.empty((n, len(x))), np.empty((n, len(x)))
    for i in range(n):
        j = min(i, n - 2)
        zd, di = (z[j + 1] - z[j]) / dt, (iq[j + 1] - iq[j]) / dt
        states[i], slopes[i] = x, f(x, z[i], zd, iq[i])
        for s in range(n_sub if i < n - 1 else 0):
            za, ia = z[i] + zd * (s * h), iq[i] + di * (s * h)
            k1 = f(x, za, zd, ia)
            k2 = f(x + 0.5 * h * k1, za + 0.5 * h * zd, zd, ia + 0.5 * h * di)
            k3 = f(x + 0.5 * h * k2, za + 0.5 * h * zd, zd, ia + 0.5 * h * di)
            k4 = f(x + h * k3, za + h * zd, zd, ia + h * di)
            x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return states, slopes
