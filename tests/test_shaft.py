"""Elastic LSS with backlash, eq. (6)-(10) in our sign convention (no Simulator)."""

import numpy as np
import pytest

from analysis.parameters import Parameters
from drake_systems.shaft import (
    SHAFT_OUTPUTS,
    SHAFT_SYSTEM_INPUT_NAMES,
    make_shaft_system,
    shaft_evaluate,
)

P = Parameters()
ALPHA = P.backlash_half_gap_rad
K, C = P.lss_stiffness_Nm_per_rad, P.lss_damping_Nms_per_rad


def ev(theta_b, th_lss, w_lss, th_rc=0.0, w_rc=0.0, p=P):
    out = shaft_evaluate(theta_b, [th_lss, w_lss, th_rc, w_rc], p)
    return {k: (float(v[0]) if isinstance(v, list) else float(v)) for k, v in out.items()}


def test_dead_zone_transmits_no_torque():
    e = ev(0.0, 0.005, 0.3)  # key inside the gap
    assert e["rocker_torque_Nm"] == 0.0
    assert e["backlash_contact"] == 0.0
    # the massless key end follows the twist relaxation:
    # thetadot_b = thetadot_d + k/c (theta_d - theta_b)
    assert e["derivatives"] == pytest.approx(0.3 + K / C * 0.005)


def test_contact_at_plus_alpha_pushes_the_rocker_forward():
    th_d, w_d = ALPHA + 0.002, 0.1  # motor side ahead by more than the gap, still closing
    e = ev(ALPHA, th_d, w_d)
    assert e["derivatives"] == 0.0  # stays in contact
    assert e["rocker_torque_Nm"] == pytest.approx(
        K * (th_d - ALPHA) + C * w_d
    )  # eq. (6), theta_s = theta_d - alpha
    assert e["rocker_torque_Nm"] > 0 and e["backlash_contact"] == 1.0


def test_contact_at_plus_alpha_opens_when_the_torque_would_pull():
    th_d, w_d = ALPHA, -0.5  # separating
    e = ev(ALPHA, th_d, w_d)
    assert e["rocker_torque_Nm"] == 0.0
    assert e["derivatives"] == pytest.approx(w_d)  # min(0, g) = g < 0: the key leaves the flank


def test_contact_at_minus_alpha_is_the_mirror_image():
    th_d, w_d = -ALPHA - 0.003, -0.2
    e = ev(-ALPHA, th_d, w_d)
    assert e["derivatives"] == 0.0
    assert e["rocker_torque_Nm"] == pytest.approx(K * (th_d + ALPHA) + C * w_d)
    assert e["rocker_torque_Nm"] < 0 and e["backlash_contact"] == -1.0
    e = ev(-ALPHA, -ALPHA, 0.4)
    assert e["rocker_torque_Nm"] == 0.0 and e["derivatives"] == pytest.approx(0.4)


def test_overshoot_past_the_flank_is_clamped_in_the_force_law():
    """An integrator trial step may put theta_b slightly outside [-alpha, alpha]."""
    over = ev(ALPHA + 1e-4, ALPHA + 0.002, 0.1)
    exact = ev(ALPHA, ALPHA + 0.002, 0.1)
    assert over["rocker_torque_Nm"] == pytest.approx(exact["rocker_torque_Nm"])
    assert over["backlash_angle_rad"] == ALPHA
    assert over["derivatives"] == 0.0


def test_energy_balance_shaft_power_in_equals_rocker_power_out_plus_dissipation_and_storage():
    """T_s*omega_LSS = T_s*omega_RC + c*thetadot_s^2 + d/dt(k*theta_s^2/2) at any state."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        th_b = rng.choice([-ALPHA, ALPHA, rng.uniform(-ALPHA, ALPHA)])
        th_lss, w_lss, th_rc, w_rc = (
            rng.normal(0, 0.02),
            rng.normal(0, 2),
            rng.normal(0, 0.02),
            rng.normal(0, 2),
        )
        e = ev(th_b, th_lss, w_lss, th_rc, w_rc)
        t_s, th_s, w_s = e["rocker_torque_Nm"], e["twist_angle_rad"], e["twist_rate_rad_s"]
        assert t_s * w_lss == pytest.approx(t_s * w_rc + C * w_s**2 + K * th_s * w_s, abs=1e-9)
        if t_s != 0.0:  # in contact: T_s is the spring-damper torque of the twist (eq. 6)
            assert t_s == pytest.approx(K * th_s + C * w_s)
            assert t_s * np.sign(e["backlash_angle_rad"]) > 0  # +alpha pushes, -alpha pulls


def test_drake_system_matches_the_numpy_equations():
    system = make_shaft_system(P)
    rng = np.random.default_rng(3)
    for th_b in (-ALPHA, 0.3 * ALPHA, ALPHA):
        v = dict(zip(SHAFT_SYSTEM_INPUT_NAMES, rng.normal(0, 0.01, len(SHAFT_SYSTEM_INPUT_NAMES))))
        v["beta1_rad_per_rad"] = 3.2
        ctx = system.CreateDefaultContext()
        ctx.SetContinuousState([th_b])
        system.get_input_port().FixValue(ctx, [v[n] for n in SHAFT_SYSTEM_INPUT_NAMES])
        w_rc = v["beta1_rad_per_rad"] * v["thetadot_lw"]
        e = ev(th_b, v["lss_angle_rad"], v["lss_speed_rad_s"], v["rocker_angle_rad"], w_rc)
        assert system.EvalTimeDerivatives(ctx).CopyToVector()[0] == pytest.approx(
            e["derivatives"], abs=1e-12
        )
        np.testing.assert_allclose(
            system.get_output_port().Eval(ctx), [e[n] for n in SHAFT_OUTPUTS], atol=1e-12
        )
