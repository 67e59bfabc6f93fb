"""The replay written out in Python, for the replay kernel's tests: its equations from the
Diagram's numpy models (rig.py's mass-matrix solve, shaft.py, the motor side of drive.py) and its
integration (inputs linear in each sample interval, classic RK4 with ``n_sub`` substeps)."""

from __future__ import annotations

import numpy as np

from analysis.parameters import Parameters
from drake_systems.drive import DRIVE_STATE_NAMES, drive_evaluate
from drake_systems.rig import RigModel
from drake_systems.shaft import shaft_evaluate


def numpy_replay_derivatives(p: Parameters, x, z_r, zd_r, iq, rig: RigModel | None = None):
    """dx/dt [SI] in the replay's state order (z_s, theta_LW, their rates, the backlash key,
    theta_LSS, omega_LSS) at road z_r [m], zdot_r [m/s] and current i_q [A]: rig.py on the
    four-bar polynomials (``rig``: ``RigModel(p)`` if not given), shaft.py and drive.py (numpy),
    as the Diagram wires them."""
    m = RigModel(p) if rig is None else rig
    lk = m.kinematics(x[1])
    rc = lk.rocker_angle - m.rocker_angle0_rad
    sh = shaft_evaluate(x[4], [x[5], x[6], rc, lk.beta1 * x[3]], p)
    rg = m.evaluate(x[:4], [z_r, zd_r, sh["rocker_torque_Nm"]])
    xd = np.zeros(len(DRIVE_STATE_NAMES))
    xd[DRIVE_STATE_NAMES.index("iq")] = iq
    xd[DRIVE_STATE_NAMES.index("theta_lss")] = x[5]
    xd[DRIVE_STATE_NAMES.index("omega_lss")] = x[6]
    dr = drive_evaluate(xd, [10.0, 0.0, 0.0, sh["rocker_torque_Nm"]], p)["derivatives"]
    return np.array([*rg["derivatives"], *sh["derivatives"], dr[5], dr[6]], float)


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
