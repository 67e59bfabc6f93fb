"""The drive node's compiled plant engine (drake_systems.compiled_stepper) against Drake.

Without a Simulator: the compiled bus equals the Diagram's "plant_signals" output at random
states, roads and commands; the compiled road equals the Drake TrajectorySource. With one:
stepping under the same commands follows a tight-accuracy Drake RigStepper more closely than
the Simulator's default does; a non-finite command is a clear error, not a silent NaN plant.
"""

import numpy as np
import pytest

pytest.importorskip("pydrake")
pytest.importorskip("numba")

from analysis.errors import PalsError  # noqa: E402
from analysis.parameters import Parameters  # noqa: E402
from analysis.roads import parse_road  # noqa: E402
from drake_systems.compiled_stepper import (  # noqa: E402
    ROAD_DT_S,
    CompiledRigStepper,
    compiled_stepper_module,
    stepper_engine,
)
from drake_systems.dynamics import plant_model  # noqa: E402
from drake_systems.stepper import RigStepper  # noqa: E402

P = Parameters()
SIGNALS = (
    "sprung_acceleration_m_s2",
    "suspension_deflection_m",
    "iq_A",
    "hss_speed_rad_s",
    "lss_angle_rad",
    "electromagnetic_torque_Nm",
    "rocker_torque_Nm",
)


@pytest.fixture(scope="module")
def drake_stepper():
    return RigStepper(P, parse_road("harmonic"), duration_s=3.0)


def test_bus_equals_the_drake_bus_at_random_states(drake_stepper):
    module, layout = compiled_stepper_module(P)
    d = drake_stepper.diagram
    plant = drake_stepper._systems["plant"]
    road_sys = d.GetSubsystemByName("road")
    rng = np.random.default_rng(3)
    x_eq = plant_model(P).equilibrium_state()
    scale = np.array([0.01, 0.03, 0.3, 1.0, 0.01] + [1.0] * (len(x_eq) - 5))
    for _ in range(25):
        ctx = d.CreateDefaultContext()
        t = float(rng.uniform(0.0, 2.9))
        ctx.SetTime(t)
        x = x_eq + scale * rng.standard_normal(len(x_eq))
        d.GetMutableSubsystemContext(plant, ctx).SetContinuousState(x)
        command = np.array(
            [float(rng.choice([8, 10])), 2.0 * rng.standard_normal(), 0.05 * rng.standard_normal()]
        )
        d.get_input_port(0).FixValue(ctx, command)
        expected = np.asarray(d.get_output_port(0).Eval(ctx))
        road = np.asarray(road_sys.get_output_port(0).Eval(d.GetSubsystemContext(road_sys, ctx)))
        out = np.zeros(layout["n_bus"])
        module.bus(x, road, command, np.zeros(layout["n_output"]), out)
        np.testing.assert_allclose(out, expected, rtol=1e-9, atol=1e-9 * np.max(np.abs(expected)))


def test_road_equals_drakes_trajectory_source(drake_stepper):
    compiled = CompiledRigStepper(P, parse_road("harmonic"), duration_s=3.0)
    d = drake_stepper.diagram
    road_sys = d.GetSubsystemByName("road")
    ctx = d.CreateDefaultContext()
    r = np.zeros(2)
    # inside the knots, on knots, and beyond the last knot (held)
    for t in [0.0, 0.0004, 0.2503, 1.0, 1.23456, 2.9999, 3.05, 3.2, 10.0]:
        ctx.SetTime(t)
        expected = np.asarray(
            road_sys.get_output_port(0).Eval(d.GetSubsystemContext(road_sys, ctx))
        )
        compiled._road_eval(t, ROAD_DT_S, compiled._road_z, compiled._road_zd, r)
        np.testing.assert_allclose(r, expected, rtol=1e-9, atol=1e-12)


def _commands(n):
    """Torque steps and a position-mode ramp: the contact branches of the key and the drive's
    clamps are crossed (what the CAN drive node applies, one per 5 ms period)."""
    out = []
    for i in range(n):
        if i < n // 2:
            out.append(
                (10.0, 1.5 * np.sin(2 * np.pi * i / 40.0) + (0.8 if (i // 15) % 2 else -0.8), 0.0)
            )
        else:
            out.append((8.0, 0.0, 0.04 * np.sin(2 * np.pi * (i - n // 2) / 60.0)))
    return out


def test_steps_follow_a_tight_drake_reference():
    spec = parse_road("harmonic")
    compiled = CompiledRigStepper(P, spec, duration_s=2.0)
    default = RigStepper(P, spec, duration_s=2.0)
    reference = RigStepper(P, spec, duration_s=2.0, accuracy=1e-5)
    rows = {"compiled": [], "default": [], "reference": []}
    for cmd in _commands(200):
        rows["compiled"].append(compiled.step(0.005, *cmd))
        rows["default"].append(default.step(0.005, *cmd))
        rows["reference"].append(reference.step(0.005, *cmd))
    assert compiled.time_s == pytest.approx(1.0)
    steps, rejected, evals = compiled.stats
    assert steps > 200 and evals >= 6 * steps
    for name in SIGNALS:
        ref = np.array([r[name] for r in rows["reference"]])
        rms = np.sqrt(np.mean(ref**2))
        assert rms > 0
        err_c = np.sqrt(np.mean((np.array([r[name] for r in rows["compiled"]]) - ref) ** 2))
        err_d = np.sqrt(np.mean((np.array([r[name] for r in rows["default"]]) - ref) ** 2))
        assert err_c < 1e-4 * rms, name
        assert err_c < err_d, name  # tighter than the Simulator's default RK3 at 1e-3


def test_reset_and_signals_at_rest():
    compiled = CompiledRigStepper(P, None)
    s0 = compiled.signals()
    assert abs(s0["suspension_deflection_m"]) < 1e-9 and s0["iq_A"] == 0.0
    for _ in range(20):
        s = compiled.step(0.005, 10, 1.0, 0.0)  # 1 N*m at the motor: i_q -> 1/K_e
    assert s["iq_A"] == pytest.approx(1.0 / P.torque_constant_Nm_per_A, rel=0.05)
    compiled.reset()
    assert compiled.time_s == 0.0 and compiled.signals() == s0


def test_a_new_stepper_is_compiled_and_at_rest():
    """The constructor compiles (or loads) advance and bus with one step it then undoes: a run's
    first SYNC does not wait for numba, and that step leaves no trace."""
    compiled = CompiledRigStepper(P, None)
    assert compiled.time_s == 0.0 and not compiled.stats.any()
    assert np.array_equal(compiled.state, plant_model(P).equilibrium_state())
    module, _, _ = stepper_engine(P)
    assert module.advance.signatures and module.bus.signatures
    first = [compiled.step(0.005, 10, 1.0, 0.0) for _ in range(5)]
    compiled.reset()
    compiled.stats[:] = 0.0
    assert [compiled.step(0.005, 10, 1.0, 0.0) for _ in range(5)] == first


def test_non_finite_command_is_a_clear_error():
    compiled = CompiledRigStepper(P, None)
    with pytest.raises(PalsError, match="integration failed"):
        compiled.step(0.005, 10, float("nan"), 0.0)
    with pytest.raises(ValueError):
        compiled.step(0.0, 10, 0.0, 0.0)


def test_csp_ramp_equals_fine_held_substeps():
    """step_ramp: the target LSS angle ramps linearly over the step (CSP interpolation); held
    sub-steps at the sub-interval midpoints converge to it, and a flat ramp is a held step."""
    a = CompiledRigStepper(P, None)
    b = CompiledRigStepper(P, None)
    c = CompiledRigStepper(P, None)
    prev = 0.0
    for i in range(40):
        target = 0.05 * np.sin(2 * np.pi * i / 20.0)
        ya = a.step_ramp(0.005, 8.0, 0.0, prev, target)
        for j in range(50):
            yb = b.step(0.0001, 8.0, 0.0, prev + (target - prev) * (j + 0.5) / 50)
        yc = c.step_ramp(0.005, 8.0, 0.0, target, target)
        prev = target
    np.testing.assert_allclose(a.state, b.state, rtol=1e-3, atol=1e-6)
    assert abs(ya["lss_angle_rad"] - yb["lss_angle_rad"]) < 1e-4 * 0.05
    assert abs(yc["lss_angle_rad"] - ya["lss_angle_rad"]) > 1e-3  # held targets lead the ramp
    d, e = CompiledRigStepper(P, None), CompiledRigStepper(P, None)
    for _ in range(3):
        assert d.step(0.005, 8.0, 0.0, 0.02) == e.step_ramp(0.005, 8.0, 0.0, 0.02, 0.02)
