"""The replay of ``pals residual``: its compiled equations are the model's, its integration is
converged, it agrees with the Drake Diagram, and the residual diagnostics measure what they say."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from analysis import residual as rd
from analysis.parameters import Parameters
from drake_systems import replay as R
from drake_systems import replay_codegen as G
from drake_systems.rig import RigModel

sys.path.insert(0, str(Path(__file__).parent))
from rk4_reference import numpy_replay_derivatives, rk4_replay  # noqa: E402

EFFECTS_ON = {
    "rail_friction_N": 40.0,
    "suspension_friction_N": 30.0,
    "strut_damping_asymmetry": 0.4,
    "strut_progressive_stiffness_N_per_m3": 2e9,
    "plate_friction_coefficient": 0.3,
    "backlash_half_gap_rad": 0.02,
    "gearbox_efficiency": 0.6,
}


#: the actuator's losses of the Table III calibration (the motor's K_e ratio, a gearbox with
#: its own back-driven efficiency and friction): the Diagram's drive has them, so the replay too
ACTUATOR_LOSSES = {
    "torque_constant_ratio": 0.7,
    "gearbox_efficiency": 0.7,
    "gearbox_generating_efficiency_ratio": 1.2,
    "gearbox_coulomb_friction_Nm": 5.0,
    "gearbox_load_friction_coefficient": 0.05,
}


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        EFFECTS_ON,
        ACTUATOR_LOSSES,
        {"linkage_curvature": 0.5},
        {**EFFECTS_ON, "linkage_curvature": 0.0},
    ],
    ids=["declared", "effects_on", "actuator_losses", "curvature_0.5", "effects_curvature_0"],
)
def test_compiled_derivatives_are_the_model_equations(overrides):
    """At random states (in the gap and in contact at either side) the replay kernel's dx/dt
    equals RigModel.evaluate + shaft_evaluate + drive_evaluate (the mass-matrix solve on the
    curved linkage's polynomials with its preload spring) to the fitted coefficients' accuracy
    (the kernel is the Diagram's coefficient form)."""
    p = Parameters().with_overrides(overrides)
    kernel = G.kernel_for(p)
    q, C = kernel.vectors(p)
    rng = np.random.default_rng(3)
    alpha = p.backlash_half_gap_rad
    for th_b in (-alpha, 0.3 * alpha, alpha):
        for _ in range(4):
            x = np.array([0.01, 0.03, 0.2, 0.6, 0.0, 0.02, 0.5]) * rng.normal(size=7)
            x[4] = th_b
            z_r, zd_r, iq = 0.01 * rng.normal(), 0.1 * rng.normal(), 2.0 * rng.normal()
            dx = np.empty(7)
            kernel.rhs(x, z_r, zd_r, iq, q, C, dx)
            ref = numpy_replay_derivatives(p, x, z_r, zd_r, iq)
            np.testing.assert_allclose(dx, ref, rtol=1e-7, atol=1e-9 * np.abs(ref).max())


def _python_rk4(p: Parameters, dt, n_sub, z, iq, x0):
    """The replay's integration written out in Python (``rk4_replay``) on the kernel's one-point
    derivative ``rhs``, outputs at the sample instants."""
    kernel = G.kernel_for(p)
    q, C = kernel.vectors(p)

    def f(x, zr, zdr, i):
        dx = np.empty(7)
        kernel.rhs(np.asarray(x, float), zr, zdr, i, q, C, dx)
        return dx

    x, dx = rk4_replay(f, dt, n_sub, z, iq, x0)
    z_w0 = RigModel(p).wheel_z0_m
    return np.column_stack(
        [
            dx[:, 2],
            p.wishbone_length_m * np.sin(x[:, 1]) - z_w0,
            p.gearbox_ratio * x[:, 6],
            x[:, 5],
        ]
    )


@pytest.mark.parametrize("n_sub", [1, 5])
def test_replay_kernel_is_rk4_on_the_derivative_kernel(n_sub):
    """The replay kernel (state in scalars, parameters in a tuple) against RK4 in Python on the
    one-point kernel ``rhs``, every effect on, from a state off equilibrium in contact with the
    key: the same outputs to 1e-12."""
    p = Parameters().with_overrides(EFFECTS_ON)
    t = 0.005 * np.arange(60)
    z = 0.0137 * np.sin(2 * np.pi * 2 * t)
    iq = 2.0 * np.sin(2 * np.pi * 3.1 * t)
    x0 = R.equilibrium_state(p) + np.array([0.002, 0.01, 0.05, -0.1, 0.0, 0.03, 0.4])
    x0[4] = p.backlash_half_gap_rad
    got = R.Replayer(p, R.ReplayInputs(0.005, z, iq, x0), n_sub).run()
    want = _python_rk4(p, 0.005, n_sub, z, iq, x0)
    scale = np.abs(want).max(axis=0)  # per output
    assert np.all(np.abs(got - want) <= 1e-12 * scale), np.abs(got - want).max(axis=0) / scale


def test_parameter_tuple_holds_the_whole_vector():
    """The generated replay loop's parameter tuple has every entry of the run-time vector, in
    order (the source's ``q = (qa[0], ...)``)."""
    import re

    kernel = G.kernel_for(Parameters())
    q, _ = kernel.vectors(Parameters())
    src = Path(sys.modules[kernel.core.__module__].__file__).read_text()
    (body,) = re.findall(r"def replay_core\(.*?\n    q = \((.*?),\)\n", src, re.S)
    assert [int(i) for i in re.findall(r"qa\[(\d+)\]", body)] == list(range(q.size))


def test_effect_parameters_at_default_leave_the_model_unchanged():
    """The candidate-effect parameters are 0 by default: the declared rig equations hold."""
    p = Parameters()
    assert (
        p.suspension_friction_N
        == p.strut_damping_asymmetry
        == p.strut_progressive_stiffness_N_per_m3
        == 0.0
    )
    m = RigModel(p)
    x, u = [0.001, 0.02, 0.1, 0.4], [0.002, 0.05, 3.0]
    on = RigModel(p.with_overrides({"suspension_friction_N": 50.0})).evaluate(x, u)["derivatives"]
    assert m.evaluate(x, u)["derivatives"] != on  # the parameter reaches the equations


def test_equilibrium_is_at_rest_with_every_effect_on():
    """Friction, asymmetric damping and the progressive term vanish at the static equilibrium,
    and the linkage's curvature leaves it."""
    n = 400
    for c in (1.0, 0.0):
        p = Parameters().with_overrides({**EFFECTS_ON, "linkage_curvature": c})
        rp = R.Replayer(p, R.ReplayInputs(0.005, np.zeros(n), np.zeros(n)))
        out = rp.run()
        # (the strut free length comes from finite-difference betas: equilibrium to ~1e-10 m/s^2)
        assert np.max(np.abs(out[:, 0])) < 1e-8 and np.max(np.abs(out[:, 1])) < 1e-10, c


def test_rk4_at_five_substeps_is_converged():
    """1 kHz RK4 (5 substeps of a 200 Hz log) against 40 substeps, backlash and frictions on:
    normalised difference < 1 % in every output."""
    p = Parameters().with_overrides(EFFECTS_ON)
    t = 0.005 * np.arange(600)
    z = 0.0137 * np.sin(2 * np.pi * 2 * t)
    iq = 2.0 * np.sin(2 * np.pi * 3.1 * t)
    coarse = R.Replayer(p, R.ReplayInputs(0.005, z, iq), 5).run()
    fine = R.Replayer(p, R.ReplayInputs(0.005, z, iq), 40).run()
    for k, name in enumerate(R.OUTPUT_NAMES):
        assert rd.normalised_rms(fine[100:, k], coarse[100:, k]) < 0.01, name


def test_torque_commands_become_current_through_the_drive_path():
    """A torque step: zero for one SYNC (RPDO latency), then two lags (500 Hz filter, Kp/L loop)
    that settle at T*/K_e; an over-range command is clamped at the peak current."""
    p = Parameters()
    dt = 0.005
    cmd = np.full(40, 1.02)  # N*m at the motor shaft -> 2 A
    iq = R.current_from_torque_commands(cmd, dt, p)
    assert iq[0] == 0.0 and iq[1] == 0.0  # latency: the first command acts from SYNC 1
    a1, a2 = 2 * math.pi * p.iq_filter_hz, p.current_kp_V_per_A / p.q_inductance_H
    step = 1 - (a2 * math.exp(-a1 * dt) - a1 * math.exp(-a2 * dt)) / (
        a2 - a1
    )  # hand-derived 2nd-order step
    assert iq[2] == pytest.approx(2.0 * step, rel=1e-9)
    assert iq[-1] == pytest.approx(2.0, rel=1e-9)
    assert R.current_from_torque_commands(np.full(40, 100.0), dt, p)[-1] == pytest.approx(
        p.current_limit_peak_A
    )


@pytest.mark.slow
def test_replay_agrees_with_the_drake_diagram():
    """The Drake Diagram (full drive, Drake's integrator) with rail and suspension friction and a
    progressive spring: replaying its road and current through the kernel gives the same
    sprung acceleration, deflection, motor speed and LSS angle within 3 %."""
    from analysis.roads import RoadSpec
    from drake_systems.simulate import SimulationConfig, run_simulation

    over = {
        "rail_friction_N": 60.0,
        "suspension_friction_N": 40.0,
        "strut_progressive_stiffness_N_per_m3": 3e9,
        "strut_damping_asymmetry": 0.3,
    }
    cfg = SimulationConfig(
        scheme="passive",
        road=RoadSpec(kind="harmonic"),
        duration_s=2.5,
        overrides=tuple(sorted(over.items())),
        log_period_s=0.005,
    )
    res = run_simulation(cfg)
    t, z = res.signal("road_position_m")
    _, iq = res.signal("iq_A")
    p = cfg.parameters()
    out = R.Replayer(p, R.ReplayInputs(float(t[1] - t[0]), z, iq)).run()
    for k, name in enumerate(R.OUTPUT_NAMES):
        _, y = res.signal(name)
        err = rd.normalised_rms(y[100:], out[100:, k])
        assert err < 0.03, (name, err)


# --- diagnostics --------------------------------------------------------------------------
def test_normalised_rms_of_a_scaled_signal():
    t = np.linspace(0, 10, 2001)
    y = np.sin(2 * np.pi * t)
    assert rd.normalised_rms(y, 0.9 * y) == pytest.approx(0.1, rel=1e-3)
    assert rd.normalised_rms(y, y) == 0.0


def test_whiteness_bounds_hold_for_white_noise_and_not_for_a_sine():
    rng = np.random.default_rng(0)
    t = 0.005 * np.arange(4000)
    white = rd.diagnose(t, {"y": rng.normal(size=t.size)}, {"y": np.zeros(t.size)})["y"]
    assert white.whiteness_fraction_outside < 0.05  # ~1 % expected at 99 % bounds
    coloured = rd.diagnose(
        t, {"y": np.sin(2 * np.pi * 2 * t) + 0.1 * rng.normal(size=t.size)}, {"y": np.zeros(t.size)}
    )["y"]
    assert coloured.whiteness_fraction_outside > 0.8
    assert coloured.peak_frequency_hz == pytest.approx(2.0, abs=0.2)


def test_cross_correlation_finds_the_lag_of_an_unmodelled_input():
    """A residual that is an input delayed by 50 ms peaks at +0.05 s, outside the bounds."""
    rng = np.random.default_rng(1)
    t = 0.005 * np.arange(3000)
    u = rng.normal(size=t.size)
    r = np.concatenate([np.zeros(10), u[:-10]]) + 0.1 * rng.normal(size=t.size)
    d = rd.diagnose(t, {"y": r}, {"y": np.zeros(t.size)}, {"u": u})["y"]
    assert d.cross["u"]["lag_s"] == pytest.approx(0.05)
    assert d.cross["u"]["outside_99"]
