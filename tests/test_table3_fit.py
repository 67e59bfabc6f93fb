"""The losses under load of the Table III identification, and its protocol.

The drive's new effects at fixed states and inputs against hand-derived values (no Simulator),
the declared model's Expression unchanged, the passive replay's equivalent model, the splits,
the air-gap power reading and ``pals_cli.model.model_path``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis import paper
from analysis.errors import ConfigError
from analysis.metrics import airgap_power_metrics
from analysis.parameters import ParameterError, Parameters
from analysis.schema import MODE_TORQUE
from drake_systems import table3_fit as F
from drake_systems.drive import (
    DRIVE_STATE_NAMES,
    drive_evaluate,
    gearbox_output_torque,
)

LOSSES = {
    "torque_constant_ratio": 0.8,
    "gearbox_generating_efficiency_ratio": 0.9,
    "gearbox_coulomb_friction_Nm": 3.0,
    "gearbox_load_friction_coefficient": 0.1,
}


def _state(iq: float, w_lss: float) -> list[float]:
    x = dict.fromkeys(DRIVE_STATE_NAMES, 0.0)
    x.update(iq=iq, omega_lss=w_lss)
    return [x[n] for n in DRIVE_STATE_NAMES]


@pytest.mark.parametrize("iq", [2.0, -2.0])  # motoring, then generating (omega > 0 both)
def test_lss_acceleration_and_back_emf_with_the_losses_by_hand(iq):
    p = Parameters().with_overrides(LOSSES)
    w_lss, t_s = 1.0, 10.0  # omega_HSS = 40 rad/s: tanh(40 / 1) = 1, |T_HSS omega| >> P0
    ev = drive_evaluate(_state(iq, w_lss), [MODE_TORQUE, 0.0, 0.0, t_s], p)
    k_e, g, eta = 0.51, 40.0, 0.70
    t_hss = 0.8 * k_e * iq - (1e-4 * 40.0 + 0.02)  # r_K K_e i_q - (c_r w + T_rf)
    eff = eta if iq > 0 else 1.0 / (0.9 * eta)  # eta^M, back-driven eta_gen = 0.9 eta
    t_lss = g * t_hss * eff - (3.0 + 0.1 * g * abs(t_hss))
    assert ev["lss_torque_Nm"] == pytest.approx(t_lss, rel=1e-9)
    assert ev["derivatives"][DRIVE_STATE_NAMES.index("omega_lss")] == pytest.approx(
        (t_lss - t_s) / 0.20, rel=1e-9
    )
    # the drive reports T_em with its own K_e (Table II), the motor's back-EMF is r_K of it
    assert ev["electromagnetic_torque_Nm"] == pytest.approx(k_e * iq)
    v_q = ev["vq_V"]
    iq_dot = (v_q - 0.6 * iq - 0.8 * (k_e / 1.5) * 40.0) / 2.5e-3
    assert ev["derivatives"][DRIVE_STATE_NAMES.index("iq")] == pytest.approx(iq_dot, rel=1e-9)


def test_the_declared_gearbox_expression_is_the_papers_eq_3():
    sym = pytest.importorskip("pydrake.symbolic")
    from drake_systems.symbolic_ops import SYMBOLIC_OPS

    p = Parameters()
    t, w = sym.Variable("t"), sym.Variable("w")
    eta, m = p.gearbox_efficiency, sym.tanh(t * w / p.power_flow_smoothing_W)
    before = p.gearbox_ratio * t * (0.5 * (eta + 1 / eta) + 0.5 * (eta - 1 / eta) * m)
    assert gearbox_output_torque(t, w, p, SYMBOLIC_OPS).EqualTo(before)
    lossy = gearbox_output_torque(t, w, p.with_overrides(LOSSES), SYMBOLIC_OPS)
    assert "abs" in str(lossy)  # the load-dependent friction is a term of the Expression


def test_back_driven_efficiency_above_one_is_refused():
    with pytest.raises(ParameterError, match="back-driven efficiency"):
        Parameters().with_overrides(
            {"gearbox_efficiency": 0.9, "gearbox_generating_efficiency_ratio": 1.2}
        )


@pytest.mark.parametrize("w_lss", [0.5, -2.0])
def test_passive_equivalent_back_drives_the_rocker_alike(w_lss):
    """At i_q = 0 the replay's eq. (2)-(3) model gives the lossy drive's LSS torque (but for
    the smoothed power-flow mode: M = tanh(T_HSS omega_HSS / P0) is -0.9994 at 20 rad/s)."""
    p = Parameters().with_overrides({**LOSSES, "hss_friction_Nm": 0.4})
    q = F.passive_equivalent(p)
    assert q.gearbox_efficiency == pytest.approx(0.63) and q.gearbox_coulomb_friction_Nm == 0.0
    a = drive_evaluate(_state(0.0, w_lss), [MODE_TORQUE, 0.0, 0.0, 0.0], p)["lss_torque_Nm"]
    b = drive_evaluate(_state(0.0, w_lss), [MODE_TORQUE, 0.0, 0.0, 0.0], q)["lss_torque_Nm"]
    assert a == pytest.approx(b, rel=1e-3)
    assert F.passive_equivalent(Parameters()) == Parameters()


def test_protocol_splits_are_11_17_and_12_16():
    primary, harmonic = paper.split_figures("primary"), paper.split_figures("harmonic")
    assert (len(primary["calibration"]), len(primary["validation"])) == (11, 17)
    assert (len(harmonic["calibration"]), len(harmonic["validation"])) == (12, 16)
    assert {(r, s) for r, s, _, _ in primary["calibration"]} == {
        ("harmonic", "passive"),
        ("bump", "passive"),
        ("sweep", "passive"),
        ("harmonic", "torque"),
    }
    assert paper.figure_set("bump", "position") == "validation"
    assert paper.figure_set("harmonic", "position", "harmonic") == "calibration"
    assert F.SplitObjective("primary").n_figures() == 11
    assert F.SplitObjective("harmonic").n_figures() == 12
    assert paper.TABLE3_PASSIVE["sweep"] == (1.81, 6.0)


def test_every_candidate_range_is_inside_the_parameter_range():
    for name, pars in F.ACTIVE_CANDIDATES.items():
        for q in pars:
            rng = Parameters.range_of(q.name)
            assert q.lower in rng and q.upper in rng, (name, q)


def test_airgap_power_of_a_sinusoid_by_hand():
    """T = T1 sin(wt), omega = W1 sin(wt + phi): mean power T1 W1 cos(phi)/2."""
    t = np.linspace(0.0, 1.0, 100000, endpoint=False)
    torque, speed = 2.0 * np.sin(2 * np.pi * 2 * t), 10.0 * np.sin(2 * np.pi * 2 * t + 1.0)
    m = airgap_power_metrics(torque, speed)
    assert m["power_total_mean_W"] == pytest.approx(10.0 * math.cos(1.0), rel=1e-4)
    assert m["power_motoring_mean_W"] > 0 > m["power_generating_mean_W"]


def test_model_path_names_the_shipped_calibration(tmp_path):
    from pals_cli.model import model_path

    shipped = model_path("calibrated")
    assert shipped.endswith("calibrated_model.json")
    f = tmp_path / "m.json"
    f.write_text("{}")
    assert model_path(str(f)) == str(f)
    with pytest.raises(ConfigError, match="no such file"):
        model_path(str(tmp_path / "missing.json"))
