"""`pals table3`: JSON contract, paper figures, one real end-to-end run of a reduced case list."""

import json
import math

import pytest
from click.testing import CliRunner

from analysis import table3 as t3
from analysis.table3_text import text_table
from pals_cli.main import cli


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("PALS_CACHE_DIR", str(tmp_path / "cache"))  # never the user's ~/.cache


def test_paper_table_holds_the_papers_figures():
    assert t3.PAPER["harmonic"]["sprung_acceleration_rms_m_s2"] == {
        "passive": 2.70,
        "torque": 1.89,
        "position": 1.93,
    }
    assert t3.PAPER["harmonic"]["power_total_mean_W"] == {
        "passive": None,
        "torque": 8.3,
        "position": -3.2,
    }
    assert t3.PAPER["sweep"]["power_motoring_peak_W"]["position"] == 44.0
    # the paper's percentages follow from its numbers: 30.0 % and 53.5 % at 2 Hz (active-t)
    assert 100 * (2.70 - 1.89) / 2.70 == pytest.approx(30.0, abs=0.05)
    assert 100 * (8.6 - 4.0) / 8.6 == pytest.approx(53.5, abs=0.05)


def test_sweep_overshoot_is_taken_per_window_not_over_the_growing_record():
    """A clean sine whose amplitude grows along the sweep has no overshoot: per window ~0 %, while
    peak/P95 over the whole record reports the growth; one spike per window is seen locally."""
    import numpy as np

    t = np.arange(0.0, 50.0, 1e-3)
    clean = (1.0 + 2.0 * t) * np.sin(2 * np.pi * (0.05 * t) * t)  # 0 -> 5 Hz chirp, amplitude x100
    from analysis.metrics import speed_metrics, sweep_local_overshoot_percent

    whole = speed_metrics(clean)["hss_speed_overshoot_percent"]  # 22 %: the amplitude growth
    assert whole > 15.0
    assert sweep_local_overshoot_percent(t, clean, 50.0) < 0.5 * whole  # 6 %: growth within 5 s
    spiky = clean.copy()
    for a in np.arange(10.0, 50.0, 5.0) + 2.5:  # one 50 % spike in each 5 s window
        i = int(a / 1e-3)
        spiky[i] = 1.5 * (1.0 + 2.0 * t[i])
    assert sweep_local_overshoot_percent(t, spiky, 50.0) == pytest.approx(50.0, abs=8.0)


def test_full_plan_has_the_paper_windows():
    plan = {(c.road, c.scheme): c for c in t3.cases()}
    assert len(plan) == 9
    assert plan[("harmonic", "torque")].window_s == (3.0, 4.0)  # 1 s of steady state
    assert plan[("bump", "passive")].window_s == (0.0, 1.0)
    assert (
        plan[("sweep", "position")].window_s == (0.0, 50.0)
        and plan[("sweep", "position")].duration_s == 50.0
    )


def test_bad_case_list_is_one_clean_error():
    res = CliRunner().invoke(cli, ["table3", "--cases", "harmonic:hybrid"])
    assert res.exit_code == 2
    assert res.output.strip().startswith("error: --cases") and "Traceback" not in res.output
    res = CliRunner().invoke(cli, ["table3", "--set", "no_such_parameter=1"])
    assert res.exit_code == 2 and "error:" in res.output


@pytest.mark.slow
def test_reduced_run_end_to_end():
    pytest.importorskip("pydrake")
    res = CliRunner().invoke(
        cli, ["table3", "--quick", "--json", "--cases", "bump:passive,bump:torque"]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.output)
    assert list(doc)[0] == "rows" and {"protocol", "pmsm_power", "goal"} <= set(doc)
    rows = doc["rows"]
    assert len(rows) == 3 * (5 + 3 + 3)
    # the original keys first, in order, then the protocol's set of each figure
    assert all(list(r) == ["road", "scheme", "metric", "simulated", "paper", "set"] for r in rows)
    assert {r["set"] for r in rows if r["road"] == "bump"} == {"calibration", "validation"}
    assert all(
        r["set"] == ("calibration" if r["scheme"] == "passive" else "validation")
        for r in rows
        if r["road"] == "bump"
    )
    assert doc["goal"]["sets"]["calibration"]["figures"] == 2  # bump passive: acc, deflection
    assert doc["goal"]["sets"]["validation"]["figures"] == 3  # bump torque: acc, deflection, peak
    by = {(r["road"], r["scheme"], r["metric"]): r for r in rows}
    acc_p = by[("bump", "passive", "sprung_acceleration_rms_m_s2")]["simulated"]
    acc_t = by[("bump", "torque", "sprung_acceleration_rms_m_s2")]["simulated"]
    assert math.isfinite(acc_p) and math.isfinite(acc_t)
    assert acc_t < acc_p  # the H-inf torque scheme improves ride comfort over the bump
    assert by[("bump", "torque", "power_motoring_peak_W")]["simulated"] > 1.0  # it draws power
    assert (
        by[("harmonic", "torque", "sprung_acceleration_rms_m_s2")]["simulated"] is None
    )  # not run
    assert by[("harmonic", "torque", "sprung_acceleration_rms_m_s2")]["paper"] == 1.89


def test_calibrated_model_file_is_checked_before_simulating(tmp_path):
    res = CliRunner().invoke(cli, ["table3", "--calibrated", str(tmp_path / "missing.json")])
    assert res.exit_code == 2 and "no such file" in res.output
    bad = tmp_path / "bad.json"
    bad.write_text('{"parameters": {"no_such_parameter": 1.0}}')
    res = CliRunner().invoke(cli, ["table3", "--calibrated", str(bad)])
    assert (
        res.exit_code == 2 and "no_such_parameter" in res.output and "Traceback" not in res.output
    )


@pytest.mark.slow
def test_calibrated_model_changes_the_simulation(tmp_path):
    pytest.importorskip("pydrake")
    model = tmp_path / "calibrated.json"
    model.write_text('{"parameters": {"rail_friction_N": 150.0}}')  # a dissipative rig
    args = ["table3", "--quick", "--json", "--cases", "bump:passive"]
    plain = json.loads(CliRunner().invoke(cli, args).output)["rows"]
    calib = json.loads(CliRunner().invoke(cli, args + ["--calibrated", str(model)]).output)["rows"]

    def pick(rows):
        return next(
            r["simulated"]
            for r in rows
            if r["road"] == "bump"
            and r["scheme"] == "passive"
            and r["metric"] == "suspension_deflection_rms_mm"
        )

    assert pick(calib) != pytest.approx(pick(plain), rel=0.01)


def _results_from(values):
    """Fake run_table3 results: every case with ``values[(road, scheme)]`` as its metrics."""
    plan = {c.road: c for c in t3.cases()}
    return [
        {
            "case": t3.Case(road, scheme, plan[road].duration_s, plan[road].window_s),
            "metrics": dict(m),
        }
        for (road, scheme), m in values.items()
    ]


def _paper_as_results():
    values = {(road, scheme): {} for road in t3.ROADS for scheme in t3.SCHEMES}
    for road, figs in t3.PAPER.items():
        for metric, cols in figs.items():
            for scheme, v in cols.items():
                if v is not None:
                    values[(road, scheme)][metric] = v
    return values


def test_the_paper_itself_meets_the_goal_and_its_orderings():
    agree = t3.paper_agreement(_results_from(_paper_as_results()))
    assert (agree["within"], agree["figures"]) == (28, 28)  # all of Table III's 28 figures
    assert (agree["orderings_kept"], agree["orderings"]) == (23, 23) and agree["broken"] == []
    # e.g. the position scheme's harmonic deflection (3.6 mm) is below the torque scheme's (4.0 mm)
    assert (
        "harmonic",
        "suspension_deflection_rms_mm",
        "position",
        "torque",
    ) in t3.paper_orderings()


def test_the_text_table_states_the_goal_count_in_its_own_words():
    """The line under the table says what it counts (no pointer to anything outside the output)."""
    values = _paper_as_results()
    values[("harmonic", "torque")]["power_motoring_mean_W"] = (
        9.34  # -67 %, and below position's 9.8
    )
    results = [dict(r, window_s=r["case"].window_s, wall_s=1.0) for r in _results_from(values)]
    text = text_table(results, quick=False)
    goal = [ln for ln in text.splitlines() if ln.startswith("Goal")]
    assert goal == [
        "Goal: 27 of 28 figures within +-15 % of the paper's; 22 of 23 of the paper's "
        "orderings kept (broken: harmonic power_motoring_mean_W position < torque)."
    ]


def test_agreement_counts_a_figure_out_of_tolerance_and_a_broken_ordering():
    values = _paper_as_results()
    values[("harmonic", "torque")]["power_motoring_mean_W"] = 9.34  # 28.7 W on the rig: -67 %
    values[("bump", "position")]["suspension_deflection_rms_mm"] = (
        3.56  # above torque's 3.3 mm: +32 %
    )
    values[("sweep", "torque")]["sprung_acceleration_rms_m_s2"] = 1.39 * 1.149  # inside +-15 %
    agree = t3.paper_agreement(_results_from(values))
    assert agree["within"] == 26 and len(agree["outside"]) == 2
    assert ("harmonic", "torque", "power_motoring_mean_W", 9.34, 28.7) in agree["outside"]
    # 9.34 W is below the position scheme's 9.8 W, 3.56 mm above the torque scheme's 3.3 mm, and
    # 1.597 m/s^2 above the position scheme's 1.42: three orderings break, though the last figure
    # is within tolerance
    assert sorted(agree["broken"]) == [
        ("bump", "suspension_deflection_rms_mm", "position", "torque"),
        ("harmonic", "power_motoring_mean_W", "position", "torque"),
        ("sweep", "sprung_acceleration_rms_m_s2", "torque", "position"),
    ]
    assert agree["orderings"] - agree["orderings_kept"] == 3
    # cases not run are not counted (a --cases subset)
    only = t3.paper_agreement(_results_from({k: v for k, v in values.items() if k[0] == "bump"}))
    assert only["figures"] == 2 + 2 + 2 + 2  # bump: acc x3, defl x3, peak power x2
    assert only["orderings"] == 3 + 4


@pytest.mark.slow
def test_calibrated_command_states_protocol_sets_and_found_effects():
    """`pals table3 --calibrated` (the shipped model): the protocol before the table, every
    figure's set, the effects the model records (each value inside its range), both counts."""
    pytest.importorskip("pydrake")
    from analysis.parameters import Parameters

    args = ["table3", "--calibrated", "--quick", "--cases", "harmonic:torque"]
    res = CliRunner().invoke(cli, args + ["--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.output)
    cal = doc["calibration"]
    assert [e["stage"] for e in cal["effects"]][:2] == [1, 1]  # the passive column's two effects
    for name, value in cal["parameters"].items():
        assert value in Parameters.range_of(name), name
    cells = {(r["road"], r["scheme"]): r["set"] for r in doc["rows"]}
    assert (
        cells[("harmonic", "torque")] == "calibration"
        and cells[("sweep", "torque")] == "validation"
    )
    assert doc["goal"]["sets"]["calibration"]["figures"] == 5
    text = CliRunner().invoke(cli, args).output
    assert text.index("protocol: calibration set") < text.index("Table III, simulated")
    assert "Found (stage 1): suspension_friction" in text and "Per set: calibration" in text
    assert "harmonic  active-t  power_motoring_mean_W" in text and "  calibration" in text


def test_model_option_errors_are_one_line(tmp_path):
    res = CliRunner().invoke(cli, ["table3", "--model", str(tmp_path / "nosuch.json")])
    assert res.exit_code == 2 and "error: --model" in res.output and "no such file" in res.output
    res = CliRunner().invoke(cli, ["table3", "--model", "calibrated", "--calibrated", "x.json"])
    assert res.exit_code == 2 and "name the model twice" in res.output
    assert "Traceback" not in res.output
