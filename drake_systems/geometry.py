"""Planar kinematics of the PALS corner: double wishbone + rocker-pushrod four-bar + strut.

No pydrake import here: the same formulas are evaluated with numpy (``NUMPY_OPS``) for the
design checks, the scipy reference model and the position controller's beta(dl_s), and with
``pydrake.symbolic`` (``drake_systems.symbolic_ops.SYMBOLIC_OPS``) to build the Drake plant.

Body frame (moves with the sprung mass): y lateral outboard, z up, lower-wishbone pivot A at the
origin; the corner's one degree of freedom is the lower-wishbone angle theta_LW
(counter-clockwise from +y: wheel up = theta_LW up). The points and the assembly branch:
:class:`Geometry`. Suspension deflection l_s = z_u - z_s = z_W + const (compression positive);
eq. (12): beta1 = d theta_RC/d theta_LW, beta2 = d l_s/d theta_LW, beta3 = d l_SD/d theta_LW.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from analysis.parameters import Parameters

NUMPY_OPS = SimpleNamespace(
    sin=np.sin,
    cos=np.cos,
    sqrt=np.sqrt,
    atan2=np.arctan2,
    tanh=np.tanh,
    maximum=np.maximum,
    minimum=np.minimum,
    where=np.where,
    abs=np.abs,
)

#: The same functions on Python floats (the per-period scalar paths: the position controller's
#: beta(dl_s) and rocker angle); numpy's ufuncs cost ~1 us per scalar call, math's ~0.05 us. The
#: values agree to the last bit or one ulp.
MATH_OPS = SimpleNamespace(
    sin=math.sin,
    cos=math.cos,
    sqrt=math.sqrt,
    atan2=math.atan2,
    tanh=math.tanh,
    maximum=max,
    minimum=min,
    where=lambda c, a, b: a if c else b,
    abs=abs,
)


@dataclass(frozen=True)
class Kinematics:
    """Positions of the corner at one theta_LW (arrays or symbolic expressions)."""

    wheel_y: object  #: m, W lateral
    wheel_z: object  #: m, W vertical (= l_s + const)
    rocker_angle: object  #: rad, theta_RC of K->J from +y
    strut_length: object  #: m, l_SD = |G-E|
    joint_y: object  #: m, J
    joint_z: object  #: m, J


class Geometry:
    """Kinematics and eq. (12)-(20) equivalents from the hard points in :class:`Parameters`.

    In the body frame, at the lower-wishbone angle th = theta_LW:

    * wheel centre W = A + L_w (cos th, sin th): the upper and lower wishbones form a
      parallelogram, so the upright translates; W moves on an arc, hence the lateral scrub
      y_W - y_W0;
    * strut/pushrod lower mount E = A + r_E (cos th, sin th); strut G-E with G fixed on the body;
    * rocker K-J with K (LSS axis) fixed on the body, |K-J| = l_RC; pushrod J-E with
      |J-E| = l_PR. J is the intersection of circle(K, l_RC) and circle(E, l_PR) on the branch
      with the pushrod to the left of K->E (the assembly of the design point).
    """

    def __init__(self, p: Parameters):
        self.p = p

    def kinematics(self, theta_lw, ops=NUMPY_OPS) -> Kinematics:
        p = self.p
        c, s = ops.cos(theta_lw), ops.sin(theta_lw)
        ey, ez = p.strut_mount_radius_m * c, p.strut_mount_radius_m * s
        ky, kz = p.rocker_pivot_y_m, p.rocker_pivot_z_m
        dy, dz = ey - ky, ez - kz
        d = ops.sqrt(dy * dy + dz * dz)
        lrc, lpr = p.rocker_length_m, p.pushrod_length_m
        a = (lrc * lrc - lpr * lpr + d * d) / (2.0 * d)
        h = ops.sqrt(lrc * lrc - a * a)
        jy = ky + (a * dy - h * dz) / d
        jz = kz + (a * dz + h * dy) / d
        return Kinematics(
            wheel_y=p.wishbone_length_m * c,
            wheel_z=p.wishbone_length_m * s,
            rocker_angle=ops.atan2(jz - kz, jy - ky),
            strut_length=ops.sqrt((ey - p.strut_top_y_m) ** 2 + (ez - p.strut_top_z_m) ** 2),
            joint_y=jy,
            joint_z=jz,
        )

    # -- numeric derivatives (numpy only): design checks and the position controller ---------
    def _fd(self, theta: float, h: float = 1e-5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ops = MATH_OPS if isinstance(theta, float) else NUMPY_OPS

        def f(t):
            k = self.kinematics(t, ops)
            return np.array([k.rocker_angle, k.wheel_z, k.strut_length, k.wheel_y], dtype=float)

        f0, fp, fm = f(theta), f(theta + h), f(theta - h)
        return f0, (fp - fm) / (2 * h), (fp - 2 * f0 + fm) / (h * h)

    def betas(self, theta: float) -> dict[str, float]:
        """beta1 [rad/rad], beta2 [m/rad], beta3 [m/rad] of eq. (12) and their theta-derivatives."""
        _, d1, d2 = self._fd(theta)
        return {
            "beta1": d1[0],
            "beta2": d1[1],
            "beta3": d1[2],
            "scrub_rate_m_per_rad": d1[3],
            "dbeta1": d2[0],
            "dbeta2": d2[1],
            "dbeta3": d2[2],
        }

    def _beta2_over_beta1(self, theta: float) -> float:
        """betas(theta)["beta2"] / betas(theta)["beta1"] from one finite-difference stencil (the
        position controller evaluates it every period)."""
        _, d1, _ = self._fd(theta)
        return d1[1] / d1[0]

    def strut_free_length_m(self) -> float:
        """l_SD0 such that theta_LW = wishbone_angle_eq_rad is the static equilibrium.

        With the actuator torque-free (T_s = 0 at equilibrium) the theta_LW balance of the
        potential gives k_SD (l_SD - l_SD0) beta3 / beta2 = m_s g: the strut carries the sprung
        weight through the motion ratio beta3/beta2.
        """
        p = self.p
        th0 = p.wishbone_angle_eq_rad
        b = self.betas(th0)
        l_sd = float(self.kinematics(th0).strut_length)
        return l_sd - p.sprung_mass_kg * p.gravity_m_s2 / (
            p.strut_stiffness_N_per_m * b["beta3"] / b["beta2"]
        )

    def equivalents(self, theta: float | None = None) -> dict[str, float]:
        """k_SD^eq (eq. 14, both terms), c_SD^eq (eq. 15), k_LSS^eq (eq. 20) at theta_LW."""
        p = self.p
        th = p.wishbone_angle_eq_rad if theta is None else theta
        b = self.betas(th)
        ratio = b["beta3"] / b["beta2"]
        stretch = float(self.kinematics(th).strut_length) - self.strut_free_length_m()
        k_sd = p.strut_stiffness_N_per_m
        k_eq = k_sd * ratio**2 + k_sd * stretch / b["beta2"] ** 2 * (
            b["dbeta3"] - ratio * b["dbeta2"]
        )
        b12 = b["beta1"] / b["beta2"]
        return {
            "beta1_rad_per_rad": b["beta1"],
            "beta2_m_per_rad": b["beta2"],
            "beta3_m_per_rad": b["beta3"],
            "beta1_over_beta2_rad_per_m": b12,
            "beta3_over_beta2": ratio,
            "k_sd_eq_N_per_m": k_eq,
            "c_sd_eq_Ns_per_m": p.strut_damping_Ns_per_m * ratio**2,
            "k_lss_eq_N_per_m": b12**2 * p.lss_stiffness_Nm_per_rad,
            "strut_preload_N": -k_sd * stretch,
            "strut_free_length_m": self.strut_free_length_m(),
        }

    def theta_from_deflection(self, dl_s: np.ndarray | float) -> np.ndarray:
        """theta_LW from the measured deflection increment l_s - l_s0 (inverts l_s = L sin th)."""
        p = self.p
        z0 = p.wishbone_length_m * math.sin(p.wishbone_angle_eq_rad)
        if isinstance(dl_s, float):  # the controller's per-period scalar (NaN stays NaN)
            arg = (dl_s + z0) / p.wishbone_length_m
            return math.asin(min(1.0, max(-1.0, arg))) if arg == arg else math.nan
        arg = np.clip((np.asarray(dl_s, dtype=float) + z0) / p.wishbone_length_m, -1.0, 1.0)
        return np.arcsin(arg)

    def beta_lss(self, dl_s: np.ndarray | float) -> np.ndarray:
        """eq. (25): beta(dl_s) = dl_LSS/dtheta_LSS = beta2/beta1 [m/rad] at the measured
        deflection."""
        th = np.atleast_1d(self.theta_from_deflection(dl_s))
        out = np.array([self._beta2_over_beta1(float(t)) for t in th])
        return out if np.ndim(dl_s) else out[0]
