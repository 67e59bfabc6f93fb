"""The H-infinity schemes at run time: the control law at one SYNC, in physical units.

:class:`SchemeLaw` turns the measurements sampled at SYNC k (suspension deflection, sprung
acceleration) into the drive command for SYNC k+1 and the /control values, from a design of
:mod:`drake_systems.hinf` (the synthesis); :class:`SchemeController` keeps its state. The Drake
scheme (``drake_systems.controllers``), the compiled engine and the CAN controller node (handed
it by ``pals_cli``) all run this code. numpy / python-control only, no pydrake.
"""

from __future__ import annotations

import functools

import numpy as np

from analysis.parameters import Parameters
from analysis.schema import MODE_POSITION, MODE_TORQUE
from drake_systems import backlash_df, hinf
from drake_systems.geometry import MATH_OPS, Geometry
from drake_systems.hinf import HinfDesign

__all__ = ["MODE_POSITION", "MODE_TORQUE", "SchemeController", "SchemeLaw"]


class SchemeLaw:
    """Stateless control law of one scheme at one SYNC, in physical units.

    ``compute(x, y) -> (x_next, command, control)`` with y = [dl_s (m), zddot_s (m/s^2)] sampled
    at SYNC k; ``command`` = [mode_of_operation, target_torque_Nm (motor shaft),
    target_lss_angle_rad (from equilibrium)] (``drive.DRIVE_COMMAND_NAMES``) to take effect at
    SYNC k+1; ``control`` = [control_effort, rocker_torque_ref_Nm, lss_angle_ref_rad] (/control).

    * torque: T_RC* = K(y) [N*m]; T_em* = T_RC*/G_gbx, mode 10 (no loss or backlash compensation).
    * position (Fig. 12, eq. 25): dl_TOR* = K(y) [m]. The shaft must be twisted by
      theta_LSS - theta_RC = (beta1/beta2) dl_TOR (eq. 11, 19: the linear equivalent twist), and the
      backlash divides the transmitted stiffness by epsilon (eq. 29), so
      dtheta_LSS* = dtheta_RC(dl_s) + dl_TOR*/(epsilon beta(dl_s)), beta = beta2/beta1 (eq. 25) at
      the measured deflection and dtheta_RC(dl_s) the rocker angle from the exact kinematics.
      Its first-order form is the paper's dtheta_LSS* = (dl_s + dl_TOR*/epsilon)/beta(dl_s)
      (dl_LSS = dl_s + dl_TOR, dl_LSS = beta dtheta_LSS); the exact rocker angle removes the
      geometric error of that product (0.2 mrad at 10 mm deflection). Mode 8.
      rocker_torque_ref_Nm = k_LSS dl_TOR*/beta: the torque the H-inf loop asks for.
    """

    def __init__(self, scheme: str, p: Parameters | None = None, design: HinfDesign | None = None):
        self.p = p or Parameters()
        self.scheme = scheme
        self.design = design or hinf.design(scheme, self.p)
        self.controller = self.design.discrete(self.p.control_rate_hz)
        self.geometry = Geometry(self.p)
        self.epsilon = backlash_df.epsilon(self.p) if scheme == "position" else 1.0
        self._rocker0 = float(self.geometry.kinematics(self.p.wishbone_angle_eq_rad).rocker_angle)
        # (beta, rocker angle) per measured deflection: a pure function of dl_s, memoised (exact
        # values). On the bus the deflection arrives quantized (10 um steps), so a run keeps
        # revisiting a few thousand values; continuous inputs just miss.
        self._geometry_terms = functools.lru_cache(maxsize=8192)(self._geometry_terms_uncached)

    def _geometry_terms_uncached(self, dl_s: float) -> tuple[float, float]:
        return float(self.geometry.beta_lss(dl_s)), self.rocker_angle_rad(dl_s)

    @property
    def nstates(self) -> int:
        return self.controller.nstates

    @property
    def period_s(self) -> float:
        return self.controller.dt

    def rocker_angle_rad(self, dl_s: float) -> float:
        """theta_RC - theta_RC0 [rad] at the deflection increment dl_s [m] (exact kinematics)."""
        th = float(self.geometry.theta_from_deflection(float(dl_s)))
        return float(self.geometry.kinematics(th, MATH_OPS).rocker_angle) - self._rocker0

    def lss_angle_target_rad(
        self, dl_s: float, dl_tor_m: float, beta: float | None = None
    ) -> float:
        """theta_LSS* [rad] from dl_TOR* (eq. (25) with epsilon); ``beta`` [m/rad]:
        beta_lss(dl_s) if already known."""
        beta = float(self.geometry.beta_lss(float(dl_s))) if beta is None else beta
        return self.rocker_angle_rad(dl_s) + dl_tor_m / (self.epsilon * beta)

    def compute(self, x: np.ndarray, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        K = self.controller
        y = np.asarray(y, dtype=float).reshape(2)
        x = np.asarray(x, dtype=float)
        u = float((K.C @ x + K.D @ y)[0])
        x_next = K.A @ x + K.B @ y
        if self.scheme == "torque":
            command = np.array([MODE_TORQUE, u / self.p.gearbox_ratio, 0.0])
            control_ = np.array([u, u, 0.0])
        else:
            beta, rocker = self._geometry_terms(float(y[0]))  # m/rad, rad
            target = rocker + u / (self.epsilon * beta)  # = lss_angle_target_rad(y[0], u)
            torque = self.p.lss_stiffness_Nm_per_rad * u / beta
            command = np.array([MODE_POSITION, 0.0, target])
            control_ = np.array([u, torque, target])
        return x_next, command, control_


class SchemeController:
    """:class:`SchemeLaw` with its state: ``step(y) -> (command, control)``, ``reset()``."""

    def __init__(self, scheme: str, p: Parameters | None = None, design: HinfDesign | None = None):
        self.law = SchemeLaw(scheme, p, design)
        self.x = np.zeros(self.law.nstates)

    @property
    def period_s(self) -> float:
        """The law's sample period [s] (one SYNC period)."""
        return self.law.period_s

    def reset(self) -> None:
        self.x = np.zeros(self.law.nstates)

    def step(self, y) -> tuple[np.ndarray, np.ndarray]:
        self.x, command, control_ = self.law.compute(self.x, y)
        return command, control_
