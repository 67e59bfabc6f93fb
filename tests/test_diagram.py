"""The wired Diagram: loggers carry exactly the schema topics; short Simulator runs."""

import numpy as np
import pytest

from analysis.parameters import Parameters
from analysis.schema import CAN_MEASURED, TOPICS_BY_NAME
from drake_systems.diagram import SCHEMES, SIMULATED_TOPICS, build_diagram, simulate
from drake_systems.stepper import RigStepper

P = Parameters()


def flat_road(builder):
    from pydrake.systems.primitives import ConstantVectorSource

    return builder.AddNamedSystem("road", ConstantVectorSource([0.0, 0.0])).get_output_port()


def bump_then_flat(builder):
    """One 2 Hz cosine bump of 2 cm (0.5 s), then flat road."""
    from pydrake.systems.primitives import TrajectorySource
    from pydrake.trajectories import PiecewisePolynomial

    t = np.linspace(0.0, 0.5, 501)
    z = 0.01 * (1.0 - np.cos(2 * np.pi * 2.0 * t))
    zd = 0.01 * 2 * np.pi * 2.0 * np.sin(2 * np.pi * 2.0 * t)
    traj = PiecewisePolynomial.CubicHermite(t, z.reshape(1, -1), zd.reshape(1, -1))
    return builder.AddNamedSystem(
        "road", TrajectorySource(traj, output_derivative_order=1)
    ).get_output_port()


def test_loggers_carry_exactly_the_schema_topics():
    built = build_diagram(P, None, duration_s=0.01, road_port_factory=flat_road)
    assert set(built.loggers) == set(SIMULATED_TOPICS)
    for name, log in built.loggers.items():
        assert log.size == len(TOPICS_BY_NAME[name].signals)
        assert [built.bus_names[i] for i in log.rows] == list(TOPICS_BY_NAME[name].signal_names)
    for name in ("plant", "kinematics", "road", "scheme"):
        assert name in built.systems
    assert set(CAN_MEASURED) <= set(built.bus_names)


def test_no_road_stays_at_static_equilibrium():
    built = build_diagram(P, None, duration_s=0.3, road_port_factory=flat_road)
    out = simulate(built, 0.3)
    for name, (t, v) in out.items():
        assert v.shape == (t.size, len(TOPICS_BY_NAME[name].signals))
    body, susp = out["/rig/body"][1], out["/rig/suspension"][1]
    assert np.max(np.abs(body[:, 2])) < 1e-4  # sprung acceleration, m/s^2
    assert np.max(np.abs(susp[:, 0])) < 1e-7  # deflection, m
    wheel = out["/rig/wheel"][1]
    assert wheel[:, 4] == pytest.approx(
        (P.sprung_mass_kg + P.unsprung_mass_kg) * P.gravity_m_s2, rel=1e-6
    )


def test_passive_run_over_a_bump_settles_back_to_equilibrium():
    built = build_diagram(P, None, duration_s=3.0, road_port_factory=bump_then_flat)
    out = simulate(built, 3.0)
    t, susp = out["/rig/suspension"]
    defl = susp[:, 0]
    peak = np.max(np.abs(defl[t < 1.0]))
    assert peak > 2e-3  # the bump moved the suspension
    assert np.max(np.abs(defl[t > 2.5])) < 0.05 * peak  # and it settled (passive damping)
    shaft = out["/actuator/shaft"][1]
    assert np.all(np.abs(shaft[:, 4]) <= P.backlash_half_gap_rad + 1e-12)
    drive = out["/actuator/drive"][1]
    assert np.all(drive[:, 6] == 10.0) and np.all(
        drive[:, 7] == 0.0
    )  # passive: torque mode, zero target


def test_scheme_commands_take_effect_one_sync_later():
    """CiA 301: a command computed from the samples of SYNC k-1 takes effect at SYNC k."""
    period = 1.0 / P.control_rate_hz

    def constant_scheme(builder, handles, params):
        from pydrake.systems.primitives import ConstantVectorSource, ZeroOrderHold

        zoh = builder.AddNamedSystem(
            "scheme", ZeroOrderHold(period, 3)
        )  # a controller's held output
        src = builder.AddSystem(ConstantVectorSource([10.0, 0.5, 0.0]))
        builder.Connect(src.get_output_port(), zoh.get_input_port())
        handles.connect_drive_command(zoh.get_output_port(), latency_periods=1)
        handles.signal_port(CAN_MEASURED)  # measured signals are available to controllers

    built = build_diagram(
        P, None, duration_s=0.03, road_port_factory=flat_road, scheme_factory=constant_scheme
    )
    t, drive = simulate(built, 0.03)["/actuator/drive"]
    target = drive[:, 7]
    assert np.all(target[t < period - 1e-9] == 0.0)
    assert np.all(target[t > period + 1e-9] == 0.5)


def test_harmonic_road_from_road_module_runs():
    from analysis.roads import parse_road

    built = build_diagram(P, parse_road("harmonic"), duration_s=0.2)
    t, road = simulate(built, 0.2)["/rig/road"]
    assert t[-1] == pytest.approx(0.2)
    assert np.max(np.abs(road[:, 0])) > 0.0
    assert "passive" in SCHEMES


def test_stepper_steps_and_resets():
    stepper = RigStepper(P, None, road_port_factory=flat_road)
    s0 = stepper.step(0.005, 10, 0.0, 0.0)
    assert stepper.time_s == pytest.approx(0.005)
    assert abs(s0["suspension_deflection_m"]) < 1e-9
    for _ in range(10):
        s = stepper.step(0.005, 10, 1.0, 0.0)  # 1 N*m at the motor: i_q -> 1/K_e
    assert s["iq_A"] == pytest.approx(1.0 / P.torque_constant_Nm_per_A, rel=0.05)
    assert s["rocker_torque_Nm"] != 0.0  # the torque reaches the rocker through the shaft
    stepper.reset()
    assert stepper.time_s == 0.0
    assert stepper.signals()["iq_A"] == 0.0


def test_numpy_plant_rhs_matches_the_diagram_derivatives():
    """The scipy reference integrates the same equations: rhs_numpy == Diagram derivatives."""
    from pydrake.systems.primitives import ConstantVectorSource

    from drake_systems.dynamics import PLANT_STATE_NAMES, plant_model, rhs_numpy

    road = [0.004, -0.03]

    def const_road(builder):
        return builder.AddNamedSystem("road", ConstantVectorSource(road)).get_output_port()

    built = build_diagram(P, None, duration_s=0.01, road_port_factory=const_road)
    d = built.diagram
    ctx = d.CreateDefaultContext()
    rng = np.random.default_rng(11)
    x = plant_model(P).equilibrium_state() + rng.normal(0, 1e-3, len(PLANT_STATE_NAMES))
    x[4] = P.backlash_half_gap_rad  # key on its flank: torque flows
    plant = built.systems["plant"]
    d.GetMutableSubsystemContext(plant, ctx).SetContinuousState(x)
    got = plant.EvalTimeDerivatives(d.GetSubsystemContext(plant, ctx)).CopyToVector()
    np.testing.assert_allclose(
        got, rhs_numpy(0.0, x, road + [10.0, 0.0, 0.0], P), rtol=1e-9, atol=1e-9
    )


def test_leaving_the_kinematics_fit_range_is_reported(caplog):
    import logging

    from drake_systems import diagram as D

    built = build_diagram(P, None, duration_s=0.01, road_port_factory=flat_road)
    n = len(TOPICS_BY_NAME["/rig/suspension"].signals)
    inside = np.zeros((3, n))
    with caplog.at_level(logging.WARNING, logger="drake_systems.diagram"):
        D.check_kinematics_range(built.params, {"/rig/suspension": (np.arange(3.0), inside)})
        assert not caplog.records
        outside = inside.copy()
        outside[
            1, TOPICS_BY_NAME["/rig/suspension"].signal_names.index("lower_wishbone_angle_rad")
        ] = 0.4
        D.check_kinematics_range(built.params, {"/rig/suspension": (np.arange(3.0), outside)})
    assert "outside the kinematics fit" in caplog.text


def test_logged_topics_equal_the_cpp_bus_and_passive_has_no_bus_systems():
    """The loggers compute the bus signals from the raw states in numpy (TopicLog); they equal the
    C++-evaluated bus at every sample, for a run through backlash contact and a torque command."""
    from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink

    from analysis.schema import MODE_TORQUE
    from drake_systems.diagram import bus_names

    passive = build_diagram(P, None, duration_s=0.01, road_port_factory=flat_road)
    assert not {"plant_signals", "plant_state"} & set(passive.systems)
    sinks = {}

    def torque_and_bus(builder, handles, params):
        src = builder.AddNamedSystem("scheme", ConstantVectorSource([MODE_TORQUE, 0.3, 0.0]))
        handles.connect_drive_command(src.get_output_port(), latency_periods=0)
        sink = builder.AddNamedSystem("cpp bus", VectorLogSink(len(handles.bus_names), 1e-3))
        builder.Connect(handles.signal_port(handles.bus_names), sink.get_input_port())
        sinks["bus"] = sink

    built = build_diagram(
        P, None, duration_s=0.6, road_port_factory=bump_then_flat, scheme_factory=torque_and_bus
    )
    assert built.bus_names == bus_names()
    from drake_systems.diagram import make_simulator

    sim = make_simulator(built)
    sim.AdvanceTo(0.6)
    ctx = sim.get_context()
    cpp = np.array(sinks["bus"].FindLog(ctx).data())
    contact = cpp[built.bus_names.index("backlash_contact")]
    assert np.any(contact != 0.0) and np.any(contact == 0.0)  # through the gap and in contact
    for name, view in built.loggers.items():
        log = view.FindLog(ctx)
        np.testing.assert_array_equal(log.sample_times(), sinks["bus"].FindLog(ctx).sample_times())
        np.testing.assert_allclose(log.data(), cpp[view.rows], rtol=1e-9, atol=1e-9, err_msg=name)
