"""Elastic linear equivalent model of the PALS quarter car (Section III, eqs. 13-22).

numpy / python-control only (no pydrake): the H-inf synthesis runs on a gateway without Drake.
Sign conventions (``analysis/schema.py``): z up positive from static equilibrium; suspension
deflection l_s = z_u - z_s and tyre deflection l_t = z_r - z_u (compression positive). State,
outputs and inputs of eq. (22)::

    x = [zdot_s (m/s), zdot_u (m/s), dl_s (m), dl_t (m)]
    y = [zdot_s (m/s), dl_s (m), dl_t (m), zddot_s (m/s^2)]    (zddot_s: the H-inf objective)
    u = [zdot_r (m/s), dl_TOR (m)]          with dl_TOR = dl_LSS - dl_s (eq. 22)

:func:`model` gives it for either scheme: the torque scheme's input is the rocker torque T_RC
[N*m], acting as F = T_RC beta1/beta2 [N] in l_s. The force balance and the corrected unsprung
equation: docs/control.md, "Linear equivalent model".
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from analysis.parameters import Parameters
from drake_systems.geometry import Geometry

STATE_NAMES = (
    "sprung_velocity_m_s",
    "unsprung_velocity_m_s",
    "suspension_deflection_m",
    "tyre_deflection_m",
)
OUTPUT_NAMES = (
    "sprung_velocity_m_s",
    "suspension_deflection_m",
    "tyre_deflection_m",
    "sprung_acceleration_m_s2",
)
ROAD_INPUT = "road_velocity_m_s"
POSITION_INPUT = "dl_tor_m"  #: dl_TOR = dl_LSS - dl_s [m]
TORQUE_INPUT = "rocker_torque_Nm"  #: T_RC [N*m]


@dataclass(frozen=True)
class Equivalents:
    """Constant equivalents at static equilibrium (eqs. 14, 15, 20) and the masses, SI units."""

    m_s_kg: float
    m_u_kg: float
    k_sd_eq_N_per_m: float
    c_sd_eq_Ns_per_m: float
    k_lss_eq_N_per_m: float
    k_t_N_per_m: float
    c_t_Ns_per_m: float
    beta1_over_beta2_rad_per_m: float  #: d theta_RC / d l_s
    k_lss_Nm_per_rad: float

    @classmethod
    def from_parameters(cls, p: Parameters) -> "Equivalents":
        eq = Geometry(p).equivalents()
        return cls(
            m_s_kg=p.sprung_mass_kg,
            m_u_kg=p.unsprung_mass_kg,
            k_sd_eq_N_per_m=float(eq["k_sd_eq_N_per_m"]),
            c_sd_eq_Ns_per_m=float(eq["c_sd_eq_Ns_per_m"]),
            k_lss_eq_N_per_m=float(eq["k_lss_eq_N_per_m"]),
            k_t_N_per_m=p.tyre_stiffness_N_per_m,
            c_t_Ns_per_m=p.tyre_damping_Ns_per_m,
            beta1_over_beta2_rad_per_m=float(eq["beta1_over_beta2_rad_per_m"]),
            k_lss_Nm_per_rad=p.lss_stiffness_Nm_per_rad,
        )

    @property
    def torque_per_dl_tor_Nm_per_m(self) -> float:
        """T_RC / dl_TOR = k_LSS * beta1/beta2 [N*m/m] (twist (beta1/beta2) dl_TOR, eq. 11)."""
        return self.k_lss_Nm_per_rad * self.beta1_over_beta2_rad_per_m


def _force_input_model(e: Equivalents) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) with inputs [zdot_r (m/s), F (N)], F the generalized force towards
    compression."""
    ms, mu = e.m_s_kg, e.m_u_kg
    k, c, kt, ct = e.k_sd_eq_N_per_m, e.c_sd_eq_Ns_per_m, e.k_t_N_per_m, e.c_t_Ns_per_m
    # x = [zs', zu', dl_s, dl_t];  dl_s' = zu' - zs';  dl_t' = zr' - zu'
    A = np.array(
        [
            [-c / ms, c / ms, k / ms, 0.0],
            [c / mu, -(c + ct) / mu, -k / mu, kt / mu],
            [-1.0, 1.0, 0.0, 0.0],
            [0.0, -1.0, 0.0, 0.0],
        ]
    )
    B = np.array(
        [
            [0.0, -1.0 / ms],
            [ct / mu, 1.0 / mu],
            [0.0, 0.0],
            [1.0, 0.0],
        ]
    )
    C = np.vstack([np.eye(4)[[0, 2, 3]], A[0]])
    D = np.vstack([np.zeros((3, 2)), B[0]])
    return A, B, C, D


def position_model(p: Parameters | None = None) -> control.StateSpace:
    """Eq. (21)-(22) (unsprung equation corrected), inputs [zdot_r (m/s), dl_TOR (m)]."""
    e = Equivalents.from_parameters(p or Parameters())
    A, B, C, D = _force_input_model(e)
    scale = np.diag([1.0, e.k_lss_eq_N_per_m])  # F = k_LSS^eq * dl_TOR
    return control.ss(
        A,
        B @ scale,
        C,
        D @ scale,
        inputs=[ROAD_INPUT, POSITION_INPUT],
        outputs=list(OUTPUT_NAMES),
        states=list(STATE_NAMES),
        name="pals_linear_position",
    )


def torque_model(p: Parameters | None = None) -> control.StateSpace:
    """Same plant with the rocker torque as input: [zdot_r (m/s), T_RC (N*m)],
    F = T_RC*beta1/beta2."""
    e = Equivalents.from_parameters(p or Parameters())
    A, B, C, D = _force_input_model(e)
    scale = np.diag([1.0, e.beta1_over_beta2_rad_per_m])
    return control.ss(
        A,
        B @ scale,
        C,
        D @ scale,
        inputs=[ROAD_INPUT, TORQUE_INPUT],
        outputs=list(OUTPUT_NAMES),
        states=list(STATE_NAMES),
        name="pals_linear_torque",
    )


def model(scheme: str, p: Parameters | None = None) -> control.StateSpace:
    """``"torque"`` -> :func:`torque_model`, ``"position"`` -> :func:`position_model`."""
    if scheme == "torque":
        return torque_model(p)
    if scheme == "position":
        return position_model(p)
    raise ValueError(f"unknown control scheme {scheme!r} (torque|position)")


def passive_modes_hz(p: Parameters | None = None) -> tuple[float, float]:
    """Undamped natural frequencies [Hz] of the passive model (u = 0): body and wheel-hop modes."""
    sys = position_model(p)
    w = np.sort(np.abs(np.linalg.eigvals(sys.A)))
    return float(w[0] / (2 * np.pi)), float(w[-1] / (2 * np.pi))
