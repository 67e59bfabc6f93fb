"""The schemes as Drake systems: the discrete update is the numpy law, commands land one SYNC
late."""

import numpy as np
import pytest

pytest.importorskip("pydrake")

from analysis.parameters import Parameters  # noqa: E402
from drake_systems import hinf_law  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("PALS_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
    yield
    mp.undo()


@pytest.fixture(scope="module")
def controllers():
    from drake_systems import controllers

    return controllers


@pytest.mark.parametrize("scheme", ["torque", "position"])
def test_discrete_update_is_the_numpy_controller(controllers, scheme):
    law = hinf_law.SchemeLaw(scheme, Parameters())
    system = controllers.HinfSchemeSystem(law)
    context = system.CreateDefaultContext()
    reference = hinf_law.SchemeController(scheme, Parameters(), law.design)
    rng = np.random.default_rng(3)
    for _ in range(5):
        y = rng.normal(size=2) * [0.005, 1.0]
        system.measurements_port.FixValue(context, y)
        update = system.EvalUniquePeriodicDiscreteUpdate(context)
        for i in range(update.num_groups()):
            context.SetDiscreteState(i, update.get_vector(i).CopyToVector())
        command, control = reference.step(y)
        assert np.allclose(system.drive_command_port.Eval(context), command)
        assert np.allclose(system.control_port.Eval(context), control)


def test_torque_scheme_commands_the_motor_torque_through_the_gearbox():
    p = Parameters()
    c = hinf_law.SchemeController("torque", p)
    command, control = c.step([0.004, -0.5])
    assert command[0] == 10.0  # cyclic synchronous torque
    assert command[1] == pytest.approx(control[1] / p.gearbox_ratio)  # T_em* = T_RC*/G_gbx
    assert control[0] == control[1] != 0.0


def test_position_scheme_twists_the_shaft_by_the_compensated_equivalent_deformation():
    p = Parameters().with_overrides({"epsilon": 0.5})
    c = hinf_law.SchemeController("position", p)
    law = c.law
    y = [0.008, 0.3]
    u = float((law.controller.C @ c.x + law.controller.D @ np.asarray(y))[0])  # dl_TOR* at x = 0
    command, control = c.step(y)
    assert command[0] == 8.0  # cyclic synchronous position
    beta = law.geometry.beta_lss(0.008)
    expected = law.rocker_angle_rad(0.008) + u / (0.5 * beta)
    assert command[2] == pytest.approx(expected)
    # first-order form of Fig. 12: (dl_s + dl_TOR/eps)/beta, within 1 mrad at 8 mm
    assert command[2] == pytest.approx((0.008 + u / 0.5) / beta, abs=1e-3)
    assert control[1] == pytest.approx(p.lss_stiffness_Nm_per_rad * u / beta)
    # the memoised geometry terms (a quantized deflection seen again) give the same command
    c2 = hinf_law.SchemeController("position", p)
    assert c2.step(y)[0][2] == command[2]
    assert law._geometry_terms(0.008) == (float(beta), law.rocker_angle_rad(0.008))


def test_rocker_angle_follows_the_geometry():
    law = hinf_law.SchemeLaw("position", Parameters())
    assert law.rocker_angle_rad(0.0) == 0.0
    # small deflection: dtheta_RC = (beta1/beta2) dl_s = dl_s / beta
    assert law.rocker_angle_rad(1e-5) == pytest.approx(1e-5 / law.geometry.beta_lss(0.0), rel=1e-3)


def test_schemes_are_registered_and_wired_with_one_sync_of_latency(controllers):
    from analysis.roads import RoadSpec
    from drake_systems import diagram

    assert {"passive", "torque", "position"} <= set(diagram.SCHEMES)
    built = diagram.build_diagram(Parameters(), RoadSpec(), scheme="torque", duration_s=0.1)
    names = {s.get_name() for s in built.diagram.GetSystems()}
    assert {"scheme", "command_latency"} <= names
    assert "/control" in built.loggers


def test_command_takes_effect_one_sync_after_its_samples(controllers):
    """In the Diagram, the drive's target torque during [SYNC k+1, SYNC k+2) is the T_RC*/G_gbx the
    controller computed at SYNC k (CiA 301), and before the first command the drive is passive."""
    from analysis.roads import RoadSpec
    from drake_systems import diagram

    p = Parameters()
    built = diagram.build_diagram(
        p, RoadSpec(kind="bump", start_s=0.0), scheme="torque", duration_s=0.1, log_period_s=1e-3
    )
    out = diagram.simulate(built, 0.1)
    t_c, control = out["/control"]
    t_d, drive = out["/actuator/drive"]
    from analysis.schema import CONTROL, DRIVE

    ref = control[:, CONTROL.signal_names.index("rocker_torque_ref_Nm")]
    target = drive[:, DRIVE.signal_names.index("target_torque_Nm")]
    period = 1.0 / p.control_rate_hz
    assert np.all(target[t_d < period - 1e-9] == 0.0)  # nothing before the first applied command
    checked = 0
    for k in range(2, 18):
        t_k = k * period
        computed = ref[np.argmin(np.abs(t_c - (t_k + 2e-3)))]  # held during [t_k, t_k+1)
        applied = target[np.argmin(np.abs(t_d - (t_k + period + 2e-3)))]  # during [t_k+1, t_k+2)
        assert applied == pytest.approx(computed / p.gearbox_ratio, rel=1e-9, abs=1e-12)
        checked += computed != 0.0
    assert checked > 10  # the bump makes the controller act


def test_position_target_is_interpolated_between_syncs(controllers):
    """CSP mode: during [SYNC k+1, SYNC k+2) the drive's target ramps linearly from the command
    computed at SYNC k-1 to the one computed at SYNC k, reaching it at SYNC k+2."""
    from analysis.roads import RoadSpec
    from analysis.schema import CONTROL, DRIVE
    from drake_systems import diagram

    p = Parameters()
    built = diagram.build_diagram(
        p, RoadSpec(kind="bump", start_s=0.0), scheme="position", duration_s=0.08, log_period_s=1e-3
    )
    out = diagram.simulate(built, 0.08)
    t_c, control = out["/control"]
    t_d, drive = out["/actuator/drive"]
    ref = control[:, CONTROL.signal_names.index("lss_angle_ref_rad")]
    target = drive[:, DRIVE.signal_names.index("target_lss_angle_rad")]
    assert np.all(drive[t_d > 0.011, DRIVE.signal_names.index("mode_of_operation")] == 8.0)
    period = 1.0 / p.control_rate_hz
    cmd = lambda k: ref[np.argmin(np.abs(t_c - (k * period + 2e-3)))]  # noqa: E731 - computed at SYNC k
    for k in range(2, 12):
        c_prev, c_k = cmd(k - 1), cmd(k)
        for frac in (0.2, 0.6):
            t = (k + 1 + frac) * period
            got = target[np.argmin(np.abs(t_d - t))]
            assert got == pytest.approx(c_prev + frac * (c_k - c_prev), rel=1e-6, abs=1e-9)
