"""Rig dynamics: each test states a physical fact and checks the equations (no Simulator)."""

import numpy as np
import pytest

from analysis.parameters import Parameters
from drake_systems.geometry import Geometry
from drake_systems.rig import (
    KINEMATICS_RANGE_RAD,
    RIG_INPUT_NAMES,
    RIG_SIGNALS_OUTPUTS,
    RigModel,
    linkage,
    make_kinematics_systems,
    make_rig_signals_system,
    make_rig_system,
)

P = Parameters()


@pytest.fixture(scope="module")
def model():
    return RigModel(P)


@pytest.fixture(scope="module")
def drake_rig():
    return make_rig_system(P)


def rig_derivatives_drake(system, model, x, road, t_s):
    """EvalTimeDerivatives of the Drake rig with the kinematics inputs of the same model."""
    ctx = system.CreateDefaultContext()
    ctx.SetContinuousState(x)
    u = list(road) + [t_s] + [float(v) for v in model.kinematics_outputs(x[1])]
    system.get_input_port().FixValue(ctx, u)
    return system.EvalTimeDerivatives(ctx).CopyToVector()


def test_exact_four_bar_derivatives_match_finite_differences():
    g = Geometry(P)
    for th in (-0.1, 0.0, 0.07):
        lk, fd = linkage(th, P), g.betas(th)
        assert lk.beta1 == pytest.approx(fd["beta1"], rel=1e-8)
        assert lk.dbeta1 == pytest.approx(
            fd["dbeta1"], rel=1e-4
        )  # FD second derivative ~1e-6 noise
        assert lk.beta3 == pytest.approx(fd["beta3"], rel=1e-8)
        assert lk.scrub_rate == pytest.approx(fd["scrub_rate_m_per_rad"], abs=1e-9)


def test_polynomial_kinematics_match_the_exact_linkage_over_the_stroke(model):
    lo, hi = KINEMATICS_RANGE_RAD
    th = np.linspace(lo, hi, 101)
    ex, po = linkage(th, P), model.kinematics(th)
    assert np.max(np.abs(po.rocker_angle - ex.rocker_angle)) < 1e-9
    assert np.max(np.abs(po.beta1 - ex.beta1)) < 1e-6 * np.max(np.abs(ex.beta1))
    assert np.max(np.abs(po.dbeta1 - ex.dbeta1)) < 1e-4 * np.max(np.abs(ex.dbeta1))
    assert np.max(np.abs(po.strut_length - ex.strut_length)) < 1e-11
    assert np.max(np.abs(po.beta3 - ex.beta3)) < 1e-9


def test_kinematics_systems_reproduce_the_polynomials(model):
    powers, poly = make_kinematics_systems(P)
    th = 0.043
    c1 = powers.CreateDefaultContext()
    powers.get_input_port().FixValue(c1, [0.0, th, 0.0, 0.0])
    pw = powers.get_output_port().Eval(c1)
    c2 = poly.CreateDefaultContext()
    poly.get_input_port().FixValue(c2, pw)
    np.testing.assert_allclose(
        poly.get_output_port().Eval(c2), model.kinematics_outputs(th), rtol=1e-12, atol=1e-14
    )
    assert model.kinematics_outputs(P.wishbone_angle_eq_rad)[0] == pytest.approx(
        0.0, abs=1e-10
    )  # from equilibrium


def test_static_equilibrium_under_gravity(model, drake_rig):
    d = rig_derivatives_drake(drake_rig, model, model.equilibrium_state(), [0.0, 0.0], 0.0)
    np.testing.assert_allclose(d, 0.0, atol=1e-6)


def test_small_deflection_is_restored_by_the_equivalent_strut_stiffness(model, drake_rig):
    """Tyre force held at its static value (road follows the wheel):
    Q_theta = -k_SD^eq beta2^2 dtheta."""
    dth = 2e-4
    th = P.wishbone_angle_eq_rad + dth
    z_u = P.wishbone_length_m * (np.sin(th) - np.sin(P.wishbone_angle_eq_rad))
    d = rig_derivatives_drake(drake_rig, model, [0.0, th, 0.0, 0.0], [z_u, 0.0], 0.0)
    k_eq = Geometry(P).equivalents()["k_sd_eq_N_per_m"]
    beta2 = P.wishbone_length_m * np.cos(P.wishbone_angle_eq_rad)
    q_th = -k_eq * beta2**2 * dth
    b1 = linkage(P.wishbone_angle_eq_rad, P).beta1
    m11 = P.sprung_mass_kg + P.unsprung_mass_kg
    m12 = P.unsprung_mass_kg * beta2
    m22 = P.unsprung_mass_kg * P.wishbone_length_m**2 + P.rocker_inertia_kgm2 * b1**2
    det = m11 * m22 - m12**2
    assert d[3] == pytest.approx(m11 * q_th / det, rel=3e-3)
    assert d[2] == pytest.approx(-m12 * q_th / det, rel=3e-3)
    assert d[3] < 0  # wheel pushed up (compression) is driven back down


def test_shaft_torque_enters_through_beta1(model, drake_rig):
    """Virtual work (eq. 16): T_s on the rocker is a generalized force T_s*beta1 on theta_LW."""
    x = model.equilibrium_state()
    d0 = rig_derivatives_drake(drake_rig, model, x, [0.0, 0.0], 0.0)
    d1 = rig_derivatives_drake(drake_rig, model, x, [0.0, 0.0], 10.0)
    b1 = linkage(P.wishbone_angle_eq_rad, P).beta1
    m11 = P.sprung_mass_kg + P.unsprung_mass_kg
    m12 = P.unsprung_mass_kg * P.wishbone_length_m
    m22 = P.unsprung_mass_kg * P.wishbone_length_m**2 + P.rocker_inertia_kgm2 * b1**2
    det = m11 * m22 - m12**2
    assert d1[3] - d0[3] == pytest.approx(m11 * 10.0 * b1 / det, rel=1e-6)
    assert d1[2] - d0[2] == pytest.approx(-m12 * 10.0 * b1 / det, rel=1e-6)


def test_tyre_lifts_off_without_tension(model):
    x = model.equilibrium_state()
    ev = model.evaluate(x, [-0.05, 0.0, 0.0])  # road 5 cm below the rest position: no contact
    assert float(ev["tyre_force_N"]) == 0.0
    # wheel in the air: the strut preload, which balanced (m_s + m_u) g - m_u g through the
    # motion ratio, now pushes the wheel down: Q_z = -(m_s + m_u) g, Q_th = -(m_s + m_u) g beta2.
    # At this instant the body is still held by the strut (zdd_s ~ 0) and the wheel drops.
    g = P.gravity_m_s2
    m11 = P.sprung_mass_kg + P.unsprung_mass_kg
    b1 = linkage(P.wishbone_angle_eq_rad, P).beta1
    m12 = P.unsprung_mass_kg * P.wishbone_length_m
    m22 = P.unsprung_mass_kg * P.wishbone_length_m**2 + P.rocker_inertia_kgm2 * b1**2
    q = np.array([-m11 * g, -m11 * g * P.wishbone_length_m])
    expect = np.linalg.solve([[m11, m12], [m12, m22]], q)
    assert float(ev["derivatives"][2]) == pytest.approx(expect[0], rel=1e-6)
    assert float(ev["derivatives"][3]) == pytest.approx(expect[1], rel=1e-6)
    assert abs(expect[0]) < 0.01 * g and expect[1] * P.wishbone_length_m < -5 * g
    # compressed but separating fast: the damper cannot pull the wheel down either
    ev = model.evaluate(
        x,
        [
            0.0,
            -2.0 * P.tyre_stiffness_N_per_m * model.tyre_precompression_m / P.tyre_damping_Ns_per_m,
            0.0,
        ],
    )
    assert float(ev["tyre_force_N"]) == 0.0


def test_energy_is_conserved_without_dissipation():
    """Checks the mass matrix and velocity-product terms: with no damping or friction the
    kinetic + strut + tyre + gravity energy stays constant along a large free motion."""
    from scipy.integrate import solve_ivp

    p = P.with_overrides(
        {"strut_damping_Ns_per_m": 0.0, "tyre_damping_Ns_per_m": 0.0, "rocker_inertia_kgm2": 0.05}
    )
    m = RigModel(p)
    g = p.gravity_m_s2

    def energy(x):
        lk = m.kinematics(x[1])
        z_u = x[0] + lk.wheel_z - m.wheel_z0_m
        mm = np.array(
            [
                [p.sprung_mass_kg + p.unsprung_mass_kg, p.unsprung_mass_kg * lk.beta2],
                [
                    p.unsprung_mass_kg * lk.beta2,
                    p.unsprung_mass_kg * (lk.beta2**2 + lk.scrub_rate**2)
                    + p.rocker_inertia_kgm2 * lk.beta1**2,
                ],
            ]
        )
        qd = np.array([x[2], x[3]])
        comp = -z_u + m.tyre_precompression_m
        assert comp > 0
        return (
            0.5 * qd @ mm @ qd
            + 0.5 * p.strut_stiffness_N_per_m * (lk.strut_length - m.strut_free_length_m) ** 2
            + 0.5 * p.tyre_stiffness_N_per_m * comp**2
            + p.sprung_mass_kg * g * x[0]
            + p.unsprung_mass_kg * g * z_u
        )

    x0 = [-0.008, 0.02, 0.0, 0.5]  # wheel near its rest height: the tyre stays in contact
    sol = solve_ivp(
        lambda t, x: [float(v) for v in m.derivatives(x, [0.0, 0.0, 0.0])],
        (0.0, 0.4),
        x0,
        rtol=1e-10,
        atol=1e-12,
        method="DOP853",
    )
    e = [energy(sol.y[:, i]) for i in range(sol.y.shape[1])]
    assert np.ptp(e) < 1e-6 * abs(e[0] - energy(m.equilibrium_state())) + 1e-9
    assert np.ptp(sol.y[1]) > 0.03  # a large motion, so the velocity-product terms matter


def test_numpy_and_symbolic_evaluations_agree(model, drake_rig):
    rng = np.random.default_rng(1)
    sig = make_rig_signals_system(P)
    for _ in range(5):
        x = [
            rng.uniform(-0.02, 0.02),
            P.wishbone_angle_eq_rad + rng.uniform(-0.1, 0.1),
            rng.normal(),
            rng.normal() * 3,
        ]
        road = [rng.uniform(-0.02, 0.02), rng.normal()]
        t_s = rng.normal() * 50
        ev = model.evaluate(x, road + [t_s])
        np.testing.assert_allclose(
            rig_derivatives_drake(drake_rig, model, x, road, t_s),
            [float(v) for v in ev["derivatives"]],
            rtol=1e-9,
            atol=1e-9,
        )
        ctx = sig.CreateDefaultContext()
        sig.get_input_port().FixValue(
            ctx, list(x) + road + [t_s] + [float(v) for v in model.kinematics_outputs(x[1])]
        )
        np.testing.assert_allclose(
            sig.get_output_port().Eval(ctx),
            [float(ev[n]) for n in RIG_SIGNALS_OUTPUTS],
            rtol=1e-9,
            atol=1e-9,
        )
    assert len(RIG_INPUT_NAMES) == drake_rig.get_input_port().size()


def test_rail_and_plate_friction_oppose_motion(model):
    p = P.with_overrides({"rail_friction_N": 50.0, "plate_friction_coefficient": 0.1})
    m = RigModel(p)
    x = [0.0, P.wishbone_angle_eq_rad + 0.02, 0.5, 1.0]  # moving up, wheel moving inwards (scrub)
    lk = m.kinematics(x[1])
    road = [lk.wheel_z - m.wheel_z0_m, 0.0, 0.0]  # road under the wheel: static tyre load
    ev, ev0 = m.evaluate(x, road), model.evaluate(x, road)
    assert float(ev["tyre_force_N"]) > 0
    yd = lk.scrub_rate * x[3]
    assert float(ev["tyre_lateral_force_N"]) == pytest.approx(
        -0.1 * float(ev["tyre_force_N"]) * np.tanh(yd / p.plate_friction_speed_m_s)
    )
    assert float(ev["tyre_lateral_force_N"]) * yd < 0
    assert float(ev["derivatives"][2]) < float(
        ev0["derivatives"][2]
    )  # rail friction brakes the rise


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {
            "rail_friction_N": 20.0,
            "plate_friction_coefficient": 0.3,
            "strut_damping_asymmetry": 0.2,
            "strut_progressive_stiffness_N_per_m3": 1e7,
            "suspension_friction_N": 15.0,
        },
    ],
)
def test_coefficient_form_equals_the_mass_matrix_solve(overrides):
    """The plant's accelerations (theta-only coefficients fitted as polynomials,
    RigModel.coefficients) equal the mass-matrix solve with the same kinematics, also with every
    friction and strut effect on."""
    m = RigModel(P.with_overrides(overrides) if overrides else P)
    lo, hi = KINEMATICS_RANGE_RAD
    th = m.theta0_rad + np.linspace(lo, hi, 401)
    exact, fit = m.exact_coefficients(th), m.coefficients(th)
    for name in m.coefficient_names:
        assert np.max(np.abs(fit[name] - exact[name])) <= 5e-10 * np.max(np.abs(exact[name])), name
    rng = np.random.default_rng(3)
    for _ in range(100):
        x = [
            rng.normal(0, 0.01),
            m.theta0_rad + rng.uniform(lo, hi),
            rng.normal(0, 0.3),
            rng.normal(0, 2.0),
        ]
        u = [rng.normal(0, 0.02), rng.normal(0, 0.3), rng.normal(0, 20.0)]
        ref = m.evaluate(x, u)["derivatives"]
        got = m.evaluate(x, u, coef=m.coefficients(x[1]))["derivatives"]
        assert got == pytest.approx(ref, rel=1e-9, abs=1e-9)
