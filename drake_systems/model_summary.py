"""What ``pals model`` reports: parameters, geometry equivalents and natural frequencies.

numpy only (no pydrake): plain linear algebra on :class:`Parameters` and :class:`Geometry`, so it
runs on a gateway without Drake. Natural frequencies are those of the linearised passive quarter
car at static equilibrium: the 2-DOF model (z_s, z_u) with the strut's equivalents (eqs. 14, 15)
and the tyre, the LSS disengaged (the passive drive holds zero torque, the backlash gap is open at
rest); the shaft-motor mode sqrt(k_LSS / J_m) with the rocker held (eqs. 5-6); and, for
reference, the 3-DOF model (z_s, z_u, theta_LSS) with the backlash closed, the rocker inertia
acting as an inerter (beta1/beta2)^2 J_l between the masses (eqs. 11, 20). Undamped frequencies
are sqrt(eig(M^-1 K)) / 2 pi; damping ratios -Re(lambda) / |lambda| of the damped system.
"""

from __future__ import annotations

import math

import numpy as np

from analysis.parameters import Parameters
from drake_systems.geometry import Geometry


def _modes(
    m: np.ndarray, c: np.ndarray, k: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undamped frequencies [Hz] (ascending), damped |lambda| [Hz] and damping ratios, paired
    by order."""
    minv = np.linalg.inv(m)
    undamped = np.sqrt(np.sort(np.linalg.eigvals(minv @ k).real)) / (2.0 * math.pi)
    n = m.shape[0]
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ k, -minv @ c]])
    lam = np.linalg.eigvals(a)
    osc = lam[lam.imag > 0]  # one of each complex pair; overdamped modes are dropped
    order = np.argsort(np.abs(osc))
    osc = osc[order]
    return undamped, np.abs(osc) / (2.0 * math.pi), -osc.real / np.abs(osc)


def natural_frequencies(p: Parameters) -> dict:
    """Natural frequencies [Hz] and damping ratios [1] of the linearised passive quarter car."""
    eq = Geometry(p).equivalents()
    ms, mu = p.sprung_mass_kg, p.unsprung_mass_kg
    k, c = eq["k_sd_eq_N_per_m"], eq["c_sd_eq_Ns_per_m"]
    kt, ct = p.tyre_stiffness_N_per_m, p.tyre_damping_Ns_per_m
    m2 = np.diag([ms, mu])
    k2 = np.array([[k, -k], [-k, k + kt]])
    c2 = np.array([[c, -c], [-c, c + ct]])
    f2, fd2, z2 = _modes(m2, c2, k2)

    # 3-DOF, backlash closed: q = [z_s, z_u, theta_LSS]; shaft twist theta_LSS - r (z_u - z_s)
    # with r = beta1/beta2 [rad/m]; rocker inertia J_l r^2 between the masses.
    r = eq["beta1_over_beta2_rad_per_m"]
    kl, cl = p.lss_stiffness_Nm_per_rad, p.lss_damping_Nms_per_rad
    jl, jm = p.rocker_inertia_kgm2, p.motor_side_inertia_kgm2
    g = np.array([r, -r, 1.0])  # d(twist)/dq with twist = theta_LSS - r (z_u - z_s)
    d = np.array([-1.0, 1.0, 0.0])  # d(l_s)/dq
    m3 = np.diag([ms, mu, jm]) + jl * r * r * np.outer(d, d)
    k3 = np.zeros((3, 3))
    k3[:2, :2] = k2
    k3 += kl * np.outer(g, g)
    c3 = np.zeros((3, 3))
    c3[:2, :2] = c2
    c3 += cl * np.outer(g, g)
    f3, fd3, z3 = _modes(m3, c3, k3)

    return {
        "sprung_hz": float(f2[0]),
        "unsprung_hz": float(f2[1]),
        "shaft_motor_hz": math.sqrt(kl / jm) / (2.0 * math.pi),
        "sprung_damping_ratio": float(z2[0]) if z2.size > 0 else float("nan"),
        "unsprung_damping_ratio": float(z2[1]) if z2.size > 1 else float("nan"),
        "backlash_closed_hz": [float(f) for f in f3],
        "backlash_closed_damping_ratio": [float(z) for z in z3],
    }


def model_summary(p: Parameters) -> dict:
    """The ``pals model --json`` document (see ``pals_cli/model.py`` for the keys)."""
    eq = Geometry(p).equivalents()
    betas = Geometry(p).betas(p.wishbone_angle_eq_rad)
    return {
        "parameters": {
            row["name"]: {
                "value": row["value"],
                "unit": row["unit"],
                "source": row["source"],
                "description": row["description"],
            }
            for row in p.table()
        },
        "equivalent": {
            **{k: float(v) for k, v in eq.items()},
            "scrub_rate_m_per_rad": float(betas["scrub_rate_m_per_rad"]),
            "lower_wishbone_angle_eq_rad": p.wishbone_angle_eq_rad,
        },
        "natural_frequencies_hz": natural_frequencies(p),
    }
