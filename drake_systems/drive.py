"""PMSM servo drive (CiA 402-like cascade) + gearbox + motor-side LSS inertia: eqs. (1)-(5),
Table II.

The q-axis current loop (PI with voltage clamp and back-calculation anti-windup), the i_q*
clamp folding back from the peak to the continuous limit by an I^2t budget, a low-pass on i_q*,
and the modes of ``mode_of_operation`` (8: cyclic synchronous position, a slew-limited speed
reference and a velocity PI; anything else, e.g. 10: cyclic synchronous torque); then the torque
flow T_em = K_e i_q -> HSS losses -> gearbox (eta^M by the smoothed power-flow sign) -> J_m at
the LSS. The loops are continuous (a drive samples them far above their bandwidths); the discrete
CAN command path is the scheme's (``diagram.py``). The equations in full, and why the speed
reference is held in LSS units: docs/model.md, "Drive".

State ``DRIVE_STATE_NAMES``; input ``DRIVE_INPUT_NAMES``; output ``DRIVE_OUTPUTS`` (state
functions only: no direct feedthrough, so the drive -> shaft -> drive loop is not algebraic).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

from analysis.parameters import Parameters
from analysis.schema import MODE_POSITION
from drake_systems.geometry import NUMPY_OPS

DRIVE_STATE_NAMES = (
    "iq",
    "current_integral_V",
    "velocity_integral_A",
    "iq_ref",
    "lss_speed_ref_rad_s",
    "theta_lss",
    "omega_lss",
    "i2t_A2s",
)
DRIVE_INPUT_NAMES = (
    "mode_of_operation",
    "target_torque_Nm",
    "target_lss_angle_rad",
    "rocker_torque_Nm",
)
#: The drive's command inputs (the first three of ``DRIVE_INPUT_NAMES``), as a scheme sets them.
DRIVE_COMMAND_NAMES = DRIVE_INPUT_NAMES[:3]
DRIVE_OUTPUTS = (
    "lss_angle_rad",
    "lss_speed_rad_s",
    "hss_speed_rad_s",
    "iq_A",
    "iq_ref_A",
    "electromagnetic_torque_Nm",
    "vq_V",
    "pmsm_power_W",
    "lss_torque_Nm",
    "current_limit_A",
)


def _clip(x, lo, hi, ops):
    return ops.minimum(ops.maximum(x, lo), hi)


def gearbox_output_torque(t_hss, omega_hss, p: Parameters, ops=NUMPY_OPS):
    """T_LSS [N*m] of eq. (3)-(4) with the smoothed power-flow mode (docs/model.md)."""
    eta = p.gearbox_efficiency
    eta_gen = eta * p.gearbox_generating_efficiency_ratio  # back-driven (M = -1)
    m = ops.tanh(t_hss * omega_hss / p.power_flow_smoothing_W)
    # (1+m)/2 eta + (1-m)/2 / eta_gen, written with m once (the C++ interpreter evaluates every
    # occurrence of a subexpression again)
    eff = 0.5 * (eta + 1.0 / eta_gen) + 0.5 * (eta - 1.0 / eta_gen) * m
    g_ratio = p.gearbox_ratio
    # gearbox friction against the motion: Coulomb T_c plus mu of the transmitted torque
    # (Drake folds the term away when both are 0: the declared model's Expression is unchanged)
    friction = (
        p.gearbox_coulomb_friction_Nm
        + p.gearbox_load_friction_coefficient * g_ratio * ops.abs(t_hss)
    ) * ops.tanh(omega_hss / p.hss_friction_speed_rad_s)
    return g_ratio * t_hss * eff - friction


def drive_evaluate(x: Sequence, u: Sequence, p: Parameters, ops=NUMPY_OPS) -> dict[str, Any]:
    """Derivatives and outputs of the drive at state x, input u (``DRIVE_INPUT_NAMES``)."""
    iq, i_int, v_int, iq_ref, w_ref_lss, th_lss, w_lss, i2t = x
    mode, target_torque, target_angle, t_s = u
    g_ratio, k_e = p.gearbox_ratio, p.torque_constant_Nm_per_A
    w_hss = g_ratio * w_lss

    # Current clamp with I^2t fold-back.
    i_cont, i_peak = p.current_limit_continuous_A, p.current_limit_peak_A
    e_max = (i_peak**2 - i_cont**2) * p.peak_current_time_s
    i_lim = i_peak - (i_peak - i_cont) / e_max * _clip(
        i2t, 0.0, e_max, ops
    )  # clip(E / E_max, 0, 1), no division
    excess = iq * iq - i_cont**2
    i2t_dot = ops.where(i2t > 0.0, excess, ops.maximum(0.0, excess))

    # Position P -> slew-limited speed reference -> velocity PI (mode 8).
    position_mode = ops.abs(mode - MODE_POSITION) < 0.5  # any other value (also 0): torque mode
    # the reference is held at the LSS (docs/model.md, "Drive"); the limits act on HSS speed
    w_lim_lss = p.speed_limit_rad_s / g_ratio
    w_cmd_lss = _clip(
        p.position_kp_rad_s_per_rad / g_ratio * (target_angle - th_lss), -w_lim_lss, w_lim_lss, ops
    )
    w_cmd_lss = ops.where(
        position_mode, w_cmd_lss, w_lss
    )  # torque mode: reference follows the motor
    a_lim_lss = p.acceleration_limit_rad_s2 / g_ratio
    w_ref_dot = _clip(
        (w_cmd_lss - w_ref_lss) / p.speed_reference_tracking_s, -a_lim_lss, a_lim_lss, ops
    )
    e_v = g_ratio * (w_ref_lss - w_lss)  # = omega_ref - omega_HSS
    i_vel_unsat = p.velocity_kp_A_per_rad_s * e_v + v_int
    i_vel = _clip(i_vel_unsat, -i_lim, i_lim, ops)
    if isinstance(target_torque, (int, float)) and abs(target_torque / k_e) <= i_cont:
        # a constant target within the continuous rating: never clamped (i_lim >= I_cont), so the
        # compiled passive plant does not evaluate the clamp
        i_torque = target_torque / k_e
    else:
        i_torque = _clip(target_torque / k_e, -i_lim, i_lim, ops)
    i_cmd = ops.where(position_mode, i_vel, i_torque)
    ti_v = p.velocity_ti_s
    v_int_dot = ops.where(
        position_mode,
        p.velocity_kp_A_per_rad_s / ti_v * e_v + (i_vel - i_vel_unsat) / ti_v,
        (i_torque - v_int) / ti_v,
    )
    iq_ref_dot = 2.0 * math.pi * p.iq_filter_hz * (i_cmd - iq_ref)

    # Current PI with back-calculation anti-windup -> q-axis voltage -> q-axis current.
    e_i = iq_ref - iq
    kp_i, ti_i, v_lim = p.current_kp_V_per_A, p.current_ti_s, p.voltage_limit_V
    vq_unsat = kp_i * e_i + i_int
    vq = _clip(vq_unsat, -v_lim, v_lim, ops)
    # kp/ti e_i + (vq - vq_unsat)/ti, with vq_unsat = kp e_i + I_i: the integral tracks vq
    i_int_dot = (vq - i_int) / ti_i
    # the motor's own K_e (torque_constant_ratio) sets its torque and back-EMF; the drive's K_e
    # (Table II) converts the torque target and reports T_em, as the rig measures it from i_q
    k_motor = p.torque_constant_ratio
    back_emf = k_motor * p.back_emf_V_per_rad_s * w_hss
    iq_dot = (vq - p.stator_resistance_ohm * iq - back_emf) / p.q_inductance_H

    # Torque flow, eqs. (1)-(5).
    t_em = k_e * iq
    t_loss = p.hss_viscous_Nms_per_rad * w_hss + p.hss_friction_Nm * ops.tanh(
        w_hss / p.hss_friction_speed_rad_s
    )
    t_lss = gearbox_output_torque(k_motor * t_em - t_loss, w_hss, p, ops)
    w_lss_dot = (t_lss - t_s) / p.motor_side_inertia_kgm2

    return {
        "derivatives": [
            iq_dot,
            i_int_dot,
            v_int_dot,
            iq_ref_dot,
            w_ref_dot,
            w_lss,
            w_lss_dot,
            i2t_dot,
        ],
        "lss_angle_rad": th_lss,
        "lss_speed_rad_s": w_lss,
        "hss_speed_rad_s": w_hss,
        "iq_A": iq,
        "iq_ref_A": iq_ref,
        "electromagnetic_torque_Nm": t_em,
        "vq_V": vq,
        "pmsm_power_W": t_em * w_hss + 1.5 * p.stator_resistance_ohm * iq * iq,
        "lss_torque_Nm": t_lss,
        "current_limit_A": i_lim,
    }


def make_drive_system(p: Parameters, state_output: bool = False):
    """SymbolicVectorSystem: state ``DRIVE_STATE_NAMES``, input ``DRIVE_INPUT_NAMES``, output
    ``DRIVE_OUTPUTS``.

    ``state_output=True`` (what the Diagram uses): the output is the state itself
    (``DRIVE_STATE_NAMES``) and :func:`make_drive_signals_system` computes ``DRIVE_OUTPUTS`` from it
    for the loggers. The shaft needs only theta_LSS and omega_LSS at every derivative evaluation,
    and Drake evaluates a SymbolicVectorSystem's whole output vector whenever one element is
    read: the ten signal expressions (voltage clamp, gearbox power flow, I^2t fold-back) cost
    ~2.5 us per evaluation, ~12 % of the plant's, where the state output is a copy.
    """
    import numpy as np
    import pydrake.symbolic as sym
    from pydrake.systems.primitives import SymbolicVectorSystem

    from drake_systems.symbolic_ops import SYMBOLIC_OPS, expression_vector

    x = [sym.Variable(n) for n in DRIVE_STATE_NAMES]
    u = [sym.Variable(n) for n in DRIVE_INPUT_NAMES]
    ev = drive_evaluate(x, u, p, SYMBOLIC_OPS)
    return SymbolicVectorSystem(
        state=np.array(x),
        input=np.array(u),
        dynamics=expression_vector(ev["derivatives"]),
        output=expression_vector(x if state_output else [ev[n] for n in DRIVE_OUTPUTS]),
    )


def make_drive_signals_system(p: Parameters):
    """Stateless SymbolicVectorSystem: drive state (``DRIVE_STATE_NAMES``) -> ``DRIVE_OUTPUTS``.

    Every drive output is a function of the drive state alone (no input feedthrough), so this
    system reads only the state output of ``make_drive_system(p, state_output=True)``; in the
    Diagram only the loggers and schemes evaluate it (once per sample, not per derivative).
    """
    import pydrake.symbolic as sym

    from drake_systems.symbolic_ops import SYMBOLIC_OPS, as_expression, stateless_system

    x = [sym.Variable(n) for n in DRIVE_STATE_NAMES]
    u = [sym.Variable(n) for n in DRIVE_INPUT_NAMES]
    outputs = [as_expression(drive_evaluate(x, u, p, SYMBOLIC_OPS)[n]) for n in DRIVE_OUTPUTS]
    state_ids = {v.get_id() for v in x}
    free = [str(v) for e in outputs for v in e.GetVariables() if v.get_id() not in state_ids]
    if free:  # a drive output that read an input would need the input here
        raise AssertionError(f"drive outputs depend on {sorted(set(free))}")
    return stateless_system(x, outputs)
