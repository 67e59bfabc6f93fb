"""PMSM drive cascade + gearbox, eqs. (1)-(5), Table II (no Simulator)."""

import math

import numpy as np
import pytest

from analysis.parameters import Parameters
from analysis.schema import MODE_POSITION, MODE_TORQUE
from drake_systems.drive import (
    DRIVE_INPUT_NAMES,
    DRIVE_OUTPUTS,
    DRIVE_STATE_NAMES,
    drive_evaluate,
    gearbox_output_torque,
    make_drive_system,
)

P = Parameters()
G, ETA, KE = P.gearbox_ratio, P.gearbox_efficiency, P.torque_constant_Nm_per_A


def state(**kw):
    x = dict.fromkeys(DRIVE_STATE_NAMES, 0.0)
    x.update(kw)
    return [x[n] for n in DRIVE_STATE_NAMES]


def ev(x, mode=MODE_TORQUE, torque=0.0, angle=0.0, t_s=0.0, p=P):
    out = drive_evaluate(x, [mode, torque, angle, t_s], p)
    d = dict(zip(DRIVE_STATE_NAMES, (float(v) for v in out["derivatives"])))
    return d, {k: float(v) for k, v in out.items() if k != "derivatives"}


@pytest.mark.parametrize(
    "t_hss, w_hss, motoring",
    [(2.0, 100.0, True), (-2.0, -100.0, True), (2.0, -100.0, False), (-2.0, 100.0, False)],
)
def test_gearbox_efficiency_by_power_flow_in_all_four_quadrants(t_hss, w_hss, motoring):
    """eq. (3)-(4): motoring loses (1-eta) on the way to the LSS, generating needs 1/eta from it."""
    t_lss = gearbox_output_torque(t_hss, w_hss, P)
    assert t_lss == pytest.approx(G * t_hss * (ETA if motoring else 1.0 / ETA), rel=1e-9)
    # Power into the gearbox never falls short of the power out (losses are losses).
    p_hss, p_lss = t_hss * w_hss, t_lss * w_hss / G
    assert (p_hss >= p_lss) if motoring else (-p_lss >= -p_hss)


def test_the_same_quadrants_through_the_drive_mechanics():
    """J_m domega_LSS/dt = T_LSS - T_s with T_HSS = K_e i_q - c_r omega - T_rf tanh(omega/w0)."""
    for iq, w_lss in [(4.0, 2.5), (-4.0, -2.5), (4.0, -2.5), (-4.0, 2.5)]:
        d, out = ev(state(iq=iq, omega_lss=w_lss), t_s=30.0)
        w_hss = G * w_lss
        t_hss = (
            KE * iq
            - P.hss_viscous_Nms_per_rad * w_hss
            - P.hss_friction_Nm * math.tanh(w_hss / P.hss_friction_speed_rad_s)
        )
        eff = ETA if t_hss * w_hss > 0 else 1.0 / ETA
        assert out["lss_torque_Nm"] == pytest.approx(G * t_hss * eff, rel=1e-9)
        assert d["omega_lss"] == pytest.approx(
            (G * t_hss * eff - 30.0) / P.motor_side_inertia_kgm2, rel=1e-9
        )
        assert d["theta_lss"] == w_lss
        assert out["hss_speed_rad_s"] == pytest.approx(w_hss)


def test_current_pi_and_q_axis_by_hand():
    x = state(iq=1.0, iq_ref=2.0, current_integral_V=0.5, omega_lss=3.0)
    d, out = ev(x)
    e = 2.0 - 1.0
    vq = P.current_kp_V_per_A * e + 0.5
    assert out["vq_V"] == pytest.approx(vq)
    assert d["current_integral_V"] == pytest.approx(P.current_kp_V_per_A / P.current_ti_s * e)
    w_hss = G * 3.0
    assert d["iq"] == pytest.approx(
        (vq - P.stator_resistance_ohm * 1.0 - P.back_emf_V_per_rad_s * w_hss) / P.q_inductance_H
    )
    assert out["electromagnetic_torque_Nm"] == pytest.approx(KE * 1.0)
    assert out["pmsm_power_W"] == pytest.approx(
        KE * 1.0 * w_hss + 1.5 * P.stator_resistance_ohm * 1.0
    )


def test_voltage_clamp_with_back_calculation_anti_windup():
    x = state(iq=0.0, iq_ref=7.0, current_integral_V=150.0)
    d, out = ev(x)
    v_unsat = P.current_kp_V_per_A * 7.0 + 150.0
    assert v_unsat > P.voltage_limit_V
    assert out["vq_V"] == pytest.approx(P.voltage_limit_V)
    assert d["current_integral_V"] == pytest.approx(
        P.current_kp_V_per_A / P.current_ti_s * 7.0 + (P.voltage_limit_V - v_unsat) / P.current_ti_s
    )


def test_torque_mode_sets_the_filtered_current_reference_with_the_peak_clamp():
    d, _ = ev(state(iq_ref=0.5), mode=MODE_TORQUE, torque=1.02)  # 2 A
    wc = 2 * math.pi * P.iq_filter_hz
    assert d["iq_ref"] == pytest.approx(wc * (1.02 / KE - 0.5))
    d, _ = ev(state(), mode=MODE_TORQUE, torque=-10.0)  # 19.6 A asked: peak clamp 7.5 A
    assert d["iq_ref"] == pytest.approx(wc * -P.current_limit_peak_A)
    d0, _ = ev(state(), mode=0.0, torque=1.02)  # "no mode" (0) behaves as torque mode
    assert d0["iq_ref"] == pytest.approx(wc * 1.02 / KE)


def test_i2t_budget_folds_the_clamp_back_to_the_continuous_rating():
    e_max = (P.current_limit_peak_A**2 - P.current_limit_continuous_A**2) * P.peak_current_time_s
    _, out = ev(state(i2t_A2s=e_max), torque=-10.0)
    assert out["current_limit_A"] == pytest.approx(P.current_limit_continuous_A)
    d, out = ev(state(i2t_A2s=0.5 * e_max, iq=7.0), torque=-10.0)
    assert out["current_limit_A"] == pytest.approx(
        0.5 * (P.current_limit_peak_A + P.current_limit_continuous_A)
    )
    assert d["i2t_A2s"] == pytest.approx(49.0 - P.current_limit_continuous_A**2)
    d, _ = ev(state(i2t_A2s=0.0, iq=1.0))
    assert d["i2t_A2s"] == 0.0  # cool and below the rating: the budget stays full


def test_position_mode_cascade_by_hand():
    """Position P -> clamped speed command -> slew-limited reference -> velocity PI -> i_q*."""
    x = state(
        lss_speed_ref_rad_s=10.0 / G, omega_lss=0.1, velocity_integral_A=0.2, theta_lss=0.001
    )  # 10 rad/s at the HSS
    d, _ = ev(x, mode=MODE_POSITION, angle=0.0015)
    w_cmd = P.position_kp_rad_s_per_rad * 0.0005
    assert abs(w_cmd) < P.speed_limit_rad_s
    assert G * d["lss_speed_ref_rad_s"] == pytest.approx(
        float(
            np.clip(
                (w_cmd - 10.0) / P.speed_reference_tracking_s,
                -P.acceleration_limit_rad_s2,
                P.acceleration_limit_rad_s2,
            )
        )
    )
    e_v = 10.0 - G * 0.1
    i_unsat = P.velocity_kp_A_per_rad_s * e_v + 0.2
    assert abs(i_unsat) < P.current_limit_peak_A
    assert d["iq_ref"] == pytest.approx(2 * math.pi * P.iq_filter_hz * i_unsat)
    assert d["velocity_integral_A"] == pytest.approx(
        P.velocity_kp_A_per_rad_s / P.velocity_ti_s * e_v
    )
    # a large position error saturates the speed command at 3000 rpm; the slew limit caps its rate
    d, _ = ev(state(), mode=MODE_POSITION, angle=1.0)
    assert G * d["lss_speed_ref_rad_s"] == pytest.approx(P.acceleration_limit_rad_s2)


def test_drake_system_matches_the_numpy_equations():
    system = make_drive_system(P)
    rng = np.random.default_rng(5)
    for mode in (MODE_TORQUE, MODE_POSITION):
        x = list(rng.normal(0, 1, len(DRIVE_STATE_NAMES)))
        u = [mode, rng.normal(), rng.normal(0, 0.01), rng.normal(0, 20)]
        ctx = system.CreateDefaultContext()
        ctx.SetContinuousState(x)
        system.get_input_port().FixValue(ctx, u)
        out = drive_evaluate(x, u, P)
        np.testing.assert_allclose(
            system.EvalTimeDerivatives(ctx).CopyToVector(),
            [float(v) for v in out["derivatives"]],
            rtol=1e-10,
            atol=1e-9,
        )
        np.testing.assert_allclose(
            system.get_output_port().Eval(ctx),
            [float(out[n]) for n in DRIVE_OUTPUTS],
            rtol=1e-10,
            atol=1e-10,
        )
    assert system.get_input_port().size() == len(DRIVE_INPUT_NAMES)


def test_diagram_drive_outputs_its_state_and_drive_signals_the_outputs():
    """The Diagram's split: ``state_output=True`` outputs the state; the stateless signals system
    computes every ``DRIVE_OUTPUTS`` value from it (the same numbers as the full-output system)."""
    from drake_systems.drive import make_drive_signals_system

    system, signals = make_drive_system(P, state_output=True), make_drive_signals_system(P)
    rng = np.random.default_rng(6)
    for mode in (MODE_TORQUE, MODE_POSITION):
        x = list(rng.normal(0, 1, len(DRIVE_STATE_NAMES)))
        u = [mode, rng.normal(), rng.normal(0, 0.01), rng.normal(0, 20)]
        ctx = system.CreateDefaultContext()
        ctx.SetContinuousState(x)
        system.get_input_port().FixValue(ctx, u)
        np.testing.assert_array_equal(system.get_output_port().Eval(ctx), x)
        sctx = signals.CreateDefaultContext()
        signals.get_input_port().FixValue(sctx, x)
        out = drive_evaluate(x, u, P)
        np.testing.assert_allclose(
            signals.get_output_port().Eval(sctx),
            [float(out[n]) for n in DRIVE_OUTPUTS],
            rtol=1e-10,
            atol=1e-10,
        )
