"""Aggregate calibration on the paper's passive Table III figures (for `pals table3 --calibrated`)."""

from __future__ import annotations

import json

import pytest

from analysis import calibrate as C
from drake_systems.parameters import Parameters
from drake_systems.simulate import load_parameter_file

pytestmark = pytest.mark.slow


def test_declared_model_is_far_from_the_measured_passive_figures():
    """The frictionless declared model: ~4.4 m/s^2 at 2 Hz against the rig's 2.70 (issue 4/6)."""
    fig = C.passive_table3_figures(Parameters())
    assert 4.0 < fig["harmonic"][0] < 4.9
    assert fig["harmonic"][1] > 1.5 * C.TABLE3_PASSIVE["harmonic"][1]


def test_calibration_adds_dissipation_and_closes_the_passive_gap(tmp_path):
    """Two dissipation candidates, one round: the chosen one cuts the log-error cost by > 3x and
    brings the 2 Hz sprung acceleration within 15 % of 2.70; the file is a simulate/table3 model."""
    p, rep = C.calibrate_to_table3(candidates=("rail_friction", "suspension_friction"), max_effects=1)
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


def test_table3_calibrated_without_a_file_uses_the_passive_calibration(tmp_path, monkeypatch):
    """`pals table3 --calibrated` (no FILE) simulates the model cached_table3_model returns."""
    from click.testing import CliRunner

    from pals_cli.main import cli

    model = C.write_table3_model(tmp_path / "m.json", Parameters(rail_friction_N=150.0),
                                 {"findings": [{"effect": "rail_friction", "parameters": {"rail_friction_N": 150.0}}],
                                  "paper": {}, "before": {}, "after": {}})
    seen = []

    def fake(params=None, **kw):
        seen.append(params)
        return model, json.loads(model.read_text())["report"]

    monkeypatch.setattr(C, "cached_table3_model", fake)
    res = CliRunner().invoke(cli, ["table3", "--calibrated", "--quick", "--cases", "bump:passive"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert len(seen) == 1 and f"calibrated parameter file {model}" in res.output
    assert "rail_friction (rail_friction_N = 150)" in res.output
