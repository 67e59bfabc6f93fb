"""Elastic low-speed shaft (LSS) with backlash at the LSS-rocker key: eqs. (5)-(10), consistent
signs.

theta_s = theta_LSS - theta_LSS2 (twist, + when the motor end leads), theta_b = theta_LSS2 -
theta_RC in [-alpha, +alpha] (the key in its gap), T_s = k_LSS theta_s + c_LSS thetadot_s on the
rocker (the motor side feels -T_s). The massless key end carries torque only in contact: T_s = 0
in the gap, >= 0 at +alpha, <= 0 at -alpha; an integrator's overshoot past +-alpha counts as
contact and the force law sees theta_b clamped into the gap. The equations, the sign convention
against the paper's and the power balance: docs/model.md, "Shaft".

State [theta_b]; input [theta_LSS, omega_LSS, theta_RC, omega_RC] (rad, rad/s from equilibrium;
the Drake system takes ``SHAFT_SYSTEM_INPUT_NAMES`` and forms omega_RC itself); output
``SHAFT_OUTPUTS`` = [T_s, theta_b (clamped), contact flag -1/0/+1]. T_s has direct feedthrough
from the angles (a spring force), so the rig and drive outputs feeding it are state functions.
"""

from __future__ import annotations

from typing import Any, Sequence

from analysis.parameters import Parameters
from drake_systems.geometry import NUMPY_OPS

SHAFT_STATE_NAMES = ("backlash_angle",)
SHAFT_INPUT_NAMES = ("lss_angle_rad", "lss_speed_rad_s", "rocker_angle_rad", "rocker_speed_rad_s")
#: Input of the Drake shaft system: drive [theta_LSS, omega_LSS], the rig kinematics outputs
#: (``rig.KINEMATICS_OUTPUTS``: theta_RC, beta1, ...) and the rig state (``rig.RIG_STATE_NAMES``);
#: omega_RC = beta1 * thetadot_LW is formed inside.
SHAFT_SYSTEM_INPUT_NAMES = (
    "lss_angle_rad",
    "lss_speed_rad_s",
    "rocker_angle_rad",
    "beta1_rad_per_rad",
    "dbeta1_rad_per_rad2",
    "strut_length_m",
    "beta3_m_per_rad",
    "z_s",
    "theta_lw",
    "zdot_s",
    "thetadot_lw",
)
SHAFT_OUTPUTS = ("rocker_torque_Nm", "backlash_angle_rad", "backlash_contact")


def shaft_evaluate(
    theta_b, u: Sequence, p: Parameters, ops=NUMPY_OPS, spring_rate=None
) -> dict[str, Any]:
    """thetadot_b [rad/s], T_s [N*m], clamped theta_b [rad], contact flag, twist rate [rad/s].

    ``spring_rate`` [rad/s]: omega_LSS + (k/c) (theta_LSS - theta_RC) precomputed (the plant's
    kinematics system forms it, an affine function of the state); default from ``u``.
    """
    th_lss, w_lss, th_rc, w_rc = u
    alpha = p.backlash_half_gap_rad
    k, c = p.lss_stiffness_Nm_per_rad, p.lss_damping_Nms_per_rad
    th_b = ops.minimum(ops.maximum(theta_b, -alpha), alpha)
    th_d, w_d = th_lss - th_rc, w_lss - w_rc
    if spring_rate is None:
        spring_rate = w_lss + (k / c) * th_d
    # g = w_d + (k/c) (th_d - th_b) with th_b clamped: in contact the clamp is exactly +-alpha, in
    # the gap theta_b itself, so each branch uses its own g (same values, no clamp to evaluate)
    g_up = spring_rate - w_rc - (k / c) * alpha
    g_lo = spring_rate - w_rc + (k / c) * alpha
    g_gap = spring_rate - w_rc - (k / c) * theta_b
    upper, lower = theta_b >= alpha, theta_b <= -alpha
    th_b_dot = ops.where(
        upper, ops.minimum(0.0, g_up), ops.where(lower, ops.maximum(0.0, g_lo), g_gap)
    )
    t_s = c * ops.where(
        upper, ops.maximum(0.0, g_up), ops.where(lower, ops.minimum(0.0, g_lo), 0.0)
    )
    return {
        "derivatives": [th_b_dot],
        "rocker_torque_Nm": t_s,
        "backlash_angle_rad": th_b,
        "backlash_contact": ops.where(upper, 1.0, ops.where(lower, -1.0, 0.0)),
        "twist_angle_rad": th_d - th_b,
        "twist_rate_rad_s": w_d - th_b_dot,
    }


def make_shaft_system(p: Parameters):
    """SymbolicVectorSystem: state [theta_b], input ``SHAFT_SYSTEM_INPUT_NAMES``, output
    ``SHAFT_OUTPUTS``."""
    import numpy as np
    import pydrake.symbolic as sym
    from pydrake.systems.primitives import SymbolicVectorSystem

    from drake_systems.symbolic_ops import SYMBOLIC_OPS, expression_vector

    x = [sym.Variable(n) for n in SHAFT_STATE_NAMES]
    v = {n: sym.Variable(n) for n in SHAFT_SYSTEM_INPUT_NAMES}
    u = [
        v["lss_angle_rad"],
        v["lss_speed_rad_s"],
        v["rocker_angle_rad"],
        v["beta1_rad_per_rad"] * v["thetadot_lw"],
    ]
    ev = shaft_evaluate(x[0], u, p, SYMBOLIC_OPS)
    return SymbolicVectorSystem(
        state=np.array(x),
        input=np.array(list(v.values())),
        dynamics=expression_vector(ev["derivatives"]),
        output=expression_vector([ev[n] for n in SHAFT_OUTPUTS]),
    )
