"""The replay kernel generated from the Diagram's Expressions: the Diagram's equations at any
parameter set, effect combination and linkage curvature, on one compiled module, and RK4 in its
loop."""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from analysis.parameters import Parameters
from drake_systems import replay as R
from drake_systems import replay_codegen as G
from drake_systems.dynamics import PLANT_STATE_NAMES, plant_model
from drake_systems.rig import RigModel

sys.path.insert(0, str(Path(__file__).parent))
import no_pydrake  # noqa: E402
from repo_files import REPO  # noqa: E402
from rk4_reference import numpy_replay_derivatives, rk4_replay  # noqa: E402

pytest.importorskip("pydrake")

#: effect coefficients and their ranges (each on or at 0 in a random parameter set)
EFFECTS = {
    "rail_friction_N": (0.0, 400.0),
    "suspension_friction_N": (0.0, 300.0),
    "strut_damping_asymmetry": (-0.6, 0.6),
    "strut_progressive_stiffness_N_per_m3": (0.0, 5e9),
    "plate_friction_coefficient": (0.0, 0.5),
    "hss_friction_Nm": (0.0, 0.5),
    "hss_viscous_Nms_per_rad": (0.0, 0.01),
    "gearbox_coulomb_friction_Nm": (0.0, 5.0),
}
#: declared values moved by up to this fraction (refinement and candidates)
MOVED = {
    "sprung_mass_kg": 0.1,
    "unsprung_mass_kg": 0.1,
    "strut_stiffness_N_per_m": 0.15,
    "strut_damping_Ns_per_m": 0.15,
    "tyre_stiffness_N_per_m": 0.1,
    "torque_constant_Nm_per_A": 0.1,
    "gearbox_efficiency": 0.1,
    "power_flow_smoothing_W": 0.8,
    "lss_stiffness_Nm_per_rad": 0.5,
    "hss_friction_speed_rad_s": 0.5,
}


@pytest.fixture(scope="module")
def kernel():
    return G.GeneratedKernel(Parameters())  # generated, or loaded from the cache directory


def _random_parameters(rng, base: Parameters) -> Parameters:
    over = {
        n: float(rng.uniform(lo, hi)) if rng.random() < 0.5 else 0.0
        for n, (lo, hi) in EFFECTS.items()
    }
    over.update({n: getattr(base, n) * float(1 + r * rng.uniform(-1, 1)) for n, r in MOVED.items()})
    over["backlash_half_gap_rad"] = float(rng.uniform(0.001, 0.03))
    # the linkage's curvature: the declared four-bar or anywhere in the refinement's band
    over["linkage_curvature"] = 1.0 if rng.random() < 0.3 else float(rng.uniform(-0.5, 2.5))
    return base.with_overrides(over)


def _random_point(rng, p: Parameters, i: int):
    x = np.array([0.01, 0.03, 0.2, 0.6, 0.0, 0.02, 0.5]) * rng.normal(size=7)
    x[1] += p.wishbone_angle_eq_rad
    alpha = p.backlash_half_gap_rad
    x[4] = (-alpha, 0.3 * alpha, alpha, 1.2 * alpha)[i % 4]  # in contact, in the gap, beyond
    return x, 0.01 * rng.normal(), 0.1 * rng.normal(), 2.0 * rng.normal()


def _diagram_derivatives(p: Parameters, x, z_r, zd_r, iq):
    """``PlantModel.evaluate`` (numpy): the Diagram's plant rows (the rig's coefficient form,
    shaft_evaluate, drive_evaluate) with i_q set, in the replay's state order."""
    xf = np.zeros(len(PLANT_STATE_NAMES))
    for j, (name, _) in enumerate(G.REPLAY_STATES):
        xf[PLANT_STATE_NAMES.index(name)] = x[j]
    xf[PLANT_STATE_NAMES.index("iq")] = iq
    d = plant_model(p).evaluate(xf, [z_r, zd_r, 10.0, 0.0, 0.0])["derivatives"]
    return np.array([float(d[PLANT_STATE_NAMES.index(n)]) for n, _ in G.REPLAY_STATES])


def _generated(kernel, p, x, z_r, zd_r, iq):
    q, C = kernel.vectors(p)
    dx = np.empty(7)
    kernel.rhs(np.asarray(x, float), z_r, zd_r, iq, q, C, dx)
    return dx


def test_generated_derivatives_are_the_diagram_equations(kernel):
    """At random states (in contact either side, in the gap, past a stop) and random parameter
    sets, each effect on or exactly 0, the linkage's curvature 1 or in -0.5..2.5, one module's
    dx/dt equals the Diagram's numpy plant to rounding, and the exact kinematics (rig.py
    without the fitted coefficients) to the fits' accuracy."""
    rng = np.random.default_rng(11)
    for _ in range(12):
        p = _random_parameters(rng, Parameters())
        for i in range(8):
            x, z_r, zd_r, iq = _random_point(rng, p, i)
            got = _generated(kernel, p, x, z_r, zd_r, iq)
            want = _diagram_derivatives(p, x, z_r, zd_r, iq)
            scale = np.abs(want).max()
            np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-12 * scale)
            exact = numpy_replay_derivatives(p, x, z_r, zd_r, iq)
            np.testing.assert_allclose(got, exact, rtol=1e-7, atol=1e-9 * scale)


def test_one_module_for_every_effect_combination():
    """The generated source is the same text whichever effects are on (no value compiled in),
    and a zero field outside the run-time ones is structure."""
    on = Parameters().with_overrides({n: hi / 2 for n, (_, hi) in EFFECTS.items()})
    curved = Parameters().with_overrides({"linkage_curvature": 0.0})
    src_off, _ = G.replay_source(Parameters())
    assert G.replay_source(on)[0] == src_off and G.replay_source(curved)[0] == src_off
    assert G.structure_key(on) == G.structure_key(Parameters()) == G.structure_key(curved)
    assert G.structure_key(Parameters().with_overrides({"tyre_damping_Ns_per_m": 0.0})) != (
        G.structure_key(Parameters())
    )


def test_fits_are_the_rig_models(kernel):
    """The run-time fits of the theta-only coefficients are RigModel's (to rounding), and the
    rig numbers the module reads and its kinematics (the linkage's curvature) are RigModel's
    exactly, after masses, the strut and the curvature change."""
    vectors = G.ReplayVectors(Parameters(), G.replay_module(Parameters())[1], lambda q: None)
    strut = {"sprung_mass_kg": 340.0, "strut_stiffness_N_per_m": 3.3e4}
    for over in ({}, strut, {"linkage_curvature": 0.3}, {**strut, "linkage_curvature": -0.4}):
        p = Parameters().with_overrides({**over, "rail_friction_N": 1.0})  # every coefficient
        fast, ref = vectors.rig_for(p), RigModel(p)
        for name, value in vars(ref).items():
            if isinstance(value, float):
                assert getattr(fast, name) == value, name
        assert fast.curvature == ref.curvature
        for a, b in ((fast.rocker_poly, ref.rocker_poly), (fast.strut_poly, ref.strut_poly)):
            assert (a.coef, a.d1, a.d2) == (b.coef, b.d1, b.d2)
        d_ref, y_ref = ref.coefficient_matrix()
        d, y = fast.coefficient_matrix()
        # the polynomials' values over the fitted range (their power-basis coefficients differ
        # by more: the basis change is ill-conditioned)
        xs = np.linspace(-1.0, 1.0, 101)
        powers = np.array([xs**k for k in range(1, d.shape[1] + 1)])
        want, got = d_ref @ powers + y_ref[:, None], d @ powers + y[:, None]
        size = np.abs(want).max(axis=1, keepdims=True)
        assert np.all(np.abs(got - want) <= 1e-12 * size)


def test_the_derivatives_tanh_is_libms_to_rounding_and_odd():
    """The generated derivative's tanh (one exp; the saturated frictions skip it) is within
    2.3e-16 of math.tanh absolute and 4.5e-16 relative where |x| > 0.5, odd bit for bit, 0 at
    0 and exactly +-1 where math.tanh is."""
    module, _ = G.replay_module(Parameters())
    assert "math.tanh" not in G.replay_source(Parameters())[0].split("def deriv")[1]
    xs = np.concatenate([np.linspace(-30.0, 30.0, 60001), np.logspace(-12, 1.5, 2000)])
    got = np.array([module._tanh(float(x)) for x in xs])
    want = np.tanh(xs)
    assert np.abs(got - want).max() <= 2.3e-16
    big = np.abs(xs) > 0.5
    assert (np.abs(got - want)[big] / np.abs(want[big])).max() <= 4.5e-16
    assert all(module._tanh(-float(x)) == -g for x, g in zip(xs, got))
    assert module._tanh(0.0) == 0.0
    for x in (19.9, 20.0, 20.1, 25.0, 1e300):
        assert module._tanh(x) == math.tanh(x) and module._tanh(-x) == math.tanh(-x)


@pytest.mark.parametrize("n_sub", [1, 5])
def test_generated_replay_is_rk4_on_its_derivative(kernel, n_sub):
    """The Replayer (the generated kernel) against RK4 in Python on the generated one-point
    derivative, effects on and the linkage straightened, from a state in contact: the same
    sprung acceleration to 1e-12; the curvature reaches the replay."""
    p = Parameters().with_overrides(
        {
            "rail_friction_N": 40.0,
            "strut_damping_asymmetry": 0.4,
            "backlash_half_gap_rad": 0.02,
            "linkage_curvature": 0.5,
        }
    )
    t = 0.005 * np.arange(60)
    z = 0.0137 * np.sin(2 * np.pi * 2 * t)
    iq = 2.0 * np.sin(2 * np.pi * 3.1 * t)
    x0 = R.equilibrium_state(p) + np.array([0.002, 0.01, 0.05, -0.1, 0.0, 0.03, 0.4])
    x0[4] = p.backlash_half_gap_rad
    rp = R.Replayer(p, R.ReplayInputs(0.005, z, iq, x0), n_sub)
    assert rp.kernel.structure == kernel.structure  # one module for every curvature
    got = rp.run()
    _, slopes = rk4_replay(
        lambda x, a, b, c: _generated(kernel, p, x, a, b, c), 0.005, n_sub, z, iq, x0
    )
    want = slopes[:, 2]
    scale = np.abs(want).max()
    assert np.abs(got[:, 0] - want).max() <= 1e-12 * scale
    four_bar = rp.run(curvature=1.0)
    assert np.abs(four_bar[:, 0] - got[:, 0]).max() > 1e-4 * scale


def test_a_warm_start_needs_no_pydrake(kernel):
    """With the module indexed, a process that cannot import pydrake replays on it (and never
    tries to import it)."""
    code = """
        import numpy as np
        from analysis.parameters import Parameters
        from drake_systems import replay as R
        p = Parameters().with_overrides({"linkage_curvature": 0.2})
        rp = R.Replayer(p, R.ReplayInputs(0.005, np.zeros(50), np.zeros(50)))
        assert np.isfinite(rp.run()).all() and np.isfinite(rp.run(curvature=1.5)).all()
        print("ok")
    """
    proc = no_pydrake.run(code, env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr


def test_without_pydrake_and_nothing_indexed_pals_residual_is_one_line(tmp_path):
    """The only replay kernel is generated: a cold cache without pydrake is one error line and
    exit 2, no traceback."""
    code = """
        from pals_cli.main import cli
        cli(["residual", "tests/files/rig-2hz-sample.log", "--json"])
    """
    env = dict(os.environ, PYTHONPATH=str(REPO), PALS_CACHE_DIR=str(tmp_path))
    proc = no_pydrake.run(code, env=env, check_attempts=False)
    assert proc.returncode == 2, proc.stderr
    assert no_pydrake.attempts(proc.stderr)  # it met the block
    lines = [x for x in proc.stderr.strip().splitlines() if not x.startswith(no_pydrake.ATTEMPTS)]
    (line,) = lines
    assert line.startswith("error: the replay's kernel is generated once") and "pydrake" in line
