"""The elastic linear equivalent model (Section III) obeys the physics it was derived from."""

import numpy as np
import pytest

from analysis.parameters import Parameters
from drake_systems import linear_model as lm


@pytest.fixture(scope="module")
def eq():
    return lm.Equivalents.from_parameters(Parameters())


def test_road_velocity_passes_to_the_body_at_dc():
    # a constant road velocity lifts the whole car: zdot_s = zdot_u = zdot_r, no deflection
    g = lm.position_model()
    dc = np.asarray(g.C @ np.linalg.solve(-g.A, g.B) + g.D)
    assert dc[0, 0] == pytest.approx(1.0, abs=1e-9)
    assert dc[1, 0] == pytest.approx(0.0, abs=1e-9) and dc[2, 0] == pytest.approx(0.0, abs=1e-9)


def test_static_twist_compresses_the_strut(eq):
    # dl_TOR > 0 pulls the masses together with k_LSS^eq dl_TOR:
    # static dl_s = k_LSS^eq/k_SD^eq * dl_TOR
    g = lm.position_model()
    dc = np.asarray(g.C @ np.linalg.solve(-g.A, g.B) + g.D)
    assert dc[1, 1] == pytest.approx(eq.k_lss_eq_N_per_m / eq.k_sd_eq_N_per_m, rel=1e-9)
    assert dc[2, 1] == pytest.approx(0.0, abs=1e-12)  # internal force: the tyre load is unchanged


def test_newton_third_law_in_the_unsprung_equation(eq):
    """Suspension forces on m_s and m_u are equal and opposite (the corrected eq. 21)."""
    g = lm.position_model()
    x = np.array([0.1, -0.2, 0.004, 0.0])  # no tyre deflection, so only suspension forces act
    u = np.array([0.0, 0.003])
    xdot = g.A @ x + g.B @ u
    force_on_sprung = eq.m_s_kg * xdot[0]
    tyre = eq.k_t_N_per_m * x[3] + eq.c_t_Ns_per_m * (u[0] - x[1])
    force_on_unsprung = eq.m_u_kg * xdot[1] - tyre
    assert force_on_unsprung == pytest.approx(-force_on_sprung, rel=1e-12)
    # and the sprung equation is eq. (21) as printed, with dl_LSS = dl_s + dl_TOR
    dls, dl_lss = x[2], x[2] + u[1]
    paper = (
        (eq.k_lss_eq_N_per_m + eq.k_sd_eq_N_per_m) * dls
        + eq.c_sd_eq_Ns_per_m * (x[1] - x[0])
        - eq.k_lss_eq_N_per_m * dl_lss
    )
    assert force_on_sprung == pytest.approx(paper, rel=1e-12)


def test_torque_model_is_the_position_model_through_the_shaft(eq):
    # T_RC = k_LSS (beta1/beta2) dl_TOR: the two inputs differ by that static factor
    gt, gp = lm.torque_model(), lm.position_model()
    assert np.allclose(gp.B[:, 1], gt.B[:, 1] * eq.torque_per_dl_tor_Nm_per_m)
    assert eq.torque_per_dl_tor_Nm_per_m == pytest.approx(3300.0 * 8.0, rel=0.02)


def test_acceleration_output_is_the_derivative_of_velocity():
    g = lm.torque_model()
    rng = np.random.default_rng(1)
    x, u = rng.normal(size=4), rng.normal(size=2)
    assert (g.C @ x + g.D @ u)[3] == pytest.approx((g.A @ x + g.B @ u)[0])


def test_passive_body_mode_near_2_hz():
    body, wheel = lm.passive_modes_hz()
    assert 1.8 < body < 2.2  # the GT car's 2 Hz chassis resonance (Section V.A)
    assert 10.0 < wheel < 15.0


def test_unknown_scheme():
    with pytest.raises(ValueError, match="torque|position"):
        lm.model("hybrid")


def test_matches_the_drake_rig_linearized_at_equilibrium():
    """Section III's model equals the multi-body rig (Drake, frictions off, torque T_s as input,
    no actuator: the shaft/drive are not part of eq. 21) linearized at static equilibrium:
    responses from road velocity and rocker torque to [zdot_s, dl_s, dl_t] within 2 % over
    0.1-20 Hz (measured: < 0.8 %, the rest is the rocker inertia J_l and the eq. 14 constants)."""
    pytest.importorskip("pydrake")
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import Linearize, Multiplexer

    from drake_systems.rig import (
        KINEMATICS_OUTPUTS,
        RigModel,
        make_kinematics_systems,
        make_rig_system,
    )

    p = Parameters().with_overrides({"rail_friction_N": 0.0, "plate_friction_coefficient": 0.0})
    b = DiagramBuilder()
    rig = b.AddSystem(make_rig_system(p))
    powers, kin = (b.AddSystem(s) for s in make_kinematics_systems(p))
    b.Connect(rig.get_output_port(), powers.get_input_port())
    b.Connect(powers.get_output_port(), kin.get_input_port())
    mux = b.AddSystem(Multiplexer([3, len(KINEMATICS_OUTPUTS)]))  # [z_r, zdot_r, T_s] + kinematics
    b.ExportInput(mux.get_input_port(0), "u")
    b.Connect(kin.get_output_port(), mux.get_input_port(1))
    b.Connect(mux.get_output_port(0), rig.get_input_port())
    b.ExportOutput(rig.get_output_port(), "state")  # [z_s, theta_LW, zdot_s, thetadot_LW]
    d = b.Build()
    ctx = d.CreateDefaultContext()
    d.GetMutableSubsystemContext(rig, ctx).SetContinuousState(RigModel(p).equilibrium_state())
    d.get_input_port(0).FixValue(ctx, [0.0, 0.0, 0.0])
    assert np.max(np.abs(d.EvalTimeDerivatives(ctx).CopyToVector())) < 1e-6  # it is the equilibrium
    lin = Linearize(d, ctx)
    A, B, C, D = lin.A(), lin.B(), lin.C(), lin.D()
    beta2 = p.wishbone_length_m * np.cos(p.wishbone_angle_eq_rad)  # dl_s = beta2 dtheta_LW
    g = lm.torque_model(p)
    for f in np.geomspace(0.1, 20.0, 25):
        s = 2j * np.pi * f
        H = C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B) + D
        cols = []
        for h, road in (
            (H[:, 0] / s + H[:, 1], 1.0 / s),
            (H[:, 2], 0.0),
        ):  # road velocity: z_r = v/s
            dls = beta2 * h[1]
            cols.append([h[2], dls, road - h[0] - dls])
        drake = np.array(cols).T
        linear = np.asarray(g(s))[:3, :]
        assert np.allclose(drake, linear, rtol=0.02, atol=0), f"at {f:.2f} Hz"
