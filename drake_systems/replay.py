"""Replay: drive the rig model with a log's own inputs, fast enough to fit parameters on it.

Inputs on the log's sample grid (e.g. the rig's 200 Hz SYNC), linear between samples: the road
displacement z_r [m] and the measured q-axis current i_q [A] (T_em = K_e i_q, so the electrical
loop drops out; a log with torque commands but no current gets i_q from the drive's torque
path, :func:`current_from_torque_commands`). Integrated: the rig (``rig.RigModel``: z_s,
theta_LW and rates), the backlash key (``shaft.py``) and the motor-side mechanics of
``drive.py`` (theta_LSS, omega_LSS, eqs. (1)-(5)), 7 states, with the candidate effects the
rig carries; fixed-step RK4 in a numba kernel (step <= 1 ms). Parameters enter as a float
vector (:func:`parameter_vector`), so a fit never recompiles. The equations are held against
the numpy models and the Drake Diagram in ``tests/test_residual_replay.py``. Why not the
Diagram, and the replay's cost: docs/residual.md. ``PALS_REPLAY_KERNEL=generated``: the
derivative generated from the Diagram's Expressions (:mod:`drake_systems.replay_codegen`)
wherever the linkage's curvature is the Diagram's (1).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from dataclasses import dataclass

import numba
import numpy as np

from analysis.parameters import Parameters
from drake_systems.geometry import Geometry
from drake_systems.rig import RigModel

log = logging.getLogger(__name__)

#: Predicted signals, in this order (schema names): what the rig's sensors measure besides the
#: two inputs (accelerometer, deflection potentiometer, motor speed and position of the drive).
OUTPUT_NAMES = (
    "sprung_acceleration_m_s2",
    "suspension_deflection_m",
    "hss_speed_rad_s",
    "lss_angle_rad",
)
STATE_NAMES = (
    "z_s",
    "theta_lw",
    "zdot_s",
    "thetadot_lw",
    "backlash_angle",
    "theta_lss",
    "omega_lss",
)
#: Default RK4 substeps per log sample: 1 kHz at a 200 Hz log (the backlash gap relaxes at
#: k_LSS/c_LSS = 330 1/s, the tyre mode is ~12 Hz; RK4's error at 1 ms is < 1e-3 of the
#: signals, see the test against solve_ivp).
DEFAULT_SUBSTEPS = 5
MAX_STEP_S = 1e-3  #: the RK4 step :func:`substeps_for` keeps to (a 1 kHz log: 1 substep)


def substeps_for(dt_s: float) -> int:
    """RK4 substeps per sample interval of ``dt_s`` [s] that keep the step <= 1 ms."""
    return max(1, int(math.ceil(dt_s / MAX_STEP_S - 1e-9)))


# Layout of the parameter vector: plain Parameters fields, then derived constants.
_FIELDS = (
    "sprung_mass_kg",
    "unsprung_mass_kg",
    "strut_stiffness_N_per_m",
    "strut_damping_Ns_per_m",
    "tyre_stiffness_N_per_m",
    "tyre_damping_Ns_per_m",
    "gravity_m_s2",
    "wishbone_length_m",
    "rail_friction_N",
    "rail_friction_speed_m_s",
    "plate_friction_coefficient",
    "plate_friction_speed_m_s",
    "rocker_inertia_kgm2",
    "suspension_friction_N",
    "suspension_friction_speed_m_s",
    "strut_damping_asymmetry",
    "strut_damping_asymmetry_speed_m_s",
    "strut_progressive_stiffness_N_per_m3",
    "torque_constant_Nm_per_A",
    "gearbox_ratio",
    "gearbox_efficiency",
    "motor_side_inertia_kgm2",
    "hss_viscous_Nms_per_rad",
    "hss_friction_Nm",
    "hss_friction_speed_rad_s",
    "lss_stiffness_Nm_per_rad",
    "lss_damping_Nms_per_rad",
    "backlash_half_gap_rad",
    "power_flow_smoothing_W",
    "torque_constant_ratio",
    "gearbox_generating_efficiency_ratio",
    "gearbox_coulomb_friction_Nm",
    "gearbox_load_friction_coefficient",
)
_DERIVED = (
    "strut_free_length_m",
    "strut_length_eq_m",
    "tyre_precompression_m",
    "wheel_z0_m",
    "rocker_angle0_rad",
    "strut_ratio_eq",
    "rocker_ratio_eq_rad_per_m",
    "linkage_curvature",
    "strut_preload_stiffness_N_per_m",
)
_IDX = {n: i for i, n in enumerate(_FIELDS + _DERIVED)}
(
    MS,
    MU,
    KSD,
    CSD,
    KT,
    CT,
    GRAV,
    LW,
    FRAIL,
    VRAIL,
    MUPL,
    VPL,
    JL,
    FSUS,
    VSUS,
    ASYM,
    VASYM,
    K3,
    KE,
    GR,
    ETA,
    JM,
    CR,
    TRF,
    WRF,
    KLSS,
    CLSS,
    ALPHA,
    P0,
    KM,
    ETAG,
    TGC,
    MUG,
    L0,
    LEQ,
    D0,
    ZW0,
    RC0,
    LSL,
    RSL,
    KAP,
    KPC,
) = range(len(_IDX))


@dataclass(frozen=True)
class Kinematics:
    """Polynomial four-bar and strut of ``RigModel`` (geometry only: fixed during a fit)."""

    centre: float
    inv_half_width: float
    rocker: np.ndarray  #: theta_RC(x) power series, x = (theta - centre) / half_width
    rocker_d1: np.ndarray  #: d theta_RC / d theta [rad/rad] as a power series in x
    rocker_d2: np.ndarray
    strut: np.ndarray  #: l_SD(x)
    strut_d1: np.ndarray

    @classmethod
    def of(cls, model: RigModel) -> "Kinematics":
        rp, sp = model.rocker_poly, model.strut_poly
        return cls(
            rp.centre,
            1.0 / rp.half_width,
            np.array(rp.coef),
            np.array(rp.d1),
            np.array(rp.d2),
            np.array(sp.coef),
            np.array(sp.d1),
        )


_GEOMETRY_FIELDS = (
    "wishbone_length_m",
    "wishbone_angle_eq_rad",
    "strut_mount_radius_m",
    "strut_top_y_m",
    "strut_top_z_m",
    "rocker_pivot_y_m",
    "rocker_pivot_z_m",
    "rocker_length_m",
    "pushrod_length_m",
)


def geometry_key(p: Parameters) -> tuple:
    return tuple(getattr(p, n) for n in _GEOMETRY_FIELDS)


def parameter_vector(
    p: Parameters, model: RigModel | None = None, curvature: float | None = None
) -> np.ndarray:
    """The kernel's parameter vector for ``p`` (derived constants as ``RigModel`` computes them;
    ``model``: the declared four-bar's) and the linkage's ``curvature`` (None: ``p``'s)."""
    curvature = p.linkage_curvature if curvature is None else curvature
    if model is None or geometry_key(model.p) != geometry_key(p) or model.curvature is not None:
        model = RigModel(p.with_overrides({"linkage_curvature": 1.0}))
    g = Geometry(p)
    th0 = p.wishbone_angle_eq_rad
    kin = Kinematics.of(model)
    x0 = (th0 - kin.centre) * kin.inv_half_width
    lw_c, lw_s = p.wishbone_length_m * math.cos(th0), p.wishbone_length_m * math.sin(th0)
    l_th = float(np.polyval(kin.strut_d1[::-1], x0))  # dl/dtheta [m/rad]
    l_thth = float(np.polyval(np.polyder(kin.strut_d1[::-1]), x0)) * kin.inv_half_width
    l_xx = (l_thth + l_th * lw_s / lw_c) / lw_c**2  # d2l/dx2, x = L sin theta - z0 [1/m]
    l_free = g.strut_free_length_m()
    l_eq = float(model.strut_poly.value(th0))
    vec = [float(getattr(p, n)) for n in _FIELDS]
    vec += [
        l_free,  # depends on m_s and k_SD: keeps theta_LW0 the equilibrium
        l_eq,
        (p.sprung_mass_kg + p.unsprung_mass_kg) * p.gravity_m_s2 / p.tyre_stiffness_N_per_m,
        model.wheel_z0_m,
        model.rocker_angle0_rad,
        # d/d(deflection) = d/dtheta / (L cos theta) (the series' derivatives are per rad)
        l_th / lw_c,
        float(np.polyval(kin.rocker_d1[::-1], x0)) / lw_c,
        float(curvature),
        (1.0 - curvature) * p.strut_stiffness_N_per_m * (l_eq - l_free) * l_xx,
    ]
    return np.array(vec, dtype=np.float64)


# The kernels are module-level functions (numba's on-disk cache does not work for closures:
# each process would compile them again, ~4 s).
@numba.njit(cache=True, inline="always")
def horner(c, x):
    acc = c[c.shape[0] - 1]
    for i in range(c.shape[0] - 2, -1, -1):
        acc = acc * x + c[i]
    return acc


@numba.njit(cache=True, inline="always")
def pack5(rp, rp1, rp2, sp, sp1):
    """The five kinematic series as the rows of one [5, m] array, zero-padded at the high
    orders: a zero leading coefficient leaves Horner's sums the same (0 * x + 0 = 0)."""
    m = max(rp.shape[0], rp1.shape[0], rp2.shape[0], sp.shape[0], sp1.shape[0])
    C = np.zeros((5, m))
    C[0, : rp.shape[0]] = rp
    C[1, : rp1.shape[0]] = rp1
    C[2, : rp2.shape[0]] = rp2
    C[3, : sp.shape[0]] = sp
    C[4, : sp1.shape[0]] = sp1
    return C


@numba.njit(cache=True, inline="always")
def param_tuple(P):
    """The parameter vector as a tuple (held in registers, not reloaded after each store)."""
    return (
        P[0],
        P[1],
        P[2],
        P[3],
        P[4],
        P[5],
        P[6],
        P[7],
        P[8],
        P[9],
        P[10],
        P[11],
        P[12],
        P[13],
        P[14],
        P[15],
        P[16],
        P[17],
        P[18],
        P[19],
        P[20],
        P[21],
        P[22],
        P[23],
        P[24],
        P[25],
        P[26],
        P[27],
        P[28],
        P[29],
        P[30],
        P[31],
        P[32],
        P[33],
        P[34],
        P[35],
        P[36],
        P[37],
        P[38],
        P[39],
        P[40],
        P[41],
    )


@numba.njit(cache=True, inline="always")
def _series5(C, x):
    """The five kinematic series (rocker angle, its two derivatives, strut length, its
    derivative) of :func:`pack5` at ``x``: Horner in one loop, five independent chains."""
    a0 = a1 = a2 = a3 = a4 = 0.0
    for i in range(C.shape[1] - 1, -1, -1):
        a0 = a0 * x + C[0, i]
        a1 = a1 * x + C[1, i]
        a2 = a2 * x + C[2, i]
        a3 = a3 * x + C[3, i]
        a4 = a4 * x + C[4, i]
    return a0, a1, a2, a3, a4


@numba.njit(cache=True, inline="always", error_model="numpy")
def _deriv(z_s, th, zd_s, thd, th_b_raw, th_lss, w_lss, z_r, zd_r, iq, P, kcl, kc, kih, C):
    """dx/dt as a tuple of 7 (dx[2] is the sprung acceleration [m/s^2]) from the state in
    scalars, ``P`` the parameter tuple (:func:`param_tuple`), ``kcl`` = k_LSS / c_LSS [1/s] and
    the series of :func:`pack5`."""
    xx = (th - kc) * kih
    rc, beta1, dbeta1, l_sd, beta3 = _series5(C, xx)  # Poly1D's derivatives are per rad
    lw = P[LW]
    c, s = math.cos(th), math.sin(th)
    kap = P[KAP]
    f_pc = 0.0  # the preload's part of the linear stiffness the curvature's factor takes away
    if kap != 1.0:  # the curvature scaled about the tangents in the deflection x = L sin - z0
        x, dx, ddx = lw * s - P[ZW0], lw * c, -lw * s  # and dx/dtheta, d2x/dtheta2
        l_sd = P[LEQ] + P[LSL] * x + kap * (l_sd - P[LEQ] - P[LSL] * x)
        beta3 = P[LSL] * dx + kap * (beta3 - P[LSL] * dx)
        rc = P[RC0] + P[RSL] * x + kap * (rc - P[RC0] - P[RSL] * x)
        beta1 = P[RSL] * dx + kap * (beta1 - P[RSL] * dx)
        dbeta1 = P[RSL] * ddx + kap * (dbeta1 - P[RSL] * ddx)
        f_pc = P[KPC] * x * dx
    beta2, dbeta2 = lw * c, -lw * s
    scrub, dscrub = -lw * s, -lw * c
    m_s, m_u, j_l, grav = P[MS], P[MU], P[JL], P[GRAV]
    m11 = m_s + m_u
    m12 = m_u * beta2
    m22 = m_u * (beta2 * beta2 + scrub * scrub) + j_l * beta1 * beta1
    dm22 = 2.0 * m_u * (beta2 * dbeta2 + scrub * dscrub) + 2.0 * j_l * beta1 * dbeta1
    h1 = m_u * dbeta2 * thd * thd
    h2 = 0.5 * dm22 * thd * thd
    # strut (tension +): linear spring, progressive term about the static length, damping
    # c_SD (1 + a tanh(v/v0)): rebound (extension, v > 0) c(1+a), compression c(1-a)
    v_sd = beta3 * thd
    dl = l_sd - P[LEQ]
    # (terms whose coefficient is 0, as declared, skip their tanh: a third of the kernel's time)
    damping = P[CSD] * (1.0 + P[ASYM] * math.tanh(v_sd / P[VASYM])) if P[ASYM] != 0.0 else P[CSD]
    tension = P[KSD] * (l_sd - P[L0]) + P[K3] * dl * dl * dl + damping * v_sd
    # tyre: unilateral spring-damper
    z_u = z_s + (lw * s - P[ZW0])
    zd_u = zd_s + beta2 * thd
    comp = z_r - z_u + P[D0]
    f_tz = 0.0
    if comp > 0.0:
        f_tz = max(0.0, P[KT] * comp + P[CT] * (zd_r - zd_u))
    f_ty = -P[MUPL] * f_tz * math.tanh(scrub * thd / P[VPL]) if P[MUPL] != 0.0 else 0.0
    f_rail = -P[FRAIL] * math.tanh(zd_s / P[VRAIL]) if P[FRAIL] != 0.0 else 0.0
    # along l_s, dl_s/dtheta = beta2
    f_susp = -P[FSUS] * math.tanh(beta2 * thd / P[VSUS]) if P[FSUS] != 0.0 else 0.0
    # shaft and backlash key (shaft.py)
    alpha, cl = P[ALPHA], P[CLSS]
    th_b = min(max(th_b_raw, -alpha), alpha)
    th_d = th_lss - (rc - P[RC0])
    w_d = w_lss - beta1 * thd
    g = w_d + kcl * (th_d - th_b)
    if th_b_raw >= alpha:
        th_b_dot = min(0.0, g)
        t_s = cl * max(0.0, g)
    elif th_b_raw <= -alpha:
        th_b_dot = max(0.0, g)
        t_s = cl * min(0.0, g)
    else:
        th_b_dot = g
        t_s = 0.0
    # rig generalized forces and accelerations
    q_z = f_tz + f_rail - m11 * grav
    q_th = (
        (f_tz - m_u * grav) * beta2
        - tension * beta3
        - f_pc
        + f_ty * scrub
        + f_susp * beta2
        + t_s * beta1
    )
    r1, r2 = q_z - h1, q_th - h2
    det = m11 * m22 - m12 * m12
    zdd_s = (m22 * r1 - m12 * r2) / det
    thdd = (m11 * r2 - m12 * r1) / det
    # motor side, eq. (1)-(5), measured current in
    w_hss = P[GR] * w_lss
    # the motor's own K_e (torque_constant_ratio) over the drive's, which the logged T_em uses
    t_hss = P[KM] * (P[KE] * iq) - (P[CR] * w_hss + P[TRF] * math.tanh(w_hss / P[WRF]))
    mflow = math.tanh(t_hss * w_hss / P[P0])
    eta = P[ETA]
    eta_gen = eta * P[ETAG]  # back-driven
    t_lss = P[GR] * t_hss * (0.5 * (1.0 + mflow) * eta + 0.5 * (1.0 - mflow) / eta_gen)
    if P[TGC] != 0.0 or P[MUG] != 0.0:  # gearbox friction against the motion (drive.py)
        t_lss -= (P[TGC] + P[MUG] * P[GR] * abs(t_hss)) * math.tanh(w_hss / P[WRF])
    return zd_s, thd, zdd_s, thdd, th_b_dot, w_lss, (t_lss - t_s) / P[JM]


@numba.njit(cache=True, inline="always", error_model="numpy")
def _stage(s0, s1, s2, s3, s4, s5, s6, k, a, z_r, zd_r, iq, P, kcl, kc, kih, C):
    """The derivatives at the state advanced by ``a`` [s] along the stage slope ``k`` (RK4)."""
    return _deriv(
        s0 + a * k[0],
        s1 + a * k[1],
        s2 + a * k[2],
        s3 + a * k[3],
        s4 + a * k[4],
        s5 + a * k[5],
        s6 + a * k[6],
        z_r,
        zd_r,
        iq,
        P,
        kcl,
        kc,
        kih,
        C,
    )


@numba.njit(cache=True, error_model="numpy")  # IEEE division: no zero-divisor checks
def rhs(x, z_r, zd_r, iq, P, kc, kih, rp, rp1, rp2, sp, sp1, dx):
    """dx/dt into ``dx``; returns the sprung acceleration [m/s^2] (the rig's zddot_s)."""
    C = pack5(rp, rp1, rp2, sp, sp1)
    d = _deriv(
        x[0],
        x[1],
        x[2],
        x[3],
        x[4],
        x[5],
        x[6],
        z_r,
        zd_r,
        iq,
        param_tuple(P),
        P[KLSS] / P[CLSS],
        kc,
        kih,
        C,
    )
    for m in range(7):
        dx[m] = d[m]
    return d[2]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def replay_core(dt, n_sub, z_r, iq, x0, P, kc, kih, C, out, states):
    """RK4, ``n_sub`` steps per sample interval; inputs linear within each interval; ``C`` the
    series of :func:`pack5`. Outputs [N, 4] into ``out``, states [N, 7] into ``states``.

    The state lives in scalars and the parameters in a tuple, so they stay in registers (with
    arrays, every store made the compiler reload them): the same operations in the same order
    as :func:`rhs` and :func:`replay`, the same results bit for bit (docs/residual-speed.md)."""
    n = z_r.shape[0]
    Q = param_tuple(P)
    kcl = P[KLSS] / P[CLSS]
    lw, zw0, gr = P[LW], P[ZW0], P[GR]
    s0, s1, s2, s3, s4, s5, s6 = x0[0], x0[1], x0[2], x0[3], x0[4], x0[5], x0[6]
    h = dt / n_sub
    for i in range(n):
        j = i if i < n - 1 else n - 2
        zd = (z_r[j + 1] - z_r[j]) / dt
        di = (iq[j + 1] - iq[j]) / dt
        k1 = _deriv(s0, s1, s2, s3, s4, s5, s6, z_r[i], zd, iq[i], Q, kcl, kc, kih, C)
        out[i, 0] = k1[2]
        out[i, 1] = lw * math.sin(s1) - zw0
        out[i, 2] = gr * s6
        out[i, 3] = s5
        states[i, 0] = s0
        states[i, 1] = s1
        states[i, 2] = s2
        states[i, 3] = s3
        states[i, 4] = s4
        states[i, 5] = s5
        states[i, 6] = s6
        if i == n - 1:
            break
        if not (abs(s1) < 1.0 and abs(s2) < 100.0):  # diverged: leave the rest NaN
            for r in range(i + 1, n):
                for m in range(4):
                    out[r, m] = np.nan
            break
        for sub in range(n_sub):
            tau = sub * h
            za, ia = z_r[i] + zd * tau, iq[i] + di * tau
            zm, im = za + zd * 0.5 * h, ia + di * 0.5 * h
            ze, ie = za + zd * h, ia + di * h
            if sub > 0:
                k1 = _deriv(s0, s1, s2, s3, s4, s5, s6, za, zd, ia, Q, kcl, kc, kih, C)
            a = 0.5 * h
            k2 = _stage(s0, s1, s2, s3, s4, s5, s6, k1, a, zm, zd, im, Q, kcl, kc, kih, C)
            k3 = _stage(s0, s1, s2, s3, s4, s5, s6, k2, a, zm, zd, im, Q, kcl, kc, kih, C)
            k4 = _stage(s0, s1, s2, s3, s4, s5, s6, k3, h, ze, zd, ie, Q, kcl, kc, kih, C)
            b = h / 6.0
            s0 += b * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
            s1 += b * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
            s2 += b * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
            s3 += b * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
            s4 += b * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
            s5 += b * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])
            s6 += b * (k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6])
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def replay(dt, n_sub, z_r, iq, x0, P, kc, kih, rp, rp1, rp2, sp, sp1, out, states):
    """RK4, ``n_sub`` steps per sample interval; inputs linear within each interval."""
    return replay_core(
        dt, n_sub, z_r, iq, x0, P, kc, kih, pack5(rp, rp1, rp2, sp, sp1), out, states
    )


def kernels():
    """(rhs, replay): the compiled derivative and integration kernels."""
    return rhs, replay


@dataclass(frozen=True)
class ReplayInputs:
    """A log's inputs on a uniform grid: ``dt_s`` [s], road z_r [m], current i_q [A] (length N)."""

    dt_s: float
    road_position_m: np.ndarray
    iq_A: np.ndarray
    #: initial state (``STATE_NAMES``); None: from the first measured samples
    #: (:func:`initial_state`)
    x0: np.ndarray | None = None


_MODELS: dict[tuple, RigModel] = {}


def rig_model(p: Parameters) -> RigModel:
    """A RigModel of the declared four-bar with ``p``'s geometry (cached: its kinematics
    polynomials depend on nothing else; the derived constants that depend on masses and
    stiffnesses come from :func:`parameter_vector`)."""
    key = geometry_key(p)
    if key not in _MODELS:
        if len(_MODELS) > 16:
            _MODELS.clear()
        _MODELS[key] = RigModel(p.with_overrides({"linkage_curvature": 1.0}))
    return _MODELS[key]


class Replayer:
    """Replays one log's inputs for many parameter sets (geometry fixed by ``base``)."""

    def __init__(self, base: Parameters, inputs: ReplayInputs, substeps: int = DEFAULT_SUBSTEPS):
        self.base = base
        self.inputs = inputs
        self.substeps = int(substeps)
        self.model = rig_model(base)
        self.kin = k = Kinematics.of(self.model)
        self.series = pack5(k.rocker, k.rocker_d1, k.rocker_d2, k.strut, k.strut_d1)
        self._road = np.ascontiguousarray(inputs.road_position_m, float)
        self._iq = np.ascontiguousarray(inputs.iq_A, float)
        self._x0 = None if inputs.x0 is None else np.asarray(inputs.x0, float)
        self.n_replays = 0
        self.generated = None  # the kernel generated from the Diagram's Expressions (opt-in)
        if os.environ.get("PALS_REPLAY_KERNEL", "hand") == "generated":
            from drake_systems.replay_codegen import kernel_for

            self.generated = kernel_for(base)

    def params(self, overrides: dict[str, float] | None = None) -> Parameters:
        p = self.base.with_overrides(overrides) if overrides else self.base
        if geometry_key(p) != geometry_key(self.base):
            raise ValueError("a replay keeps the geometry of its base parameters")
        return p

    def set_initial_state(self, x0) -> None:
        self._x0 = np.asarray(x0, float)

    def run(
        self,
        overrides: dict[str, float] | None = None,
        *,
        with_states: bool = False,
        iq_A: np.ndarray | None = None,
        curvature: float | None = None,
    ):
        """Predicted ``OUTPUT_NAMES`` [N, 4] (and states [N, 7] with ``with_states``);
        ``iq_A``: a current [A] to use instead of the inputs' (same length); ``curvature``: the
        linkage's (``Parameters.linkage_curvature``; None: the parameters')."""
        p = self.params(overrides)
        curvature = p.linkage_curvature if curvature is None else curvature
        n = self.inputs.road_position_m.size
        out = np.full((n, len(OUTPUT_NAMES)), np.nan)
        states = np.full((n, len(STATE_NAMES)), np.nan)
        x0 = self._x0 if self._x0 is not None else equilibrium_state(p, self.model)
        x0 = x0.copy()
        x0[4] = min(max(x0[4], -p.backlash_half_gap_rad), p.backlash_half_gap_rad)
        iq = self._iq if iq_A is None else np.ascontiguousarray(iq_A, float)
        dt = float(self.inputs.dt_s)
        # the generated kernel at the declared four-bar only (its run-time fits are of it)
        if (
            self.generated is not None
            and curvature == p.linkage_curvature == self.base.linkage_curvature == 1.0
            and self.generated.serves(p)
        ):
            self.generated.run(p, dt, self.substeps, self._road, iq, x0, out, states)
        else:
            vec = parameter_vector(p, self.model, curvature)
            replay_core(
                dt,
                self.substeps,
                self._road,
                iq,
                x0,
                vec,
                self.kin.centre,
                self.kin.inv_half_width,
                self.series,
                out,
                states,
            )
        self.n_replays += 1
        return (out, states) if with_states else out


def equilibrium_state(p: Parameters, model: RigModel | None = None) -> np.ndarray:
    model = model or RigModel(p)
    return np.array(model.equilibrium_state() + [0.0, 0.0, 0.0])


def initial_state(
    p: Parameters,
    road_position_m: np.ndarray,
    deflection_m: np.ndarray | None,
    lss_angle_rad: np.ndarray | None,
    dt_s: float,
    model: RigModel | None = None,
) -> np.ndarray:
    """A state consistent with the first measured samples (no metadata needed).

    theta_LW from the measured deflection (inverting l_s = L sin theta), its rate from the first
    difference; the tyre at its static compression (z_s = z_r - l_s, the wheel on the road);
    theta_LSS from the measured LSS angle with the key centred where the shaft is untwisted;
    everything else at rest. The fit discards a warm-up window, so errors here decay out.
    """
    model = model or RigModel(p)
    x0 = equilibrium_state(p, model)
    g = Geometry(p)
    zr = np.asarray(road_position_m, float)
    if deflection_m is not None and np.isfinite(deflection_m[:2]).all():
        th = g.theta_from_deflection(deflection_m[:2])
        x0[1] = float(th[0])
        x0[3] = float((th[1] - th[0]) / dt_s)
        x0[0] = float(zr[0] - deflection_m[0])
        x0[2] = float((zr[1] - zr[0] - deflection_m[1] + deflection_m[0]) / dt_s)
    if lss_angle_rad is not None and np.isfinite(lss_angle_rad[:2]).all():
        x0[5] = float(lss_angle_rad[0])
        x0[6] = float((lss_angle_rad[1] - lss_angle_rad[0]) / dt_s)
        rc = float(model.rocker_poly.value(x0[1])) - model.rocker_angle0_rad
        x0[4] = x0[5] - rc  # theta_b = theta_d when the shaft is untwisted (clamped to the gap)
    return x0


def current_from_torque_commands(
    target_torque_Nm: np.ndarray, dt_s: float, p: Parameters
) -> np.ndarray:
    """i_q [A] at the samples from cyclic-synchronous-torque commands (mode 10), no current logged.

    The drive's torque-mode path of ``drive.py``: i_cmd = clamp(T*/K_e, +-I_peak), one SYNC of
    RPDO latency (a command sent in period k acts from SYNC k+1), the i_q* low-pass at
    ``iq_filter_hz`` and the current loop as a first-order lag at Kp_i/L_q (~780 Hz; its PI
    zero cancels the R_s/L_q pole). Both lags are discretized exactly for the zero-order-held
    command. Not modelled here: the I^2t fold-back (a replay of a log that stays under the
    continuous rating is unaffected) and the back-EMF disturbance the PI rejects.
    """
    cmd = np.clip(
        np.asarray(target_torque_Nm, float) / p.torque_constant_Nm_per_A,
        -p.current_limit_peak_A,
        p.current_limit_peak_A,
    )
    cmd = np.concatenate([[0.0], cmd[:-1]])  # one SYNC of latency
    a1 = 2.0 * math.pi * p.iq_filter_hz
    a2 = p.current_kp_V_per_A / p.q_inductance_H
    # two cascaded first-order lags under ZOH, exact per interval (distinct poles a1 != a2)
    e1, e2 = math.exp(-a1 * dt_s), math.exp(-a2 * dt_s)
    x1 = x2 = 0.0
    out = np.empty_like(cmd)
    for k, u in enumerate(cmd):
        out[k] = x2
        # x2' = a2 (x1 - x2), x1' = a1 (u - x1); closed-form over one interval
        c = a2 / (a2 - a1)
        x2_new = u + (x2 - u) * e2 + (x1 - u) * c * (e1 - e2)
        x1 = u + (x1 - u) * e1
        x2 = x2_new
    return out


def with_params(p: Parameters, values: dict[str, float]) -> Parameters:
    """``p`` with the Parameters fields among ``values`` replaced (other keys ignored)."""
    names = {f.name for f in dataclasses.fields(Parameters)}
    return p.with_overrides({k: v for k, v in values.items() if k in names})
