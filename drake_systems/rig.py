"""Quarter-car rig: sprung mass on its rail, double-wishbone corner, rocker tied to the wishbone.

Lagrange in q = [z_s [m] from static equilibrium, theta_LW [rad] absolute]: m_s on the rail,
m_u at the wheel centre (moving up and sideways: scrub), the rocker inertia J_l turning with
theta_RC(theta_LW); generalized forces from gravity, the strut, the tyre (no tension), rail and
plate friction, the candidate effects of ``pals residual`` (0 by default, then left out) and the
shaft torque T_s beta1. The four-bar derivatives are exact (implicit differentiation of the
closure), in numpy and in symbolic Expressions alike. The equations: docs/model.md, "Rig".

State x = [z_s, theta_LW, zdot_s, thetadot_LW]; input u = [z_r, zdot_r, T_s]. The Diagram's plant
is ``dynamics.make_plant_systems`` (rows in the coefficient form of :meth:`RigModel.evaluate`).
The rig alone: :func:`make_rig_system` (state output only: a rig -> shaft -> rig loop is not
algebraic), :func:`make_kinematics_systems` (four-bar polynomials), and the stateless
:func:`make_rig_signals_system` (input-dependent schema signals; tests, ``linear_model``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from analysis.parameters import (
    KINEMATICS_RANGE_RAD,
    Parameters,
)  # the range: theta_LW of the polynomial kinematics
from analysis.schema import BODY, SUSPENSION, WHEEL
from drake_systems.geometry import NUMPY_OPS, Geometry

RIG_STATE_NAMES = ("z_s", "theta_lw", "zdot_s", "thetadot_lw")
#: Outputs of the kinematics (powers system + AffineSystem, input: the rig state): rocker angle
#: from equilibrium [rad], beta1 [rad/rad], beta1' [rad/rad^2], l_SD [m], beta3 [m/rad].
KINEMATICS_OUTPUTS = (
    "rocker_angle_rad",
    "beta1_rad_per_rad",
    "dbeta1_rad_per_rad2",
    "strut_length_m",
    "beta3_m_per_rad",
)
#: Rig input: road [z_r, zdot_r], shaft torque T_s, and the kinematics outputs.
RIG_INPUT_NAMES = ("road_position_m", "road_velocity_m_s", "rocker_torque_Nm") + KINEMATICS_OUTPUTS
#: Schema signals of the rig, in schema order of /rig/body, /rig/wheel, /rig/suspension.
RIG_SIGNAL_NAMES = BODY.signal_names + WHEEL.signal_names + SUSPENSION.signal_names
#: Outputs of the rig-signals system: ``RIG_SIGNAL_NAMES`` and the rocker speed [rad/s].
RIG_SIGNALS_OUTPUTS = RIG_SIGNAL_NAMES + ("rocker_speed_rad_s",)


@dataclass(frozen=True)
class Linkage:
    """Corner kinematics at one theta_LW with the derivatives the dynamics need."""

    rocker_angle: Any  #: rad, theta_RC (absolute)
    beta1: Any  #: rad/rad, dtheta_RC/dtheta_LW
    dbeta1: Any  #: rad/rad^2
    wheel_y: Any  #: m
    wheel_z: Any  #: m
    beta2: Any  #: m/rad, dz_W/dtheta_LW = dl_s/dtheta_LW
    dbeta2: Any  #: m/rad^2
    scrub_rate: Any  #: m/rad, dy_W/dtheta_LW
    dscrub_rate: Any  #: m/rad^2
    strut_length: Any  #: m, l_SD
    beta3: Any  #: m/rad, dl_SD/dtheta_LW


def linkage(theta, p: Parameters, ops=NUMPY_OPS) -> Linkage:
    """Kinematics + exact first/second derivatives of the four-bar (docs/model.md, "Rig")."""
    k = Geometry(p).kinematics(theta, ops)
    c, s = ops.cos(theta), ops.sin(theta)
    r_e, l_rc, l_w = p.strut_mount_radius_m, p.rocker_length_m, p.wishbone_length_m
    ey, ez = r_e * c, r_e * s
    dey, dez = -r_e * s, r_e * c  # dE/dth; d2E/dth2 = -E (E on a circle about A = origin)
    uy = (k.joint_y - p.rocker_pivot_y_m) / l_rc  # u = (cos phi, sin phi), unit K->J
    uz = (k.joint_z - p.rocker_pivot_z_m) / l_rc
    upy, upz = -uz, uy  # du/dphi
    dy, dz = k.joint_y - ey, k.joint_z - ez  # D = J - E, |D| = l_PR
    # Partial derivatives of F(phi, th) = D.D - l_PR^2.
    f_phi = 2.0 * l_rc * (dy * upy + dz * upz)
    f_th = -2.0 * (dy * dey + dz * dez)
    f_phiphi = 2.0 * l_rc * l_rc - 2.0 * l_rc * (dy * uy + dz * uz)
    f_thth = 2.0 * r_e * r_e + 2.0 * (dy * ey + dz * ez)
    f_thphi = -2.0 * l_rc * (upy * dey + upz * dez)
    beta1 = -f_th / f_phi
    dbeta1 = -(f_thth + 2.0 * f_thphi * beta1 + f_phiphi * beta1 * beta1) / f_phi
    sy, sz = ey - p.strut_top_y_m, ez - p.strut_top_z_m
    l_sd = k.strut_length
    return Linkage(
        rocker_angle=k.rocker_angle,
        beta1=beta1,
        dbeta1=dbeta1,
        wheel_y=k.wheel_y,
        wheel_z=k.wheel_z,
        beta2=l_w * c,
        dbeta2=-l_w * s,
        scrub_rate=-l_w * s,
        dscrub_rate=-l_w * c,
        strut_length=l_sd,
        beta3=(sy * dey + sz * dez) / l_sd,
    )


ROCKER_POLY_DEGREE = 14  #: theta_RC error < 1e-10 rad, beta1 < 1e-7 relative over the range
STRUT_POLY_DEGREE = 10  #: l_SD error < 1e-12 m
#: Degree of the fits of the theta-only acceleration coefficients (``ACCELERATION_COEFFICIENTS``):
#: each within 5e-10 of its largest value over the range (th_velocity 4.1e-10, the rest < 6e-11;
#: tested).
COEFFICIENT_POLY_DEGREE = 15

#: theta_LW-only coefficients of the plant's accelerations
#: (:meth:`RigModel.acceleration_coefficients`): the shaft's rocker angle from equilibrium [rad]
#: and beta1 [rad/rad], the wheel height from equilibrium l_w sin(th) - z_W0 [m] and
#: beta2 = l_w cos(th) [m/rad], then with A = m_s beta2/det, B = m11/det, C = m_u beta2/det,
#: D = (m22 - m_u beta2^2)/det, E = m22/det (det = m11 m22 - m12^2, the mass matrix's
#: determinant) the products the two rows multiply the tyre force F, the shaft torque T_s, the
#: strut stretch e = l_SD - l_SD0, the strut rate and thetadot^2 by (see ``RigModel.evaluate``;
#: a curved linkage's preload spring is with the strut's: B (beta3 e + r x beta2), CurvedLinkage).
ACCELERATION_COEFFICIENTS = (
    "rocker_angle_rad",
    "beta1_rad_per_rad",
    "wheel_height_m",
    "beta2_m_per_rad",
    "th_tyre",
    "th_shaft",
    "th_strut_stretch",
    "th_strut_rate",
    "th_velocity",
    "z_tyre",
    "z_shaft",
    "z_strut_stretch",
    "z_strut_rate",
    "z_velocity",
)
#: Added to ``ACCELERATION_COEFFICIENTS`` when a friction or candidate strut effect is on
#: (``RigModel.coefficient_names``): B, C, E and the strut's l_SD, beta3 and the scrub rate.
EXTRA_COEFFICIENTS = (
    "inv_mass_b",
    "inv_mass_c",
    "inv_mass_e",
    "strut_length_m",
    "beta3_m_per_rad",
    "scrub_rate_m_per_rad",
)


class Poly1D:
    """Polynomial in x = (theta - centre)/half_width (power basis), with exact derivative polys.

    The four-bar's closed form (atan2 of nested square roots) expands into a ~7000-node
    Expression tree once differentiated and substituted into the mass matrix, which Drake's
    SymbolicVectorSystem re-walks at every evaluation (~130 us). A Chebyshev fit of
    theta_RC(theta_LW) and l_SD(theta_LW) on Chebyshev nodes, converted to a power series,
    is exact to the figures above; beta1, beta1' and beta3 are its exact derivatives, so the
    dynamics stay self-consistent (beta1 = d theta_RC / d theta_LW). In the Diagram the powers
    x^1..x^n come from one small SymbolicVectorSystem and the polynomials from a C++
    AffineSystem (a Horner chain costs two pow() calls per step in Drake's Expression::Evaluate).
    """

    def __init__(self, f, lo: float, hi: float, degree: int, n_nodes: int = 200):
        import numpy as np
        from numpy.polynomial import chebyshev, polynomial

        self.centre, self.half_width = 0.5 * (lo + hi), 0.5 * (hi - lo)
        xs = np.cos(np.pi * (np.arange(n_nodes) + 0.5) / n_nodes)
        coef = chebyshev.cheb2poly(
            chebyshev.chebfit(xs, f(self.centre + self.half_width * xs), degree)
        )
        self.coef = [float(c) for c in coef]
        self.d1 = [float(c) / self.half_width for c in polynomial.polyder(coef)]
        self.d2 = [float(c) / self.half_width**2 for c in polynomial.polyder(coef, 2)]

    def x(self, theta):
        return (theta - self.centre) * (1.0 / self.half_width)

    @staticmethod
    def combine(coef, powers):
        """sum_k coef[k] x^k with ``powers`` = [x^1, x^2, ...] (linear: no products)."""
        acc = coef[0]
        for c, xk in zip(coef[1:], powers):
            acc = acc + c * xk
        return acc

    def value(self, theta):
        x = self.x(theta)
        return self.combine(self.coef, [x**k for k in range(1, len(self.coef))])

    def derivative(self, theta, order: int = 1):
        x = self.x(theta)
        coef = self.d1 if order == 1 else self.d2
        return self.combine(coef, [x**k for k in range(1, len(coef))])


@dataclass(frozen=True)
class CurvedLinkage:
    """The linkage at a curvature c != 1 (``Parameters.linkage_curvature``): the strut length
    and the rocker angle are their tangents in the deflection x = L sin(theta) - L sin(theta0)
    at the static equilibrium plus c times the rest of the four-bar's. The strut's preload times
    the length's curvature is part of the linear stiffness along the deflection (k_SD (l_eq -
    l_0) d2l/dx2, 4 % of it); a preload spring of (1 - c) times that, a generalized force
    -k_SD r x dx/dtheta, keeps the linear stiffness, so c changes the curvature only."""

    factor: float  #: c [1]
    wishbone_length_m: float  #: L [m]
    wheel_z0_m: float  #: L sin(theta0) [m]
    rocker: tuple[float, float]  #: theta_RC at theta0 [rad] and d theta_RC / dx [rad/m]
    strut: tuple[float, float]  #: l_SD at theta0 [m] and d l_SD / dx [1]
    preload_ratio: float  #: r = (1 - c)(l_eq - l_0) d2l/dx2 [1]: the spring's stiffness / k_SD

    @classmethod
    def of(cls, p: Parameters, rocker_poly, strut_poly, strut_free_length_m: float):
        """From the four-bar's polynomials (their tangents and the length's curvature at
        theta0) and the strut's free length l_0 [m]."""
        import math

        th0, c = p.wishbone_angle_eq_rad, p.linkage_curvature
        lw_c = p.wishbone_length_m * math.cos(th0)  # dx/dtheta at theta0 [m/rad]
        lw_s = p.wishbone_length_m * math.sin(th0)
        l_th = float(strut_poly.derivative(th0))  # dl/dtheta [m/rad]
        l_thth = float(strut_poly.derivative(th0, 2))
        l_xx = (l_thth + l_th * lw_s / lw_c) / lw_c**2  # d2l/dx2 [1/m]
        l_eq = float(strut_poly.value(th0))
        return cls(
            factor=float(c),
            wishbone_length_m=p.wishbone_length_m,
            wheel_z0_m=lw_s,
            rocker=(float(linkage(th0, p).rocker_angle), float(rocker_poly.derivative(th0)) / lw_c),
            strut=(l_eq, l_th / lw_c),
            preload_ratio=(1.0 - c) * (l_eq - strut_free_length_m) * l_xx,
        )

    def polynomials(self, p: Parameters) -> tuple["Poly1D", "Poly1D"]:
        """(rocker angle, strut length) fitted as ``RigModel`` fits the four-bar's."""
        th0 = p.wishbone_angle_eq_rad
        lo, hi = th0 + KINEMATICS_RANGE_RAD[0], th0 + KINEMATICS_RANGE_RAD[1]
        rocker = Poly1D(
            lambda t: self.blend(t, linkage(t, p).rocker_angle, *self.rocker),
            lo,
            hi,
            ROCKER_POLY_DEGREE,
        )
        strut = Poly1D(
            lambda t: self.blend(t, linkage(t, p).strut_length, *self.strut),
            lo,
            hi,
            STRUT_POLY_DEGREE,
        )
        return rocker, strut

    def blend(self, theta, four_bar, value0: float, slope: float):
        """The tangent value0 + slope x plus c times ``four_bar``'s rest (numpy)."""
        x = self.wishbone_length_m * np.sin(theta) - self.wheel_z0_m
        tangent = value0 + slope * x
        return tangent + self.factor * (four_bar - tangent)


class RigModel:
    """The rig equations, generic over ``ops`` (numpy floats or pydrake Expressions)."""

    def __init__(self, p: Parameters):
        self.p = p
        g = Geometry(p)
        th0 = p.wishbone_angle_eq_rad
        lk0 = linkage(th0, p)
        self.theta0_rad = th0
        self.strut_free_length_m = g.strut_free_length_m()
        self.wheel_y0_m = float(lk0.wheel_y)
        self.wheel_z0_m = float(lk0.wheel_z)
        self.rocker_angle0_rad = float(lk0.rocker_angle)
        #: tyre compression at rest [m]: carries (m_s + m_u) g
        self.tyre_precompression_m = (
            (p.sprung_mass_kg + p.unsprung_mass_kg) * p.gravity_m_s2 / p.tyre_stiffness_N_per_m
        )
        lo, hi = KINEMATICS_RANGE_RAD
        self.rocker_poly = Poly1D(
            lambda t: linkage(t, p).rocker_angle, th0 + lo, th0 + hi, ROCKER_POLY_DEGREE
        )
        self.strut_poly = Poly1D(
            lambda t: linkage(t, p).strut_length, th0 + lo, th0 + hi, STRUT_POLY_DEGREE
        )
        #: the linkage's curvature (None: the declared four-bar, c = 1, the polynomials above)
        self.curvature = None
        if p.linkage_curvature != 1.0:
            self.curvature = CurvedLinkage.of(
                p, self.rocker_poly, self.strut_poly, self.strut_free_length_m
            )
            self.rocker_poly, self.strut_poly = self.curvature.polynomials(p)
        self.strut_length_eq_m = float(
            self.strut_poly.value(th0)
        )  #: l_SD,eq of the progressive term
        # theta-only acceleration coefficients, fitted in the same x as the four-bar polynomials
        self.coefficient_names = ACCELERATION_COEFFICIENTS + (
            EXTRA_COEFFICIENTS if self.has_extra_forces else ()
        )
        self.coefficient_polys = {
            name: Poly1D(
                lambda t, n=name: self.exact_coefficients(t)[n],
                th0 + lo,
                th0 + hi,
                min(COEFFICIENT_POLY_DEGREE, ROCKER_POLY_DEGREE)
                if name in ("rocker_angle_rad", "beta1_rad_per_rad")
                else COEFFICIENT_POLY_DEGREE,
            )
            for name in self.coefficient_names
        }

    def equilibrium_state(self) -> list[float]:
        """[z_s, theta_LW, zdot_s, thetadot_LW] at static equilibrium."""
        return [0.0, self.theta0_rad, 0.0, 0.0]

    @property
    def n_powers(self) -> int:
        """Number of powers x^1..x^n of the kinematics and coefficient polynomials."""
        return max(ROCKER_POLY_DEGREE, COEFFICIENT_POLY_DEGREE)

    @property
    def has_extra_forces(self) -> bool:
        """A friction or candidate strut effect is on (they need ``EXTRA_COEFFICIENTS``)."""
        p = self.p
        return bool(
            p.plate_friction_coefficient
            or p.rail_friction_N
            or p.strut_damping_asymmetry
            or p.strut_progressive_stiffness_N_per_m3
            or p.suspension_friction_N
        )

    def exact_coefficients(self, theta) -> dict:
        """The ``coefficient_names`` values from the model's kinematics (:meth:`kinematics`: the
        four-bar polynomials and exact wheel trig) by the mass-matrix formulas; numpy,
        vectorized."""
        import numpy as np

        p = self.p
        lk = self.kinematics(np.asarray(theta, dtype=float))
        m_s, m_u, j_l = p.sprung_mass_kg, p.unsprung_mass_kg, p.rocker_inertia_kgm2
        m11, m12 = m_s + m_u, m_u * lk.beta2
        m22 = m_u * p.wishbone_length_m**2 + j_l * lk.beta1 * lk.beta1
        det = m11 * m22 - m12 * m12
        a, b, c = m_s * lk.beta2 / det, m11 / det, m12 / det
        d, e = (m22 - m_u * lk.beta2 * lk.beta2) / det, m22 / det
        stretch = lk.strut_length - self.strut_free_length_m
        h2 = j_l * lk.beta1 * lk.dbeta1  # h2 / thetadot^2
        h1 = m_u * lk.dbeta2  # h1 / thetadot^2
        th_stretch, z_stretch = b * lk.beta3 * stretch, c * lk.beta3 * stretch
        if self.curvature is not None:  # the preload spring's theta force / -k_SD, with the strut's
            pc = self.curvature.preload_ratio * (lk.wheel_z - self.wheel_z0_m) * lk.beta2
            th_stretch, z_stretch = th_stretch + b * pc, z_stretch + c * pc
        return {
            "rocker_angle_rad": lk.rocker_angle - self.rocker_angle0_rad,
            "beta1_rad_per_rad": lk.beta1,
            "wheel_height_m": lk.wheel_z - self.wheel_z0_m,
            "beta2_m_per_rad": lk.beta2,
            "th_tyre": a,
            "th_shaft": b * lk.beta1,
            "th_strut_stretch": th_stretch,
            "th_strut_rate": b * lk.beta3 * lk.beta3,
            "th_velocity": b * h2 - c * h1,
            "z_tyre": d,
            "z_shaft": c * lk.beta1,
            "z_strut_stretch": z_stretch,
            "z_strut_rate": c * lk.beta3 * lk.beta3,
            "z_velocity": c * h2 - e * h1,
            "inv_mass_b": b,
            "inv_mass_c": c,
            "inv_mass_e": e,
            "strut_length_m": lk.strut_length,
            "beta3_m_per_rad": lk.beta3,
            "scrub_rate_m_per_rad": lk.scrub_rate,
        }

    def coefficient_matrix(self):
        """(D [k x n], y0 [k]) with the ``coefficient_names`` values = D @ powers + y0 (an
        AffineSystem)."""
        import numpy as np

        names = self.coefficient_names
        d = np.zeros((len(names), self.n_powers))
        y0 = np.zeros(len(names))
        for i, name in enumerate(names):
            coef = self.coefficient_polys[name].coef
            y0[i] = coef[0]
            d[i, : len(coef) - 1] = coef[1:]
        return d, y0

    def coefficients(self, theta, ops=NUMPY_OPS, powers: Sequence | None = None) -> dict:
        """The ``coefficient_names`` values at theta_LW [rad] (same sums as the AffineSystem);
        ``powers``: :meth:`powers` at theta, if at hand."""
        pw = self.powers(theta, ops) if powers is None else powers
        return {
            n: Poly1D.combine(self.coefficient_polys[n].coef, pw) for n in self.coefficient_names
        }

    def powers(self, theta, ops=NUMPY_OPS) -> list:
        """[x^1, ..., x^n], x = (theta_LW - centre)/half_width (same x for both polynomials)."""
        assert self.rocker_poly.centre == self.strut_poly.centre
        x = self.rocker_poly.x(theta)
        if isinstance(x, np.ndarray):  # logs: products (numpy's float power is ~10x slower)
            out = [x]
            for _ in range(self.n_powers - 1):
                out.append(out[-1] * x)
            return out
        return [x**k for k in range(1, self.n_powers + 1)]  # one pow() node each in an Expression

    def kinematics_matrix(self):
        """(D [5 x n], y0 [5]) with ``KINEMATICS_OUTPUTS`` = D @ powers + y0 (an AffineSystem)."""
        import numpy as np

        rows = [
            (self.rocker_poly.coef, -self.rocker_angle0_rad),
            (self.rocker_poly.d1, 0.0),
            (self.rocker_poly.d2, 0.0),
            (self.strut_poly.coef, 0.0),
            (self.strut_poly.d1, 0.0),
        ]
        d = np.zeros((len(rows), self.n_powers))
        y0 = np.zeros(len(rows))
        for i, (coef, offset) in enumerate(rows):
            y0[i] = coef[0] + offset
            d[i, : len(coef) - 1] = coef[1:]
        return d, y0

    def kinematics_outputs(self, theta, ops=NUMPY_OPS, powers: Sequence | None = None) -> list:
        """The ``KINEMATICS_OUTPUTS`` values at theta_LW [rad] (same sums as the AffineSystem)."""
        pw = self.powers(theta, ops) if powers is None else powers
        r, sd = self.rocker_poly, self.strut_poly
        return [
            Poly1D.combine(r.coef, pw) - self.rocker_angle0_rad,
            Poly1D.combine(r.d1, pw),
            Poly1D.combine(r.d2, pw),
            Poly1D.combine(sd.coef, pw),
            Poly1D.combine(sd.d1, pw),
        ]

    def linkage_from_outputs(self, theta, kin: Sequence, ops=NUMPY_OPS) -> Linkage:
        """A :class:`Linkage` from ``KINEMATICS_OUTPUTS`` values (four-bar) and exact wheel trig."""
        l_w = self.p.wishbone_length_m
        c, s = ops.cos(theta), ops.sin(theta)
        return Linkage(
            rocker_angle=kin[0] + self.rocker_angle0_rad,
            beta1=kin[1],
            dbeta1=kin[2],
            wheel_y=l_w * c,
            wheel_z=l_w * s,
            beta2=l_w * c,
            dbeta2=-l_w * s,
            scrub_rate=-l_w * s,
            dscrub_rate=-l_w * c,
            strut_length=kin[3],
            beta3=kin[4],
        )

    def kinematics(self, theta, ops=NUMPY_OPS) -> Linkage:
        """The :class:`Linkage` the dynamics use: polynomial four-bar/strut, exact wheel trig."""
        return self.linkage_from_outputs(theta, self.kinematics_outputs(theta, ops), ops)

    def _extra_strut_tension(self, l_sd, l_sd_rate, ops):
        """Candidate strut effects' tension [N] (0 at their defaults): damping asymmetry,
        progressive term."""
        p = self.p
        out = 0.0 * l_sd_rate
        if p.strut_damping_asymmetry:
            out = out + p.strut_damping_asymmetry * p.strut_damping_Ns_per_m * l_sd_rate * ops.tanh(
                l_sd_rate / p.strut_damping_asymmetry_speed_m_s
            )
        if p.strut_progressive_stiffness_N_per_m3:
            stretch = l_sd - self.strut_length_eq_m
            out = out + p.strut_progressive_stiffness_N_per_m3 * stretch * stretch * stretch
        return out

    def _plate_friction(self, f_tz, scrub_rate, thd, ops):
        """Lateral tyre/plate friction F_ty [N] (0 by default)."""
        p = self.p
        if not p.plate_friction_coefficient:
            return 0.0 * f_tz
        return (
            -p.plate_friction_coefficient
            * f_tz
            * ops.tanh(scrub_rate * thd / p.plate_friction_speed_m_s)
        )

    def _rail_friction(self, zd_s, ops):
        """Carriage rail friction [N] (0 by default)."""
        p = self.p
        if not p.rail_friction_N:
            return 0.0 * zd_s
        return -p.rail_friction_N * ops.tanh(zd_s / p.rail_friction_speed_m_s)

    def _extra_theta_forces(self, f_tz, scrub_rate, beta2, thd, ops):
        """Generalized theta forces [N*m/rad] of the plate friction (through the scrub) and the
        suspension's Coulomb friction (along l_s)."""
        p = self.p
        out = self._plate_friction(f_tz, scrub_rate, thd, ops) * scrub_rate
        if p.suspension_friction_N:
            out = (
                out
                - p.suspension_friction_N
                * ops.tanh(beta2 * thd / p.suspension_friction_speed_m_s)
                * beta2
            )
        return out

    def evaluate(
        self,
        x: Sequence,
        u: Sequence,
        ops=NUMPY_OPS,
        lk: Linkage | None = None,
        coef: dict | None = None,
    ) -> dict[str, Any]:
        """Derivatives and every signal at state x, input u = [z_r, zdot_r, T_s].

        ``lk`` (default: :meth:`kinematics` at x's theta) lets the Drake systems pass the four-bar
        values in as inputs from the separate kinematics system. Keys: ``derivatives`` (4
        entries), the names of ``RIG_STATE_NAMES``, ``RIG_SIGNAL_NAMES``, the rocker
        angle/speed, plus ``thetaddot_lw_rad_s2``.

        ``coef`` (:meth:`coefficients` values, what the plant uses): the accelerations in the
        coefficient form, the mass-matrix solve below with its theta-only factors precomputed
        (:meth:`exact_coefficients`, fitted to < 1e-12), so the C++ interpreter evaluates each
        row as a handful of products of state terms (no trig, no determinant); the tyre uses the
        coefficients' wheel height and beta2 (the wheel signals stay exact trig).
        """
        p = self.p
        z_s, th, zd_s, thd = x
        z_r, zd_r, t_s = u
        if lk is None:
            lk = self.kinematics(th, ops)
        m_s, m_u, j_l, grav = (
            p.sprung_mass_kg,
            p.unsprung_mass_kg,
            p.rocker_inertia_kgm2,
            p.gravity_m_s2,
        )

        # Mass matrix and velocity-product terms (docs/model.md, "Rig").
        m11 = m_s + m_u
        m12 = m_u * lk.beta2
        # W moves on a circle of radius L_w about A: beta2^2 + s^2 = L_w^2 (and its
        # theta-derivative is 0), so m_u's share of m22 is constant; written out, the identity
        # saves Expression nodes.
        m22 = m_u * p.wishbone_length_m**2 + j_l * lk.beta1 * lk.beta1
        dm22 = 2.0 * j_l * lk.beta1 * lk.dbeta1
        h1 = m_u * lk.dbeta2 * thd * thd
        h2 = 0.5 * dm22 * thd * thd

        # Strut along G-E (tension positive here; the schema logs compression positive).
        l_sd_rate = lk.beta3 * thd
        strut_tension = (
            p.strut_stiffness_N_per_m * (lk.strut_length - self.strut_free_length_m)
            + p.strut_damping_Ns_per_m * l_sd_rate
        )
        if self.has_extra_forces:  # candidate effects (docs/model.md); absent at their defaults
            strut_tension = strut_tension + self._extra_strut_tension(
                lk.strut_length, l_sd_rate, ops
            )

        # Tyre: unilateral spring-damper, no tension.
        z_u = z_s + (lk.wheel_z - self.wheel_z0_m)
        zd_u = zd_s + lk.beta2 * thd
        k_t, c_t = p.tyre_stiffness_N_per_m, p.tyre_damping_Ns_per_m
        if coef is None:
            compression = z_r - z_u + self.tyre_precompression_m
            force_arg = k_t * compression + c_t * (zd_r - zd_u)
        elif (
            "tyre_compression_m" in coef
        ):  # the plant's: d and k_t d + c_t (zdot_r - zdot_s) precomputed
            compression = coef["tyre_compression_m"]
            force_arg = coef["tyre_force_linear_N"] - c_t * coef["beta2_m_per_rad"] * thd
        else:
            compression = z_r - z_s - coef["wheel_height_m"] + self.tyre_precompression_m
            force_arg = k_t * compression + c_t * (zd_r - zd_s - coef["beta2_m_per_rad"] * thd)
        f_tz = ops.where(compression > 0.0, ops.maximum(0.0, force_arg), 0.0)
        # the practical rig's frictions (default 0: then left out of the expressions)
        f_ty = self._plate_friction(f_tz, lk.scrub_rate, thd, ops)
        f_rail = self._rail_friction(zd_s, ops)

        # Generalized forces Q = [Q_z, Q_th] (docs/model.md, "Rig"), split for the 2x2 solve below:
        # Q_z = F + f_rail - m11 g,  Q_th = (F - m_u g) beta2 + w_th, with w_th every theta force
        # but the tyre's vertical one and gravity (the shaft, the strut, the plate friction).
        w_th = t_s * lk.beta1 - strut_tension * lk.beta3
        if self.curvature is not None:  # the preload spring along the deflection (CurvedLinkage)
            k_pc = p.strut_stiffness_N_per_m * self.curvature.preload_ratio
            w_th = w_th - k_pc * (lk.wheel_z - self.wheel_z0_m) * lk.beta2
        if self.has_extra_forces:
            w_th = w_th + self._extra_theta_forces(f_tz, lk.scrub_rate, lk.beta2, thd, ops)
        # [zdd, thdd] = M^-1 (Q - h) by Cramer's rule, with r1 = Q_z - h1, r2 = Q_th - h2 multiplied
        # out so the tyre force (a long unilateral expression) and w_th (holds the shaft torque)
        # appear once per row, and gravity drops out of the theta row exactly
        # (m11 m_u g beta2 - m12 m11 g = 0 with m12 = m_u beta2):
        #   m11 r2 - m12 r1 = m_s beta2 F + m11 (w_th - h2) - m12 (f_rail - h1)
        #   m22 r1 - m12 r2 = (m22 - m_u beta2^2) F + m22 (f_rail - m11 g - h1)
        #                     - m12 (w_th - h2 - m_u g beta2)
        # (C++-evaluated Expressions have no common-subexpression elimination: each use of a
        # subexpression is evaluated again at every derivative evaluation).
        if coef is None:
            det = m11 * m22 - m12 * m12
            n_th = m_s * lk.beta2 * f_tz + m11 * (w_th - h2) - m12 * (f_rail - h1)
            n_z = (
                (m22 - m_u * lk.beta2 * lk.beta2) * f_tz
                + m22 * (f_rail - m11 * grav - h1)
                - m12 * (w_th - h2 - m_u * grav * lk.beta2)
            )
            zdd_s = n_z / det
            thdd = n_th / det
        else:
            # The same two rows divided through by det (``exact_coefficients``):
            #   thdd = A F + B beta1 T_s - k_SD B beta3 e - c_SD B beta3^2 thd
            #          - (B h2' - C h1') thd^2 + [B X - C f_rail]
            #   zdd  = D F - C beta1 T_s + k_SD C beta3 e + c_SD C beta3^2 thd
            #          + (C h2' - E h1') thd^2 - g + [E f_rail - C X]
            # (h1 = h1' thd^2, h2 = h2' thd^2), with X = w_th - beta1 T_s + beta3 S0 the frictions'
            # and candidate effects' theta forces (S0 = the linear strut tension) when any is on;
            # a curved linkage's preload spring is in the strut stretch's coefficients.
            c = coef
            k_sd, c_sd = p.strut_stiffness_N_per_m, p.strut_damping_Ns_per_m
            thd2 = thd * thd
            thdd = (
                c["th_tyre"] * f_tz
                + c["th_shaft"] * t_s
                - k_sd * c["th_strut_stretch"]
                - c_sd * c["th_strut_rate"] * thd
                - c["th_velocity"] * thd2
            )
            zdd_s = (
                c["z_tyre"] * f_tz
                - c["z_shaft"] * t_s
                + k_sd * c["z_strut_stretch"]
                + c_sd * c["z_strut_rate"] * thd
                + c["z_velocity"] * thd2
                - grav
            )
            if self.has_extra_forces:
                extra_strut = self._extra_strut_tension(
                    c["strut_length_m"], c["beta3_m_per_rad"] * thd, ops
                )
                x_th = -extra_strut * c["beta3_m_per_rad"] + self._extra_theta_forces(
                    f_tz, c["scrub_rate_m_per_rad"], c["beta2_m_per_rad"], thd, ops
                )
                thdd = thdd + c["inv_mass_b"] * x_th - c["inv_mass_c"] * f_rail
                zdd_s = zdd_s + c["inv_mass_e"] * f_rail - c["inv_mass_c"] * x_th

        return {
            "derivatives": [zd_s, thd, zdd_s, thdd],
            "thetaddot_lw_rad_s2": thdd,
            "z_s": z_s,
            "theta_lw": th,
            "zdot_s": zd_s,
            "thetadot_lw": thd,
            "rocker_angle_rad": lk.rocker_angle - self.rocker_angle0_rad,
            "rocker_speed_rad_s": lk.beta1 * thd,
            # /rig/body
            "sprung_position_m": z_s,
            "sprung_velocity_m_s": zd_s,
            # gravity removed: the accelerometer reads zdd + g - g
            "sprung_acceleration_m_s2": zdd_s,
            # /rig/wheel
            "unsprung_position_m": z_u,
            "unsprung_velocity_m_s": zd_u,
            "wheel_scrub_m": lk.wheel_y - self.wheel_y0_m,
            "tyre_deflection_m": z_r - z_u,
            "tyre_force_N": f_tz,
            "tyre_lateral_force_N": f_ty,
            # /rig/suspension
            "suspension_deflection_m": lk.wheel_z - self.wheel_z0_m,
            "suspension_velocity_m_s": lk.beta2 * thd,
            "lower_wishbone_angle_rad": th,
            "strut_force_N": -strut_tension,
        }

    def derivatives(self, x, u, ops=NUMPY_OPS) -> list:
        return self.evaluate(x, u, ops)["derivatives"]


def _symbolic_rig(p: Parameters, x_names: Sequence[str], u_names: Sequence[str]):
    import pydrake.symbolic as sym

    from drake_systems.symbolic_ops import SYMBOLIC_OPS

    model = RigModel(p)
    x = [sym.Variable(n) for n in x_names]
    u = [sym.Variable(n) for n in u_names]
    lk = model.linkage_from_outputs(x[1], u[3:], SYMBOLIC_OPS)
    return x, u, model.evaluate(x, u[:3], SYMBOLIC_OPS, lk=lk)


def make_rig_system(p: Parameters):
    """SymbolicVectorSystem: state ``RIG_STATE_NAMES``, input ``RIG_INPUT_NAMES``, output = the
    state (no direct feedthrough). The four-bar values come in from :func:`make_kinematics_system`
    (so their polynomials are evaluated once per derivative evaluation, not once per use)."""
    import numpy as np
    from pydrake.systems.primitives import SymbolicVectorSystem

    from drake_systems.symbolic_ops import expression_vector

    x, u, ev = _symbolic_rig(p, RIG_STATE_NAMES, RIG_INPUT_NAMES)
    return SymbolicVectorSystem(
        state=np.array(x),
        input=np.array(u),
        dynamics=expression_vector(ev["derivatives"]),
        output=expression_vector(x),
    )


def make_kinematics_systems(p: Parameters):
    """(powers, poly): stateless SymbolicVectorSystem rig state -> [x^1..x^n], and the
    AffineSystem powers -> ``KINEMATICS_OUTPUTS``."""
    import pydrake.symbolic as sym
    from pydrake.systems.primitives import AffineSystem

    from drake_systems.symbolic_ops import SYMBOLIC_OPS, stateless_system

    model = RigModel(p)
    v = [sym.Variable(n) for n in RIG_STATE_NAMES]
    powers = stateless_system(v, model.powers(v[1], SYMBOLIC_OPS))
    d, y0 = model.kinematics_matrix()
    return powers, AffineSystem(D=d, y0=y0)


RIG_SIGNALS_INPUT_NAMES = RIG_STATE_NAMES + RIG_INPUT_NAMES


def make_rig_signals_system(p: Parameters):
    """Stateless SymbolicVectorSystem: input [rig state, rig input] -> ``RIG_SIGNALS_OUTPUTS``.

    Separate from the rig so that the rig's own output has no feedthrough (the sprung
    acceleration depends on T_s, which depends on the rocker angle through the shaft).
    """
    from drake_systems.symbolic_ops import stateless_system

    x, u, ev = _symbolic_rig(p, RIG_STATE_NAMES, RIG_INPUT_NAMES)
    return stateless_system(x + u, [ev[n] for n in RIG_SIGNALS_OUTPUTS])
