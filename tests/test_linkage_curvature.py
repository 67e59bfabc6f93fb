"""The linkage's curvature (``Parameters.linkage_curvature``) in the model the Diagram runs.

1 is the declared four-bar, taken by its own branch (nothing added); 0 makes the strut length and
the rocker angle linear in the deflection, a preload spring keeping the linear stiffness. Held
here: the kinematics against the tangents, the stiffness and the equilibrium kept, the fast
engine against Drake's Simulator at two curvatures, model files old and new, ``pals model``.
"""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
from click.testing import CliRunner

from analysis.parameters import KINEMATICS_RANGE_RAD, Parameters
from drake_systems import engine_params
from drake_systems.rig import RigModel, linkage

pytest.importorskip("numba")


def _four_bar_tangent(p: Parameters, theta):
    """(rocker angle [rad], strut length [m]) of the declared four-bar's tangents in the
    deflection x = L sin(theta) - L sin(theta0), from finite differences of ``linkage``."""
    th0, lw = p.wishbone_angle_eq_rad, p.wishbone_length_m
    h = 1e-6
    lk0, lkp, lkm = (linkage(th0 + d, p) for d in (0.0, h, -h))
    dx = lw * math.cos(th0)
    x = lw * np.sin(theta) - lw * math.sin(th0)
    rocker = lk0.rocker_angle + (lkp.rocker_angle - lkm.rocker_angle) / (2 * h) / dx * x
    strut = lk0.strut_length + (lkp.strut_length - lkm.strut_length) / (2 * h) / dx * x
    return rocker, strut


def test_the_declared_curvature_is_the_four_bar_itself():
    """At 1 the rig model takes the four-bar's branch: no curved linkage, its polynomials fitted
    to ``linkage`` itself; the fast engine's and the replay kernel's structure is the same at
    every curvature (the curvature is in the fitted matrices only)."""
    p = Parameters()
    assert p.linkage_curvature == 1.0
    m = RigModel(p)
    assert m.curvature is None
    assert RigModel(p.with_overrides({"linkage_curvature": 0.5})).curvature is not None
    keys = {engine_params.structure_key(p.with_overrides({"linkage_curvature": c})) for c in (0, 1)}
    assert len(keys) == 1
    th = np.linspace(*KINEMATICS_RANGE_RAD, 9)
    coef = m.exact_coefficients(th)
    lk = m.kinematics(th)
    b = (p.sprung_mass_kg + p.unsprung_mass_kg) / (
        (p.sprung_mass_kg + p.unsprung_mass_kg)
        * (p.unsprung_mass_kg * p.wishbone_length_m**2 + p.rocker_inertia_kgm2 * lk.beta1**2)
        - (p.unsprung_mass_kg * lk.beta2) ** 2
    )
    stretch = lk.strut_length - m.strut_free_length_m
    assert np.array_equal(coef["th_strut_stretch"], b * lk.beta3 * stretch)


@pytest.mark.parametrize("c", [0.0, 0.5, 2.0])
def test_the_kinematics_are_the_tangents_plus_c_times_the_four_bars_rest(c):
    """Over the whole fitted travel the rocker angle and the strut length of the model at
    curvature c are the tangent plus c times (four-bar - tangent), to the fits' accuracy
    (theta_RC 1e-10 rad, l_SD 1e-12 m; the tangent's slope here from finite differences)."""
    p = Parameters().with_overrides({"linkage_curvature": c})
    th = p.wishbone_angle_eq_rad + np.linspace(*KINEMATICS_RANGE_RAD, 81)
    lk = RigModel(p).kinematics(th)
    four = linkage(th, Parameters())
    r_t, s_t = _four_bar_tangent(Parameters(), th)
    assert np.abs(lk.rocker_angle - (r_t + c * (four.rocker_angle - r_t))).max() < 1e-8
    assert np.abs(lk.strut_length - (s_t + c * (four.strut_length - s_t))).max() < 1e-9
    if c == 0.0:  # straight: the rocker turns 10-20 mrad less at the ends of the travel
        assert np.abs(four.rocker_angle - r_t).max() > 1e-2


def _theta_force(m: RigModel, theta: float) -> float:
    """The rig's generalized theta force [N*m/rad] at rest, wheel off the road, no shaft torque:
    the mass matrix times the model's accelerations (``RigModel.evaluate``)."""
    p = m.p
    ev = m.evaluate([0.0, theta, 0.0, 0.0], [-1.0, 0.0, 0.0])
    zdd, thdd = float(ev["derivatives"][2]), float(ev["derivatives"][3])
    lk = m.kinematics(theta)
    m12 = p.unsprung_mass_kg * lk.beta2
    m22 = p.unsprung_mass_kg * p.wishbone_length_m**2 + p.rocker_inertia_kgm2 * lk.beta1**2
    return float(m12 * zdd + m22 * thdd)


def test_the_linear_stiffness_along_the_deflection_stays():
    """The suspension's stiffness along the deflection at the static equilibrium, -dQ/dtheta /
    (dx/dtheta)^2 of the rig's generalized force, is the same at curvatures 0, 0.5, 1 and 2 (to
    the central difference's 1e-7), while the curvature changes it away from equilibrium."""
    th0, h = Parameters().wishbone_angle_eq_rad, 1e-4
    dx = Parameters().wishbone_length_m * math.cos(th0)
    k = {}
    far = {}
    for c in (0.0, 0.5, 1.0, 2.0):
        m = RigModel(Parameters().with_overrides({"linkage_curvature": c}))
        q = [_theta_force(m, th0 + d) for d in (-h, 0.0, h)]
        k[c] = -(q[2] - q[0]) / (2 * h) / dx**2
        far[c] = _theta_force(m, th0 + 0.2)
    assert k[1.0] > 1e4  # N/m: the strut's (eq. 14: 57986 N/m)
    for c in (0.0, 0.5, 2.0):
        assert k[c] == pytest.approx(k[1.0], rel=1e-7), c
        assert abs(far[c] - far[1.0]) > 1e-3 * abs(far[1.0]), c


def test_the_static_equilibrium_stays_at_rest():
    """The curvature leaves the static equilibrium (the tangents are the four-bar's there): the
    rig at its equilibrium, the tyre at its static compression, accelerates as the four-bar's
    does to 1e-11 (which is < 1e-8: the strut's free length is from finite-difference betas)."""
    rest = {}
    for c in (0.0, 0.5, 1.0):
        m = RigModel(Parameters().with_overrides({"linkage_curvature": c}))
        rest[c] = np.array(m.evaluate(m.equilibrium_state(), [0.0, 0.0, 0.0])["derivatives"])
    assert np.abs(rest[1.0]).max() < 1e-8
    for c in (0.0, 0.5):
        assert np.abs(rest[c] - rest[1.0]).max() < 1e-11, c


def _rms(x):
    return float(np.sqrt(np.mean((x - np.mean(x)) ** 2)))


def test_fast_engine_and_simulator_honour_the_curvature(monkeypatch):
    """The torque scheme over the bump (1 s) at curvatures 0 and 0.5: the fast engine's every
    logged signal's RMS within 1e-3 of the tight Simulator's (the engine tests' tolerance, 2.4e-7
    measured), and the curvature moves the runs (the backlash angle by > 1 % of its RMS
    against the four-bar's; 3-8 % measured)."""
    pytest.importorskip("pydrake")
    from analysis.roads import parse_road
    from analysis.schema import TOPICS_BY_NAME
    from drake_systems import diagram as dg
    from drake_systems.fast_engine import simulate_fast

    monkeypatch.setenv("PALS_ENGINE_AOT", "0")
    spec = parse_road("bump")
    runs = {}
    for c in (0.0, 0.5, 1.0):
        p = Parameters().with_overrides({"linkage_curvature": c})
        fast, _ = simulate_fast(p, spec, "torque", 1.0)
        if c != 1.0:
            built = dg.build_diagram(p, spec, scheme="torque", duration_s=1.0)
            drake = dg.simulate(built, 1.0, accuracy=1e-6, max_step_s=2e-4)
            for name, (_, v) in drake.items():
                for i, signal in enumerate(TOPICS_BY_NAME[name].signal_names):
                    b = _rms(v[:, i])
                    if b > 1e-12 and signal != "backlash_contact":
                        a = _rms(fast[name][1][:, i])
                        assert abs(a - b) <= 1e-3 * b, (c, name, signal, abs(a - b) / b)
        runs[c] = fast["/actuator/shaft"][1]
    col = TOPICS_BY_NAME["/actuator/shaft"].signal_names.index("backlash_angle_rad")
    ref = runs[1.0][:, col]
    for c in (0.0, 0.5):
        assert _rms(runs[c][:, col] - ref) > 1e-2 * _rms(ref), c


def test_model_files_carry_the_curvature_old_and_new(tmp_path):
    """An older ``pals residual`` file (the curvature under "sensors") and a new one (a
    parameter) load as the same model; the residual's model holds it as its parameter."""
    from analysis.parameters import load_parameter_file
    from drake_systems import identify as I

    old, new = tmp_path / "old.json", tmp_path / "new.json"
    old.write_text(json.dumps({"parameters": {}, "sensors": {"model.linkage_curvature": 0.3}}))
    new.write_text(json.dumps({"parameters": {"linkage_curvature": 0.3}, "sensors": {}}))
    for path in (old, new):
        assert load_parameter_file(path) == {"linkage_curvature": 0.3}
        model = I.load_model_file(path)
        assert model.params.linkage_curvature == 0.3 and model.sensors == ()
        assert model.value(I.CURVATURE) == 0.3
    fitted = I.Model(Parameters()).with_values({I.CURVATURE: 0.7, "input.iq_lead_s": 1e-3})
    assert fitted.value(I.CURVATURE) == 0.7 and fitted.params == Parameters()


def test_save_model_writes_the_curvature_as_a_parameter(tmp_path):
    """``--save-model``: the fitted curvature under "parameters" (pals simulate reads it), the
    other corrections under "sensors"."""
    from drake_systems import identify as I

    final = I.Model(Parameters()).with_values({I.CURVATURE: 0.4, "input.iq_lead_s": 1e-3})
    result = SimpleNamespace(
        final=final, log_path="x.log", findings=[], error_before=0.1, error_after=0.1
    )  # what save_model_file reads of an identify.ResidualResult
    doc = json.loads(I.save_model_file(result, tmp_path / "m.json").read_text())
    assert doc["parameters"] == {"linkage_curvature": 0.4}
    assert doc["sensors"] == {"input.iq_lead_s": 1e-3}
    assert I.load_model_file(tmp_path / "m.json").value(I.CURVATURE) == 0.4


def test_pals_model_shows_the_curvature_when_not_1():
    from pals_cli.main import cli

    declared = CliRunner().invoke(cli, ["model"])
    curved = CliRunner().invoke(cli, ["model", "--set", "linkage_curvature=0.25"])
    assert declared.exit_code == 0 and curved.exit_code == 0
    assert "linkage curvature c" not in declared.output
    (line,) = [ln for ln in curved.output.splitlines() if "linkage curvature c" in ln]
    assert "0.2500" in line
    doc = json.loads(
        CliRunner().invoke(cli, ["model", "--json", "--set", "linkage_curvature=0"]).output
    )
    assert doc["parameters"]["linkage_curvature"]["value"] == 0.0


def test_a_declared_straight_linkage_is_refined_about_0():
    """The refinement's curvature band and prior are widths about the declared value: the same
    at the declared 1 (-0.5..2.5, sd 1) and kept at 0 (a --model file of a straight linkage),
    which a relative band would make a zero width and a zero prior."""
    from drake_systems import identify as I

    for c, lo, hi in ((1.0, -0.5, 2.5), (0.0, -1.5, 1.5)):
        declared = I.Model(Parameters().with_overrides({"linkage_curvature": c}))
        (free,) = [f for f in I.refinement_free(declared, 0.005) if f.name == I.CURVATURE]
        assert (free.lower, free.upper, free.prior_centre, free.prior_sd) == (lo, hi, c, 1.0)
        assert free.unit == 1.0
