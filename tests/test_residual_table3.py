"""Aggregate calibration on the paper's passive Table III figures (for
`pals table3 --calibrated`)."""

from __future__ import annotations

import json
import math

import pytest

from analysis.parameters import Parameters, load_parameter_file
from drake_systems import table3_fit as C

pytestmark = pytest.mark.slow


def test_declared_model_is_far_from_the_measured_passive_figures():
    """The frictionless declared model: ~4.4 m/s^2 at 2 Hz against the rig's 2.70 (Table III)."""
    fig = C.passive_table3_figures(Parameters())
    assert 4.0 < fig["harmonic"][0] < 4.9
    assert fig["harmonic"][1] > 1.5 * C.TABLE3_PASSIVE["harmonic"][1]


def test_calibration_adds_dissipation_and_closes_the_passive_gap(tmp_path):
    """Two dissipation candidates, one round: the chosen one cuts the log-error cost by > 3x and
    brings the 2 Hz sprung acceleration within 15 % of 2.70; the file is a simulate/table3 model."""
    p, rep = C.calibrate_to_table3(
        candidates=("rail_friction", "suspension_friction"), max_effects=1
    )
    assert [f["effect"] for f in rep["findings"]] in (["rail_friction"], ["suspension_friction"])
    assert rep["cost_after"] < rep["cost_before"] / 3
    acc = rep["after"]["harmonic"]["sprung_acceleration_rms_m_s2"]
    assert acc == pytest.approx(2.70, rel=0.15)
    name, value = next(iter(rep["findings"][0]["parameters"].items()))
    assert getattr(p, name) == value > 0
    path = C.write_table3_model(tmp_path / "t3.json", p, rep)
    assert load_parameter_file(path) == {name: value}
    json.loads(path.read_text())  # the report is plain JSON


def test_cached_table3_model_is_computed_once(tmp_path, monkeypatch):
    """The second call reads the cache (no calibration run)."""
    calls = []
    real = C.calibrate_to_table3

    def counting(params=None, **kw):
        calls.append(1)
        return real(params, candidates=("suspension_friction",), max_effects=1)

    monkeypatch.setattr(C, "calibrate_to_table3", counting)
    path, rep = C.cached_table3_model(cache_dir=tmp_path)
    path2, rep2 = C.cached_table3_model(cache_dir=tmp_path)
    assert calls == [1] and path == path2 and rep2 == json.loads(path.read_text())["report"]
    assert "suspension_friction_N" in load_parameter_file(path)


def test_table3_calibrated_passive_uses_the_passive_calibration(tmp_path, monkeypatch):
    """`pals table3 --calibrated passive` simulates the model cached_table3_model returns."""
    from click.testing import CliRunner

    from pals_cli.main import cli

    model = C.write_table3_model(
        tmp_path / "m.json",
        Parameters(rail_friction_N=150.0),
        {
            "findings": [{"effect": "rail_friction", "parameters": {"rail_friction_N": 150.0}}],
            "paper": {},
            "before": {},
            "after": {},
        },
    )
    seen = []

    def fake(params=None, **kw):
        seen.append(params)
        return model, json.loads(model.read_text())["report"]

    monkeypatch.setattr(C, "cached_table3_model", fake)
    res = CliRunner().invoke(
        cli,
        ["table3", "--calibrated", "passive", "--quick", "--cases", "bump:passive"],
        catch_exceptions=False,
    )
    assert res.exit_code == 0, res.output
    assert len(seen) == 1 and f"calibrated parameter file {model}" in res.output
    assert "rail_friction (rail_friction_N = 150)" in res.output


# --- the actuator chain in the passive case (which effect the passive column identifies)
#: the calibration found from the declared model (kept in step with drake_systems.table3_fit by
#: test_calibration_trades_strut_friction_for_the_actuator_friction)
CALIBRATED = {"suspension_friction_N": 278.0, "hss_friction_Nm": 0.446}


def test_hss_losses_are_candidate_effects_of_the_passive_fit():
    """T_rf and c_r (eq. 2) are plant effects on Parameters fields, in the Table III pool; eta is
    not (see the next test)."""
    from drake_systems.effects import PLANT_EFFECTS

    for name, field in (
        ("hss_friction", "hss_friction_Nm"),
        ("hss_damping", "hss_viscous_Nms_per_rad"),
    ):
        eff = PLANT_EFFECTS[name]
        assert [q.name for q in eff.parameters] == [field] and hasattr(Parameters(), field)
        q = eff.parameters[0]
        assert q.lower == 0.0 < getattr(Parameters(), field) < q.upper
        assert name in C.TABLE3_CANDIDATES
    assert "gearbox_efficiency" not in C.TABLE3_CANDIDATES


def test_back_driven_actuator_drags_the_rocker_and_passive_sees_only_trf_over_eta():
    """i_q = 0 but the rocker stays keyed: a larger T_rf cuts the passive deflection; and since
    the back-driven HSS is always generating (M = -1), (T_rf, c_r, eta) and (k T_rf, k c_r, k eta)
    give the same passive figures (0.5 %), while eta alone moves them by > 5 %."""
    p = Parameters(**CALIBRATED)
    base = C.passive_table3_figures(p)
    more = C.passive_table3_figures(p.with_overrides({"hss_friction_Nm": 0.6}))
    assert more["harmonic"][1] < 0.9 * base["harmonic"][1]
    k = 0.9 / 0.7
    scaled = C.passive_table3_figures(
        p.with_overrides(
            {
                "gearbox_efficiency": 0.9,
                "hss_friction_Nm": k * p.hss_friction_Nm,
                "hss_viscous_Nms_per_rad": k * p.hss_viscous_Nms_per_rad,
            }
        )
    )
    eta_only = C.passive_table3_figures(p.with_overrides({"gearbox_efficiency": 0.9}))
    for road in base:
        for i in range(2):
            assert scaled[road][i] == pytest.approx(base[road][i], rel=0.005), road
    assert abs(eta_only["harmonic"][1] / base["harmonic"][1] - 1) > 0.05


def test_passive_replay_is_converged_at_the_calibrated_friction():
    """T_rf = 0.45 N*m makes the motor side stiff near omega = 0 (G^2 T_rf/(eta w0 J_m) ~ 5000
    1/s): 5 RK4 substeps per 200 Hz sample still give the passive figures of 40 within 0.3 %."""
    import numpy as np

    from analysis.roads import RoadSpec, road_profile
    from drake_systems.replay import Replayer, ReplayInputs

    p = Parameters(**CALIBRATED)
    t, z, _ = road_profile(RoadSpec(kind="harmonic"), 4.0, 0.005)
    m = t >= 3.0
    coarse = Replayer(p, ReplayInputs(0.005, z, np.zeros_like(z)), 5).run()
    fine = Replayer(p, ReplayInputs(0.005, z, np.zeros_like(z)), 40).run()
    for k in (0, 1):
        assert np.std(coarse[m, k]) == pytest.approx(np.std(fine[m, k]), rel=0.003)


def test_replay_at_zero_current_is_the_diagrams_passive_scheme():
    """The Drake Diagram's passive run (drive in torque mode at zero target: the PI current loop
    holds i_q near 0 against the back-EMF of the back-driven motor, T_rf acts) gives the
    replay's passive figures within 1 %, with the calibrated actuator friction."""
    import numpy as np

    from analysis import residual as rd
    from analysis.roads import RoadSpec
    from drake_systems.simulate import SimulationConfig, run_simulation

    cfg = SimulationConfig(
        scheme="passive",
        road=RoadSpec(kind="harmonic"),
        duration_s=4.0,
        overrides=tuple(sorted(CALIBRATED.items())),
        log_period_s=0.005,
    )
    res = run_simulation(cfg)
    replay = C.passive_table3_figures(Parameters(**CALIBRATED))["harmonic"]
    t, acc = res.signal("sprung_acceleration_m_s2")
    _, dfl = res.signal("suspension_deflection_m")
    _, iq = res.signal("iq_A")
    _, w = res.signal("hss_speed_rad_s")
    m = (t >= 3.0 - 1e-9) & (t <= 4.0 + 1e-9)
    assert rd.rms_about_mean(acc[m]) == pytest.approx(replay[0], rel=0.01)
    assert 1e3 * rd.rms_about_mean(dfl[m]) == pytest.approx(replay[1], rel=0.01)
    assert np.sqrt(np.mean(iq[m] ** 2)) < 0.05  # A: held at zero (T_em < 0.03 N*m vs T_rf 0.45)
    assert np.max(np.abs(w[m])) > 20.0  # rad/s: the motor is back-driven


def _synthetic_figures(p):
    """Passive 'figures' of a fake rig: the strut friction and the tyre stiffness each fit them
    exactly (equivalent fits); rail friction does nothing useful."""
    gap = 1.0 - p.suspension_friction_N / 400.0 - (275000.0 - p.tyre_stiffness_N_per_m) / 100000.0
    f = math.exp(gap)
    floor = {"harmonic": 1.05, "bump": 0.97, "sweep": 1.0}  # what neither can fit: a cost floor
    return {
        road: (acc * f * floor[road], dfl * f / floor[road])
        for road, (acc, dfl) in C.TABLE3_PASSIVE.items()
    }


def test_equivalent_fits_prefer_the_effect_that_keeps_the_papers_values(monkeypatch):
    """Two candidates fit the six figures equally (BIC tie): the rule takes the one that changes
    no Table I value (suspension friction, "chosen") over re-tuning k_t ("paper"), whatever the
    order; a second effect that adds nothing is not accepted (no BIC gain)."""
    monkeypatch.setattr(C, "passive_table3_figures", _synthetic_figures)
    for order in (
        ("tyre_stiffness", "suspension_friction", "rail_friction"),
        ("suspension_friction", "tyre_stiffness", "rail_friction"),
    ):
        p, rep = C.calibrate_to_table3(candidates=order, max_effects=2)
        assert [f["effect"] for f in rep["findings"]] == ["suspension_friction"], rep["candidates"]
        assert p.suspension_friction_N == pytest.approx(400.0, rel=1e-3)
        r1 = {r["effect"]: r for r in rep["candidates"] if r["round"] == 1}
        assert r1["tyre_stiffness"]["equivalent"] and r1["suspension_friction"]["equivalent"]
        assert not r1["rail_friction"]["equivalent"]
        assert rep["bic_after"] < rep["bic_before"] and "rule" in rep


def test_table3_bic_is_the_gaussian_bic_of_six_figures():
    assert C.table3_bic(0.06, 2) == pytest.approx(6 * math.log(0.01) + 2 * math.log(6))


def test_cache_key_follows_the_candidate_pool(tmp_path, monkeypatch):
    """A changed bound of a pool candidate is a new cache entry, not the old calibration."""
    import dataclasses

    monkeypatch.setattr(
        C, "calibrate_to_table3", lambda params=None, **kw: (params or Parameters(), {"k": 1})
    )
    path1, _ = C.cached_table3_model(cache_dir=tmp_path)
    extra = dict(C.TABLE3_EXTRA)
    extra["motor_inertia"] = dataclasses.replace(extra["motor_inertia"], upper=0.9)
    monkeypatch.setattr(C, "TABLE3_EXTRA", extra)
    path2, _ = C.cached_table3_model(cache_dir=tmp_path)
    assert path1 != path2 and path1.is_file() and path2.is_file()


def test_calibration_trades_strut_friction_for_the_actuator_friction():
    """From the declared model with the strut friction, the actuator friction and k_t as
    candidates: strut friction first (alone the best), then T_rf jointly with it (BIC -41.6 vs
    -37.3 for k_t), ~278 N + ~0.45 N*m, every passive figure within 5 % of Table III."""
    p, rep = C.calibrate_to_table3(
        candidates=("suspension_friction", "hss_friction", "tyre_stiffness")
    )
    assert [f["effect"] for f in rep["findings"]] == ["suspension_friction", "hss_friction"]
    assert p.suspension_friction_N == pytest.approx(CALIBRATED["suspension_friction_N"], rel=0.03)
    assert p.hss_friction_Nm == pytest.approx(CALIBRATED["hss_friction_Nm"], rel=0.03)
    assert p.tyre_stiffness_N_per_m == Parameters().tyre_stiffness_N_per_m
    assert rep["cost_after"] < 0.005
    for road, figs in rep["paper"].items():
        for metric, paper in figs.items():
            assert rep["after"][road][metric] == pytest.approx(paper, rel=0.05), (road, metric)
